"""Refit of the trajectory-quality scorer on evaluator labels (`awam train --stage scorer`, and the LoRA
stage's closing refit).

Candidates per training scene (models.train pieces): the expert perturbations (`perturbations`, 11) and the
model's own head plan at every exit (`sample_exits`, E), each labelled with the evaluator's six components
(`evaluate_components`). The loss is the soft-label BCE-with-logits of `ScorerObjective` (the paper trains
its scorer on labels of detached generated trajectories).

Two modes:
- frozen image encoder (default): only `scorer.traj_mlp.*` / `scorer.heads.*` move; batches of
  `TrainConfig.scorer_batch` (256) candidate rows on the cached image features;
- `train_encoder=True`: the DINOv2-style ViT `scorer.encoder.*` trains too (no pretrained weights are
  reachable here). A step draws `scenes_per_step` scenes and scores every candidate of each on the ViT
  feature of that scene's scorer image (runtime.preprocess, as the runtime builds it), so one image
  forward serves 11 + E rows. The encoder has its own learning rate (`encoder_lr`), linearly warmed up over
  the first `warmup` steps, since a ViT from scratch is the part that diverges first.
"""
from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

from awam.progress import bar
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


def refit_scorer(model, scenes, steps: int, seed: int, progress=None, *, train_encoder: bool = False,
                 encoder_lr: float = 3e-4, scenes_per_step: int = 32, warmup: int = 100) -> dict:
    """Refit the scorer on `scenes` for `steps` updates (AdamW, TrainConfig's scorer lr and weight decay);
    the module's docstring gives the two modes. The model's other tensors are untouched. Returns the refit's
    summary for the record: pool BCE (over every candidate, at the current encoder) before and after."""
    from models.train import ScorerObjective, TrainConfig, scene_features

    if steps < 1 or scenes_per_step < 1 or warmup < 0 or not encoder_lr > 0:
        raise ValueError("refit_scorer: steps and scenes_per_step must be >= 1, warmup >= 0, encoder_lr > 0")
    tc = TrainConfig()
    scorer = model.scorer
    feats = scene_features(model, scenes)
    gen = torch.Generator().manual_seed(seed)
    traj, target = candidate_table(model, feats, scenes, seed, progress)
    n, k = traj.shape[:2]
    images = scorer_images(model, scenes) if train_encoder else None
    objective = ScorerObjective(scorer)

    def current_features() -> torch.Tensor:
        return image_features(scorer, images) if train_encoder else feats.scorer_feature

    def pool_loss() -> float:
        with torch.no_grad():
            logits = scorer.score_logits(current_features(), traj)
            return round(float(F.binary_cross_entropy_with_logits(logits, target)), 5)

    head_params = [p for name, p in scorer.named_parameters() if not name.startswith("encoder.")]
    groups = [{"params": head_params, "lr": tc.scorer_lr}]
    if train_encoder:
        groups.append({"params": list(scorer.encoder.parameters()), "lr": encoder_lr})
    trained = [p for g in groups for p in g["params"]]
    optimizer = torch.optim.AdamW(groups, weight_decay=tc.weight_decay)
    before = pool_loss()
    for p in trained:
        p.requires_grad_(True)
    scorer.train()
    flat_scene = torch.arange(n).repeat_interleave(k)
    flat_traj, flat_target = traj.reshape(n * k, 1, *traj.shape[2:]), target.reshape(n * k, -1)
    pbar = bar(steps, "scorer") if progress else None  # the batch BCE in its postfix
    try:
        for step in range(steps):
            if train_encoder:
                optimizer.param_groups[1]["lr"] = encoder_lr * min(1.0, (step + 1) / max(warmup, 1))
                idx = torch.randint(0, n, (scenes_per_step,), generator=gen)
                logits = scorer.score_logits(scorer.image_feature(images[idx]), traj[idx])
                loss = F.binary_cross_entropy_with_logits(logits, target[idx])
            else:
                rows = torch.randint(0, n * k, (tc.scorer_batch,), generator=gen)
                loss = objective(feats.scorer_feature[flat_scene[rows]], flat_traj[rows, 0], flat_target[rows])
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
            if pbar is not None:
                pbar.update(1)
                if step % 10 == 0 or step == steps - 1:
                    pbar.set_postfix_str(f"bce {float(loss.detach()):.4f}", refresh=False)
    finally:
        if pbar is not None:
            pbar.close()
        scorer.eval()
        for p in trained:
            p.requires_grad_(False)
    summary = {"refit": True, "scenes": len(scenes), "candidates": int(n * k), "steps": steps,
               "lr": tc.scorer_lr, "batch": scenes_per_step * k if train_encoder else tc.scorer_batch,
               "seed": seed, "train_encoder": train_encoder, "pool_bce_before": before, "pool_bce_after": pool_loss()}
    if train_encoder:
        summary.update({"encoder_lr": encoder_lr, "scenes_per_step": scenes_per_step, "warmup": warmup})
    return summary
