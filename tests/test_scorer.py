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
