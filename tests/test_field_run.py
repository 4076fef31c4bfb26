"""`labkit run field_gps.yaml` end to end on the simulators in virtual time (a subprocess, as a
user runs it), then `labkit navigate` on the session it wrote, checked against the injected
truth; the same seed twice gives the same imu/ and gps/ data."""
from __future__ import annotations

import json
from concurrent.futures import ThreadPoolExecutor
from datetime import datetime, timedelta, timezone

import h5py
import numpy as np
import pytest

from conftest import ROOT, run_labkit, session_of
from labkit.core.errors import ConfigError
from labkit.core.station import default_station
from labkit.procedure.plan import compile_plan_text
from labkit.session.gps import read_gps
from labkit.session.store import SessionStore

SCENARIO = ROOT / "tests" / "scenarios" / "field_short.yaml"
CLOCK_OFFSET_S = 0.4           # the scenario's receiver clock, ahead of the world's


# A whole run in a subprocess, as a user runs it: 114 s of a simulated drive in virtual time,
# about ten seconds of wall time each. Marked slow; still in the default suite.
slow = pytest.mark.slow


def field_run(out, *extra, seed=7):
    return run_labkit("run", "field_gps.yaml", "--scenario", SCENARIO, "--seed", seed, "--out",
                      out, *extra, timeout=400)


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """The same run twice (same seed, two folders), side by side."""
    dirs = [tmp_path_factory.mktemp(f"field{k}") for k in range(2)]
    with ThreadPoolExecutor(2) as pool:
        procs = list(pool.map(field_run, dirs))
    return procs


@slow
def test_a_field_run_completes_without_a_table(runs):
    r = runs[0]
    assert r.returncode == 0, r.stdout + r.stderr
    out = r.stdout.strip().splitlines()
    assert out[0] == "status: completed (all steps done)"
    assert out[1] == "table: none (a field run: no table was opened or commanded)"
    assert any(ln.startswith("gps: ") and "link ok" in ln for ln in out)
    path = session_of(r)                               # the session path, last
    s = SessionStore.open(path)
    md = s.meta["metadata"]
    assert s.status == "completed" and md["table"] == "none" and not md["guardian"]
    assert len(s.telemetry) == 0 and md["sim_table_log"] if "sim_table_log" in md else True
    assert [(x.label, x.kind) for x in s.segments] == [("static", "parked"), ("drive", "drive")]
    assert s.end["safe_stop"] is None and s.end["table"] == "none"
    # the data keep the drive's UTC; the file is named by the day it was recorded
    assert s.meta["start_utc"].startswith("2006-11-20")
    wall = md["recorded_wall_utc"]
    assert path.name.startswith(wall[:10].replace("-", "") + "T") and abs(
        datetime.now(timezone.utc) - datetime.fromisoformat(wall.replace("Z", "+00:00"))
    ) < timedelta(hours=1)
    assert s.meta["simulated"] and "run" in s.meta["simulated_by"]
    # the parked record ends before the car moves off (25 s into the drive, world time)
    t0 = md["sim_world_t0_s"]
    assert s.segments[0].t_end_s + t0 <= 25.0
    assert s.segments[1].t_end_s + t0 >= 113.69       # the drive to its end


@slow
def test_the_receiver_is_recorded_and_aligned_to_the_session_clock(runs):
    g = read_gps(session_of(runs[0]))
    assert len(g) > 200 and g.quality["bad_lines"] == 0
    assert all(g.line(int(i)).startswith(b"$PASHR,POS,") for i in g.line_index if i >= 0)
    # outage 62 .. 70 s of the drive: 16 epochs without a fix, every one recorded
    assert int((~g.has_fix).sum()) == 16
    # In virtual time each epoch's first line is read at the epoch's own instant, so host time
    # minus receiver time is exactly minus the receiver's clock offset: the lower envelope finds
    # it to the float rounding of 1e9-second UTC stamps (< 1 us).
    a = g.alignment
    assert a.method == "lower-envelope"
    assert a.offset_s == pytest.approx(-CLOCK_OFFSET_S, abs=1e-6)
    assert np.allclose(g.t_host_s, g.t_s, atol=1e-6)


@slow
def test_the_same_seed_gives_the_same_imu_and_gps_data(runs):
    a, b = (session_of(r) for r in runs)
    with h5py.File(a, "r") as fa, h5py.File(b, "r") as fb:
        groups = [n for n in ("imu", "raw", "gps") if n in fa]
        assert "gps" in groups and "imu" in groups
        names = []
        fa.visititems(lambda n, o: names.append(n) if isinstance(o, h5py.Dataset) and
                      n.split("/")[0] in groups else None)
        assert len(names) > 10
        for n in names:
            x, y = fa[n][()], fb[n][()]
            nan = np.asarray(x).dtype.kind == "f"         # no-fix epochs hold NaN positions
            assert np.array_equal(x, y, equal_nan=nan), n


