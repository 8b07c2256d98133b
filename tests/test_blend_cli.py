"""`awam blend`: a blend-form checkpoint composed from the default (logit form) and a ratio-form refit of it,
through the real CLI; what it refuses."""
from __future__ import annotations

import hashlib
import json
import subprocess
import sys
from pathlib import Path

import torch
from safetensors.torch import load_file

from models.checkpoint import load_checkpoint, overlay_base, rebase_checkpoint, save_overlay_checkpoint
from models.default import default_checkpoint_path

ROOT = Path(__file__).resolve().parents[1]


def _awam_blend(*args) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "awam", "blend", *map(str, args)], capture_output=True, text=True,
                          cwd=ROOT, timeout=600)


def _parent(tmp_path: Path, preset: str, touch: str | None = None) -> Path:
    """The default's logit reading carried onto `preset` (tiny-road: the logit-form planner; tiny-road-ep-ratio:
    the start of a ratio refit; a blend's branch is not carried), with the tensors whose key starts with `touch`
    moved: a stand-in for a refit, or, with a planner tensor, for two checkpoints that are not one planner."""
    model, base, keys = rebase_checkpoint(default_checkpoint_path(), preset, "scorer.ep_form")
    torch.manual_seed(0)
    with torch.no_grad():
        for key, tensor in model.state_dict().items():
            if touch and key.startswith(touch) and tensor.is_floating_point():
                tensor.add_(0.01 * torch.randn_like(tensor))
    return save_overlay_checkpoint(model, base, keys, tmp_path / f"{preset}-{touch}.safetensors")


def test_blend_composes_the_default_and_a_ratio_refit_and_refuses_what_is_not_one_planner(tmp_path):
    from models.scorer import EP_INDEX

    logit, ratio = _parent(tmp_path, "tiny-road"), _parent(tmp_path, "tiny-road-ep-ratio", "scorer.")
    out = tmp_path / "blend.safetensors"
    proc = _awam_blend("--logit", logit, "--ratio", ratio, "--out", out)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "0.5 x the logit reading" in proc.stdout and overlay_base(out, None) == "random-init:tiny-road-ep-blend:0"
    record = json.loads(out.with_suffix(".json").read_text(encoding="utf-8"))
    assert record["stage"] == "blend" and record["blend_ratio_weight"] == 0.5
    assert record["ratio"]["sha256"] == hashlib.sha256(ratio.read_bytes()).hexdigest()
    got, from_logit, from_ratio = load_file(str(out)), load_file(str(logit)), load_file(str(ratio))
    assert all(torch.equal(got[k], v) for k, v in from_logit.items())  # the planner and the logit scorer, as they were
    for old, new in (("scorer.encoder.", "scorer.ratio_branch.encoder."), ("scorer.traj_mlp.", "scorer.ratio_branch.traj_mlp."),
                     ("scorer.heads.ep.", "scorer.ratio_branch.ep_head.")):
        branch = {k: v for k, v in from_ratio.items() if k.startswith(old)}
        assert branch and all(torch.equal(got[new + k[len(old):]], v) for k, v in branch.items())
    assert set(got) - set(from_logit) == {k for k in got if k.startswith("scorer.ratio_branch.")}

    blend, plain, refit = load_checkpoint(out), load_checkpoint(logit), load_checkpoint(ratio)
    image = torch.randn(1, 3, blend.cfg.scorer.height, blend.cfg.scorer.width)
    plans = torch.randn(4, 8, 3).cumsum(0) + torch.tensor([6.0, 0.0, 0.0]) * torch.arange(1, 9)[:, None]
    with torch.no_grad():
        ep = blend.scorer.components(blend.scorer.image_feature(image), plans)[:, EP_INDEX]
        want = [m.scorer.components(m.scorer.image_feature(image), plans)[:, EP_INDEX] for m in (plain, refit)]
    torch.testing.assert_close(ep, 0.5 * want[0] + 0.5 * want[1])

    for args, message in (
            (("--logit", ratio, "--ratio", logit), "a 'logit'-form checkpoint here"),
            (("--logit", logit, "--ratio", _parent(tmp_path, "tiny-road-ep-ratio", "heads.0.")),
             "outside scorer.* differ"),
            (("--logit", logit, "--ratio", ratio, "--preset", "tiny-road"), "not 'blend'"),
            (("--logit", logit, "--ratio", ratio, "--out", logit), "would overwrite --logit"),
            (("--logit", tmp_path / "missing.safetensors", "--ratio", ratio), "is not a file")):
        if "--out" not in args:
            args = (*args, "--out", tmp_path / "x.safetensors")
        refused = _awam_blend(*args)
        assert refused.returncode == 2 and message in refused.stderr, refused.stderr[-2000:]
    assert not (tmp_path / "x.safetensors").exists()


def test_a_blend_refits_and_rebases_through_its_logit_reading(tmp_path):
    """The scorer refit of a blend moves its logit reading and leaves the ratio branch as composed; a rebase
    onto the ratio form carries everything but the branch and restarts the EP head's output layer."""
    from models.scorer_blend import blend_checkpoints
    from models.scorer_fit import refit_scorer
    from models.train import slim
    from scenes.io import load_scene, scene_paths

    model, base, keys = blend_checkpoints(_parent(tmp_path, "tiny-road"),
                                          _parent(tmp_path, "tiny-road-ep-ratio", "scorer."))
    before = {k: v.clone() for k, v in model.state_dict().items()}
    scenes = [slim(load_scene(p)) for p in scene_paths(ROOT / "scenes" / "fixtures")[:2]]
    refit_scorer(model, scenes, 3, 0, train_encoder=True, scenes_per_step=2, warmup=0)
    after = model.state_dict()
    moved = {k for k in before if not torch.equal(before[k], after[k])}
    assert any(k.startswith("scorer.heads.") for k in moved) and any(k.startswith("scorer.encoder.") for k in moved)
    assert all(k.startswith("scorer.") and not k.startswith("scorer.ratio_branch.") for k in moved)

    blend_path = save_overlay_checkpoint(model, base, keys, tmp_path / "blend.safetensors")
    ratio, ratio_base, carried = rebase_checkpoint(blend_path, "tiny-road-ep-ratio", "scorer.ep_form")
    assert ratio_base == "random-init:tiny-road-ep-ratio:0" and not any("ratio_branch" in k for k in carried)
    state = ratio.state_dict()
    assert torch.equal(state["scorer.encoder.pos_embed"], after["scorer.encoder.pos_embed"])
    assert not state["scorer.heads.ep.2.weight"].any() and not state["scorer.heads.ep.2.bias"].any()
