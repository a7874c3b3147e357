"""Every script in examples/ runs on the bundled data (issue 7); every example the issue
asks for (EXPECTED) must exist."""

from __future__ import annotations

import os
import pathlib
import subprocess
import sys

import pytest

EXAMPLES = pathlib.Path(__file__).resolve().parent.parent / "examples"

#: The examples issue 7 asks for, and what each one needs.
EXPECTED = {
    "calibrate_file.py": "jaxcal.calibrate",
    "compare_strategies.py": "jaxcal.calibrate (every method)",
    "posterior_corner.py": "jaxcal.posterior (jaxcal posterior)",
    "batch_units.py": "jaxcal.batch (jaxcal batch)",
    "record_from_serial.py": "jaxcal.recording and jaxcal.emulator (jaxcal record)",
}


def _scripts():
    found = sorted(p.name for p in EXAMPLES.glob("*.py")) if EXAMPLES.is_dir() else []
    return sorted(set(found) | set(EXPECTED))


@pytest.mark.parametrize("name", _scripts())
def test_example_runs(name, tmp_path):
    script = EXAMPLES / name
    assert script.exists(), f"examples/{name} is missing (it shows {EXPECTED[name]})"
    env = {**os.environ, "MPLBACKEND": "Agg"}
    proc = subprocess.run([sys.executable, str(script)], cwd=tmp_path, capture_output=True, text=True,
                          timeout=300, env=env)
    assert proc.returncode == 0, f"{name} failed:\n{proc.stdout[-2000:]}\n{proc.stderr[-4000:]}"
    assert proc.stdout.strip(), f"{name} printed nothing"


def test_calibrate_file_writes_a_loadable_calibration(tmp_path):
    import jaxcal

    proc = subprocess.run([sys.executable, str(EXAMPLES / "calibrate_file.py"), "--out", "m.json"], cwd=tmp_path,
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    rec = jaxcal.load_calibration(tmp_path / "m.json")
    assert rec["sensor"] == "mag" and rec["units"] == "mG" and rec["n_positions"] == 21 and rec["converged"]
