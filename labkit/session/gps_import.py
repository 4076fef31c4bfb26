"""`labkit import-gps FILE --into SESSION`: receiver downloads added to a closed session.

Two kinds of file:
- a sentence log: `$PASHR,POS` and/or NMEA lines as the receiver sent them (a memory download or
  a terminal capture). A line may start with the logging PC's time stamp before the '$' (ISO 8601
  date-time, local time reduced with --tz, or POSIX seconds); such stamps are host receive times.
- a table (CSV with a header row) of GPS week seconds; columns in CSV_COLUMNS.
Receiver times are reduced to UTC (GPS week seconds: leap seconds, 10-bit week rollover resolved
against the session's start), placed on the session's time base through its start_utc, and the
alignment is estimated from host stamps when the file has them (lower envelope).
"""
from __future__ import annotations

import csv
import io
import math
import pathlib
import re
from dataclasses import dataclass, field
from datetime import date, datetime, timezone

import h5py
import numpy as np

from labkit.core.errors import ConfigError, SessionError
from labkit.core.gpstime import full_week, local_to_utc, parse_tz, resolve_day, utc_from_gps
from labkit.instruments.gps_fix import EpochAssembler, GpsFix
from labkit.instruments.nmea_codec import FIX_KINDS, LineFramer, parse_line
from labkit.session import layout as L
from labkit.session.gps import (alignment_from_columns, create_gps_objects, fix_columns, has_gps,
                                json_bytes, start_posix, status_code)
from labkit.session.gps_align import GpsAlignment

NAN = float("nan")
# name -> (required, unit/meaning)
CSV_COLUMNS = {
    "week": (True, "GPS week number, full or 10-bit (resolved against the session's start)"),
    "sow_s": (True, "GPS seconds of week"),
    "lat_deg": (True, "WGS-84 latitude, degrees (empty: no fix this epoch)"),
    "lon_deg": (True, "WGS-84 longitude, degrees"),
    "h_m": (True, "ellipsoidal height, m"),
    "vel_n_mps": (False, "velocity north, m/s"),
    "vel_e_mps": (False, "velocity east, m/s"),
    "vel_d_mps": (False, "velocity down, m/s"),
    "pdop": (False, ""), "hdop": (False, ""), "vdop": (False, ""),
    "n_sats": (False, "satellites used"),
    "solution_type": (False, "0 autonomous, 1 differential, 2 float, 3 fixed"),
    "host_time": (False, "the logging PC's time of the row: ISO 8601 (local: --tz) or POSIX s"),
}
_STAMP = re.compile(rb"^\s*(\d{4}-\d{2}-\d{2}[T ][0-9:.]+(?:Z|[+-]\d{2}:?\d{2})?|\d+(?:\.\d+)?)"
                    rb"[\s,;]*$")


@dataclass
class GpsImportResult:
    session: pathlib.Path
    source: pathlib.Path
    format: str
    quality: dict
    alignment: GpsAlignment
    utc_first: str = ""
    utc_last: str = ""
    notes: list = field(default_factory=list)

    def summary(self) -> str:
        q = self.quality
        lines = [f"{self.source} -> {self.session} ({self.format})",
                 f"lines      {q['good_lines']} good, {q['bad_lines']} bad, "
                 f"{q['skipped_bytes']} bytes of garbage skipped",
                 f"epochs     {q['fixes']} with a fix, {q['no_fix']} without",
                 f"UTC        {self.utc_first or '-'} .. {self.utc_last or '-'}",
                 self.alignment.summary()]
        return "\n".join(lines + [f"lacking    {n}" for n in self.notes])


@dataclass
class _Parsed:
    pieces: list = field(default_factory=list)      # (raw bytes, status, t_host_utc)
    epochs: list = field(default_factory=list)      # (GpsFix, t_host_utc, line index, utc_s)
    quality: dict = field(default_factory=lambda: dict.fromkeys(L.GPS_QUALITY_FIELDS, 0))


