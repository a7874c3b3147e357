"""jaxcal: calibrate tri-axial magnetometers and accelerometers, and turn them into an
electronic compass.

The sensor error model lives in `jaxcal.model`; every engine imports it. JAX runs in
float64 (`jax_enable_x64` is switched on when jaxcal is imported).
"""

from importlib.metadata import PackageNotFoundError, version

from . import igrf as igrf
from ._config import use_cpu_cores as use_cpu_cores
from . import model as model
from .batch import BatchResult as BatchResult
from .batch import calibrate_batch as calibrate_batch
from .calibration import Calibration as Calibration
from .calibration import calibrate as calibrate
from .heading import attitude as attitude
from .heading import parse_axes as parse_axes
from .io import InputError as InputError
from .io import load_calibration as load_calibration
from .io import read_positions as read_positions
from .model import Params as Params
from .posterior import Posterior as Posterior
from .posterior import Prior as Prior
from .posterior import laplace_batch as laplace_batch
from .posterior import posterior as posterior
from .simulator import simulate as simulate
from .solvers import METHODS as METHODS
from .solvers import Settings as Settings

try:
    __version__ = version("jaxcal")
except PackageNotFoundError:  # running from a source tree that was not installed
    __version__ = "0.0.0+unknown"
