"""Caption builder (paper appendix), tokenizer, and the tiny text encoder standing in for umT5."""
from __future__ import annotations

import dataclasses
import subprocess
import sys

import numpy as np
import pytest
import torch

from models.config import tiny
from models.text_encoder import TinyTextEncoder
from runtime.text import PAD_ID, UNK_ID, VOCAB, VOCAB_SIZE, all_captions, build_caption, split_words, tokenize


def history(speed_mps=5.0, oldest=(-6.0, 0.0, 0.0), vy_mps=0.0):
    """[4, 7] with the oldest pose given, the current pose at the origin and the current velocity."""
    h = np.zeros((4, 7), dtype=np.float32)
    h[0, :3] = oldest
    h[1, :3] = np.asarray(oldest) * 2 / 3
    h[2, :3] = np.asarray(oldest) / 3
    h[-1, 3], h[-1, 4] = speed_mps, vy_mps
    return h


@pytest.mark.parametrize("speed, motion", [
    (0.0, "stationary"), (0.49, "stationary"), (0.5, "slowly"), (2.99, "slowly"), (3.0, "cruising"),
    (7.99, "cruising"), (8.0, "fast"), (25.0, "fast"),
])
def test_speed_bands_lower_bound_inclusive(speed, motion):
    assert build_caption(history(speed)) == f"Vehicle {motion} at {speed:.1f} m/s in urban environment."


def test_speed_is_the_norm_of_the_current_velocity():
    assert build_caption(history(3.0, vy_mps=4.0)) == "Vehicle cruising at 5.0 m/s in urban environment."
    assert build_caption(history(-2.0)).startswith("Vehicle slowly at 2.0")


def test_turn_rule_threshold_and_side():
    # straight: the current position is 0 m lateral in the oldest frame
    assert "turning" not in build_caption(history(5.0, oldest=(-6.0, 0.0, 0.0)))
    # the oldest pose 0.3 m to the right of us means we moved 0.3 m left: not more than the threshold
    assert "turning" not in build_caption(history(5.0, oldest=(-6.0, -0.3, 0.0)))
    assert build_caption(history(5.0, oldest=(-6.0, -0.31, 0.0))) == \
        "Vehicle cruising turning left at 5.0 m/s in urban environment."
    assert build_caption(history(5.0, oldest=(-6.0, 0.31, 0.0))) == \
        "Vehicle cruising turning right at 5.0 m/s in urban environment."
    exact = history(5.0, oldest=(-6.0, -0.3, 0.0)).astype(np.float64)
    exact[0, 1] = -0.3  # float64 0.3 is below float32 0.3: still not beyond the limit
    assert "turning" not in build_caption(exact)
    exact[0, 1] = -0.3001
    assert "turning left" in build_caption(exact)


def test_left_turn_on_an_arc_reads_left():
    """A left turn on a circle of radius 20 m: the oldest pose lies behind and to the LEFT in the current
    frame (y > 0), yet the lateral displacement in the oldest frame is to the left."""
    radius, theta = 20.0, -0.4  # 0.4 rad of arc behind the current pose
    oldest = (radius * np.sin(theta), radius * (1 - np.cos(theta)), theta)
    assert oldest[1] > 0
    assert "turning left" in build_caption(history(5.0, oldest=oldest))
    mirrored = (oldest[0], -oldest[1], -oldest[2])
    assert "turning right" in build_caption(history(5.0, oldest=mirrored))


def test_bands_and_threshold_come_from_the_config():
    cfg = dataclasses.replace(tiny(), caption_speed_bands_mps=(1.0, 2.0, 4.0), caption_turn_threshold_m=1.0)
    caption = build_caption(history(3.0, oldest=(-6.0, -0.5, 0.0)), cfg.to_dict())
    assert caption == "Vehicle cruising at 3.0 m/s in urban environment."
    assert build_caption(history(3.0), speed_bands_mps=(0.5, 3.5, 8.0)).startswith("Vehicle slowly")
    with pytest.raises(ValueError, match="caption_speed_bands_mps"):
        build_caption(history(), {"exits": [30]})


def test_refuses_bad_history():
    with pytest.raises(ValueError, match=r"\[N, 7\]"):
        build_caption(np.zeros((4, 6)))
    bad = history()
    bad[-1, 3] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        build_caption(bad)


def test_tokenizer_ids_padding_unknown_and_truncation():
    caption = "Vehicle cruising turning left at 12.5 m/s in urban environment."
    words = split_words(caption)
    assert words == ["vehicle", "cruising", "turning", "left", "at", "1", "2", ".", "5", "m/s", "in", "urban",
                     "environment", "."]
    ids = tokenize(caption, 16)
    assert ids.dtype == np.int64 and ids.shape == (16,)
    assert ids[:14].tolist() == [VOCAB[w] for w in words] and ids[14:].tolist() == [PAD_ID, PAD_ID]
    assert len(set(VOCAB.values())) == len(VOCAB) and max(VOCAB.values()) == VOCAB_SIZE - 1
    assert min(VOCAB.values()) > UNK_ID > PAD_ID
    assert tokenize("Vehicle flying", 4).tolist() == [VOCAB["vehicle"], UNK_ID, PAD_ID, PAD_ID]
    assert tokenize(caption, 3).tolist() == [VOCAB[w] for w in words[:3]]
    with pytest.raises(ValueError):
        tokenize(caption, 0)


