"""The CLI's export cache (`jaxcal._aot`): a warm call loads the exported program from its
file (the function is not traced again) and gives the same numbers; a damaged file is
exported afresh and replaced."""

from __future__ import annotations

import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxcal import _aot


@pytest.fixture
def cache(tmp_path):
    before = _aot._DIR
    _aot.activate(str(tmp_path))
    yield tmp_path / "exported"
    _aot._DIR = before


def _program(traces):
    def f(x, y):
        traces.append(1)
        return (jnp.sin(x) @ y, jnp.sum(y))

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
