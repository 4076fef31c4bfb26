"""Sessions, read once: `SessionStore.open(path) -> Session`, a typed view of everything a run
recorded, read in one open and closed again; and `SessionStore.add_result`, the one way a
calibration result is written into a session after its run (whole or not at all:
labkit.session.rewrite). Results that are not whole are left out, each with a message.

A file whose HDF5 consistency flags are set (a run recording it now, or a writer that was killed)
is opened read-only in SWMR mode, the only open HDF5 allows then; labkit.session.repair clears the
flags of a dead writer's file. Sample times: format 2 derives them on reading from the unit's
extended counter and the clock model fitted at the end of the run (receive times if there is no
usable model); format 1 stored them.
"""
from __future__ import annotations

import json
import pathlib
import time
from dataclasses import dataclass, field
from datetime import datetime, timezone

import h5py
import numpy as np
import pandas as pd
import yaml

import labkit
from labkit.core.axes import AXES
from labkit.core.errors import ConfigError, SessionError
from labkit.core.jsonconv import to_jsonable
from labkit.core.simulated import session_origin
from labkit.core.site import LABSIM, Site
from labkit.session import layout as L
from labkit.session.layout import SIDECAR_DIR, sidecar_path  # noqa: F401
from labkit.session.peek import _attr, _pid_alive, _sidecars, _text  # noqa: F401
from labkit.session.peek import is_session_file, writer_state  # noqa: F401
from labkit.session.rewrite import PARTIAL_PREFIX, whole_groups
from labkit.session.superblock import read_superblock
from labkit.session.writer import fixed_str

_XYZ = ("x", "y", "z")


@dataclass(frozen=True)
class ImuRecord:
    t_s: np.ndarray               # sample times, run clock (see time_basis)
    t_host_s: np.ndarray          # host receive times (NaN for an imported capture)
    counter: np.ndarray           # the unit's 16-bit counter
    counter_ext: np.ndarray | None
    rate_dps: np.ndarray          # (N, 3) gyro x, y, z
    accel_mps2: np.ndarray        # (N, 3)
    temp_c: np.ndarray
    time_basis: str
    time_flag: np.ndarray | None = None   # per sample, layout.TIME_FLAGS (None: format 1)

    def __len__(self) -> int:
        return len(self.t_s)

    def frame(self) -> pd.DataFrame:
        df = pd.DataFrame({"t_s": self.t_s, "t_host_s": self.t_host_s})
        for i, ax in enumerate(_XYZ):
            df[f"gyro_{ax}_dps"] = self.rate_dps[:, i]
        for i, ax in enumerate(_XYZ):
            df[f"accel_{ax}_mps2"] = self.accel_mps2[:, i]
        df["temp_c"], df["counter"] = self.temp_c, self.counter
        return df


@dataclass(frozen=True)
class ImuBlock:
    """Rows [start, start + len) of a session's IMU samples; columns not asked for are None."""

    start: int
    t_s: np.ndarray
    rate_dps: np.ndarray | None = None
    accel_mps2: np.ndarray | None = None
    temp_c: np.ndarray | None = None
    t_host_s: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.t_s)


IMU_BLOCK_SAMPLES = 1 << 19       # 64 s of 133 Hz per MB of float64 column; ~30 MB per block


