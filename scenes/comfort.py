"""NAVSIM's comfort check (nuPlan's six comfort metrics) on 10 Hz ego state arrays, numpy only.

Follows navsim v1.1 `navsim/planning/simulation/planner/pdm_planner/scoring/pdm_comfort_metrics.py`
(unchanged at v2.2). Inputs are float64 [P, T] signals sampled every 0.1 s:

* `lon_acc` (body-frame longitudinal acceleration, m/s^2) and `lat_acc` (body-frame lateral acceleration).
  NAVSIM's states come from its kinematic bicycle model, which writes ACCELERATION_Y = 0 at every step
  (`batch_kinematic_bicycle.py` v1.1 L109 and L177), so the lateral acceleration it checks is 0 on every
  simulated state: the centripetal term never fails comfort. History states (v2 history comfort) carry
  the logged human acceleration instead.
* `heading` (rad, any branch; unwrapped here as `_phase_unwrap`, L139-157).

Savitzky-Golay filters are reproduced as scipy.signal.savgol_filter(mode="interp") computes them
(scipy is not a dependency): interior samples use the centred least-squares window (for an even window
the fit is evaluated half a sample later, as scipy's convolution does), the first and last window//2
samples use the polynomial fitted to the first / last window. Per-signal windows as NAVSIM calls them:

| signal | NAVSIM (v1.1 line) | filter |
|---|---|---|
| lon acc, lat acc | `_compute_lon/lat_acceleration` L233, L247 | window T, order 2, then round 8 |
| jerk, lon jerk | `_extract_ego_jerk` L98-106 | acceleration: window 8 (the default of `_extract_ego_acceleration`, L36), order 2; derivative: window T, order 2 |
| yaw rate | `_extract_ego_yaw_rate` L129-135 | window 5 (its `window_length` is not passed on), order 2, 1st derivative |
| yaw acc | `_compute_yaw_accel` L297 | window 5, order 3, 2nd derivative |

Bounds are strict inequalities (`_within_bound` L219) with nuPlan's limits (L11-28). Jerk is d|a|/dt of
the filtered magnitude hypot(ax, ay) (L56-60), not the magnitude of the jerk vector.
"""
from __future__ import annotations

from functools import lru_cache

import numpy as np

DT_S = 0.1
MAX_ABS_MAG_JERK = 8.37  # pdm_comfort_metrics.py v1.1 L12
MAX_ABS_LAT_ACCEL = 4.89  # L15
MAX_LON_ACCEL, MIN_LON_ACCEL = 2.40, -4.05  # L18-19
MAX_ABS_YAW_ACCEL = 1.93  # L22
MAX_ABS_LON_JERK = 4.13  # L25
MAX_ABS_YAW_RATE = 0.95  # L28
ACCEL_WINDOW_FOR_JERK = 8  # _extract_ego_acceleration default window_length, L36
YAW_WINDOW = 5  # _approximate_derivatives default window_length, L163
COMFORT_NAMES = ("lon_acc", "lat_acc", "jerk", "lon_jerk", "yaw_acc", "yaw_rate")


@lru_cache(maxsize=64)
def savgol_matrix(length: int, window: int, order: int, deriv: int = 0, delta: float = DT_S) -> np.ndarray:
    """M [length, length] with M @ y == scipy.signal.savgol_filter(y, window, order, deriv, delta, mode='interp')."""
    window = min(window, length)
    if order >= window:
        raise ValueError(f"savgol: order {order} must be below the window {window}")
    half = window // 2
    factorial = float(np.prod(np.arange(1, deriv + 1))) if deriv else 1.0
    matrix = np.zeros((length, length))

    def fit_row(start: int, position: float) -> np.ndarray:
        # least-squares polynomial over samples start ... start+window-1, its deriv-th derivative at `position`
        x = np.arange(window, dtype=np.float64) - position
        coeffs = np.linalg.pinv(np.vander(x, order + 1, increasing=True))  # [order+1, window]
        return coeffs[deriv] * factorial / delta**deriv if deriv <= order else np.zeros(window)

    for i in range(length):
        if i < half:  # scipy _fit_edge on the first window
            matrix[i, :window] = fit_row(0, float(i))
        elif i >= length - half:  # ... and on the last window
            matrix[i, length - window:] = fit_row(length - window, float(i - (length - window)))
        else:  # convolution: odd window centred on i, even window on i + 0.5 (samples i-half+1 ... i+half)
            start = i - half if window % 2 else i - half + 1
            matrix[i, start:start + window] = fit_row(start, (window - 1) / 2.0)
    return matrix


def savgol(signal: np.ndarray, window: int, order: int, deriv: int = 0) -> np.ndarray:
    """Filter float64 [..., T] along the last axis."""
    signal = np.asarray(signal, np.float64)
    return signal @ savgol_matrix(signal.shape[-1], window, order, deriv).T


def comfort_signals(lon_acc: np.ndarray, lat_acc: np.ndarray, heading: np.ndarray) -> dict[str, np.ndarray]:
    """The six filtered quantities [P, T] NAVSIM bounds, from raw [P, T] state signals."""
    length = lon_acc.shape[-1]
    unwrapped = np.unwrap(np.asarray(heading, np.float64), axis=-1)
    magnitude = np.hypot(lon_acc, lat_acc)
    out = {
        "lon_acc": np.round(savgol(lon_acc, length, 2), 8),
        "lat_acc": np.round(savgol(lat_acc, length, 2), 8),
        "jerk": np.round(savgol(np.round(savgol(magnitude, ACCEL_WINDOW_FOR_JERK, 2), 8), length, 2, 1), 8),
        "lon_jerk": np.round(savgol(np.round(savgol(lon_acc, ACCEL_WINDOW_FOR_JERK, 2), 8), length, 2, 1), 8),
        "yaw_acc": np.round(savgol(unwrapped, YAW_WINDOW, 3, 2), 8),
        "yaw_rate": np.round(savgol(unwrapped, YAW_WINDOW, 2, 1), 8),
    }
    return out


def is_comfortable(lon_acc: np.ndarray, lat_acc: np.ndarray, heading: np.ndarray) -> np.ndarray:
    """bool [P, 6] per metric (COMFORT_NAMES order), each True when strictly inside its bound at every state."""
    s = comfort_signals(lon_acc, lat_acc, heading)
    bounds = {"lon_acc": (MIN_LON_ACCEL, MAX_LON_ACCEL), "lat_acc": (-MAX_ABS_LAT_ACCEL, MAX_ABS_LAT_ACCEL),
              "jerk": (-MAX_ABS_MAG_JERK, MAX_ABS_MAG_JERK), "lon_jerk": (-MAX_ABS_LON_JERK, MAX_ABS_LON_JERK),
              "yaw_acc": (-MAX_ABS_YAW_ACCEL, MAX_ABS_YAW_ACCEL), "yaw_rate": (-MAX_ABS_YAW_RATE, MAX_ABS_YAW_RATE)}
    return np.stack([((s[name] > bounds[name][0]) & (s[name] < bounds[name][1])).all(axis=-1)
                     for name in COMFORT_NAMES], axis=-1)
