"""Scorer: dinov2_vits14 key table on meta, the hub's pos-embed rule, feature and batching; Gamma."""
from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from models.config import COMPONENTS, GammaConfig, tiny, wan22_ti2v_5b
from models.gamma import q_value
from models.scorer import DinoV2Encoder, TrajectoryScorer
from tests.reference import reference_table

TSV = reference_table("dinov2_vits14_state_dict.tsv")


def test_real_scorer_encoder_matches_dinov2_vits14_table():
    rows = [line.split("\t") for line in TSV.read_text().splitlines()[1:]]
    with torch.device("meta"):
        encoder = TrajectoryScorer(wan22_ti2v_5b()).encoder
    mine = [(k, "x".join(map(str, v.shape)), v.numel()) for k, v in encoder.state_dict().items()]
    assert [(k, s) for k, s, _ in mine] == [(r[0], r[1]) for r in rows]
    assert len(mine) == 175 and sum(n for *_, n in mine) == 22_056_576


def _encoder(**changes) -> DinoV2Encoder:
    torch.manual_seed(0)
    return DinoV2Encoder(dataclasses.replace(tiny().scorer, **changes))


def test_fixed_pos_embed_is_the_hub_bicubic_scale_factor_rule():
    enc = _encoder()  # 224 x 112 input: 8 rows x 16 columns of 14 px patches, native grid 16 x 16
    rows, cols, M, d = 8, 16, 16, enc.cfg.embed_dim
    with torch.no_grad():
        enc.pos_embed.normal_(0, 0.02)
        grid = enc.pos_embed[:, 1:].reshape(1, M, M, d).permute(0, 3, 1, 2)
        hub = F.interpolate(grid, scale_factor=((rows + 0.1) / M, (cols + 0.1) / M), mode="bicubic",
                            antialias=False)
        expected = torch.cat([enc.pos_embed[:, :1], hub.permute(0, 2, 3, 1).reshape(1, rows * cols, d)], 1)
        got = enc.fixed_pos_embed()
        assert got.shape == (1, 1 + rows * cols, d)
        assert torch.equal(got, expected)
        sized = F.interpolate(grid, size=(rows, cols), mode="bicubic", antialias=False)
        assert (sized - hub).abs().max() > 1e-4  # the offset changes the result: the rule is not size=
        no_offset = _encoder(interpolate_offset=0.0)
        no_offset.pos_embed.copy_(enc.pos_embed)
        assert torch.equal(no_offset.fixed_pos_embed()[:, 1:], sized.permute(0, 2, 3, 1).reshape(1, -1, d))
        native = _encoder(width=224, height=224)  # 16 x 16 = the native grid: unchanged
        assert torch.equal(native.fixed_pos_embed(), native.pos_embed)


def test_image_feature_is_cls_and_mean_patch_and_path_uses_fixed_pos_embed():
    scorer = TrajectoryScorer(tiny()).eval()
    image = torch.randn(2, 3, 112, 224)
    with torch.no_grad():
        feature = scorer.image_feature(image)
        tokens = scorer.encoder.forward_tokens(image, scorer.encoder.fixed_pos_embed())
        assert feature.shape == (2, 2 * tiny().scorer.embed_dim)
        torch.testing.assert_close(feature, torch.cat([tokens[:, 0], tokens[:, 1:].mean(1)], -1))
        torch.testing.assert_close(scorer.encoder(image), tokens[:, 0])
    with pytest.raises(ValueError, match="112x224"):
        scorer.image_feature(torch.randn(1, 3, 224, 224))


