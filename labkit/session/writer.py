"""Record one run into one HDF5 file, appendable while a reader watches (SWMR).

Appends are buffered in memory and written on a flush; a background thread flushes every
`flush_interval_s` (<= 1 s), so a killed process loses at most that much and the buffers never
grow with the record. Given a virtual clock, appends also flush every VIRTUAL_FLUSH_S of that
clock, so that what is on disk at a simulated instant does not hang on how fast the host ran
(a simulated minute can pass in a wall second).
A flush that fails (a full disk) leaves the file claiming only the rows it holds. All methods
take one lock: the IMU reader thread, the telemetry thread and the engine may all write.
"""
from __future__ import annotations

import errno
import getpass
import json
import math
import os
import pathlib
import re
import socket
import threading
import time
from datetime import datetime, timezone
from typing import Callable

import h5py
import numpy as np

import labkit
from labkit.core.errors import SessionError
from labkit.core.jsonconv import to_jsonable
from labkit.session import layout as L

_NAME_SAFE = re.compile(r"[^A-Za-z0-9._-]+")
# A flush costs a few milliseconds: every 2 s of simulated time adds about 15 % to a virtual run
# (every 0.5 s would add 60 %), and a record cut short loses at most that much.
VIRTUAL_FLUSH_S = 2.0
_MAX_SUFFIX = 99
# A file system that cannot take more bytes: full, over quota, or a file-size limit (RLIMIT_FSIZE).
_FULL_ERRNOS = (errno.ENOSPC, errno.EDQUOT, errno.EFBIG)


def disk_full_reason(exc: BaseException) -> str | None:
    """The system's words ("No space left on device", ...) if an error, or one it was raised
    from, says the disk took no more bytes; else None. h5py reports the C library's errno only
    inside its message, so the message is read too."""
    seen = set()
    while exc is not None and id(exc) not in seen:
        seen.add(id(exc))
        if getattr(exc, "errno", None) in _FULL_ERRNOS:
            return os.strerror(exc.errno)
        text = str(exc)
        for n in _FULL_ERRNOS:
            if os.strerror(n) in text or f"errno = {n}," in text:
                return os.strerror(n)
        exc = exc.__cause__ or exc.__context__
    return None


def is_disk_full(exc: BaseException) -> bool:
    return disk_full_reason(exc) is not None
# Chunk cache per dataset while recording. An appending writer touches only each column's last
# chunk; HDF5's default (8 MiB per dataset) keeps every chunk written until it holds 8 MiB of
# each column, some 100 MB over a long record. Two of the largest chunk (events/message, 128 KiB).
WRITE_CHUNK_CACHE_BYTES = 256 * 1024


def fixed_str(v):
    """Strings as fixed-length HDF5 strings: variable-length ones live in HDF5's global heap,
    which has no checksum, and a damaged heap object can hang the library instead of failing."""
    if isinstance(v, str):
        return np.bytes_(v.encode("utf-8"))
    if isinstance(v, list) and all(isinstance(x, str) for x in v):
        return np.array([x.encode("utf-8") for x in v])
    return v


def utc_iso(t: datetime) -> str:
    return t.astimezone(timezone.utc).strftime("%Y-%m-%dT%H:%M:%S.%fZ")


def session_filename(start_utc: datetime, procedure_name: str, imu_serial: int | None,
                     mounting_id: str, suffix: int = 1) -> str:
    """<UTC start>_<procedure>_SN<serial>_<mounting>[_<n>].h5, n counting same-name runs."""
    def safe(s: str) -> str:
        return _NAME_SAFE.sub("-", str(s)).strip("-") or "x"
    stamp = start_utc.astimezone(timezone.utc).strftime("%Y%m%dT%H%M%SZ")
    sn = "unknown" if imu_serial is None else str(int(imu_serial))
    tail = "" if suffix == 1 else f"_{suffix}"
    return f"{stamp}_{safe(procedure_name)}_SN{sn}_{safe(mounting_id)}{tail}.h5"


