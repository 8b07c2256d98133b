"""`awam train --stage lora` end to end on fixture scenes, its resume, the merge against the unmerged peft model,
and `awam verify --adapter` (a merged export against the unmerged model; a wrong adapter fails, a malformed one
is refused naming the problem)."""
from __future__ import annotations

import copy
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file, save_file

from models.checkpoint import load_checkpoint, random_init_model, save_overlay_checkpoint
from models.lora import add_lora, adapter_state_dict, load_adapter, save_adapter_dir
from models.peft_adapter import CONFIG_NAME, WEIGHTS_NAME, LoraAdapter, linear_shapes
from models.safetensors_loader import CheckpointError
from models.train import DEFAULT_BASE, exit_hidden_states

pytestmark = pytest.mark.usefixtures("torch_one_thread")
ROOT = Path(__file__).resolve().parents[1]
FIXTURES = ROOT / "scenes" / "fixtures"
INIT = ROOT / "models" / "default" / "tiny-default.safetensors"


def _awam(*args, **kwargs) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "awam", *map(str, args)], cwd=ROOT, capture_output=True, text=True,
                          env={**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(ROOT)}, timeout=300, **kwargs)


@pytest.fixture(scope="module")
def lora_run(tmp_path_factory):
    """Two steps of the lora stage through the CLI (a large lr so the adapters move measurably)."""
    out = tmp_path_factory.mktemp("lora") / "l.safetensors"
    proc = _awam("train", "--stage", "lora", "--init", INIT, "--scenes", FIXTURES, "--max-scenes", 4, "--val", FIXTURES,
                 "--val-from", 8, "--max-val", 1, "--out", out, "--steps", 2, "--batch", 2, "--lr", 0.05,
                 "--final-scorer-steps", 1, "--head-sample-scenes", 1, "--threads", 1)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return out


@pytest.mark.slow
def test_lora_stage_writes_merged_checkpoint_adapter_unmerged_base_and_record(lora_run):
    stem = lora_run.with_suffix("")
    adapter_dir, unmerged_path = Path(f"{stem}.adapter"), Path(f"{stem}.unmerged.safetensors")
    assert lora_run.is_file() and unmerged_path.is_file()
    assert sorted(p.name for p in adapter_dir.iterdir()) == sorted([CONFIG_NAME, WEIGHTS_NAME])
    record = json.loads(Path(f"{stem}.json").read_text(encoding="utf-8"))[-1]
    assert record["stage"] == "lora" and record["complete"] and record["steps_done"] == 2
    assert record["train_scenes"]["count"] == 4 and record["val_scenes"]["count"] == 1
    assert record["train_config"]["rank"] == 8 and record["train_config"]["alpha"] == 16
    assert record["scorer"]["refit"] and record["torch"] == torch.__version__
    assert {"traj", "video", "loss"} <= set(record["loss_log"][-1])
    assert set(record["val_metrics"]["per_exit"]) == {"exit 5", "exit 9", "exit 15", "exit 18", "exit 22", "exit 30"}
    assert record["checkpoint_bytes"] == lora_run.stat().st_size

    init, merged, unmerged = (load_checkpoint(p).state_dict() for p in (INIT, lora_run, unmerged_path))
    adapter = LoraAdapter(adapter_dir)
    modules = adapter.check(linear_shapes(load_checkpoint(INIT).backbone))
    assert len(modules) == 30 * 2 * 4 and adapter.r == 8
    for key in init:
        module = key[len("backbone."):-len(".weight")]
        if key.startswith("backbone."):  # the base backbone is untouched; the merged one is W + alpha/r B A
            assert torch.equal(unmerged[key], init[key]), key
            if module in modules and key.endswith(".weight"):
                assert torch.allclose(merged[key], init[key] + adapter.delta(module), atol=1e-6, rtol=0), key
            else:
                assert torch.equal(merged[key], init[key]), key
        else:  # heads and scorer: trained (or refit), the same in both files
            assert torch.equal(merged[key], unmerged[key]), key
    assert not torch.equal(merged["heads.2.proj.weight"], init["heads.2.proj.weight"])
    assert not torch.equal(merged["scorer.heads.nc.2.weight"], init["scorer.heads.nc.2.weight"])