def test_components_batched_over_candidates_equal_one_by_one():
    torch.manual_seed(1)
    scorer = TrajectoryScorer(tiny()).eval()
    feature = torch.randn(2, scorer.feature_dim)
    trajs = torch.randn(2, 5, 8, 3) * torch.tensor([20.0, 5.0, 0.5])
    with torch.no_grad():
        batched = scorer.components(feature, trajs)
        assert batched.shape == (2, 5, 6)
        assert torch.all((batched > 0) & (batched < 1))
        for b in range(2):
            per_frame = scorer.components(feature[b], trajs[b])
            assert per_frame.shape == (5, 6)
            torch.testing.assert_close(per_frame, batched[b])
            for n in range(5):
                torch.testing.assert_close(scorer.components(feature[b:b + 1], trajs[b, n:n + 1])[0], batched[b, n])
        logits = scorer.score_logits(feature, trajs)
        torch.testing.assert_close(torch.sigmoid(logits), batched)
        assert list(scorer.heads) == list(COMPONENTS)
        # each component has its own head: changing one head's weights moves only that column
        scorer.heads["ttc"][2].bias += 1.0
        moved = scorer.score_logits(feature, trajs) - logits
        assert torch.allclose(moved[..., COMPONENTS.index("ttc")], torch.ones(2, 5))
        moved[..., COMPONENTS.index("ttc")] = 0
        assert moved.abs().max() == 0


def test_gamma_composition_numpy_and_torch():
    g = GammaConfig()
    comps = np.array([[1, 1, 1, 1, 1, 1], [1, 1, 1, 0.5, 1, 0], [0, 1, 1, 1, 1, 1], [0.9, 0.8, 1, 0.6, 0.7, 0.5]])
    expected = np.array([100.0, 62.5, 0.0, 100 * 0.9 * 0.8 * (5 * 0.7 + 5 * 0.6 + 2 * 0.5) / 12])
    np.testing.assert_allclose(q_value(comps, g), expected, rtol=1e-12)
    np.testing.assert_allclose(q_value(torch.tensor(comps), g).numpy(), expected, rtol=1e-12)
    assert q_value(comps[0], g) == pytest.approx(100.0)
    custom = GammaConfig(multiplicative=("nc",), weighted=(("ep", 1.0),))
    np.testing.assert_allclose(q_value(comps, custom), 100 * comps[:, 0] * comps[:, 4])
    with pytest.raises(ValueError, match="6 values"):
        q_value(np.ones(5), g)
    with pytest.raises(ValueError, match="unknown component"):
        q_value(comps, GammaConfig(multiplicative=("speed",)))


def _constant_speed_plans(speeds) -> torch.Tensor:
    """[len(speeds), 8, 3] straight plans at constant speed (m/s), poses every 0.5 s."""
    t = torch.arange(1, 9, dtype=torch.float32) * 0.5
    plans = torch.zeros(len(speeds), 8, 3)
    plans[..., 0] = torch.tensor(speeds, dtype=torch.float32)[:, None] * t
    return plans


def test_ratio_ep_form_reads_navsims_ratio_and_keeps_the_other_components():
    """scorer.ep_form "ratio": EP = min(1, x_T / ref) with ref = T v + 10 o (o the EP head's output, v the
    plan's start speed x_1 / dt), 1 where ref <= 5 m; the other five components are the logit form's."""
    from models.config import tiny_road, tiny_road_ep_ratio
    from models.scorer import EP_INDEX, PROGRESS_THRESHOLD_M, REFERENCE_SCALE_M
    from scenes.evaluator import PROGRESS_THRESHOLD_M as NAVSIM_THRESHOLD_M

    assert PROGRESS_THRESHOLD_M == NAVSIM_THRESHOLD_M
    with pytest.raises(ValueError, match="ep_form"):
        dataclasses.replace(tiny().scorer, ep_form="softmax")
    torch.manual_seed(3)
    ratio = TrajectoryScorer(tiny_road_ep_ratio()).eval()
    plain = TrajectoryScorer(tiny_road()).eval()
    plain.load_state_dict(ratio.state_dict())
    feature = torch.randn(2, ratio.feature_dim)
    plans = torch.stack([_constant_speed_plans([0.0, 1.0, 8.0, 20.0, 30.0])] * 2)
    plans[1, :, 4:, 0] *= 0.8  # the second frame's plans slow down after 2 s
    with torch.no_grad():
        out = ratio.score_logits(feature, plans)
        comps = ratio.components(feature, plans)
        reference = 4.0 * plans[..., 0, 0] / 0.5 + REFERENCE_SCALE_M * out[..., EP_INDEX]
        expected = torch.where(reference > 5.0, (plans[..., -1, 0] / reference.clamp_min(5.0)).clamp_max(1.0),
                               torch.ones_like(reference))
        torch.testing.assert_close(comps[..., EP_INDEX], expected)
        keep = [i for i in range(6) if i != EP_INDEX]
        torch.testing.assert_close(comps[..., keep], plain.components(feature, plans)[..., keep])
        torch.testing.assert_close(ratio.components(feature[1], plans[1]), comps[1])
        # a zero EP head reads ref = T v: a constant-speed plan is at the reference (EP 1), a slowing one below
        ratio.heads["ep"][2].weight.zero_()
        ratio.heads["ep"][2].bias.fill_(1.0)  # ref = T v + 10 m
        ep = ratio.components(feature, plans)[..., EP_INDEX]
        speeds = torch.tensor([0.0, 1.0, 8.0, 20.0, 30.0])
        ref = 4 * speeds + 10
        torch.testing.assert_close(ep[0], torch.where(ref > 5, 4 * speeds / ref, torch.ones(5)))
        assert torch.all(ep[1, 2:] < ep[0, 2:]) and torch.all((ep >= 0) & (ep <= 1))