def _claim(out_dir: pathlib.Path, names: Callable[[int], str], exist_ok_suffix: bool) -> pathlib.Path:
    """Create the file exclusively (O_EXCL) so two runs never share or overwrite a name."""
    for n in range(1, _MAX_SUFFIX + 1):
        path = out_dir / names(n)
        try:
            os.close(os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644))
            return path
        except FileExistsError:
            if not exist_ok_suffix:
                raise SessionError(f"{path}: a session file of that name exists; not overwriting") from None
        except OSError as e:
            raise SessionError(f"{path}: cannot create session file: {e.strerror}") from e
    raise SessionError(f"{out_dir / names(1)}: {_MAX_SUFFIX} files of that name exist")


class _Columns:
    """One table's datasets plus the rows appended since the last flush."""

    def __init__(self, f: h5py.File, table: L.Table):
        self.table = table
        self.ds = {c.name: f[f"{table.group}/{c.name}"] for c in table.columns}
        self.pending: dict[str, list] = {c.name: [] for c in table.columns}
        self.n_file = 0
        self.n_pending = 0

    def append(self, cols: dict) -> int:
        n = None
        for c in self.table.columns:
            a = np.array(cols[c.name], dtype=c.dtype)   # a copy: callers reuse their buffers
            a = a.reshape((-1,) if c.width is None else (-1, c.width))
            if n is None:
                n = len(a)
            elif len(a) != n:
                raise ValueError(f"{self.table.group}/{c.name}: {len(a)} rows, expected {n}")
            cols[c.name] = a
        for c in self.table.columns:
            self.pending[c.name].append(cols[c.name])
        row = self.n_file + self.n_pending
        self.n_pending += n
        return row

    def set_row(self, row: int, name: str, value) -> None:
        if row < self.n_file:
            self.ds[name][row] = value
            return
        k = row - self.n_file
        for block in self.pending[name]:
            if k < len(block):
                block[k] = value
                return
            k -= len(block)
        raise IndexError(row)

    def write(self) -> None:
        """The pending rows into the file; they stay pending until commit() (the file flushed):
        a flush that fails can be retried, or given up, without losing track of the rows."""
        if not self.n_pending:
            return
        end = self.n_file + self.n_pending
        for name, blocks in self.pending.items():
            if len(blocks) > 1:
                blocks[:] = [np.concatenate(blocks)]
            ds = self.ds[name]
            ds.id.set_extent((end,) + blocks[0].shape[1:])   # h5py's resize(), without its checks
            _write_rows(ds, self.n_file, blocks[0])

    def commit(self) -> None:
        for blocks in self.pending.values():
            blocks.clear()
        self.n_file, self.n_pending = self.n_file + self.n_pending, 0

    def drop_pending(self) -> None:
        for blocks in self.pending.values():
            blocks.clear()
        self.n_pending = 0


def _write_rows(ds: h5py.Dataset, start: int, rows: np.ndarray) -> None:
    """rows into ds[start:start + len(rows)]. Numeric rows go straight to HDF5 (h5py's
    slicing costs more than the write itself for the few rows of one flush); text through
    h5py, which converts it."""
    if rows.dtype.kind in "biuf" and rows.dtype == ds.dtype and len(rows):
        rows = np.ascontiguousarray(rows)
        space = ds.id.get_space()
        space.select_hyperslab((start,) + (0,) * (rows.ndim - 1), rows.shape)
        ds.id.write(h5py.h5s.create_simple(rows.shape), space, rows)
    else:
        ds[start:start + len(rows)] = rows


def _write_whole(ds: h5py.Dataset, value) -> None:
    """value into the whole of ds: straight to HDF5 when it is an array of the dataset's own
    type and shape, else through h5py, which converts it."""
    if isinstance(value, np.ndarray) and value.dtype == ds.dtype and value.shape == ds.shape:
        ds.id.write(h5py.h5s.ALL, h5py.h5s.ALL, np.ascontiguousarray(value))
    else:
        ds[()] = value


