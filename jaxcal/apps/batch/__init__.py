"""Batch calibration of many units: one jit-compiled, vmapped computation over the unit axis.

    result = jaxcal.calibrate_batch(positions, reference, method="lm")   # positions (n, m, 3)
    result.vector        # (n, 9) parameters, model units (see `model.to_vector`)
    result.flag_names(i) # why unit i failed, e.g. ['not_converged']

Each unit is fitted by `engines.solve` and described by `diagnostics.summary`, vmapped over
units, as `calibrate` does for one unit. The results agree with `calibrate` to the resolution
of each method, not bit for bit (vmapping changes the rounding; see `tests/test_batch.py`):
≤ 1e-10 in the solvers' normalised parameters (angles, scale factors, bias / |y|) for `lm`,
`gn`, `dogleg`, `bfgs` and `ellipsoid`; Thin-Shell compares values of σ, which resolve its
minimum only to ~1e-9 of the parameters, and agrees to that. A unit's result does not
depend on the chunk size, its neighbours or the number of devices (bit for bit).

What `checks.check_inputs` refuses for one unit with an `InputError` becomes per-unit
*flags* here, computed inside the vmapped computation: a bad unit is flagged and replaced by
a benign stand-in problem before the solve, so that it neither raises, nor NaNs its
neighbours, nor holds the batch's loops at the step limit. Every input unit gets a result.

**Units with different numbers of positions** pass a `mask` (n, m) of the rows that count, or
a list of (m_i, 3) arrays (`pad_units` builds positions and mask). Masked rows are ignored by
every method; their contents do not matter (NaN is fine).

**Memory** stays bounded for any n: units are streamed through the device in chunks of
`chunk_size`; results go into preallocated numpy arrays (≈ 300 bytes per unit). `positions`
may be any array-like with `.shape` and slicing (a numpy array, a memmap, an HDF5 dataset or
an object that makes units on demand), so the inputs need not be in memory either.

**Devices**: each chunk's unit axis is split over all local JAX devices (a 1-D mesh) and each
device runs the jitted program on its shard. On a CPU, JAX makes one device unless told
otherwise, and one device runs one chunk at a time on (mostly) one core: for a batch, make
one CPU device per core before JAX's first computation — `jaxcal.use_cpu_cores()` (what
`jaxcal batch` does), `jax.config.update("jax_num_cpu_devices", N)` or
`XLA_FLAGS=--xla_force_host_platform_device_count=N` — ≈ 1.8× faster on 2 cores
(16 → 8–9 µs a unit: `python benchmarks/batch.py --devices 1` against its default).
Engines whose program calls LAPACK (`uses_lapack`: Thin-Shell) stay on one CPU device.

**Dask**: pass a `distributed.Client` as `client` and the chunks go to its workers, each
running the same jitted chunk function (`compute_chunk`); the results are identical to a
local run. Run workers with one thread each (`dask worker --nthreads 1`): JAX uses the
cores itself, and two JAX calls at once in one process can deadlock on jaxlib 0.10's CPU
LAPACK kernels.

Flags (`FLAGS`; a bit mask per unit in `BatchResult.flags`, names by `flag_names`):

| flag | meaning |
|---|---|
| `unreadable_input` | the unit's file could not be read (directory input); no fit |
| `too_few_positions` | fewer than 9 valid positions; no fit |
| `nonfinite_input` | a position is NaN or infinite (`drop_invalid=True` skips such rows instead); no fit |
| `reference_mismatch` | the radius of the sphere fitted to the unit's positions (any hard iron allowed) more than 20 % from the reference (other units?), or a reference that is not a positive number; no fit |
| `degenerate_geometry` | the positions lie on one plane or one cone (planarity below `PLANARITY_LIMIT`); no fit |
| `not_converged` | the solver stopped without converging (see the reason) |
| `nonfinite_result` | the fitted parameters or σ are NaN or infinite |
| `ill_conditioned` | Jacobian condition number above `QA.max_condition` (default `CONDITION_LIMIT`) |
| `weak_coverage` | fewer than `QA.min_per_quadrant` positions in some quadrant per axis (the paper's rule) |
| `qa_max_rmse`, `qa_max_sigma` | RMSE after (units) / σ after (units²) above the threshold |
| `qa_max_angle`, `qa_sf_range`, `qa_max_bias` | a parameter outside its production limit |
| `not_identifiable` | the positions do not determine some parameter (Cramér–Rao sd above `IDENTIFY_LIMIT` × its plausible range, `diagnostics.identifiability`) or the fit is physically implausible (`diagnostics.plausible`): fitted, then withheld (NaN), as `calibrate` refuses it |

The first five and `not_identifiable` are *refusals*: the unit's parameters, σ and RMSE after
are NaN (σ and RMSE before are still computed from its valid positions). The others keep the
fit. A unit passes when it has no flag.
"""

# The package, by concern: `result` (flags, QA, BatchResult), `unit` (the vmapped per-unit
# computation and the chunk program on each device), `schedule` (`calibrate_batch`: chunks,
# devices, Dask); the readers are `jaxcal.files.batch_input`.
from ...files.batch_input import NPZ_KEYS as NPZ_KEYS
from ...files.batch_input import BatchInput as BatchInput
from ...files.batch_input import pad_units as pad_units
from ...files.batch_input import read_batch as read_batch
from .result import BIT as BIT
from .result import CSV_COLUMNS as CSV_COLUMNS
from .result import FLAGS as FLAGS
from .result import QA as QA
from .result import REFUSALS as REFUSALS
from .result import BatchResult as BatchResult
from .result import qa_flags as qa_flags
from .schedule import calibrate_batch as calibrate_batch
from .unit import CHUNK_PER_DEVICE as CHUNK_PER_DEVICE
from .unit import CPU_COMPILER_OPTIONS as CPU_COMPILER_OPTIONS
from .unit import _unit_function as _unit_function
from .unit import compute_chunk as compute_chunk
from .unit import cpu_compiler_options as cpu_compiler_options
from .unit import median_norms as median_norms
