"""The safety monitor, path by path, in virtual time (validation/campaign/monitor.py): a run that
freezes or whose guardian dies; a table that does what the plan did not ask (another client's
demand, a step's limit ignored, a controller that restarts); the link down for ten seconds; a
stop the controller refuses for a while; a controller that serves one connection.

The bounds are the requirements (docs/reliability.md, "The safety monitor"), not the code's
periods: a run silent for a second is gone and its table stopped within a second more; another
client's demand is met by a safe table within two seconds; a lost link ends the run within half
a second. Times are the simulators' clock, read from the table simulator's own command log.
"""
import random
import sys

import pytest

from conftest import ROOT

sys.path.insert(0, str(ROOT / "validation"))
from campaign import monitor as M  # noqa: E402
from campaign.runs import PROCEDURES  # noqa: E402

from labkit.core.station import default_station, load_station  # noqa: E402
from labkit.procedure.plan import compile_plan  # noqa: E402

pytestmark = pytest.mark.timeout(600)
SAFE = list(compile_plan(str(M.YAW), default_station()).safe_stop_acl)


def _detail(r) -> str:
    cmds = [f"{t:.3f} {ln}" for t, ln in M.commands(r.log)][-20:]
    return (f"rc {r.rc}, status {r.status!r}, reason {r.reason!r}\nend lines: {r.end_lines}\n"
            f"guardian: { {k: v for k, v in r.guardian.items() if k not in ('lines',)} }\n"
            "last commands:\n  " + "\n  ".join(cmds) + "\nconsole tail:\n"
            + "\n".join(r.console.splitlines()[-10:]))


def test_a_frozen_run_is_stopped_by_its_guardian_and_ends_saying_so(tmp_path):
    r = M.run_path("frozen", tmp_path, action=M.freeze(3.0))
    failed = [k for k, ok in M.frozen_checks(r, SAFE).items() if not ok]
    assert failed == [], f"{failed}\n{_detail(r)}"


def test_a_frozen_run_never_takes_a_limited_axis_past_its_worst_case(tmp_path):
    """The middle axis (+-90 deg) turning from -60 deg at 6 deg/s, on a controller that reads
    back its position limits and does not enforce them: the guardian stops it inside the
    plan's worst-case excursion."""
    station = load_station(str(M.LIMITED_STATION))
    plan = compile_plan(str(M.LIMITED), station)
    (ex,) = plan.excursions
    r = M.run_path("frozen_limited", tmp_path, procedure=M.LIMITED, station=M.LIMITED_STATION,
                   faults=("position_limits=unenforced",), action=M.freeze(3.0))
    failed = [k for k, ok in M.frozen_checks(r, list(plan.safe_stop_acl)).items() if not ok]
    assert failed == [], f"{failed}\n{_detail(r)}"
    seen = [r.guardian.get(k, {}).get("axes", {}).get("middle", {}).get("position_deg")
            for k in ("table_last_read", "table_after")]
    assert None not in seen, r.guardian
    assert all(ex.low_deg - 0.5 <= p <= ex.high_deg + 0.5 for p in seen), (seen, ex)
    assert max(seen) < 90.0


def test_a_dead_guardian_makes_the_run_stop_the_table_and_say_so(tmp_path):
    r = M.run_path("guardian_killed", tmp_path, action=M.kill_guardian())
    assert r.rc == 1, _detail(r)
    assert r.status == "aborted" and "guardian" in r.reason and "died" in r.reason, _detail(r)
    assert r.end_lines and "guardian" in r.end_lines[0] and "died" in r.end_lines[0], r.end_lines
    assert r.end_lines[1] == "table safe: all axes off, interlocks open (read back)", r.end_lines
    assert M.safe_stops(r.log, SAFE), _detail(r)


