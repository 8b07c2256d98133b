"""Trajectory head: key table and size of the real preset, schedule, sinusoids, DDIM by hand, K/V caching."""
from __future__ import annotations

import dataclasses
import math
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from models.config import HeadConfig, tiny, wan22_ti2v_5b
from models.head import (DDIMStep, TrajectoryHead, cos_first_embedding, cosine_alphas_cumprod, ddim_steps,
                         ddim_update, least_squares_fit, sin_first_embedding)


def _head(eta: float = 0.0, seed: int = 0, randomize_adaln: bool = True) -> TrajectoryHead:
    # ReCogDrive's recipe (absolute poses, NAVSIM box, eps), which the hand computations below spell out;
    # the tiny preset's own target ("cv-residual") and prediction ("sample") have tests of their own
    cfg = dataclasses.replace(tiny().head, ddim_eta=eta, target="absolute", prediction="eps", plan_fit="none",
                              norm_min=HeadConfig.norm_min, norm_range=HeadConfig.norm_range)
    torch.manual_seed(seed)
    head = TrajectoryHead(tiny().backbone.dim, cfg).eval()
    if randomize_adaln:  # zero-init adaLN gates would hide the attention paths
        with torch.no_grad():
            for name, p in head.named_parameters():
                if "adaLN_modulation" in name or "modulation_proj" in name:
                    p.normal_(0, 0.05)
    return head


def _inputs(b: int = 2, L: int = 12, seed: int = 1):
    g = torch.Generator().manual_seed(seed)
    D = tiny().backbone.dim
    return (torch.randn(b, L, D, generator=g), torch.randn(b, 8, generator=g), torch.randn(b, 12, generator=g),
            torch.randn(b, 8, 3, generator=g), torch.randn(b, 5, 8, 3, generator=g))


def test_real_preset_head_size_and_keys_match_recogdrive_small():
    with torch.device("meta"):
        head = TrajectoryHead(3072, wan22_ti2v_5b().head)
    sd = head.state_dict()
    dit_block = sum(v.numel() for k, v in sd.items() if k.startswith("model.transformer_blocks.0."))
    dit = sum(v.numel() for k, v in sd.items() if k.startswith("model."))
    proj = sum(v.numel() for k, v in sd.items() if k.startswith("proj."))
    assert dit_block == 1_922_784  # reference §1
    assert dit == 31_504_256
    assert sum(v.numel() for v in sd.values()) - dit - proj == 2_234_755
    assert tuple(sd["proj.weight"].shape) == (384, 3072)
    expected = {
        "his_traj_encoder.fc1.weight": (1024, 12), "his_traj_encoder.norm.weight": (1024,),
        "his_traj_encoder.fc2.weight": (384, 1024), "ego_status_encoder.fc1.weight": (1024, 8),
        "action_encoder.fc1.weight": (384, 3), "action_encoder.fc2.weight": (384, 768),
        "action_encoder.fc3.weight": (384, 384), "position_embedding.weight": (8, 384),
        "fusion_projector.weight": (384, 1152), "action_decoder.fc1.weight": (1024, 512),
        "action_decoder.fc2.weight": (3, 1024),
        "model.timestep_encoder.timestep_embedder.linear_1.weight": (384, 256),
        "model.timestep_encoder.timestep_embedder.linear_2.weight": (384, 384),
        "model.transformer_blocks.1.attn.to_k.weight": (384, 384),
        "model.transformer_blocks.1.attn.q_norm.weight": (48,),
        "model.transformer_blocks.1.attn.to_out.0.weight": (384, 384),
        "model.transformer_blocks.15.ffn.w12.weight": (768, 384),
        "model.transformer_blocks.15.ffn.w3.weight": (384, 384),
        "model.transformer_blocks.15.adaLN_modulation.1.weight": (2304, 384),
        "model.final_layer.norm_final.weight": (384,), "model.final_layer.linear.weight": (512, 384),
        "model.final_layer.modulation_proj.1.weight": (768, 384),
    }
    for key, shape in expected.items():
        assert tuple(sd[key].shape) == shape, key
    assert not any(k.startswith("model.transformer_blocks.16.") for k in sd)


