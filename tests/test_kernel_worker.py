"""The kernel worker (labkit.core.kernel_worker): a process that gets the calibration's compiled
kernels ready while a run records, then runs them. Its results are the caller's own, bit for bit;
whatever goes wrong with it, the call is made here instead."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
import types
from pathlib import Path

import numpy as np
import pytest

from labkit.calib.filter import _KERNEL_ARGS, FilterConfig, calibrate, filter_problem
from labkit.calib.synth import make_session
from labkit.core import kernel_worker
from labkit.nav import kernels
from labkit.procedure import bench

KERNELS = "labkit.nav.kernels"
ROOT = Path(__file__).resolve().parents[1]


def _problem(seconds=5.0, rate_hz=20.0, seed=3):
    data, _ = make_session(seconds, rate_hz, accel_bias_mps2=(0.01, -0.02, 0.005),
                           gyro_drift_dps=(0.1, 0.2, -0.1), seed=seed)
    pb = filter_problem(data, FilterConfig())
    return data, [pb[k] for k in _KERNEL_ARGS] + [np.zeros(1, np.bool_), np.ones(1)]


def _same(a, b):
    return len(a) == len(b) and all(np.array_equal(np.asarray(x), np.asarray(y))
                                    for x, y in zip(a, b))


@pytest.fixture
def worker():
    kernel_worker.start(KERNELS)
    yield kernel_worker.status(KERNELS)
    kernel_worker.stop_all()


def test_a_call_runs_in_the_worker_and_gives_the_result_of_a_call_here(worker):
    data, args = _problem()
    there = kernel_worker.call(kernels.run_filter_held, *args)
    st = kernel_worker.status(KERNELS)
    assert st["ready"] and st["calls"] == 1 and st["error"] is None
    assert _same(there, kernels.run_filter_held(*args))
    here = calibrate(data)                     # the calibration's own call goes there too
    assert kernel_worker.status(KERNELS)["calls"] == 2
    kernel_worker.stop_all()
    alone = calibrate(data)
    assert np.array_equal(here.accel_bias_mps2, alone.accel_bias_mps2)
    assert np.array_equal(here.final_covariance, alone.final_covariance)


def test_a_worker_that_died_is_run_around(worker):
    _, args = _problem(seed=4)
    assert kernel_worker.call(kernels.run_filter_held, *args) is not None
    os.kill(worker["pid"], signal.SIGKILL)
    out = kernel_worker.call(kernels.run_filter_held, *args)
    assert _same(out, kernels.run_filter_held(*args))
    st = kernel_worker.status(KERNELS)
    assert st["calls"] == 1 and st["error"]


def test_a_call_too_large_to_send_is_made_here(worker, monkeypatch):
    _, args = _problem(seed=5)
    monkeypatch.setattr(kernel_worker, "MAX_CALL_BYTES", 1000)
    out = kernel_worker.call(kernels.run_filter_held, *args)
    assert kernel_worker.status(KERNELS)["calls"] == 0
    assert _same(out, kernels.run_filter_held(*args))


def test_a_module_that_cannot_get_ready_leaves_its_calls_here():
    from labkit.core import earth

    kernel_worker.start("labkit.core.earth")            # has no warm()
    try:
        assert kernel_worker.call(earth.radii_m, 0.5) == earth.radii_m(0.5)
        st = kernel_worker.status("labkit.core.earth")
        assert "warm" in st["error"] and st["calls"] == 0
    finally:
        kernel_worker.stop_all()


def test_a_run_starts_the_worker_only_when_it_calibrates_a_table_record(monkeypatch):
    started = []
    monkeypatch.setattr(kernel_worker, "start", started.append)
    table, field = types.SimpleNamespace(field=False), types.SimpleNamespace(field=True)
    bench.start_calibration_kernels(table, calibrate=False)
    bench.start_calibration_kernels(field, calibrate=True)
    assert started == []
    nothing_compiled = types.SimpleNamespace(run_filter_held=types.SimpleNamespace(signatures=[]))
    monkeypatch.setitem(sys.modules, KERNELS, nothing_compiled)
    bench.start_calibration_kernels(table, calibrate=True)
    assert started == [KERNELS]


def test_the_worker_ends_with_its_parent_even_while_it_compiles(tmp_path):
    """A run that ends (or is killed) before its calibration leaves no worker behind."""
    (tmp_path / "slow_kernels.py").write_text("import time\n\ndef warm():\n    time.sleep(120)\n")
    parent = ("import os\nfrom labkit.core import kernel_worker\n"
              "kernel_worker.start('slow_kernels')\n"
              "print(kernel_worker.status('slow_kernels')['pid'], flush=True)\nos._exit(0)\n")
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(tmp_path), str(ROOT)])}
    out = subprocess.run([sys.executable, "-c", parent], capture_output=True, text=True, env=env,
                         timeout=60, check=True)
    pid = int(out.stdout)
    deadline = time.monotonic() + 10.0
    while _alive(pid) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not _alive(pid)


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False
