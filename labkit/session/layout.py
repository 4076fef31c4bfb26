"""Names, dtypes and units of a session file: the single source that the writer, the reader and
docs/session-format.md agree on.

Every object is created before SWMR starts (SWMR forbids new objects and attribute changes), so
everything that changes during a run lives in datasets: resizable chunked columns for records,
fixed-size datasets for status, identity, quality and the clock model.
"""
from __future__ import annotations

import pathlib
from dataclasses import dataclass

from labkit.core.axes import AXES  # noqa: F401  (column order of every per-axis dataset)
from labkit.core.status import END_STATUSES as END_STATUS_WORDS
from labkit.core.status import EndStatus

FORMAT_NAME = "labkit-session"
FORMAT_VERSION = "2.1"           # major.minor; a reader accepts any minor of its own major
READABLE_MAJORS = ("1", "2")      # 1.x stored a rewritten imu/t_s; 2.x derives it on reading
# 2.1 adds imu/time_flag and stores large calibration documents as datasets (calibration/)

# End status written by SessionWriter.close() (labkit.core.status.EndStatus); 'running' is
# written at creation, 'unclosed' is the reader's word for a file whose writer never closed it.
RUNNING = EndStatus.RUNNING.value
END_STATUSES = tuple(s.value for s in END_STATUS_WORDS)
STATUSES = (RUNNING, *END_STATUSES)
UNCLOSED = EndStatus.UNCLOSED.value

SEGMENT_KINDS = ("static", "rate", "warmup", "move", "settle", "other", "parked", "drive")
EVENT_LEVELS = ("debug", "info", "warning", "error")
STREAM_MODES = ("continuous", "polled", "none")   # none: a run that does not use the IMU

# Fixed-length text (bytes, UTF-8). Longer text is cut on a character boundary; the cut is marked.
LABEL_LEN = 64
KIND_LEN = 16
LEVEL_LEN = 8
MESSAGE_LEN = 512
STATUS_LEN = 32
IDENTITY_LEN = 4096
CLOCK_LEN = 4096
END_LEN = 65536                  # status, reason, traceback, end_utc as JSON


@dataclass(frozen=True)
class Column:
    name: str
    dtype: str
    width: int | None            # None: shape (N,); k: shape (N, k)
    unit: str
    doc: str


@dataclass(frozen=True)
class Table:
    group: str
    chunk_rows: int
    columns: tuple
    doc: str

    def column(self, name: str) -> Column:
        return next(c for c in self.columns if c.name == name)


RAW_BYTES = Table("raw", 16384, (
    Column("bytes", "u1", None, "", "IMU serial stream exactly as received, garbage included"),
), "raw IMU byte stream")

RAW_CHUNKS = Table("raw", 1024, (
    Column("chunk_offset", "u8", None, "byte", "offset of the chunk in raw/bytes"),
    Column("chunk_nbytes", "u4", None, "byte", "length of the chunk"),
    Column("chunk_t_host_s", "f8", None, "s", "host receive time of the chunk, run clock"),
), "one row per read from the serial port")

IMU = Table("imu", 1024, (
    Column("t_host_s", "f8", None, "s", "host receive time, run clock (back-dated at the nominal "
                                         "interval within one read)"),
    Column("counter", "u2", None, "tick", "the unit's free-running 16-bit time field"),
    Column("counter_ext", "i8", None, "tick", "the counter extended past its wraps; sample time "
                                              "t_s = offset + tick * counter_ext (imu/clock_model)"),
    Column("rate_dps", "f8", 3, "deg/s", "gyro x, y, z (roll, pitch, yaw rate)"),
    Column("accel_mps2", "f8", 3, "m/s^2", "specific force x, y, z"),
    Column("temp_c", "f8", None, "degC", "temperature sensor"),
    Column("time_flag", "u1", None, "", "how the read holding the sample was unwrapped: "
                                         "index into TIME_FLAGS (attribute 'flags')"),
), "decoded IMU samples, one row per good packet")
# imu/time_flag: 0 the bytes, the nominal rate and the receive time agree; 1 several whole-wrap
# counts fitted the receive time and the bytes and nominal rate chose; 2 the receive time
# overruled them. Absent in sessions of format 2.0 (read as 0).
TIME_FLAGS = ("evidence agrees", "nominal rate chose among the wrap counts the receive time "
              "allows", "receive time overruled the bytes and the nominal rate")
OPTIONAL_COLUMNS = ("imu/time_flag",)

TELEMETRY = Table("table", 1024, (
    Column("t_s", "f8", None, "s", "read time, run clock"),
    Column("position_deg", "f8", 3, "deg", "outer, middle, inner axis position"),
    Column("rate_dps", "f8", 3, "deg/s", "outer, middle, inner axis rate"),
), "rate-table telemetry")

SEGMENTS = Table("segments", 64, (
    Column("label", f"S{LABEL_LEN}", None, "", "segment label (unique within a run by convention)"),
    Column("kind", f"S{KIND_LEN}", None, "", "one of SEGMENT_KINDS"),
    Column("step_index", "i4", None, "", "index of the procedure step (-1: none)"),
    Column("t_start_s", "f8", None, "s", "start, run clock"),
    Column("t_end_s", "f8", None, "s", "end, run clock (NaN while the segment is open)"),
    Column("attitude_deg", "f8", 3, "deg", "outer, middle, inner table angle at t_start_s"),
    Column("rate_dps", "f8", 3, "deg/s", "outer, middle, inner commanded axis rate"),
), "stretches of record with a known reference motion")

EVENTS = Table("events", 256, (
    Column("t_s", "f8", None, "s", "event time, run clock"),
    Column("level", f"S{LEVEL_LEN}", None, "", "one of EVENT_LEVELS"),
    Column("message", f"S{MESSAGE_LEN}", None, "", "UTF-8 text"),
), "event log")

