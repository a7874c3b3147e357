"""The package's layers (`jaxcal/__init__.py`): the traced core imports nothing above it,
the file layer only the core, and the device layer no JAX (a recorder starts fast)."""

import ast
import pathlib
import subprocess
import sys

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1] / "jaxcal"


def _module_name(path: pathlib.Path) -> str:
    parts = path.relative_to(ROOT.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _imports(path: pathlib.Path):
    """Every jaxcal module `path` imports, at any depth (function-level imports included)."""
    name = _module_name(path)
    package = name if path.name == "__init__.py" else name.rsplit(".", 1)[0]
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - node.level + 1]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            if mod.startswith("jaxcal"):
                if mod != "jaxcal":  # `from .. import _config` names its module below
                    yield mod
                for a in node.names:  # `from . import model` imports a module
                    yield f"{mod}.{a.name}"
        elif isinstance(node, ast.Import):
            for a in node.names:
                if a.name.startswith("jaxcal"):
                    yield a.name


def _is_module(dotted: str) -> bool:
    p = ROOT.parent.joinpath(*dotted.split("."))
    return p.with_suffix(".py").exists() or (p / "__init__.py").exists()


ALLOWED = {
    "core": ("jaxcal.core", "jaxcal.errors", "jaxcal._config"),
    "files": ("jaxcal.core", "jaxcal.files", "jaxcal.errors", "jaxcal._config"),
}


@pytest.mark.parametrize("layer", sorted(ALLOWED))
def test_a_layer_imports_nothing_above_it(layer):
    bad = []
    for path in sorted((ROOT / layer).rglob("*.py")):
        for mod in _imports(path):
            if _is_module(mod) and not mod.startswith(ALLOWED[layer]):
                bad.append(f"{path.relative_to(ROOT.parent)} imports {mod}")
    assert not bad, "\n".join(bad)


def test_the_layer_check_sees_a_violation(tmp_path):
    # The check itself must be able to fail: a core module importing an application.
    src = "from ..apps import calibration\nfrom . import model\n"
    p = ROOT / "core" / "_layer_probe.py"
    p.write_text(src)
    try:
        found = [m for m in _imports(p) if _is_module(m)]
    finally:
        p.unlink()
    assert "jaxcal.apps.calibration" in found and "jaxcal.core.model" in found


def test_the_device_layer_and_the_file_readers_load_no_jax():
    code = ("import sys, jaxcal, jaxcal.files.io, jaxcal.device.recording, jaxcal.device.bridges, "
            "jaxcal.device.adis16405, jaxcal.cli; "
            "print(sorted(m for m in ('jax', 'optimistix', 'emcee', 'matplotlib') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]", out.stdout + out.stderr


@pytest.mark.parametrize("order", ["import jaxcal, jax.numpy as jnp", "import jax.numpy as jnp, jaxcal"])
def test_import_jaxcal_switches_on_float64_without_loading_jax(order):
    """Arrays made right after `import jaxcal` are float64, whichever is imported first (they
    were float32 until the first jaxcal call, and so were gradients of them)."""
    import os

    env = {k: v for k, v in os.environ.items() if k != "JAX_ENABLE_X64"}  # this process set it: a fresh one
    code = order + "; print(jnp.zeros(1).dtype, jnp.asarray([0.1]).dtype)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, env=env)
    assert out.stdout.split() == ["float64", "float64"], out.stdout + out.stderr
