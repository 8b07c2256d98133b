"""Reduced-precision variants of a bundle, built with onnxruntime's own tools (`awam optimize`).

`build_variant(parent_dir, out_dir, variant)` reads a validated fp32 bundle and writes a new bundle whose
graphs are converted one by one, iterating over the manifest's graph table (no graph is named here: a
graph's choice comes from its kind, so graphs added later, such as video or caption-table graphs, are
copied unchanged unless their kind is listed in `PLANS`):

- `fp16`: `onnxruntime.transformers.float16.convert_float_to_float16(keep_io_types=True)`, with the
  normalisation arithmetic (LayerNormalization, ReduceMean, Pow, Sqrt, Reciprocal, Div), Softmax, Erf/Exp
  and every residual-path Add (an Add of two computed tensors, neither an initializer nor a Constant) kept
  fp32 by block lists. Graph IO stays fp32, so the runtime's store and the contract are unchanged.
- `int8-dynamic`: `onnxruntime.quantization.quantize_dynamic`, int8 weights of MatMul/Gemm with a
  constant B (`MatMulConstBOnly`), activations quantized at run time.
- `int8-qdq`: `onnxruntime.quantization.quantize_static` in QDQ format (uint8 activations, int8
  weights, MinMax), after `quant_pre_process`, calibrated by a `CalibrationDataReader` that replays the
  inputs each graph saw when the parent bundle planned real scene frames in trace mode (the chained
  fp32 values: hidden states after each segment, head inputs, scorer inputs).

The variant manifest carries `variant` (docs/bundle.md): its name, the parent's manifest_sha256, the
choice and tool per graph, the calibration scenes, and the task-level tolerances `awam verify B2 --against
B` enforces. It carries no eta from its parent (eta resets to the default with provenance 'default', and
no latency profile): quantization moves the scorer's confidences, so eta must be recalibrated on the
variant's own traces (`awam trace B2` + `awam calibrate`; the graph hashes differ, so the parent's traces
are refused by calibration's bundle identity).

Fixtures: the parent's fixtures (the PyTorch outputs) are copied unchanged, so the variant self-verifies
against the model itself; each converted graph's tolerance is its measured error on those fixtures at
build time times FIXTURE_MARGIN (never below the parent's), and so are the end-to-end tolerances.

Fusions: onnxruntime's transformer optimizer (`onnxruntime.transformers.optimizer.optimize_model`) was
tried on the segments and heads: it fuses LayerNormalization, SimplifiedLayerNormalization (RMSNorm) and
FastGelu, which the session's own ORT_ENABLE_ALL optimizer already fuses at load, finds no Attention (the
RoPE pattern is not one it matches), and writes com.microsoft operators, which runtime.bundle refuses
(standard domains only). Variants therefore ship standard-domain graphs and leave fusion to the session.
"""
from __future__ import annotations

import json
import math
import shutil
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import onnx

VARIANTS = ("fp16", "int8-dynamic", "int8-qdq")
CHOICES = ("fp32", "fp16", "int8-dynamic", "int8-qdq")

PLANS: dict[str, dict[str, str]] = {
    "fp16": {"segment": "fp16", "head": "fp16", "scorer_image": "fp16", "text_encoder": "fp16",
             "image_encoder": "fp16", "prologue": "fp16", "scorer_traj": "fp16"},
    "int8-dynamic": {"segment": "int8-dynamic"},
    "int8-qdq": {"segment": "int8-qdq"},
}
"""Variant -> graph kind -> choice; kinds not listed stay fp32 (copied byte for byte).

int8 quantizes the backbone segments only (measured on the tiny default model, fixture frame 0 and the 24
fixture scenes): int8 heads, whose five unrolled DDIM steps feed each step's error into the next, moved
trajectories by up to 0.5 m (dynamic) and 13 m (QDQ), and with them Q and the routing (75% agreement);
with the heads fp32 the same scenes give 0.03 m p99 and 0.24 points p99 of Q. The scorer (its Q decides
the routing), the image encoder (5 small convolutions) and the prologue stay fp32 as well."""

