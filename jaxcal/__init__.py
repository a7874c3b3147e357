"""jaxcal: calibrate tri-axial magnetometers and accelerometers, and turn them into an
electronic compass.

The sensor error model lives in `jaxcal.core.model`; every engine imports it. JAX runs in
float64 (`jax_enable_x64` is switched on by `import jaxcal`, which loads no JAX: see
`_float64`).

The package is layered (`tests/test_layers.py` holds it so):

* `jaxcal.core` — the traced core: model, problem, engines, diagnostics, linear algebra;
* `jaxcal.files` — reading and writing files;
* `jaxcal.apps` — host-side applications: calibrate, batch, posterior, compare, heading;
* `jaxcal.device` — the ADIS16405, serial bridges, recording (no JAX);
* `jaxcal.sim` — simulator, emulator, the paper's demo.

The public API is the list below. Names are imported when first used, so `import jaxcal`
is cheap and a command loads only what it calls (the recorder never loads JAX).
"""

from __future__ import annotations

import importlib
import os as _os
import sys as _sys
from importlib.metadata import PackageNotFoundError, version


def _float64() -> None:
    """float64 from `import jaxcal` on, without loading JAX: arrays a user makes before the
    first jaxcal call (`jnp.asarray(positions)`, or `jax.grad(f)(positions)` converting its
    argument) would otherwise be float32, and so would their gradients (1.6e-7 off on the
    README's `jax.jacrev(jaxcal.fit ...)` in a fresh process). JAX reads JAX_ENABLE_X64 when
    it is imported (the variable is then also in this process's subprocesses' environment);
    a JAX already imported is switched now."""
    jax = _sys.modules.get("jax")
    if jax is not None and hasattr(jax, "config"):
        jax.config.update("jax_enable_x64", True)
    else:
        _os.environ["JAX_ENABLE_X64"] = "1"


_float64()

#: Public modules.
_MODULES = {
    "model": "jaxcal.core.model",
    "engines": "jaxcal.core.engines",
    "igrf": "jaxcal.apps.igrf",
}
#: Public name → the module that defines it.
_API = {
    "Params": "jaxcal.core.model",
    "ENGINES": "jaxcal.core.engines",
    "solve": "jaxcal.core.engines",
    "fit": "jaxcal.core.fit",
    "LM": "jaxcal.core.engines",
    "GaussNewton": "jaxcal.core.engines",
    "Dogleg": "jaxcal.core.engines",
    "BFGS": "jaxcal.core.engines",
    "ThinShell": "jaxcal.core.engines",
    "Ellipsoid": "jaxcal.core.engines",
    "Optimistix": "jaxcal.core.engines",
    "Status": "jaxcal.core.status",
    # applications
    "calibrate": "jaxcal.apps.calibration",
    "Calibration": "jaxcal.apps.calibration",
    "calibrate_batch": "jaxcal.apps.batch",
    "BatchResult": "jaxcal.apps.batch",
    "QA": "jaxcal.apps.batch",
    "posterior": "jaxcal.apps.posterior",
    "laplace": "jaxcal.apps.posterior",
    "laplace_batch": "jaxcal.apps.posterior",
    "Posterior": "jaxcal.apps.posterior",
    "Prior": "jaxcal.apps.posterior",
    "attitude": "jaxcal.apps.heading",
    "fit_compass": "jaxcal.apps.compass",
    "fit_compass_batch": "jaxcal.apps.compass_batch",
    "fit_compass_traced": "jaxcal.apps.compass_batch",
    "CompassSolved": "jaxcal.core.compass_fit",
    "Compass": "jaxcal.core.compass",
    "parse_axes": "jaxcal.apps.heading",
    "use_cpu_cores": "jaxcal._config",
    # files
    "read_positions": "jaxcal.files.io",
    "load_calibration": "jaxcal.files.io",
    "InputError": "jaxcal.errors",
    # simulation
    "simulate": "jaxcal.sim.simulator",
}

__all__ = sorted(_MODULES) + sorted(_API) + ["__version__"]


def __getattr__(name):
    if name in _MODULES:
        value = importlib.import_module(_MODULES[name])
    elif name in _API:
        value = getattr(importlib.import_module(_API[name]), name)
    else:
        raise AttributeError(f"module 'jaxcal' has no attribute {name!r}")
    globals()[name] = value
    return value


def __dir__():
    return __all__


try:
    __version__ = version("jaxcal")
except PackageNotFoundError:  # running from a source tree that was not installed
    __version__ = "0.0.0+unknown"
