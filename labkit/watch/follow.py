"""Follow one session file as its run writes it: read-only, new rows only, in fixed memory.

Every look opens the file afresh, reads what was flushed since the last look and closes it
again. It is opened read-only, in SWMR mode while a writer has (or had) it, and without a file
lock: a reader's lock, however brief, would make the run's own reopening of the file after its
close (the calibration result, the compensated samples) fail. Nothing here can write: there is
no handle open for writing anywhere in this package.

A look reads at most `budget_rows` IMU samples, in blocks of `block_rows`: on a long record
that is already written (a finished day-long run) the first looks catch up a block at a time,
and memory stays at one block plus the plots' bins however long the record.
"""
from __future__ import annotations

import json
import math
import pathlib
import threading

import h5py
import numpy as np

from labkit.core.axes import AXES
from labkit.core.errors import ConfigError, SessionError
from labkit.session import layout as L
from labkit.session.peek import attr_of, sidecars_of, text_of, writer_state
from labkit.session.superblock import read_superblock
from labkit.watch.bins import MinMaxBins
from labkit.watch.gps_view import GpsView
from labkit.watch.plan_view import plan_of, progress, safe_stop_view

SWMR_WRITE_FLAG = 0x04            # superblock: open for SWMR write (all objects exist by then)
IMU_COLUMNS = ("gyro_x_dps", "gyro_y_dps", "gyro_z_dps", "accel_x_mps2", "accel_y_mps2",
               "accel_z_mps2", "temp_c")
TABLE_COLUMNS = tuple(f"{a}_deg" for a in AXES) + tuple(f"{a}_dps" for a in AXES)
EVENTS_KEPT = 5000                # the newest events held; older ones are counted
BLOCK_ROWS = 1 << 18              # 262144 samples, about 17 MB of IMU columns
BUDGET_ROWS = 1 << 21             # per look: 2 M samples (4.4 h at 133 Hz)
WINDOW_READ_MAX_ROWS = 1 << 21    # a zoom reads the file below this; wider ones use the bins


class NotReady(Exception):
    """The file is there but not readable yet (its writer is still creating it)."""


def open_readonly(path: pathlib.Path) -> h5py.File:
    """The session file, read-only, SWMR when a writer has or had it, never locked."""
    sb = read_superblock(path)
    if sb.flags and not sb.flags & SWMR_WRITE_FLAG:
        raise NotReady(f"{path}: its writer is still creating it")
    if path.stat().st_size < sb.eof:
        raise NotReady(f"{path}: its writer is extending it")
    try:
        try:
            return h5py.File(path, "r", swmr=bool(sb.flags), locking=False)
        except OSError as e:
            if "locking flag values don't match" not in str(e):
                raise
            # This process itself has the file open (a writer in the same interpreter): HDF5
            # shares that open, lock setting and all; no other process is involved.
            return h5py.File(path, "r", swmr=bool(sb.flags))
    except OSError as e:
        raise SessionError(f"{path}: cannot read it as HDF5: {e}") from e


def check_session(path) -> pathlib.Path:
    """A clear SessionError unless `path` is a labkit session this package can follow."""
    p = pathlib.Path(path)
    if not p.exists():
        raise SessionError(f"{p}: no such session file")
    try:
        f = open_readonly(p)
    except NotReady:
        return p
    with f:
        if attr_of(f.attrs.get("format", "")) != L.FORMAT_NAME:
            raise SessionError(f"{p}: not a labkit session (HDF5 without "
                               f"format='{L.FORMAT_NAME}')")
        major = str(attr_of(f.attrs.get("format_version", ""))).split(".")[0]
        if major not in L.READABLE_MAJORS:
            raise SessionError(f"{p}: session format {major}.x; this labkit reads "
                               f"{', '.join(L.READABLE_MAJORS)}.x")
    return p


def _json(f: h5py.File, name: str) -> dict:
    if name not in f:
        return {}
    try:
        return json.loads(text_of(f[name][()]) or "{}")
    except ValueError:
        return {}