@dataclass(frozen=True)
class LazyImu:
    """A session's IMU samples left in the file, for records too long to hold (a day at 133 Hz
    is 11.5 M samples, some 900 MB as arrays): `blocks()` streams them, `column()` reads one
    column (or one axis of it). The row count is fixed when the session is opened. Reading an
    attribute of ImuRecord (t_s, rate_dps, ...) reads that whole column each time."""

    path: pathlib.Path
    n: int
    time_basis: str
    major: str
    clock_model: dict

    def __len__(self) -> int:
        return self.n

    def _t_s(self, f, a: int, b: int) -> np.ndarray:
        if self.major == "1":
            return f["imu/t_s"][a:b]
        if self.time_basis == "counter clock model":
            c = f["imu/counter_ext"][a:b].astype(float)
            return self.clock_model["offset_s"] + self.clock_model["tick_s"] * c
        return f["imu/t_host_s"][a:b]

    def blocks(self, block_samples: int = IMU_BLOCK_SAMPLES,
               columns=("rate_dps", "accel_mps2"), start: int = 0, stop: int | None = None):
        """ImuBlocks of at most block_samples rows, in order, with t_s and the named columns."""
        stop = self.n if stop is None else min(stop, self.n)
        r = _Reader(self.path, None)
        try:
            f = r.f
            for a in range(start, stop, block_samples):
                b = min(a + block_samples, stop)
                cols = {c: r.get(lambda c=c, a=a, b=b: f[f"imu/{c}"][a:b], what=f"imu/{c}")
                        for c in columns}
                yield ImuBlock(a, r.get(lambda a=a, b=b: self._t_s(f, a, b), what="imu sample times"),
                               **cols)
        finally:
            r.close()

    def column(self, name: str, axis: int | None = None, start: int = 0,
               stop: int | None = None) -> np.ndarray:
        """One column ('t_s' included), or one axis of a (N, 3) column, rows [start, stop)."""
        stop = self.n if stop is None else min(stop, self.n)
        r = _Reader(self.path, None)
        try:
            if name == "t_s":
                return r.get(lambda: self._t_s(r.f, start, stop), what="imu sample times")
            ds = r.f[f"imu/{name}"]
            sel = (slice(start, stop),) if axis is None else (slice(start, stop), axis)
            return r.get(lambda: ds[sel], what=f"imu/{name}")
        finally:
            r.close()

    t_s = property(lambda self: self.column("t_s"))
    t_host_s = property(lambda self: self.column("t_host_s"))
    counter = property(lambda self: self.column("counter"))
    counter_ext = property(lambda self: None if self.major == "1" else self.column("counter_ext"))
    rate_dps = property(lambda self: self.column("rate_dps"))
    accel_mps2 = property(lambda self: self.column("accel_mps2"))
    temp_c = property(lambda self: self.column("temp_c"))


@dataclass(frozen=True)
class Telemetry:
    t_s: np.ndarray
    position_deg: np.ndarray      # (N, 3) outer, middle, inner
    rate_dps: np.ndarray

    def __len__(self) -> int:
        return len(self.t_s)

    def frame(self) -> pd.DataFrame:
        return _axes_frame({"t_s": self.t_s}, self.position_deg, self.rate_dps)


@dataclass(frozen=True)
class SegmentRecord:
    label: str
    kind: str
    step_index: int
    t_start_s: float
    t_end_s: float                # NaN: left open by a crash
    attitude_deg: tuple           # outer, middle, inner at t_start_s (read back)
    rate_dps: tuple               # outer, middle, inner commanded rates


@dataclass(frozen=True)
class Event:
    t_s: float
    level: str
    message: str


@dataclass(frozen=True)
class StoredResult:
    name: str
    created_utc: str
    attrs: dict
    arrays: dict