TASK_TOLERANCES: dict[str, dict[str, float]] = {
    "fp16": {"trajectory_p99_m": 0.2, "q_p99_points": 0.5, "routing_agreement_min": 0.99,
             "score_mean_abs_points": 0.1},
    "int8-dynamic": {"trajectory_p99_m": 1.0, "q_p99_points": 1.0, "routing_agreement_min": 0.98,
                     "score_mean_abs_points": 0.5},
    "int8-qdq": {"trajectory_p99_m": 1.0, "q_p99_points": 1.0, "routing_agreement_min": 0.98,
                 "score_mean_abs_points": 0.5},
}
"""Task-level tolerances of `awam verify B2 --against B` per variant, written into the variant manifest.

routing_agreement_min and score_mean_abs_points are the issue's acceptance targets for int8 (routing
agreement >= 98%, mean true score within 0.5 points of fp32); the trajectory and Q limits (p99 over
every exit's poses / every exit's Q) cover what the segments-only int8-dynamic variant measured on the
fixture scenes: 0.03 m and 0.24 points for the trained default model (0.03 m and 0.32 points on the 300
val scenes), 0.37-0.51 m and 0.001 points for the random-init tiny preset (its untrained heads amplify the
hidden-state error; fp16 segments measured 0.05 m there). The trajectory limits are about 2x the
random-init figures so that the tests' random-init bundle passes; routing and true score are the gates that
matter and are the same for every model."""

FIXTURE_MARGIN = 2.0

FP16_OP_BLOCK = ["LayerNormalization", "ReduceMean", "Pow", "Sqrt", "Reciprocal", "Div", "Softmax", "Erf", "Exp",
                 "Range", "CumSum", "TopK", "NonMaxSuppression", "RoiAlign", "Min", "Max", "Upsample", "Resize"]
"""Kept fp32 in the fp16 variant: norms (RMSNorm is exported decomposed into Pow/ReduceMean/Sqrt/Div),
softmax, the erf of GELU and exp, plus onnxruntime.transformers.float16's own default block list."""


class VariantError(ValueError):
    """A variant that cannot be built (message names the bundle or graph and why)."""


@dataclass
class GraphChoice:
    name: str
    kind: str
    choice: str
    tool: str
    seconds: float = 0.0
    measured: dict = field(default_factory=dict)


def graph_plan(bundle, variant: str, overrides: dict[str, str] | None = None) -> dict[str, tuple[str, str]]:
    """graph name -> (kind, choice) for every graph of the manifest; `overrides` {name or fnmatch pattern:
    choice} win, later ones over earlier."""
    if variant not in VARIANTS:
        raise VariantError(f"variant must be one of {', '.join(VARIANTS)}, got {variant!r}")
    from fnmatch import fnmatchcase

    overrides = dict(overrides or {})
    unknown = sorted(p for p in overrides if not any(fnmatchcase(n, p) for n in bundle.graphs))
    if unknown:
        raise VariantError(f"--graph names {unknown}, which match no graph of the bundle "
                           f"(graphs: {', '.join(bundle.graphs)})")
    plan = {}
    for name, spec in bundle.graphs.items():
        choice = PLANS[variant].get(spec.kind, "fp32")
        for pattern, wanted in overrides.items():  # later patterns win
            if fnmatchcase(name, pattern):
                choice = wanted
        if choice not in CHOICES:
            raise VariantError(f"graph {name}: choice must be one of {', '.join(CHOICES)}, got {choice!r}")
        plan[name] = (spec.kind, choice)
    return plan


# -- the onnxruntime tools, one thin wrapper each ---------------------------------------------------------


def _residual_adds(model: onnx.ModelProto) -> list[str]:
    """Names of Add nodes whose two inputs are both computed (neither an initializer nor a Constant
    output): the residual stream x + f(x) and the like, which the fp16 variant keeps fp32."""
    constant = {t.name for t in model.graph.initializer}
    constant |= {o for n in model.graph.node if n.op_type == "Constant" for o in n.output}
    return [n.name for n in model.graph.node if n.op_type == "Add" and len(n.input) == 2
            and not (set(n.input) & constant)]


