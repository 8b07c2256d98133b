"""awam export -> checked graphs -> awam verify (PyTorch vs onnxruntime, and fixtures only).

The tiny preset is exported once per module through the real command line (subprocess) into a temporary
directory; the slow parts (export, end-to-end verify) run once and several tests read their results.
"""
from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import onnx
import pytest

ROOT = Path(__file__).resolve().parents[1]
AWAM = [sys.executable, "-m", "awam"]
SEED = 0
SOURCE = f"random-init:tiny:{SEED}"


UNSIGNED_OK = ("plan", "verify", "trace", "bench")
"""Subcommands that read an (unsigned, test-made) bundle: they get --allow-unsigned (docs/bundle.md)."""


def _unsigned(args) -> list[str]:
    args = [str(a) for a in args]
    return args + ["--allow-unsigned"] if args and args[0] in UNSIGNED_OK and "--merge" not in args else args


def _awam(*args, check=True, env=None, timeout=900) -> subprocess.CompletedProcess:
    result = subprocess.run([*AWAM, *_unsigned(args)], cwd=ROOT, capture_output=True, text=True, timeout=timeout, env=env)
    if check and result.returncode != 0:
        raise AssertionError(f"awam {' '.join(args)} -> {result.returncode}\n{result.stdout}\n{result.stderr}")
    return result


@pytest.fixture(scope="module")
def bundle(tiny_export, tiny_bundle) -> Path:
    """The session's shared export (tests/conftest.py: the same command, seed 0, one fixture frame)."""
    args = tiny_export.args
    assert SEED == 0 and args[args.index("--fixtures") + 1] == "1"
    assert "total" in tiny_export.stdout and "segment_22_30" in tiny_export.stdout  # the summary table
    assert "export [" in tiny_export.stderr  # the progress bar
    return tiny_bundle


@pytest.fixture(scope="module")
def manifest(bundle) -> dict:
    return json.loads((bundle / "manifest.json").read_text())


@pytest.fixture(scope="module")
def model():
    from export.reference import load_model

    return load_model(SOURCE)[0]


@pytest.fixture(scope="module")
def verify_report(bundle) -> dict:
    result = _awam("verify", str(bundle), "--checkpoint", SOURCE, "--seeds", "1", "--json", check=False)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    return json.loads(result.stdout)


# --- the written bundle ---------------------------------------------------------------------------------

def test_every_graph_is_checker_clean_standard_and_matches_its_manifest_entry(bundle, manifest):
    from export.onnx_export import check_graph_file, file_sha256, read_io_signature

    cfg = manifest["model"]["config"]
    expected = {"image_encoder", "prologue", "scorer_image", "scorer_traj"}  # text: a table, no graph
    previous = 0
    for b in cfg["exits"]:
        expected |= {f"segment_{previous}_{b}", f"head_{b}"}
        previous = b
    if "video" in manifest:  # the session's export is --with-video (tests/conftest.py)
        expected |= {"video_prologue", "video_head", "image_decoder"}
    assert set(manifest["graphs"]) == expected
    assert manifest["opset"] == 18 and manifest["eta"] == {"value": 90.0, "provenance": {"source": "default"}}
    assert manifest["model"]["source"] == SOURCE
    for name, entry in manifest["graphs"].items():
        path = bundle / entry["file"]
        check_graph_file(path, opset=18, expect_external=False)  # checker, domains, no float64/complex
        assert entry["sha256"] == file_sha256(path) and entry["size"] == path.stat().st_size
        inputs, outputs = read_io_signature(path)
        assert [t.to_dict() for t in inputs] == entry["inputs"], name
        assert [t.to_dict() for t in outputs] == entry["outputs"], name
        assert entry["external_data"] == [] and entry["tolerance"]["atol"] > 0
    assert manifest["graphs"]["scorer_traj"]["inputs"][1]["shape"] == ["N", 8, 3]
    from runtime.manifest import canonical_sha256
    assert manifest["manifest_sha256"] == canonical_sha256(manifest)