def test_cosine_schedule_values():
    abar = cosine_alphas_cumprod(100)
    assert abar.shape == (100,)
    for t, value in {0: 0.99937, 20: 0.88910, 40: 0.63252, 60: 0.32612, 80: 0.08515}.items():
        assert abar[t] == pytest.approx(value, abs=5e-6), t
    assert abar[99] < 1e-5 and np.all(np.diff(abar) < 0)


def test_sinusoids_follow_their_two_conventions():
    t = torch.tensor([0.0, 7.0, 80.0])
    tn = t.numpy().astype(np.float64)[:, None]
    j = np.arange(32)
    sin_first = np.concatenate([np.sin(tn * np.exp(-math.log(1e4) * j / 32)),
                                np.cos(tn * np.exp(-math.log(1e4) * j / 32))], axis=1)
    np.testing.assert_allclose(sin_first_embedding(t, 64).numpy(), sin_first, atol=2e-5)
    j = np.arange(128)
    freqs = np.exp(-math.log(1e4) * j / 127)
    cos_first = np.concatenate([np.cos(tn * freqs), np.sin(tn * freqs)], axis=1)
    np.testing.assert_allclose(cos_first_embedding(t, 256).numpy(), cos_first, atol=2e-5)


def test_ddim_step_matches_hand_computation():
    rng = np.random.default_rng(3)
    x = rng.normal(size=(1, 8, 3)) * 0.9
    eps = rng.normal(size=(1, 8, 3))
    x[0, 0, 0], eps[0, 0, 0] = 0.9, -3.0  # x0 estimate far outside [-1, 1]: the clamp must act
    n = rng.normal(size=(1, 8, 3)) * 2.0  # some entries beyond the +-1 noise clip
    abar = cosine_alphas_cumprod(100)
    a, ap, eta = abar[80], abar[60], 0.7
    x0 = np.clip((x - np.sqrt(1 - a) * eps) / np.sqrt(a), -1, 1)
    assert x0[0, 0, 0] == 1.0
    e = (x - np.sqrt(a) * x0) / np.sqrt(1 - a)
    sigma = eta * np.sqrt((1 - ap) / (1 - a) * (1 - a / ap))
    expected = np.sqrt(ap) * x0 + np.sqrt(1 - ap - sigma ** 2) * e + max(sigma, 1e-4) * np.clip(n, -1, 1)

    cfg = dataclasses.replace(tiny().head, ddim_eta=eta)
    step = ddim_steps(cfg)[0]
    assert (step.t, step.abar, step.abar_prev) == (80, a, ap)
    assert step.sigma == pytest.approx(sigma, rel=1e-12)
    out = ddim_update(torch.tensor(x, dtype=torch.float32), torch.tensor(eps, dtype=torch.float32), step,
                      torch.tensor(n, dtype=torch.float32), noise_clip=1.0)
    np.testing.assert_allclose(out.numpy(), expected, atol=1e-5)

    deterministic = ddim_steps(dataclasses.replace(cfg, ddim_eta=0.0))
    assert [s.std for s in deterministic] == [0.0] * 5
    last = deterministic[-1]
    assert (last.t, last.abar_prev) == (0, 1.0)
    out = ddim_update(torch.tensor(x, dtype=torch.float32), torch.tensor(eps, dtype=torch.float32),
                      DDIMStep(80, a, ap, 1e-10, 0.0), torch.tensor(n, dtype=torch.float32), 1.0)
    np.testing.assert_allclose(out.numpy(), np.sqrt(ap) * x0 + np.sqrt(1 - ap - 1e-20) * e, atol=1e-5)


