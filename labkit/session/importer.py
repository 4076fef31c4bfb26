"""Build a session from a raw IMU400CD byte capture made outside labkit (`labkit import`).

A capture has no host receive times, so the nominal rate stands in for them: the k-th decoded
packet was "received" at k / rate_hz, and the clock model fitted to the unit's counter against
those times gives the sample times (a lost packet then shows as a gap, not a shift). The table
is taken as held at `table_position_deg` turning at `table_rate_dps` for the whole record: one
segment covers it and no telemetry is written. A field capture (table=False: the IMU in a car)
has no table and no segment; its start time is the operator's (start_utc) or the file's.

Nothing in a capture says whether the unit streamed or was polled, and that decides the noise the
calibration must assume (a polled sample carries the native stream's noise), so the mode has no
default: the operator gives it, or a sidecar beside the capture does (`capture_settings`). A
station (`station=`) gives the site, the unit's scaling by serial number and the serial itself
when the station names one; without it the capture is taken at LABSIM with default scaling.
"""
from __future__ import annotations

import hashlib
import math
import pathlib
import traceback as tb
from datetime import datetime, timedelta, timezone

from typing import Annotated, Literal

import numpy as np
import yaml
from pydantic import BaseModel, ConfigDict, Field

from labkit.core import yamlsrc
from labkit.core.errors import SessionError
from labkit.instruments.imu400_clock import CounterUnwrapper
from labkit.instruments.imu400_codec import ImuUnit, StreamDecoder, fit_clock_model
from labkit.session.writer import SessionWriter

_BLOCK_BYTES = 1 << 16
NATIVE_RATE_HZ = 133.0              # the unit's continuous rate (data sheet) without a station
CONTINUOUS_RATE_TOLERANCE = 0.02    # a continuous capture's rate within 2 % of the native one
_NO_STATION = "# no station snapshot: imported capture\n"


def import_raw(raw_path, out_dir, *, rate_hz: float, mode: str, table_position_deg=(0.0, 0.0, 0.0),
               table_rate_dps=(0.0, 0.0, 0.0), label: str = "imported", imu_serial: int | None = None,
               mounting_id: str = "import", start_utc: datetime | None = None,
               unit: ImuUnit | None = None, station_yaml: str | None = None,
               block_bytes: int = _BLOCK_BYTES, table: bool = True, station=None,
               sources: dict | None = None) -> pathlib.Path:
    """Decode `raw_path` block by block into a new session under out_dir; returns its path.

    start_utc defaults to the capture file's modification time. table angles and rates are in
    (outer, middle, inner) order. station (labkit.core.station.Station): its snapshot goes into
    the session (site, native rate, mounting uncertainty, pass limits), its units entry for the
    serial scales the counts, and its expected_serial stands in for a missing imu_serial.
    sources: where each setting came from (recorded in the session)."""
    raw_path = pathlib.Path(raw_path)
    if station is not None:
        if imu_serial is None:
            imu_serial = station.imu.expected_serial
        unit = unit or station.imu_unit(imu_serial)
        station_yaml = station_yaml if station_yaml is not None else station.snapshot_yaml()
    if not raw_path.is_file():
        raise SessionError(f"{raw_path}: no such raw capture file")
    if mode not in ("continuous", "polled"):
        raise SessionError(f"{raw_path}: import mode must be 'continuous' or 'polled', got {mode!r}")
    if not (isinstance(rate_hz, (int, float)) and math.isfinite(rate_hz) and rate_hz > 0):
        raise SessionError(f"{raw_path}: import rate must be a positive number of Hz, got {rate_hz!r}")
    native = float(station.imu.native_rate_hz) if station is not None else NATIVE_RATE_HZ
    if mode == "continuous" and abs(rate_hz / native - 1.0) > CONTINUOUS_RATE_TOLERANCE:
        raise SessionError(
            f"{raw_path}: --mode continuous at {rate_hz:g} Hz: the unit streams continuously only "
            f"at its native {native:g} Hz ({'the station' if station is not None else 'the data sheet'}"
            f"'s native_rate_hz); a capture at {rate_hz:g} Hz was polled: --mode polled "
            f"--rate-hz {rate_hz:g} (each polled sample carries the native stream's noise; taken "
            f"as continuous its sigmas would come out {math.sqrt(rate_hz / native):.2f}x too small)")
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
              "unit": unit.to_dict(),
              "station": (station.source_path or "built-in default") if station is not None
              else None, "sources": dict(sources or {})}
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
        n, exts = _decode_into(w, raw_path, unit, float(rate_hz), block_bytes,
                               mode == "continuous")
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
                 block_bytes: int, continuous: bool) -> tuple[int, list]:
    """Decode block by block; the counter is extended from the byte gaps (continuous) and the
    nominal rate (labkit.instruments.imu400_clock): a capture has no receive times."""
    dec = StreamDecoder(unit)
    unwrap = CounterUnwrapper(1.0 / rate_hz, continuous=continuous,
                              rollover=getattr(unit, "counter_rollover", 1 << 16),
                              tick_s=getattr(unit, "counter_tick_s", None))
    n, exts = 0, []
    with open(raw_path, "rb") as f:
        while True:
            block = f.read(block_bytes)
            if block:
                w.append_raw(block, math.nan)
            s = dec.feed(block) if block else dec.flush()
            if len(s):
                t = (n + np.arange(len(s))) / rate_hz
                ext, _ = unwrap.extend(s.counter, None, dec.last_offsets)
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