def _create_objects(f: h5py.File, procedure_text: str, station_yaml: str) -> None:
    for t in L.TABLES:
        g = f.require_group(t.group)
        g.attrs["doc"] = fixed_str(t.doc)
        for c in t.columns:
            shape = (0,) if c.width is None else (0, c.width)
            chunks = (t.chunk_rows,) if c.width is None else (t.chunk_rows, c.width)
            ds = g.create_dataset(c.name, shape=shape, maxshape=(None,) + shape[1:],
                                  chunks=chunks, dtype=c.dtype)
            ds.attrs["unit"], ds.attrs["doc"] = fixed_str(c.unit), fixed_str(c.doc)
    f["imu/time_flag"].attrs["flags"] = fixed_str(list(L.TIME_FLAGS))
    f["table"].attrs["axes"] = fixed_str(list(L.AXES))
    f["segments"].attrs["axes"] = fixed_str(list(L.AXES))
    for path, text in ((L.PROCEDURE_TEXT, procedure_text), (L.STATION_YAML, station_yaml)):
        raw = text.encode("utf-8")
        f.create_dataset(path, data=np.array(raw, dtype=f"S{max(1, len(raw))}"))
    f.create_dataset(L.STATUS, data=np.array(L.RUNNING.encode(), dtype=f"S{L.STATUS_LEN}"))
    for path, n in ((L.END, L.END_LEN), (L.IDENTITY, L.IDENTITY_LEN), (L.CLOCK_MODEL, L.CLOCK_LEN),
                    (L.TIMING, L.TIMING_LEN)):
        f.create_dataset(path, data=np.array(b"{}", dtype=f"S{n}"))
    f.create_dataset(L.HEARTBEAT, data=np.zeros(2))
    q = f.create_dataset(L.QUALITY, data=np.zeros(3, dtype="i8"))
    q.attrs["fields"] = fixed_str(list(L.QUALITY_FIELDS))
    f.create_group(L.CALIBRATION_GROUP).attrs["doc"] = fixed_str("calibration/<name>/, added after the run")