@torch.no_grad()
def test_merged_checkpoint_computes_what_the_unmerged_peft_model_computes(lora_run):
    from models.train import sample_exits, scene_features, slim
    from scenes.io import load_scene, scene_paths

    stem = lora_run.with_suffix("")
    merged = load_checkpoint(lora_run)
    unmerged = load_adapter(load_checkpoint(f"{stem}.unmerged.safetensors"), f"{stem}.adapter")
    plain = load_checkpoint(f"{stem}.unmerged.safetensors")
    scenes = [slim(load_scene(p)) for p in scene_paths(FIXTURES)[8:9]]
    feats = {name: scene_features(m, scenes) for name, m in (("merged", merged), ("unmerged", unmerged),
                                                             ("plain", plain))}
    assert float((feats["merged"].exit_hidden - feats["plain"].exit_hidden).abs().max()) > 1e-3  # the adapter matters
    assert torch.allclose(feats["merged"].exit_hidden, feats["unmerged"].exit_hidden, atol=2e-5, rtol=1e-5)
    plans = {name: sample_exits(m, feats[name], torch.arange(1)) for name, m in (("merged", merged),
                                                                                 ("unmerged", unmerged))}
    assert torch.allclose(plans["merged"], plans["unmerged"], atol=1e-4, rtol=0)


def test_resume_after_stop_gives_the_weights_of_an_uninterrupted_run(tmp_path):
    from models.lora_train import lora_data, lora_stage_config, train_lora, trainable
    from models.train import slim
    from models.video_train import video_frames
    from scenes.io import load_scene, scene_paths

    loaded = [load_scene(p) for p in scene_paths(FIXTURES)[:2]]
    frames = np.stack([video_frames(s) for s in loaded])
    cfg = lora_stage_config("tiny", steps=2, batch=2, lr=1e-2)
    run_config = {"test": True}

    base = load_checkpoint(INIT)
    data = lora_data(base, [slim(s) for s in loaded], frames)  # reads no adapted weight: shared by the runs

    def fresh():  # what a new process builds before it reads the resume point
        model = copy.deepcopy(base)
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(cfg.seed)
            add_lora(model, cfg.rank, cfg.alpha, cfg.dropout)
        return model, data

    model, data = fresh()
    log, done = train_lora(model, data, cfg, run_config=run_config, state_file=tmp_path / "a.state.pt",
                           show_progress=False)
    want = {k: v.clone() for k, v in trainable(model).items()}
    model, data = fresh()
    _, stopped = train_lora(model, data, cfg, run_config=run_config, state_file=tmp_path / "b.state.pt", stop_after=1,
                            save_every=50, show_progress=False)
    model, data = fresh()  # the resume point read back
    _, resumed = train_lora(model, data, cfg, run_config=run_config, state_file=tmp_path / "b.state.pt",
                            show_progress=False)
    got = trainable(model)
    assert (done, stopped, resumed) == (2, 1, 2)
    assert set(got) == set(want) and all(torch.equal(got[k], want[k]) for k in want)
    assert any(not torch.equal(want[k], torch.zeros_like(want[k])) for k in want if "lora_B" in k)
    with pytest.raises(ValueError, match="another config"):
        train_lora(*fresh(), cfg, run_config={"test": False}, state_file=tmp_path / "b.state.pt", show_progress=False)