def test_the_guardian_killed_then_the_run_the_table_is_already_safe(tmp_path):
    r = M.run_path("guardian_then_run_killed", tmp_path, action=M.kill_guardian(3.0))
    stops = M.safe_stops(r.log, SAFE)
    assert stops, _detail(r)                        # the run's own, before it was killed
    # the guardian's last read bounds its death from below: the run stopped the table within
    # a heartbeat's silence and a stop of it
    at = M.safe_stop_indices(r.log, SAFE)[0]
    last = [t for t, ln in r.log[:at] if M.is_guardian_read(ln)]
    assert last and r.log[at][0] - last[-1] <= M.HEARTBEAT_GONE_S + M.MONITOR_STOP_S + 1e-6, \
        _detail(r)
    assert any("guardian" in m and "died" in m for _, _, m in r.events), _detail(r)


@pytest.mark.parametrize("seed", [3, 4])
def test_another_clients_rate_demand_ends_the_run_and_the_table_is_safe_within_2_s(tmp_path, seed):
    # an instant drawn across the telemetry's read grid: the bound must hold wherever it falls
    t_cmd = round(6.0 + random.Random(seed).uniform(0.0, 1.0), 3)
    r = M.run_path(f"foreign_{seed}", tmp_path, faults=(
        "foreign_command=:Dem:Rate 1,100", f"foreign_command_at_s={t_cmd}"))
    assert r.rc == 1 and r.status == "aborted", _detail(r)
    assert "not doing what the plan commands" in r.reason and "outer axis" in r.reason, r.reason
    t_safe = M.stopped_at(r.log, t_cmd, SAFE)
    assert t_safe is not None and t_safe - t_cmd <= M.DEVIATION_STOP_S, (t_cmd, t_safe, _detail(r))


def test_another_clients_motion_during_a_static_record_ends_the_run(tmp_path):
    t_cmd = 12.37
    r = M.run_path("foreign_static", tmp_path, procedure=M.STATIC, faults=(
        "foreign_command=:Dem:Rate 1,100;:Mode:Rate 1", f"foreign_command_at_s={t_cmd}"))
    assert r.rc == 1 and "not doing what the plan commands" in r.reason, _detail(r)
    t_safe = M.stopped_at(r.log, t_cmd, SAFE)
    assert t_safe is not None and t_safe - t_cmd <= M.DEVIATION_STOP_S, (t_cmd, t_safe, _detail(r))


@pytest.mark.parametrize("restart_s", [2.0, 0.05])
def test_a_controller_restart_stops_the_run_before_any_motion_on_factory_limits(tmp_path,
                                                                                restart_s):
    """A restart of 2 s: the run sees the link lost and stops; when the link is back the stop
    goes through, and what the controller then holds (its factory limits, not the station's
    tighter ones) says it restarted. A restart shorter than a read period (50 ms): the link is
    back at the next read, and the controller's limits, read back before anything else is
    sent, say it lost its state."""
    t_restart = 8.0
    r = M.run_path("restart", tmp_path, station=M.TIGHT_STATION,
                   faults=(f"restart_at_s={t_restart}", f"restart_s={restart_s:g}"))
    assert r.rc == 1 and r.status == "aborted", _detail(r)
    assert "restarted" in r.reason and "100" in r.reason, r.reason
    assert "lost its state" in r.reason and "controller holds 500 deg/s" in r.reason, r.reason
    if restart_s < 0.25:                          # under the telemetry's read period
        assert "after the reconnection" in r.reason, r.reason
    after = [ln for t, ln in M.commands(r.log) if t >= t_restart]
    assert after and set(after) <= set(SAFE), after       # nothing but stops after it
    assert any("table link back" in m for _, _, m in r.events), _detail(r)
    assert any("table link lost" in m for _, _, m in r.events), _detail(r)


