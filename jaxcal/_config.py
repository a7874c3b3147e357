"""Process-wide JAX settings: float64, and the persistent compilation cache of the CLI."""

from __future__ import annotations

import os

import jax

jax.config.update("jax_enable_x64", True)


def cache_dir() -> str | None:
    """Where compiled programs are kept: `$JAXCAL_CACHE_DIR`, else the user cache directory
    (`$XDG_CACHE_HOME/jaxcal/jax`, `~/.cache/jaxcal/jax`). `JAXCAL_CACHE_DIR=off` disables it."""
    d = os.environ.get("JAXCAL_CACHE_DIR")
    if d is not None:
        return None if d.lower() in ("", "off", "0", "none") else d
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(base, "jaxcal", "jax")


def enable_compilation_cache() -> str | None:
    """Switch on JAX's persistent compilation cache (the CLI does this at start-up), so a
    second `jaxcal calibrate` skips compilation. Returns the directory, or None if off."""
    d = cache_dir()
    if d is None:
        return None
    try:
        os.makedirs(d, exist_ok=True)
    except OSError:
        return None  # an unwritable home must not stop a calibration
    jax.config.update("jax_compilation_cache_dir", d)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    from . import _aot

    _aot.activate(d)
    return d


def use_cpu_cores(n: int | None = None) -> int:
    """Give JAX one CPU device per core (`n`, default all cores), so that the batch engine
    runs a chunk on every core (`jaxcal batch` does this; see `jaxcal.apps.batch`). Works only
    before JAX's first computation, and leaves an explicit choice alone (`XLA_FLAGS`
    with `--xla_force_host_platform_device_count`, or `JAX_NUM_CPU_DEVICES`). Returns the
    number of CPU devices JAX will have."""
    if "xla_force_host_platform_device_count" in os.environ.get("XLA_FLAGS", "") or "JAX_NUM_CPU_DEVICES" in os.environ:
        return len(jax.devices("cpu"))
    if n is None:
        n = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    try:
        jax.config.update("jax_num_cpu_devices", int(n))
    except RuntimeError:  # JAX has computed already: its devices are fixed (JAX says so by raising)
        return len(jax.devices("cpu"))
    return int(n)