def _rows(f: h5py.File, table: L.Table) -> int:
    """Rows every column of a table has (a live writer extends them one after the other)."""
    return min((f[f"{table.group}/{c.name}"].shape[0] for c in table.columns
                if f"{table.group}/{c.name}" in f), default=0)


class Follower:
    """What the page shows of one session, kept up to date by `look()`."""

    def __init__(self, path, *, capacity: int = 1500, block_rows: int = BLOCK_ROWS,
                 budget_rows: int = BUDGET_ROWS):
        self.path = pathlib.Path(path)
        self.capacity, self.block_rows, self.budget_rows = capacity, block_rows, budget_rows
        self.lock = threading.RLock()
        self.version = 0                       # bumped by every look that found something new
        self.info: dict | None = None          # what never changes: identity, plan, limits
        self.plan = None
        self.imu = MinMaxBins(len(IMU_COLUMNS), capacity)
        self.imu_basis: str | None = None
        self.imu_total = 0                     # rows the file holds (read or not yet)
        self.table = MinMaxBins(len(TABLE_COLUMNS), capacity)
        self.gps: GpsView | None = None
        self.events: list[dict] = []
        self.events_read = 0
        self.segments: list[dict] = []
        self._segment_counts: dict[int, int] = {}
        self.state: dict = {}                  # the small part of what the page shows
        self.latest_imu: dict | None = None
        self.latest_table: dict | None = None
        self.error: str | None = None
        self.looks = 0
        self.finished = False                  # closed and every row read: nothing will change

    # -- one look -------------------------------------------------------------------------
    def look(self) -> bool:
        """Read what was flushed since the last look. True if anything changed."""
        if self.finished:
            return False
        try:
            f = open_readonly(self.path)
        except NotReady as e:
            return self._set_error(str(e))
        except (OSError, SessionError) as e:
            return self._set_error(str(e))
        try:
            with self.lock:
                before = self._fingerprint()
                if self.info is None:
                    self._read_info(f)
                self._read_state(f)
                self._read_segments(f)
                self._read_events(f)
                self._read_table(f)
                self._read_imu(f)
                if self.gps is not None:
                    self.gps.read(f, self.block_rows)
                self._summarize()
                self.error = None
                self.looks += 1
                changed = self._fingerprint() != before
                if changed:
                    self.version += 1
                if self.state["status"]["ended"] and not self.behind:
                    self.finished = True
                return changed
        except (OSError, KeyError, RuntimeError, ValueError) as e:
            # A file being changed under us (the run's calibration after its close) or a
            # damaged one: say so on the page and try again at the next look.
            return self._set_error(f"{self.path}: reading it failed: {e}")
        finally:
            f.close()

    @property
    def behind(self) -> bool:
        gps_behind = self.gps is not None and self.gps.behind
        return self.imu.rows < self.imu_total or gps_behind

    def _set_error(self, text: str) -> bool:
        with self.lock:
            changed = text != self.error
            self.error = text
            if changed:
                self.version += 1
            return changed

    def _fingerprint(self) -> tuple:
        st = self.state.get("status", {})
        return (self.imu.rows, self.imu.gen, self.table.rows, self.events_read,
                json.dumps(self.segments, default=str), st.get("word"), st.get("flushes"),
                self.gps.rows if self.gps is not None else 0, self.imu_total)

    # -- what never changes ---------------------------------------------------------------
    def _read_info(self, f: h5py.File) -> None:
        a = f.attrs
        meta = {k: attr_of(a[k]) for k in L.ROOT_ATTRS if k in a and k != "metadata_json"}
        try:
            metadata = json.loads(attr_of(a.get("metadata_json", "{}")))
        except ValueError:
            metadata = {}
        station_yaml = text_of(f[L.STATION_YAML][()]) if L.STATION_YAML in f else ""
        procedure_text = text_of(f[L.PROCEDURE_TEXT][()]) if L.PROCEDURE_TEXT in f else ""
        station = None
        if station_yaml.strip():
            from labkit.core.station import load_station_text
            try:
                station = load_station_text(station_yaml, f"{self.path.name}:{L.STATION_YAML}")
            except ConfigError:
                station = None
        field = metadata.get("table") == "none"
        self.plan, plan_note = plan_of(procedure_text, station, metadata, self.path.name)
        limits = None
        if station is not None and not field:
            limits = {ax: {"position_min_deg": station.axis(ax).position_min_deg,
                           "position_max_deg": station.axis(ax).position_max_deg,
                           "max_rate_dps": station.axis(ax).max_rate_dps} for ax in AXES}
        rate = meta.get("nominal_rate_hz")
        serial = meta.get("imu_serial")
        self.info = {
            "file": self.path.name, "path": str(self.path.resolve()),
            "run_id": meta.get("run_id"), "procedure": meta.get("procedure_name"),
            "imu_serial": None if serial == L.NO_SERIAL else serial,
            "mounting": meta.get("mounting_id"), "operator": meta.get("operator"),
            "simulated": bool(meta.get("simulated")), "start_utc": meta.get("start_utc"),
            "stream_mode": meta.get("stream_mode"),
            "nominal_rate_hz": None if rate is None or not math.isfinite(rate) else rate,
            "flush_interval_s": float(meta.get("flush_interval_s", 0.5)),
            "host": meta.get("host"), "pid": meta.get("pid"),
            "field": field, "table": not field, "gps": L.GPS_GROUP in f,
            "sim_clock": metadata.get("sim_clock"),
            "limits": limits,
            "plan": None if self.plan is None else self.plan.to_dict(),
            "plan_note": plan_note,
            "columns": {"imu": list(IMU_COLUMNS), "table": list(TABLE_COLUMNS)},
        }
        if self.info["gps"]:
            self.gps = GpsView(metadata.get("gps_period_s"), self.capacity)

    # -- status, quality, end -------------------------------------------------------------
    def _read_state(self, f: h5py.File) -> None:
        a = f.attrs
        word = text_of(f[L.STATUS][()])
        t_hb, n_hb = (float(x) for x in f[L.HEARTBEAT][()])
        flags = read_superblock(self.path).flags
        status, why = writer_state(word, t_hb, int(n_hb), str(attr_of(a["host"])),
                                   int(attr_of(a["pid"])), flags != 0,
                                   self.info["flush_interval_s"])
        end = _json(f, L.END)
        q = f[L.QUALITY][()] if L.QUALITY in f else np.zeros(3, int)
        self.state["status"] = {
            "word": status, "ended": status != L.RUNNING,
            "closed": status in L.END_STATUSES,
            "reason": why or end.get("reason", ""), "end_utc": end.get("end_utc"),
            "heartbeat_utc_s": t_hb if n_hb else None, "flushes": int(n_hb),
            "writer_flags": flags}
        self.state["end"] = end
        self.state["quality"] = {
            **{k: int(v) for k, v in zip(L.QUALITY_FIELDS, q)},
            "timing": _json(f, L.TIMING), "run_summary": end.get("data_quality")}
        self.state["clock_model"] = _json(f, L.CLOCK_MODEL)
        self.state["sidecars"] = sidecars_of(self.path)

    def _read_segments(self, f: h5py.File) -> None:
        n = _rows(f, L.SEGMENTS)
        g = f[L.SEGMENTS.group]
        out = []
        if n:
            cols = {c.name: g[c.name][:n] for c in L.SEGMENTS.columns}
            for i in range(n):
                t1 = float(cols["t_end_s"][i])
                out.append({"label": text_of(cols["label"][i]), "kind": text_of(cols["kind"][i]),
                            "step_index": int(cols["step_index"][i]),
                            "t_start_s": float(cols["t_start_s"][i]),
                            "t_end_s": t1 if math.isfinite(t1) else None,
                            "attitude_deg": [float(x) for x in cols["attitude_deg"][i]],
                            "rate_dps": [float(x) for x in cols["rate_dps"][i]]})
        self.segments = out

    def _read_events(self, f: h5py.File) -> None:
        n = _rows(f, L.EVENTS)
        if n <= self.events_read:
            return
        g = f[L.EVENTS.group]
        a = self.events_read
        t, lv, msg = g["t_s"][a:n], g["level"][a:n], g["message"][a:n]
        for i in range(n - a):
            self.events.append({"i": a + i, "t_s": float(t[i]), "level": text_of(lv[i]),
                                "message": text_of(msg[i])})
        del self.events[:-EVENTS_KEPT]
        self.events_read = n

    # -- records --------------------------------------------------------------------------
    def _read_table(self, f: h5py.File) -> None:
        n = _rows(f, L.TELEMETRY)
        g = f[L.TELEMETRY.group]
        for a in range(self.table.rows, n, self.block_rows):
            b = min(a + self.block_rows, n)
            t, pos, rate = g["t_s"][a:b], g["position_deg"][a:b], g["rate_dps"][a:b]
            self.table.add(t, np.column_stack([pos, rate]))
            self.latest_table = {"t_s": float(t[-1]), "position_deg": pos[-1].tolist(),
                                 "rate_dps": rate[-1].tolist()}

    def _imu_basis(self, f: h5py.File) -> str:
        if "imu/counter_ext" not in f:
            return "stored"                     # format 1: the file holds t_s
        if self.state["clock_model"].get("applied_to_t_s"):
            return "model"
        return "host"

    def imu_times(self, f: h5py.File, a: int, b: int, basis: str | None = None) -> np.ndarray:
        """Sample times of rows [a, b) as the session's reader gives them: the counter through
        the clock model once the run has fitted it, the host's receive times before."""
        basis = basis or self.imu_basis
        if basis == "stored":
            return f["imu/t_s"][a:b]
        if basis == "model":
            cm = self.state["clock_model"]
            return cm["offset_s"] + cm["tick_s"] * f["imu/counter_ext"][a:b].astype(float)
        return f["imu/t_host_s"][a:b]

    def _imu_columns(self, f: h5py.File, a: int, b: int) -> np.ndarray:
        return np.column_stack([f["imu/rate_dps"][a:b], f["imu/accel_mps2"][a:b],
                                f["imu/temp_c"][a:b]])

    def _read_imu(self, f: h5py.File) -> None:
        names = ["imu/t_s"] if "imu/counter_ext" not in f else ["imu/t_host_s", "imu/counter_ext"]
        names += ["imu/rate_dps", "imu/accel_mps2", "imu/temp_c"]
        self.imu_total = min(f[n].shape[0] for n in names)
        basis = self._imu_basis(f)
        if basis != self.imu_basis:
            # The run fitted the unit's clock at its end: every sample time moves by a little.
            # The plots start again from the first sample on the new basis.
            gen = self.imu.gen + 1 if self.imu_basis is not None else 0
            self.imu = MinMaxBins(len(IMU_COLUMNS), self.capacity)
            self.imu.gen = gen
            self.imu_basis = basis
            self.latest_imu = None
            self._segment_counts.clear()
        end = min(self.imu_total, self.imu.rows + self.budget_rows)
        for a in range(self.imu.rows, end, self.block_rows):
            b = min(a + self.block_rows, end)
            t = self.imu_times(f, a, b)
            v = self._imu_columns(f, a, b)
            self.imu.add(t, v)
        if self.imu_total and (self.latest_imu is None or self.latest_imu["row"] != self.imu_total - 1):
            k = self.imu_total - 1
            self.latest_imu = {"row": k, "t_s": float(self.imu_times(f, k, k + 1)[0]),
                               "values": self._imu_columns(f, k, k + 1)[0].tolist()}
        self._count_segments(f)

    def _count_segments(self, f: h5py.File) -> None:
        """Samples recorded in each record (every segment but warm-ups), against the number
        its length and the nominal rate expect."""
        rate = self.info["nominal_rate_hz"]
        last_t = self.imu.last_time()
        for i, s in enumerate(self.segments):
            if s["kind"] == "warmup" or rate is None or last_t is None:
                continue
            t1 = s["t_end_s"] if s["t_end_s"] is not None else last_t
            if i in self._segment_counts:
                got = self._segment_counts[i]
            else:
                got = self._row_at(f, t1, right=True) - self._row_at(f, s["t_start_s"])
                if s["t_end_s"] is not None and last_t >= s["t_end_s"] and \
                        self.imu.rows == self.imu_total:
                    self._segment_counts[i] = got
            expected = max(0.0, t1 - s["t_start_s"]) * rate
            s["recorded"] = int(got)
            s["expected"] = int(round(expected))
            s["lost"] = max(0, int(round(expected)) - int(got))

    def _row_at(self, f: h5py.File, t: float, right: bool = False) -> int:
        """The first IMU row at or after t (after, with right=True), among the rows read."""
        i = self.imu.bin_of(t, right)
        a = min(i * self.imu.width, self.imu.rows)
        b = min(a + self.imu.width, self.imu.rows)
        if b <= a:
            return a
        times = self.imu_times(f, a, b)
        return a + int(np.searchsorted(times, t, side="right" if right else "left"))

    # -- the page's small state -----------------------------------------------------------
    def _summarize(self) -> None:
        now = max([x for x in (self.imu.last_time(), self.table.last_time(),
                               self.events[-1]["t_s"] if self.events else None,
                               self.gps.last_time() if self.gps is not None else None)
                   if x is not None], default=0.0)
        ended = self.state["status"]["ended"]
        self.state["now_s"] = now
        self.state["samples"] = self.imu_total
        self.state["samples_read"] = self.imu.rows
        self.state["telemetry_rows"] = self.table.rows
        self.state["imu_basis"] = self.imu_basis
        self.state["latest_imu"] = self.latest_imu
        self.state["latest_table"] = self.latest_table
        self.state["segments"] = self.segments
        self.state["progress"] = progress(self.plan, self.events, self.segments, now, ended)
        self.state["safe_stop"] = safe_stop_view(self.events, self.state["end"],
                                                 self.state["sidecars"], self.info["table"],
                                                 ended)
        self.state["gps"] = self.gps.summary() if self.gps is not None else None
        self.state["events_total"] = self.events_read
        self.state["catching_up"] = self.behind

    # -- a zoomed plot --------------------------------------------------------------------
    def window(self, series: str, t0: float, t1: float, points: int = 4000) -> dict:
        """Samples of `series` ('imu' or 'table') between t0 and t1: every sample when there
        are at most `points`; else the min/max bins of the file's rows (or of the overview,
        beyond WINDOW_READ_MAX_ROWS)."""
        with self.lock:
            bins = {"imu": self.imu, "table": self.table}[series]
            a, b = bins.rows_between(t0, t1)
            i0, i1 = bins.bins_between(t0, t1)
            basis = self.imu_basis
            if b - a > WINDOW_READ_MAX_ROWS or (b - a > points and 2 * (i1 - i0) >= points):
                t2, v2 = bins.points(i0)
                m = 2 * (i1 - i0)
                return {"series": series, "full_rate": bins.width == 1, "t": t2[:m].T,
                        "v": v2[:m].T}
        f = open_readonly(self.path)
        try:
            if b - a <= points:
                t, v = self._series_rows(f, series, a, b, basis)
                keep = (t >= t0) & (t <= t1)
                t, v = t[keep], v[keep]
                return {"series": series, "full_rate": True,
                        "t": np.repeat(t[None, :], v.shape[1], axis=0), "v": v.T}
            tmp = MinMaxBins(bins.ncols, max(4, points // 2))
            for s in range(a, b, self.block_rows):
                e = min(s + self.block_rows, b)
                tmp.add(*self._series_rows(f, series, s, e, basis))
            t2, v2 = tmp.points()
            return {"series": series, "full_rate": False, "t": t2.T, "v": v2.T}
        finally:
            f.close()

    def _series_rows(self, f, series: str, a: int, b: int, basis):
        if series == "imu":
            return self.imu_times(f, a, b, basis), self._imu_columns(f, a, b)
        g = f[L.TELEMETRY.group]
        return g["t_s"][a:b], np.column_stack([g["position_deg"][a:b], g["rate_dps"][a:b]])
