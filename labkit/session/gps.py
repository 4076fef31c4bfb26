"""The gps/ group of a session: create it, turn receiver epochs into rows, read it back.

Layout in labkit.session.layout (GPS_TABLES, GPS_ALIGNMENT, GPS_QUALITY, GPS_IDENTITY). A run
creates the group before SWMR starts (SessionWriter.create(..., gps=True)); `store_gps` adds it
to a closed session (labkit import-gps), outside SWMR.
"""
from __future__ import annotations

import json
import math
import pathlib
from dataclasses import dataclass, field, replace
from datetime import datetime, timezone

import h5py
import numpy as np

from labkit.core.errors import SessionError
from labkit.core.gpstime import gps_seconds, gps_seconds_at, resolve_day
from labkit.session import layout as L
from labkit.session.gps_align import GpsAlignment

JSON_LEN = 4096


def _fixed(text: str) -> np.bytes_:
    return np.bytes_(text.encode("utf-8"))


def create_gps_objects(f: h5py.File) -> None:
    """Every gps/ dataset, empty: before SWMR starts, or in a closed file opened r+."""
    g = f.require_group(L.GPS_GROUP)
    g.attrs["doc"] = _fixed("GPS receiver: raw stream, line index, decoded epochs, alignment")
    for t in L.GPS_TABLES:
        sub = f.require_group(t.group)
        sub.attrs["doc"] = _fixed(t.doc)
        for c in t.columns:
            shape = (0,) if c.width is None else (0, c.width)
            chunks = (t.chunk_rows,) if c.width is None else (t.chunk_rows, c.width)
            ds = sub.create_dataset(c.name, shape=shape, maxshape=(None,) + shape[1:],
                                    chunks=chunks, dtype=c.dtype)
            ds.attrs["unit"], ds.attrs["doc"] = _fixed(c.unit), _fixed(c.doc)
    f["gps/raw/line_status"].attrs["statuses"] = np.array([s.encode() for s in L.GPS_LINE_STATUSES])
    for path in (L.GPS_ALIGNMENT, L.GPS_IDENTITY):
        f.create_dataset(path, data=np.array(b"{}", dtype=f"S{JSON_LEN}"))
    q = f.create_dataset(L.GPS_QUALITY, data=np.zeros(len(L.GPS_QUALITY_FIELDS), dtype="i8"))
    q.attrs["fields"] = np.array([s.encode() for s in L.GPS_QUALITY_FIELDS])


def json_bytes(doc: dict, where: str) -> np.ndarray:
    raw = json.dumps(doc, default=str, sort_keys=True).encode("utf-8")
    if len(raw) > JSON_LEN:
        raise ValueError(f"{where}: {len(raw)} bytes of JSON, the dataset holds {JSON_LEN}")
    return np.array(raw, dtype=f"S{JSON_LEN}")


def status_code(status: str) -> int:
    try:
        return L.GPS_LINE_STATUSES.index(status)
    except ValueError:
        raise ValueError(f"GPS line status must be one of {L.GPS_LINE_STATUSES}, "
                         f"got {status!r}") from None


def fix_utc_s(fix, start_posix_s: float, near_posix_s: float | None = None) -> float:
    """Receiver UTC (POSIX s) of a fix: its own date when it sent one, else the day that puts its
    time of day nearest near_posix_s (default: the session start)."""
    if not math.isfinite(fix.utc_sod_s):
        return math.nan
    if fix.utc_date is not None:
        day = datetime(fix.utc_date.year, fix.utc_date.month, fix.utc_date.day,
                       tzinfo=timezone.utc).timestamp()
        return day + fix.utc_sod_s
    near = start_posix_s if near_posix_s is None or not math.isfinite(near_posix_s) else near_posix_s
    return float(resolve_day(fix.utc_sod_s, near))


