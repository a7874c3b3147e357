"""`calibrate_batch`: chunks of units streamed through the devices (or Dask workers)."""

from __future__ import annotations

import sys

import numpy as np

from ...core import engines
from ...core.model import MIN_POSITIONS
from ...errors import InputError
from .. import checks
from ...files.batch_input import pad_units
from .result import BatchResult, QA, qa_flags
from .unit import _OUTPUTS, CHUNK_PER_DEVICE, _devices_for, _Sharded, _units_per_call, compute_chunk


def _per_unit(x, n, name) -> np.ndarray:
    a = np.asarray(x, dtype=float)
    if a.ndim == 0:
        return np.full(n, float(a))
    if a.shape != (n,):
        raise InputError(f"{name} must be a number or one per unit ({n},), got shape {a.shape}")
    return a


def _next_chunk(n: int, chunk_size: int, n_dev: int) -> int:
    """Units per jitted call: `chunk_size` for long runs; for short ones the next power of
    two (≥ 8), so that small batches compile a few shapes, not one per size."""
    c = 8
    while c < n and c < chunk_size:
        c *= 2
    c = min(c, chunk_size)
    return -(-c // n_dev) * n_dev


def calibrate_batch(positions, reference, *, method="lm", mask=None, unit=None, noise_sd=None,
                    position_sd=None, drop_invalid: bool = False, qa: QA | None = None, chunk_size: int | None = None,
                    devices=None, client=None, progress: bool | None = None,
                    input_units: str | None = None) -> BatchResult:
    """Calibrate many units at once.

    **Arguments:**
    - `positions`: (n, m, 3) raw readings (any array-like with `.shape` and slicing), or a
      list of (m_i, 3) arrays; `reference`: |y|, one number or one per unit (n,).
    - `method` (a name or an engine object), `noise_sd` (one or per unit): as `calibrate`.
    - `position_sd`: one or per unit (NaN: unknown for that unit), as `calibrate`'s: the
      noise measured within the positions (`BatchInput.position_sd`), which floors a
      `Robust` engine's outlier test where `noise_sd` is not given.
    - `mask`: (n, m) bool, the positions that count (for units with fewer positions).
    - `unit`: n names (default "0", "1", ...).
    - `drop_invalid`: skip NaN/infinite positions instead of refusing the unit.
    - `qa`: thresholds (`QA`; default: condition number and coverage checks only).
    - `chunk_size`: units per jitted call (default `CHUNK_PER_DEVICE` × devices).
    - `devices`: JAX devices to shard the unit axis over (default: all local devices).
    - `client`: a `distributed.Client`: run the chunks on its workers.
    - `progress`: a tqdm progress bar (default: for runs of more than a few chunks when
      stderr is a terminal).
    - `input_units`: `"counts"` for readings in other units than the reference (as
      `calibrate`): each unit is scaled to the reference by its fitted radius, fitted, and
      its parameters scaled back (scale factors in reference units per input unit).

    **Returns:** a `BatchResult`, one entry per input unit in input order. Bad units are
    flagged (see the module docstring), never raised.
    """
    checks.host_only("jaxcal.calibrate_batch", "jax.vmap(lambda y, mask: jaxcal.fit(y, reference, engine, mask=mask))",
                     positions, reference, mask, noise_sd, position_sd)
    engine = engines.get(method)
    input_units = checks.check_input_units(input_units)
    qa = qa or QA()
    if isinstance(positions, (list, tuple)):
        if mask is not None:
            raise ValueError("pass either a list of (m_i, 3) arrays or positions with a mask, not both")
        positions, mask = pad_units(positions)
    shape = tuple(getattr(positions, "shape", np.shape(positions)))
    if len(shape) != 3 or shape[2] != 3:
        raise InputError(f"positions must be (n_units, m, 3), got shape {shape}")
    n, m = shape[0], shape[1]
    if mask is not None:
        mask = np.asarray(mask, dtype=bool)
        if mask.shape != (n, m):
            raise InputError(f"mask must be (n_units, m) = {(n, m)}, got {mask.shape}")
    reference = _per_unit(reference, n, "reference")
    noise = _per_unit(np.nan if noise_sd is None else noise_sd, n, "noise_sd")
    if noise_sd is not None:
        for v in np.unique(noise):
            checks.check_noise_sd(v)
    within = _per_unit(np.nan if position_sd is None else position_sd, n, "position_sd")
    for v in np.unique(within[~np.isnan(within)]):
        checks.check_noise_sd(v, "position_sd")
    unit = np.array([str(i) for i in range(n)] if unit is None else [str(u) for u in unit], dtype=object)
    if len(unit) != n:
        raise InputError(f"{len(unit)} unit names for {n} units")

    if chunk_size is not None and chunk_size < 1:
        raise ValueError(f"chunk_size must be positive, got {chunk_size}")
    if client is not None:  # the workers' devices are theirs: chunks as for one device
        devs = ()
        chunk = _next_chunk(n, chunk_size or CHUNK_PER_DEVICE, 1)
    else:
        devs = _devices_for(devices, 0, engine)
        chunk = _next_chunk(n, _units_per_call(chunk_size, devs), len(devs))
    mp = max(m, MIN_POSITIONS)  # at least nine rows, so that a stand-in unit is a problem

    out = {k: np.empty((n, *s), d) for k, (s, d) in _OUTPUTS.items()}
    scale = np.ones(n)  # counts: the factor each unit's readings were scaled by

    def load(start):
        stop = min(start + chunk, n)
        y = np.full((chunk, mp, 3), np.nan)
        msk = np.zeros((chunk, mp), bool)
        if stop > start:
            y[: stop - start, :m] = np.asarray(positions[start:stop], dtype=float)
            msk[: stop - start, :m] = True if mask is None else mask[start:stop]
        ref = np.ones(chunk)
        ref[: stop - start] = reference[start:stop]
        ns, ps = np.full(chunk, np.nan), np.full(chunk, np.nan)
        ns[: stop - start] = noise[start:stop]
        ps[: stop - start] = within[start:stop]
        if input_units is not None and stop > start:
            k = np.ones(chunk)
            r = checks.sphere_fits(y[: stop - start], msk[: stop - start])[1]
            k[: stop - start] = np.where(r > 0, ref[: stop - start] / np.where(r > 0, r, 1.0), 1.0)
            scale[start:stop] = k[: stop - start]
            y, ns, ps = y * k[:, None, None], ns * k, ps * k
        return stop, (y, msk, ref, ns, ps)

    def store(start, stop, res):
        for k in out:
            out[k][start:stop] = res[k][: stop - start]

    kw = dict(engine=engine, drop_invalid=drop_invalid)
    starts = range(0, n, chunk)
    bar = _progress_bar(progress, n, len(starts))
    try:
        if client is not None:
            _run_dask(client, starts, load, store, kw, bar)
        else:
            run = _Sharded(engine, drop_invalid, _devices_for(devs, chunk, engine))
            pending = None  # one chunk in flight while the previous one is copied out
            for start in starts:
                stop, args = load(start)
                outs = run.launch(*args)
                if pending is not None:
                    _finish(run, pending, store, bar)
                pending = (start, stop, outs)
            if pending is not None:
                _finish(run, pending, store, bar)
    finally:
        if bar is not None:
            bar.close()

    if input_units is not None:  # back to the readings' units (see calibration._count_scale)
        f = np.concatenate([np.ones((n, 3)), scale[:, None] * np.ones((n, 3)), 1 / scale[:, None] * np.ones((n, 3))], axis=1)
        out["vector"] = out["vector"] * f
        out["crb_sd"] = out["crb_sd"] * f
        out["noise_sd"] = out["noise_sd"] / scale
    r = BatchResult(engine=engine, unit=unit, reference=reference, position_sd=within,
                    noise_sd_given=noise_sd is not None, qa=qa, input_units=input_units, **out)
    r.flags |= qa_flags(r, qa)
    return r


def _finish(run, pending, store, bar):
    start, stop, outs = pending
    store(start, stop, run.collect(outs))
    if bar is not None:
        bar.update(stop - start)


def _run_dask(client, starts, load, store, kw, bar):
    """Chunks to the workers, a bounded number in flight; results stored as they come."""
    from distributed import as_completed

    nthreads = sum(client.nthreads().values()) or 1
    it = iter(starts)
    meta = {}
    ac = as_completed()

    def submit():
        start = next(it, None)
        if start is None:
            return
        stop, args = load(start)
        fut = client.submit(compute_chunk, *args, **kw, pure=False)
        meta[fut.key] = (start, stop)
        ac.add(fut)

    for _ in range(2 * nthreads):
        submit()
    for fut in ac:
        start, stop = meta.pop(fut.key)
        store(start, stop, fut.result())
        if bar is not None:
            bar.update(stop - start)
        fut.release()
        submit()


def _progress_bar(progress, n, n_chunks):
    if progress is None:
        progress = n_chunks > 4 and sys.stderr.isatty()
    if not progress:
        return None
    try:
        from tqdm.auto import tqdm
    except ImportError:
        raise ImportError("the progress bar needs tqdm: pip install tqdm (or pass progress=False)") from None
    return tqdm(total=n, unit="unit", desc="calibrating", file=sys.stderr)
