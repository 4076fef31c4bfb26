"""labkit watch below the browser: the bins the plots keep, the follower of a growing session
(read-only, unlocked, in fixed memory), the plan and the safe stop read from the record, the
receiver's view, the server's routes, and the command line's refusals."""
from __future__ import annotations

import json
import math
import subprocess
import sys
import threading
import tracemalloc

import numpy as np
import pytest

from labkit.core.errors import SessionError
from labkit.core.station import default_station
from labkit.session.store import SessionStore
from labkit.watch.bins import MinMaxBins, Stride
from labkit.watch.follow import Follower
from labkit.watch.plan_view import plan_of, progress, safe_stop_view
from watch_support import PROCEDURES, imu_rows, new_session, request, serving, sha, state


# ------------------------------------------------------------------ bins
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_min_max_bins_keep_every_excursion_in_fixed_memory(seed):
    rng = np.random.default_rng(seed)
    n = 50_000
    t = np.cumsum(rng.uniform(0.005, 0.01, n))
    v = rng.normal(0, 1, (n, 2))
    v[rng.integers(0, n, 50), 1] = np.nan
    b = MinMaxBins(2, capacity=64)
    gens, i = [], 0
    while i < n:
        k = int(rng.integers(1, 3000))
        b.add(t[i:i + k], v[i:i + k])
        gens.append(b.gen)
        i += k
        assert b.n <= 64 and b.rows == min(i, n)
    assert gens == sorted(gens) and b.gen > 0          # merges happened, counted
    w = b.width
    assert w >= n / 64 and b.n == math.ceil(n / w)
    for j in range(b.n):                                # every bin against the rows it covers
        rows = slice(j * w, min((j + 1) * w, n))
        for c in range(2):
            col = v[rows, c]
            assert b.vmin[j, c] == np.nanmin(col) and b.vmax[j, c] == np.nanmax(col)
            assert t[rows][np.nanargmin(col)] == b.tmin[j, c]
            assert t[rows][np.nanargmax(col)] == b.tmax[j, c]
        assert b.t_first[j] == t[rows][0] and b.t_last[j] == t[rows][-1]
    t2, v2 = b.points()
    assert t2.shape == (2 * b.n, 2)
    for c in range(2):
        assert np.all(np.diff(t2[:, c]) >= 0)                # drawn in time order
        assert np.nanmax(v2[:, c]) == np.nanmax(v[:, c])     # the record's extremes are drawn
        assert np.nanmin(v2[:, c]) == np.nanmin(v[:, c])
    a, z = b.rows_between(t[1000], t[2000])
    assert a <= 1000 and z >= 2001 and z - a <= 1001 + 2 * w


def test_bins_stable_marks_what_later_samples_cannot_change():
    b = MinMaxBins(1, capacity=8)
    b.add(np.arange(3.0), np.arange(3.0)[:, None])
    assert (b.n, b.width, b.stable) == (3, 1, 3)
    b.add(np.arange(3.0, 20.0), np.arange(3.0, 20.0)[:, None])
    assert b.width == 4 and b.n == 5 and b.stable == 5        # 20 rows = 5 full bins of 4
    b.add(np.array([20.0]), np.array([[-1.0]]))
    assert b.stable == 5 and b.n == 6                         # the new bin is still filling


def test_stride_keeps_every_kth_sample():
    s = Stride(1, capacity=10)
    for a in range(0, 1000, 37):
        k = np.arange(a, min(a + 37, 1000))
        s.add(k.astype(float), k[:, None].astype(float))
    assert s.n <= 10 and s.gen > 0
    kept = s.points()[0]
    assert np.array_equal(kept, np.arange(0, 1000, s.stride)[:s.n])


