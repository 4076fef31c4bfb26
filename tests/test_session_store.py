"""SessionStore: a writer killed with SIGKILL, damaged files, calibration input, stored results."""
from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import textwrap
import time
from datetime import datetime, timezone

import h5py
import numpy as np
import pytest

from labkit.calib.data import CalibInput, calib_input
from labkit.core.errors import SessionError
from labkit.session.repair import repair_session
from labkit.session.store import SessionStore
from labkit.session.summary import summarize
from labkit.session.superblock import read_superblock
from labkit.session.writer import SessionWriter

store_calibration = SessionStore.add_result

START = datetime(2026, 12, 14, 16, 5, 1, tzinfo=timezone.utc)
STATION = textwrap.dedent("""
    site:
      name: LABSIM
      latitude_deg: -23.21132308
      longitude_deg: -45.85917610
      height_m: 641.2032368
    imu: {port: /dev/ttyS0}
""")


def new_writer(out, rate_hz=133.0, **kw):
    args = dict(start_utc=START, procedure_name="static_133hz", imu_serial=12345678, mounting_id="M1",
                metadata={"stream_mode": "continuous", "nominal_rate_hz": rate_hz},
                procedure_text="steps: []\n", station_yaml=STATION)
    args.update(kw)
    return SessionWriter.create(out, **args)


def finished_session(out, n=2000, seed=3):
    rng = np.random.default_rng(seed)
    w = new_writer(out)
    t = np.arange(n) / 133.0
    rate, acc = rng.normal(0, 0.3, (n, 3)), rng.normal(0, 0.05, (n, 3)) + [0, 0, -9.78]
    for i in range(0, n, 50):
        w.append_raw(rng.integers(0, 256, 900, dtype=np.uint8).tobytes(), float(t[i]))
        k = np.arange(i, i + 50)
        w.append_imu(t[i:i + 50], k % 65536, k, rate[i:i + 50], acc[i:i + 50], np.full(50, 30.0))
    w.append_telemetry(np.arange(100) / 10.0, np.zeros((100, 3)), np.zeros((100, 3)))
    w.add_segment("warmup", "warmup", 0, 0.0, 2.0)
    w.add_segment("level", "static", 1, 2.0, 8.0, attitude_deg=(0, 0, 0))
    w.add_segment("spin", "rate", 2, 8.0, t[-1], attitude_deg=(6.0, 1.0, 2.0), rate_dps=(6.0, 0, 0))
    w.add_event(0.0, "info", "start")
    w.close("completed", "all steps done")
    return w.path, t, rate, acc


# ------------------------------------------------------------------ kill -9
CHILD = textwrap.dedent("""
    import json, sys
    from datetime import datetime, timezone
    import numpy as np
    from labkit.session.writer import SessionWriter

    def sample(i):           # deterministic: the parent recomputes what must be on disk
        i = np.asarray(i, float)
        return np.stack([i, -i, 0.5 * i], -1)

    w = SessionWriter.create(sys.argv[1], start_utc=datetime.now(timezone.utc), procedure_name="p",
        imu_serial=7, mounting_id="M1", metadata={"stream_mode": "continuous", "nominal_rate_hz": 133.0},
        procedure_text="", station_yaml="", flush_interval_s=0.05,
        on_flush=lambda s: print(json.dumps(s), flush=True))
    print(json.dumps({"path": str(w.path)}), flush=True)
    w.add_segment("open", "static", 0, 0.0, None)
    i = 0
    while True:
        k = np.arange(i, i + 7)
        w.append_raw((k % 251).astype(np.uint8).tobytes() * 18, float(i))
        w.append_imu(k / 133.0, k % 65536, k, sample(k), -sample(k), k * 0.01)
        if i % 140 == 0:
            w.add_event(i / 133.0, "info", f"sample {i}")
        i += 7
""")