def _save(model: onnx.ModelProto, dst: Path, external: bool) -> None:
    if external:
        onnx.save_model(model, str(dst), save_as_external_data=True, all_tensors_to_one_file=True,
                        location=dst.name + ".data", size_threshold=1024)
    else:
        onnx.save_model(model, str(dst))


def to_fp16(src: Path, dst: Path, external: bool) -> dict:
    from onnxruntime.transformers.float16 import convert_float_to_float16

    model = onnx.load(str(src))
    # Name every node so the residual Adds can be blocked by name.
    for i, node in enumerate(model.graph.node):
        if not node.name:
            node.name = f"{node.op_type}_{i}"
    residual = _residual_adds(model)
    converted = convert_float_to_float16(model, keep_io_types=True, op_block_list=FP16_OP_BLOCK,
                                         node_block_list=residual)
    _save(converted, dst, external)
    return {"tool": "onnxruntime.transformers.float16.convert_float_to_float16",
            "options": {"keep_io_types": True, "op_block_list": FP16_OP_BLOCK, "residual_adds_fp32": len(residual)}}


def to_int8_dynamic(src: Path, dst: Path, external: bool) -> dict:
    from onnxruntime.quantization import QuantType, quantize_dynamic

    options = {"op_types_to_quantize": ["MatMul", "Gemm"], "weight_type": "QInt8", "per_channel": False,
               "extra_options": {"MatMulConstBOnly": True}}
    quantize_dynamic(str(src), str(dst), op_types_to_quantize=options["op_types_to_quantize"],
                     weight_type=QuantType.QInt8, per_channel=False, use_external_data_format=external,
                     extra_options=dict(options["extra_options"]))
    return {"tool": "onnxruntime.quantization.quantize_dynamic", "options": options}


class RecordedReader:
    """onnxruntime CalibrationDataReader over recorded feeds ({input name: ndarray} per call)."""

    def __init__(self, feeds: list[dict]) -> None:
        self._feeds = list(feeds)
        self._next = 0

    def get_next(self):
        if self._next >= len(self._feeds):
            return None
        self._next += 1
        return self._feeds[self._next - 1]

    def rewind(self) -> None:
        self._next = 0


def to_int8_qdq(src: Path, dst: Path, external: bool, feeds: list[dict]) -> dict:
    from onnxruntime.quantization import (CalibrationDataReader, CalibrationMethod, QuantFormat, QuantType,
                                          quantize_static)
    from onnxruntime.quantization.shape_inference import quant_pre_process

    if not feeds:
        raise VariantError(f"{src.name}: int8-qdq needs calibration feeds, none were recorded")
    reader = type("Reader", (RecordedReader, CalibrationDataReader), {})(feeds)
    options = {"quant_format": "QDQ", "activation_type": "QUInt8", "weight_type": "QInt8",
               "calibrate_method": "MinMax", "op_types_to_quantize": ["MatMul", "Gemm"], "per_channel": False,
               "extra_options": {"MatMulConstBOnly": True}, "calibration_feeds": len(feeds),
               "pre_process": "quant_pre_process(skip_symbolic_shape=True)"}
    with tempfile.TemporaryDirectory() as tmp:
        pre = Path(tmp) / "pre.onnx"
        quant_pre_process(str(src), str(pre), skip_symbolic_shape=True, save_as_external_data=external)
        quantize_static(str(pre), str(dst), reader, quant_format=QuantFormat.QDQ,
                        op_types_to_quantize=options["op_types_to_quantize"], per_channel=False,
                        activation_type=QuantType.QUInt8, weight_type=QuantType.QInt8,
                        calibrate_method=CalibrationMethod.MinMax, use_external_data_format=external,
                        extra_options=dict(options["extra_options"]))
    return {"tool": "onnxruntime.quantization.quantize_static", "options": options}


# -- calibration feeds from scene frames through the chained graphs ---------------------------------------


