"""Video generation with a bundle's `--with-video` graphs (onnxruntime only) and its frame metrics.

The sampler of models/imagine.py, step for step, through the runtime's stage table: the current frame goes
through `image_encoder` once; every step runs, for the caption's text context and then for the empty
caption's (zeros), the `video_prologue` (taking the step's timestep), all six backbone segments and the
`video_head` on the same bound buffers the planner uses (hidden#0/#1, e0, context), combines the two
velocities by classifier-free guidance and takes the Euler step on the host; finally `image_decoder`
decodes each future latent frame. The schedule (integer timesteps and float sigmas) and the guidance scale
come from the manifest's `video` block, written by the exporter from the PyTorch schedule.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import cv2
import numpy as np

from runtime.noise import draw_plan_noise, video_noise_key
from runtime.preprocess import backbone_input
from runtime.text import build_caption

FUTURE_FRAME_INDEX = (3, 7)
"""future_camera rows (t = 0.5 ... 4 s) of latent frames 1 and 2: the frames at 2 s and 4 s."""
FUTURE_FRAME_TIMES_S = (2.0, 4.0)


def psnr(a: np.ndarray, b: np.ndarray) -> float:
    """PSNR in dB of two uint8 images of one shape: 10 log10(255^2 / MSE) (inf when equal)."""
    mse = float(np.mean((np.asarray(a, np.float64) - np.asarray(b, np.float64)) ** 2))
    return math.inf if mse == 0 else 10.0 * math.log10(255.0**2 / mse)


def cfg_combine(cond: np.ndarray, uncond: np.ndarray, scale: float) -> np.ndarray:
    """uncond + scale * (cond - uncond) (models.flow_matching.cfg_combine)."""
    return uncond + np.float32(scale) * (cond - uncond)


def frame_metrics(current: np.ndarray, imagined: np.ndarray, truth: np.ndarray) -> list[dict]:
    """Per future frame k: PSNR of imagined[k] and of the current frame (copy baseline) against truth[k]."""
    return [{"t_s": FUTURE_FRAME_TIMES_S[k], "imagined_psnr_db": round(psnr(imagined[k], truth[k]), 3),
             "copy_current_psnr_db": round(psnr(current, truth[k]), 3)} for k in range(len(truth))]


def strip_image(current: np.ndarray, imagined: np.ndarray, truth: np.ndarray, metrics: list[dict],
                title: str = "") -> np.ndarray:
    """RGB uint8 picture: row 1 the real frames (now, 2 s, 4 s), row 2 the current frame and the imagined
    ones, each future tile labelled with its PSNR (imagined) and the copy baseline's."""
    h, w = current.shape[:2]
    band = 18

    def tile(image, label):
        out = np.zeros((h + band, w, 3), np.uint8)
        out[band:] = image
        cv2.putText(out, label, (4, 13), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (255, 255, 255), 1, cv2.LINE_AA)
        return out

    real = [tile(current, "real now")] + [tile(f, f"real {FUTURE_FRAME_TIMES_S[k]:g} s") for k, f in enumerate(truth)]
    imag = [tile(current, "input (t = 0)")] + [
        tile(f, f"imagined {FUTURE_FRAME_TIMES_S[k]:g} s {metrics[k]['imagined_psnr_db']:.1f} dB "
                f"(copy {metrics[k]['copy_current_psnr_db']:.1f})") for k, f in enumerate(imagined)]
    grid = np.concatenate([np.concatenate(real, axis=1), np.concatenate(imag, axis=1)], axis=0)
    if title:
        head = np.zeros((band, grid.shape[1], 3), np.uint8)
        cv2.putText(head, title, (4, 13), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (255, 255, 0), 1, cv2.LINE_AA)
        grid = np.concatenate([head, grid], axis=0)
    return grid


def write_png(path: str, rgb: np.ndarray) -> None:
    if not cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)):
        raise OSError(f"{path}: could not write the PNG")