def test_ratio_form_refit_loss_regresses_the_reference_and_drops_the_ep_bce():
    """models.scorer_fit.refit_loss: logit form = scorer_bce; ratio form = the other five components' BCE +
    smooth-L1 of the reference progress / 10 m, so a few steps on the EP head alone fit a known reference."""
    from models.config import tiny_road_ep_ratio
    from models.scorer import EP_INDEX
    from models.scorer_fit import refit_loss
    from models.train import scorer_bce

    torch.manual_seed(4)
    scorer = TrajectoryScorer(tiny_road_ep_ratio())
    feature = torch.randn(4, scorer.feature_dim)
    plans = torch.stack([_constant_speed_plans([5.0, 10.0, 15.0])] * 4)
    target = torch.rand(4, 3, 6)
    reference = torch.tensor([20.0, 40.0, 60.0, 80.0])[:, None]
    out = scorer.score_logits(feature, plans)
    keep = [i for i in range(6) if i != EP_INDEX]
    predicted = scorer.reference_progress(out[..., EP_INDEX], plans)
    manual = scorer_bce(out[..., keep], target[..., keep]) + F.smooth_l1_loss(predicted, reference.expand(-1, 3)) / 10
    assert refit_loss(scorer, out, plans, target, reference).item() == pytest.approx(manual.item(), rel=1e-6)
    target_ep_moved = target.clone()
    target_ep_moved[..., EP_INDEX] = 1 - target_ep_moved[..., EP_INDEX]
    assert refit_loss(scorer, out, plans, target_ep_moved, reference).item() == pytest.approx(manual.item(), rel=1e-6)
    optimizer = torch.optim.Adam(scorer.heads["ep"].parameters(), lr=1e-2)
    for _ in range(300):
        loss = refit_loss(scorer, scorer.score_logits(feature, plans), plans, target, reference)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    with torch.no_grad():
        fitted = scorer.reference_progress(scorer.score_logits(feature, plans)[..., EP_INDEX], plans)
    assert (fitted - reference).abs().max() < 2.0, fitted


