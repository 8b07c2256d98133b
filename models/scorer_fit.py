"""Refit of the trajectory-quality scorer on evaluator labels (`awam train --stage scorer`, and the LoRA
stage's closing refit).

Candidates per training scene (models.train pieces): the expert perturbations (`perturbations`, 11) and the
model's own head plan at every exit (`sample_exits`, E), each labelled with the evaluator's six components
(`evaluate_components`). The loss is the soft-label BCE-with-logits of `ScorerObjective` (the paper trains
its scorer on labels of detached generated trajectories), optionally with per-component weights
(`component_weights`, models.train.component_weight_vector; the pool BCE it reports stays unweighted, so
runs with other weights compare).

Two modes:
- frozen image encoder (default): only `scorer.traj_mlp.*` / `scorer.heads.*` move; batches of
  `TrainConfig.scorer_batch` (256) candidate rows on the cached image features;
- `train_encoder=True`: the DINOv2-style ViT `scorer.encoder.*` trains too (no pretrained weights are
  reachable here). A step draws `scenes_per_step` scenes and scores every candidate of each on the ViT
  feature of that scene's scorer image (runtime.preprocess, as the runtime builds it), so one image
  forward serves 11 + E rows. The encoder has its own learning rate (`encoder_lr`), linearly warmed up over
  the first `warmup` steps (the trajectory part starts at its full lr).
Resumable in both modes (`refit_scorer`'s state_file).

A scorer whose config reads EP as NAVSIM's ratio (`scorer.ep_form == "ratio"`, models/scorer.py) is refit on
`refit_loss`: the other five components' BCE plus the EP head's reference progress regressed on each scene's
PDM-Closed progress (`reference_targets`). A blend-form scorer (`scorer.ep_form == "blend"`) refits its logit
reading (encoder, trajectory MLP, heads) on the logit form's loss; its ratio branch stays as `awam blend` composed
it.
"""
from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

from models.scorer import TrajectoryScorer


@torch.no_grad()
def scorer_images(model, scenes) -> torch.Tensor:
    """float32 [N, 3, height, width]: each scene's front camera as the scorer graph reads it
    (runtime.preprocess with the model's preprocessing spec, ImageNet-normalised RGB)."""
    from export.reference import preprocessing_spec
    from runtime.preprocess import preprocess

    spec = preprocessing_spec(model.cfg)
    return torch.cat([torch.from_numpy(np.ascontiguousarray(preprocess(s.camera, spec)[1])) for s in scenes])


@torch.no_grad()
def image_features(scorer: TrajectoryScorer, images: torch.Tensor, chunk: int = 64) -> torch.Tensor:
    """[N, 2 * embed_dim] scorer image features of images [N, 3, H, W], computed `chunk` at a time."""
    was_training = scorer.training
    scorer.eval()
    out = torch.cat([scorer.image_feature(images[i:i + chunk]) for i in range(0, len(images), chunk)])
    scorer.train(was_training)
    return out


def candidate_table(model, feats, scenes, seed: int, progress=None) -> tuple[torch.Tensor, torch.Tensor]:
    """(traj [N, K, 8, 3], target [N, K, 6]) with K = 11 perturbations + E head plans per scene, labelled by
    the evaluator. The perturbations' noise draws from numpy's generator of `seed`."""
    from models.train import evaluate_components, perturbations, sample_exits

    rng = np.random.default_rng(seed)
    samples = sample_exits(model, feats, torch.arange(len(feats))).numpy()
    trajs, targets = [], []
    items = progress(range(len(scenes)), len(scenes), "scorer candidates") if progress else range(len(scenes))
    for i in items:
        candidates = np.concatenate([perturbations(scenes[i], rng), samples[i]])
        trajs.append(candidates)
        targets.append(evaluate_components(scenes[i], candidates)[0])
    return torch.from_numpy(np.stack(trajs)), torch.from_numpy(np.stack(targets))


def reference_targets(scenes) -> torch.Tensor:
    """float32 [N]: each scene's EP reference progress times its NC and DAC (m), what NAVSIM's EP divides by
    (scenes.evaluator.pdms_scores' `best` without the plan's own term); the ratio-form EP head's target."""
    from scenes.evaluator import reference_metrics, release_geometry

    values = []
    for scene in scenes:
        ref = reference_metrics(scene)  # cached on the scene by the candidates' evaluation
        release_geometry(scene)
        values.append(ref["progress"] * ref["nc"] * ref["dac"])
    return torch.tensor(values, dtype=torch.float32)


def refit_loss(scorer: TrajectoryScorer, out: torch.Tensor, traj: torch.Tensor, target: torch.Tensor,
               reference: torch.Tensor | None, weight: torch.Tensor | None = None) -> torch.Tensor:
    """The refit's loss on scorer outputs `out` [..., 6] of plans `traj` [..., 8, 3] with evaluator labels
    `target` [..., 6]. Logit form: scorer_bce. Ratio form: scorer_bce over the five other components
    (weights `weight` without EP) plus the smooth-L1 (beta 1 m) of the predicted reference progress against
    `reference` [...] (m, broadcast over the scene's candidates), divided by REFERENCE_SCALE_M."""
    from models.scorer import EP_INDEX, REFERENCE_SCALE_M
    from models.train import scorer_bce

    if scorer.ep_form != "ratio":
        return scorer_bce(out, target, weight)
    keep = [i for i in range(out.shape[-1]) if i != EP_INDEX]
    bce = scorer_bce(out[..., keep], target[..., keep], None if weight is None else weight[keep])
    predicted = scorer.reference_progress(out[..., EP_INDEX], traj)
    return bce + F.smooth_l1_loss(predicted, reference.expand_as(predicted), beta=1.0) / REFERENCE_SCALE_M


