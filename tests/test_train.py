"""Training recipe and overlay checkpoints: round trip, refusals, a few real steps on fixture scenes, and the
committed default checkpoint (loaded, not exported: the lead's demo test exports it)."""
from __future__ import annotations

import dataclasses

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file, save_file

from models.checkpoint import (CheckpointError, load_checkpoint, random_init_model, read_header_metadata,
                               save_overlay_checkpoint)
from models.default import default_checkpoint_path, default_record_path
from models.train import (DEFAULT_BASE, ScorerPool, TrainConfig, actor_loss, evaluate_components, perturbations,
                          scene_features, scorer_loss, slim, train, trainable_keys)
from scenes.io import load_scene, scene_paths

ROOT = Path(__file__).resolve().parents[1]
FIXTURES = ROOT / "scenes" / "fixtures"


@pytest.fixture(scope="module")
def base():
    torch.set_num_threads(1)
    return random_init_model("tiny", 0)


@pytest.fixture(scope="module")
def overlay(base, tmp_path_factory):
    """The base with its trainable tensors shifted, saved as an overlay."""
    model = random_init_model("tiny", 0)
    with torch.no_grad():
        for name, p in model.named_parameters():
            if name.startswith(("heads.", "scorer.traj_mlp.", "scorer.heads.")):
                p.add_(0.25)
    path = save_overlay_checkpoint(model, DEFAULT_BASE, trainable_keys(model),
                                   tmp_path_factory.mktemp("overlay") / "o.safetensors")
    return model, path


def _rewrite(src, dst, edit_tensors=None, edit_metadata=None):
    tensors = load_file(str(src))
    metadata = dict(read_header_metadata(src)[2])
    if edit_tensors:
        edit_tensors(tensors)
    if edit_metadata:
        edit_metadata(metadata)
    save_file(tensors, str(dst), metadata=metadata)
    return dst


def test_random_init_is_the_export_construction(base):
    from export.reference import load_model
    exported, source = load_model(DEFAULT_BASE)
    assert source == DEFAULT_BASE
    ref, got = exported.state_dict(), base.state_dict()
    assert list(ref) == list(got) and all(torch.equal(ref[k], got[k]) for k in ref)


def test_overlay_round_trip_holds_only_trained_tensors(overlay, base):
    model, path = overlay
    cfg, table, metadata = read_header_metadata(path)
    assert metadata["base"] == DEFAULT_BASE and len(metadata["base_sha256"]) == 64
    assert set(table) == set(trainable_keys(model))
    assert not any(k.startswith(("backbone.", "image_encoder.", "text_encoder.", "scorer.encoder.")) for k in table)
    loaded = load_checkpoint(path)
    assert not loaded.training
    ref, got, b = model.state_dict(), loaded.state_dict(), base.state_dict()
    assert list(ref) == list(got) and all(torch.equal(ref[k], got[k]) for k in ref)
    assert not torch.equal(got["heads.3.proj.weight"], b["heads.3.proj.weight"])


def test_overlay_refuses_other_base_foreign_keys_and_bad_tensors(overlay, tmp_path):
    _, path = overlay
    key = "heads.1.proj.weight"

    def other_hash(m):
        m["base_sha256"] = "0" * 64

    def other_seed(m):
        m["base"] = "random-init:tiny:1"

    def bad_spec(m):
        m["base"] = "random-init:tiny:x"

    def foreign(t):
        t["heads.6.proj.weight"] = torch.zeros(2, 2)

    def reshape(t):
        t[key] = t[key][:, :-1].contiguous()

    def half(t):
        t[key] = t[key].half()

    cases = [(dict(edit_metadata=other_hash), "rebuilt base random-init:tiny:0 has sha256"),
             (dict(edit_metadata=other_seed), "rebuilt base random-init:tiny:1 has sha256"),
             (dict(edit_metadata=bad_spec), "expected random-init:PRESET:SEED"),
             (dict(edit_tensors=foreign), "unexpected tensor.*heads.6.proj.weight"),
             (dict(edit_tensors=reshape), "heads.1.proj.weight' has shape"),
             (dict(edit_tensors=half), "dtype F16, expected F32")]
    for i, (edit, message) in enumerate(cases):
        bad = _rewrite(path, tmp_path / f"bad{i}.safetensors", **edit)
        with pytest.raises(CheckpointError, match=message) as info:
            load_checkpoint(bad)
        assert str(bad) in str(info.value)