# ------------------------------------------------------------------ the follower
def test_follower_sees_each_flush_and_reads_only_new_rows(tmp_path):
    w = new_session(tmp_path)
    f = Follower(w.path)
    assert f.look() and f.state["status"]["word"] == "running" and f.imu_total == 0
    w.add_event(0.0, "info", "step 1/9 (line 14): servo on: outer, middle, inner")
    w.add_event(0.5, "info", "step 6/9 (line 24): record 'yaw_rate_6dps' for 300 s")
    seg = w.add_segment("yaw_rate_6dps", "rate", 5, 0.5, None, rate_dps=(6.0, 0, 0))
    imu_rows(w, 0, 200)
    w.append_telemetry(np.arange(10) / 10.0, np.c_[6 * np.arange(10) / 10.0, np.zeros((10, 2))],
                       np.c_[np.full(10, 6.0), np.zeros((10, 2))])
    assert not f.look() or f.imu_total == 0          # nothing flushed yet: nothing seen
    w.flush()
    assert f.look()
    assert f.imu_total == f.imu.rows == 200 and f.table.rows == 10
    assert f.state["progress"]["current"] == 5 and f.state["progress"]["steps_total"] == 9
    assert f.state["latest_table"]["position_deg"][0] == pytest.approx(5.4)
    assert f.state["latest_imu"]["values"][2] == 199.0             # gyro z = row number
    assert [e["i"] for e in f.events] == [0, 1]
    rec = f.state["segments"][0]
    assert rec["t_end_s"] is None and rec["recorded"] == 190       # 0.5 s .. 9.95 s at 20 Hz
    imu_rows(w, 200, 500)
    w.add_event(25.0, "info", "table safe: all axes off, interlocks open (read back, attempt 1)")
    w.end_segment(seg, 20.0)
    w.flush()
    assert f.look() and f.imu.rows == 500 and len(f.events) == 3 and f.events_read == 3
    # both ends counted, as the run counts them (12001 samples of a 600 s record at 20 Hz)
    assert [f.state["segments"][0][k] for k in ("recorded", "expected", "lost")] == [391, 390, 0]
    assert f.state["safe_stop"]["state"] == "confirmed"
    assert not f.look()                                            # nothing new: no change
    w.close("completed", "all steps done", extra={"safe_stop": {"confirmed": True,
                                                                "summary": "all axes off"}})
    before = sha(w.path)
    assert f.look() and f.state["status"]["word"] == "completed" and f.finished
    assert not f.look()                                            # finished: nothing read
    assert sha(w.path) == before                                   # the looks wrote nothing


HOLD = ("import sys, time, h5py; sys.path.insert(0, sys.argv[3])\n"
        "from labkit.watch.follow import open_readonly\n"
        "import pathlib; p = pathlib.Path(sys.argv[1])\n"
        "f = open_readonly(p) if sys.argv[2] == 'watch' else h5py.File(p, 'r')\n"
        "print('open', flush=True); sys.stdin.readline(); f.close()\n")