@dataclass(frozen=True)
class Session:
    path: pathlib.Path
    meta: dict
    status: str
    reason: str
    traceback: str | None
    end: dict
    identity: dict
    procedure_text: str
    station_yaml: str
    station: object               # labkit.core.station.Station, or None (imported / unreadable)
    site: Site
    site_source: str
    imu: ImuRecord                # LazyImu when opened with lazy_imu=True
    telemetry: Telemetry
    segments: tuple
    events: tuple
    quality: dict
    timing: dict
    clock_model: dict
    results: tuple
    raw_nbytes: int
    raw_reads: int
    sidecars: dict = field(default_factory=dict)   # kind -> JSON doc (guardian, end)
    result_problems: tuple = ()   # stored results left out, each with why
    flags_set: bool = False
    open_note: str = ""

    @property
    def imu_serial(self) -> int | None:
        return self.meta.get("imu_serial")

    @property
    def nominal_rate_hz(self) -> float:
        return float(self.meta["nominal_rate_hz"])

    @property
    def stream_mode(self) -> str:
        return self.meta.get("stream_mode") or self.meta["metadata"].get("imu_mode", "none")

    @property
    def sim_truth(self) -> dict | None:
        return self.meta["metadata"].get("sim_truth")

    @property
    def native_rate_hz(self) -> float:
        if self.station is not None:
            return float(self.station.imu.native_rate_hz)
        return 133.0                  # an imported capture: the unit's documented rate

    def segments_frame(self) -> pd.DataFrame:
        s = self.segments
        head = {"label": [x.label for x in s], "kind": [x.kind for x in s],
                "step_index": [x.step_index for x in s],
                "t_start_s": [x.t_start_s for x in s], "t_end_s": [x.t_end_s for x in s]}
        return _axes_frame(head, np.array([x.attitude_deg for x in s]).reshape(-1, 3),
                           np.array([x.rate_dps for x in s]).reshape(-1, 3))

    def events_frame(self) -> pd.DataFrame:
        return pd.DataFrame({"t_s": [e.t_s for e in self.events],
                             "level": [e.level for e in self.events],
                             "message": [e.message for e in self.events]})

    def record_times(self) -> list[dict]:
        """Per record (segment): how its sample times were obtained and how well they are
        known (docs/session-format.md, "Sample times")."""
        imu, cm = self.imu, self.clock_model or {}
        t = np.asarray(imu.t_s)
        flag = getattr(imu, "time_flag", None)
        counter = imu.time_basis == "counter clock model"
        if "imported" in self.meta["metadata"]:
            how, unc = "nominal rate (a capture has no receive times)", None
        elif counter and cm.get("method") == "poll send time":
            how = ("the unit's counter through the clock model fitted through each poll's send "
                   "instant plus the unit's response delay (uncertainty: 1 sigma)")
            unc = cm.get("uncertainty_s")
        elif counter:
            how = ("the unit's counter through the clock model fitted under the receive times "
                   "(late by the read latency's floor, which no receive time shows)")
            unc = cm.get("uncertainty_s")
        else:
            how = (("host times, each poll's send instant plus the unit's response delay"
                    if cm.get("method") == "poll send time" else
                    "host receive times, back-dated at the nominal interval within a read")
                   + (f" (clock model refused: {cm['refused']})" if cm.get("refused") else ""))
            unc = cm.get("latency_p95_s")
        out = []
        for g in self.segments:
            t1 = g.t_end_s if np.isfinite(g.t_end_s) else np.inf
            sel = (t >= g.t_start_s) & (t <= t1)
            f = np.asarray(flag)[sel] if flag is not None and len(flag) == len(t) else None
            out.append({"label": g.label, "kind": g.kind, "basis": imu.time_basis, "how": how,
                        "uncertainty_s": unc, "samples": int(sel.sum()),
                        "ambiguous_samples": int(np.count_nonzero(f == 1)) if f is not None else 0,
                        "overruled_samples": int(np.count_nonzero(f == 2)) if f is not None else 0})
        return out

    def result(self, prefix: str) -> StoredResult | None:
        """The newest stored result whose name starts with `prefix`."""
        found = sorted((r for r in self.results if r.name.startswith(prefix)), key=lambda r: r.name)
        return found[-1] if found else None


class _Reader:
    """One open of one file; everything is read through `get`, which names the dataset of any
    damage it meets."""

    def __init__(self, path: pathlib.Path, stale_after_s: float | None):
        self.path = path
        sb = read_superblock(path)
        for _ in range(10):                     # a live writer extends the file right after
            if path.stat().st_size >= sb.eof or not sb.flags:   # writing the header
                break
            time.sleep(0.1)
            sb = read_superblock(path)
        size = path.stat().st_size
        if size < sb.eof:
            hint = ("; its writer never closed it (a full disk?): `labkit repair` recovers what "
                    "was flushed") if sb.flags else ""
            raise SessionError(f"{path}: truncated: {size} bytes, the HDF5 header says "
                               f"{sb.eof}{hint}")
        self.flags_set = sb.flags != 0
        try:
            self.f = h5py.File(path, "r", swmr=self.flags_set)
        except OSError as e:
            raise SessionError(f"{path}: corrupt HDF5 file: {e}") from e
        self.stale_after_s = stale_after_s

    def get(self, fn, what: str = ""):
        try:
            return fn()
        except (OSError, KeyError, RuntimeError, ValueError) as e:
            raise SessionError(f"{self.path}: corrupt session{' at ' + what if what else ''}: {e}") from e

    def json(self, path: str) -> dict:
        ds = self.f[path]
        return self.get(lambda: json.loads(_text(ds[()]) or "{}"), what=path)

    def columns(self, table: L.Table, names=None) -> dict:
        """Columns of a table cut to the rows every column has (a live writer flushes them one
        after the other)."""
        cols = [c for c in table.columns if names is None or c.name in names]
        ds = {c.name: self.f[f"{table.group}/{c.name}"] for c in cols if
              f"{table.group}/{c.name}" in self.f}
        if self.flags_set:
            for d in ds.values():
                self.get(d.refresh, what=d.name)
        n = min((d.shape[0] for d in ds.values()), default=0)
        return {k: self.get(lambda d=d: d[:n], what=d.name) for k, d in ds.items()}

    def close(self):
        self.f.close()