class SessionWriter:
    """Use `SessionWriter.create(...)`; close() with an end status on every exit."""

    def __init__(self, f: h5py.File, path: pathlib.Path, flush_interval_s: float,
                 on_flush: Callable[[dict], None] | None, background_flush: bool, clock=None):
        self.path, self.flush_interval_s, self.on_flush = path, flush_interval_s, on_flush
        self._clock = clock if getattr(clock, "virtual", False) else None
        self._last_flush_clock = self._clock.now() if self._clock is not None else 0.0
        self._f = f
        self._lock = threading.RLock()
        self._cols = {t: _Columns(f, t) for t in L.TABLES}
        self._gps = L.GPS_GROUP in f
        if self._gps:
            self._cols.update({t: _Columns(f, t) for t in L.GPS_TABLES})
        self._gps_raw_total = 0
        self._start_posix = None
        self._raw_total = 0
        self._last_t_s = 0.0
        self._dirty: dict[str, bytes | np.ndarray] = {}
        self._fixed_ds: dict[str, h5py.Dataset] = {}
        self._last_flush = time.monotonic()
        self._n_flush = 0
        self._closed = False
        self._bg_error: BaseException | None = None
        self.error: SessionError | None = None    # the first failed write, kept
        # Called (from whichever thread wrote) with the first failed write, at once: a run must
        # not wait for its next append to learn that the disk is full.
        self.on_error: Callable[[SessionError], None] | None = None
        self._stop = threading.Event()
        self._thread = None
        self.flushed: dict = self._snapshot()
        if background_flush:
            self._thread = threading.Thread(target=self._flush_loop, name="session-flush", daemon=True)
            self._thread.start()

    @classmethod
    def create(cls, out_dir, *, start_utc: datetime, procedure_name: str, imu_serial: int | None,
               mounting_id: str, metadata: dict, procedure_text: str, station_yaml: str,
               flush_interval_s: float = 0.5, on_exists: str = "suffix",
               on_flush: Callable[[dict], None] | None = None,
               background_flush: bool = True, gps: bool = False, clock=None,
               name_utc: datetime | None = None) -> "SessionWriter":
        """Create the file and every object in it, write the run's identity, start SWMR.

        metadata needs 'stream_mode' (or 'imu_mode': 'continuous' | 'polled' | 'none') and
        'nominal_rate_hz' (None without an IMU); 'operator',
        'simulated', 'labkit_version' are defaulted; the whole dict is kept as JSON.
        on_exists: 'suffix' adds _2, _3, ... to the name; 'error' raises SessionError.
        on_flush(snapshot) is called after every flush with the row counts now on disk.
        gps=True creates the gps/ group (a run with a GPS receiver: SWMR allows no later creation).
        clock: the run's clock; a virtual one also paces the flushes (see the module's doc).
        name_utc: the time the file is named by, when it is not start_utc (a simulated drive's
        session starts at the drive's UTC, and is named by the day it was recorded).
        """
        if start_utc.tzinfo is None:
            raise ValueError("start_utc must be timezone-aware (UTC)")
        if not 0 < flush_interval_s <= 1.0:
            raise ValueError(f"flush_interval_s must be in (0, 1] s, got {flush_interval_s!r}")
        if on_exists not in ("suffix", "error"):
            raise ValueError(f"on_exists must be 'suffix' or 'error', got {on_exists!r}")
        mode = metadata.get("stream_mode", metadata.get("imu_mode"))
        if mode not in L.STREAM_MODES:
            raise ValueError(f"metadata['stream_mode'] must be one of {L.STREAM_MODES}, got {mode!r}")
        if "nominal_rate_hz" not in metadata:
            raise ValueError("metadata['nominal_rate_hz'] is required (None when the IMU is not used)")
        rate_hz = metadata["nominal_rate_hz"]
        out = pathlib.Path(out_dir)
        try:
            out.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise SessionError(f"{out}: cannot create the session folder: {e.strerror}") from e
        stamp = name_utc or start_utc
        path = _claim(out, lambda n: session_filename(stamp, procedure_name, imu_serial,
                                                      mounting_id, n), on_exists == "suffix")
        try:
            f = h5py.File(path, "w", libver="latest", rdcc_nbytes=WRITE_CHUNK_CACHE_BYTES)
            try:
                _create_objects(f, procedure_text, station_yaml)
                if gps:
                    from labkit.session.gps import create_gps_objects
                    create_gps_objects(f)
                values = {
                    "format": L.FORMAT_NAME, "format_version": L.FORMAT_VERSION,
                    "run_id": path.stem,
                    "created_utc": utc_iso(datetime.now(timezone.utc)),
                    "start_utc": utc_iso(start_utc),
                    "procedure_name": procedure_name,
                    "imu_serial": L.NO_SERIAL if imu_serial is None else int(imu_serial),
                    "mounting_id": mounting_id,
                    "labkit_version": str(metadata.get("labkit_version", labkit.__version__)),
                    "operator": str(metadata.get("operator") or _user()),
                    "simulated": bool(metadata.get("simulated", False)),
                    "stream_mode": mode,
                    "nominal_rate_hz": np.nan if rate_hz is None else float(rate_hz),
                    "host": socket.gethostname(), "pid": os.getpid(),
                    "flush_interval_s": float(flush_interval_s),
                    "metadata_json": json.dumps(metadata, default=str, sort_keys=True),
                }
                for k, v in values.items():
                    f.attrs[k] = fixed_str(v)
                f.flush()
                f.swmr_mode = True
            except BaseException:
                f.close()
                raise
        except BaseException as e:
            path.unlink(missing_ok=True)
            if isinstance(e, OSError):
                raise SessionError(f"{path}: cannot create session file: {e}") from e
            raise
        w = cls(f, path, flush_interval_s, on_flush, background_flush, clock)
        w._start_posix = start_utc.timestamp()
        ident = {"imu_serial": imu_serial, "imu_firmware": metadata.get("imu_firmware"),
                 "table_idn": metadata.get("table_idn")}
        w._dirty[L.IDENTITY] = _json_bytes(ident, L.IDENTITY_LEN, L.IDENTITY)
        w.flush()
        return w

    # --- records -------------------------------------------------------------------------
    def append_raw(self, data: bytes, t_host_s: float) -> None:
        if not data:
            return
        with self._lock:
            self._check_open()
            buf = np.frombuffer(bytes(data), dtype=np.uint8)
            self._cols[L.RAW_CHUNKS].append({"chunk_offset": [self._raw_total],
                                            "chunk_nbytes": [len(buf)], "chunk_t_host_s": [t_host_s]})
            self._cols[L.RAW_BYTES].append({"bytes": buf.copy()})
            self._raw_total += len(buf)
            self._maybe_flush_locked()

    def append_imu(self, t_host_s, counter, counter_ext, rate_dps, accel_mps2, temp_c,
                   time_flag=None) -> None:
        """One row per sample: receive time, the unit's counter (raw and extended), the values,
        and how the counter was extended (layout.TIME_FLAGS; default 0)."""
        t = np.atleast_1d(np.asarray(t_host_s, dtype=float))
        flag = np.zeros(t.size, np.uint8) if time_flag is None else time_flag
        cols = {"t_host_s": t, "counter": counter, "counter_ext": counter_ext,
                "rate_dps": rate_dps, "accel_mps2": accel_mps2, "temp_c": temp_c,
                "time_flag": flag}
        self._append(L.IMU, cols)

    def append_telemetry(self, t_s, position_deg, rate_dps) -> None:
        self._append(L.TELEMETRY, {"t_s": t_s, "position_deg": position_deg, "rate_dps": rate_dps})

    def add_segment(self, label: str, kind: str, step_index: int, t_start_s: float,
                    t_end_s: float | None, attitude_deg=(0.0, 0.0, 0.0),
                    rate_dps=(0.0, 0.0, 0.0)) -> int:
        """Axis order (outer, middle, inner). t_end_s=None opens the segment: see end_segment.
        Returns the segment's row index."""
        if kind not in L.SEGMENT_KINDS:
            raise ValueError(f"segment kind must be one of {L.SEGMENT_KINDS}, got {kind!r}")
        return self._append(L.SEGMENTS, {
            "label": [L.fit_text(label, L.LABEL_LEN)], "kind": [kind.encode()],
            "step_index": [step_index], "t_start_s": [t_start_s],
            "t_end_s": [np.nan if t_end_s is None else t_end_s],
            "attitude_deg": [attitude_deg], "rate_dps": [rate_dps]})

    def end_segment(self, index: int, t_end_s: float, attitude_deg=None) -> None:
        """Close a segment opened by add_segment(t_end_s=None); attitude_deg (outer, middle,
        inner) replaces the one given at its start (the read-back over the segment)."""
        with self._lock:
            self._check_open()
            try:
                self._cols[L.SEGMENTS].set_row(index, "t_end_s", t_end_s)
                if attitude_deg is not None:
                    self._cols[L.SEGMENTS].set_row(index, "attitude_deg",
                                                   np.asarray(attitude_deg, dtype=float))
            except (OSError, RuntimeError) as e:   # a row on disk is written in place
                raise SessionError(f"{self.path}: writing the session failed: {e}") from e

    def add_event(self, t_s: float, level: str, message: str) -> None:
        level = {"warn": "warning"}.get(level.lower(), level.lower())
        if level not in L.EVENT_LEVELS:
            raise ValueError(f"event level must be one of {L.EVENT_LEVELS}, got {level!r}")
        self._append(L.EVENTS, {"t_s": [t_s], "level": [level.encode()],
                                "message": [L.fit_text(message, L.MESSAGE_LEN)]})

    # --- run state (fixed-size datasets, written at the next flush) -----------------------
    def set_identity(self, imu_serial: int | None, imu_firmware: str | None,
                     table_idn: str | None) -> None:
        ident = {"imu_serial": None if imu_serial is None else int(imu_serial),
                 "imu_firmware": imu_firmware, "table_idn": table_idn}
        self._set_dirty(L.IDENTITY, _json_bytes(ident, L.IDENTITY_LEN, L.IDENTITY))

    def set_quality(self, good: int, bad: int, skipped: int) -> None:
        self._set_dirty(L.QUALITY, np.array([good, bad, skipped], dtype="i8"))

    def set_clock_model(self, model: dict) -> None:
        self._set_dirty(L.CLOCK_MODEL, _json_bytes(model, L.CLOCK_LEN, L.CLOCK_MODEL))

    def set_timing(self, timing: dict) -> None:
        self._set_dirty(L.TIMING, _json_bytes(timing, L.TIMING_LEN, L.TIMING))

    # --- GPS receiver (gps/; the session must have been created with gps=True) -------------
    def append_gps_raw(self, data: bytes, t_host_s: float, status: str = "good") -> int:
        """One received piece (a line, a garbage run, a cut line) with its host receive time
        (run clock). Returns its row in gps/raw, which a fix's line_index names."""
        from labkit.session.gps import status_code
        code = status_code(status)
        with self._lock:
            self._check_gps()
            buf = np.frombuffer(bytes(data), dtype=np.uint8)
            row = self._cols[L.GPS_LINES].append({
                "line_offset": [self._gps_raw_total], "line_nbytes": [len(buf)],
                "line_t_host_s": [t_host_s], "line_status": [code]})
            if len(buf):
                self._cols[L.GPS_RAW_BYTES].append({"bytes": buf.copy()})
            self._gps_raw_total += len(buf)
            self._maybe_flush_locked()
            return row

    def append_gps_fix(self, fix, t_host_s: float, line_index: int = -1) -> int:
        """One receiver epoch (labkit.instruments.gps_fix.GpsFix), fix or no fix, with the host
        receive time of its first line (run clock). A fix without a date takes the day that puts
        it nearest the host's own UTC at receipt."""
        from labkit.session.gps import fix_columns, fix_utc_s
        with self._lock:
            self._check_gps()
            start = self._start_posix_s()
            near = start + t_host_s if math.isfinite(t_host_s) else start
            utc = fix_utc_s(fix, start, near)
            row = self._cols[L.GPS_FIXES].append(
                fix_columns(fix, utc_s=utc, start_posix_s=start, t_host_s=t_host_s,
                            line_index=line_index))
            self._maybe_flush_locked()
            return row

    def set_gps_alignment(self, alignment) -> None:
        """A GpsAlignment (or its dict): method, offset_s, drift, uncertainty_s, ..."""
        from labkit.session.gps import json_bytes
        doc = alignment if isinstance(alignment, dict) else alignment.to_dict()
        self._check_gps()
        self._set_dirty(L.GPS_ALIGNMENT, json_bytes(doc, L.GPS_ALIGNMENT))

    def set_gps_quality(self, good_lines: int, bad_lines: int, skipped_bytes: int, fixes: int,
                        no_fix: int) -> None:
        self._check_gps()
        self._set_dirty(L.GPS_QUALITY, np.array([good_lines, bad_lines, skipped_bytes, fixes,
                                                 no_fix], dtype="i8"))

    def set_gps_identity(self, identity: dict) -> None:
        from labkit.session.gps import json_bytes
        self._check_gps()
        self._set_dirty(L.GPS_IDENTITY, json_bytes(identity, L.GPS_IDENTITY))

    def fit_gps_alignment(self, line_rate_bps: float | None = None, line_delay=None):
        """Estimate the receiver-to-session alignment from the fixes so far (lower envelope of
        host receive time minus receiver time), store it and return it. line_delay: what each
        epoch's first line took to arrive (labkit.instruments.gps_receivers.LineDelay);
        line_rate_bps: the older spelling of a line-rate delay."""
        from labkit.session.gps import alignment_from_columns
        with self._lock:
            self._check_gps()
            self.flush()
            f = self._f
            t_rx, t_host = f["gps/fix/t_rx_s"][()], f["gps/fix/t_host_s"][()]
            idx = f["gps/fix/line_index"][()]
            sizes = f["gps/raw/line_nbytes"][()]
            nbytes = np.zeros(len(idx))
            known = (idx >= 0) & (idx < len(sizes))
            nbytes[known] = sizes[idx[known]]
            align = alignment_from_columns(t_rx, t_host, nbytes, line_rate_bps,
                                           line_delay=line_delay)
            self.set_gps_alignment(align)
            return align

    def _check_gps(self) -> None:
        if not self._gps:
            raise SessionError(f"{self.path}: this session has no gps/ group "
                               "(create it with SessionWriter.create(..., gps=True))")

    def _start_posix_s(self) -> float:
        if self._start_posix is None:
            from labkit.session.gps import start_posix
            self._start_posix = start_posix(self._f)
        return self._start_posix

    def last_t_s(self) -> float:
        """The latest run-clock time seen in any record (0 before the first)."""
        with self._lock:
            return self._last_t_s

    # --- flushing ------------------------------------------------------------------------
    def maybe_flush(self) -> bool:
        """Flush if flush_interval_s has passed since the last one; cheap to call often.
        After close() there is nothing to flush: returns False (appends, in contrast, raise)."""
        with self._lock:
            if self._closed:
                return False
            self._check_open()
            return self._maybe_flush_locked()

    def flush(self) -> dict:
        """Write every buffered row and fixed dataset to disk; returns the on-disk row counts."""
        with self._lock:
            self._check_open()
            self._flush_locked()
            return self.flushed

    def close(self, status, reason: str = "", traceback: str | None = None,
              end_utc: datetime | None = None, extra: dict | None = None) -> None:
        """Write the end status and close. Idempotent; an unknown status is stored as 'failed'
        (the reason says so) rather than lose the end record. `extra` (the safe stop's read-back,
        the data-quality summary) is kept in the end record."""
        status = str(status)
        with self._lock:
            if self._closed:
                return
            if status not in L.END_STATUSES:
                reason = f"unknown end status {status!r}" + (f": {reason}" if reason else "")
                status = "failed"
            self._dirty[L.END] = _end_doc(status, reason, traceback, end_utc, extra)
            self._dirty[L.STATUS] = np.array(status.encode(), dtype=f"S{L.STATUS_LEN}")
            self._stop.set()
            try:
                try:
                    self._flush_locked()
                except SessionError:
                    self._flush_end_only()
            finally:
                self._closed = True
                try:
                    self._f.close()
                except Exception:  # noqa: BLE001 - the flush above already reported the cause
                    pass
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=5.0)

    def _unclaim(self) -> None:
        """After a failed write: the datasets back to the rows that were written. A resize that
        went through before its data could not would otherwise show the reader rows of zeros."""
        for c in self._cols.values():
            for ds in c.ds.values():
                try:
                    if ds.shape[0] > c.n_file:
                        ds.resize(c.n_file, axis=0)
                except Exception:  # noqa: BLE001 - the file is failing; the flags stay set
                    pass

    def _flush_end_only(self) -> None:
        """After a failed flush (a full disk): the bulk rows that did not fit are lost either
        way, but the end record and status have had their place in the file since its creation,
        so they may still go in (with the few event and segment rows, if there is room for
        them) and the file then says why it ended. Raises the first failure if nothing fits."""
        first = self.error
        small = (L.EVENTS, L.SEGMENTS)
        for keep in (small, ()):
            for t, c in self._cols.items():
                if t not in keep:
                    c.drop_pending()
            self._dirty = {k: v for k, v in self._dirty.items() if k in (L.END, L.STATUS)}
            try:
                self._flush_locked()
                return
            except SessionError as e:
                last = e
        raise (first or last) from last

    @property
    def closed(self) -> bool:
        return self._closed

    def __enter__(self) -> "SessionWriter":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close("completed")
        elif issubclass(exc_type, KeyboardInterrupt):
            self.close("interrupted", "keyboard interrupt")
        else:
            import traceback as _tb
            self.close("failed", f"{exc_type.__name__}: {exc}",
                       "".join(_tb.format_exception(exc_type, exc, tb)))

    # --- internals -----------------------------------------------------------------------
    def _append(self, table: L.Table, cols: dict) -> int:
        with self._lock:
            self._check_open()
            cols = dict(cols)
            row = self._cols[table].append(cols)
            t = cols.get("t_s", cols.get("t_host_s", cols.get("t_start_s")))
            if len(t):
                self._last_t_s = max(self._last_t_s, float(np.nanmax(t, initial=-np.inf)))
            self._maybe_flush_locked()
            return row

    def _fixed(self, path: str) -> h5py.Dataset:
        """A fixed-size dataset, looked up once (a path lookup costs more than its write)."""
        ds = self._fixed_ds.get(path)
        if ds is None:
            ds = self._fixed_ds[path] = self._f[path]
        return ds

    def _set_dirty(self, path: str, value) -> None:
        with self._lock:
            self._check_open()
            self._dirty[path] = value

    def _check_open(self) -> None:
        if self._bg_error is not None:
            err, self._bg_error = self._bg_error, None
            raise SessionError(f"{self.path}: writing the session failed: {err}") from err
        if self._closed:
            raise SessionError(f"{self.path}: session is closed")

    def _maybe_flush_locked(self) -> bool:
        due = time.monotonic() - self._last_flush >= self.flush_interval_s
        if not due and self._clock is not None:
            due = self._clock.now() - self._last_flush_clock >= VIRTUAL_FLUSH_S
        if not due:
            return False
        self._flush_locked()
        return True

    def _flush_locked(self) -> None:
        try:
            for c in self._cols.values():      # raw bytes before their index: an index row never
                c.write()                       # points past the bytes a reader can see
            for path, value in self._dirty.items():
                _write_whole(self._fixed(path), value)
            _write_whole(self._fixed(L.HEARTBEAT), np.array([time.time(), self._n_flush + 1]))
            self._f.flush()
        except (OSError, RuntimeError) as e:   # h5py raises either when the disk is full
            # Rows handed to HDF5 in this flush may never reach the disk: claim none of them.
            self._unclaim()
            full = disk_full_reason(e)
            err = SessionError(f"{self.path}: disk full: writing the session failed ({full})"
                               if full else f"{self.path}: writing the session failed: {e}")
            if self.error is None:
                self.error = err
                if self.on_error is not None:
                    try:
                        self.on_error(err)
                    except Exception:  # noqa: BLE001 - telling must not hide the failure
                        pass
            raise err from e
        for c in self._cols.values():
            c.commit()
        self._dirty.clear()
        self._n_flush += 1
        self._last_flush = time.monotonic()
        if self._clock is not None:
            self._last_flush_clock = self._clock.now()
        self.flushed = self._snapshot()
        if self.on_flush is not None:
            self.on_flush(dict(self.flushed))

    def _snapshot(self) -> dict:
        rows = {"raw_bytes": self._cols[L.RAW_BYTES].n_file,
                "raw_chunks": self._cols[L.RAW_CHUNKS].n_file,
                "imu": self._cols[L.IMU].n_file, "telemetry": self._cols[L.TELEMETRY].n_file,
                "segments": self._cols[L.SEGMENTS].n_file, "events": self._cols[L.EVENTS].n_file}
        if self._gps:
            rows.update({"gps_lines": self._cols[L.GPS_LINES].n_file,
                         "gps_fixes": self._cols[L.GPS_FIXES].n_file})
        return {"flushes": self._n_flush, **rows}

    def _flush_loop(self) -> None:
        while not self._stop.wait(self.flush_interval_s / 2):
            with self._lock:
                if self._closed:
                    return
                try:
                    self._maybe_flush_locked()
                except BaseException as e:  # noqa: BLE001 - reported by the next call on the writer
                    self._bg_error = e
                    return