def test_sample_equals_manual_ddim_loop_and_is_bounded():
    head = _head(eta=0.5)
    h, ego, hist, n0, ns = _inputs()
    with torch.no_grad():
        out = head.sample(h, ego, hist, n0, ns)
        scene = head.encode_scene(h)
        x = n0.double().numpy()
        abar = cosine_alphas_cumprod(100)
        ts = [80, 60, 40, 20, 0]
        for i, t in enumerate(ts):
            eps = head.denoise_step(torch.tensor(x, dtype=torch.float32), t, scene, ego, hist).double().numpy()
            a, ap = abar[t], (abar[ts[i + 1]] if i < 4 else 1.0)
            x0 = np.clip((x - np.sqrt(1 - a) * eps) / np.sqrt(a), -1, 1)
            e = (x - np.sqrt(a) * x0) / np.sqrt(1 - a)
            sigma = max(0.5 * np.sqrt((1 - ap) / (1 - a) * (1 - a / ap)), 1e-10)
            x = (np.sqrt(ap) * x0 + np.sqrt(max(0.0, 1 - ap - sigma ** 2)) * e
                 + max(sigma, 1e-4) * np.clip(ns[:, i].double().numpy(), -1, 1))
    lo = np.array([-1.57, -19.68, -1.67])
    expected = (np.clip(x, -1, 1) + 1) / 2 * np.array([66.74, 42.0, 3.53]) + lo
    assert out.shape == (2, 8, 3) and out.dtype == torch.float32
    np.testing.assert_allclose(out.numpy(), expected, atol=1e-4)
    assert np.all(out.numpy() >= lo - 1e-4) and np.all(out.numpy() <= lo + [66.74, 42.0, 3.53] + 1e-4)


def test_step_noise_is_used_only_when_eta_positive():
    h, ego, hist, n0, ns = _inputs()
    with torch.no_grad():
        det = _head(eta=0.0)
        assert torch.equal(det.sample(h, ego, hist, n0, ns), det.sample(h, ego, hist, n0, ns * 3 + 1))
        sto = _head(eta=1.0)
        assert not torch.allclose(sto.sample(h, ego, hist, n0, ns), sto.sample(h, ego, hist, n0, -ns))


def test_start_noise_scale_multiplies_only_the_start_and_is_bounded():
    """x_T = start_noise_scale * noise_init: a head at scale s given n0 plans as the same head at scale 1 given
    s * n0; at scale 0 the plan ignores noise_init; GRPO's rollout chains start from the same scaled draw."""
    from models.grpo import rollout_steps, sample_chain

    def at_scale(head: TrajectoryHead, scale: float) -> TrajectoryHead:
        other = TrajectoryHead(tiny().backbone.dim, dataclasses.replace(head.cfg, start_noise_scale=scale)).eval()
        other.load_state_dict(head.state_dict())
        return other

    h, ego, hist, n0, ns = _inputs()
    unit = _head(eta=0.5)
    cooled, frozen = at_scale(unit, 0.25), at_scale(unit, 0.0)
    with torch.no_grad():
        torch.testing.assert_close(cooled.sample(h, ego, hist, n0, ns), unit.sample(h, ego, hist, 0.25 * n0, ns))
        assert not torch.allclose(cooled.sample(h, ego, hist, n0, ns), unit.sample(h, ego, hist, n0, ns))
        assert torch.equal(frozen.sample(h, ego, hist, n0, ns), frozen.sample(h, ego, hist, -3 * n0, ns))
        steps = rollout_steps(cooled, 1.0)
        chain = sample_chain(cooled, h, ego, hist, steps, torch.Generator().manual_seed(7))
        start = torch.randn(2, 8, 3, generator=torch.Generator().manual_seed(7))
        torch.testing.assert_close(chain[:, 0], 0.25 * start)
    for bad in (-0.1, 1.5, float("nan")):
        with pytest.raises(ValueError, match="start_noise_scale"):
            dataclasses.replace(tiny().head, start_noise_scale=bad)