def _validate(r: _Reader) -> str:
    a = r.f.attrs
    if _attr(a.get("format", "")) != L.FORMAT_NAME:
        raise SessionError(f"{r.path}: not a labkit session (HDF5 without format="
                           f"'{L.FORMAT_NAME}' attribute)")
    version = str(_attr(a.get("format_version", "")))
    major = version.split(".")[0]
    if major not in L.READABLE_MAJORS:
        raise SessionError(f"{r.path}: session format {version}; this labkit "
                           f"({labkit.__version__}) reads {', '.join(L.READABLE_MAJORS)}.x")
    imu_cols = ["imu/t_s", "imu/t_host_s", "imu/rate_dps", "imu/accel_mps2", "imu/temp_c",
                "imu/counter"] if major == "1" else [f"imu/{c.name}" for c in L.IMU.columns
                                                      if f"imu/{c.name}" not in L.OPTIONAL_COLUMNS]
    names = [f"{t.group}/{c.name}" for t in L.TABLES if t is not L.IMU for c in t.columns]
    names += imu_cols + [L.PROCEDURE_TEXT, L.STATION_YAML, L.STATUS, L.END, L.IDENTITY,
                         L.HEARTBEAT, L.QUALITY, L.CLOCK_MODEL]
    missing = [n for n in names if n not in r.f]
    if missing or any(k not in a for k in L.ROOT_ATTRS):
        raise SessionError(f"{r.path}: damaged labkit session: missing {missing or 'attributes'}")
    for n in names:       # touch first and last element: a lost chunk shows here, not later
        ds = r.f[n]
        r.get(lambda ds=ds: (ds[()] if ds.shape == () or ds.shape[0] == 0
                             else (ds[0], ds[ds.shape[0] - 1])), what=n)
    return major


def _imu_of(r: _Reader, major: str, clock_model: dict, lazy: bool, lazy_above: int | None):
    if not lazy and lazy_above is None:
        return _imu(r, major, clock_model)
    imu = _lazy_imu(r, major, clock_model)
    return imu if lazy or len(imu) > lazy_above else _imu(r, major, clock_model)


def _lazy_imu(r: _Reader, major: str, clock_model: dict) -> LazyImu:
    names = ["t_s", "t_host_s", "rate_dps", "accel_mps2", "temp_c", "counter"] if major == "1" \
        else [c.name for c in L.IMU.columns if f"imu/{c.name}" in r.f]
    ds = [r.f[f"imu/{c}"] for c in names]
    if r.flags_set:
        for d in ds:
            r.get(d.refresh, what=d.name)
    n = min(d.shape[0] for d in ds)
    applied = bool(clock_model.get("applied_to_t_s")) and n > 0
    basis = "counter clock model" if applied else "host receive time"
    model = {"offset_s": clock_model["offset_s"], "tick_s": clock_model["tick_s"]} if applied else {}
    return LazyImu(r.path, int(n), basis, major, model)