def _end_doc(status: str, reason: str, traceback: str | None, end_utc: datetime | None,
             extra: dict | None = None):
    """The end record; text is shortened (the traceback keeps its tail, where it raised) to fit."""
    doc = {"status": status, "reason": reason, "traceback": traceback,
           "end_utc": utc_iso(end_utc or datetime.now(timezone.utc)), **to_jsonable(extra or {})}
    for room in (None, L.END_LEN // 4, L.END_LEN // 16, 0):
        if room is not None:
            doc["reason"] = L.fit_text(reason, max(room, 256)).decode("utf-8")
            if traceback:
                tail = traceback.encode("utf-8")[-room:].decode("utf-8", errors="ignore") if room else ""
                doc["traceback"] = "...(cut)\n" + tail
        try:
            return _json_bytes(doc, L.END_LEN, L.END)
        except ValueError:
            continue
    raise AssertionError("unreachable: an end record without text always fits")


def _json_bytes(doc: dict, n_bytes: int, where: str) -> np.ndarray:
    raw = json.dumps(doc, default=str, sort_keys=True, ensure_ascii=False).encode("utf-8")
    if len(raw) > n_bytes:
        raise ValueError(f"{where}: {len(raw)} bytes of JSON, the dataset holds {n_bytes}")
    return np.array(raw, dtype=f"S{n_bytes}")


def _user() -> str:
    try:
        return getpass.getuser()
    except Exception:  # noqa: BLE001 - no login name in some containers
        return "unknown"