def import_gps(path, session, *, fmt: str = "auto", tz: str | None = None,
               day: date | None = None, vertical_velocity_unit: str = "dm/s",
               line_rate_bps: float | None = None) -> GpsImportResult:
    """Parse `path`, add gps/ to `session` (closed; not one with a GPS record) and return what was
    done. fmt: 'auto', 'log' (sentences) or 'csv'. day: the UTC date of the first fix when the
    file has none (default: the session's start)."""
    path, session = pathlib.Path(path), pathlib.Path(session)
    if not path.is_file():
        raise SessionError(f"{path}: no such GPS file")
    tzinfo = parse_tz(tz) if tz is not None else None
    start = _check_session(session)
    data = path.read_bytes()
    if fmt == "auto":
        fmt = "csv" if _looks_csv(data) else "log"
    if fmt not in ("log", "csv"):
        raise SessionError(f"{path}: format must be 'auto', 'log' or 'csv', got {fmt!r}")
    if fmt == "csv":
        parsed = _parse_csv(path, data, tzinfo, start)
    else:
        parsed = _parse_log(path, data, tzinfo, vertical_velocity_unit, start, day)
    if not parsed.epochs:
        q = parsed.quality
        raise SessionError(f"{path}: no GPS epoch in {len(data)} bytes ({q['good_lines']} good "
                           f"lines, {q['bad_lines']} bad): not a receiver log or CSV of week "
                           "seconds")
    align = _store(session, path, fmt, parsed, start, line_rate_bps)
    utc = [e[3] for e in parsed.epochs if math.isfinite(e[3])]
    iso = (lambda t: datetime.fromtimestamp(t, timezone.utc).strftime("%Y-%m-%dT%H:%M:%S.%fZ")[:-4] + "Z")
    return GpsImportResult(session, path, fmt, parsed.quality, align,
                           iso(min(utc)) if utc else "", iso(max(utc)) if utc else "",
                           what_epochs_lack([e[0] for e in parsed.epochs]))


# (field, what it is, how the navigator goes without it)
_LACKS = (
    ("h_m", "height", "its vertical position row is not used"),
    ("hdop", "HDOP", "the navigator takes its dop_default"),
    ("vdop", "VDOP", "the navigator takes vdop_per_hdop x HDOP (no GSA or POS in the log)"),
    ("pdop", "PDOP", "the PDOP gate uses the navigator's PDOP from HDOP and VDOP"),
    ("vel_h", "horizontal velocity", "no velocity update (no RMC, VTG or POS)"),
    ("vel_d", "vertical velocity", "its vertical velocity row is not used (RMC and VTG have "
              "none; only $PASHR,POS does)"),
    ("n_sats", "satellite count", "changes of the satellite set are seen by the DOPs only"),
)


def what_epochs_lack(fixes) -> list[str]:
    """One line per field some epochs with a fix lack: how many, and what the navigator does."""
    have = [f for f in fixes if f.has_fix]
    if not have:
        return []
    def missing(f, key):
        if key == "vel_h":
            return not all(math.isfinite(v) for v in f.vel_ned_mps[:2])
        if key == "vel_d":
            return not math.isfinite(f.vel_ned_mps[2])
        if key == "n_sats":
            return f.n_sats < 0
        return not math.isfinite(getattr(f, key))
    out = []
    for key, what, how in _LACKS:
        n = sum(missing(f, key) for f in have)
        if n:
            out.append(f"{n} of {len(have)} epochs with a fix lack {what}: {how}")
    return out


# ---------------------------------------------------------------- session side

def _check_session(session: pathlib.Path) -> float:
    from labkit.session.store import SessionStore
    from labkit.session.superblock import clear_flags
    r = SessionStore.open(session, results=False)
    if r.status == L.RUNNING:
        raise SessionError(f"{session}: the run is still being recorded; import GPS after it "
                           "closes")
    if r.flags_set:
        clear_flags(session)
    try:
        with h5py.File(session, "r") as f:
            if has_gps(f) and (f["gps/fix/utc_s"].shape[0] or f["gps/raw/line_offset"].shape[0]):
                raise SessionError(f"{session}: already has a GPS record "
                                   f"({f['gps/fix/utc_s'].shape[0]} epochs, "
                                   f"{f['gps/raw/line_offset'].shape[0]} lines); not overwriting")
            return start_posix(f)
    except OSError as e:
        raise SessionError(f"{session}: cannot open the session: {e}") from e