def test_scene_kv_computed_once_per_exit_and_scene_tokens_matter():
    head = _head()
    calls = {"proj": 0, "to_k_cross": 0, "to_q_cross": 0}

    def counter(name):
        def hook(*_):
            calls[name] += 1
        return hook
    head.proj.register_forward_hook(counter("proj"))
    for block in head.model.transformer_blocks:
        if block.cross:
            block.attn.to_k.register_forward_hook(counter("to_k_cross"))
            block.attn.to_q.register_forward_hook(counter("to_q_cross"))
    h, ego, hist, n0, ns = _inputs()
    with torch.no_grad():
        out = head.sample(h, ego, hist, n0, ns)
        n_cross = head.cfg.num_layers // 2
        assert calls == {"proj": 1, "to_k_cross": n_cross, "to_q_cross": 5 * n_cross}
        # Same mean over the tokens, different tokens: only cross-attention can tell them apart.
        perturbed = h + torch.randn_like(h)
        perturbed = perturbed - perturbed.mean(dim=1, keepdim=True) + h.mean(dim=1, keepdim=True)
        assert not torch.allclose(head.sample(perturbed, ego, hist, n0, ns), out)


def test_training_loss_is_eps_mse_and_differentiable():
    head = _head()
    h, ego, hist, n0, _ = _inputs()
    target = torch.tensor([[2.0 * k, 0.1 * k, 0.01 * k] for k in range(1, 9)]).expand(2, 8, 3)
    t = torch.tensor([3, 71])
    loss = head.training_loss(h, ego, hist, target, t, n0)
    abar = head.alphas_cumprod[t][:, None, None]
    x_t = abar.sqrt() * head.normalize(target, ego, hist) + (1 - abar).sqrt() * n0
    eps = head.denoise_step(x_t, t, head.encode_scene(h), ego, hist)
    assert loss.item() == pytest.approx(((eps - n0) ** 2).mean().item(), rel=1e-6)
    loss.backward()
    assert head.proj.weight.grad is not None and torch.isfinite(head.proj.weight.grad).all()
    np.testing.assert_allclose(head.denormalize(head.normalize(target, ego, hist), ego, hist).detach().numpy(), target.numpy(),
                               atol=1e-5)


def test_cv_residual_target_subtracts_the_constant_velocity_poses():
    """target "cv-residual": the DiT sees (poses - (vx t_k, vy t_k, 0)) in the residual box; a trajectory that
    is exactly the constant-velocity extrapolation maps to the residual box's image of 0."""
    cfg = dataclasses.replace(_head().cfg, target="cv-residual")
    head = TrajectoryHead(tiny().backbone.dim, cfg)
    ego, hist = torch.zeros(2, 8), torch.zeros(2, 12)
    ego[:, 4:6] = torch.tensor([[20.0, 0.5], [3.0, -1.0]])
    t = torch.arange(1, 9, dtype=torch.float32) * 0.5
    cv = torch.stack([ego[:, None, 4] * t, ego[:, None, 5] * t, torch.zeros(2, 8)], dim=-1)
    torch.testing.assert_close(head.prior(ego, hist), cv)
    lo, rng = (torch.tensor(v) for v in cfg.target_box)
    torch.testing.assert_close(head.normalize(cv, ego, hist), (2 * (0 - lo) / rng - 1).expand(2, 8, 3))
    traj = cv + torch.randn(2, 8, 3)
    torch.testing.assert_close(head.denormalize(head.normalize(traj, ego, hist), ego, hist), traj)
    assert cfg.target_box == (cfg.residual_min, cfg.residual_range)
    with pytest.raises(ValueError, match="head.target"):
        dataclasses.replace(cfg, target="delta")