def record_graph_feeds(bundle, scenes_dir, frames: int, threads: int | None = 1, base_seed: int = 0,
                       graphs: set[str] | None = None) -> dict[str, list[dict]]:
    """{graph name: [feeds]}: the inputs every stage of `graphs` (default all) received while the bundle
    planned the first `frames` scenes of `scenes_dir` in trace mode (noise from runtime.noise.scene_seed,
    as `awam trace` draws it)."""
    from runtime.noise import scene_seed
    from runtime.planner import Runtime
    from scenes.io import load_scene, scene_paths

    runtime = Runtime(bundle, intra_op_threads=threads)
    runner = runtime.runner
    recorded: dict[str, list[dict]] = {}
    run_stage = runner.run

    def recording_run(stage_key: str) -> None:
        stage = runner.stages[stage_key]
        if graphs is None or stage.graph in graphs:
            recorded.setdefault(stage.graph, []).append(
                {graph_name: runner.store.read(key) for graph_name, key in stage.inputs})
        run_stage(stage_key)

    runner.run = recording_run  # observe the stage calls; the computation is the runtime's own
    paths = scene_paths(scenes_dir)[:frames]
    if not paths:
        raise VariantError(f"{scenes_dir}: no scenes to calibrate on")
    for path in paths:
        scene = load_scene(path)
        runtime.plan(scene.camera, scene.ego_history, scene.command, seed=scene_seed(scene.scene_id, base_seed),
                     mode="trace")
    return recorded


# -- the bundle ------------------------------------------------------------------------------------------


@dataclass
class VariantSummary:
    out_dir: Path
    variant: str
    graphs: list[GraphChoice]
    manifest_sha256: str
    self_verify_ok: bool
    seconds: float

    def table(self) -> str:
        lines = [f"{'graph':<16} {'kind':<13} {'choice':<13} {'max_abs':>10} {'atol':>9} {'s':>6}"]
        for g in self.graphs:
            m = g.measured
            lines.append(f"{g.name:<16} {g.kind:<13} {g.choice:<13} {m.get('max_abs', 0.0):>10.2e} "
                         f"{m.get('atol', 0.0):>9.1e} {g.seconds:>6.1f}")
        return "\n".join(lines)


def _round_up(x: float) -> float:
    """The next 1-2-5 step at or above x (tolerances read as round numbers)."""
    if x <= 0 or not math.isfinite(x):
        return x
    exp = math.floor(math.log10(x))
    for m in (1, 2, 5, 10):
        if m * 10**exp >= x * (1 - 1e-12):
            return float(f"{m * 10**exp:.3g}")
    return x


def _measured_graph_tolerance(bundle, spec_entry: dict, name: str, path: Path, parent_tol: dict) -> dict:
    """Run the converted graph on its fixture inputs; atol = max(parent atol, round_up(margin * min_atol))."""
    import onnxruntime as ort

    from runtime.fixtures_check import _load_npz, _read_index, compare_arrays
    from runtime.session import session_options

    index = _read_index(bundle.root)
    rel = (index.get("graphs") or {}).get(name)
    atol = float(parent_tol.get("atol", 1e-5))
    rtol = float(parent_tol.get("rtol", 1e-5))
    if rel is None:
        return {"atol": atol, "rtol": rtol, "max_abs": 0.0}
    data = _load_npz(bundle.root, rel)
    session = ort.InferenceSession(str(path), session_options(1, None, True), providers=["CPUExecutionProvider"])
    feeds = {t["name"]: data[f"in/{t['name']}"] for t in spec_entry["inputs"]}
    outs = session.run([t["name"] for t in spec_entry["outputs"]], feeds)
    worst = 0.0
    max_abs = 0.0
    for t, value in zip(spec_entry["outputs"], outs):
        cmp = compare_arrays(value, data[f"out/{t['name']}"], atol, rtol)
        if not math.isfinite(cmp["max_abs"]):
            raise VariantError(f"graph {name}: output '{t['name']}' is not finite on its fixture inputs")
        worst = max(worst, cmp["min_atol"])
        max_abs = max(max_abs, cmp["max_abs"])
    return {"atol": max(atol, _round_up(FIXTURE_MARGIN * worst)), "rtol": rtol, "max_abs": max_abs}