def test_save_overlay_refuses_a_model_that_left_its_base(base, tmp_path):
    model = random_init_model("tiny", 0)
    with torch.no_grad():
        next(model.backbone.parameters()).add_(1.0)
    with pytest.raises(ValueError, match="differ from the base"):
        save_overlay_checkpoint(model, DEFAULT_BASE, trainable_keys(model), tmp_path / "x.safetensors")
    with pytest.raises(ValueError, match="not in the model"):
        save_overlay_checkpoint(base, DEFAULT_BASE, ["heads.9.proj.weight"], tmp_path / "y.safetensors")


def test_a_few_training_steps_reduce_the_losses_and_touch_only_trainable_tensors():
    torch.set_num_threads(1)
    scenes = [slim(load_scene(p)) for p in scene_paths(FIXTURES)[:4]]
    model = random_init_model("tiny", 0)
    before_state = {k: v.clone() for k, v in model.state_dict().items()}
    feats = scene_features(model, scenes)
    assert feats.exit_hidden.shape[:2] == (4, len(model.cfg.exits))
    idx = torch.arange(4).repeat(4)

    def fixed_loss():
        with torch.no_grad():
            return float(actor_loss(model, feats, idx, torch.Generator().manual_seed(123)).sum())

    pool = ScorerPool()  # a fixed held set of evaluator-scored candidates: per-step batch losses are noisy
    rng = np.random.default_rng(7)
    for i, scene in enumerate(scenes):
        candidates = perturbations(scene, rng)
        pool.add(i, candidates, evaluate_components(scene, candidates)[0])
    held = pool.tensors()

    def fixed_scorer_loss():
        with torch.no_grad():
            return float(scorer_loss(model, feats, held, torch.arange(len(held[0]))))

    before, before_scorer = fixed_loss(), fixed_scorer_loss()
    train(model, feats, scenes, TrainConfig(steps=15, batch=8, lr=2e-3, head_sample_points=1,
                                            head_sample_scenes=2, final_scorer_steps=5))
    after, after_scorer = fixed_loss(), fixed_scorer_loss()
    assert after < 0.8 * before, (before, after)
    assert after_scorer < before_scorer, (before_scorer, after_scorer)
    state = model.state_dict()
    trained = set(trainable_keys(model))
    changed = {k for k in state if not torch.equal(state[k], before_state[k])}
    assert changed and changed <= trained
    assert any(k.startswith("scorer.heads.") for k in changed) and any(k.startswith("heads.5.") for k in changed)