def receiver_elapsed_s(utc_s, sod_s, start_posix_s: float):
    """Seconds from the session's start to a fix's UTC, through any leap second: the fix's
    instant in GPS seconds (its day and its time of day, 23:59:60 included) minus the start's.
    POSIX differences would put every fix after an inserted second one second early."""
    utc, sod = np.asarray(utc_s, float), np.asarray(sod_s, float)
    return gps_seconds(utc - sod, sod) - gps_seconds_at(start_posix_s)


def fix_columns(fix, *, utc_s: float, start_posix_s: float, t_host_s: float,
                line_index: int = -1) -> dict:
    """One gps/fix row (column name -> [value])."""
    t_rx = float(receiver_elapsed_s(utc_s, fix.utc_sod_s, start_posix_s)) \
        if math.isfinite(utc_s) else math.nan
    return {"utc_s": [utc_s], "utc_sod_s": [fix.utc_sod_s], "t_rx_s": [t_rx],
            "t_host_s": [t_host_s], "lat_deg": [fix.lat_deg], "lon_deg": [fix.lon_deg],
            "h_m": [fix.h_m], "vel_ned_mps": [list(fix.vel_ned_mps)], "pdop": [fix.pdop],
            "hdop": [fix.hdop], "vdop": [fix.vdop], "n_sats": [fix.n_sats],
            "solution_type": [fix.solution_type], "has_fix": [int(bool(fix.has_fix))],
            "line_index": [line_index]}


def start_posix(f: h5py.File) -> float:
    text = f.attrs["start_utc"]
    text = text.decode() if isinstance(text, (bytes, np.bytes_)) else str(text)
    return datetime.strptime(text, "%Y-%m-%dT%H:%M:%S.%fZ").replace(tzinfo=timezone.utc).timestamp()


# ---------------------------------------------------------------- reading

@dataclass
class GpsRecord:
    """Everything in gps/, as arrays. t_s is receiver time placed on the session clock by the
    stored alignment (t_rx_s when there is none)."""

    utc_s: np.ndarray
    utc_sod_s: np.ndarray
    t_rx_s: np.ndarray
    t_host_s: np.ndarray
    t_s: np.ndarray
    lat_deg: np.ndarray
    lon_deg: np.ndarray
    h_m: np.ndarray
    vel_ned_mps: np.ndarray
    pdop: np.ndarray
    hdop: np.ndarray
    vdop: np.ndarray
    n_sats: np.ndarray
    solution_type: np.ndarray
    has_fix: np.ndarray
    line_index: np.ndarray
    raw: bytes
    line_offset: np.ndarray
    line_nbytes: np.ndarray
    line_t_host_s: np.ndarray
    line_status: np.ndarray          # status names
    alignment: GpsAlignment
    quality: dict
    identity: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.utc_s)

    def line(self, i: int) -> bytes:
        o, n = int(self.line_offset[i]), int(self.line_nbytes[i])
        return self.raw[o:o + n]


def has_gps(f: h5py.File) -> bool:
    return all(f"{t.group}/{c.name}" in f for t in L.GPS_TABLES for c in t.columns)


def read_gps(source) -> GpsRecord:
    """read_gps(h5py.File or path). A file still being written is read up to its last flush."""
    if isinstance(source, h5py.File):
        return _read(source, swmr=source.swmr_mode if source.mode == "r" else False)
    path = pathlib.Path(source)
    if not path.is_file():
        raise SessionError(f"{path}: no such session file")
    try:
        f, swmr = h5py.File(path, "r"), False
    except OSError:
        try:                                     # consistency flags set: a writer has it
            f, swmr = h5py.File(path, "r", swmr=True), True
        except OSError as e:
            raise SessionError(f"{path}: cannot open the session: {e}") from e
    with f:
        return _read(f, swmr)