def _held_by_another_process(path, how):
    import pathlib
    p = subprocess.Popen([sys.executable, "-c", HOLD, str(path), how,
                          str(pathlib.Path(__file__).resolve().parents[1])],
                         stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    assert p.stdout.readline().strip() == "open"
    return p


def test_a_look_takes_no_lock_so_the_run_can_reopen_its_file(tmp_path):
    """After its close a run reopens its session read-write (the calibration result, the
    compensated samples). A reader in another process that held a lock then would make that
    fail: the follower's open takes none. A plain h5py open beside it shows the check can fail."""
    w = new_session(tmp_path)
    imu_rows(w, 0, 100)
    w.close("completed", "all steps done")
    for how, name in (("watch", "while_watched"), ("plain", "while_locked")):
        p = _held_by_another_process(w.path, how)
        try:
            if how == "watch":
                SessionStore.add_result(w.path, name, {"x": np.arange(3)}, {"a": 1})
            else:
                with pytest.raises(SessionError, match="cannot store result"):
                    SessionStore.add_result(w.path, name, {"x": np.arange(3)}, {})
        finally:
            p.communicate("done\n", timeout=30)
    assert [r.name for r in SessionStore.open(w.path).results] == ["while_watched"]


def test_looks_and_a_writer_in_another_thread_agree_row_for_row(tmp_path):
    w = new_session(tmp_path)
    f = Follower(w.path, capacity=4096)
    stop = threading.Event()

    def looking():
        while not stop.is_set():
            f.look()

    th = threading.Thread(target=looking)
    th.start()
    try:
        for a in range(0, 4000, 100):
            imu_rows(w, a, a + 100)
            w.flush()
    finally:
        stop.set()
        th.join()
    w.close("completed", "done")
    while f.look() or not f.finished:
        pass
    t2, v2 = f.imu.points()
    assert f.imu.width == 1 and f.imu.rows == 4000
    np.testing.assert_array_equal(v2[0::2, 2], np.arange(4000.0))   # gyro z = row: none lost
    np.testing.assert_array_equal(t2[0::2, 2], np.arange(4000) / 20.0)


@pytest.mark.parametrize("n", [120_000, 480_000])
def test_memory_is_one_block_whatever_the_record_length(tmp_path, n):
    """What a look holds is one block of rows plus the bins: the same for a record four times
    as long (the bound is the block's columns, 8 values of 8 bytes a row, times a few copies)."""
    w = new_session(tmp_path, rate_hz=133.0)
    for a in range(0, n, 60_000):
        imu_rows(w, a, a + 60_000, rate_hz=133.0)
        w.flush()
    w.close("completed", "done")
    block = 8192
    f = Follower(w.path, block_rows=block, budget_rows=4 * block, capacity=1000)
    tracemalloc.start()
    try:
        peaks = []
        while not f.finished:
            tracemalloc.reset_peak()
            f.look()
            peaks.append(tracemalloc.get_traced_memory()[1])
    finally:
        tracemalloc.stop()
    assert len(peaks) >= n // (4 * block)                    # a long record takes many looks
    assert max(peaks) < 12 * block * 8 * 8 + 4_000_000, max(peaks)
    assert f.imu.n <= 1000 and f.imu.rows == n
    assert f.imu.vmax[:f.imu.n, 2].max() == n - 1           # the whole record is in the bins


def test_window_gives_every_sample_of_a_zoom_and_bins_of_a_wide_one(tmp_path):
    w = new_session(tmp_path)
    imu_rows(w, 0, 20_000)
    w.close("completed", "done")
    f = Follower(w.path, capacity=200)
    f.look()
    got = f.window("imu", 100.0, 110.0, points=4000)
    assert got["full_rate"]
    np.testing.assert_allclose(got["t"][2], np.arange(2000, 2201) / 20.0)
    np.testing.assert_array_equal(got["v"][2], np.arange(2000, 2201))
    wide = f.window("imu", 0.0, 1000.0, points=1000)
    assert not wide["full_rate"] and wide["t"].shape[1] <= 1000
    assert wide["v"][2].max() == 19_999 and wide["v"][2].min() == 0


def test_an_unclosed_session_is_followed_to_its_last_flush(tmp_path):
    """A writer that died (its pid gone) without closing: the file still says running and its
    flags are set; the follower reads it read-only in SWMR mode and calls it unclosed."""
    code = (
        "import sys, os, signal; sys.path.insert(0, sys.argv[2])\n"
        "from watch_support import new_session, imu_rows\n"
        "w = new_session(sys.argv[1]); imu_rows(w, 0, 300); w.flush(); imu_rows(w, 300, 400)\n"
        "print(w.path, flush=True); os.kill(os.getpid(), signal.SIGKILL)\n")
    here = str(__import__("pathlib").Path(__file__).parent)
    p = subprocess.run([sys.executable, "-c", code, str(tmp_path), here], capture_output=True,
                       text=True, timeout=60)
    path = p.stdout.strip()
    f = Follower(path)
    f.look()
    assert f.state["status"]["word"] == "unclosed" and f.state["status"]["writer_flags"]
    assert f.imu_total == 300 == len(SessionStore.open(path).imu)
    assert f.state["latest_imu"]["values"][2] == 299.0


# ------------------------------------------------------------------ plan, progress, safe stop
def test_the_plan_compiles_from_the_session_and_the_step_comes_from_the_log():
    plan, note = plan_of((PROCEDURES / "yaw_rate_6dps.yaml").read_text(), default_station(), {},
                         "s.h5")
    assert note is None and [s.kind for s in plan.steps] == [
        "servo", "position", "imu", "rate", "warmup", "record", "check", "stop", "servo"]
    events = [{"t_s": 0.0, "message": "step 1/9 (line 14): servo on"},
              {"t_s": 31.4, "message": "step 6/9 (line 24): record 'yaw_rate_6dps' for 300 s"}]
    p = progress(plan, events, [], 131.4, ended=False)
    assert p["current"] == 5 and p["step_elapsed_s"] == pytest.approx(100.0)
    assert p["step_left_s"] == pytest.approx(200.0)
    rest = sum(s.expected_s for s in plan.steps[6:])
    assert p["total_left_s"] == pytest.approx(200.0 + rest)
    late = progress(plan, events, [], 400.0, ended=False)
    assert late["step_left_s"] == 0.0                       # late, never negative
    assert progress(plan, events, [], 400.0, ended=True)["total_left_s"] == 0.0
    bad, why = plan_of("steps: [{nonsense: 1}]\n", default_station(), {}, "s.h5")
    assert bad is None and "does not compile" in why
    none, why = plan_of("name: x\nsteps: []\n", None, {}, "s.h5")
    assert none is None and "station" in why


def test_the_safe_stop_is_red_unless_read_back_safe():
    ok = [{"t_s": 9.0, "level": "info", "message": "safe stop: :Mode:Off 1: ok"},
          {"t_s": 9.0, "level": "info", "message": "table safe: all axes off, interlocks open "
                                                   "(read back, attempt 1)"}]
    bad = [{"t_s": 9.0, "level": "error", "message": "safe stop: :Mode:Off 1: timeout"},
           {"t_s": 9.5, "level": "error", "message": "TABLE NOT CONFIRMED SAFE after 3 "
                                                     "attempts: outer mode unknown"}]
    assert safe_stop_view([], {}, {}, True, False)["state"] == "pending"
    v = safe_stop_view(ok, {}, {}, True, False)
    assert v["state"] == "confirmed" and v["t_s"] == 9.0 and v["lines"][0]["ok"]
    v = safe_stop_view(bad, {}, {}, True, False)
    assert v["state"] == "not-confirmed" and not v["lines"][0]["ok"]
    end = {"status": "failed", "safe_stop": {"confirmed": False, "summary": "outer unknown"}}
    assert safe_stop_view([], end, {}, True, True)["state"] == "not-confirmed"
    guardian = {"confirmed": True, "summary": "table safe: all axes off", "states": {}}
    v = safe_stop_view([], {}, {"guardian": guardian}, True, True)
    assert v["state"] == "confirmed" and v["by"] == "guardian"
    assert safe_stop_view([], {}, {}, True, True)["state"] == "unknown"       # ended, no word
    assert safe_stop_view([], {}, {}, False, True)["state"] == "none"         # a field run
    refused = {"status": "failed", "safe_stop": None}
    assert safe_stop_view([], refused, {}, True, True)["state"] == "never-commanded"


# ------------------------------------------------------------------ the receiver
def test_gps_track_pdop_and_outages(tmp_path):
    from labkit.instruments.gps_fix import GpsFix

    w = new_session(tmp_path, procedure="field_gps", gps=True,
                    metadata={"stream_mode": "polled", "nominal_rate_hz": 20.0, "table": "none",
                              "gps_period_s": 0.5})
    from labkit.core.earth import radii_m

    lat0, lon0 = -23.2, -45.9
    r_m = radii_m(math.radians(lat0))[0] + 600.0
    epochs = [k for k in range(0, 400) if not 200 <= k < 220]       # 10 s of silence
    for k in epochs:
        fix = not 100 <= k < 110                                    # 5 s of epochs without one
        north = 10.0 * k * 0.5                                      # 10 m/s due north
        w.append_gps_fix(GpsFix(utc_sod_s=3600 + 0.5 * k, utc_date=None,
                                lat_deg=lat0 + math.degrees(north / r_m) if fix else math.nan,
                                lon_deg=lon0 if fix else math.nan, h_m=600.0,
                                vel_ned_mps=(10.0, 0.0, 0.0), pdop=1.5 + (k == 50), hdop=1.0,
                                vdop=1.2, n_sats=8, solution_type=0, has_fix=fix), 0.5 * k)
    w.flush()
    f = Follower(w.path)
    f.look()
    g = f.state["gps"]
    assert f.info["field"] and not f.info["table"]
    assert g["fixes"] == len(epochs) - 10 and g["no_fix"] == 10
    spans = [(o["t_start_s"], o["t_end_s"], o["what"]) for o in g["outages"]]
    assert spans == [(50.0, 55.0, "epochs without a fix"), (99.5, 110.0, "no epochs")]
    n, e = f.gps.track.points()[1].T
    assert np.all(np.abs(e) < 1e-6)
    assert n[-1] == pytest.approx(10.0 * 399 * 0.5, rel=1e-9)
    assert f.gps.pdop.vmax[:f.gps.pdop.n, 0].max() == 2.5
    assert f.state["safe_stop"]["state"] == "none"


# ------------------------------------------------------------------ the server
def test_the_server_answers_get_only_on_loopback_names_and_ships_its_assets(tmp_path):
    from labkit.watch.server import Watch, plotly_js_path

    w = new_session(tmp_path)
    imu_rows(w, 0, 400)
    w.add_event(1.0, "warning", "IMU link lost: no byte for 0.25 s")
    w.close("failed", "IMU link lost")
    with serving(Watch(w.path, interval_s=0.2)) as url:
        code, head, body = request(url)
        assert code == 200 and b'src="/assets/plotly.min.js"' in body
        for ref in (b"http://", b"https://", b"//cdn"):
            assert ref not in body.replace(b"http://127.0.0.1", b"")
        code, head, js = request(url + "assets/plotly.min.js")
        assert code == 200 and js == plotly_js_path().read_bytes() and len(js) > 1_000_000
        code, _, page_js = request(url + "static/watch.js")
        assert code == 200 and b"http" not in page_js
        for method in ("POST", "PUT", "DELETE", "PATCH"):
            for path in ("", "api/state", "api/stream", "api/window"):
                assert request(url + path, method=method)[0] == 405, (method, path)
        assert request(url, headers={"Host": "evil.example:80"})[0] == 400
        assert request(url + "static/../follow.py")[0] == 404
        s = state(url)
        assert s["info"]["procedure"] == "yaw_rate_6dps" and s["state"]["samples"] == 400
        assert s["state"]["status"]["word"] == "failed"
        assert [e["message"] for e in s["events"]] == ["IMU link lost: no byte for 0.25 s"]
        assert len(s["series"]["imu"]["v"]) == 7 and s["series"]["imu"]["start"] == 0
        code, _, body = request(url + "api/window?series=imu&t0=2&t1=3")
        got = json.loads(body)
        assert code == 200 and got["full_rate"] and got["v"][2] == list(range(40, 61))
        assert request(url + "api/window?series=../x&t0=0&t1=1")[0] == 400


def test_the_stream_sends_each_connection_only_what_is_new(tmp_path):
    from labkit.watch.server import Watch

    w = new_session(tmp_path)
    imu_rows(w, 0, 100)
    w.flush()
    watch = Watch(w.path)
    watch.look()
    cur: dict = {}
    first = watch.message(cur)
    assert "info" in first and first["series"]["imu"]["start"] == 0
    assert len(first["series"]["imu"]["t"][0]) == 200                      # 2 points a bin
    assert watch.message(cur)["series"] == {} and "info" not in watch.message(cur)
    imu_rows(w, 100, 130)
    w.add_event(6.0, "info", "step 6/9 (line 24): record")
    w.flush()
    watch.look()
    second = watch.message(cur)
    assert second["series"]["imu"]["start"] == 200 and len(second["series"]["imu"]["t"][0]) == 60
    assert [e["message"] for e in second["events"]] == ["step 6/9 (line 24): record"]
    other = watch.message({})                       # a new connection gets everything
    assert other["series"]["imu"]["start"] == 0 and len(other["series"]["imu"]["t"][0]) == 260


# ------------------------------------------------------------------ the command line
HIDE_EXTRAS = ("import sys; sys.modules['starlette'] = None; sys.modules['uvicorn'] = None; "
               "from labkit.cli import entry; sys.argv = ['labkit'] + sys.argv[1:]; entry()")


def test_without_the_watch_extra_one_line_says_what_to_install(tmp_path):
    for args in (["watch", "--latest", "--out", str(tmp_path)],
                 ["run", "static_20hz", "--watch", "--out", str(tmp_path)]):
        p = subprocess.run([sys.executable, "-c", HIDE_EXTRAS, *args], capture_output=True,
                           text=True, timeout=60)
        assert p.returncode == 2, p.stderr
        assert p.stderr.strip().count("\n") == 0 and "Traceback" not in p.stderr
        assert "pip install 'labkit[watch]'" in p.stderr and "starlette" in p.stderr
    assert list(tmp_path.glob("*.h5")) == []          # the run refused before it started


def test_watch_refuses_what_it_cannot_follow_in_one_line(tmp_path, capsys):
    from labkit.cli import main

    (tmp_path / "notes.h5").write_text("not hdf5")
    for args, said in ((["watch", str(tmp_path / "nope.h5")], "no such session file"),
                       (["watch", str(tmp_path / "notes.h5")], "not an HDF5 file"),
                       (["watch", "--latest", "--out", str(tmp_path / "empty")], "no such folder"),
                       (["watch", "--latest", "--out", str(tmp_path)], "holds no session files"),
                       (["watch"], "one of them")):
        assert main(args) == 2
        err = capsys.readouterr().err
        assert err.startswith("labkit watch: error: ") and said in err and err.count("\n") == 1


WATCHER_ALONE = """
import sys, json
from labkit.watch.server import Watch, make_app
from labkit.watch.launch import require_extras
require_extras()
w = Watch(sys.argv[1]); w.look(); w.message({}); make_app(w)
print(json.dumps(sorted(sys.modules)))
"""


def test_a_watcher_process_loads_no_driver_and_no_instrument_library(tmp_path):
    """Read-only by construction, at run time too: a watcher that has followed a session and
    built its page has not even imported pyserial, pyvisa, a driver or the simulators."""
    w = new_session(tmp_path)
    imu_rows(w, 0, 100)
    w.close("completed", "done")
    p = subprocess.run([sys.executable, "-c", WATCHER_ALONE, str(w.path)], capture_output=True,
                       text=True, timeout=120)
    assert p.returncode == 0, p.stderr
    loaded = set(json.loads(p.stdout))
    assert "labkit.watch.follow" in loaded and "h5py" in loaded
    for name in ("serial", "pyvisa", "pyvisa_py", "labkit.instruments.acutrol",
                 "labkit.instruments.imu400", "labkit.instruments.ashtech_z12",
                 "labkit.instruments.guardian", "labkit.sim.serve", "labkit.sim.lockstep",
                 "labkit.procedure.engine", "labkit.procedure.runner"):
        assert name not in loaded, name