def _imu(r: _Reader, major: str, clock_model: dict) -> ImuRecord:
    if major == "1":
        c = r.get(lambda: {k: r.f[f"imu/{k}"][()] for k in
                           ("t_s", "t_host_s", "rate_dps", "accel_mps2", "temp_c", "counter")},
                  what="imu")
        n = min(len(v) for v in c.values())
        c = {k: v[:n] for k, v in c.items()}
        basis = ("counter clock model" if clock_model.get("applied_to_t_s")
                 else "host receive time")
        return ImuRecord(c["t_s"], c["t_host_s"], c["counter"], None, c["rate_dps"],
                         c["accel_mps2"], c["temp_c"], basis)
    c = r.columns(L.IMU)
    t = c["t_host_s"]
    basis = "host receive time"
    if clock_model.get("applied_to_t_s") and len(t):
        t = clock_model["offset_s"] + clock_model["tick_s"] * c["counter_ext"].astype(float)
        basis = "counter clock model"
    flag = c.get("time_flag")
    return ImuRecord(t, c["t_host_s"], c["counter"], c["counter_ext"], c["rate_dps"],
                     c["accel_mps2"], c["temp_c"], basis,
                     flag if flag is not None else np.zeros(len(t), np.uint8))


def _status(r: _Reader, flush_interval_s: float) -> tuple[str, str, float, int]:
    s = r.get(lambda: _text(r.f[L.STATUS][()]))
    t_hb, n_hb = r.get(lambda: r.f[L.HEARTBEAT][()])
    if s != L.RUNNING:
        return s, "", float(t_hb), int(n_hb)
    a = r.f.attrs
    status, why = writer_state(s, float(t_hb), int(n_hb), _attr(a["host"]), int(a["pid"]),
                               read_superblock(r.path).flags != 0, flush_interval_s,
                               r.stale_after_s)
    return status, why, float(t_hb), int(n_hb)


def _station(station_yaml: str, path) -> tuple[object, Site, str]:
    from labkit.core.station import load_station_text

    try:
        st = load_station_text(station_yaml, f"{path}:{L.STATION_YAML}")
        return st, st.site, "station"
    except ConfigError:
        pass
    try:
        doc = yaml.safe_load(station_yaml) if station_yaml.strip() else None
    except yaml.YAMLError as e:
        raise SessionError(f"{path}: {L.STATION_YAML}: station snapshot is not YAML: {e}") from e
    s = doc.get("site") if isinstance(doc, dict) else None
    if not isinstance(s, dict):
        return None, LABSIM, "default (the station snapshot has no site)"
    try:
        return None, Site(name=str(s.get("name", "site")), latitude_deg=float(s["latitude_deg"]),
                          longitude_deg=float(s["longitude_deg"]),
                          height_m=float(s["height_m"])), "station"
    except (KeyError, TypeError, ValueError) as e:
        raise SessionError(f"{path}: {L.STATION_YAML}: site.{e.args[0] if e.args else ''}: "
                           f"needs latitude_deg, longitude_deg, height_m as numbers") from e


RESULT_DOC = "config_json"        # a result's document: a dataset (2.1), an attribute before
WHOLE_MARK = "labkit_version"     # the attribute every writer of results set last
# A result's name prefix -> the key its document holds, and the fields its readers index.
RESULT_KINDS = {"spkf": ("result", ("accel_bias", "gyro_drift", "n_samples", "duration_s",
                                    "nominal_rate_hz")),
                "fullmodel_": ("full_model", ("rule", "groups", "batch", "agreement",
                                              "records"))}


def result_problem(path, name: str, why: str) -> str:
    """The message for a stored result left out: the session, the group, why, what to do."""
    return (f"{path}: {L.CALIBRATION_GROUP}/{name}: {why}; ignored (`labkit calibrate --store` "
            "writes a new one beside it)")


def _result_doc(item) -> dict | str:
    """A stored result's document, or why it is not a whole one."""
    if not isinstance(item, h5py.Group):
        return "not a group"
    if WHOLE_MARK not in item.attrs:
        # the rename (format 2.1) or this attribute (2.0) ends every write: without it the
        # write was cut short (killed, a full disk, an HDF5 error such as an attribute too large)
        return "written only in part (its writer stopped before the end)"
    doc = item.get(RESULT_DOC)
    if isinstance(doc, h5py.Dataset):
        text = doc[()].tobytes().decode("utf-8")
    elif RESULT_DOC in item.attrs:
        text = _attr(item.attrs[RESULT_DOC])
    else:
        return "no document (config_json)"
    try:
        attrs = json.loads(text)
    except ValueError:
        return "its document is not JSON (cut short or damaged)"
    if not isinstance(attrs, dict):
        return "its document is not a JSON object"
    for prefix, (key, fields) in RESULT_KINDS.items():
        if item.name.rsplit("/", 1)[-1].startswith(prefix):
            body = attrs.get(key)
            if not isinstance(body, dict):
                return f"its document has no {key!r} object"
            missing = [k for k in fields if k not in body]
            if missing:
                return f"its {key!r} lacks {', '.join(missing)}"
    return attrs