def test_ratio_form_scorer_graph_matches_pytorch_in_onnxruntime(tmp_path):
    """The ratio EP is part of the exported scorer_traj graph (the runtime never sees the form): onnxruntime
    gives PyTorch's components on plans that cover both branches (ref <= 5 m and EP clamped at 1)."""
    import onnxruntime as ort

    from export.graphs import GraphSpec, ScorerTrajGraph
    from export.onnx_export import export_graph
    from models.config import tiny_road_ep_ratio
    from models.scorer import EP_INDEX

    torch.manual_seed(5)
    holder = torch.nn.Module()
    holder.scorer = TrajectoryScorer(tiny_road_ep_ratio()).eval()
    with torch.no_grad():  # the EP head reads ref = T v + a few cm: the standing plan has ref <= 5 m
        holder.scorer.heads["ep"][2].weight.mul_(0.01)
        holder.scorer.heads["ep"][2].bias.zero_()
    spec = GraphSpec("scorer_traj", "scorer_traj", ScorerTrajGraph(holder))
    feature = torch.randn(1, holder.scorer.feature_dim)
    plans = _constant_speed_plans([0.0, 0.5, 6.0, 14.0, 25.0, 33.0])
    plans[3, 4:, 0] *= 0.7
    inputs = {"image_feature": feature, "trajectories": plans}
    path = tmp_path / "scorer_traj.onnx"
    export_graph(spec.module, inputs, list(spec.output_names), path, dynamic_dims=spec.dynamic_dims)
    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    for n in (6, 2):
        feed = {"image_feature": feature.numpy(), "trajectories": plans[:n].numpy()}
        (got,) = session.run(None, feed)
        with torch.no_grad():
            want = holder.scorer.components(feature, plans[:n]).numpy()
        np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-6)
        if n == 6:
            assert want[0, EP_INDEX] == 1.0 and want[3, EP_INDEX] < 0.9  # ref <= 5 m; a plan that slows


def test_ratio_preset_shares_tiny_roads_random_base_and_the_joint_objective_refuses_it():
    """tiny-road-ep-ratio differs from tiny-road in scorer.ep_form (and name) only, so a seed's random-init
    base tensors are the same (a tiny-road checkpoint's scorer refit can sit on it); the planner stage's joint
    BCE objective, which would read the ratio head's output as a logit, refuses it."""
    from models.checkpoint import random_init_model
    from models.config import tiny_road, tiny_road_ep_ratio
    from models.train import ScorerObjective

    assert dataclasses.replace(tiny_road_ep_ratio(), name="tiny-road",
                               scorer=tiny_road().scorer) == tiny_road()
    a, b = random_init_model("tiny-road", 0).state_dict(), random_init_model("tiny-road-ep-ratio", 0).state_dict()
    assert list(a) == list(b) and all(torch.equal(a[k], b[k]) for k in a)
    with pytest.raises(ValueError, match="logit-form EP only"):
        ScorerObjective(TrajectoryScorer(tiny_road_ep_ratio()))


def _blend_parts(seed: int):
    """A blend-form scorer and the logit- and ratio-form scorers it is made of (random weights of `seed`)."""
    from models.config import tiny_road, tiny_road_ep_blend, tiny_road_ep_ratio
    from models.scorer_blend import branch_tensors

    torch.manual_seed(seed)
    logit, ratio = TrajectoryScorer(tiny_road()).eval(), TrajectoryScorer(tiny_road_ep_ratio()).eval()
    blend = TrajectoryScorer(tiny_road_ep_blend()).eval()
    prefixed = branch_tensors({"scorer." + k: v for k, v in ratio.state_dict().items()})
    branch = {k[len("scorer."):]: v for k, v in prefixed.items()}
    missing, unexpected = blend.load_state_dict({**logit.state_dict(), **branch}, strict=False)
    assert not missing and not unexpected
    return blend, logit, ratio


