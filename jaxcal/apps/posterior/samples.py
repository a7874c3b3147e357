"""The samples file (`--samples OUT.npz`): its format, and reading it back."""

from __future__ import annotations

import os

import numpy as np

from ...core.model import PARAM_KEYS
from ...errors import InputError

SAMPLES_FORMAT = "jaxcal.posterior.samples"
SAMPLES_VERSION = 1
#: Columns of `Posterior.samples` and of the NPZ `samples` array.
SAMPLE_KEYS = PARAM_KEYS + ("noise_sd",)


def load_samples(path, sensor: str | None = None) -> dict:
    """Read a samples NPZ (`Posterior.save_npz`, `jaxcal posterior --samples`); checks the
    format and, with `sensor`, that it is that sensor's. Returns a dict of its entries
    (`samples` (S, 10) in JSON units)."""
    path = os.fspath(path)
    if not os.path.exists(path):
        raise InputError(f"{path}: no such file")
    try:
        with np.load(path, allow_pickle=False) as z:
            d = {k: z[k] for k in z.files}
    except (ValueError, OSError) as e:
        raise InputError(f"{path}: not a posterior samples file (.npz) ({e})") from None
    if "format" not in d or str(d["format"]) != SAMPLES_FORMAT:
        raise InputError(f"{path}: not a {SAMPLES_FORMAT} file (write one with jaxcal posterior --samples)")
    if int(d.get("version", -1)) != SAMPLES_VERSION:
        raise InputError(f"{path}: samples version {d.get('version')} is not supported (this jaxcal reads {SAMPLES_VERSION})")
    keys = tuple(str(k) for k in d["keys"])
    if keys[:9] != PARAM_KEYS:
        raise InputError(f"{path}: its columns are {', '.join(keys)}, expected {', '.join(PARAM_KEYS)} first")
    s = np.asarray(d["samples"], dtype=float)
    if s.ndim != 2 or s.shape[1] != len(keys) or len(s) == 0:
        raise InputError(f"{path}: samples must be a non-empty (S, {len(keys)}) array, got {s.shape}")
    file_sensor = str(d["sensor"]) or None
    if sensor is not None and file_sensor not in (None, sensor):
        raise InputError(f"{path}: holds the posterior of sensor {file_sensor!r}, but it was given for {sensor}")
    out = {"samples": s, "keys": keys, "sensor": file_sensor, "units": str(d["units"]) or None,
           "reference": float(d["reference"]), "method": str(d["method"])}
    return out