def test_committed_default_checkpoint_loads_and_is_small():
    path = default_checkpoint_path()
    assert path.is_file(), f"{path} is missing"
    assert path.stat().st_size < 48 * 2**20  # a few tens of MB at most in the repository
    _, table, metadata = read_header_metadata(path)
    # tiny-road (heads with the camera-informed road prior) with the scorer's two EP readings blended
    assert metadata["base"] == "random-init:tiny-road-ep-blend:0"
    model = load_checkpoint(path)
    assert model.cfg.name == "tiny-road-ep-blend" and set(table) <= set(model.state_dict())
    # the trained world model (backbone, text and image encoders) and the planner trained on it
    for prefix in ("backbone.blocks.29.", "text_encoder.", "image_encoder.decoder.", "heads.5.", "scorer.heads."):
        assert any(k.startswith(prefix) for k in table), prefix
    record = json.loads(default_record_path().read_text(encoding="utf-8"))
    assert record["stage"] == "heads" and record["base"] == "random-init:tiny-road:0" and record["preset"] == "tiny-road"
    assert set(record["val_metrics"]["per_exit"]) == {f"exit {l}" for l in model.cfg.exits}
    # the world model's stages, the decoder fine-tune last (their own record)
    world = json.loads((path.parent / "world-model.json").read_text(encoding="utf-8"))
    assert world[-1]["train_config"]["decoder_only"] and world[-1]["stage"] == "autoencoder"
    # then two runs of RL on the heads, the second from the first's output (their own records)
    rl = [json.loads((path.parent / name).read_text(encoding="utf-8")) for name in ("grpo.json", "grpo-2.json")]
    for run in rl:
        assert run["stage"] == "grpo" and run["train_config"]["steps"] == 400 and run["train_config"]["group"] == 8
        assert set(run["val_metrics"]["per_exit"]) == set(run["val_metrics_before_grpo"]["per_exit"])
    assert rl[1]["val_metrics_before_grpo"] == rl[0]["val_metrics"]
    # last, the scorer refit with its ViT trained on the RL heads' plans: the ViT is in the file; the heads
    # stage carried the scorer in, so the refit replaced tensors and the file is the RL file's size
    vit = json.loads((path.parent / "scorer-vit.json").read_text(encoding="utf-8"))
    assert vit["stage"] == "scorer" and vit["scorer"]["train_encoder"] and vit["scorer"]["steps"] == 3000
    assert any(k.startswith("scorer.encoder.blocks.") for k in table)
    assert rl[1]["checkpoint_bytes"] == vit["checkpoint_bytes"]
    # then a ratio-form refit of that file (its own ViT), and the two scorers composed by `awam blend`: the
    # branch holds the ratio refit's ViT, trajectory MLP and EP head
    ratio = json.loads((path.parent / "scorer-ratio.json").read_text(encoding="utf-8"))
    assert ratio["stage"] == "scorer" and ratio["preset"] == "tiny-road-ep-ratio" and ratio["scorer"]["ep_form"] == "ratio"
    assert ratio["scorer"]["train_encoder"] and ratio["scorer"]["steps"] == 1500
    blend = json.loads((path.parent / "blend.json").read_text(encoding="utf-8"))
    assert blend["stage"] == "blend" and blend["base"] == metadata["base"] and blend["blend_ratio_weight"] == 0.5
    assert blend["checkpoint_bytes"] == path.stat().st_size
    assert any(k.startswith("scorer.ratio_branch.encoder.blocks.") for k in table)


def test_cli_refuses_bad_input_before_training(tmp_path):
    cmd = [sys.executable, "-m", "awam", "train", "--scenes", str(FIXTURES), "--val", str(FIXTURES)]
    bad_out = subprocess.run(cmd + ["--out", str(tmp_path / "model.pt")], capture_output=True, text=True, cwd=ROOT)
    assert bad_out.returncode == 2 and ".safetensors" in bad_out.stderr
    bad_steps = subprocess.run(cmd + ["--out", str(tmp_path / "m.safetensors"), "--steps", "0"],
                               capture_output=True, text=True, cwd=ROOT)
    assert bad_steps.returncode == 2 and "--steps must be >= 1" in bad_steps.stderr
    for extra in (["--preset", "tiny-road"], ["--stage", "eval", "--init", "x.safetensors", "--preset", "tiny-road"]):
        bad_preset = subprocess.run(cmd + ["--out", str(tmp_path / "m.safetensors")] + extra,
                                    capture_output=True, text=True, cwd=ROOT)
        assert bad_preset.returncode == 2 and "--preset belongs to --stage heads or scorer with --init" in bad_preset.stderr
    wrong_preset = subprocess.run(cmd + ["--out", str(tmp_path / "m.safetensors"), "--init", str(default_checkpoint_path()),
                                         "--preset", "wan2.2-ti2v-5b"], capture_output=True, text=True, cwd=ROOT)
    assert wrong_preset.returncode == 2 and "in backbone, camera" in wrong_preset.stderr
    assert "load train" not in wrong_preset.stderr  # refused from the headers, before any scene is read
    plan_seed_in_training = subprocess.run(cmd + ["--out", str(tmp_path / "m.safetensors"), "--plan-seed", "1"],
                                           capture_output=True, text=True, cwd=ROOT)
    assert plan_seed_in_training.returncode == 2
    assert "--plan-seed belongs to --stage eval" in plan_seed_in_training.stderr
    assert not (tmp_path / "m.safetensors").exists()