def test_graph_check_rejects_float64_and_custom_domains(tmp_path):
    from onnx import TensorProto, helper

    from export.onnx_export import ExportCheckError, check_graph_file

    x = helper.make_tensor_value_info("x", TensorProto.FLOAT, [2])
    y = helper.make_tensor_value_info("y", TensorProto.FLOAT, [2])
    double = helper.make_graph([helper.make_node("Cast", ["x"], ["d"], to=TensorProto.DOUBLE),
                                helper.make_node("Cast", ["d"], ["y"], to=TensorProto.FLOAT)], "g", [x], [y])
    path = tmp_path / "double.onnx"
    onnx.save(helper.make_model(double, opset_imports=[helper.make_opsetid("", 18)]), path)
    with pytest.raises(ExportCheckError, match="double.onnx: .*float64"):
        check_graph_file(path, opset=18)
    custom = helper.make_graph([helper.make_node("Fancy", ["x"], ["y"], domain="com.example")], "g", [x], [y])
    path = tmp_path / "custom.onnx"
    onnx.save(helper.make_model(custom, opset_imports=[helper.make_opsetid("", 18),
                                                       helper.make_opsetid("com.example", 1)]), path)
    with pytest.raises(ExportCheckError, match="custom.onnx: .*non-standard"):
        check_graph_file(path, opset=18)
    with pytest.raises(ExportCheckError, match="opset is 18, expected 17"):
        check_graph_file(tmp_path / "double.onnx", opset=17)


def test_wrappers_compute_what_the_model_computes(model):
    import torch

    from export.graphs import build_graphs

    graphs = {g.name: g for g in build_graphs(model)}
    cfg = model.cfg
    torch.manual_seed(3)
    z0 = torch.randn(1, cfg.image_encoder.z_dim, 1, *cfg.camera.latent_hw)
    noise = torch.randn(cfg.image_encoder.z_dim, cfg.camera.latent_frames - 1, *cfg.camera.latent_hw)
    text = torch.randn(1, cfg.text.n_tokens, cfg.backbone.text_dim)
    out = graphs["prologue"]({"latent": z0, "video_noise": noise, "text_context": text})
    state = model.prologue(None, noise, z0=z0, text_features=text)
    assert torch.equal(out["hidden"], state.tokens) and torch.equal(out["e0"], state.e0)
    assert torch.equal(out["context"], state.context)
    seg = graphs["segment_5_9"]({"hidden": state.tokens, "e0": state.e0, "context": state.context})
    assert torch.equal(seg["hidden_out"], model.run_segment(state, state.tokens, 5, 9))
    image = torch.randn(1, 3, cfg.scorer.height, cfg.scorer.width)
    feature = graphs["scorer_image"]({"image": image})["image_feature"]
    torch.testing.assert_close(feature, model.scorer.image_feature(image), rtol=0, atol=1e-6)


def test_export_is_deterministic(bundle, manifest):
    """Re-exporting graphs of the same seed on the same inputs gives byte-identical files."""
    import torch

    from export.graphs import build_graphs
    from export.onnx_export import export_graph, file_sha256
    from export.reference import load_model

    fresh = {g.name: g for g in build_graphs(load_model(SOURCE)[0])}
    for name in ("prologue", "segment_15_18", "scorer_traj"):
        with np.load(bundle / "fixtures" / f"graph_{name}.npz", allow_pickle=False) as data:
            inputs = {k: torch.from_numpy(data[f"in/{k}"]) for k in fresh[name].input_names}
        spec = fresh[name]
        again = export_graph(spec.module, inputs, list(spec.output_names), bundle.parent / "again" / f"{name}.onnx",
                             dynamic_dims=spec.dynamic_dims)
        assert file_sha256(again.path) == manifest["graphs"][name]["sha256"], name