def _store(session, source, fmt, parsed: _Parsed, start: float, line_rate_bps) -> GpsAlignment:
    from labkit.session.writer import _Columns
    t_host_rel = lambda t: t - start if math.isfinite(t) else NAN       # noqa: E731
    rows = [fix_columns(fx, utc_s=utc, start_posix_s=start, t_host_s=t_host_rel(th),
                        line_index=li) for fx, th, li, utc in parsed.epochs]
    cols = {k: np.concatenate([np.asarray(r[k]) for r in rows]) for k in rows[0]}
    nbytes = np.array([len(parsed.pieces[li][0]) if li >= 0 else 0
                       for _, _, li, _ in parsed.epochs], float)
    align = alignment_from_columns(cols["t_rx_s"], cols["t_host_s"], nbytes, line_rate_bps)
    raw = b"".join(p[0] for p in parsed.pieces)
    offsets = np.cumsum([0] + [len(p[0]) for p in parsed.pieces[:-1]])
    from labkit.session.rewrite import rewritten
    try:
        with rewritten(session, "the GPS record", adds_bytes=len(raw) + 200 * len(rows)) as f:
            if not has_gps(f):
                if L.GPS_GROUP in f:
                    del f[L.GPS_GROUP]            # a partial group: never written to
                create_gps_objects(f)
            tables = {t: _Columns(f, t) for t in (*L.GPS_TABLES, L.EVENTS)}
            for t, c in tables.items():          # append after what the file holds
                c.n_file = f[f"{t.group}/{t.columns[0].name}"].shape[0]
            tables[L.GPS_RAW_BYTES].append({"bytes": np.frombuffer(raw, np.uint8)})
            tables[L.GPS_LINES].append({
                "line_offset": offsets, "line_nbytes": [len(p[0]) for p in parsed.pieces],
                "line_t_host_s": [t_host_rel(p[2]) for p in parsed.pieces],
                "line_status": [status_code(p[1]) for p in parsed.pieces]})
            tables[L.GPS_FIXES].append(cols)
            q = parsed.quality
            tables[L.EVENTS].append({"t_s": [0.0], "level": [b"info"], "message": [L.fit_text(
                f"imported GPS from {source.name} ({fmt}): {q['fixes']} fixes, "
                f"{q['no_fix']} without, {q['bad_lines']} bad lines; {align.method}",
                L.MESSAGE_LEN)]})
            for t in tables.values():
                t.write()
            f[L.GPS_QUALITY][()] = np.array([q[k] for k in L.GPS_QUALITY_FIELDS], dtype="i8")
            f[L.GPS_ALIGNMENT][()] = json_bytes(align.to_dict(), L.GPS_ALIGNMENT)
            f[L.GPS_IDENTITY][()] = json_bytes({"source": str(source.resolve()), "format": fmt},
                                               L.GPS_IDENTITY)
    except OSError as e:
        raise SessionError(f"{session}: cannot add the GPS record: {e}") from e
    return align


# ---------------------------------------------------------------- sentence logs

def _looks_csv(data: bytes) -> bool:
    for line in data.splitlines():
        if line.strip():
            return b"$" not in line and b"week" in line.lower()
    return False


def _host_time(stamp: bytes, file, line_no, tzinfo) -> float:
    text = stamp.decode("ascii").strip().rstrip(",;").strip()
    if re.fullmatch(r"\d+(\.\d+)?", text):
        return float(text)                    # POSIX seconds: already UTC
    try:
        t = datetime.fromisoformat(text.replace("Z", "+00:00"))
    except ValueError:
        raise ConfigError(str(file), line_no, "host time", f"{text!r} is not ISO 8601") from None
    if t.tzinfo is None:
        if tzinfo is None:
            raise ConfigError(str(file), line_no, "host time",
                              f"{text!r} has no zone: give the PC clock's with --tz "
                              "(e.g. America/Sao_Paulo or -03:00)")
        t = local_to_utc(t, tzinfo)
    return t.timestamp()


def _parse_log(file, data: bytes, tzinfo, vunit, start: float, day: date | None) -> _Parsed:
    kinds = set()
    for raw in data.splitlines():                  # first pass: which fix sentences come
        i = raw.find(b"$")
        if i >= 0:
            s = parse_line(raw[i:])
            if s.good and s.kind in FIX_KINDS:
                kinds.add(s.kind)
    out, framer = _Parsed(), LineFramer()
    asm = EpochAssembler(tuple(sorted(kinds)) or ("POS",), vunit)
    q = out.quality
    state = {"near": None if day is None else
             datetime(day.year, day.month, day.day, tzinfo=timezone.utc).timestamp() + 43200.0,
             "start": start}

    def take(pieces, t_host):
        for p in pieces:
            status = {"garbage": "garbage", "partial": "partial"}.get(p.kind, "")
            epochs = []
            if not status:
                s = parse_line(p.raw)
                status = s.status
                if s.good and s.kind in FIX_KINDS:
                    try:
                        epochs = asm.feed(s, t_host, len(out.pieces))
                    except (ValueError, IndexError):
                        status = "malformed"
            if status == "garbage":
                q["skipped_bytes"] += len(p.raw)
            elif status == "good":
                q["good_lines"] += 1
            else:
                q["bad_lines"] += 1
            out.pieces.append((p.raw, status, t_host))
            for e in epochs:
                _add_epoch(out, e, state)

    lines = data.splitlines(keepends=True)
    for n, raw in enumerate(lines, 1):
        i = raw.find(b"$")
        t_host = NAN
        if i > 0 and _STAMP.match(raw[:i]):
            t_host = _host_time(raw[:i], file, n, tzinfo)
            raw = raw[i:]
        take(framer.feed(raw), t_host)
    take(framer.flush(), NAN)
    for e in asm.flush():
        _add_epoch(out, e, state)
    return out