@dataclass
class VideoResult:
    frames: np.ndarray
    """uint8 [F_lat - 1, H, W, 3] decoded future frames (t = 2 s, 4 s)."""
    latents: np.ndarray
    """float32 [z, F_lat - 1, h, w] the sampled future latents."""
    caption: str
    timings_ms: dict[str, float] = field(default_factory=dict)
    total_ms: float = 0.0


class VideoGenerator:
    """The 40-step TI2V sampler on a runtime.planner.Runtime whose bundle has the video graphs."""

    def __init__(self, runtime) -> None:
        video = runtime.bundle.manifest.get("video")
        if video is None:
            raise ValueError(f"{runtime.bundle.root}: bundle has no video graphs (export with --with-video)")
        self.runtime = runtime
        self.timesteps = np.asarray(video["timesteps"], dtype=np.float32)
        self.sigmas = np.asarray(video["sigmas"], dtype=np.float64)
        self.guidance = float(video["guidance"])
        self.exits = runtime.bundle.exits
        store = runtime.runner.store
        self.uncond = np.zeros(store.shape("text_context"), np.float32)

    def step(self, x: np.ndarray, cond: np.ndarray, index: int) -> np.ndarray:
        """One sampler step on the bound buffers (the image encoder must have run): x [z, F-1, h, w] at
        sigmas[index] -> x at sigmas[index + 1]; cond is the caption's text context [1, n, text_dim]."""
        run, store = self.runtime.runner.run, self.runtime.runner.store
        store.write("timestep", np.array([self.timesteps[index]], np.float32))
        store.write("video_latent", x)
        velocities = []
        for context in (cond, self.uncond):
            store.write("text_context", context)
            run("video_prologue")
            for b in self.exits:
                run(f"segment@{b}")
            run("video_head")
            velocities.append(store.read("velocity")[0, :, 1:])
        v = cfg_combine(velocities[0], velocities[1], self.guidance)
        return (x + np.float32(self.sigmas[index + 1] - self.sigmas[index]) * v).astype(np.float32)

    def prepare(self, image_uint8_rgb: np.ndarray, ego_history) -> tuple[np.ndarray, str]:
        """Encode the current frame into the bound `latent` buffer; return the caption's text context
        [1, n, text_dim] and the caption."""
        runtime = self.runtime
        store = runtime.runner.store
        store.write("backbone_image", backbone_input(image_uint8_rgb, runtime.preprocessing["backbone"]))
        caption = build_caption(np.asarray(ego_history, np.float32), runtime.config)
        runtime._text(caption)  # the planner's caption -> text_context path (cached per caption)
        cond = store.read("text_context")
        runtime.runner.run("image_encoder")
        return cond, caption

    def decode(self, x: np.ndarray) -> np.ndarray:
        """Future latents [z, F-1, h, w] -> uint8 frames [F-1, H, W, 3], each latent frame decoded alone."""
        store = self.runtime.runner.store
        frames = []
        for k in range(x.shape[1]):
            store.write("decoder_latent", x[None, :, k:k + 1])
            self.runtime.runner.run("image_decoder")
            image = store.read("decoded_image")[0, :, 0]
            frames.append(np.round((np.clip(image, -1, 1) + 1) * 127.5).astype(np.uint8).transpose(1, 2, 0))
        return np.stack(frames)

    def generate(self, image_uint8_rgb: np.ndarray, ego_history, seed: int = 0) -> VideoResult:
        """Imagine the future frames of one camera frame (start noise: draw_plan_noise(config, seed))."""
        clock = time.perf_counter
        start = clock()
        timings = {}
        cond, caption = self.prepare(image_uint8_rgb, ego_history)
        timings["encode"] = (clock() - start) * 1e3
        x = draw_plan_noise(self.runtime.config, seed)[video_noise_key()]
        t = clock()
        for i in range(len(self.timesteps)):
            x = self.step(x, cond, i)
        timings["sample"] = (clock() - t) * 1e3
        t = clock()
        frames = self.decode(x)
        timings["decode"] = (clock() - t) * 1e3
        return VideoResult(frames=frames, latents=x, caption=caption, timings_ms=timings,
                           total_ms=(clock() - start) * 1e3)