def refit_scorer(model, scenes, steps: int, seed: int, progress=None, *, train_encoder: bool = False,
                 encoder_lr: float = 3e-4, scenes_per_step: int = 32, warmup: int = 100, state_file=None,
                 save_every: int = 100, stop_after: int | None = None, stop_file=None, resume_key: str = "",
                 component_weights: dict[str, float] | None = None) -> dict:
    """Refit the scorer on `scenes` for `steps` updates (AdamW, TrainConfig's scorer lr and weight decay, no
    gradient clipping); the module's docstring gives the two modes. The model's other tensors are
    untouched. Returns the refit's summary for the record: pool BCE (over every candidate, at the current
    encoder; in the ratio form the `refit_loss`) before and after, and `steps_done`.

    Resumable (models.train_state.run_loop, stage "scorer"): with `state_file` a resume point is written every
    `save_every` steps and where the call ends (`stop_after` total steps, or `stop_file` appearing); the same
    call again continues it. Its config holds `resume_key` (the caller's identity of the starting weights and
    scenes) and every setting, so another start is refused rather than mixed. The candidate table is
    rebuilt on resume: it depends only on the heads, the scenes and `seed`, none of which the refit moves."""
    from models.train import (ScorerObjective, TrainConfig, component_weight_table, component_weight_vector,
                              scene_features)
    from models.train_state import run_loop

    if steps < 1 or scenes_per_step < 1 or warmup < 0 or not encoder_lr > 0:
        raise ValueError("refit_scorer: steps and scenes_per_step must be >= 1, warmup >= 0, encoder_lr > 0")
    weight = component_weight_vector(component_weights)
    tc = TrainConfig()
    scorer = model.scorer
    feats = scene_features(model, scenes)
    traj, target = candidate_table(model, feats, scenes, seed, progress)
    n, k = traj.shape[:2]
    reference = reference_targets(scenes)[:, None] if scorer.ep_form == "ratio" else None
    images = scorer_images(model, scenes) if train_encoder else None

    def current_features() -> torch.Tensor:
        return image_features(scorer, images) if train_encoder else feats.scorer_feature

    def pool_loss() -> float:
        with torch.no_grad():
            logits = scorer.score_logits(current_features(), traj)
            return round(float(refit_loss(scorer, logits, traj, target, reference)), 5)

    params = {f"scorer.{name}": p for name, p in scorer.named_parameters()
              if (train_encoder or not name.startswith("encoder.")) and not name.startswith("ratio_branch.")}
    vit = [p for name, p in params.items() if name.startswith("scorer.encoder.")]
    trajectory_part = [p for name, p in params.items() if not name.startswith("scorer.encoder.")]
    groups = [{"params": trajectory_part}] + ([{"params": vit}] if vit else [])  # lr_fn's order
    optimizer = torch.optim.AdamW(groups, lr=tc.scorer_lr, weight_decay=tc.weight_decay)

    def lr_fn(step: int) -> list[float]:
        """The trajectory part at the scorer lr; the ViT at encoder_lr after a linear warm-up."""
        return [tc.scorer_lr] + ([encoder_lr * min(1.0, (step + 1) / max(warmup, 1))] if train_encoder else [])

    objective = ScorerObjective(scorer, weight) if reference is None else None
    flat_scene = torch.arange(n).repeat_interleave(k)
    flat_traj, flat_target = traj.reshape(n * k, *traj.shape[2:]), target.reshape(n * k, -1)

    def loss_fn(step, rng, generator):
        if train_encoder:  # every candidate of scenes_per_step scenes, on their ViT features
            idx = torch.randint(0, n, (scenes_per_step,), generator=generator)
            logits = scorer.score_logits(scorer.image_feature(images[idx]), traj[idx])
            return refit_loss(scorer, logits, traj[idx], target[idx], None if reference is None else reference[idx],
                              weight), {}
        rows = torch.randint(0, n * k, (tc.scorer_batch,), generator=generator)
        if reference is not None:
            out = scorer.score_logits(feats.scorer_feature[flat_scene[rows]], flat_traj[rows][:, None])[:, 0]
            return refit_loss(scorer, out, flat_traj[rows], flat_target[rows], reference[flat_scene[rows], 0],
                              weight), {}
        return objective(feats.scorer_feature[flat_scene[rows]], flat_traj[rows], flat_target[rows]), {}

    settings = {"steps": steps, "seed": seed, "lr": tc.scorer_lr, "weight_decay": tc.weight_decay,
                "batch": scenes_per_step * k if train_encoder else tc.scorer_batch, "train_encoder": train_encoder}
    if scorer.ep_form != "logit":  # only when set, so resume points written before the option stay valid
        settings["ep_form"] = scorer.ep_form
    if train_encoder:
        settings.update({"encoder_lr": encoder_lr, "scenes_per_step": scenes_per_step, "warmup": warmup})
    if component_weights:  # only when set, so resume points written before the option stay valid
        settings["component_weights"] = component_weight_table(component_weights)
    before = pool_loss()
    for p in params.values():
        p.requires_grad_(True)
    scorer.train()
    try:
        log, done = run_loop(stage="scorer", config={**settings, "resume_key": resume_key, "candidates": n * k},
                             steps=steps, params=params, optimizer=optimizer, lr_fn=lr_fn, loss_fn=loss_fn,
                             seed=seed, state_file=state_file, save_every=save_every, grad_clip=None,
                             log_every=50, stop_after=stop_after, stop_file=stop_file,
                             show_progress=progress is not None)
    finally:
        scorer.eval()
        for p in params.values():
            p.requires_grad_(False)
    return {"refit": True, "scenes": len(scenes), "candidates": int(n * k), **settings, "steps_done": done,
            "pool_bce_before": before, "pool_bce_after": pool_loss(), "loss_log": log}