def test_forced_external_data_loads_in_the_runtime_and_matches(bundle, manifest, model, tmp_path):
    """One graph re-exported with external data into a copy of the bundle: the runtime validates it and
    its output equals PyTorch's."""
    import onnxruntime as ort
    import torch

    from export.bundle_writer import _file_entry
    from export.graphs import build_graphs
    from export.onnx_export import check_graph_file, export_graph
    from runtime.bundle import load_bundle
    from runtime.manifest import sign

    copy = tmp_path / "B"
    shutil.copytree(bundle, copy)
    spec = {g.name: g for g in build_graphs(model)}["segment_15_18"]
    with np.load(copy / "fixtures" / "graph_segment_15_18.npz", allow_pickle=False) as data:
        inputs = {k: data[f"in/{k}"] for k in spec.input_names}
    exported = export_graph(spec.module, {k: torch.from_numpy(v) for k, v in inputs.items()},
                            list(spec.output_names), copy / "graphs" / "segment_15_18.onnx", external="always")
    data_file = copy / "graphs" / "segment_15_18.onnx.data"
    assert exported.external_data == (data_file,) and data_file.stat().st_size > 1_000_000
    assert (copy / "graphs" / "segment_15_18.onnx").stat().st_size < 200_000  # weights moved out
    check_graph_file(exported.path, opset=18, expect_external=True)
    locations = {e.value for t in onnx.load(str(exported.path), load_external_data=False).graph.initializer
                 for e in t.external_data if e.key == "location"}
    assert locations == {"segment_15_18.onnx.data"}

    manifest = json.loads(json.dumps(manifest))  # a copy: the module's fixture stays as exported
    manifest.pop("optimized", None)  # the saved optimized copy belongs to the replaced graph (stale)
    entry = manifest["graphs"]["segment_15_18"]
    entry.update(_file_entry(copy, exported.path))
    entry["external_data"] = [_file_entry(copy, data_file)]
    (copy / "manifest.json").write_text(json.dumps(sign(manifest)))
    loaded = load_bundle(copy, allow_unsigned=True)
    assert [f.rel for f in loaded.graphs["segment_15_18"].external_data] == ["graphs/segment_15_18.onnx.data"]
    session = ort.InferenceSession(loaded.graphs["segment_15_18"].file.path, providers=["CPUExecutionProvider"])
    ours = session.run(["hidden_out"], inputs)[0]
    ref = spec({k: torch.from_numpy(v) for k, v in inputs.items()})["hidden_out"].numpy()
    np.testing.assert_allclose(ours, ref, atol=entry["tolerance"]["atol"], rtol=entry["tolerance"]["rtol"])


# --- verify -----------------------------------------------------------------------------------------------

def test_verify_with_the_model_passes_every_graph_and_every_mode(verify_report, manifest):
    report = verify_report
    assert report["ok"] and report["same_source"]
    rows = [r for r in report["graphs"] if r["graph"] != "text_contexts"]
    assert {r["graph"] for r in rows} == set(manifest["graphs"])
    for r in rows:
        assert r["ok"] and r["cases"] == 2 and r["min_atol"] <= r["atol"], r
        assert r["cosine"] > 0.9999 and np.isfinite(r["max_abs"]) and r["p99_abs"] <= r["max_abs"]
    (text,) = [r for r in report["graphs"] if r["graph"] == "text_contexts"]  # table vs the live encoder
    assert text["ok"] and text["cases"] == 1 and text["max_abs"] <= 1e-5, text
    plans = report["plans"]
    modes = {(p["mode"], p["eta"], p["exit"]) for p in plans}
    exits = manifest["exits"]
    assert {("fixed", None, b) for b in exits} <= modes
    assert {("full", None, None), ("trace", None, None)} <= modes
    assert {e for m, e, _ in modes if m == "adaptive"} >= {0.0, 50.0, 80.0, 90.0, 101.0}
    assert {p["frame"] for p in plans} == {"fixture", "fresh"}
    for p in plans:
        assert p["ok"] and p["trajectory_max_m"] <= 0.01 and p["q_max_diff"] <= 0.05, p
    eta0 = [p for p in plans if p["mode"] == "adaptive" and p["eta"] == 0.0]
    assert all(p["exit_block"] == [exits[0], exits[0]] for p in eta0)  # eta = 0 stops at the first exit
    assert report["summary"]["routing_agreement"] == 1.0 or report["summary"]["routing_forgiven"] > 0


