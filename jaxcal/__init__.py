"""jaxcal: calibrate tri-axial magnetometers and accelerometers, and turn them into an
electronic compass.

The sensor error model lives in `jaxcal.core.model`; every engine imports it. JAX runs in
float64 (`jax_enable_x64` is switched on when the model is imported).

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
from importlib.metadata import PackageNotFoundError, version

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
