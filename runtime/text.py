"""The text condition: caption from the ego history (paper appendix) and its word/digit tokenizer.

Pure numpy + stdlib; the runtime calls it every frame and models' training code imports it, so both sides
build the same prompt from the same code (docs/contracts.md, "Text").

Caption template: "Vehicle {motion}{turn_info} at {speed:.1f} m/s in urban environment."
- speed = |(vx, vy)| of the current (last) history row, m/s.
- motion from speed and the bands (b0, b1, b2) = (0.5, 3, 8) m/s by default, lower bounds inclusive:
  speed < b0 "stationary", b0 <= speed < b1 "slowly", b1 <= speed < b2 "cruising", speed >= b2 "fast".
  (The band uses the unrounded speed, so 7.96 m/s reads "cruising at 8.0 m/s".)
- turn_info: the historical lateral displacement is the y coordinate (left positive) of the current
  position in the frame of the oldest history pose (x0, y0, psi0), i.e. sin(psi0)*x0 - cos(psi0)*y0 with
  the oldest row given in the current frame. If it exceeds the threshold (0.3 m) in magnitude,
  turn_info = " turning left" (positive) or " turning right" (negative); otherwise "". This reads a left
  turn and a left lane change alike as "turning left".
The values are computed in float64 from the (float32) history; the bands and the threshold are rounded to
float32 first, so a limit given as 0.3 compares equal to the float32 value 0.3.
- The printed speed is clipped to caption_max_speed_mps (40 m/s by default; the band still uses the real
  speed), so the builder produces a finite set of captions: `all_captions(config)` lists every one, and
  a bundle stores one text context per caption (docs/bundle.md, "Text contexts").
"""
from __future__ import annotations

import re
from collections.abc import Mapping

import numpy as np

DEFAULT_SPEED_BANDS_MPS = (0.5, 3.0, 8.0)
DEFAULT_TURN_THRESHOLD_M = 0.3
DEFAULT_MAX_SPEED_MPS = 40.0
TURNS = ("", " turning left", " turning right")
MOTIONS = ("stationary", "slowly", "cruising", "fast")

PAD_ID = 0
UNK_ID = 1
_WORDS = ("vehicle", *MOTIONS, "turning", "left", "right", "at", "m/s", "in", "urban", "environment", ".",
          *"0123456789")
VOCAB = {word: index for index, word in enumerate(_WORDS, start=2)}
"""Token id of every word the caption builder can produce; 0 is padding, 1 unknown."""
VOCAB_SIZE = len(VOCAB) + 2
_TOKEN_PATTERN = re.compile(r"m/s|[a-z]+|[0-9]|\.|\S+")


def caption_params(config: Mapping) -> tuple[tuple[float, float, float], float]:
    """(speed_bands_mps, turn_threshold_m) from an `AWAMConfig.to_dict()` (or any mapping with those keys)."""
    try:
        bands = tuple(float(b) for b in config["caption_speed_bands_mps"])
        threshold = float(config["caption_turn_threshold_m"])
    except (KeyError, TypeError, ValueError) as error:
        raise ValueError(f"config lacks valid caption_speed_bands_mps / caption_turn_threshold_m: {error}") from None
    return bands, threshold


def caption_max_speed(config: Mapping | None) -> float:
    """caption_max_speed_mps of a config (DEFAULT_MAX_SPEED_MPS when the config predates the field)."""
    value = float((config or {}).get("caption_max_speed_mps", DEFAULT_MAX_SPEED_MPS))
    if not (value >= 0 and np.isfinite(value)):
        raise ValueError(f"caption_max_speed_mps must be a finite non-negative m/s value, got {value}")
    return value


def _caption(motion: str, turn: str, speed_text: str) -> str:
    return f"Vehicle {motion}{turn} at {speed_text} m/s in urban environment."


def lateral_displacement_m(ego_history: np.ndarray) -> float:
    """y of the current position in the oldest pose's frame (left positive), metres."""
    x0, y0, psi0 = (float(v) for v in ego_history[0, :3])
    return float(np.sin(psi0) * x0 - np.cos(psi0) * y0)