def test_blend_form_means_the_logit_ep_and_the_branch_ratio_ep():
    """scorer.ep_form "blend": the image feature is [own encoder's, the branch encoder's]; NC, DAC, DDC, TTC and
    comfort are the logit scorer's, EP the mean of its EP and the ratio scorer's (read from the branch's half of
    the feature); a feature of the wrong width is refused."""
    from models.scorer import BLEND_RATIO_WEIGHT, EP_INDEX

    blend, logit, ratio = _blend_parts(6)
    assert BLEND_RATIO_WEIGHT == 0.5 and blend.image_feature_dim == 2 * blend.feature_dim
    image = torch.randn(2, 3, blend.encoder.cfg.height, blend.encoder.cfg.width)
    plans = torch.stack([_constant_speed_plans([0.0, 3.0, 9.0, 18.0])] * 2)
    plans[1, :, 4:, 0] *= 0.8
    with torch.no_grad():
        feature = blend.image_feature(image)
        f_logit, f_ratio = logit.image_feature(image), ratio.image_feature(image)
        torch.testing.assert_close(feature, torch.cat([f_logit, f_ratio], dim=-1), rtol=0, atol=0)
        comps = blend.components(feature, plans)
        want_logit, want_ratio = logit.components(f_logit, plans), ratio.components(f_ratio, plans)
        keep = [i for i in range(6) if i != EP_INDEX]
        torch.testing.assert_close(comps[..., keep], want_logit[..., keep])
        torch.testing.assert_close(comps[..., EP_INDEX], 0.5 * want_logit[..., EP_INDEX] + 0.5 * want_ratio[..., EP_INDEX])
        torch.testing.assert_close(blend.components(feature[1], plans[1]), comps[1])
        torch.testing.assert_close(blend.score_logits(feature, plans), logit.score_logits(f_logit, plans))
    with pytest.raises(ValueError, match=f"\\[B, {blend.image_feature_dim}\\]"):
        blend.components(f_logit, plans)


def test_blend_preset_keeps_tiny_roads_random_draws_and_refuses_a_rebase_onto_it():
    """tiny-road-ep-blend builds its ratio branch last: every tiny-road random-init tensor of a seed is the same,
    so a tiny-road checkpoint's tensors carry over; a scorer-stage rebase onto the blend form is refused (a
    blend is composed), and the joint objective takes a blend (its logits are the logit reading's)."""
    from models.checkpoint import CheckpointError, check_rebase, random_init_model
    from models.train import ScorerObjective

    a, b = random_init_model("tiny-road", 0).state_dict(), random_init_model("tiny-road-ep-blend", 0)
    state = b.state_dict()
    assert list(state)[:len(a)] == list(a) and all(torch.equal(a[k], state[k]) for k in a)
    assert set(state) - set(a) and all(k.startswith("scorer.ratio_branch.") for k in set(state) - set(a))
    with pytest.raises(CheckpointError, match="awam blend"):
        check_rebase(Path(__file__).parents[1] / "models/default/tiny-default.safetensors", "tiny-road-ep-blend",
                     "scorer.ep_form")
    ScorerObjective(b.scorer)


def test_blend_scorer_graphs_match_pytorch_in_onnxruntime(tmp_path):
    """The blend's two encoders run in the scorer_image graph (one feature, both halves) and its branch in the
    scorer_traj graph: onnxruntime gives PyTorch's feature and components."""
    import onnxruntime as ort

    from export.graphs import ScorerImageGraph, ScorerTrajGraph
    from export.onnx_export import export_graph

    blend = _blend_parts(7)[0]
    holder = torch.nn.Module()
    holder.scorer = blend
    image = torch.randn(1, 3, blend.encoder.cfg.height, blend.encoder.cfg.width)
    with torch.no_grad():
        feature = blend.image_feature(image)
    plans = _constant_speed_plans([0.0, 0.5, 6.0, 14.0, 25.0])
    plans[3, 4:, 0] *= 0.7
    export_graph(ScorerImageGraph(holder), {"image": image}, ["image_feature"], tmp_path / "i.onnx")
    export_graph(ScorerTrajGraph(holder), {"image_feature": feature, "trajectories": plans}, ["components"],
                 tmp_path / "t.onnx", dynamic_dims={"trajectories": {0: "N"}, "components": {0: "N"}})
    opts = {"providers": ["CPUExecutionProvider"]}
    (got_feature,) = ort.InferenceSession(str(tmp_path / "i.onnx"), **opts).run(None, {"image": image.numpy()})
    np.testing.assert_allclose(got_feature, feature.numpy(), rtol=1e-4, atol=1e-5)
    session = ort.InferenceSession(str(tmp_path / "t.onnx"), **opts)
    for n in (5, 2):
        (got,) = session.run(None, {"image_feature": feature.numpy(), "trajectories": plans[:n].numpy()})
        with torch.no_grad():
            want = blend.components(feature, plans[:n]).numpy()
        np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-6)