def test_ego_mlp_residual_target_corrects_the_installed_baseline_within_its_box():
    """target "ego-mlp-residual": the prior is the head's ego-status MLP (installed from a trained baseline by
    models.ego_mlp.install_prior), the DiT's box is prior_residual_*, and a sampled plan never leaves the
    prior's plan by more than that box (before the plan fit, which is off here)."""
    from models.ego_mlp import EgoStatusMLP, install_prior

    cfg = dataclasses.replace(_head().cfg, target="ego-mlp-residual", prediction="sample", plan_fit="none")
    assert cfg.target_box == (cfg.prior_residual_min, cfg.prior_residual_range)
    torch.manual_seed(3)
    head = TrajectoryHead(tiny().backbone.dim, cfg)
    baseline = EgoStatusMLP(cfg.prior_hidden)
    assert install_prior(SimpleNamespace(heads=[head, _head()]), baseline) == 1  # the other head has no prior
    h, ego, hist, n0, ns = _inputs()
    with torch.no_grad():
        prior = baseline(ego, hist)
        torch.testing.assert_close(head.prior(ego, hist), prior)
        traj = prior + torch.randn(2, 8, 3)
        torch.testing.assert_close(head.denormalize(head.normalize(traj, ego, hist), ego, hist), traj)
        plan = head.sample(h, ego, hist, 3 * n0, ns)
    lo, rng = torch.tensor(cfg.prior_residual_min), torch.tensor(cfg.prior_residual_range)
    correction = plan - prior
    assert ((correction >= lo - 1e-4) & (correction <= lo + rng + 1e-4)).all()
    assert not torch.allclose(plan, prior)


def test_sample_prediction_is_turned_into_the_eps_of_the_same_ddim_update():
    """prediction "sample": the DiT output is an x0 estimate; as_eps(x_t, x0, t) recovers the noise exactly
    when the estimate is right, and the loss is the MSE against the normalised target, not the noise."""
    cfg = dataclasses.replace(_head().cfg, prediction="sample")
    head = TrajectoryHead(tiny().backbone.dim, cfg)
    h, ego, hist, n0, _ = _inputs()
    target = torch.tensor([[2.0 * k, 0.1 * k, 0.01 * k] for k in range(1, 9)]).expand(2, 8, 3)
    t = torch.tensor([3, 71])
    x0 = head.normalize(target, ego, hist)
    abar = head.alphas_cumprod[t][:, None, None]
    x_t = abar.sqrt() * x0 + (1 - abar).sqrt() * n0
    torch.testing.assert_close(head.as_eps(x_t, x0, t), n0, atol=1e-5, rtol=1e-5)
    out = head.dit_output(x_t, t, head.encode_scene(h), ego, hist)
    assert head.training_loss(h, ego, hist, target, t, n0).item() == pytest.approx(((out - x0) ** 2).mean().item(), rel=1e-6)
    torch.testing.assert_close(head.denoise_step(x_t, t, head.encode_scene(h), ego, hist), head.as_eps(x_t, out, t))
    with pytest.raises(ValueError, match="head.prediction"):
        dataclasses.replace(cfg, prediction="v")


class _Sampler(torch.nn.Module):
    def __init__(self, head):
        super().__init__()
        self.head = head

    def forward(self, *args):
        return self.head.sample(*args)


def test_sample_exports_as_one_graph():
    """torch.export captures `sample` whole (no value-dependent control flow) and reproduces it."""
    cfg = dataclasses.replace(tiny().head, ddim_eta=0.5, num_layers=2)
    head = TrajectoryHead(tiny().backbone.dim, cfg).eval()
    with torch.no_grad():
        exported = torch.export.export(_Sampler(head), _inputs(b=1))
        other = _inputs(b=1, seed=9)
        torch.testing.assert_close(exported.module()(*other), head.sample(*other))


