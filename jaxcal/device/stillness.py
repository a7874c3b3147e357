"""Stillness: when a window of samples counts as the unit standing still.

A window is still when the sample standard deviation of every gyro axis is <= `gyro_sd`
(°/s) and of every accelerometer axis <= `acc_sd` (mg). The defaults (3 °/s, 30 mg) sit at
about 3× the data-sheet output noise without filtering (0.9 °/s, 9 mg rms), so noise alone
does not break stillness while any hand or rig motion does. (A slow rotation at a constant
rate keeps both sds low and is not caught.)
"""

from __future__ import annotations

import dataclasses

import numpy as np

from ..errors import InputError


@dataclasses.dataclass(frozen=True)
class Stillness:
    """Thresholds of stillness: largest per-axis sample sd of gyro (°/s) and acc (mg)."""

    gyro_sd: float = 3.0
    acc_sd: float = 30.0

    def __post_init__(self):
        if not (self.gyro_sd > 0 and self.acc_sd > 0):
            raise InputError(f"stillness thresholds must be positive (gyro {self.gyro_sd} °/s, acc {self.acc_sd} mg)")


def window_sd(x: np.ndarray, window: int) -> np.ndarray:
    """Per-axis sample sd (n − window + 1, k) of every window of `window` consecutive rows."""
    x = np.asarray(x, dtype=float)
    x = x - x[:1]  # centre: the running sums stay small and exact enough
    z = np.zeros((1, x.shape[1]))
    c1 = np.concatenate([z, np.cumsum(x, axis=0)])
    c2 = np.concatenate([z, np.cumsum(x * x, axis=0)])
    s1 = c1[window:] - c1[:-window]
    s2 = c2[window:] - c2[:-window]
    return np.sqrt(np.maximum(s2 - s1 * s1 / window, 0.0) / (window - 1))


def still_windows(gyro, acc, window: int, crit: Stillness):
    """(ok, gyro_sd, acc_sd): for every window of `window` samples whether it is still,
    and the largest per-axis sd of each sensor."""
    g = window_sd(gyro, window).max(axis=1)
    a = window_sd(acc, window).max(axis=1)
    return (g <= crit.gyro_sd) & (a <= crit.acc_sd), g, a


def find_still_intervals(gyro, acc, *, window: int, crit: Stillness) -> list[tuple[int, int]]:
    """[start, stop) of every maximal run of samples covered by a still window."""
    n = len(gyro)
    if n < window:
        return []
    ok, _, _ = still_windows(gyro, acc, window, crit)
    # a sample is still if any still window covers it: +1 where a window starts, −1 past its end
    d = np.zeros(n + 1, dtype=int)
    starts = np.flatnonzero(ok)
    np.add.at(d, starts, 1)
    np.add.at(d, starts + window, -1)
    still = np.cumsum(d[:-1]) > 0
    edges = np.flatnonzero(np.diff(np.concatenate([[0], still.astype(int), [0]])))
    return list(zip(edges[::2].tolist(), edges[1::2].tolist()))