def test_verify_detects_a_different_model(bundle, manifest):
    """Same config, other weights: the per-graph comparison fails for every graph that has weights."""
    from export.graphs import build_graphs
    from export.reference import load_model
    from export.verify import _fixture_graph_cases, compare_graphs, compare_text_contexts
    from runtime.bundle import load_bundle

    other = load_model("random-init:tiny:1")[0]
    loaded = load_bundle(bundle, allow_unsigned=True)
    rows = compare_graphs(loaded, build_graphs(other, with_video="video" in manifest), [_fixture_graph_cases(loaded)])
    bad = {r["graph"] for r in rows if not r["ok"]}
    assert {"image_encoder", "scorer_image", "segment_0_5", "head_5"} <= bad
    assert all("beyond atol" in r["problem"] for r in rows if not r["ok"])
    (text,) = compare_text_contexts(loaded, other)
    assert not text["ok"] and "beyond atol" in text["problem"]


def test_text_table_of_the_export_covers_every_caption_and_is_refused_when_tampered(bundle, manifest, model, tmp_path):
    from export.bundle_writer import _file_entry
    from export.text_table import model_caption_table
    from export.verify import compare_text_contexts
    from runtime.bundle import BundleError, load_bundle
    from runtime.manifest import sign
    from runtime.text import all_captions

    entry = manifest["text"]["contexts"]
    assert entry["captions"] == all_captions(manifest["model"]["config"]) and len(entry["captions"]) == 1212
    assert entry["file"] == "text/contexts.npy" and entry["shape"][0] == 1212 and entry["shape"][2] == 64
    assert manifest["text"]["encoder"] == "tiny-transformer" and manifest["text"]["tokenizer"] == "awam-words-v1"
    table = np.load(bundle / entry["file"], allow_pickle=False)
    np.testing.assert_array_equal(table, model_caption_table(model).contexts)  # exactly what the encoder gives
    assert compare_text_contexts(load_bundle(bundle, allow_unsigned=True), model)[0]["ok"]

    copy = tmp_path / "B"
    shutil.copytree(bundle, copy)
    tampered = table.copy()
    tampered[100, 0, 0] += 0.5
    np.save(copy / entry["file"], tampered)
    with pytest.raises(BundleError, match=r"text/contexts.npy: sha256 .* \(file changed\)"):
        load_bundle(copy, allow_unsigned=True)
    data = json.loads((copy / "manifest.json").read_text())  # (the module's manifest fixture is edited elsewhere)
    data["text"]["contexts"].update(_file_entry(copy, copy / entry["file"]))  # re-hashed and re-signed: loads
    (copy / "manifest.json").write_text(json.dumps(sign(data)))
    (row,) = compare_text_contexts(load_bundle(copy, allow_unsigned=True), model)  # verify catches the wrong context
    assert not row["ok"] and row["max_abs"] == pytest.approx(0.5, abs=1e-6)


def _result(exits_q, selected, trajectory_shift_m=0.0):
    from models.planner import Attempt, PlanResult

    attempts = [Attempt(e, np.full((8, 3), e + trajectory_shift_m, np.float32), np.zeros(6, np.float32), q)
                for e, q in exits_q]
    best = next(a for a in attempts if a.exit == selected)
    return PlanResult(trajectory=best.trajectory, exit_block=attempts[-1].exit, selected_exit=selected,
                      attempts=attempts)


def test_compare_plan_tolerances_and_routing_rule():
    from export.reference import PlanCase
    from export.verify import compare_plan

    trace = PlanCase("trace")
    ref = _result([(5, 40.0), (9, 60.0), (15, 50.0)], 9)
    assert compare_plan(ref, _result([(5, 40.0), (9, 60.0), (15, 50.0)], 9, 0.005), trace, 0.01, 0.05)["ok"]
    row = compare_plan(ref, _result([(5, 40.0), (9, 60.0), (15, 50.0)], 9, 0.02), trace, 0.01, 0.05)
    assert not row["ok"] and row["trajectory_max_m"] > 0.01
    row = compare_plan(ref, _result([(5, 40.0), (9, 60.1), (15, 50.0)], 9), trace, 0.01, 0.05)
    assert not row["ok"] and abs(row["q_max_diff"] - 0.1) < 1e-9
    # another exit selected: an error unless the two best Q are within the Q tolerance
    row = compare_plan(ref, _result([(5, 40.0), (9, 60.0), (15, 61.0)], 15), trace, 0.01, 2.0)
    assert not row["routing_agrees"] and not row["routing_forgiven"] and not row["ok"]
    tie = _result([(5, 40.0), (9, 60.0), (15, 59.98)], 9)
    row = compare_plan(tie, _result([(5, 40.0), (9, 60.0), (15, 60.01)], 15), trace, 0.01, 0.05)
    assert row["routing_forgiven"] and row["ok"]
    # an adaptive stop that flips because Q sits within the tolerance of eta is forgiven too
    stop = PlanCase("adaptive", eta=60.02)
    row = compare_plan(_result([(5, 40.0), (9, 60.0), (15, 50.0)], 9),
                       _result([(5, 40.0), (9, 60.03)], 9), stop, 0.01, 0.05)
    assert row["routing_forgiven"] and row["ok"]


