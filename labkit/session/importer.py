"""Build a session from a raw IMU400CD byte capture made outside labkit (`labkit import`).

A capture has no host receive times, so the nominal rate stands in for them: the k-th decoded
packet was "received" at k / rate_hz, and the clock model fitted to the unit's counter against
those times gives the sample times (a lost packet then shows as a gap, not a shift). The table is taken as held
at `table_position_deg` turning at `table_rate_dps` for the whole record: one segment covers it
and no telemetry is written. A field capture (table=False: the IMU in a car) has no table and no
segment; its start time is the operator's (start_utc) or the file's.
"""
from __future__ import annotations

import hashlib
import math
import pathlib
import traceback as tb
from datetime import datetime, timedelta, timezone

import numpy as np
import yaml

from labkit.core.errors import SessionError
from labkit.instruments.imu400_codec import (ImuUnit, StreamDecoder, extend_counter,
                                             fit_clock_model)
from labkit.session.writer import SessionWriter

_BLOCK_BYTES = 1 << 16
_NO_STATION = "# no station snapshot: imported capture\n"


def import_raw(raw_path, out_dir, *, rate_hz: float, mode: str, table_position_deg=(0.0, 0.0, 0.0),
               table_rate_dps=(0.0, 0.0, 0.0), label: str = "imported", imu_serial: int | None = None,
               mounting_id: str = "import", start_utc: datetime | None = None,
               unit: ImuUnit | None = None, station_yaml: str | None = None,
               block_bytes: int = _BLOCK_BYTES, table: bool = True) -> pathlib.Path:
    """Decode `raw_path` block by block into a new session under out_dir; returns its path.

    start_utc defaults to the capture file's modification time. table angles and rates are in
    (outer, middle, inner) order."""
    raw_path = pathlib.Path(raw_path)
    if not raw_path.is_file():
        raise SessionError(f"{raw_path}: no such raw capture file")
    if mode not in ("continuous", "polled"):
        raise SessionError(f"{raw_path}: import mode must be 'continuous' or 'polled', got {mode!r}")
    if not (isinstance(rate_hz, (int, float)) and math.isfinite(rate_hz) and rate_hz > 0):
        raise SessionError(f"{raw_path}: import rate must be a positive number of Hz, got {rate_hz!r}")
    position = _triple(table_position_deg, "table_position_deg")
    rate = _triple(table_rate_dps, "table_rate_dps")
    if start_utc is not None and start_utc.tzinfo is None:
        raise SessionError(f"{raw_path}: the start time must carry a time zone (UTC)")
    unit = unit or ImuUnit()
    size = raw_path.stat().st_size
    start_source = "operator" if start_utc is not None else "file modification time"
    if start_utc is None:
        start_utc = datetime.fromtimestamp(raw_path.stat().st_mtime, timezone.utc)
    params = {"source": str(raw_path.resolve()), "bytes": size, "sha256": _sha256(raw_path),
              "rate_hz": float(rate_hz), "mode": mode, "label": label,
              "table": bool(table), "start_utc_source": start_source,
              "table_position_deg": list(position) if table else None,
              "table_rate_dps": list(rate) if table else None,
              "time_basis": "nominal rate: t_s = k / rate_hz; no host times",
              "unit": unit.to_dict()}
    meta = {"stream_mode": mode, "nominal_rate_hz": float(rate_hz), "simulated": False,
            "imported": params}
    w = SessionWriter.create(
        out_dir, start_utc=start_utc,
        procedure_name=f"import_{rate_hz:g}hz" if table else f"import_field_{rate_hz:g}hz",
        imu_serial=imu_serial,
        mounting_id=mounting_id, metadata=meta,
        procedure_text=yaml.safe_dump({"import": params}, sort_keys=False),
        station_yaml=station_yaml if station_yaml is not None else _NO_STATION,
        flush_interval_s=1.0, background_flush=False)
    try:
        n, exts = _decode_into(w, raw_path, unit, float(rate_hz), block_bytes)
        if n == 0:
            raise SessionError(f"{raw_path}: no valid IMU400 packets in {size} bytes")
        t_end_s = (n - 1) / rate_hz
        if table:
            kind = "static" if not any(rate) else "rate"
            w.add_segment(label, kind, 0, 0.0, t_end_s, attitude_deg=position, rate_dps=rate)
        c = np.concatenate(exts)
        if np.ptp(c) > 0:
            model = fit_clock_model(c, np.arange(n) / rate_hz).to_dict()
            model["basis"] = "nominal rate (no host times in a capture)"
            model["applied_to_t_s"] = bool(model["tick_s"] > 0)
            w.set_clock_model(model)
        w.add_event(0.0, "info", f"imported {size} bytes from {raw_path.name}: {n} packets")
        w.close("completed", f"imported from {raw_path}",
                end_utc=start_utc + timedelta(seconds=t_end_s))   # the record's span, not the import's
    except BaseException as e:
        w.close("failed", f"import stopped: {e}", tb.format_exc())
        if isinstance(e, SessionError):
            w.path.unlink(missing_ok=True)   # nothing usable was in the capture
        raise
    return w.path


def _decode_into(w: SessionWriter, raw_path: pathlib.Path, unit: ImuUnit, rate_hz: float,
                 block_bytes: int) -> tuple[int, list]:
    dec = StreamDecoder(unit)
    n, exts, last = 0, [], None
    with open(raw_path, "rb") as f:
        while True:
            block = f.read(block_bytes)
            if block:
                w.append_raw(block, math.nan)
            s = dec.feed(block) if block else dec.flush()
            if len(s):
                t = (n + np.arange(len(s))) / rate_hz
                ext = extend_counter(s.counter, last)
                last = int(ext[-1])
                exts.append(ext)
                w.append_imu(t, s.counter, ext, s.rate_dps, s.accel_mps2, s.temp_c)
                n += len(s)
            st = dec.stats
            w.set_quality(st.good_packets, st.bad_packets, st.skipped_bytes)
            if not block:
                return n, exts


def _triple(v, name: str) -> tuple:
    try:
        t = tuple(float(x) for x in v)
    except (TypeError, ValueError):
        t = ()
    if len(t) != 3:
        raise SessionError(f"{name} needs three numbers (outer, middle, inner), got {v!r}")
    return t


def _sha256(path: pathlib.Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()

