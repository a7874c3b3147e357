"""jaxcal: calibrate tri-axial magnetometers and accelerometers, and turn them into an
electronic compass.

The sensor error model lives in `jaxcal.core.model`; every engine imports it. JAX runs in
float64 (`jax_enable_x64` is switched on when jaxcal is imported).
"""

from importlib.metadata import PackageNotFoundError, version

from .apps import igrf as igrf
from ._config import use_cpu_cores as use_cpu_cores
from .core import model as model
from .apps.batch import BatchResult as BatchResult
from .apps.batch import calibrate_batch as calibrate_batch
from .apps.calibration import Calibration as Calibration
from .apps.calibration import calibrate as calibrate
from .apps.heading import attitude as attitude
from .apps.heading import parse_axes as parse_axes
from .errors import InputError as InputError
from .files.io import load_calibration as load_calibration
from .files.io import read_positions as read_positions
from .core.model import Params as Params
from .apps.posterior import Posterior as Posterior
from .apps.posterior import Prior as Prior
from .apps.posterior import laplace_batch as laplace_batch
from .apps.posterior import posterior as posterior
from .sim.simulator import simulate as simulate
from .core.solvers import METHODS as METHODS
from .core.solvers import Settings as Settings

try:
    __version__ = version("jaxcal")
except PackageNotFoundError:  # running from a source tree that was not installed
    __version__ = "0.0.0+unknown"
