"""Wan2.2 backbone: state-dict table, RoPE / time embedding / schedule against the official formulas,
compact modulation against the per-token official form, resume equality, shapes, determinism."""
from __future__ import annotations

import copy
import dataclasses
from pathlib import Path

import numpy as np
import pytest
import torch

from models.backbone import WanBackbone
from tests.reference import reference_table
from models.config import tiny, wan22_ti2v_5b
from models.rope import apply_rope, axis_widths, pair_tables, rope_tables
from models.timestep import flow_unipc_timesteps, sinusoidal_embedding, sinusoidal_embedding_float64

REFERENCE = reference_table("wan22_ti2v5b_dit_state_dict.tsv")


pytestmark = pytest.mark.usefixtures("torch_one_thread")


@pytest.fixture(scope="module")
def tiny_model():
    torch.manual_seed(0)
    model = WanBackbone(tiny().backbone).eval()
    # The official init zeroes the video head; give it weights so the head path is tested for real.
    torch.nn.init.normal_(model.head.head.weight, std=0.02)
    with torch.no_grad():  # and non-zero text biases, so MLP(0) on padded rows is visible
        model.text_embedding[0].bias.normal_(std=0.1)
        model.text_embedding[2].bias.normal_(std=0.1)
    return model


def tiny_inputs(cfg, batch=1, seed=1):
    gen = torch.Generator().manual_seed(seed)
    h, w = cfg.camera.latent_hw
    latent = torch.randn(batch, cfg.backbone.in_dim, cfg.camera.latent_frames, h, w, generator=gen)
    context = torch.randn(batch, cfg.text.n_tokens, cfg.backbone.text_dim, generator=gen)
    return latent, context


# ---------------------------------------------------------------- state dict of the real preset

def test_real_preset_state_dict_equals_reference_table():
    with torch.device("meta"):
        model = WanBackbone(wan22_ti2v_5b().backbone)
    rows = [line.rstrip("\n").split("\t") for line in REFERENCE.read_text().splitlines()[1:] if line.strip()]
    ours = [(key, "x".join(str(n) for n in t.shape), str(t.numel())) for key, t in model.state_dict().items()]
    assert ours == [tuple(row) for row in rows]
    assert len(ours) == 825
    assert sum(p.numel() for p in model.parameters()) == 4_999_787_712
    assert list(model.buffers()) == []


# ---------------------------------------------------------------- RoPE vs the official complex code