def test_ego_status_and_history_are_divided_by_their_scales_before_the_encoders():
    """A head with input scales s computes what the same weights compute on raw inputs x / s (the tiny
    preset scales like the ego-status MLP; ReCogDrive's default feeds raw values)."""
    from models.config import EGO_MLP_INPUT_SCALE

    raw_cfg = tiny().head
    assert raw_cfg.ego_status_scale == HeadConfig().ego_status_scale == (1.0,) * 8  # every preset feeds raw values
    scaled_cfg = dataclasses.replace(raw_cfg, ego_status_scale=EGO_MLP_INPUT_SCALE[:8],
                                     history_scale=EGO_MLP_INPUT_SCALE[8:])
    torch.manual_seed(0)
    scaled = TrajectoryHead(tiny().backbone.dim, scaled_cfg).eval()
    raw = TrajectoryHead(tiny().backbone.dim, raw_cfg).eval()
    raw.load_state_dict(scaled.state_dict())
    gen = torch.Generator().manual_seed(1)
    h = torch.randn(2, 96, tiny().backbone.dim, generator=gen)
    ego = torch.tensor([[0, 1, 0, 0, 25.0, 0.3, -1.0, 0.1], [1, 0, 0, 0, 12.0, -0.5, 0.5, 0.0]])
    history = torch.randn(2, 12, generator=gen) * 10
    noise, steps = torch.randn(2, 8, 3, generator=gen), torch.zeros(2, 5, 8, 3)
    s_ego, s_his = torch.tensor(scaled_cfg.ego_status_scale), torch.tensor(scaled_cfg.history_scale)
    with torch.no_grad():
        a = scaled.sample(h, ego, history, noise, steps)
        # the prior (constant velocity) reads the raw velocity, so compare on the DiT input embeddings
        emb_a = scaled.embed_state(ego, history)
        emb_b = raw.embed_state(ego / s_ego, history / s_his)
    for x, y in zip(emb_a, emb_b):
        torch.testing.assert_close(x, y, rtol=0, atol=1e-6)
    assert torch.isfinite(a).all()
    assert not torch.allclose(a, raw.sample(h, ego, history, noise, steps))  # the scales reach the sampler
    with pytest.raises(ValueError, match="ego_status_scale"):
        dataclasses.replace(scaled_cfg, ego_status_scale=(1.0,) * 7)
    with pytest.raises(ValueError, match="history_scale"):
        dataclasses.replace(scaled_cfg, history_scale=(0.0,) * 12)


def test_kinematic_cubic_plan_fit_keeps_kinematic_plans_and_removes_jitter():
    """plan_fit "kinematic-cubic": a plan x, y = v t + c2 t^2 + c3 t^3, heading = d1 t + d2 t^2 + d3 t^3 (v the
    current velocity of ego_status) comes back unchanged; pose jitter is projected out (the residual is
    orthogonal to the basis); the sampler returns the fit of what plan_fit "none" returns; the tiny preset
    fits, the real preset returns the DiT's plan as ReCogDrive does."""
    assert tiny().head.plan_fit == "kinematic-cubic" and wan22_ti2v_5b().head.plan_fit == "none"
    head = TrajectoryHead(tiny().backbone.dim, tiny().head).eval()
    ego = torch.zeros(2, 8)
    ego[:, 4:6] = torch.tensor([[22.0, 0.4], [5.0, -1.0]])
    t = torch.arange(1, 9, dtype=torch.float64) * 0.5
    coef = torch.tensor([[[0.3, -0.05], [0.1, 0.02]], [[-1.0, 0.1], [0.0, -0.03]]], dtype=torch.float64)  # [B, axis, (c2, c3)]
    xy = ego[:, None, 4:6].double() * t[None, :, None] + coef[:, None, :, 0] * t[None, :, None] ** 2 \
        + coef[:, None, :, 1] * t[None, :, None] ** 3
    heading = (0.02 * t - 0.004 * t ** 2 + 0.0003 * t ** 3)[None, :, None].expand(2, 8, 1)
    kinematic = torch.cat([xy, heading], dim=-1).float()
    torch.testing.assert_close(head.fit_plan(kinematic, ego), kinematic, atol=2e-5, rtol=1e-5)

    jitter = torch.randn(2, 8, 3, generator=torch.Generator().manual_seed(3)) * torch.tensor([0.5, 0.5, 0.02])
    fitted = head.fit_plan(kinematic + jitter, ego).double()
    residual = (kinematic + jitter).double() - fitted
    fit_xy = torch.tensor(least_squares_fit(t.numpy(), (2, 3)))
    fit_h = torch.tensor(least_squares_fit(t.numpy(), (1, 2, 3)))
    assert (fit_xy @ residual[..., :2]).abs().max() < 1e-4  # metres: nothing of the basis is left (float32 rounding)
    assert (fit_h @ residual[..., 2:]).abs().max() < 1e-6
    assert (fitted - kinematic.double()).abs().max() < jitter.abs().max()

    h, _, hist, n0, ns = _inputs()
    plain = TrajectoryHead(tiny().backbone.dim, dataclasses.replace(tiny().head, plan_fit="none")).eval()
    plain.load_state_dict(head.state_dict())
    with torch.no_grad():
        torch.testing.assert_close(head.sample(h, ego, hist, n0, ns), head.fit_plan(plain.sample(h, ego, hist, n0, ns), ego))
    with pytest.raises(ValueError, match="head.plan_fit"):
        dataclasses.replace(tiny().head, plan_fit="spline")


