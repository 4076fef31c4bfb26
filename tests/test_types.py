"""The device contracts hold: mypy, with the pyproject configuration, finds no error in
labkit/core, labkit/instruments, labkit/procedure and tests/typing_conformance.py (each driver
and each engine-facing test double assigned to its Protocol)."""
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent


@pytest.mark.timeout(240)   # cold (no .mypy_cache) ~20 s on an idle 2-core machine, ~2 s warm
def test_mypy_finds_no_error():
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    proc = subprocess.run([sys.executable, "-m", "mypy"],
                          cwd=ROOT, env=env, capture_output=True, text=True)
    assert proc.returncode == 0, f"mypy failed:\n{proc.stdout}\n{proc.stderr}"