def test_kill_9_keeps_everything_up_to_the_last_flush(tmp_path):
    script = tmp_path / "child.py"
    script.write_text(CHILD)
    p = subprocess.Popen([sys.executable, str(script), str(tmp_path / "out")],
                         stdout=subprocess.PIPE, text=True)
    reports = []
    try:
        msg = {}
        while "path" not in msg:               # create() flushes (and reports) before this line
            msg = json.loads(p.stdout.readline())
        path = msg["path"]
        while len(reports) < 4 or reports[-1]["imu"] < 700:
            reports.append(json.loads(p.stdout.readline()))
        time.sleep(0.02)                       # let the kill land between two flushes
    finally:
        os.kill(p.pid, signal.SIGKILL)
        p.wait()
    for line in p.stdout.read().splitlines():  # flushes reported just before the kill
        try:
            reports.append(json.loads(line))
        except ValueError:                     # a line cut by the kill
            pass
    last = reports[-1]                     # the last flush the child lived to report

    with pytest.raises(OSError):           # HDF5's consistency flags block a normal open ...
        h5py.File(path, "r")
    r = SessionStore.open(path)            # ... the store opens it anyway (read-only SWMR)
    assert r.flags_set and r.status == "unclosed" and "never closed" in r.reason
    imu = r.imu
    n = len(imu)
    print(f"kill -9: {n} samples on disk, {last['imu']} reported flushed, {len(reports)} flushes")
    assert n >= last["imu"]
    k = np.arange(n)
    np.testing.assert_array_equal(imu.t_s, k / 133.0)      # no clock model: receive times
    np.testing.assert_array_equal(imu.rate_dps, np.stack([k, -k, 0.5 * k], -1))
    np.testing.assert_array_equal(imu.counter, k % 65536)
    raw = b"".join(SessionStore.iter_raw(path))
    assert len(raw) >= last["raw_bytes"]
    blocks = [((np.arange(i, i + 7) % 251).astype(np.uint8).tobytes() * 18)
              for i in range(0, 7 * (len(raw) // 126 + 1), 7)]
    assert raw == b"".join(blocks)[:len(raw)]
    ev = r.events
    assert len(ev) >= last["events"]
    assert [e.message for e in ev] == [f"sample {i}" for i in range(0, 140 * len(ev), 140)]
    assert [g.label for g in r.segments] == ["open"] and np.isnan(r.segments[0].t_end_s)
    ci = calib_input(r)                    # an open segment ends at the last sample
    assert ci.segments[0].t_end_s == imu.t_s[-1]
    text = summarize(path)
    assert "unclosed" in text and f"{n} IMU samples" in text
    cut = tmp_path / "cut.h5"                  # a crashed file that lost its tail too
    cut.write_bytes(open(path, "rb").read()[:-100])
    with pytest.raises(SessionError, match="truncated"):
        SessionStore.open(cut)

    with pytest.raises(SessionError):
        store_calibration(path, "bad/name", {}, {})
    msg = repair_session(path)
    assert "cleared" in msg and read_superblock(path).flags == 0
    h5py.File(path, "r").close()           # a normal open works now
    assert "nothing to repair" in repair_session(path)
    r = SessionStore.open(path)
    assert not r.flags_set and r.status == "unclosed" and len(r.imu) == n


# ------------------------------------------------------------------ damaged files
def test_missing_garbage_foreign_and_truncated_files(tmp_path):
    with pytest.raises(SessionError, match="no such session file"):
        SessionStore.open(tmp_path / "nope.h5")
    junk = tmp_path / "junk.h5"
    junk.write_bytes(np.random.default_rng(0).integers(0, 256, 5000, dtype=np.uint8).tobytes())
    with pytest.raises(SessionError, match="not an HDF5 file"):
        SessionStore.open(junk)
    foreign = tmp_path / "foreign.h5"
    with h5py.File(foreign, "w") as f:
        f["x"] = np.arange(3)
    with pytest.raises(SessionError, match="not a labkit session"):
        SessionStore.open(foreign)

    path, *_ = finished_session(tmp_path / "s")
    data = path.read_bytes()
    for cut in (0, 5, 30, 47, 200, len(data) // 3, len(data) // 2, len(data) - 4096, len(data) - 1):
        bad = tmp_path / f"cut{cut}.h5"
        bad.write_bytes(data[:cut])
        with pytest.raises(SessionError) as e:
            SessionStore.open(bad)
        assert str(bad) in str(e.value)
        assert any(w in str(e.value) for w in ("truncated", "not an HDF5", "corrupt")), str(e.value)
    for start in (48, 400, 1500):                    # metadata overwritten, length intact
        bad = tmp_path / f"zero{start}.h5"
        bad.write_bytes(data[:start] + bytes(600) + data[start + 600:])
        with pytest.raises(SessionError, match="corrupt"):
            SessionStore.open(bad)
    assert SessionStore.open(path).status == "completed"   # the original is untouched and fine


# ------------------------------------------------------------------ calib_input
def test_calib_input_static_and_rate_segments(tmp_path):
    path, t, rate, acc = finished_session(tmp_path)
    r = SessionStore.open(path)
    ci = calib_input(r)
    assert isinstance(ci, CalibInput)
    # samples from the first segment's start to the last one's end: warm-up left out
    inside = (t >= 2.0) & (t <= ci.segments[-1].t_end_s)
    np.testing.assert_array_equal(ci.t_s, t[inside])
    np.testing.assert_array_equal(ci.rate_dps, rate[inside])
    np.testing.assert_array_equal(ci.accel_mps2, acc[inside])
    assert [s.label for s in ci.segments] == ["level", "spin"]
    level, spin = ci.segments
    assert (level.kind, level.t_start_s, level.t_end_s, level.yaw_rate_dps) == ("static", 2.0, 8.0, 0.0)
    # table (outer, middle, inner) = (6, 1, 2) deg -> IMU (roll, pitch, yaw) = (2, 1, 6) deg
    assert spin.kind == "rate" and spin.attitude_deg == (2.0, 1.0, 6.0) and spin.yaw_rate_dps == 6.0
    assert ((ci.site.latitude_deg, ci.site.longitude_deg, ci.site.height_m)
            == (-23.21132308, -45.85917610, 641.2032368))
    assert ci.nominal_rate_hz == 133.0 and ci.meta["site_source"] == "station"
    only = calib_input(r, ["warmup"])
    assert [(s.label, s.kind) for s in only.segments] == [("warmup", "static")]
    with pytest.raises(SessionError, match="no segment labelled"):
        calib_input(r, ["nope"])

    w = new_writer(tmp_path / "tilt", station_yaml="site: {latitude_deg: 10}\n")
    w.add_segment("roll", "rate", 0, 0.0, 1.0, rate_dps=(0.0, 0.0, 5.0))
    w.close("completed")
    tilted = SessionStore.open(w.path)      # the snapshot is a station file: defaults fill in
    assert tilted.site.latitude_deg == 10 and tilted.site_source == "station"
    w = new_writer(tmp_path / "junk", station_yaml="site: {latitude_deg: north}\n")
    w.close("completed")
    with pytest.raises(SessionError, match="latitude_deg"):
        SessionStore.open(w.path)
    w = new_writer(tmp_path / "roll")
    w.add_segment("roll", "rate", 0, 0.0, 1.0, rate_dps=(0.0, 0.0, 5.0))
    w.close("completed")
    with pytest.raises(SessionError, match="middle or inner"):
        calib_input(SessionStore.open(w.path))


def test_store_and_list_calibrations(tmp_path):
    path, *_ = finished_session(tmp_path)
    est = {"bias_accel_mps2": np.array([-0.013, 0.055, -0.011]), "x_t": np.arange(3000.0).reshape(1000, 3)}
    store_calibration(path, "fit15", est, {"states": 15, "kappa": 0.5, "segments": ["level"]})
    with pytest.raises(SessionError, match="exists"):
        store_calibration(path, "fit15", est, {})
    r = SessionStore.open(path)
    assert [c.name for c in r.results] == ["fit15"]
    assert r.results[0].attrs == {"states": 15, "kappa": 0.5, "segments": ["level"]}
    for k, v in est.items():
        np.testing.assert_array_equal(r.result("fit").arrays[k], v)
    assert r.status == "completed" and "fit15" in summarize(path)
    store_calibration(path, "again", {"y": np.ones(2)}, {"note": "a second result"})
    assert sorted(c.name for c in SessionStore.open(path).results) == ["again", "fit15"]

    w = new_writer(tmp_path / "live")
    with pytest.raises(SessionError, match="still being recorded"):
        store_calibration(w.path, "x", {}, {})
    w.close("completed")


def test_a_result_larger_than_an_attribute_is_stored_whole_or_not_at_all(tmp_path):
    """A full model of a 66-record design is some 100 KB of JSON, more than an HDF5 attribute
    holds: it goes into a dataset, under a temporary name renamed once whole. A write that
    fails leaves nothing; one killed half way (a .partial- group), one an older labkit left
    when HDF5 refused its attribute (a params_si dataset, no document, no end mark), one whose
    document is not JSON and one without its kind's key are left out by readers, each with a
    message naming the session and the group."""
    path, *_ = finished_session(tmp_path)
    doc = {"full_model": {"rule": "auto", "groups": ["accel_bias"], "batch": {}, "agreement": {},
                          "records": {"labels": [f"rec{i:03d}" for i in range(66)],
                                      "residual": np.arange(66 * 6 * 40.0).tolist()}}}
    assert len(json.dumps(doc)) > 2 * 64 * 1024          # twice what an attribute holds
    store_calibration(path, "fullmodel_big", {"params_si": np.arange(39.0)}, doc)
    r = SessionStore.open(path)
    assert r.results[0].attrs == doc and not r.result_problems
    with h5py.File(path) as f:
        assert isinstance(f["calibration/fullmodel_big/config_json"], h5py.Dataset)
    with pytest.raises(TypeError):                 # an array HDF5 cannot hold: nothing stays
        store_calibration(path, "broken", {"x": np.array([object()])}, doc)
    with h5py.File(path) as f:
        assert sorted(f["calibration"]) == ["fullmodel_big"]
    with h5py.File(path, "r+") as f:
        f.create_group("calibration/.partial-fullmodel_cut")        # a killed write's
        f.create_dataset("calibration/fullmodel_old/params_si", data=np.zeros(39))
        g = f.create_group("calibration/garbled")
        g.create_dataset("config_json", data=np.frombuffer(b'{"full_model": [1, 2', np.uint8))
        g.attrs["labkit_version"] = "0.1.0"
        g = f.create_group("calibration/spkf15_nokey")
        g.attrs["config_json"], g.attrs["labkit_version"] = '{"full_model": {}}', "0.1.0"
    r = SessionStore.open(path)
    assert [x.name for x in r.results] == ["fullmodel_big"]
    problems = r.result_problems
    assert len(problems) == 4, problems
    for name, why in ((".partial-fullmodel_cut", "a result whose writing never finished"),
                      ("fullmodel_old", "written only in part"),
                      ("garbled", "its document is not JSON"),
                      ("spkf15_nokey", "its document has no 'result' object")):
        assert any(p.startswith(f"{path}: calibration/{name}: {why}") and "ignored" in p
                   for p in problems), (name, problems)
    assert summarize(path).count("warning: ") == 4
    # the next store replaces a partial group of the same name and leaves the others be
    with h5py.File(path, "r+") as f:
        f.create_group("calibration/.partial-fullmodel_again")
    store_calibration(path, "fullmodel_again", {"params_si": np.arange(39.0)}, doc)
    assert sorted(x.name for x in SessionStore.open(path).results) == [
        "fullmodel_again", "fullmodel_big"]


WRITE_AND_WAIT = textwrap.dedent("""
    import resource, sys
    import numpy as np
    from labkit.session.rewrite import rewritten
    from labkit.session.store import SessionStore
    path, how = sys.argv[1], sys.argv[2]
    if how == "kill":                    # stopped for good half way through the write
        with rewritten(path, "a test group") as f:
            f.create_dataset("calibration/cut/params_si", data=np.zeros(39))
            print("writing", flush=True)
            sys.stdin.readline()
    else:                                # the file may not grow: a full disk's error
        size = int(sys.argv[3])
        resource.setrlimit(resource.RLIMIT_FSIZE, (size, size))
        try:
            SessionStore.add_result(path, "fullmodel_full_disk", {"params_si": np.zeros(39)},
                                    {"full_model": {"records": list(range(50000))}})
        except Exception as e:
            print(type(e).__name__, e, flush=True)
        import os; os._exit(0)           # as the command line does after such an error
""")


def test_a_result_hdf5_refuses_or_a_full_disk_leaves_the_session_as_it_was(tmp_path):
    """HDF5 refusing an attribute (what an older labkit met with a full model's document:
    'object header message is too large') and a disk that takes no more bytes (a file-size
    limit) fail with a message naming the session; the session keeps every byte it had and
    nothing half-written lies beside it."""
    from labkit.session.rewrite import whole_group
    from labkit.session.writer import fixed_str

    path, *_ = finished_session(tmp_path)
    before = path.read_bytes()
    with pytest.raises(SessionError, match=re.escape(f"{path}: cannot store result x: ") +
                       ".*object header message is too large"):
        with whole_group(path, "calibration", "fullmodel_x", "result x") as g:
            g.create_dataset("params_si", data=np.zeros(39))
            g.attrs["config_json"] = fixed_str("x" * 200_000)
    assert path.read_bytes() == before and sorted(os.listdir(tmp_path)) == [path.name]
    r = subprocess.run([sys.executable, "-c", WRITE_AND_WAIT, str(path), "full",
                        str(path.stat().st_size + 4096)], capture_output=True, text=True,
                       timeout=60)
    assert r.stdout.startswith(f"SessionError {path}: cannot store result 'fullmodel_full_disk'"
                               ": disk full (File too large)"), r.stdout + r.stderr
    assert "Traceback" not in r.stderr, r.stderr
    assert path.read_bytes() == before and sorted(os.listdir(tmp_path)) == [path.name]


def test_a_write_killed_half_way_leaves_the_session_as_it_was(tmp_path):
    """SIGKILL in the middle of adding to a closed session: the session is the one it was (its
    copy, under a hidden name without .h5, is all the write left), and the next write works."""
    path, *_ = finished_session(tmp_path)
    before = path.read_bytes()
    p = subprocess.Popen([sys.executable, "-c", WRITE_AND_WAIT, str(path), "kill"],
                         stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        assert p.stdout.readline().strip() == "writing"
    finally:
        p.kill()
        p.wait(timeout=30)
    assert path.read_bytes() == before
    left = sorted(set(os.listdir(tmp_path)) - {path.name})
    assert len(left) == 1 and left[0].startswith(f".{path.name}.partial-"), left
    assert not list(tmp_path.glob("*.h5"))[1:]            # a folder glob sees the session alone
    s = SessionStore.open(path)
    assert s.results == () and s.result_problems == ()
    store_calibration(path, "fit_after", {"x": np.arange(3)}, {"a": 1})
    assert [r.name for r in SessionStore.open(path).results] == ["fit_after"]


def test_repair_refuses_a_session_that_is_still_being_recorded(tmp_path):
    """A live writer's file has its consistency flags set too: clearing them under it would let
    a reader trust metadata the writer is about to change. Repair must leave it alone."""
    w = new_writer(tmp_path)
    w.append_imu(np.arange(10) / 133.0, np.arange(10), np.arange(10), np.zeros((10, 3)),
                 np.zeros((10, 3)), np.full(10, 30.0))
    w.flush()
    flags = read_superblock(w.path).flags
    assert flags != 0                      # the writer holds the file: the flags are its own
    with pytest.raises(SessionError, match="still being recorded"):
        repair_session(w.path)
    assert read_superblock(w.path).flags == flags
    w.close("completed")
    assert "nothing to repair" in repair_session(w.path)
    assert len(SessionStore.open(w.path).imu) == 10


def test_summary_reports_actual_against_nominal_rate(tmp_path):
    w = new_writer(tmp_path, rate_hz=20.0, metadata={"stream_mode": "polled", "nominal_rate_hz": 20.0})
    t = np.arange(401) / 19.9          # a polled unit running slightly slow
    w.append_imu(t, np.arange(401), np.arange(401), np.zeros((401, 3)), np.zeros((401, 3)),
                 np.zeros(401))
    for i in range(15):
        w.add_event(float(i), "warning" if i == 14 else "info", f"event number {i}")
    w.set_quality(401, 2, 36)
    w.close("aborted", "operator interrupt (Ctrl-C)")
    text = summarize(w.path)
    actual = 400 / t[-1]
    assert f"{actual:.3f} Hz actual vs 20 Hz nominal ({100 * (actual / 20 - 1):+.3f} %)" in text
    assert "times from the host receive time" in text
    assert "aborted: operator interrupt (Ctrl-C)" in text and "401 good packets, 2 bad, 36 bytes" in text
    assert "event number 14" in text and "event number 4" not in text   # the tail only
