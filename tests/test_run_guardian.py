"""Against one table reached by address (simulators started on their own, as a bench's
instruments are, at real time), runs that meet another run or what one left behind:

- a station with `table.guardian: none`: a kill -9 while the outer axis turns leaves it turning
  (nothing stops it), and the next run reports "found the table live", records it, and brings
  the table to its safe state before anything else;
- two runs at once: the second is refused with a message naming the holder (pid, procedure,
  start time), exit status 2, and sends the table nothing; the first completes unaffected;
- a run refused for an IMU serial that is not the station's sends the table nothing at all.
"""
import json
import re
import sys

import numpy as np

import pytest

from conftest import ROOT, run_labkit

sys.path.insert(0, str(ROOT / "validation"))
from campaign import bench  # noqa: E402
from campaign.runs import PROCEDURES, read_sim_log, sim_logs_in  # noqa: E402

from labkit.core.station import default_station  # noqa: E402
from labkit.instruments.acl_commands import query_axis_state  # noqa: E402
from labkit.procedure.plan import compile_plan  # noqa: E402

pytestmark = pytest.mark.timeout(600)
SAFE = [f":Mode:Off {n}" for n in (1, 2, 3)] + [f":Int:Open {n}" for n in (1, 2, 3)] + \
    [":Util:Lock OFF"]


@pytest.fixture(scope="module")
def sims(tmp_path_factory):
    with bench.Bench(tmp_path_factory.mktemp("bench")) as b:
        yield b


@pytest.fixture
def locks(tmp_path):
    """Instrument locks of these runs only (other runs on this host keep theirs)."""
    return {"LABKIT_LOCK_DIR": str(tmp_path / "locks")}


def test_without_a_guardian_the_next_run_finds_the_table_live_and_stops_it_first(
        sims, tmp_path, locks):
    from labkit.session.store import SessionStore

    station = bench.station_without_guardian(tmp_path / "no_guardian.yaml")
    r = bench.found_live(sims, tmp_path, station, env=locks)
    killed = SessionStore.open(r.killed_session)
    assert any("no guardian" in e.message for e in killed.events)
    # after the kill, until the next run: nothing stopped the table
    after_kill = [ln for t, ln in r.log[:r.log_at_kill] if t >= r.t_kill_s]
    assert not any(ln in SAFE for ln in after_kill), after_kill
    # the next run: its identification and its look at the table, then the safe stop and the
    # read-back before anything else (its IMU too); then its guardian's identification, its
    # proof that its own link outlived the guardian's, its axes, and its own start lines
    mine = [ln for _, ln in r.log[r.log_at_kill:]]
    i = mine.index(SAFE[0])
    look = [query_axis_state([1, 2, 3]), ":Read:Pos? 1;Pos? 2;Pos? 3;Rate? 1;Rate? 2;Rate? 3"]
    assert mine[:i] == ["*IDN?"] + look, mine[:i]
    j = i + len(SAFE) + 1
    assert mine[i:j] == SAFE + [query_axis_state([1, 2, 3])], mine[i:j]
    assert mine[j:j + 4] == ["*IDN?", ":Query:System?", ":Query:System?", "*CLS"], mine[j:j + 4]
    assert r.rc == 0, r.stdout
    s = SessionStore.open(r.session)
    live = [e for e in s.events if e.message.startswith("found the table live: ")]
    assert live and "outer axis interlock close, mode rate, +6.000 deg/s" in live[0].message
    assert s.end["found_live"] and "mode rate" in s.end["found_live"]
    assert any(ln.startswith("note: the table was found live at start (outer axis interlock "
                             "close, mode rate, +6.000 deg/s") for ln in r.stdout.splitlines())


