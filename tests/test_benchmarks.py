"""Every script in benchmarks/ still runs: each in its smoke mode (`--smoke`: tiny sizes, a
round or two, its times never looked at), so a change of labkit's API that breaks a benchmark
fails here rather than on the day its figure is re-measured. Every script found is run, new
ones included: each takes `--smoke` and ends with its JSON summary line (docs/testing.md)."""
from __future__ import annotations

import json
import subprocess
import sys

import pytest

from conftest import ROOT
from watch_support import chromium_missing

pytestmark = pytest.mark.e2e

SCRIPTS = sorted((ROOT / "benchmarks").glob("*.py"))
CHROMIUM = {"watch_page.py"}          # draws the live page in headless Chromium


def test_the_benchmarks_are_found():
    assert {"fleet_speed.py", "filter_speed.py", "run_speed.py"} <= {p.name for p in SCRIPTS}


@pytest.mark.parametrize("script", SCRIPTS, ids=lambda p: p.stem)
def test_the_benchmark_runs_in_its_smoke_mode(script, tmp_path):
    if script.name in CHROMIUM and chromium_missing():
        pytest.skip(chromium_missing())
    r = subprocess.run([sys.executable, str(script), "--smoke"], cwd=tmp_path, capture_output=True,
                       text=True, timeout=280)
    tail = "\n".join((r.stdout + r.stderr).splitlines()[-15:])
    assert r.returncode == 0, f"{script.name} --smoke exited {r.returncode}:\n{tail}"
    assert "Traceback" not in r.stderr, tail
    lines = r.stdout.strip().splitlines()
    assert lines and isinstance(json.loads(lines[-1]), dict), f"no JSON summary last:\n{tail}"