def test_the_auxiliary_layout_loss_moves_the_adapters_and_resumes_exactly(tmp_path):
    from models.lora_train import lora_data, lora_stage_config, stage_config_record, train_lora, trainable
    from models.train import slim
    from models.video_train import video_frames
    from scenes.io import load_scene, scene_paths

    loaded = [load_scene(p) for p in scene_paths(FIXTURES)[:2]]
    base = load_checkpoint(INIT)
    data = lora_data(base, [slim(s) for s in loaded], np.stack([video_frames(s) for s in loaded]))
    assert data.layout.shape == (2, 24)

    def run(weight, state, stop_after=None):
        cfg = lora_stage_config("tiny", steps=2, batch=2, lr=1e-2, layout_weight=weight)
        model = copy.deepcopy(base)
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(cfg.seed)
            add_lora(model, cfg.rank, cfg.alpha, cfg.dropout)
        log, done = train_lora(model, data, cfg, run_config=stage_config_record(cfg), state_file=tmp_path / state,
                               stop_after=stop_after, show_progress=False)
        return {k: v.clone() for k, v in trainable(model).items()}, log, done

    plain, plain_log, _ = run(0.0, "plain.state.pt")
    aux, aux_log, _ = run(1.0, "aux.state.pt")
    assert np.isnan(plain_log[-1]["layout"]) and np.isfinite(aux_log[-1]["layout"]) and aux_log[-1]["layout"] > 0
    moved = [k for k in aux if "lora_" in k and not torch.equal(aux[k], plain[k])]
    assert moved, "the layout loss reached no adapter"
    _, _, stopped = run(1.0, "resumed.state.pt", stop_after=1)
    resumed, _, done = run(1.0, "resumed.state.pt")
    assert (stopped, done) == (1, 2) and all(torch.equal(resumed[k], aux[k]) for k in aux)
    assert "layout_readout.0.token.weight" in torch.load(tmp_path / "resumed.state.pt", weights_only=True)["model"]
    # a run without the loss keeps the config its resume points had before the loss existed
    assert "layout_weight" not in stage_config_record(lora_stage_config("tiny"))
    assert stage_config_record(lora_stage_config("tiny", layout_weight=0.5))["layout_weight"] == 0.5


# --------------------------------------------------------------------------------------------------------
# awam verify --adapter, on the session's random-init:tiny:0 bundle: it is the merge of (W - delta, adapter)
# --------------------------------------------------------------------------------------------------------

def _adapter(directory, seed: int):
    """A seeded adapter with non-zero B over the tiny backbone; returns the LoraAdapter read back."""
    model = random_init_model("tiny", 0)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        add_lora(model, 8, 16)
        for name, p in model.named_parameters():
            if "lora_B" in name:
                p.data.normal_(0.0, 0.05)
    save_adapter_dir(model, directory, 8, 16, 0.0)
    return LoraAdapter(directory)


@pytest.fixture(scope="module")
def unmerged_base(tmp_path_factory):
    """(checkpoint, adapter dir, wrong adapter dir): checkpoint + adapter merge to random-init:tiny:0."""
    root = tmp_path_factory.mktemp("unmerged")
    adapter = _adapter(root / "good.adapter", 1)
    _adapter(root / "wrong.adapter", 2)
    model = random_init_model("tiny", 0)
    with torch.no_grad():
        for module in adapter.check(linear_shapes(model.backbone)):
            model.backbone.get_submodule(module).weight.sub_(adapter.delta(module))
    path = save_overlay_checkpoint(model, DEFAULT_BASE, [k for k in model.state_dict() if k.startswith("backbone.")],
                                   root / "base.safetensors")
    return path, root / "good.adapter", root / "wrong.adapter"


@pytest.mark.slow
def test_verify_passes_the_merged_export_against_the_unmerged_model_and_fails_a_wrong_adapter(tiny_bundle,
                                                                                             unmerged_base):
    base, good, wrong = unmerged_base
    ok = _awam("verify", tiny_bundle, "--checkpoint", base, "--adapter", good, "--seeds", 0, "--allow-unsigned")
    assert ok.returncode == 0, ok.stdout[-3000:] + ok.stderr[-2000:]
    assert "peft adapter" in ok.stdout and "PASS" in ok.stdout
    bad = _awam("verify", tiny_bundle, "--checkpoint", base, "--adapter", wrong, "--seeds", 0, "--allow-unsigned")
    assert bad.returncode == 1 and "FAIL" in bad.stdout