# --- the capture's sidecar ------------------------------------------------------------------
SIDECAR_SUFFIX = ".yaml"        # capture.bin -> capture.bin.yaml


class CaptureSidecar(BaseModel):
    """What the person who made a capture wrote down about it, beside it as <capture>.yaml."""

    model_config = ConfigDict(extra="forbid", strict=True, allow_inf_nan=False)

    mode: Literal["continuous", "polled"] | None = None
    rate_hz: Annotated[float, Field(gt=0, le=1000)] | None = None
    serial: Annotated[int, Field(ge=0, lt=2**32)] | None = None
    station: str | None = None               # path, relative to the sidecar
    mounting: Annotated[str, Field(min_length=1, max_length=64)] | None = None
    label: Annotated[str, Field(pattern=r"^[A-Za-z0-9_.-]+$", max_length=64)] | None = None
    table_position_deg: Annotated[list[float], Field(min_length=3, max_length=3)] | None = None
    table_rate_dps: Annotated[list[float], Field(min_length=3, max_length=3)] | None = None
    start_utc: str | None = None


def sidecar_path(raw_path) -> pathlib.Path:
    p = pathlib.Path(raw_path)
    return p.with_name(p.name + SIDECAR_SUFFIX)


def read_sidecar(raw_path):
    """(the sidecar's settings, only those it gives; its LoadedYaml), or ({}, None)."""
    path = sidecar_path(raw_path)
    if not path.is_file():
        return {}, None
    loaded = yamlsrc.load_mapping(yamlsrc.load_yaml(path), "capture sidecar")
    model = yamlsrc.validate(CaptureSidecar, loaded)
    values = model.model_dump(exclude_none=True)
    if "station" in values:
        values["station"] = str((path.parent / values["station"]).resolve())
    return values, loaded


def capture_settings(raw_path, given: dict) -> tuple[dict, dict]:
    """Merge the operator's settings (`given`, None for not given) with the sidecar's: each
    from whichever gives it; both giving different values is an error naming both. Returns
    (settings, source of each). `mode` must come from one of them."""
    side, loaded = read_sidecar(raw_path)
    name = sidecar_path(raw_path).name
    out, sources = {}, {}
    for key in sorted(set(given) | set(side)):
        g, s = given.get(key), side.get(key)
        if g is not None and s is not None and _differs(g, s):
            raise loaded.error((key,), f"the sidecar says {s!r}, the command line {g!r}; "
                                       "give it in one place")
        if g is not None:
            out[key], sources[key] = g, "command line"
        elif s is not None:
            out[key], sources[key] = s, f"sidecar {name}"
    if out.get("mode") is None:
        raise SessionError(
            f"{raw_path}: say how the capture was taken, --mode continuous or --mode polled (or "
            f"`mode:` in {sidecar_path(raw_path).name}): nothing in the bytes tells, and a "
            "polled capture calibrated as continuous gets a sigma 0.4x too small")
    return out, sources


def _differs(a, b) -> bool:
    if isinstance(a, (list, tuple)) or isinstance(b, (list, tuple)):
        return [float(x) for x in a] != [float(x) for x in b]
    if isinstance(a, float) or isinstance(b, float):
        return float(a) != float(b)
    return a != b