def _results(r: _Reader) -> tuple[tuple, list]:
    """The stored results, and a message for each one that cannot be read (left out)."""
    g = r.f.get(L.CALIBRATION_GROUP)
    out, problems = [], []
    for name in (g if g is not None else []):
        if name.startswith(PARTIAL_PREFIX):
            problems.append(result_problem(r.path, name, "a result whose writing never finished"))
            continue
        try:
            item = g[name]
            doc = _result_doc(item)
            if isinstance(doc, dict):
                arrays = {k: item[k][()] for k in item
                          if k != RESULT_DOC and isinstance(item[k], h5py.Dataset)}
                created = str(_attr(item.attrs.get("created_utc", "")))
        except (OSError, KeyError, RuntimeError, ValueError, TypeError, UnicodeDecodeError) as e:
            problems.append(result_problem(r.path, name, f"unreadable stored result ({e})"))
            continue
        if isinstance(doc, str):
            problems.append(result_problem(r.path, name, doc))
            continue
        out.append(StoredResult(name, created, doc, arrays))
    return tuple(out), problems


class SessionStore:
    """Opening sessions and the one write after a run (results)."""

    @staticmethod
    def open(path, *, stale_after_s: float | None = None, results: bool = True,
             lazy_imu: bool = False, lazy_above: int | None = None) -> Session:
        """lazy_imu=True leaves the IMU samples in the file (Session.imu is a LazyImu);
        lazy_above=n does so only for a record of more than n samples (read in the same open)."""
        path = pathlib.Path(path)
        r = _Reader(path, stale_after_s)
        try:
            major = _validate(r)
            a = r.f.attrs
            meta = {k: _attr(a[k]) for k in L.ROOT_ATTRS if k in a and k != "metadata_json"}
            meta["imu_serial"] = None if meta.get("imu_serial") == L.NO_SERIAL else meta.get("imu_serial")
            meta["metadata"] = json.loads(_attr(a["metadata_json"]))
            identity = r.json(L.IDENTITY)
            meta.update({k: v for k, v in identity.items() if v is not None})
            meta.update(session_origin(meta))      # what answered, not only how it was run
            end = r.json(L.END)
            meta["end_utc"] = end.get("end_utc")
            status, why, _, _ = _status(r, float(a["flush_interval_s"]))
            clock_model = r.json(L.CLOCK_MODEL)
            station_yaml = _text(r.f[L.STATION_YAML][()])
            station, site, site_source = _station(station_yaml, path)
            seg = r.columns(L.SEGMENTS)
            segments = tuple(SegmentRecord(_text(lab), _text(kind), int(si), float(t0), float(t1),
                                           tuple(float(x) for x in att), tuple(float(x) for x in rt))
                             for lab, kind, si, t0, t1, att, rt in zip(
                                 seg["label"], seg["kind"], seg["step_index"], seg["t_start_s"],
                                 seg["t_end_s"], seg["attitude_deg"], seg["rate_dps"]))
            ev = r.columns(L.EVENTS)
            events = tuple(Event(float(t), _text(lv), _text(m))
                           for t, lv, m in zip(ev["t_s"], ev["level"], ev["message"]))
            tel = r.columns(L.TELEMETRY)
            q = r.get(lambda: r.f[L.QUALITY][()])
            stored, problems = _results(r) if results else ((), [])
            return Session(
                path=path, meta=meta, status=status,
                reason=why or end.get("reason", ""), traceback=end.get("traceback"), end=end,
                identity=identity, procedure_text=_text(r.f[L.PROCEDURE_TEXT][()]),
                station_yaml=station_yaml, station=station, site=site, site_source=site_source,
                imu=_imu_of(r, major, clock_model, lazy_imu, lazy_above),
                telemetry=Telemetry(tel["t_s"], tel["position_deg"], tel["rate_dps"]),
                segments=segments, events=events,
                quality={k: int(v) for k, v in zip(L.QUALITY_FIELDS, q)},
                timing=r.json(L.TIMING) if L.TIMING in r.f else {},
                clock_model=clock_model, results=stored,
                result_problems=tuple(problems),
                raw_nbytes=int(r.f["raw/bytes"].shape[0]),
                raw_reads=int(r.f["raw/chunk_offset"].shape[0]),
                sidecars=_sidecars(path), flags_set=r.flags_set,
                open_note=("consistency flags set: opened read-only in SWMR mode"
                           if r.flags_set else "flags clear"))
        except SessionError:
            raise
        except (OSError, KeyError, RuntimeError, ValueError) as e:
            raise SessionError(f"{path}: corrupt session: {e}") from e
        finally:
            r.close()

    @staticmethod
    def iter_imu(path, block_samples: int = IMU_BLOCK_SAMPLES,
                 columns=("rate_dps", "accel_mps2")):
        """The IMU samples in ImuBlocks, sample times as Session.imu has them."""
        yield from SessionStore.open(path, lazy_imu=True, results=False).imu.blocks(
            block_samples, columns)

    @staticmethod
    def iter_raw(path, block_bytes: int = 1 << 20):
        """The raw IMU byte stream in blocks (it can be large: not part of a Session)."""
        r = _Reader(pathlib.Path(path), None)
        try:
            ds = r.f["raw/bytes"]
            for i in range(0, len(ds), block_bytes):
                yield r.get(lambda i=i: ds[i:i + block_bytes].tobytes(), what="raw/bytes")
        finally:
            r.close()

    @staticmethod
    def add_result(path, name: str, arrays: dict, attrs: dict) -> None:
        """Append calibration/<name>/ to a finished session: one dataset per array, and the
        document (attrs) as JSON in the dataset `config_json` (a full model of a 66-record
        design is larger than an HDF5 attribute holds), then the attributes `created_utc` and
        `labkit_version` (the mark of a whole result). The session is rewritten whole or not
        at all (rewritten): a write cut short never leaves a result behind. A session still
        being recorded is refused; an existing name is never overwritten."""
        SessionStore.add_results(path, [(name, arrays, attrs)])

    @staticmethod
    def add_results(path, entries) -> None:
        """add_result of several (name, arrays, attrs) in one rewrite: all of them or none."""
        path = pathlib.Path(path)
        for name, _, _ in entries:
            if not name or "/" in name or name.startswith("."):
                raise SessionError(f"{path}: result name {name!r}: use a plain name without '/'")
        names = [e[0] for e in entries]
        what = ", ".join(f"result {n!r}" for n in names)
        with whole_groups(path, L.CALIBRATION_GROUP, names, what) as groups:
            for g, (_, arrays, attrs) in zip(groups, entries):
                _write_result(g, arrays, attrs)


def _write_result(g, arrays: dict, attrs: dict) -> None:
    doc = json.dumps(to_jsonable(attrs), sort_keys=True).encode("utf-8")
    for k, v in arrays.items():
        v = np.asarray(v)
        opts = ({"compression": "gzip", "shuffle": True}
                if v.ndim and v.size > 64 else {})
        g.create_dataset(k, data=v, **opts)
    g.create_dataset(RESULT_DOC, data=np.frombuffer(doc, np.uint8),
                     **({"compression": "gzip"} if len(doc) > 4096 else {}))
    g.attrs["created_utc"] = fixed_str(
        datetime.now(timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"))
    g.attrs[WHOLE_MARK] = fixed_str(labkit.__version__)


def open_session(path, **kw) -> Session:
    return SessionStore.open(path, **kw)


def _axes_frame(head: dict, position_deg: np.ndarray, rate_dps: np.ndarray) -> pd.DataFrame:
    df = pd.DataFrame(head)
    for i, ax in enumerate(AXES):
        df[f"{ax}_deg"] = position_deg[:, i]
    for i, ax in enumerate(AXES):
        df[f"{ax}_dps"] = rate_dps[:, i]
    return df