def test_a_controller_that_ignores_a_steps_limit_never_ramps_on_its_own(tmp_path):
    r = M.run_path("limit_ignored", tmp_path, procedure=M.RAMP,
                   faults=(r"ignore_command=:Limit 1,R,500,2$",))
    assert r.rc == 1 and r.status == "aborted", _detail(r)
    assert "does not hold the limit of line" in r.reason and "acceleration" in r.reason, r.reason
    cmds = [ln for _, ln in M.commands(r.log)]
    i = cmds.index(":Limit 1,R,500,2")
    assert not any(ln.startswith(":Dem:Rate") for ln in cmds[i:]), cmds[i:]


def test_link_down_ten_seconds_the_table_ends_confirmed_safe_without_anyone(tmp_path):
    t_down, down_s = 8.0, 10.0
    r = M.run_path("link_down", tmp_path, faults=(f"link_down_at_s={t_down}",
                                                 f"link_down_s={down_s}"))
    assert r.rc == 3, _detail(r)                       # the run could not confirm it ...
    assert any("goes on trying" in ln for ln in r.end_lines), r.end_lines
    g = r.guardian
    assert g.get("confirmed") and g.get("final"), g    # ... its guardian did, once back
    assert "handed the table over" in g.get("reason", ""), g
    stops = M.safe_stops(r.log, SAFE)
    assert stops and stops[-1] >= t_down + down_s, (stops, _detail(r))
    assert g["attempts_all"] > 2, g                   # tried again and again


def test_a_lost_table_link_ends_the_run_within_half_a_second(tmp_path):
    t_down = 8.0
    r = M.run_path("link_lost", tmp_path, faults=(f"link_down_at_s={t_down}", "link_down_s=1"))
    assert r.status == "aborted" and "table link lost" in r.reason, _detail(r)
    clocks = r.extra["clocks"]
    # the run's first safe-stop attempt (its lines fail while the link is down)
    tried = [clocks.from_session(t) for t, _, m in r.events if m.startswith("safe stop: ")]
    assert tried and tried[0] - t_down <= M.LINK_LOST_S, (tried, _detail(r))


def test_a_stop_refused_for_a_while_is_tried_until_confirmed(tmp_path):
    r = M.run_path("refused_for_a_while", tmp_path, procedure=M.SHORT,
                   faults=("refuse_stop=interlock", "refuse_stop_until_s=30"))
    assert r.rc == 3, _detail(r)
    assert any(ln.startswith("TABLE NOT CONFIRMED SAFE") for ln in r.end_lines), r.end_lines
    g = r.guardian
    assert g.get("confirmed") and g.get("final") and g["attempts_all"] > 2, g
    stops = M.safe_stops(r.log, list(compile_plan(str(M.SHORT), default_station()).safe_stop_acl))
    assert stops and stops[-1] >= 30.0, stops


@pytest.mark.parametrize("policy", ["refuse", "replace"])
def test_a_controller_serving_one_connection_is_refused_naming_the_choice(tmp_path, policy):
    r = M.run_path(f"one_client_{policy}", tmp_path, procedure=M.SHORT,
                   faults=("max_clients=1", f"extra_client={policy}"))
    assert r.rc == 2, _detail(r)
    err = r.console.strip().splitlines()[-1]
    assert "one connection at a time" in err and "table.guardian: none" in err, err
    assert [ln for _, ln in M.commands(r.log)] == [], "a command reached the table"


def test_the_monitor_checks_can_fail():
    bad = M.MonitorRun("x", 0, "", "", [], None)
    checks = M.frozen_checks(bad, SAFE)
    assert [k for k, ok in checks.items() if ok] == ["no traceback"], checks
    assert M.stopped_at([(1.0, SAFE[0])], 0.0, SAFE) is None


def test_the_procedures_here_are_what_the_paths_need():
    assert (PROCEDURES / "exit_limited_turn.yaml").exists()
    plan = compile_plan(str(M.LIMITED), load_station(str(M.LIMITED_STATION)))
    (ex,) = plan.excursions
    assert ex.limit_low_deg == -90 and ex.limit_high_deg == 90 and ex.high_deg < 90