def _limits(config, speed_bands_mps, turn_threshold_m, max_speed_mps):
    bands, threshold = DEFAULT_SPEED_BANDS_MPS, DEFAULT_TURN_THRESHOLD_M
    if config is not None:
        bands, threshold = caption_params(config)
    bands = tuple(float(b) for b in (speed_bands_mps if speed_bands_mps is not None else bands))
    threshold = float(turn_threshold_m if turn_threshold_m is not None else threshold)
    max_speed = float(max_speed_mps) if max_speed_mps is not None else caption_max_speed(config)
    if len(bands) != 3 or not 0 <= bands[0] <= bands[1] <= bands[2]:
        raise ValueError(f"speed bands must be three increasing non-negative m/s values, got {bands}")
    if not (np.isfinite(max_speed) and max_speed >= 0):
        raise ValueError(f"caption max speed must be a finite non-negative m/s value, got {max_speed}")
    # Limits at the precision of the float32 history, so a displacement of exactly 0.3 m does not exceed 0.3.
    return tuple(float(np.float32(b)) for b in bands), float(np.float32(threshold)), max_speed


def all_captions(config: Mapping | None = None, *, speed_bands_mps=None, turn_threshold_m=None,
                 max_speed_mps=None) -> list[str]:
    """Every caption `build_caption` can produce with these limits, sorted (a superset only where a band
    limit falls within 1e-6 m/s of a rounding boundary of the printed speed).

    For each printed speed s = k / 10 (k = 0 .. 10 * max speed), the real speeds printing as s form
    [s - 0.05, s + 0.05] (the top one also everything faster); every motion whose band meets that interval
    is listed, times the three turn descriptors.
    """
    bands, _, max_speed = _limits(config, speed_bands_mps, turn_threshold_m, max_speed_mps)
    top = float(f"{max_speed:.1f}")
    out = set()
    for k in range(int(round(top * 10)) + 1):
        text = f"{k / 10:.1f}"
        low = max(0.0, k / 10 - 0.05 - 1e-6)
        high = np.inf if k / 10 >= top else k / 10 + 0.05 + 1e-6
        first, last = (sum(v >= b for b in bands) for v in (low, high))
        for motion in MOTIONS[first:last + 1]:
            for turn in TURNS:
                out.add(_caption(motion, turn, text))
    return sorted(out)


def build_caption(ego_history, config: Mapping | None = None, *,
                  speed_bands_mps=None, turn_threshold_m=None, max_speed_mps=None) -> str:
    """Caption for ego_history float [N >= 1, 7] (rows oldest -> current, columns x_m, y_m, heading_rad,
    vx_mps, vy_mps, ax_mps2, ay_mps2 in the current frame).

    Bands, threshold and max speed come from `config` (an AWAMConfig dict) or the keywords, else the
    paper defaults (and 40 m/s).
    """
    history = np.asarray(ego_history, dtype=np.float64)
    if history.ndim != 2 or history.shape[0] < 1 or history.shape[1] != 7:
        raise ValueError(f"ego_history must be [N, 7] (x, y, heading, vx, vy, ax, ay), got {history.shape}")
    if not np.all(np.isfinite(history)):
        raise ValueError("ego_history contains NaN or infinite values")
    bands, threshold, max_speed = _limits(config, speed_bands_mps, turn_threshold_m, max_speed_mps)

    speed_mps = float(np.hypot(history[-1, 3], history[-1, 4]))
    motion = MOTIONS[sum(speed_mps >= b for b in bands)]
    lateral_m = lateral_displacement_m(history)
    turn = TURNS[0]
    if abs(lateral_m) > threshold:
        turn = TURNS[1] if lateral_m > 0 else TURNS[2]
    return _caption(motion, turn, f"{min(speed_mps, max_speed):.1f}")


def split_words(caption: str) -> list[str]:
    """Lower-cased words, 'm/s', '.' and single digits (a number becomes one token per character)."""
    return _TOKEN_PATTERN.findall(caption.lower())


def tokenize(caption: str, n_tokens: int) -> np.ndarray:
    """int64 [n_tokens]: word ids, then PAD_ID; unknown words -> UNK_ID; truncated to n_tokens."""
    if n_tokens < 1:
        raise ValueError(f"n_tokens must be >= 1, got {n_tokens}")
    ids = [VOCAB.get(word, UNK_ID) for word in split_words(caption)][:n_tokens]
    out = np.full(n_tokens, PAD_ID, dtype=np.int64)
    out[:len(ids)] = ids
    return out