def test_verify_without_checkpoint_uses_no_torch(bundle):
    code = ("import sys; sys.modules['torch'] = None\n"
            "from awam.cli import main\n"
            f"rc = main(['verify', {str(bundle)!r}, '--json', '--allow-unsigned'])\n"
            "assert 'torch' not in [m for m in sys.modules if sys.modules[m] is not None], 'torch imported'\n"
            "sys.exit(rc)")
    result = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    report = json.loads(result.stdout)
    assert report["ok"] and report["graphs"] and report["plans"]


def test_verify_refuses_a_tampered_bundle(bundle, tmp_path):
    copy = tmp_path / "B"
    shutil.copytree(bundle, copy)
    graph = copy / "graphs" / "head_9.onnx"
    raw = bytearray(graph.read_bytes())
    raw[len(raw) // 2] ^= 0xFF
    graph.write_bytes(bytes(raw))
    result = _awam("verify", str(copy), check=False)
    assert result.returncode == 2 and "head_9.onnx" in result.stderr and "sha256" in result.stderr


# --- the command line -----------------------------------------------------------------------------------

def test_export_refuses_a_non_bundle_directory_and_bad_arguments(tmp_path):
    (tmp_path / "notes.txt").write_text("mine")
    result = _awam("export", "--config", "tiny", "--random-init", "--seed", "0", "--out", str(tmp_path), check=False)
    assert result.returncode == 2 and "not a bundle" in result.stderr and (tmp_path / "notes.txt").exists()
    result = _awam("export", "--config", "tiny", "--out", str(tmp_path / "x"), check=False)
    assert result.returncode == 2 and "--random-init" in result.stderr
    result = _awam("export", "--checkpoint", str(tmp_path / "missing.safetensors"), "--out", str(tmp_path / "y"),
                   check=False)
    assert result.returncode == 2 and "missing.safetensors" in result.stderr
    result = _awam("verify", str(tmp_path / "nothing"), "--checkpoint", "random-init:tiny:x", check=False)
    assert result.returncode == 2 and "random-init:PRESET:SEED" in result.stderr


def test_stopping_eta_stops_strictly_inside_and_away_from_every_q():
    from export.reference import stopping_eta
    from models.planner import select_adaptive

    for qs in ([10.0, 20.0, 30.0, 40.0], [5.635, 5.640, 5.737, 5.750, 5.634, 5.660], [1.0, 9.0, 2.0, 3.0, 50.0]):
        eta = stopping_eta(qs)
        stop, _ = select_adaptive(qs, eta)
        assert 0 < stop < len(qs) - 1, (qs, eta, stop)
        assert min(abs(q - eta) for q in qs[:stop + 1]) >= 0.01
    assert stopping_eta([9.0, 5.0, 4.0]) is None  # the first exit is the best: no mid-way stop exists


def test_model_sources_checkpoint_and_random_init_agree(tmp_path, model):
    import torch

    from export.reference import ModelSourceError, load_model
    from models.checkpoint import save_checkpoint

    path = save_checkpoint(model, tmp_path / "m.safetensors")
    loaded, source = load_model(str(path))
    assert source.startswith("checkpoint ") and len(source.split()[1]) == 64
    ours = loaded.state_dict()
    assert all(torch.equal(v, ours[k]) for k, v in model.state_dict().items())
    for bad in ("random-init:tiny", "random-init:nosuch:0", str(tmp_path / "absent.safetensors")):
        with pytest.raises(ModelSourceError):
            load_model(bad)