def test_heads_ema_writes_the_average_of_the_step_weights_and_resumes(tmp_path):
    """ema_decay d: the written heads are e_k = d e_(k-1) + (1 - d) w_k over the live weights w_k after each
    step (e_0 the init), the live weights being those of a run without the average; a paused and resumed
    run writes the same average."""
    from models.train import TrainingPaused, train

    torch.set_num_threads(1)
    scenes = [slim(load_scene(p)) for p in scene_paths(FIXTURES)[:2]]
    feats = scene_features(random_init_model("tiny", 0), scenes)
    tc = TrainConfig(steps=4, batch=4, lr=2e-3, head_sample_points=2, head_sample_scenes=1, final_scorer_steps=1)
    live = []
    for k in range(1, tc.steps + 1):
        model = random_init_model("tiny", 0)
        if k < tc.steps:
            with pytest.raises(TrainingPaused):
                train(model, feats, scenes, tc, stop_after=k)
        else:
            train(model, feats, scenes, tc)
        live.append({n: p.detach().clone() for n, p in model.heads.named_parameters()})
    d = 0.5
    expected = {n: p.detach().clone() for n, p in random_init_model("tiny", 0).heads.named_parameters()}
    for w in live:
        expected = {n: d * e + (1 - d) * w[n] for n, e in expected.items()}
    averaged = random_init_model("tiny", 0)
    train(averaged, feats, scenes, dataclasses.replace(tc, ema_decay=d))
    got = dict(averaged.heads.named_parameters())
    assert any(not torch.equal(expected[n], live[-1][n]) for n in expected)  # the average is not the last weights
    for n in expected:
        torch.testing.assert_close(got[n], expected[n], rtol=1e-5, atol=1e-6)

    state = tmp_path / "e.state.pt"
    with pytest.raises(TrainingPaused):
        train(random_init_model("tiny", 0), feats, scenes, dataclasses.replace(tc, ema_decay=d), state_file=state,
              save_every=1, stop_after=2)
    resumed = random_init_model("tiny", 0)
    train(resumed, feats, scenes, dataclasses.replace(tc, ema_decay=d), state_file=state, save_every=1)
    for n, p in resumed.state_dict().items():
        assert torch.equal(p, averaged.state_dict()[n]), n
    with pytest.raises(ValueError, match="ema_decay"):
        TrainConfig(ema_decay=1.0)


