"""Faults during a record, against the simulators' own ground truth: what the session kept of a
stream cut short is the simulator's packets in order, every one sent up to the fault, none
invented; and `--sim-fault` itself: refused against a real instrument, one clear line for a bad
item. (The table's side of each fault, the safe stop, is tests/test_run_exits.py's.)

The simulators run on threads of this process here (their packet log stays reachable), in
virtual time.
"""
import sys
import time

import pytest

from conftest import ROOT, commands_since

sys.path.insert(0, str(ROOT / "validation"))
from campaign.corruption import FAULT_PROCEDURE, cut_short_run  # noqa: E402
from campaign.runs import cli  # noqa: E402

from labkit.sim.serve import SimConfig, start_in_process  # noqa: E402

pytestmark = pytest.mark.timeout(300)
FAULT_AT_S = 8.0          # simulated seconds: 6 s into the record of fault_static.yaml


@pytest.mark.parametrize("fault", ["link_loss_at_s", "close_port_at_s"])
def test_a_stream_cut_short_keeps_every_packet_sent_before_it_and_invents_none(tmp_path, fault):
    r = cut_short_run(tmp_path, fault, FAULT_AT_S)
    assert r["rc"] == 1 and not r["traceback"], r
    assert r["status"] == "aborted" and "IMU link lost" in r["reason"], r
    assert r["prefix_of_sent"], r                       # the simulator's packets, in order
    assert r["all_sent_before_fault_kept"], r           # none lost before the last 0.1 s
    assert r["sent_before_fault"] > 5.9 * 133 - 2, r    # the record was streaming


@pytest.fixture(scope="module")
def bench():
    with start_in_process(SimConfig(speed=1.0, seed=2)) as h:
        yield h


def test_sim_fault_is_refused_with_a_real_instrument(tmp_path, bench):
    n_cmd, n_imu = len(bench.table_sim.command_log), bench.imu_sim.bytes_received
    for argv in (["--table", bench.table_resource, "--sim-fault", "interlock_fault_at_s=3"],
                 ["--imu", bench.imu_port, "--sim-fault", "close_port_at_s=3"],
                 ["--table", bench.table_resource, "--sim-fault", "refuse_stop=both"]):
        rc, out, err, raised = cli(["run", FAULT_PROCEDURE, "--out", tmp_path, *argv])
        assert rc == 2 and not raised, err
        assert "simulators only" in err and "real instrument" in err
    time.sleep(0.05)
    assert commands_since(bench.table_sim, n_cmd) == [] and bench.imu_sim.bytes_received == n_imu
    assert not list(tmp_path.glob("*.h5"))


@pytest.mark.parametrize("item, what", [("foo=1", "KEY=VALUE"), ("link_loss_at_s", "KEY=VALUE"),
                                        ("axis=left", "axis"), ("link_loss_at_s=soon", "number"),
                                        ("corrupt_byte_rate=1.5", "probability"),
                                        ("interlock_fault_at_s=-2", ">= 0"),
                                        ("imu.interlock_fault_at_s=2", "KEY=VALUE"),
                                        ("refuse_stop=always", "mode, interlock or both"),
                                        ("reject_command=Dem:Rate", "start of an ACL command")])
def test_bad_sim_fault_is_one_clear_line(tmp_path, item, what):
    rc, out, err, raised = cli(["run", FAULT_PROCEDURE, "--out", tmp_path, "--sim-fault", item])
    assert rc == 2 and not raised
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "--sim-fault" in lines[0] and what in lines[0], err


def test_the_disk_filler_fills_only_a_tmpfs(tmp_path):
    from labkit.sim.disk import FILLABLE, file_system_type

    out = tmp_path if file_system_type(tmp_path) not in FILLABLE else ROOT / ".pytest-disk-out"
    rc, _, err, raised = cli(["run", FAULT_PROCEDURE, "--out", out,
                              "--sim-fault", "disk.fill_at_s=1"])
    assert rc == 2 and not raised, err
    line = err.strip().splitlines()
    assert len(line) == 1 and "--sim-fault" in line[0] and "tmpfs" in line[0], err
    assert not list(out.glob("*.h5"))