@torch.no_grad()
def test_unmerged_reference_differs_from_its_base_without_the_adapter(unmerged_base):
    base, good, _ = unmerged_base
    plain = load_checkpoint(base)
    adapted = load_adapter(load_checkpoint(base), good)
    state = plain.prologue(torch.zeros(1, 3, plain.cfg.camera.height, plain.cfg.camera.width),
                           torch.randn(16, 2, 8, 16, generator=torch.Generator().manual_seed(0)),
                           torch.ones(1, plain.cfg.text.n_tokens, dtype=torch.int64))
    ref = random_init_model("tiny", 0)
    want = exit_hidden_states(ref, state)[-1]
    assert float((exit_hidden_states(plain, state)[-1] - want).abs().max()) > 1e-2
    assert torch.allclose(exit_hidden_states(adapted, state)[-1], want, atol=1e-4, rtol=1e-4)


def _edit(src: Path, dst: Path, tensors=None, config=None) -> Path:
    shutil.copytree(src, dst)
    if tensors:
        t = load_file(str(dst / WEIGHTS_NAME))
        tensors(t)
        save_file(t, str(dst / WEIGHTS_NAME))
    if config:
        c = json.loads((dst / CONFIG_NAME).read_text())
        config(c)
        (dst / CONFIG_NAME).write_text(json.dumps(c))
    return dst


def test_a_malformed_adapter_is_refused_naming_the_problem(unmerged_base, tmp_path, tiny_bundle):
    base, good, _ = unmerged_base
    key = "base_model.model.blocks.3.cross_attn.v.lora_A.weight"

    def rank4(t):
        t[key] = t[key][:4].contiguous()

    def drop(t):
        del t[key]

    def foreign(t):
        t["base_model.model.blocks.30.self_attn.q.lora_A.weight"] = torch.zeros(8, 128)

    def nan(t):
        t[key] = t[key].clone()
        t[key][0, 0] = float("nan")

    def rank_in_config(c):
        c["r"] = 4

    def dora(c):
        c["use_dora"] = True

    cases = [(dict(tensors=rank4), r"cross_attn.v.lora_A.weight' has shape \[4, 128\], expected \[8, 128\].*r = 8"),
             (dict(tensors=drop), "missing key 'base_model.model.blocks.3.cross_attn.v.lora_A.weight'"),
             (dict(tensors=foreign), "unexpected key 'base_model.model.blocks.30.self_attn.q.lora_A.weight'"),
             (dict(tensors=nan), "non-finite values in 'blocks.3.cross_attn.v.lora_A.weight'"),
             (dict(config=rank_in_config), r"has shape \[8, 128\], expected \[4, 128\].*r = 4"),
             (dict(config=dora), "use_dora = True is not supported")]
    model = random_init_model("tiny", 0)  # every check runs before the adapter is injected
    for i, (edit, message) in enumerate(cases):
        bad = _edit(good, tmp_path / f"bad{i}", **edit)
        with pytest.raises(CheckpointError, match=message) as info:
            load_adapter(model, bad)
        assert str(bad) in str(info.value)
    assert not any("lora_" in name for name, _ in model.named_parameters())
    proc = _awam("verify", tiny_bundle, "--checkpoint", base, "--adapter", tmp_path / "bad0", "--allow-unsigned")
    lines = [line for line in proc.stderr.splitlines() if "WARNING: --allow-unsigned" not in line]
    assert proc.returncode == 2 and len(lines) == 1 and "has shape [4, 128]" in lines[0], proc.stderr
