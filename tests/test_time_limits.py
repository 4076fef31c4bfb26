"""Every test runs under a time limit (pytest-timeout): a hang fails the test that hung, by name,
instead of stalling the suite. The limits themselves live in pyproject.toml and conftest.py."""
from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

try:
    import tomllib
except ImportError:          # Python 3.10
    import tomli as tomllib

from conftest import E2E_TIMEOUT_S, ROOT

HUNG_FLUSH = textwrap.dedent('''
    import threading
    from datetime import datetime, timezone

    import h5py

    from labkit.session.writer import SessionWriter


    def test_a_writer_whose_disk_never_answers(tmp_path, monkeypatch):
        w = SessionWriter.create(tmp_path, start_utc=datetime(2026, 1, 1, tzinfo=timezone.utc),
                                 procedure_name="p", imu_serial=1, mounting_id="M1",
                                 metadata={"stream_mode": "continuous", "nominal_rate_hz": 133.0},
                                 procedure_text="steps: []\\n", station_yaml="site: {}\\n",
                                 background_flush=False)
        monkeypatch.setattr(h5py.File, "flush", lambda self: threading.Event().wait())
        w.append_telemetry([0.0], [[0.0, 0.0, 0.0]], [[0.0, 0.0, 0.0]])
        w.flush()                                   # never returns


    def test_a_neighbour_that_still_runs():
        assert True
''')


def ini():
    return tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["pytest"]["ini_options"]


def test_the_default_limit_is_seconds_and_end_to_end_has_its_own():
    limit = float(ini()["timeout"])
    # a unit test takes well under a second here; the limit is for a hang, so that a broken
    # flush or a lost link fails within a minute, not when CI gives up on the job
    assert 0 < limit <= 60
    assert limit < E2E_TIMEOUT_S <= 600
    assert any(m.startswith("e2e:") for m in ini()["markers"])


def run_generated(tmp_path: Path, *args) -> subprocess.CompletedProcess:
    (tmp_path / "test_generated_hang.py").write_text(HUNG_FLUSH)
    env = {**os.environ, "PYTHONPATH": str(ROOT), "COLUMNS": "200"}
    return subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider",
                           "-c", str(ROOT / "pyproject.toml"), "--rootdir", str(tmp_path),
                           *args, str(tmp_path / "test_generated_hang.py")],
                          cwd=tmp_path, env=env, capture_output=True, text=True, timeout=120)


def test_a_hung_flush_fails_its_own_test_by_name_and_the_run_goes_on(tmp_path):
    # The project's configuration (pyproject's ini options) with the limit lowered to 2 s so
    # that this test takes seconds; the default limit is checked above.
    done = run_generated(tmp_path, "-o", "timeout=2")
    out = done.stdout + done.stderr
    assert done.returncode == 1, out
    assert "FAILED test_generated_hang.py::test_a_writer_whose_disk_never_answers" in out, out
    assert "Timeout" in out and ">2.0s" in out, out
    assert "flush" in out                   # the stack shows where it hung
    assert "1 failed, 1 passed" in out, out


@pytest.mark.e2e
def test_an_end_to_end_test_gets_the_larger_limit(request):
    (limit,) = request.node.get_closest_marker("timeout").args
    assert limit == E2E_TIMEOUT_S


def test_a_unit_test_keeps_the_default(request):
    assert request.node.get_closest_marker("timeout") is None