def _read(f: h5py.File, swmr: bool) -> GpsRecord:
    where = f.filename
    if not has_gps(f):
        raise SessionError(f"{where}: the session has no GPS record (no gps/ group)")
    try:
        cols = {}
        for t in L.GPS_TABLES:
            ds = {c.name: f[f"{t.group}/{c.name}"] for c in t.columns}
            if swmr:
                for d in ds.values():
                    d.refresh()
            n = min(d.shape[0] for d in ds.values())     # columns flush one after the other
            cols.update({k: d[:n] for k, d in ds.items()})
        align = GpsAlignment.from_dict(json.loads(_text(f[L.GPS_ALIGNMENT][()]) or "{}"))
        identity = json.loads(_text(f[L.GPS_IDENTITY][()]) or "{}")
        q = f[L.GPS_QUALITY][()]
    except (OSError, KeyError, RuntimeError, ValueError) as e:
        raise SessionError(f"{where}: corrupt session at gps/: {e}") from e
    statuses = np.array(L.GPS_LINE_STATUSES + ("?",))
    codes = np.minimum(cols["line_status"].astype(int), len(L.GPS_LINE_STATUSES))
    t_rx = cols["t_rx_s"]
    t_s = align.apply(t_rx) if align.method == "lower-envelope" else t_rx.copy()
    return GpsRecord(
        utc_s=cols["utc_s"], utc_sod_s=cols["utc_sod_s"], t_rx_s=t_rx, t_host_s=cols["t_host_s"],
        t_s=t_s, lat_deg=cols["lat_deg"], lon_deg=cols["lon_deg"], h_m=cols["h_m"],
        vel_ned_mps=cols["vel_ned_mps"], pdop=cols["pdop"], hdop=cols["hdop"],
        vdop=cols["vdop"], n_sats=cols["n_sats"], solution_type=cols["solution_type"],
        has_fix=cols["has_fix"].astype(bool), line_index=cols["line_index"],
        raw=cols["bytes"].tobytes(), line_offset=cols["line_offset"],
        line_nbytes=cols["line_nbytes"], line_t_host_s=cols["line_t_host_s"],
        line_status=statuses[codes], alignment=align,
        quality={k: int(v) for k, v in zip(L.GPS_QUALITY_FIELDS, q)}, identity=identity)


def _text(v) -> str:
    if isinstance(v, (bytes, np.bytes_)):
        return bytes(v).rstrip(b"\0").decode("utf-8", errors="replace")
    return str(v)


def alignment_from_columns(t_rx_s, t_host_s, line_nbytes=None, line_rate_bps: float | None = None,
                           bits_per_char: int = 10, line_delay=None) -> GpsAlignment:
    """The alignment a record supports: the lower envelope when host times exist, else the
    receiver's UTC alone. line_delay (labkit.instruments.gps_receivers.LineDelay) takes each
    epoch's first-line delay off before the fit; line_rate_bps is the older spelling of a
    line-rate delay (nbytes * bits_per_char / baud). The method is recorded in the alignment."""
    from labkit.session.gps_align import fit_lower_envelope, receiver_utc_only
    t_rx, t_host = np.asarray(t_rx_s, float), np.asarray(t_host_s, float)
    if not np.any(np.isfinite(t_host) & np.isfinite(t_rx)):
        return receiver_utc_only(int(np.sum(np.isfinite(t_rx))))
    transmit, how = 0.0, "line delay none"
    nb = np.zeros(t_rx.shape) if line_nbytes is None else np.asarray(line_nbytes, float)
    if line_delay is not None:
        transmit, how = line_delay.seconds(nb), f"line delay {line_delay.describe()}"
    elif line_rate_bps:
        transmit = nb * bits_per_char / float(line_rate_bps)
        how = f"line delay line-rate ({line_rate_bps:g} baud)"
    a = fit_lower_envelope(t_rx, t_host, transmit)
    return replace(a, note=f"{a.note}; {how}")


__all__ = ["GpsRecord", "read_gps", "has_gps", "create_gps_objects", "fix_columns", "fix_utc_s",
           "alignment_from_columns"]
