"""Stillness: when a window of samples counts as the unit standing still.

**Fixed thresholds** (`Stillness`, `jaxcal segment --gyro-sd/--acc-sd`, `jaxcal capture`): a window is still when the sample standard deviation of every gyro axis is <= `gyro_sd`
(°/s) and of every accelerometer axis <= `acc_sd` (mg). The defaults (3 °/s, 30 mg) sit at
about 3× the data-sheet output noise without filtering (0.9 °/s, 9 mg rms), so noise alone
does not break stillness while any hand or rig motion does. (A slow rotation at a constant
rate keeps both sds low and is not caught.)

**Noise-adaptive thresholds** (`noise_sd`, `adaptive_intervals`, `trim_settling`): each
axis's own noise sd σ is estimated from the recording (its initial rest, else its quietest
windows), and a window is still when the sd of every axis of every sensor present is
<= k · σ of that axis. Such thresholds hold for any rate, filter, unit or count scale.
Each interval is then trimmed of the samples at either end that have not settled yet (see
`trim_settling`), so that a position averages settled samples only.
"""

from __future__ import annotations

import dataclasses
import math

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
    return covered_intervals(ok, n, window)


def covered_intervals(ok: np.ndarray, n: int, window: int) -> list[tuple[int, int]]:
    """[start, stop) of every maximal run of the `n` samples covered by a window of
    `window` samples whose start has `ok` set."""
    # a sample is still if any still window covers it: +1 where a window starts, −1 past its end
    d = np.zeros(n + 1, dtype=int)
    starts = np.flatnonzero(ok)
    np.add.at(d, starts, 1)
    np.add.at(d, starts + window, -1)
    still = np.cumsum(d[:-1]) > 0
    edges = np.flatnonzero(np.diff(np.concatenate([[0], still.astype(int), [0]])))
    return list(zip(edges[::2].tolist(), edges[1::2].tolist()))


# --- noise-adaptive stillness ------------------------------------------------------------

def _resolution(x: np.ndarray) -> np.ndarray:
    """Per axis, the smallest step between distinct values (the count's size for integer
    or quantised data; ~0 for floating-point data); 0 for a constant axis."""
    out = np.zeros(x.shape[1])
    for j in range(x.shape[1]):
        u = np.unique(x[: 50_000, j])
        d = np.diff(u)
        d = d[d > 0]
        out[j] = d.min() if d.size else 0.0
    return out


@dataclasses.dataclass(frozen=True)
class Noise:
    """Per-axis noise sd of the columns stacked (k,), the windows it came from, and how."""

    sd: np.ndarray
    source: str  # 'initial rest' or 'quietest windows'
    samples: int  # samples of the rest, or windows averaged


def noise_sd(x: np.ndarray, window: int) -> Noise:
    """Estimate each axis's white-noise sd from the recording itself.

    The window sds of a still unit scatter about σ by σ/√(2(w−1)). A first estimate is the
    10 % quantile of each axis's window sd, corrected for that scatter; the windows in which
    every axis is within 3.5 scatters of it count as quiet. If the recording starts with a
    rest of at least two windows, σ² is the mean window variance over that rest ('initial
    rest'), else over all quiet windows ('quietest windows'): a mean of window variances,
    not the sd of a long span, so slow drift does not inflate it. Quantised data have a
    floor of step/√12 per axis (the rounding noise), so that σ is never 0."""
    x = np.asarray(x, dtype=float)
    if len(x) < window:
        raise ValueError("fewer samples than one window")
    sd = window_sd(x, window)
    spread = 1.0 / math.sqrt(2.0 * (window - 1))
    first = np.quantile(sd, 0.1, axis=0) / max(1.0 - 1.2816 * spread, 0.25)
    floor = _resolution(x) / math.sqrt(12.0)
    first = np.maximum(first, floor)
    quiet = (sd <= first * (1.0 + 3.5 * spread) + 1e-300).all(axis=1)
    if not quiet.any():  # no window quiet on every axis at once: each axis on its own
        var = np.array([np.mean(np.square(sd[sd[:, j] <= first[j] * (1 + 3.5 * spread), j]))
                        for j in range(x.shape[1])])
        return Noise(np.maximum(np.sqrt(var), floor), "quietest windows (per axis)", int(len(sd)))
    rest = int(np.argmin(quiet)) if not quiet.all() else len(quiet)  # windows quiet from the start
    if quiet[0] and rest + window - 1 >= 2 * window:
        use, source, count = np.arange(rest), "initial rest", rest + window - 1
    else:
        use, source, count = np.flatnonzero(quiet), "quietest windows", int(quiet.sum())
    var = np.mean(np.square(sd[use]), axis=0)
    return Noise(np.maximum(np.sqrt(var), np.maximum(floor, 1e-12)), source, count)


def adaptive_intervals(x: np.ndarray, noise: np.ndarray, multiplier: float, *, window: int,
                       sd: np.ndarray | None = None) -> list[tuple[int, int]]:
    """[start, stop) of every run of samples covered by a window in which every axis of `x`
    (n, k) has sd <= `multiplier` · `noise` (k,). `sd`: `window_sd(x, window)` if known."""
    if len(x) < window:
        return []
    sd = window_sd(x, window) if sd is None else sd
    ok = (sd <= multiplier * np.asarray(noise)).all(axis=1)
    return covered_intervals(ok, len(x), window)


def trim_settling(z: np.ndarray, a: int, b: int, *, block: int, bound: float = 6.0) -> tuple[int, int]:
    """Trim the interval [a, b) of `z` (n, k), the samples in units of each axis's noise sd,
    to the part that has settled.

    The reference is the interval's median per axis; the deviation of each run of `block`
    samples is its mean minus that median, times √block (≈ N(0, 1) on every axis once
    settled). The start moves past the last block of the first third whose deviation on
    some axis exceeds `bound`, the end to the first such block of the last third. With
    `bound` >= 4.5 a settled interval of a few hundred samples loses nothing except by a
    1-in-1000 chance; a rocking or creeping end is cut off."""
    n = b - a
    if n < 3 * block:
        return a, b
    seg = z[a:b]
    med = np.median(seg, axis=0)
    c = np.concatenate([np.zeros((1, seg.shape[1])), np.cumsum(seg - med, axis=0)])
    dev = np.abs(c[block:] - c[:-block]).max(axis=1) / math.sqrt(block)  # block starting at i
    bad = dev > bound
    third = n // 3
    head = np.flatnonzero(bad[:third])
    start = a + (int(head[-1]) + block if head.size else 0)
    lo_tail = n - third - block + 1  # blocks wholly inside the last third
    tail = np.flatnonzero(bad[max(lo_tail, 0):])
    stop = a + (max(lo_tail, 0) + int(tail[0]) if tail.size else n)
    return start, max(stop, start)
