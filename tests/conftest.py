"""Shared test set-up: float64, a persistent compilation cache of this test run only, and
helpers for files and the command line.

Fixtures:

- `write_text(name, text)`: write `text` to `tmp_path / name`, return the path.
- `write_columns(name, columns)`: write a dict of equal-length columns as a CSV (with
  `jaxcal.files.io.write_csv`), return the path.
- `run_cli(*args)`: run `jaxcal.cli.main` in-process; returns `(code, stdout, stderr)`.
- `run_console(*args)`: run the installed `jaxcal` console script in a subprocess; returns
  the `subprocess.CompletedProcess` (text mode).
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys

import jax
import pytest

jax.config.update("jax_enable_x64", True)

# The CLI switches on JAX's persistent compilation cache in the user's cache directory.
# Tests must not write there, nor depend on what an earlier run left there; but compiling
# the same programs again in every worker and every CLI subprocess is most of the suite's
# time. So, unless the caller chose a directory (or "off"), the first process of a run (the
# xdist controller, or the only process with -n 0) makes a fresh directory, removed at its
# exit; workers and subprocesses inherit it through the environment. In-process tests use
# JAX's compilation cache only (programs are still traced, so counts of traces hold); the CLI
# subprocesses use it as a user's CLI does.
if "JAXCAL_CACHE_DIR" not in os.environ and "PYTEST_XDIST_WORKER" not in os.environ:
    import atexit
    import tempfile

    _run_cache = tempfile.mkdtemp(prefix="jaxcal-test-cache-")
    os.environ["JAXCAL_CACHE_DIR"] = _run_cache
    atexit.register(shutil.rmtree, _run_cache, True)


def _use_run_cache():
    from jaxcal._config import cache_dir

    d = cache_dir()
    if d is not None and os.path.isdir(d):
        jax.config.update("jax_compilation_cache_dir", d)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
        jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)


_use_run_cache()


def _raise_stack_limit(target=1 << 30):
    """XLA's CPU compiler segfaulted (SIGSEGV in backend_compile_and_load) compiling deeply
    nested solver loops (the robust engine, the compass batch, a vmapped optimistix solver)
    in a suite run; deep recursion on the main thread's 8 MiB stack is the suspect, so the
    soft limit is raised (Linux grows the main stack against the current limit)."""
    try:
        import resource

        soft, hard = resource.getrlimit(resource.RLIMIT_STACK)
        want = target if hard == resource.RLIM_INFINITY else min(target, hard)
        if soft != resource.RLIM_INFINITY and soft < want:
            resource.setrlimit(resource.RLIMIT_STACK, (want, hard))
    except (ImportError, ValueError, OSError):
        pass


_raise_stack_limit()


@pytest.fixture
def write_text(tmp_path):
    def write(name: str, text: str):
        path = tmp_path / name
        path.write_text(text)
        return path

    return write


@pytest.fixture
def write_columns(tmp_path):
    from jaxcal.files.io import write_csv

    def write(name: str, columns: dict):
        path = tmp_path / name
        write_csv(path, columns)
        return path

    return write


@pytest.fixture
def run_cli(capsys):
    """`jaxcal ARGS...` in-process. argparse's exits (`--help`, usage errors) become codes."""
    from jaxcal.cli import main

    def run(*args):
        capsys.readouterr()  # drop anything printed before this call
        try:
            code = main([str(a) for a in args])
        except SystemExit as e:
            code = e.code if isinstance(e.code, int) else (0 if e.code is None else 1)
        out, err = capsys.readouterr()
        return code, out, err

    return run


#: Subprocesses in the tests wait for the process to end (an event), never for a time goal:
#: this only stops a hung child from holding CI to its own limit; no test's outcome depends
#: on it on a loaded machine.
HANG_GUARD_S = 1800


@pytest.fixture
def run_console(tmp_path):
    """The installed `jaxcal` console script (what a user types), run in `tmp_path`."""
    exe = shutil.which("jaxcal")
    if exe is None:  # installed into this interpreter's environment but not on PATH
        candidate = os.path.join(os.path.dirname(sys.executable), "jaxcal")
        exe = candidate if os.path.exists(candidate) else None
    if exe is None:
        pytest.fail("the jaxcal console script is not installed: run pip install -e '.[test]'")

    def run(*args):
        return subprocess.run([exe, *map(str, args)], cwd=tmp_path, capture_output=True, text=True,
                              timeout=HANG_GUARD_S)

    return run
