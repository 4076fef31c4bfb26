"""`labkit run` end to end on the built-in simulators, through the command line, in virtual time:
the sessions it writes, and the lines the table simulator received, which are exactly the
plan's."""
import numpy as np
import pytest

from conftest import PROCEDURES, commands_only, run_labkit, session_of, sim_commands
from labkit.core.station import default_station
from labkit.procedure.plan import compile_plan
from labkit.session.store import SessionStore

# static_20hz runs once, in test_console.py (by name, from another folder, its console read
# there too), and is checked there with `check_shipped_session`.
NAMES = ["static_133hz", "yaw_rate_6dps"]


@pytest.fixture(scope="module")
def shipped_runs(tmp_path_factory):
    """Each shipped procedure, run once by name, in virtual time."""
    out = tmp_path_factory.mktemp("sessions")
    return {name: run_labkit("run", name, "--out", out, "--seed", "7", "--no-calibrate", "--quiet")
            for name in NAMES}


@pytest.mark.parametrize("name", NAMES)
def test_shipped_procedure_yields_valid_session(shipped_runs, name):
    proc = shipped_runs[name]
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "Traceback" not in proc.stderr
    check_shipped_session(session_of(proc), name)


def check_shipped_session(path, name):
    """A shipped procedure's session: completed, safe, its segments the plan's, every sample,
    clean timing, telemetry at the rates the requirements ask."""
    plan = compile_plan(str(PROCEDURES / f"{name}.yaml"), default_station())
    s = SessionStore.open(path)
    assert s.status == "completed" and s.meta["simulated"]
    assert s.end["safe_stop"]["confirmed"] and s.sidecars == {}
    assert s.meta["metadata"]["procedure_sha256"] == plan.procedure_sha256
    # Segments match the plan's warm-up and record steps, in order and duration.
    timed = [st for st in plan.steps if st.kind in ("warmup", "record")]
    assert [g.step_index for g in s.segments] == [st.index for st in timed]
    t = s.imu.t_s
    for g, step in zip(s.segments, timed):
        assert g.t_end_s - g.t_start_s == pytest.approx(step.duration_s, abs=0.11)
        # virtual time: every sample of the segment, a sample of slack at each end
        n = np.count_nonzero((t >= g.t_start_s) & (t < g.t_end_s))
        assert abs(n - step.duration_s * plan.imu_rate_hz) <= 2, (g.label, n)
    assert s.quality["bad_packets"] == 0
    assert s.timing["backward"] == s.timing["gaps"] == s.timing["duplicates"] == 0
    # Telemetry as the requirements have it (docs/reliability.md): at least 10 Hz of procedure
    # time while the table may move; while a static segment holds it still (virtual time), at
    # least often enough to see a fault within 0.5 s.
    tel = s.telemetry
    rec = [g for g in s.segments if g.kind != "warmup"][-1]
    during = (tel.t_s > rec.t_start_s) & (tel.t_s < rec.t_end_s)
    need_hz = 1.0 / 0.5 if rec.kind == "static" else 10.0
    n_reads = np.count_nonzero(during)
    assert n_reads >= (rec.t_end_s - rec.t_start_s) * need_hz - 1, (rec.kind, n_reads)
    gaps = np.diff(tel.t_s[during])
    assert gaps.max() <= 1.0 / need_hz + 1e-9, (rec.kind, gaps.max())
    pos, rate = tel.position_deg[during], tel.rate_dps[during]
    if name == "yaw_rate_6dps":
        assert np.abs(rate[:, 0] - 6.0).max() < 0.01
        slope = np.polyfit(tel.t_s[during], np.unwrap(np.deg2rad(pos[:, 0])), 1)[0]
        assert np.rad2deg(slope) == pytest.approx(6.0, abs=1e-3)
        assert np.abs(pos[:, 1:]).max() < 1e-3 and np.abs(rate[:, 1:]).max() < 1e-3
    else:
        assert np.abs(pos).max() < 1e-3 and np.abs(rate).max() < 1e-3
    # the simulator received exactly the plan's lines
    assert commands_only(sim_commands(path)) == plan.command_lines()


@pytest.mark.parametrize("name", NAMES)
def test_the_end_of_every_run_says_what_matters(shipped_runs, name):
    lines = shipped_runs[name].stdout.strip().splitlines()
    assert lines[0] == "status: completed (all steps done)"
    assert lines[1] == "table safe: all axes off, interlocks open (read back)"
    assert lines[2].startswith("data quality: ") and "0 bad packets" in lines[2]
    assert lines[-1].endswith(".h5")


def test_telemetry_rates_meet_the_requirement():
    """What the runner asks of the table's telemetry, against the requirement: at least 10 Hz
    of the clock's time while the table may move, on every clock; in virtual time, while a
    static segment holds it still, at least twice a second (a fault seen within 0.5 s)."""
    from labkit.core.clock import RealClock, WallClock
    from labkit.procedure.runner import telemetry_rates
    from labkit.testing import StepClock

    for clock in (RealClock(), WallClock(speed=10.0)):
        hz, hold = telemetry_rates(clock)
        assert hz >= 10.0 and hold is None, (clock, hz, hold)
    hz, hold = telemetry_rates(StepClock())
    assert hz >= 10.0 and hold >= 2.0, (hz, hold)


SAMPLES_AFTER_FIRST_MINUTE = 9 * 60 * 133        # static_133hz: 30 s warm-up, 600 s record
# A recorder that kept every sample's time, rates and specific forces (7 float64 = 56 bytes)
# would grow by 56 B x 71,820 = 4.0 MB over those samples; the HDF5 chunk cache at its default
# size grew by about 100 B a sample. Measured on this record: 1.2 MB (the allocator and HDF5's
# index settling in), 2.3 MB over 20 minutes, 3 MB over three hours.
GROWTH_BOUND_MB = 3.5


def test_recorder_memory_is_flat_over_a_ten_minute_record(shipped_runs):
    """The recording process's memory, as it sampled it itself into the end record, stays
    flat after the first minute of static_133hz's 10-minute record."""
    r = shipped_runs["static_133hz"]
    assert r.returncode == 0, r.stdout + r.stderr
    s = SessionStore.open(session_of(r))
    mem = s.end["data_quality"]["memory"]
    assert len(s.imu) > SAMPLES_AFTER_FIRST_MINUTE
    assert 60.0 <= mem["settled_t_s"] < 121.0 and len(mem["t_s"]) >= 10
    assert mem["t_s"][-1] > 600.0                      # sampled to the end of the record
    assert 0.0 <= mem["growth_after_settle_mb"] < GROWTH_BOUND_MB, mem
