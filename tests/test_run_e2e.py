"""What a shipped procedure's session must hold when `labkit run` ends on the built-in simulators
in virtual time (the sessions it writes, and the lines the table simulator received, which are
exactly the plan's), and the telemetry rates the runner asks for."""
import numpy as np
import pytest

from conftest import PROCEDURES, commands_only, sim_commands
from labkit.core.station import default_station
from labkit.procedure.plan import compile_plan
from labkit.session.store import SessionStore

# The shipped procedures run once each, with their calibration, in test_shipped_e2e.py, which
# checks static_133hz's and yaw_rate_6dps's sessions with `check_shipped_session`; static_20hz
# runs in test_console.py (by name, from another folder, its console read there too).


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