@slow
def test_navigate_the_recorded_session_against_the_injected_truth(runs, tmp_path):
    path = session_of(runs[0])
    r = run_labkit("navigate", path, "-o", tmp_path / "nav", "--json", timeout=300)
    assert r.returncode == 0, r.stderr
    doc = json.loads(r.stdout)
    truth = doc["summary"]["truth"]
    assert (tmp_path / "nav" / "index.html").exists()
    assert (tmp_path / "nav" / "trajectory.csv").exists()
    # Tolerance from the receiver's noise: the fused position cannot remove the receiver's
    # time-correlated error (uere 1.6 m, tau 30 s) and should not add to it, so its horizontal
    # RMS where the GPS is good is about the receiver's: HDOP sqrt(uere^2 + white^2) =
    # (0.55 x 1.9) sqrt(1.6^2 + 0.3^2) = 1.70 m. Over ~90 s the error has about three
    # independent values per axis (tau 30 s): six in all, and the RMS of six unit normals stays
    # below 1.94 with probability 0.999 (chi-square, 6 dof, 22.5 / 6): tolerance 1.94 x 1.70 =
    # 3.3 m.
    assert truth["rms_h_good_m"] < 3.3
    # The filter's own uncertainty covers its errors: 3-sigma holds the truth 98.9 % of the time
    # for a 2-D Gaussian; at least 90 % allows for the few independent samples.
    assert truth["inside_3sigma_h"] >= 0.9
    # the outage of the scenario is the one the navigator saw (8 s, no fix)
    gaps = [o for o in doc["outages"] if o["kind"] == "no fix"]
    assert len(gaps) == 1 and gaps[0]["duration_s"] == pytest.approx(8.5, abs=0.6)


@slow
def test_a_lost_gps_link_aborts_with_the_data_kept(tmp_path):
    r = field_run(tmp_path, "--sim-fault", "gps.link_loss_at_s=40")
    assert r.returncode == 1, r.stdout + r.stderr
    out = r.stdout.strip().splitlines()
    assert out[0].startswith("status: aborted (GPS link lost:")
    assert any(ln.startswith("gps: ") and "link lost" in ln for ln in out)
    s = SessionStore.open(session_of(r))
    assert s.status == "aborted"
    assert any("GPS link lost" in e.message and e.level == "error" for e in s.events)
    g = read_gps(s.path)
    t0 = s.meta["metadata"]["sim_world_t0_s"]
    # every epoch before the receiver fell silent at 40 s (world time) is kept, none after
    assert g.t_host_s.max() + t0 < 40.0 and g.t_host_s.max() + t0 >= 39.5 - CLOCK_OFFSET_S
    assert len(s.imu) > 20 * 30


def test_check_says_there_is_no_table():
    r = run_labkit("check", "field_gps.yaml", "--scenario", SCENARIO)
    assert r.returncode == 0, r.stderr
    assert "no table (table: none): no table is opened or locked" in r.stdout
    assert "ACL" not in r.stdout and "GPS $PASHS,NME,PER,0.5" in r.stdout
    assert "until 5 s before the car moves off at 25 s" in r.stdout


def test_a_table_procedure_takes_no_gps_or_scenario(tmp_path):
    r = run_labkit("run", "static_20hz", "--scenario", "short", "--out", tmp_path)
    assert r.returncode == 2 and "field procedures (table: none)" in r.stderr


FIELD_HEAD = "name: f\ntable: none\nsteps:\n"


@pytest.mark.parametrize("steps, line, where, words", [
    ("  - servo: on\n", 4, "steps[0].servo", "no table"),
    ("  - imu: {mode: polled, rate_hz: 20}\n  - record: {label: a, duration_s: 5, until: drive_start}\n",
     5, "steps[1].record.until", "parked: true"),
    ("  - gps: {period_s: 0.25}\n", 4, "steps[0].gps.period_s", "0.5 to 999.5 s"),
    ("  - gps: {}\n  - gps: {}\n", 5, "steps[1].gps", "one GPS configuration"),
])
def test_field_plan_mistakes_name_file_line_field(steps, line, where, words):
    with pytest.raises(ConfigError) as e:
        compile_plan_text(FIELD_HEAD + steps, default_station(), "f.yaml")
    assert (e.value.file, e.value.line, e.value.field) == ("f.yaml", line, where)
    assert words in str(e.value)


def test_a_gps_step_needs_a_field_procedure():
    with pytest.raises(ConfigError, match="add `table: none`"):
        compile_plan_text("name: t\nsteps:\n  - gps: {}\n", default_station(), "t.yaml")