def test_every_producible_caption_fits_tiny_without_unknown_words():
    n_tokens = tiny().text.n_tokens
    for caption in all_captions():
        ids = tokenize(caption, n_tokens)
        assert UNK_ID not in ids.tolist() and ids[-1] == PAD_ID


def _swept_captions(config=None, top_mps=45.0):
    """Every caption build_caption returns on a 5 mm/s speed sweep (plus each band limit and its float32
    neighbours) to above the max speed, for straight, left and right histories."""
    from runtime.text import DEFAULT_SPEED_BANDS_MPS

    bands = (config or {}).get("caption_speed_bands_mps", DEFAULT_SPEED_BANDS_MPS)
    speeds = set(np.round(np.arange(0.0, top_mps, 0.005), 3).tolist())
    for b in bands:
        b32 = np.float32(b)
        speeds |= {float(np.nextafter(b32, -np.inf)), float(b32), float(np.nextafter(b32, np.inf))}
    out = set()
    for lateral in (-1.0, 0.0, 1.0):
        rows = np.repeat(history(0.0, oldest=(-6.0, lateral, 0.0))[None], len(speeds), axis=0)
        for h, v in zip(rows, sorted(speeds)):
            h[-1, 3] = v
            out.add(build_caption(h, config))
    return out


def test_all_captions_are_exactly_the_captions_the_builder_produces():
    table = all_captions()
    assert len(table) == len(set(table)) == 1212 and table == sorted(table)
    assert set(table) == _swept_captions()
    # band limits that fall inside a printed speed's rounding interval give two motions at that speed
    assert {"Vehicle cruising at 8.0 m/s in urban environment.", "Vehicle fast at 8.0 m/s in urban environment.",
            "Vehicle stationary at 0.5 m/s in urban environment.",
            "Vehicle slowly at 0.5 m/s in urban environment."} <= set(table)


def test_all_captions_follow_the_config_limits():
    cfg = dataclasses.replace(tiny(), caption_speed_bands_mps=(1.0, 2.25, 4.0), caption_max_speed_mps=6.0)
    table = all_captions(cfg.to_dict())
    swept = _swept_captions(cfg.to_dict(), top_mps=8.0)
    assert swept <= set(table)  # 2.25 sits on a rounding boundary: the table may list one extra caption
    assert len(set(table) - swept) <= 3
    assert max(float(c.split(" at ")[1].split()[0]) for c in table) == 6.0


def test_printed_speed_is_clipped_at_the_max_speed():
    assert build_caption(history(55.0)) == "Vehicle fast at 40.0 m/s in urban environment."
    assert build_caption(history(39.97)) == "Vehicle fast at 40.0 m/s in urban environment."
    assert build_caption(history(12.0), max_speed_mps=10.0) == "Vehicle fast at 10.0 m/s in urban environment."
    legacy = {k: v for k, v in tiny().to_dict().items() if k != "caption_max_speed_mps"}  # older configs
    assert build_caption(history(55.0), legacy).endswith("at 40.0 m/s in urban environment.")
    with pytest.raises(ValueError, match="max speed"):
        build_caption(history(5.0), max_speed_mps=float("nan"))


def test_runtime_text_and_noise_do_not_import_torch():
    code = "import sys, runtime.text, runtime.noise; sys.exit('torch' in sys.modules)"
    assert subprocess.run([sys.executable, "-c", code]).returncode == 0


def test_tiny_text_encoder_shapes_masking_and_zero_pad_rows():
    cfg = tiny()
    torch.manual_seed(0)
    encoder = TinyTextEncoder(cfg.text, cfg.backbone.text_dim).eval()
    caption = build_caption(history(5.0))
    ids = torch.from_numpy(tokenize(caption, cfg.text.n_tokens))[None]
    n_real = int((ids != PAD_ID).sum())
    with torch.no_grad():
        out = encoder(ids)
        trimmed = encoder(ids[:, :n_real])
        other = encoder(torch.from_numpy(tokenize(build_caption(history(9.0)), cfg.text.n_tokens))[None])
    assert out.shape == (1, cfg.text.n_tokens, cfg.backbone.text_dim) and out.dtype == torch.float32
    assert torch.all(out[0, n_real:] == 0) and out[0, :n_real].abs().min() >= 0 and out[0, 0].abs().max() > 0
    assert torch.allclose(out[:, :n_real], trimmed, atol=1e-6)  # pads are masked: as if trimmed
    assert not torch.allclose(out, other)
    with pytest.raises(ValueError, match="n_tokens"):
        encoder(torch.zeros(1, cfg.text.n_tokens + 1, dtype=torch.int64))
