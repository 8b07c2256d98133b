"""Plan noise: the documented keys, shapes, dtypes and draw order, reproducible from the seed."""
from __future__ import annotations

import numpy as np
import pytest

from models.config import tiny, wan22_ti2v_5b
from runtime.noise import draw_plan_noise


def test_keys_shapes_and_draw_order_follow_the_contract():
    config = tiny().to_dict()
    noise = draw_plan_noise(config, 7)
    exits = config["exits"]
    expected_keys = ["video_noise"] + [k for e in exits for k in (f"head_noise_init/{e}", f"head_noise_steps/{e}")]
    assert list(noise) == expected_keys
    assert noise["video_noise"].shape == (16, 2, 8, 16)
    assert all(v.dtype == np.float32 for v in noise.values())
    assert all(noise[f"head_noise_init/{e}"].shape == (8, 3) for e in exits)
    assert all(noise[f"head_noise_steps/{e}"].shape == (5, 8, 3) for e in exits)
    rng = np.random.default_rng(7)  # the same draws, in the contract's order
    replay = [rng.standard_normal(v.shape, dtype=np.float32) for v in noise.values()]
    assert all(np.array_equal(a, b) for a, b in zip(replay, noise.values()))


def test_same_seed_same_noise_other_seed_other_noise():
    config = tiny().to_dict()
    a, b, c = draw_plan_noise(config, 3), draw_plan_noise(config, 3), draw_plan_noise(config, 4)
    assert all(np.array_equal(a[k], b[k]) for k in a)
    assert not np.array_equal(a["video_noise"], c["video_noise"])
    assert not np.array_equal(a["head_noise_init/5"], a["head_noise_init/9"])


def test_real_preset_video_noise_shape():
    assert draw_plan_noise(wan22_ti2v_5b().to_dict(), 0)["video_noise"].shape == (48, 2, 44, 80)


def test_refuses_bad_config_or_seed():
    config = tiny().to_dict()
    del config["camera"]
    with pytest.raises(ValueError, match="camera"):
        draw_plan_noise(config, 0)
    with pytest.raises(ValueError, match="seed"):
        draw_plan_noise(tiny().to_dict(), -1)
    with pytest.raises(ValueError, match="seed"):
        draw_plan_noise(tiny().to_dict(), 1.5)


def test_drawing_into_caller_arrays_gives_the_same_draws_and_refuses_a_wrong_shape():
    config = tiny().to_dict()
    want = draw_plan_noise(config, 11)
    out = {key: np.full(value.shape, np.nan, dtype=np.float32) for key, value in want.items()}
    assert draw_plan_noise(config, 11, out=out) is out
    for key, value in want.items():
        assert np.array_equal(out[key].view(np.uint32), value.view(np.uint32)), key
    out["video_noise"] = np.zeros((1, *want["video_noise"].shape), dtype=np.float32)
    with pytest.raises(ValueError, match="video_noise"):
        draw_plan_noise(config, 11, out=out)