def test_heads_training_resumed_from_its_state_gives_the_weights_of_an_uninterrupted_run(tmp_path):
    """A killed heads stage continues where its last resume point left it (scorer pool, both optimizers,
    the generator), bit for bit on one thread; a resume point of another config is refused."""
    from models.train import TrainingPaused, train
    from models.train_state import TrainStateError

    torch.set_num_threads(1)
    scenes = [slim(load_scene(p)) for p in scene_paths(FIXTURES)[:2]]
    feats = scene_features(random_init_model("tiny", 0), scenes)
    tc = TrainConfig(steps=6, batch=4, lr=2e-3, head_sample_points=2, head_sample_scenes=1, final_scorer_steps=2,
                     feature_noise=1.0)
    straight = random_init_model("tiny", 0)
    log_a = train(straight, feats, scenes, tc)
    state = tmp_path / "h.safetensors.state.pt"
    with pytest.raises(TrainingPaused):  # stops after step 4: one pool growth (step 3) is in the resume point
        train(random_init_model("tiny", 0), feats, scenes, tc, state_file=state, save_every=2, stop_after=4,
              resume_key="k")
    assert state.is_file()
    resumed = random_init_model("tiny", 0)  # a new process: only the resume point carries the progress
    phases = []
    log_b = train(resumed, feats, scenes, tc, on_phase=phases.append, state_file=state, save_every=2, resume_key="k")
    assert phases == [f"resumed at step 4 from {state}"]  # not a fresh run that happens to match
    a, b = straight.state_dict(), resumed.state_dict()
    init = random_init_model("tiny", 0).state_dict()
    changed = [k for k in a if not torch.equal(a[k], init[k])]
    assert any(k.startswith("heads.") for k in changed) and any(k.startswith("scorer.heads.") for k in changed)
    for name in a:
        assert torch.equal(a[name], b[name]), name
    assert [e.step for e in log_a] == [e.step for e in log_b] and log_a[-1].scorer_loss == log_b[-1].scorer_loss
    with pytest.raises(TrainStateError, match="another config"):
        train(random_init_model("tiny", 0), feats, scenes, tc, state_file=state, resume_key="other scenes")


