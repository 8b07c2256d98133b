"""Every random draw of one plan, made explicit (docs/contracts.md, "Noise policy").

The PyTorch reference and onnxruntime receive the same arrays, so a plan is reproducible from its seed.
"""
from __future__ import annotations

import hashlib
from collections.abc import Mapping

import numpy as np


def scene_seed(scene_id: str, base_seed: int = 0) -> int:
    """Per-scene plan seed: sha256 of f"{base_seed}:{scene_id}", first 4 bytes big-endian (stable in the scene id,
    so shards and reruns draw the same noise).

    Never plan a simulated scene with its simulator seed (`Scene.seed`): the simulator draws the traffic with
    numpy.random.default_rng(that seed), the same bit stream `draw_plan_noise` turns into the video noise, so the
    "pure noise" the backbone reads would carry the scene's own random draws (the vehicle density correlates
    0.76 with |video_noise[3]| over the 875 highway and exit scenes of train seed 0) and a head trained on it
    learns from them."""
    return int.from_bytes(hashlib.sha256(f"{base_seed}:{scene_id}".encode("utf-8")).digest()[:4], "big")


def video_noise_key() -> str:
    return "video_noise"


def head_noise_init_key(exit_block: int) -> str:
    return f"head_noise_init/{int(exit_block)}"


def head_noise_steps_key(exit_block: int) -> str:
    return f"head_noise_steps/{int(exit_block)}"


def noise_shapes(config: Mapping) -> dict[str, tuple[int, ...]]:
    """Key -> shape of every draw of `draw_plan_noise`, in draw order; ValueError for a bad config."""
    try:
        z_dim = int(config["image_encoder"]["z_dim"])
        camera = config["camera"]
        stride_t, stride_h, stride_w = (int(s) for s in camera["vae_stride"])
        latent_frames = 1 + (int(camera["num_frames"]) - 1) // stride_t
        h, w = int(camera["height"]) // stride_h, int(camera["width"]) // stride_w
        head = config["head"]
        traj_shape = (int(head["horizon"]), int(head["action_dim"]))
        n_steps = len(head["ddim_timesteps"])
        exits = [int(e) for e in config["exits"]]
    except (KeyError, TypeError, ValueError, ZeroDivisionError, OverflowError) as error:
        raise ValueError(f"config is not an AWAMConfig dict (missing or bad field: {error})") from None
    shapes = {video_noise_key(): (z_dim, latent_frames - 1, h, w)}
    for exit_block in exits:
        shapes[head_noise_init_key(exit_block)] = traj_shape
        shapes[head_noise_steps_key(exit_block)] = (n_steps, *traj_shape)
    return shapes


def draw_plan_noise(config: Mapping, seed: int, out: Mapping[str, np.ndarray] | None = None) -> Mapping[str, np.ndarray]:
    """Noise for one plan from `AWAMConfig.to_dict()` and a seed, drawn with numpy.random.default_rng(seed).

    Keys and draw order (each `rng.standard_normal(shape, dtype=float32)`, shapes from `noise_shapes`):
    1. "video_noise": [z, F_lat - 1, H/16, W/16], the future latent frames (z = image_encoder.z_dim,
       F_lat = 1 + (num_frames - 1) // vae_stride[0], H, W the camera size, strides from camera.vae_stride);
    2. for each exit e in config["exits"] order (1-based block counts, written in decimal):
       "head_noise_init/<e>": [horizon, action_dim] (the DDIM start x_T), then
       "head_noise_steps/<e>": [len(ddim_timesteps), horizon, action_dim] (used only where ddim_eta > 0).
    out: {key: C-contiguous float32 array of that shape} to draw into (the runtime passes views of its bound
    buffers); the values are the same as the returned arrays' (numpy fills `out` with the same draws).
    """
    shapes = noise_shapes(config)
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
    rng = np.random.default_rng(int(seed))
    if out is None:
        return {key: rng.standard_normal(shape, dtype=np.float32) for key, shape in shapes.items()}
    for key, shape in shapes.items():  # the same draws, in the same order, written into the caller's arrays
        target = out[key]
        if target.shape != shape or target.dtype != np.float32 or not target.flags.c_contiguous:
            raise ValueError(f"out['{key}'] must be C-contiguous float32 {shape}, got {target.dtype} {target.shape}")
        rng.standard_normal(dtype=np.float32, out=target)
    return out
