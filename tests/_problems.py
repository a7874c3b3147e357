"""Simulated problems, and the parameter scale to compare them on, shared by the test modules."""

import numpy as np
import pytest

from jaxcal.core.engines import ENGINES, ThinShell
from jaxcal.sim import simulator


def engine_for(method, mode="default"):
    """The registry's engine of `method`, Thin-Shell in `mode`."""
    return ThinShell(mode=mode) if method == "thinshell" else ENGINES[method]


def engines_quick_first(names, quick=("lm",)):
    """Parameters for a test run over engines: the `quick` ones (the default engine) in the
    quick suite, every other one marked slow (`-m slow`, which CI runs too). Each engine
    compiles its own programs: run over all of them, the engine tables are most of the
    suite's time."""
    return [pytest.param(n, marks=() if n in quick else pytest.mark.slow) for n in names]


def poorly_conditioned(seed):
    """Accelerometer readings on a cap (pitch and roll within ±40°, 36 positions): scale
    factors, biases and angles strongly correlated (Jacobian condition number ≈ 400, against
    ≈ 3 for the paper's protocol), Σ r² flat along its weak direction, but still determined."""
    rng = np.random.default_rng(seed)
    n = 36
    C = simulator.rotation(rng.uniform(0, 360, n), rng.uniform(-40, 40, n), rng.uniform(-40, 40, n))
    return simulator.simulate(preset="adis16405-random", sensor="acc", rotations=C, seed=seed)


def normalised(v, reference):
    """Nine-parameter vectors (any leading axes) on the solvers' own scale: angles (rad),
    scale factors, bias / |y| (`reference` a number or one per unit)."""
    v = np.array(v, dtype=float)
    v[..., 6:] /= np.asarray(reference, dtype=float)[..., None]
    return v