def official_rope_apply(x: torch.Tensor, grid, head_dim: int) -> torch.Tensor:
    """rope_params + rope_apply of wan/modules/model.py, float64 complex (reference §3.4)."""
    def rope_params(max_len, dim, theta=10000):
        freqs = torch.outer(torch.arange(max_len, dtype=torch.float64),
                            1.0 / torch.pow(theta, torch.arange(0, dim, 2).to(torch.float64).div(dim)))
        return torch.polar(torch.ones_like(freqs), freqs)

    d = head_dim
    freqs = torch.cat([rope_params(1024, d - 4 * (d // 6)), rope_params(1024, 2 * (d // 6)),
                       rope_params(1024, 2 * (d // 6))], dim=1)
    n, c = x.size(2), x.size(3) // 2
    freqs = freqs.split([c - 2 * (c // 3), c // 3, c // 3], dim=1)
    f, h, w = grid
    seq_len = f * h * w
    x_i = torch.view_as_complex(x[0, :seq_len].to(torch.float64).reshape(seq_len, n, -1, 2))
    freqs_i = torch.cat([freqs[0][:f].view(f, 1, 1, -1).expand(f, h, w, -1),
                         freqs[1][:h].view(1, h, 1, -1).expand(f, h, w, -1),
                         freqs[2][:w].view(1, 1, w, -1).expand(f, h, w, -1)], dim=-1).reshape(seq_len, 1, -1)
    return torch.view_as_real(x_i * freqs_i).flatten(2)[None].float()


def test_axis_split_is_44_42_42_for_128():
    assert axis_widths(128) == (44, 42, 42)
    assert axis_widths(32) == (12, 10, 10)


@pytest.mark.parametrize("head_dim, grid", [(128, (3, 22, 40)), (32, (3, 4, 8)), (64, (31, 5, 7))])
def test_rope_matches_official_complex_float64(head_dim, grid):
    gen = torch.Generator().manual_seed(head_dim)
    length = grid[0] * grid[1] * grid[2]
    x = torch.randn(1, length, 2, head_dim, generator=gen)
    cos, sin = rope_tables(grid, head_dim)
    assert cos.dtype == torch.float32 and cos.shape == (length, head_dim // 2)
    ours = apply_rope(x, *pair_tables(cos, sin))
    reference = official_rope_apply(x, grid, head_dim)
    assert (ours - reference).abs().max().item() < 2e-6
    assert (ours - x).abs().max().item() > 0.1  # it does rotate


def test_rope_refuses_grid_beyond_table():
    with pytest.raises(ValueError, match="positions"):
        rope_tables((3, 65, 8), 32, max_positions=64)


# ---------------------------------------------------------------- time embedding and schedule

def test_time_embedding_matches_float64_reference_to_fp32_rounding():
    t = np.concatenate([np.arange(0, 1000, dtype=np.float64),
                        np.random.default_rng(0).uniform(0, 1000, 500).astype(np.float32).astype(np.float64)])
    for dim in (256, 64):
        ours = sinusoidal_embedding(torch.tensor(t, dtype=torch.float32), dim).double().numpy()
        reference = sinusoidal_embedding_float64(t, dim)
        assert np.abs(ours - reference).max() < 1e-6  # a plain fp32 cos(t * omega) is off by ~3e-5
    zero = sinusoidal_embedding(torch.zeros(()), 8)
    assert zero.tolist() == [1.0] * 4 + [0.0] * 4  # cos first


def test_flow_unipc_schedule_matches_official_values():
    steps40, sigmas40 = flow_unipc_timesteps(40, 5.0)
    assert steps40.dtype == torch.int64 and sigmas40.dtype == torch.float32 and sigmas40.shape == (41,)
    assert steps40.tolist() == [999, 994, 989, 983, 978, 972, 965, 959, 952, 944, 937, 929, 920, 911, 902, 892,
                                882, 870, 859, 846, 833, 818, 803, 786, 768, 749, 728, 706, 681, 654, 624, 591,
                                555, 514, 468, 416, 356, 288, 208, 113]
    assert sigmas40[16].item() == pytest.approx(0.882093, abs=1e-6)
    assert sigmas40[17].item() == pytest.approx(0.870948, abs=1e-6)
    assert sigmas40[-1].item() == 0.0
    steps50, sigmas50 = flow_unipc_timesteps(50, 5.0)
    assert steps50.tolist()[:20] == [999, 995, 991, 987, 982, 978, 973, 968, 963, 957, 952, 946, 940, 934, 927,
                                     920, 913, 906, 898, 890]
    assert steps50.tolist()[-5:] == [356, 302, 241, 172, 92]
    assert sigmas50[16].item() == pytest.approx(0.913733, abs=1e-6)
    assert sigmas50[17].item() == pytest.approx(0.906344, abs=1e-6)


@pytest.mark.parametrize("make", [tiny, wan22_ti2v_5b])
def test_config_noise_level_is_the_schedule_value(make):
    noise = make().noise
    steps, sigmas = flow_unipc_timesteps(noise.sampling_steps, noise.shift, noise.num_train_timesteps)
    assert noise.index_base == 0
    assert float(steps[noise.s_star]) == noise.timestep
    assert sigmas[noise.s_star].item() == pytest.approx(noise.sigma, abs=1e-6)


# ---------------------------------------------------------------- compact modulation == official per token

def official_block(block, x, e0_tokens, context, cos, sin):
    """WanAttentionBlock.forward with per-token modulation e0_tokens [B, L, 6, D] (reference §3.6)."""
    mods = (block.modulation[None] + e0_tokens).unbind(2)
    h = block.norm1(x) * (1 + mods[1]) + mods[0]
    x = x + block.self_attn(h, h, cos, sin) * mods[2]
    x = x + block.cross_attn(block.norm3(x), context)
    return x + block.ffn(block.norm2(x) * (1 + mods[4]) + mods[3]) * mods[5]


def test_compact_modulation_equals_per_token_official_form(tiny_model):
    cfg = tiny()
    latent, context = tiny_inputs(cfg, batch=2)
    with torch.no_grad():
        x, grid = tiny_model.patchify(latent)
        n_first = grid[1] * grid[2]
        e, e0 = tiny_model.time_rows(870.0)
        ctx = tiny_model.embed_text(context)
        cos, sin = tiny_model.rope(grid)
        # per-token timesteps as the official i2v path builds them: 0 on the first frame, t elsewhere
        t_tokens = torch.full((x.shape[1],), 870.0)
        t_tokens[:n_first] = 0
        e_tok = tiny_model.time_embedding(sinusoidal_embedding(t_tokens, cfg.backbone.freq_dim))
        e0_tok = tiny_model.time_projection(e_tok).unflatten(1, (6, cfg.backbone.dim))[None]
        block = tiny_model.blocks[3]
        ours = block(x, e0, n_first, ctx, cos, sin)
        reference = official_block(block, x, e0_tok, ctx, cos, sin)
        assert (ours - reference).abs().max().item() < 1e-5
        # head: m = modulation + e per token, shift = m[0], scale = m[1]
        m = tiny_model.head.modulation[None] + e_tok[None, :, None, :]
        head_ref = tiny_model.head.head(tiny_model.head.norm(ours) * (1 + m[:, :, 1]) + m[:, :, 0])
        assert (tiny_model.head(ours, e, n_first) - head_ref).abs().max().item() < 1e-5


@pytest.mark.parametrize("dtype, tol", [(torch.float32, 5e-6), (torch.float64, 5e-14)])
def test_block_and_head_equal_the_official_per_token_form_on_the_same_rows(tiny_model, dtype, tol):
    """With each token's row of the compact e0 (or of the per-sample rows) copied out, the official
    per-token modulation gives the block's and the head's numbers: the gathered rows, the 1 added to the
    scale chunk and the matmul pair swap of RoPE change no value (they are in fact bit-identical here)."""
    cfg = tiny()
    model = copy.deepcopy(tiny_model).to(dtype)
    latent, context = tiny_inputs(cfg, batch=2)
    with torch.no_grad():
        x, grid = model.patchify(latent.to(dtype))
        n_first, length = grid[1] * grid[2], x.shape[1]
        ctx = model.embed_text(context.to(dtype))
        cos, sin = (t.to(dtype) for t in model.rope(grid))
        row = (torch.arange(length) >= n_first).long()  # the official per-token timestep: 0, then t*
        e, e0 = (t.to(dtype) for t in tiny_model.time_rows(870.0))  # [2, D], [2, 6, D]
        e_s, e0_s = (t.to(dtype) for t in tiny_model.time_rows_per_sample(torch.tensor([870.0, 300.0])))
        cases = [(e, e0, e[row][None].expand(2, -1, -1), e0[row][None].expand(2, -1, -1, -1)),
                 (e_s, e0_s, e_s[:, :, 0][row].transpose(0, 1), e0_s[:, :, 0][row].transpose(0, 1))]
        for e_rows, e0_rows, e_tok, e0_tok in cases:  # e_tok [B, L, D], e0_tok [B, L, 6, D]
            block = model.blocks[3]
            ours = block(x, e0_rows, n_first, ctx, cos, sin)
            assert (ours - official_block(block, x, e0_tok, ctx, cos, sin)).abs().max().item() <= tol
            m = model.head.modulation[None] + e_tok[:, :, None, :]
            head_ref = model.head.head(model.head.norm(ours) * (1 + m[:, :, 1]) + m[:, :, 0])
            assert (model.head(ours, e_rows, n_first) - head_ref).abs().max().item() <= tol
            assert ours.dtype == dtype and (ours - x).abs().max().item() > 1e-3


def test_text_context_is_zero_padded_before_the_mlp(tiny_model):
    cfg = tiny().backbone
    context = torch.randn(1, 5, cfg.text_dim)
    with torch.no_grad():
        ours = tiny_model.embed_text(context)
        padded = torch.cat([context, torch.zeros(1, cfg.text_len - 5, cfg.text_dim)], dim=1)
        assert ours.shape == (1, cfg.text_len, cfg.dim)
        assert torch.equal(ours, tiny_model.text_embedding(padded))
        assert ours[0, -1].abs().max() > 0  # padded rows are MLP(0), not zero
    with pytest.raises(ValueError, match="text_len"):
        tiny_model.embed_text(torch.zeros(1, cfg.text_len + 1, cfg.text_dim))


def test_patchify_and_unpatchify_orders(tiny_model):
    cfg = tiny().backbone
    frames, rows, cols, c = 2, 3, 4, cfg.out_dim
    tokens = torch.arange(frames * rows * cols * 4 * c, dtype=torch.float32).reshape(1, frames * rows * cols, 4 * c)
    video = tiny_model.unpatchify(tokens, (frames, rows, cols))
    assert video.shape == (1, c, frames, 2 * rows, 2 * cols)
    for f, h, w, q, r, ch in [(0, 0, 0, 0, 0, 0), (1, 2, 3, 1, 0, 5), (1, 1, 2, 0, 1, c - 1)]:
        token = f * rows * cols + h * cols + w  # frame-major token order
        assert video[0, ch, f, 2 * h + q, 2 * w + r] == tokens[0, token, (q * 2 + r) * c + ch]
    latent = torch.randn(1, cfg.in_dim, 2, 6, 8)
    with torch.no_grad():
        x, grid = tiny_model.patchify(latent)
        direct = torch.nn.functional.conv3d(latent[:, :, 1:2, 2:4, 4:6], tiny_model.patch_embedding.weight,
                                            tiny_model.patch_embedding.bias)
    assert grid == (2, 3, 4) and x.shape == (1, 24, cfg.dim)
    assert torch.allclose(x[0, 1 * 12 + 1 * 4 + 2], direct.flatten(), atol=1e-6)


# ---------------------------------------------------------------- execution: resume, shapes, determinism

def prepared(model, cfg, latent, context):
    x, grid = model.patchify(latent)
    e, e0 = model.time_rows(cfg.noise.timestep)
    cos, sin = model.rope(grid)
    return x, grid, e, e0, grid[1] * grid[2], model.embed_text(context), cos, sin


def test_resuming_from_a_cached_hidden_state_equals_one_uninterrupted_run(tiny_model):
    cfg = tiny()
    latent, context = tiny_inputs(cfg)
    with torch.no_grad():
        x, grid, e, e0, n_first, ctx, cos, sin = prepared(tiny_model, cfg, latent, context)
        full = tiny_model.run_blocks(x, 0, 30, e0, n_first, ctx, cos, sin)
        at_9 = tiny_model.run_blocks(x, 0, 9, e0, n_first, ctx, cos, sin)
        resumed = tiny_model.run_blocks(at_9, 9, 30, e0, n_first, ctx, cos, sin)
        hidden, previous = x, 0
        for exit_block in cfg.exits:
            hidden = tiny_model.run_blocks(hidden, previous, exit_block, e0, n_first, ctx, cos, sin)
            previous = exit_block
    assert torch.equal(resumed, full)
    assert torch.equal(hidden, full)
    assert not torch.equal(at_9, full)
    with pytest.raises(ValueError, match="block range"):
        tiny_model.run_blocks(x, 9, 31, e0, n_first, ctx, cos, sin)


def test_forward_shapes_dtype_and_determinism(tiny_model):
    cfg = tiny()
    latent, context = tiny_inputs(cfg, batch=2)
    with torch.no_grad():
        velocity = tiny_model(latent, cfg.noise.timestep, context)
        again = tiny_model(latent, torch.tensor(cfg.noise.timestep), context)
        x, grid, e, e0, n_first, ctx, cos, sin = prepared(tiny_model, cfg, latent, context)
        by_parts = tiny_model.video_head(tiny_model.run_blocks(x, 0, 30, e0, n_first, ctx, cos, sin), e, n_first, grid)
    assert velocity.shape == latent.shape and velocity.dtype == torch.float32
    assert torch.isfinite(velocity).all() and velocity.abs().max() > 0
    assert torch.equal(velocity, again) and torch.equal(velocity, by_parts)
    assert e.shape == (2, cfg.backbone.dim) and e0.shape == (2, 6, cfg.backbone.dim)
    assert cos.shape == (x.shape[1], 1, cfg.backbone.head_dim)
    torch.manual_seed(0)
    rebuilt = WanBackbone(cfg.backbone)
    assert all(torch.equal(a, b) for (k, a), (_, b) in zip(rebuilt.state_dict().items(),
                                                           tiny_model.state_dict().items()) if not k.startswith(("head.head.weight", "text_embedding")))


def test_first_frame_tokens_see_timestep_zero(tiny_model):
    """Changing t* changes the rows of the noisy frames; with n_first = L every token uses row 0 (t = 0)."""
    cfg = tiny()
    latent, context = tiny_inputs(cfg)
    with torch.no_grad():
        x, grid = tiny_model.patchify(latent)
        ctx = tiny_model.embed_text(context)
        cos, sin = tiny_model.rope(grid)
        length = x.shape[1]
        outs = [tiny_model.run_blocks(x, 0, 2, tiny_model.time_rows(t)[1], length, ctx, cos, sin) for t in (870.0, 500.0)]
    assert torch.equal(outs[0], outs[1])


def test_backbone_config_refuses_unsplittable_heads():
    with pytest.raises(ValueError, match="heads of even width"):
        dataclasses.replace(tiny().backbone, num_heads=3)
    with pytest.raises(ValueError, match="freq_dim"):
        dataclasses.replace(tiny().backbone, freq_dim=63)


def test_the_cached_rope_pair_swap_is_usable_by_autograd_after_an_inference_mode_forward():
    """The pair-swap matrix is cached on first use; when that first use is under torch.inference_mode (the
    training feature pass), a later forward with autograd (LoRA training) must still work."""
    from models.rope import apply_rope, pair_swap

    pair_swap.cache_clear()
    x = torch.randn(1, 3, 2, 6)
    cos, sin = torch.ones(3, 1, 6), torch.zeros(3, 1, 6)
    with torch.inference_mode():
        apply_rope(x, cos, sin)
    w = torch.randn(6, 6, requires_grad=True)
    apply_rope(x @ w, cos, sin).sum().backward()
    assert w.grad is not None