TABLES = (RAW_BYTES, RAW_CHUNKS, IMU, TELEMETRY, SEGMENTS, EVENTS)

# Fixed-size datasets rewritten in place during the run.
META_GROUP = "meta"
PROCEDURE_TEXT = "meta/procedure_text"    # scalar fixed-length UTF-8, written before SWMR
STATION_YAML = "meta/station_yaml"        # scalar fixed-length UTF-8, written before SWMR
STATUS = "run/status"                     # scalar S32
END = "run/end"                           # scalar S65536: JSON {status, reason, traceback, end_utc}
IDENTITY = "run/identity"                 # scalar S4096: JSON {imu_serial, imu_firmware, table_idn}
HEARTBEAT = "run/heartbeat"               # float64 (2,): UTC seconds of the last flush, flush count
QUALITY = "imu/quality"                   # int64 (3,): good packets, bad packets, skipped bytes
QUALITY_FIELDS = ("good_packets", "bad_packets", "skipped_bytes")
CLOCK_MODEL = "imu/clock_model"           # scalar S4096: JSON {tick_s, offset_s, residual_rms_s, ...}
TIMING = "imu/timing"                     # scalar S4096: JSON {samples, backward, duplicates, gaps, ...}
TIMING_LEN = 4096
CALIBRATION_GROUP = "calibration"         # filled after the run, outside SWMR

# Root attributes, all written before SWMR starts.
ROOT_ATTRS = (
    "format", "format_version", "run_id", "created_utc", "start_utc", "procedure_name",
    "imu_serial", "mounting_id", "labkit_version", "operator", "simulated", "stream_mode",
    "nominal_rate_hz", "host", "pid", "flush_interval_s", "metadata_json",
)
NO_SERIAL = -1                            # imu_serial attribute when the serial is unknown


def fit_text(text: str, n_bytes: int) -> bytes:
    """UTF-8 bytes of `text` cut to n_bytes on a character boundary; a cut ends in '...'."""
    raw = text.encode("utf-8")
    if len(raw) <= n_bytes:
        return raw
    cut = raw[: n_bytes - 3].decode("utf-8", errors="ignore").encode("utf-8")
    return cut + b"..."


# --- GPS receiver (gps/): created only for a run or import that has one (gps=True) ----------
GPS_GROUP = "gps"
GPS_LINE_STATUSES = ("good", "bad-checksum", "malformed", "garbage", "partial")
GPS_QUALITY_FIELDS = ("good_lines", "bad_lines", "skipped_bytes", "fixes", "no_fix")

GPS_RAW_BYTES = Table("gps/raw", 4096, (
    Column("bytes", "u1", None, "", "receiver serial stream exactly as received, garbage included"),
), "raw GPS byte stream")

GPS_LINES = Table("gps/raw", 1024, (
    Column("line_offset", "u8", None, "byte", "offset of the piece in gps/raw/bytes"),
    Column("line_nbytes", "u4", None, "byte", "length of the piece"),
    Column("line_t_host_s", "f8", None, "s", "host receive time of its last byte, run clock "
           "(NaN: not known, an import without host times)"),
    Column("line_status", "u1", None, "", "index into GPS_LINE_STATUSES (attribute 'statuses')"),
), "one row per line, garbage run or cut line: together they cover every byte")

GPS_FIXES = Table("gps/fix", 256, (
    Column("utc_s", "f8", None, "s", "receiver UTC of the fix, POSIX seconds (NaN: no time)"),
    Column("utc_sod_s", "f8", None, "s", "receiver UTC seconds of the day as sent"),
    Column("t_rx_s", "f8", None, "s", "receiver time on the session base: utc_s - start_utc"),
    Column("t_host_s", "f8", None, "s", "host receive time of the epoch's first line, run clock"),
    Column("lat_deg", "f8", None, "deg", "WGS-84 latitude of the antenna"),
    Column("lon_deg", "f8", None, "deg", "WGS-84 longitude"),
    Column("h_m", "f8", None, "m", "ellipsoidal height"),
    Column("vel_ned_mps", "f8", 3, "m/s", "velocity north, east, down (down NaN: not sent)"),
    Column("pdop", "f8", None, "", "position dilution of precision"),
    Column("hdop", "f8", None, "", "horizontal dilution of precision"),
    Column("vdop", "f8", None, "", "vertical dilution of precision"),
    Column("n_sats", "i2", None, "", "satellites used (-1: not sent)"),
    Column("solution_type", "i1", None, "", "0 autonomous, 1 differential, 2 float, 3 fixed, -1"),
    Column("has_fix", "u1", None, "", "1: a position was computed; 0: an epoch without one"),
    Column("line_index", "i8", None, "", "row in gps/raw of the epoch's first line (-1: none)"),
), "decoded receiver epochs, one row each, fixes and no-fix epochs alike")

GPS_TABLES = (GPS_RAW_BYTES, GPS_LINES, GPS_FIXES)
GPS_ALIGNMENT = "gps/alignment"   # scalar S4096: JSON {method, offset_s, drift, uncertainty_s, ...}
GPS_QUALITY = "gps/quality"       # int64 (5,): GPS_QUALITY_FIELDS
GPS_IDENTITY = "gps/identity"     # scalar S4096: JSON {kind, model, firmware, details}


SIDECAR_DIR = ".labkit"       # next to the sessions: simulator logs, guardian and end records


def sidecar_path(session_path, kind: str) -> pathlib.Path:
    """Where a record about a session that is not inside it lives (`kind`: guardian, end)."""
    p = pathlib.Path(session_path)
    return p.parent / SIDECAR_DIR / f"{p.stem}.{kind}.json"
