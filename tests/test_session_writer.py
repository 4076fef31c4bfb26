"""SessionWriter: round trip from several threads, SWMR reading while a child process records,
never overwriting, end status, flat memory."""
from __future__ import annotations

import json
import subprocess
import sys
import textwrap
import threading
import tracemalloc
from datetime import datetime, timezone

import numpy as np
import pandas as pd
import pytest
from pandas.testing import assert_frame_equal

from labkit.core.errors import SessionError
from labkit.session.store import SessionStore
from labkit.session.writer import SessionWriter, session_filename

START = datetime(2026, 12, 14, 16, 5, 1, tzinfo=timezone.utc)
META = {"stream_mode": "continuous", "nominal_rate_hz": 133.0, "simulated": True, "operator": "tester"}


def new_writer(out, **kw):
    args = dict(start_utc=START, procedure_name="static_133hz", imu_serial=12345678, mounting_id="M1",
                metadata=META, procedure_text="name: static\n", station_yaml="site: {}\n")
    args.update(kw)
    return SessionWriter.create(out, **args)


def test_round_trip_from_threads(tmp_path):
    rng = np.random.default_rng(7)
    w = new_writer(tmp_path, flush_interval_s=0.02)
    # IMU stream in reads of random length (0..9 packets), as a serial reader delivers them
    sizes = rng.integers(0, 10, 600)
    n = int(sizes.sum())
    imu = {"t_host_s": np.arange(n) / 133.0 + rng.uniform(0, 1e-3, n),
           "rate": rng.normal(0, 1, (n, 3)), "acc": rng.normal(0, 9.8, (n, 3)),
           "temp": rng.uniform(20, 40, n), "counter_ext": np.arange(n) * 37}
    imu["counter"] = (imu["counter_ext"] % 65536).astype(np.uint16)
    raw = [rng.integers(0, 256, 18 * k + int(rng.integers(0, 3)), dtype=np.uint8).tobytes() for k in sizes]
    tel_t = np.arange(400) / 10.0
    tel_pos, tel_rate = rng.uniform(-180, 180, (400, 3)), rng.normal(0, 6, (400, 3))
    seg_rows = [(f"s{i}", ["static", "rate", "warmup"][i % 3], i, 2.0 * i, 2.0 * i + 1.5,
                 tuple(rng.uniform(-90, 90, 3)), tuple(rng.normal(0, 5, 3))) for i in range(40)]
    ev_rows = [(0.1 * i, ["info", "warning", "error", "debug"][i % 4], f"event {i} é {'x' * i}")
               for i in range(120)]

    def imu_thread():
        i = 0
        for k, chunk in zip(sizes, raw):
            sl = slice(i, i + k)
            w.append_raw(chunk, float(imu["t_host_s"][i - 1]) if i else 0.0)
            w.append_imu(imu["t_host_s"][sl], imu["counter"][sl], imu["counter_ext"][sl],
                         imu["rate"][sl], imu["acc"][sl], imu["temp"][sl])
            i += k

    def telemetry_thread():
        for j in range(0, 400, 3):
            w.append_telemetry(tel_t[j:j + 3], tel_pos[j:j + 3], tel_rate[j:j + 3])

    def engine_thread():
        for s, e in zip(seg_rows, ev_rows):
            w.add_segment(s[0], s[1], s[2], s[3], s[4], attitude_deg=s[5], rate_dps=s[6])
            w.add_event(*e)
        for e in ev_rows[len(seg_rows):]:
            w.add_event(*e)
            w.maybe_flush()

    threads = [threading.Thread(target=f) for f in (imu_thread, telemetry_thread, engine_thread)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    w.set_identity(12345678, "IMU400CD v2.1", "CONTRAVES,ACL3000,0,1.0")
    w.set_quality(n, 3, 11)
    model = {"tick_s": 1e-3, "offset_s": 0.25, "residual_rms_s": 2e-4, "n": n,
             "applied_to_t_s": True}
    w.set_clock_model(model)
    w.set_timing({"samples": n, "backward": 0, "duplicates": 1, "gaps": 2, "faults": 3,
                  "longest_interval_s": 0.03})
    w.close("completed", "all steps done", extra={"safe_stop": {"confirmed": True}})
    w.close("failed", "a second close changes nothing")

    r = SessionStore.open(w.path)
    assert r.status == "completed" and r.reason == "all steps done"
    assert r.end["safe_stop"] == {"confirmed": True}
    want = pd.DataFrame({"t_s": 0.25 + 1e-3 * imu["counter_ext"], "t_host_s": imu["t_host_s"],
                         "gyro_x_dps": imu["rate"][:, 0], "gyro_y_dps": imu["rate"][:, 1],
                         "gyro_z_dps": imu["rate"][:, 2], "accel_x_mps2": imu["acc"][:, 0],
                         "accel_y_mps2": imu["acc"][:, 1], "accel_z_mps2": imu["acc"][:, 2],
                         "temp_c": imu["temp"], "counter": imu["counter"]})
    assert_frame_equal(r.imu.frame(), want)       # sample times derived from the clock model
    assert r.imu.time_basis == "counter clock model"
    np.testing.assert_array_equal(r.imu.counter_ext, imu["counter_ext"])
    assert b"".join(SessionStore.iter_raw(w.path)) == b"".join(raw)
    nonempty = [c for c in raw if c]
    assert r.raw_reads == len(nonempty) and r.raw_nbytes == sum(len(c) for c in nonempty)
    np.testing.assert_array_equal(r.telemetry.t_s, tel_t)
    np.testing.assert_array_equal(r.telemetry.position_deg, tel_pos)
    np.testing.assert_array_equal(r.telemetry.rate_dps, tel_rate)
    assert [g.label for g in r.segments] == [s[0] for s in seg_rows]
    assert [g.kind for g in r.segments] == [s[1] for s in seg_rows]
    assert [g.step_index for g in r.segments] == [s[2] for s in seg_rows]
    np.testing.assert_array_equal([g.attitude_deg for g in r.segments], [s[5] for s in seg_rows])
    np.testing.assert_array_equal([g.rate_dps for g in r.segments], [s[6] for s in seg_rows])
    assert_frame_equal(r.events_frame(), pd.DataFrame(ev_rows, columns=["t_s", "level", "message"]))
    assert r.quality == {"good_packets": n, "bad_packets": 3, "skipped_bytes": 11}
    assert r.clock_model == model and r.timing["gaps"] == 2
    m = r.meta
    assert (m["imu_serial"], m["imu_firmware"], m["table_idn"]) == (
        12345678, "IMU400CD v2.1", "CONTRAVES,ACL3000,0,1.0")
    assert (m["mounting_id"], m["operator"], m["simulated"], m["stream_mode"]) == (
        "M1", "tester", True, "continuous")
    assert m["start_utc"] == "2026-12-14T16:05:01.000000Z" and m["end_utc"]
    assert r.procedure_text == "name: static\n" and r.station_yaml == "site: {}\n"


def test_without_a_clock_model_sample_times_are_the_receive_times(tmp_path):
    w = new_writer(tmp_path)
    t = np.arange(5) / 133.0
    w.append_imu(t, np.arange(5), np.arange(5), np.zeros((5, 3)), np.zeros((5, 3)), np.zeros(5))
    w.close("interrupted", "Ctrl-C")
    r = SessionStore.open(w.path)
    np.testing.assert_array_equal(r.imu.t_s, t)
    assert r.imu.time_basis == "host receive time" and r.status == "interrupted"


def test_a_flush_writes_the_raw_bytes_before_the_index_that_points_into_them(tmp_path, monkeypatch):
    """A flush hands several datasets to HDF5 one after the other, and a process killed between
    two of them leaves what was handed over. Every time the raw-read index (raw/chunk_offset,
    chunk_nbytes) grows, the bytes its rows point to must already be in raw/bytes."""
    import labkit.session.layout as L
    from labkit.session import writer as wmod

    seen = []
    real = wmod._Columns.write

    def watched(self):
        if self.table is L.RAW_CHUNKS and self.n_pending:
            f = self.ds["chunk_offset"].file
            offsets = np.concatenate([f["raw/chunk_offset"][()], *self.pending["chunk_offset"]])
            sizes = np.concatenate([f["raw/chunk_nbytes"][()], *self.pending["chunk_nbytes"]])
            seen.append((int((offsets + sizes).max()), f["raw/bytes"].shape[0]))
        real(self)

    monkeypatch.setattr(wmod._Columns, "write", watched)
    w = new_writer(tmp_path, background_flush=False)
    for k in range(5):
        w.append_raw(bytes(range(k, k + 40)), 0.1 * k)
        w.flush()
    w.close("completed")
    assert len(seen) == 5
    assert all(need <= have for need, have in seen), seen
    assert b"".join(SessionStore.iter_raw(w.path)) == b"".join(bytes(range(k, k + 40))
                                                             for k in range(5))


def test_file_name_and_never_overwrites(tmp_path):
    first = tmp_path / session_filename(START, "static_133hz", 12345678, "M1")
    assert first.name == "20261214T160501Z_static_133hz_SN12345678_M1.h5"
    first.write_bytes(b"someone else's file")
    w = new_writer(tmp_path)
    assert w.path.name == "20261214T160501Z_static_133hz_SN12345678_M1_2.h5"
    w.close("completed")
    assert first.read_bytes() == b"someone else's file"
    with pytest.raises(SessionError, match="exists; not overwriting"):
        new_writer(tmp_path, on_exists="error")
    assert new_writer(tmp_path, imu_serial=None, mounting_id="M 2/a").path.name == \
        "20261214T160501Z_static_133hz_SNunknown_M-2-a.h5"


def test_end_status_reason_traceback(tmp_path):
    w = new_writer(tmp_path)
    long_tb = "Traceback (most recent call last):\n" + "  frame\n" * 20000 + "LinkLost: port gone\n"
    w.close("failed", "LinkLost: port gone", long_tb)
    with pytest.raises(SessionError, match="closed"):
        w.append_telemetry([0.0], [[0, 0, 0]], [[0, 0, 0]])
    r = SessionStore.open(w.path)
    assert r.status == "failed" and r.reason == "LinkLost: port gone"
    assert r.traceback.endswith("LinkLost: port gone\n") and r.traceback.startswith("...")
    w2 = new_writer(tmp_path)
    w2.close("exploded", "bad status word")
    r = SessionStore.open(w2.path)
    assert r.status == "failed" and "exploded" in r.reason and "bad status word" in r.reason


def test_bad_arguments_raise_before_anything_is_written(tmp_path):
    with pytest.raises(ValueError, match="flush_interval_s"):
        new_writer(tmp_path, flush_interval_s=2.0)
    with pytest.raises(ValueError, match="stream_mode"):
        new_writer(tmp_path, metadata={"nominal_rate_hz": 20.0})
    assert list(tmp_path.iterdir()) == []
    w = new_writer(tmp_path)
    with pytest.raises(ValueError, match="kind"):
        w.add_segment("x", "spinning", 0, 0.0, 1.0)
    with pytest.raises(ValueError, match="rows"):
        w.append_telemetry([0.0, 1.0], [[0, 0, 0]], [[0, 0, 0], [0, 0, 0]])
    w.close("completed")


def test_memory_stays_flat_as_the_record_grows(tmp_path):
    w = new_writer(tmp_path, background_flush=False)
    block = 665                                             # five seconds of samples per append
    rate, acc = np.ones((block, 3)), np.ones((block, 3))
    temp, ctr = np.ones(block), np.zeros(block, np.uint16)

    def record(seconds, t0):
        for k in range(seconds):
            t = t0 + 5 * k + np.arange(block) / 133
            w.append_imu(t, ctr, ctr.astype(np.int64), rate, acc, temp)
            w.append_raw(bytes(18 * block), float(t[-1]))
            w.flush()

    record(4, 0)
    tracemalloc.start()
    base = tracemalloc.take_snapshot()
    record(120, 20)                                       # 600 s more: ~6.6 MB written
    grown = sum(s.size_diff for s in tracemalloc.take_snapshot().compare_to(base, "filename"))
    tracemalloc.stop()
    w.close("completed")
    written = 120 * block * (8 * 9 + 2 + 8 + 18)
    assert grown < written / 20, f"memory grew {grown} B while writing {written} B"
    assert len(SessionStore.open(w.path).imu) == 124 * block


CHILD = textwrap.dedent("""
    import json, sys
    from datetime import datetime, timezone
    import numpy as np
    from labkit.session.writer import SessionWriter
    w = SessionWriter.create(sys.argv[1], start_utc=datetime.now(timezone.utc), procedure_name="p",
        imu_serial=1, mounting_id="M1", metadata={"stream_mode": "polled", "nominal_rate_hz": 20.0},
        procedure_text="", station_yaml="", flush_interval_s=0.1,
        on_flush=lambda s: print(json.dumps(s), flush=True))
    print(json.dumps({"path": str(w.path)}), flush=True)
    for batch in range(int(sys.argv[2])):
        sys.stdin.readline()                 # the parent says: next batch
        t = batch * 10 + np.arange(10.0)
        w.append_imu(t, np.arange(10), np.arange(10), np.zeros((10, 3)), np.zeros((10, 3)),
                     np.zeros(10))
        w.add_event(float(t[-1]), "info", f"batch {batch}")
        # no flush call: the writer's own cadence must bring the rows to disk
    sys.stdin.readline()
    w.close("completed", "done")
    print(json.dumps({"closed": True}), flush=True)
""")


def test_reader_sees_a_live_session_grow(tmp_path):
    script = tmp_path / "child.py"
    script.write_text(CHILD)
    batches = 4
    p = subprocess.Popen([sys.executable, str(script), str(tmp_path / "out"), str(batches)],
                         stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        msg = {}
        while "path" not in msg:
            msg = json.loads(p.stdout.readline())
        r = SessionStore.open(msg["path"])
        assert r.flags_set and r.status == "running" and len(r.imu) == 0
        seen = []
        for batch in range(batches):
            p.stdin.write("\n")
            p.stdin.flush()
            while msg.get("imu", 0) < 10 * (batch + 1):   # wait for the flush that carries it
                msg = json.loads(p.stdout.readline())
            r = SessionStore.open(msg["path"] if "path" in msg else r.path)
            seen.append(len(r.imu))
            np.testing.assert_array_equal(r.imu.t_s, np.arange(len(r.imu), dtype=float))
            assert r.status == "running"
            assert r.events[-1].message == f"batch {batch}"
        assert seen == [10, 20, 30, 40]
        p.stdin.write("\n")
        p.stdin.flush()
        while not msg.get("closed"):
            msg = json.loads(p.stdout.readline())
        r = SessionStore.open(r.path)
        assert r.status == "completed" and r.reason == "done"
    finally:
        p.kill()
        p.wait()