def _install_ego_prior(model) -> None:
    from models.ego_mlp import EgoStatusMLP, install_prior

    install_prior(model, EgoStatusMLP(model.cfg.head.prior_hidden))


def _perturb_road_prior(model) -> None:
    with torch.no_grad():  # statistics away from the identity, so a dropped one would show
        for head in model.heads:
            head.road_readout.token_mean.normal_(0, 0.3)
            head.road_readout.out_std.uniform_(0.5, 2.0)


@pytest.mark.parametrize("target, setup, exit_index, start_scale",
                         [("ego-mlp-residual", _install_ego_prior, -1, 1.0),
                          ("road-mlp-residual", _perturb_road_prior, 2, 0.25)])
def test_a_prior_head_exports_to_a_head_graph_of_the_same_io_that_onnxruntime_matches(tmp_path, target, setup,
                                                                                      exit_index, start_scale):
    """Targets "ego-mlp-residual" and "road-mlp-residual" keep the bundle's head contract: the prior (for
    the second, its road readout of the `hidden` input too) and the start noise scale are computed inside
    the head graph (export.graphs.HeadGraph, the same inputs and output), and onnxruntime's plan equals
    PyTorch's."""
    import onnxruntime as ort

    from export.graphs import HeadGraph
    from export.onnx_export import export_graph
    from models.awam import AdaptiveWAM

    cfg = tiny()
    cfg = dataclasses.replace(cfg, head=dataclasses.replace(cfg.head, target=target, start_noise_scale=start_scale))
    torch.manual_seed(0)
    model = AdaptiveWAM(cfg).eval()
    setup(model)
    graph = HeadGraph(model, cfg.exits[exit_index]).eval()
    g = torch.Generator().manual_seed(5)
    inputs = {"hidden": torch.randn(1, 96, cfg.backbone.dim, generator=g),
              "ego_status": torch.tensor([[0.0, 1.0, 0.0, 0.0, 24.0, 0.3, -0.5, 0.1]]),
              "history": torch.tensor([[-6.0 * (3 - k) if j == 0 else 0.0 for k in range(4) for j in range(3)]]),
              "noise_init": torch.randn(1, 8, 3, generator=g),
              "noise_steps": torch.randn(1, len(cfg.head.ddim_timesteps), 8, 3, generator=g)}
    with torch.no_grad():
        ours = graph(*inputs.values())
    export_graph(graph, inputs, ["trajectory"], tmp_path / "head.onnx")
    session = ort.InferenceSession(str(tmp_path / "head.onnx"), providers=["CPUExecutionProvider"])
    assert [i.name for i in session.get_inputs()] == list(inputs)
    (theirs,) = session.run(None, {k: v.numpy() for k, v in inputs.items()})
    np.testing.assert_allclose(theirs, ours.numpy(), rtol=0, atol=2e-4)
