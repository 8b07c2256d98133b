"""Non-reactive ego rollout of submitted trajectories at the evaluator's 10 Hz.

Simplification (documented in scenes/README.md): NAVSIM tracks the plan with an LQR controller and a
kinematic bicycle model. Here the ego follows a C1 cubic-Hermite interpolation of the 8 poses exactly:
positions through (0, 0) at t = 0 and the 8 poses, with the current ego velocity as the tangent at t = 0,
central differences inside and a one-sided difference at the end; headings interpolated linearly.
Derivatives (velocity, acceleration, jerk, yaw rate, yaw acceleration) use Savitzky-Golay least-squares
filters with polynomial end fits, as nuPlan's comfort metrics do.
"""
from __future__ import annotations

from functools import lru_cache

import numpy as np

from scenes.scene import EVAL_HZ, EVAL_STATES, FUTURE_POSES, POSE_INTERVAL_S

DT_S = 1.0 / EVAL_HZ
SAVGOL_WINDOW = 15
SAVGOL_ORDER = 2


@lru_cache(maxsize=1)
def _hermite_matrices() -> tuple[np.ndarray, np.ndarray]:
    """(A [41, 9], b [41]) with positions_10hz = A @ knots + b * v0 for knots at t = 0 ... 4 s."""
    knots = FUTURE_POSES + 1
    # tangents = T @ knots + e0 * v0 (per axis)
    tangents = np.zeros((knots, knots))
    for k in range(1, knots - 1):
        tangents[k, k + 1], tangents[k, k - 1] = 1 / (2 * POSE_INTERVAL_S), -1 / (2 * POSE_INTERVAL_S)
    tangents[-1, -1], tangents[-1, -2] = 1 / POSE_INTERVAL_S, -1 / POSE_INTERVAL_S
    tangent_v0 = np.zeros(knots)
    tangent_v0[0] = 1.0
    times = np.arange(EVAL_STATES) * DT_S
    seg = np.minimum((times / POSE_INTERVAL_S).astype(int), knots - 2)
    u = times / POSE_INTERVAL_S - seg
    h00, h10 = 2 * u**3 - 3 * u**2 + 1, u**3 - 2 * u**2 + u
    h01, h11 = -2 * u**3 + 3 * u**2, u**3 - u**2
    a = np.zeros((EVAL_STATES, knots))
    b = np.zeros(EVAL_STATES)
    for i, k in enumerate(seg):
        a[i, k] += h00[i]
        a[i, k + 1] += h01[i]
        a[i] += POSE_INTERVAL_S * (h10[i] * tangents[k] + h11[i] * tangents[k + 1])
        b[i] = POSE_INTERVAL_S * (h10[i] * tangent_v0[k] + h11[i] * tangent_v0[k + 1])
    return a, b


def rollout_states(trajectories: np.ndarray, velocity_mps: np.ndarray) -> np.ndarray:
    """Rear-axle poses float64 [N, 41, 3] at t = 0 ... 4 s from trajectories [N, 8, 3] (ego frame)
    and the current velocity (vx, vy) [2]. State 0 is the current pose (0, 0, 0)."""
    trajectories = np.asarray(trajectories, np.float64)
    n = trajectories.shape[0]
    knots = np.concatenate([np.zeros((n, 1, 3)), trajectories], axis=1)  # [N, 9, 3]
    a, b = _hermite_matrices()
    xy = np.einsum("tk,nkd->ntd", a, knots[..., :2]) + b[None, :, None] * np.asarray(velocity_mps, np.float64)
    heading_knots = np.unwrap(knots[..., 2], axis=1)
    times = np.arange(EVAL_STATES) * DT_S
    knot_times = np.arange(FUTURE_POSES + 1) * POSE_INTERVAL_S
    seg = np.minimum((times / POSE_INTERVAL_S).astype(int), FUTURE_POSES - 1)
    frac = (times - knot_times[seg]) / POSE_INTERVAL_S
    heading = heading_knots[:, seg] * (1 - frac) + heading_knots[:, seg + 1] * frac
    return np.concatenate([xy, heading[..., None]], axis=-1)


@lru_cache(maxsize=4)
def savgol_matrix(length: int, deriv: int, window: int = SAVGOL_WINDOW, order: int = SAVGOL_ORDER) -> np.ndarray:
    """D [length, length]: D @ signal is the deriv-th time derivative (per second at DT_S sampling)."""
    window = min(window, length if length % 2 else length - 1)
    half = window // 2
    matrix = np.zeros((length, length))
    for i in range(length):
        start = min(max(i - half, 0), length - window)
        t = (np.arange(start, start + window) - i) * DT_S
        vander = np.vander(t, order + 1, increasing=True)  # columns t^0 ... t^order
        coeffs = np.linalg.pinv(vander)  # [order+1, window]
        factorial = float(np.prod(np.arange(1, deriv + 1))) if deriv else 1.0
        matrix[i, start:start + window] = coeffs[deriv] * factorial if deriv <= order else 0.0
    return matrix


def derivative(signal: np.ndarray, deriv: int, axis: int = 1) -> np.ndarray:
    """Savitzky-Golay derivative of `signal` sampled at 10 Hz along `axis`."""
    signal = np.moveaxis(np.asarray(signal, np.float64), axis, -1)
    out = signal @ savgol_matrix(signal.shape[-1], deriv).T
    return np.moveaxis(out, -1, axis)