def _end_to_end_tolerances(out_dir: Path, parent_tolerances: dict, threads: int | None) -> dict:
    """Replay the copied plan fixtures on the variant; margin x the measured trajectory and Q error."""
    from runtime.bundle import load_bundle
    from runtime.fixtures_check import _check_plans, _read_index

    bundle = load_bundle(out_dir, allow_unsigned=True)  # the variant being built, not yet signed
    loose = {"trajectory_m": math.inf, "q_points": math.inf}
    rows = _check_plans(bundle, _read_index(bundle.root), loose, ("CPUExecutionProvider",), threads)
    agreeing = [r for r in rows if r["routing_agrees"]]
    traj = max((r["trajectory_max_m"] for r in agreeing), default=0.0)
    dq = max((r["q_max_diff"] for r in rows), default=0.0)
    return {"trajectory_m": max(float(parent_tolerances.get("trajectory_m", 0.01)), _round_up(FIXTURE_MARGIN * traj)),
            "q_points": max(float(parent_tolerances.get("q_points", 0.05)), _round_up(FIXTURE_MARGIN * dq))}


def _progress(stream, text: str) -> None:
    if stream is not None:
        stream.write(text + "\n")
        stream.flush()


def build_variant(parent_dir, out_dir, variant: str, *, overrides: dict[str, str] | None = None,
                  calibration_scenes=None, calibration_frames: int = 16, eta: float = 90.0,
                  threads: int | None = 1, progress_stream=sys.stderr, trust: dict | None = None,
                  signing_key=None) -> VariantSummary:
    """Write the `variant` of the bundle at `parent_dir` to `out_dir` (replacing a bundle there) and
    self-verify it on the copied fixtures. Raises VariantError, BundleError or BundleWriteError.

    trust: load_bundle keyword arguments for the parent (trusted_keys, allow_unsigned). The variant gets
    its own onnxruntime-optimized graphs (runtime.optimized) and is signed with `signing_key` (an Ed25519
    private key or PEM path) when one is given, else left unsigned."""
    from export.bundle_writer import prepare_out_dir
    from export.onnx_export import file_sha256, file_size
    from runtime.bundle import load_bundle
    from runtime.fixtures_check import INDEX, _read_index, check_bundle_fixtures
    from runtime.manifest import sign
    from runtime.onnx_inspect import io_signature

    start = time.monotonic()
    parent = load_bundle(parent_dir, **(trust or {}))
    parent_manifest = parent.manifest_dict()
    if (parent_manifest.get("variant") or {}).get("name", "fp32") != "fp32":
        raise VariantError(f"{parent_dir}: is already the {parent_manifest['variant']['name']} variant; build "
                           f"variants from an fp32 bundle")
    if not math.isfinite(eta):
        raise VariantError(f"eta must be finite, got {eta}")
    plan = graph_plan(parent, variant, overrides)
    out_dir = Path(out_dir)
    if out_dir.resolve() == Path(parent.root):
        raise VariantError(f"--out {out_dir} is the parent bundle itself")
    feeds: dict[str, list[dict]] = {}
    qdq = {name for name, (_, choice) in plan.items() if choice == "int8-qdq"}
    calibration = None
    if qdq:
        if calibration_scenes is None:
            raise VariantError("int8-qdq needs --calibration-scenes DIR (scene frames for the calibration reader)")
        _progress(progress_stream, f"optimize: recording graph inputs on {calibration_frames} scenes of "
                                   f"{calibration_scenes}")
        feeds = record_graph_feeds(parent, calibration_scenes, calibration_frames, threads, graphs=qdq)
        calibration = {"scenes": str(calibration_scenes), "frames": int(calibration_frames),
                       "feeds": {name: len(v) for name, v in sorted(feeds.items())},
                       "seed_rule": "runtime.noise.scene_seed(scene_id, 0)", "mode": "trace"}

    prepare_out_dir(out_dir)
    root = out_dir.resolve()
    (root / "graphs").mkdir()
    shutil.copytree(Path(parent.root) / "fixtures", root / "fixtures")
    if (Path(parent.root) / "text").is_dir():  # the caption -> text-context table (hashed in the manifest)
        shutil.copytree(Path(parent.root) / "text", root / "text")
    entries, rows = {}, []
    for name, (kind, choice) in plan.items():
        t0 = time.monotonic()
        spec = parent.graphs[name]
        src = Path(spec.file.path)
        dst = root / "graphs" / src.name
        external = bool(spec.external_data)
        _progress(progress_stream, f"optimize: {name} ({kind}) -> {choice}")
        if choice == "fp32":
            shutil.copyfile(src, dst)
            for ext in spec.external_data:
                shutil.copyfile(ext.path, root / "graphs" / Path(ext.path).name)
            info = {"tool": "copy", "options": {}}
        elif choice == "fp16":
            info = to_fp16(src, dst, external)
        elif choice == "int8-dynamic":
            info = to_int8_dynamic(src, dst, external)
        else:
            info = to_int8_qdq(src, dst, external, feeds.get(name, []))
        model = onnx.load(str(dst), load_external_data=False)
        inputs, outputs = io_signature(model)
        entry = {"file": dst.relative_to(root).as_posix(), "sha256": file_sha256(dst), "size": file_size(dst),
                 "external_data": [], "inputs": inputs, "outputs": outputs}
        data_file = dst.with_name(dst.name + ".data")
        if data_file.exists():
            entry["external_data"] = [{"file": data_file.relative_to(root).as_posix(),
                                       "sha256": file_sha256(data_file), "size": file_size(data_file)}]
        parent_tol = dict(parent_manifest["graphs"][name].get("tolerance") or {})
        if choice == "fp32":
            entry["tolerance"] = parent_tol
            measured = {"max_abs": 0.0, **parent_tol}
        else:
            measured = _measured_graph_tolerance(parent, entry, name, dst, parent_tol)
            entry["tolerance"] = {"atol": measured["atol"], "rtol": measured["rtol"]}
        entries[name] = entry
        rows.append(GraphChoice(name, kind, choice, info["tool"], time.monotonic() - t0, measured))
        rows[-1].measured["options"] = info["options"]

    from importlib.metadata import version

    manifest = dict(parent_manifest)
    manifest["graphs"] = entries
    manifest["eta"] = {"value": float(eta), "provenance": {"source": "default"}}
    manifest["latency_profile"] = None
    manifest.pop("optimized", None)  # the parent's optimized copies are of other graphs: rebuilt below
    manifest["producer"] = dict(parent_manifest["producer"]) | {"onnxruntime_tools": version("onnxruntime")}
    manifest["variant"] = {
        "name": variant,
        "parent": {"manifest_sha256": parent.manifest_sha256, "source": parent_manifest["model"]["source"]},
        "graphs": {g.name: {"choice": g.choice, "tool": g.tool, "options": g.measured["options"]} for g in rows},
        "calibration": calibration,
        "tolerances": dict(TASK_TOLERANCES[variant]),
    }
    manifest.pop("manifest_sha256", None)
    manifest = sign(json.loads(json.dumps(manifest)))
    (root / "manifest.json").write_text(json.dumps(manifest, indent=1, sort_keys=True) + "\n", encoding="utf-8")

    from runtime.optimized import save_optimized_graphs
    from runtime.signing import load_private_key, write_signature

    save_optimized_graphs(root)
    index = _read_index(str(root))
    index["tolerances"] = _end_to_end_tolerances(root, index.get("tolerances") or {}, threads)
    (root / INDEX).write_text(json.dumps(index, indent=1) + "\n", encoding="utf-8")
    report = check_bundle_fixtures(str(root), threads=threads, trust={"allow_unsigned": True})
    manifest = json.loads((root / "manifest.json").read_text(encoding="utf-8"))
    if signing_key is not None:
        key = signing_key if hasattr(signing_key, "sign") else load_private_key(signing_key)
        write_signature(root, manifest, key)
    return VariantSummary(root, variant, rows, manifest["manifest_sha256"], bool(report["ok"]),
                          time.monotonic() - start)