def test_scorer_stage_refits_only_the_scorer_trajectory_part(tmp_path):
    """awam train --stage scorer: the written overlay keeps every tensor --init carried bit for bit except
    scorer.traj_mlp.* / scorer.heads.*, which move; the record names the refit; an init without heads is
    refused before any work."""
    init = default_checkpoint_path()
    out = tmp_path / "s.safetensors"
    cmd = [sys.executable, "-m", "awam", "train", "--stage", "scorer", "--scenes", str(FIXTURES), "--max-scenes", "3",
           "--val", str(FIXTURES), "--val-from", "8", "--max-val", "1", "--head-sample-scenes", "2",
           "--final-scorer-steps", "2", "--ego-mlp-steps", "5", "--threads", "1"]
    proc = subprocess.run(cmd + ["--init", str(init), "--out", str(out)], capture_output=True, text=True, cwd=ROOT,
                          timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    before, after = load_file(str(init)), load_file(str(out))
    assert set(before) == set(after)
    moved = sorted(k for k in before if not torch.equal(before[k], after[k]))
    assert moved and all(k.startswith(("scorer.traj_mlp.", "scorer.heads.")) for k in moved)
    record = json.loads(out.with_suffix(".json").read_text(encoding="utf-8"))
    assert record["stage"] == "scorer" and record["scorer"]["refit"] and record["scorer"]["scenes"] == 2
    assert record["scorer"]["steps"] == 2 and "exit 30" in record["val_metrics"]["per_exit"]

    no_heads = ROOT / "models" / "default" / "world-autoencoder.safetensors"
    refused = subprocess.run(cmd + ["--init", str(no_heads), "--out", str(tmp_path / "n.safetensors")],
                             capture_output=True, text=True, cwd=ROOT, timeout=600)
    assert refused.returncode == 2 and "holds no trained heads" in refused.stderr
    assert not (tmp_path / "n.safetensors").exists()


def test_scorer_component_weights_weigh_the_refit_bce_and_belong_to_its_resume_identity(tmp_path):
    """--scorer-component-weight's loss: the per-component BCE weighted by weights scaled to mean 1 (plain
    BCE without them); the refit records the full weight table, and a resume point written under one table
    refuses another; bad tables are refused by name."""
    from models.config import COMPONENTS
    from models.scorer_fit import refit_scorer
    from models.train import component_weight_vector, scorer_bce
    from models.train_state import TrainStateError

    w = component_weight_vector({"ep": 7.0})
    assert w.mean().item() == pytest.approx(1.0) and w[COMPONENTS.index("ep")] == pytest.approx(7 * w[0])
    assert component_weight_vector(None) is None and component_weight_vector({}) is None
    gen = torch.Generator().manual_seed(0)
    logits, target = torch.randn(5, 6, generator=gen), torch.rand(5, 6, generator=gen)
    log_sigmoid = torch.nn.functional.logsigmoid
    per_element = -(target * log_sigmoid(logits) + (1 - target) * log_sigmoid(-logits))
    assert scorer_bce(logits, target, w).item() == pytest.approx((per_element * w).mean().item(), rel=1e-5)
    assert scorer_bce(logits, target).item() == pytest.approx(per_element.mean().item(), rel=1e-5)
    for bad, message in (({"speed": 2.0}, "unknown component"), ({"ep": 0.0}, "finite and > 0"),
                         ({"ep": float("inf")}, "finite and > 0")):
        with pytest.raises(ValueError, match=message):
            component_weight_vector(bad)

    scenes = [slim(load_scene(p)) for p in scene_paths(FIXTURES)[:2]]
    state = tmp_path / "refit.state.pt"
    part = refit_scorer(load_checkpoint(default_checkpoint_path()), scenes, 3, 0, state_file=state, save_every=1,
                        stop_after=1, component_weights={"ep": 5.0})
    assert part["steps_done"] == 1 and part["component_weights"] == {n: (5.0 if n == "ep" else 1.0) for n in COMPONENTS}
    with pytest.raises(TrainStateError, match="another config"):
        refit_scorer(load_checkpoint(default_checkpoint_path()), scenes, 3, 0, state_file=state,
                     component_weights={"ep": 2.0})


def test_scorer_stage_trains_the_vit_with_train_scorer_encoder(tmp_path):
    """--train-scorer-encoder: scorer.encoder.* moves too (and only the scorer moves); the val table is
    computed on the trained ViT's image features, not on the stale ones of --init (its per-exit mean Q is
    what the written checkpoint gives on a fresh feature pass); a stopped run resumes bit for bit; the flag
    is refused outside --stage scorer."""
    from models.train import validate

    init = default_checkpoint_path()
    out = tmp_path / "v.safetensors"
    cmd = [sys.executable, "-m", "awam", "train", "--stage", "scorer", "--scenes", str(FIXTURES), "--max-scenes", "3",
           "--val", str(FIXTURES), "--val-from", "8", "--max-val", "1", "--head-sample-scenes", "3",
           "--final-scorer-steps", "12", "--train-scorer-encoder", "--encoder-lr", "1e-3", "--ego-mlp-steps", "5",
           "--threads", "1"]
    proc = subprocess.run(cmd + ["--init", str(init), "--out", str(out)], capture_output=True, text=True, cwd=ROOT,
                          timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    before, after = load_file(str(init)), load_file(str(out))
    moved = sorted(k for k in set(before) | set(after) if k not in before or not torch.equal(before[k], after[k]))
    assert any(k.startswith("scorer.encoder.blocks.") for k in moved) and "scorer.encoder.pos_embed" in moved
    assert any(k.startswith("scorer.heads.") for k in moved) and all(k.startswith("scorer.") for k in moved)
    record = json.loads(out.with_suffix(".json").read_text(encoding="utf-8"))
    refit = record["scorer"]
    assert refit["train_encoder"] and refit["encoder_lr"] == 1e-3 and refit["candidates"] == 3 * (11 + 6)
    assert refit["pool_bce_after"] < refit["pool_bce_before"], refit

    model = load_checkpoint(out)
    val = [slim(load_scene(p)) for p in scene_paths(FIXTURES)[8:9]]
    fresh = validate(model, scene_features(model, val), val)
    for name, row in record["val_metrics"]["per_exit"].items():
        assert row["q_mean"] == pytest.approx(fresh["per_exit"][name]["q_mean"], abs=1e-6), name

    # resumable: stopped after 5 of 12 steps nothing is written but the resume point; the same command
    # then finishes with the uninterrupted run's tensors bit for bit; another --encoder-lr is refused
    part = tmp_path / "p.safetensors"
    stopped = subprocess.run(cmd + ["--init", str(init), "--out", str(part), "--stop-after", "5", "--save-every", "5"],
                             capture_output=True, text=True, cwd=ROOT, timeout=600)
    assert stopped.returncode == 0 and "stopped after step 5" in stopped.stdout, stopped.stderr[-2000:]
    assert not part.exists() and (tmp_path / "p.safetensors.state.pt").is_file()
    refused = subprocess.run([a if a != "1e-3" else "2e-3" for a in cmd] + ["--init", str(init), "--out", str(part)],
                             capture_output=True, text=True, cwd=ROOT, timeout=600)
    assert refused.returncode == 2 and "encoder_lr" in refused.stderr and not part.exists()
    resumed = subprocess.run(cmd + ["--init", str(init), "--out", str(part)], capture_output=True, text=True, cwd=ROOT,
                             timeout=600)
    assert resumed.returncode == 0, resumed.stderr[-2000:]
    again = load_file(str(part))
    assert set(again) == set(after) and all(torch.equal(again[k], after[k]) for k in after)

    wrong = subprocess.run([sys.executable, "-m", "awam", "train", "--stage", "grpo", "--train-scorer-encoder",
                            "--init", str(init), "--scenes", str(FIXTURES), "--val", str(FIXTURES),
                            "--out", str(tmp_path / "g.safetensors")], capture_output=True, text=True, cwd=ROOT,
                           timeout=600)
    assert wrong.returncode == 2 and "--train-scorer-encoder" in wrong.stderr


def test_scorer_stage_with_preset_refits_the_scorer_in_the_ratio_ep_form(tmp_path):
    """--stage scorer --preset tiny-road-ep-ratio: every tensor of --init is carried onto that preset's base,
    the EP head's output layer restarts at zero, only the scorer moves, and the written checkpoint reads EP
    as NAVSIM's ratio (its EP within [0, 1] and different from the logit form's); a preset that differs
    elsewhere, and --preset outside heads / scorer, are refused before any scene is read."""
    from models.checkpoint import overlay_base
    from models.scorer import EP_INDEX
    from models.train import sample_exits

    init = default_checkpoint_path()
    out = tmp_path / "r.safetensors"
    cmd = [sys.executable, "-m", "awam", "train", "--stage", "scorer", "--scenes", str(FIXTURES), "--max-scenes", "3",
           "--val", str(FIXTURES), "--val-from", "8", "--max-val", "1", "--head-sample-scenes", "3",
           "--final-scorer-steps", "4", "--ego-mlp-steps", "5", "--threads", "1", "--init", str(init)]
    proc = subprocess.run(cmd + ["--preset", "tiny-road-ep-ratio", "--out", str(out)], capture_output=True, text=True,
                          cwd=ROOT, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert read_header_metadata(out)[0].scorer.ep_form == "ratio"
    assert overlay_base(out, None) == "random-init:tiny-road-ep-ratio:0"
    before, after = load_file(str(init)), load_file(str(out))
    assert set(after) == {k for k in before if not k.startswith("scorer.ratio_branch.")}  # a blend's branch stays behind
    moved = sorted(k for k in after if not torch.equal(before[k], after[k]))
    assert moved and all(k.startswith("scorer.") for k in moved) and "scorer.heads.ep.2.weight" in moved
    record = json.loads(out.with_suffix(".json").read_text(encoding="utf-8"))
    assert record["preset"] == "tiny-road-ep-ratio" and record["scorer"]["ep_form"] == "ratio"

    model, logit = load_checkpoint(out), load_checkpoint(init)
    val = [slim(load_scene(p)) for p in scene_paths(FIXTURES)[8:9]]
    feats = scene_features(model, val)
    plans = sample_exits(model, feats, torch.arange(1))
    with torch.no_grad():
        ratio_ep = model.scorer.components(feats.scorer_feature, plans)[..., EP_INDEX]
        logit_ep = torch.sigmoid(model.scorer.score_logits(feats.scorer_feature, plans))[..., EP_INDEX]
    assert torch.all((ratio_ep >= 0) & (ratio_ep <= 1)) and not torch.allclose(ratio_ep, logit_ep)

    for preset, message in (("tiny", "differs from the checkpoint's config"), ("tiny-rod", "unknown preset")):
        refused = subprocess.run(cmd + ["--preset", preset, "--out", str(tmp_path / "x.safetensors")],
                                 capture_output=True, text=True, cwd=ROOT, timeout=600)
        assert refused.returncode == 2 and message in refused.stderr, refused.stderr[-2000:]
    wrong = subprocess.run([a if a != "scorer" else "grpo" for a in cmd] + ["--preset", "tiny-road-ep-ratio",
                           "--out", str(tmp_path / "g.safetensors")], capture_output=True, text=True, cwd=ROOT,
                           timeout=600)
    assert wrong.returncode == 2 and "--preset belongs to" in wrong.stderr
    warmup = subprocess.run(cmd + ["--encoder-warmup", "-1", "--out", str(tmp_path / "w.safetensors")],
                            capture_output=True, text=True, cwd=ROOT, timeout=600)
    assert warmup.returncode == 2 and "--encoder-warmup must be >= 0" in warmup.stderr


def test_training_features_draw_plan_noise_from_the_scene_id_not_the_simulator_seed():
    """The simulator draws a scene's traffic from numpy.random.default_rng(scene.seed), the stream that
    draw_plan_noise would turn into the video noise: planned with that seed, the backbone's "pure noise"
    carries the scene's own draws (|video_noise[3]| is the vehicle density's uniform, rescaled). Every stage
    plans with plan_seed(scene) = scene_seed(scene_id, 0) instead, the seed `awam trace --seed 0` uses."""
    from models.train import plan_seed
    from runtime.noise import draw_plan_noise, scene_seed

    torch.set_num_threads(1)
    scene = slim(load_scene(scene_paths(FIXTURES)[0]))
    assert scene.scenario == "highway"
    rng = np.random.default_rng(scene.seed)  # the simulator's own stream, as scenes.simulator draws it
    rng.integers(8, 18)
    assert rng.uniform(0.7, 1.6) == pytest.approx(scene.meta["variety"]["vehicles_density"], abs=0)

    model = random_init_model("tiny", 0)
    feats = scene_features(model, [scene])
    assert plan_seed(scene) == scene_seed(scene.scene_id, 0) != scene.seed
    assert int(feats.noise_seed[0]) == plan_seed(scene)
    planned = draw_plan_noise(model.cfg.to_dict(), plan_seed(scene))
    simulator = draw_plan_noise(model.cfg.to_dict(), int(scene.seed))
    for i, e in enumerate(model.cfg.exits):
        assert torch.equal(feats.head_noise_init[0, i], torch.from_numpy(planned[f"head_noise_init/{e}"]))
        assert not torch.equal(feats.head_noise_init[0, i], torch.from_numpy(simulator[f"head_noise_init/{e}"]))
    # the eval stage's --plan-seed S: the draw `awam trace --seed S` plans with
    other = scene_features(model, [scene], base_seed=3)
    assert int(other.noise_seed[0]) == scene_seed(scene.scene_id, 3) != plan_seed(scene)
    drawn = draw_plan_noise(model.cfg.to_dict(), scene_seed(scene.scene_id, 3))
    assert torch.equal(other.head_noise_init[0, 0], torch.from_numpy(drawn[f"head_noise_init/{model.cfg.exits[0]}"]))
