"""The CLI's export cache (`jaxcal._aot`): a warm call loads the kept executable (or the
exported program) from its file (the function is not traced again) and gives the same
numbers; a damaged file is set aside or exported afresh and replaced."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxcal import _aot


@pytest.fixture
def cache(tmp_path):
    before = _aot._DIR, _aot._EXE_DIR
    _aot.activate(str(tmp_path))
    yield tmp_path / "exported"
    _aot._DIR, _aot._EXE_DIR = before


def _program(traces, k=1.0):
    """A jitted program; `k` makes its HLO its own (JAX's persistent cache, shared by the
    run's tests, then cannot already hold it: see `_aot._compile_and_keep`)."""

    def f(x, y):
        traces.append(1)
        return (jnp.sin(k * x) @ y, jnp.sum(y))

    return jax.jit(f)


def test_a_warm_call_loads_the_executable_without_tracing(cache):
    x, y = jnp.arange(6.0).reshape(2, 3), jnp.ones(3)
    traces = []
    first = _aot.call("demo", _program(traces), (x, y))
    assert len(traces) == 1 and len(os.listdir(cache)) == 1
    again = []
    second = _aot.call("demo", _program(again), (x, y))
    assert again == []  # loaded from the file: not traced
    for a, b in zip(first, second):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    np.testing.assert_allclose(np.asarray(second[0]), np.sin(np.arange(6.0)).reshape(2, 3).sum(axis=1))


def test_a_new_shape_is_a_new_entry(cache):
    traces = []
    _aot.call("demo", _program(traces), (jnp.ones((2, 3)), jnp.ones(3)))
    _aot.call("demo", _program(traces), (jnp.ones((4, 3)), jnp.ones(3)))
    assert len(traces) == 2 and len(os.listdir(cache)) == 2


def test_a_damaged_file_is_exported_afresh_and_replaced(cache):
    x, y = jnp.ones((2, 3)), jnp.arange(3.0)
    _aot.call("demo", _program([]), (x, y))
    (path,) = list(cache.iterdir())
    path.write_bytes(b"not an exported program")
    for exe in (cache.parent / "executables").glob("*"):  # else the executable serves the call
        exe.unlink()
    traces = []
    out = _aot.call("demo", _program(traces), (x, y))
    assert len(traces) == 1
    np.testing.assert_allclose(np.asarray(out[1]), 3.0)
    assert path.read_bytes() != b"not an exported program"


def test_inactive_cache_is_plain_jit(cache, tmp_path):
    _aot.activate(None)
    traces = []
    out = _aot.call("demo", _program(traces), (jnp.ones((2, 3)), jnp.ones(3)))
    assert len(traces) == 1 and not any(tmp_path.iterdir())
    np.testing.assert_allclose(np.asarray(out[1]), 3.0)


def test_a_warm_call_runs_the_kept_executable_and_the_export_path_agrees(cache):
    # The executable file: loaded and run with nothing traced or lowered; its numbers are
    # those of the export path (the exported program compiled) bit for bit.
    x, y = jnp.arange(6.0).reshape(2, 3), jnp.ones(3)
    first = _aot.call("demo", _program([], 1.25), (x, y))
    exes = list((cache.parent / "executables").iterdir())
    assert len(exes) == 1 and exes[0].suffix == ".xla"
    second = _aot.call("demo", _program([], 1.25), (x, y))
    exes[0].unlink()
    (cache.parent / "executables" / (exes[0].name + ".failed")).write_bytes(b"")  # the export path only
    third = _aot.call("demo", _program([], 1.25), (x, y))
    assert not exes[0].exists()
    for a, b, c in zip(first, second, third):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
        np.testing.assert_array_equal(np.asarray(a), np.asarray(c))
    assert len(second) == len(third) == 2


def test_a_damaged_executable_is_set_aside_for_the_export_path(cache):
    x, y = jnp.ones((2, 3)), jnp.arange(3.0)
    _aot.call("demo", _program([], 1.5), (x, y))
    (exe,) = list((cache.parent / "executables").iterdir())
    exe.write_bytes(b"not an executable")
    traces = []
    out = _aot.call("demo", _program(traces, 1.5), (x, y))
    assert traces == []  # the exported program is still good: not traced again
    np.testing.assert_allclose(np.asarray(out[1]), 3.0)
    names = sorted(p.name for p in (cache.parent / "executables").iterdir())
    assert names == [exe.name + ".failed"]
    again = _aot.call("demo", _program(traces, 1.5), (x, y))  # the marker holds: the export path, no new file
    np.testing.assert_allclose(np.asarray(again[0]), np.asarray(out[0]))
    assert sorted(p.name for p in (cache.parent / "executables").iterdir()) == names


def test_a_program_the_persistent_cache_already_holds_keeps_no_executable(cache, tmp_path):
    # jaxlib re-serializes an executable that JAX's cache loaded without its kernels: such a
    # compilation keeps nothing (and no failure marker), and the numbers are the same.
    if not jax.config.jax_compilation_cache_dir:
        pytest.skip("JAX's persistent compilation cache is off in this run")
    x, y = jnp.ones((2, 3)), jnp.arange(3.0)
    first = _aot.call("demo", _program([], 1.75), (x, y))  # compiled afresh: kept, and now in JAX's cache
    _aot.activate(str(tmp_path / "other"))  # a second export cache, the same JAX cache
    second = _aot.call("demo", _program([], 1.75), (x, y))
    assert not (tmp_path / "other" / "executables").exists()
    np.testing.assert_array_equal(np.asarray(first[0]), np.asarray(second[0]))


def test_a_program_with_a_lapack_call_keeps_no_executable(cache):
    # LAPACK's kernels are set up by the export path (jaxlib initialises them when the
    # exported call is lowered); a loaded executable would call them unset.
    a = jnp.array([[2.0, 1.0], [1.0, 3.0]])
    f = jax.jit(lambda m: (jnp.linalg.eigh(m)[0],))
    first = _aot.call("lapack", f, (a,))
    second = _aot.call("lapack", f, (a,))
    assert not (cache.parent / "executables").exists() or not any((cache.parent / "executables").iterdir())
    np.testing.assert_allclose(np.asarray(second[0]), np.linalg.eigvalsh(np.asarray(a)), rtol=1e-12)
    np.testing.assert_array_equal(np.asarray(first[0]), np.asarray(second[0]))


def test_prefetch_loads_the_last_executable_in_a_thread_and_the_call_uses_it(cache, monkeypatch):
    x, y = jnp.arange(6.0).reshape(2, 3), jnp.ones(3)
    first = _aot.call("demo", _program([], 2.25), (x, y))
    (exe,) = list((cache.parent / "executables").iterdir())
    assert (cache.parent / "last" / "demo").read_text() == exe.name
    monkeypatch.setattr(_aot, "_LOADED", {})  # as in a new process
    monkeypatch.setattr(_aot, "_LOADING", {})
    _aot.prefetch("demo", str(cache.parent))
    (thread,) = _aot._LOADING.values()
    thread.join()
    assert list(_aot._LOADED) == [str(exe)]
    loaded = _aot._LOADED[str(exe)]
    traces = []
    second = _aot.call("demo", _program(traces, 2.25), (x, y))
    assert traces == [] and _aot._LOADING == {} and _aot._LOADED[str(exe)] is loaded
    for a, b in zip(first, second):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_prefetch_of_a_damaged_executable_leaves_the_call_to_set_it_aside(cache, monkeypatch):
    x, y = jnp.ones((2, 3)), jnp.arange(3.0)
    _aot.call("demo", _program([], 2.5), (x, y))
    (exe,) = list((cache.parent / "executables").iterdir())
    exe.write_bytes(b"not an executable")
    monkeypatch.setattr(_aot, "_LOADED", {})
    monkeypatch.setattr(_aot, "_LOADING", {})
    _aot.prefetch("demo", str(cache.parent))
    for t in list(_aot._LOADING.values()):
        t.join()
    assert _aot._LOADED == {}
    out = _aot.call("demo", _program([], 2.5), (x, y))
    np.testing.assert_allclose(np.asarray(out[1]), 3.0)
    assert sorted(p.name for p in exe.parent.iterdir()) == [exe.name + ".failed"]
    _aot.prefetch("demo", str(cache.parent))  # the file is gone: nothing to start
    assert _aot._LOADING == {}


def test_prefetch_without_a_record_or_cache_starts_nothing(tmp_path, monkeypatch):
    monkeypatch.setattr(_aot, "_LOADING", {})
    _aot.prefetch("demo", str(tmp_path))
    _aot.prefetch("demo", None)
    assert _aot._LOADING == {}


def _acc_file(tmp_path, seed):
    """A simulated accelerometer positions file and an environment with a cache of its own."""
    from jaxcal.files.io import write_csv
    from jaxcal.sim import simulator

    y = simulator.simulate(sensor="acc", seed=seed).acc
    csv = tmp_path / "acc.csv"
    write_csv(csv, {"acc_x": y[:, 0], "acc_y": y[:, 1], "acc_z": y[:, 2]})
    return csv, dict(os.environ, JAXCAL_CACHE_DIR=str(tmp_path / "cache"))


def test_a_warm_cli_calibrate_loads_neither_optimistix_nor_scipy(tmp_path):
    # The start-up design (issue 13), as an event: the second `jaxcal calibrate` runs the
    # kept executable, so it imports no optimistix or lineax (solver classes are loaded
    # when a solve is traced) and no scipy (LAPACK's set-up, which only the export path
    # needs). benchmarks/cli_startup.py measures what this buys.
    csv, env = _acc_file(tmp_path, seed=1)
    # ... and the executable was loaded by the prefetch thread, started before the imports.
    probe = ("import sys, jaxcal._aot as a; done = []; f = a._load_quietly; "
             "a._load_quietly = lambda e: (f(e), done.append(e in a._LOADED)); "
             "import jaxcal.cli as c; code = c.main(sys.argv[1:]); "
             "print('prefetched', done, file=sys.stderr); "
             "print(sorted(m for m in ('optimistix', 'lineax', 'scipy') if m in sys.modules), file=sys.stderr); "
             "sys.exit(code)")
    cmd = [sys.executable, "-c", probe, "calibrate", str(csv), "--reference", "1000"]
    runs = [subprocess.run(cmd, env=env, capture_output=True, text=True) for _ in range(2)]
    for r in runs:
        assert r.returncode == 0, r.stderr
    assert "optimistix" in runs[0].stderr.splitlines()[-1]  # the first traced the solve
    assert runs[1].stderr.splitlines()[-1] == "[]", runs[1].stderr
    assert runs[0].stderr.splitlines()[-2] == "prefetched []"  # nothing to load the first time
    assert runs[1].stderr.splitlines()[-2] == "prefetched [True]", runs[1].stderr
    assert runs[0].stdout == runs[1].stdout


def test_the_program_ends_calibrate_without_tearing_down_jax(tmp_path):
    # `jaxcal.cli.entry` (the console script, `python -m jaxcal`) ends a QUICK_EXIT command
    # with os._exit after flushing and running the atexit handlers: the JSON is whole, the
    # exit code kept, an atexit handler runs, and the interpreter's own shutdown (which
    # would wait for a non-daemon thread) does not happen.
    csv, env = _acc_file(tmp_path, seed=2)
    probe = ("import atexit, sys, threading; import jaxcal.cli as c; "
             "atexit.register(lambda: print('atexit ran', flush=True)); "
             "t = threading.Thread(target=lambda e=threading.Event(): e.wait(120) or print('shutdown waited')); "
             "t.start(); sys.argv = ['jaxcal'] + sys.argv[1:]; c.entry()")
    out = tmp_path / "cal.json"
    r = subprocess.run([sys.executable, "-c", probe, "calibrate", str(csv), "--reference", "1000", "--json", str(out)],
                       env=env, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert "atexit ran" in r.stdout and "shutdown waited" not in r.stdout
    assert "36 positions, sensor acc" in r.stdout and "method lm: converged" in r.stdout  # flushed
    assert json.loads(out.read_text())["converged"] is True
    bad = subprocess.run([sys.executable, "-c", probe, "calibrate", str(tmp_path / "missing.csv"), "--reference",
                          "1000"], env=env, capture_output=True, text=True)
    assert bad.returncode == 2 and "missing.csv" in bad.stderr and "atexit ran" in bad.stdout