def test_a_second_run_against_a_table_in_use_is_refused_and_sends_it_nothing(
        sims, tmp_path, locks):
    from labkit.session.store import SessionStore

    r = bench.two_runs(sims, tmp_path, env=locks)
    assert r.second_rc == 2, r.second_stderr
    err = r.second_stderr.strip().splitlines()[-1]
    m = re.search(r"in use by labkit run pid (\d+) on \S+, procedure (\S+), started (\S+Z);", err)
    assert m and int(m.group(1)) == r.first_pid and m.group(2) == "exit_held", err
    assert "nothing was sent to it" in err
    # the table heard the first run's plan, its identification and its guardian's, nothing else
    plan = compile_plan(str(bench.HELD), default_station())
    assert bench.second_run_sent(r.log, plan) == []
    assert r.first_rc == 1, r.first_stdout                  # the harness's Ctrl-C ended it
    s = SessionStore.open(r.first_session)
    assert s.status == "interrupted" and "Ctrl-C" in s.reason
    rec = [g for g in s.segments if g.label == "static"][0]
    # unaffected: its record holds every sample of its own span (the wall clock's span: how
    # long a busy machine made it is not the point), none lost to the second run
    steps = np.diff(s.imu.counter_ext[(s.imu.t_s >= rec.t_start_s) & (s.imu.t_s < rec.t_end_s)])
    assert len(steps) > 100 and set(np.round(steps / (7372.8 / 133)).astype(int)) == {1}, \
        sorted(set(steps))


def test_a_wrong_imu_serial_is_refused_and_the_table_sent_nothing_but_queries(tmp_path):
    st = tmp_path / "station.yaml"
    st.write_text(bench.station_without_guardian(tmp_path / "base.yaml").read_text()
                  .replace("expected_serial: null", "expected_serial: 1"))
    out = tmp_path / "sessions"
    p = run_labkit("run", PROCEDURES / "exit_short.yaml", "--station", st, "--out", out,
                   "--no-calibrate")
    assert p.returncode == 2, p.stderr
    line = p.stderr.strip().splitlines()[-1]
    assert "IMU serial 10597059 is not the station's expected serial 1" in line, line
    assert "nothing was sent to the table but queries" in line
    (log,) = sim_logs_in(out)
    # its identity and a look at each axis (a live table would have been made safe first)
    assert [ln for _, ln in read_sim_log(log)] == ["*IDN?", query_axis_state([1, 2, 3]),
                                                  ":Read:Pos? 1;Pos? 2;Pos? 3;Rate? 1;Rate? 2;Rate? 3"]
    assert not list(out.glob("*.h5"))


def test_a_second_run_through_another_name_of_the_table_is_refused_and_sends_nothing(
        sims, tmp_path, locks):
    """`TCPIP::localhost::P::socket` is `TCPIP0::127.0.0.1::P::SOCKET`: one controller, one lock."""
    r = bench.two_runs(sims, tmp_path, env=locks, second_by_alias=True)
    assert r.second_rc == 2, r.second_stderr
    err = r.second_stderr.strip().splitlines()[-1]
    assert "is in use by labkit run pid" in err and "nothing was sent to it" in err, err
    plan = compile_plan(str(bench.HELD), default_station())
    assert bench.second_run_sent(r.log, plan) == []
    assert r.first_rc == 1, r.first_stdout


def test_run_and_guardian_killed_together_station_check_names_the_live_table_and_stop_ends_it(
        sims, tmp_path, locks):
    home = {"LABKIT_HOME": str(tmp_path / "home")}
    r = bench.both_killed(sims, tmp_path, env={**locks, **home})
    # nothing stopped the table after the kill, until `labkit stop`
    assert not any(ln in SAFE for _, ln in r.log[r.log_at_kill:r.log_at_kill + 6])
    first = r.check_out.strip().splitlines()[0]
    assert r.check_rc == 3, r.check_out
    assert first.startswith("TABLE LIVE WITH NO OWNER") and "outer axis interlock close" in first \
        and "+6.000 deg/s" in first and "labkit stop" in first, first
    assert r.stop_rc == 0, r.stop_out
    assert "before: outer axis interlock close" in r.stop_out, r.stop_out
    assert "table safe: all axes off, interlocks open (read back" in r.stop_out, r.stop_out
    assert r.after_rc == 0, r.after_out
    assert "table state: every axis off, open and at rest" in r.after_out, r.after_out
    log = (tmp_path / "home" / "table-events.jsonl").read_text().splitlines()
    events = [json.loads(ln)["event"] for ln in log]
    assert events[:2] == ["found live, no owner", "stopped by hand"], events