def _add_epoch(out: _Parsed, e, state: dict) -> None:
    fx: GpsFix = e.fix
    utc = NAN
    if math.isfinite(fx.utc_sod_s):
        if fx.utc_date is not None:
            utc = datetime(fx.utc_date.year, fx.utc_date.month, fx.utc_date.day,
                           tzinfo=timezone.utc).timestamp() + fx.utc_sod_s
        else:
            near = e.t_rx_s if math.isfinite(e.t_rx_s) else (state["near"] or state["start"])
            utc = float(resolve_day(fx.utc_sod_s, near))
        state["near"] = utc                      # the next undated fix follows this one
    out.quality["fixes" if fx.has_fix else "no_fix"] += 1
    out.epochs.append((fx, e.t_rx_s, e.first_line_index, utc))


# ---------------------------------------------------------------- CSV of week seconds

def _parse_csv(file, data: bytes, tzinfo, start: float) -> _Parsed:
    text = data.decode("utf-8", errors="replace")
    reader = csv.reader(io.StringIO(text))
    out = _Parsed()
    header, header_line = None, 0
    raw_lines = text.splitlines(keepends=True)
    ref = datetime.fromtimestamp(start, timezone.utc)
    for row in reader:
        n = reader.line_num
        raw = raw_lines[n - 1].encode("utf-8") if n - 1 < len(raw_lines) else b""
        if not any(c.strip() for c in row) or row[0].lstrip().startswith("#"):
            out.pieces.append((raw, "garbage", NAN))
            out.quality["skipped_bytes"] += len(raw)
            continue
        if header is None:
            header, header_line = [c.strip() for c in row], n
            unknown = [c for c in header if c not in CSV_COLUMNS]
            if unknown:
                raise ConfigError(str(file), n, unknown[0],
                                  f"unknown column (columns: {', '.join(CSV_COLUMNS)})")
            missing = [c for c, (req, _) in CSV_COLUMNS.items() if req and c not in header]
            if missing:
                raise ConfigError(str(file), n, missing[0], "required column missing")
            out.pieces.append((raw, "good", NAN))
            out.quality["good_lines"] += 1
            continue
        if len(row) != len(header):
            raise ConfigError(str(file), n, "", f"{len(row)} values, the header (line "
                              f"{header_line}) names {len(header)}")
        v = dict(zip(header, (c.strip() for c in row)))
        num = {k: _csv_number(file, n, k, v.get(k, "")) for k in CSV_COLUMNS if k != "host_time"}
        if not (math.isfinite(num["week"]) and math.isfinite(num["sow_s"])):
            raise ConfigError(str(file), n, "week" if not math.isfinite(num["week"]) else "sow_s",
                              "empty: every row needs its GPS time")
        week = int(full_week(int(num["week"]), ref))
        u = utc_from_gps(week, num["sow_s"])
        has_fix = all(math.isfinite(num[k]) for k in ("lat_deg", "lon_deg", "h_m"))
        fx = GpsFix(float(u.sod_s), None, num["lat_deg"], num["lon_deg"], num["h_m"],
                    (num["vel_n_mps"], num["vel_e_mps"], num["vel_d_mps"]), num["pdop"],
                    num["hdop"], num["vdop"], int(num["n_sats"]) if math.isfinite(num["n_sats"])
                    else -1, int(num["solution_type"]) if math.isfinite(num["solution_type"])
                    else -1, has_fix, ("CSV",))
        t_host = _host_time(v["host_time"].encode(), file, n, tzinfo) if v.get("host_time") else NAN
        out.quality["good_lines"] += 1
        out.quality["fixes" if has_fix else "no_fix"] += 1
        out.pieces.append((raw, "good", t_host))
        out.epochs.append((fx, t_host, len(out.pieces) - 1, float(u.posix_s)))
    return out


def _csv_number(file, line: int, column: str, text: str) -> float:
    if not text:
        return NAN
    try:
        x = float(text)
    except ValueError:
        raise ConfigError(str(file), line, column, f"{text!r} is not a number") from None
    if not math.isfinite(x):
        raise ConfigError(str(file), line, column, f"{text!r} is not a finite number")
    return x


__all__ = ["import_gps", "GpsImportResult", "CSV_COLUMNS"]
