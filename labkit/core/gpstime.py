"""Time reduction for GPS records: GPS week and seconds of week to UTC, 10-bit week rollover, and
a PC clock kept in local time to UTC.

GPS time runs without leap seconds from its epoch, 1980-01-06 00:00:00 UTC; UTC = GPS - (GPS-UTC),
the offset growing by one at each leap second. UTC instants are POSIX seconds (float arrays), and
seconds of the day; a GPS instant inside an inserted second reads 23:59:60 as seconds of day
86400 <= s < 86401 of the day before (POSIX time cannot name it: it shares the next second's).
"""
from __future__ import annotations

import re
from dataclasses import dataclass
from datetime import date, datetime, timedelta, timezone, tzinfo
from zoneinfo import ZoneInfo, ZoneInfoNotFoundError

import numpy as np

from labkit.core.errors import LabkitError

SECONDS_PER_WEEK = 604800
SECONDS_PER_DAY = 86400
WEEK_ROLLOVER = 1024                        # a 10-bit week number wraps every 1024 weeks
GPS_EPOCH = datetime(1980, 1, 6, tzinfo=timezone.utc)
GPS_EPOCH_POSIX_S = 315964800               # GPS_EPOCH as POSIX seconds



def _leap_table():
    """((first UTC day with the new offset, GPS-UTC from then on), ...), the expiry date and the
    file, from IERS's leap-second table as the astropy-iers-data package ships and maintains it
    (TAI-UTC; GPS-UTC = TAI-UTC - 19 s). The one place labkit takes leap seconds from."""
    import astropy_iers_data

    path = astropy_iers_data.IERS_LEAP_SECOND_FILE
    steps, expires = [], None
    with open(path, encoding="ascii") as f:
        for line in f:
            text = line.strip()
            m = re.match(r"#\s*File expires on\s+(\d+)\s+(\w+)\s+(\d{4})", text)
            if m:
                expires = datetime.strptime(" ".join(m.groups()), "%d %B %Y").date()
            if not text or text.startswith("#"):
                continue
            _, d, mo, y, tai_utc = text.split()[:5]
            n = int(tai_utc) - 19
            if n > 0:
                steps.append((date(int(y), int(mo), int(d)), n))
    return tuple(steps), expires, path


LEAP_SECONDS, LEAP_TABLE_EXPIRES, LEAP_TABLE_FILE = _leap_table()
_STEP_UTC_POSIX = np.array([(d - date(1970, 1, 1)).days * SECONDS_PER_DAY for d, _ in LEAP_SECONDS],
                           float)
_STEP_OFFSET = np.array([n for _, n in LEAP_SECONDS], float)
# GPS seconds (since the GPS epoch) at which each inserted second begins: UTC 23:59:60.
_STEP_GPS_S = _STEP_UTC_POSIX - GPS_EPOCH_POSIX_S + _STEP_OFFSET - 1


def leap_table_note(today: date | None = None) -> str:
    """One line on the table in use: its last step and its expiry (an expired table is said)."""
    today = today or datetime.now(timezone.utc).date()
    d, n = LEAP_SECONDS[-1]
    when = "expired" if LEAP_TABLE_EXPIRES and today > LEAP_TABLE_EXPIRES else "valid until"
    return (f"leap seconds: IERS table (astropy-iers-data), GPS-UTC = {n} s since {d}, "
            f"{when} {LEAP_TABLE_EXPIRES}")


class TimeError(LabkitError):
    """A time or time zone the user gave cannot be read."""


@dataclass(frozen=True)
class UtcTime:
    """UTC instants as POSIX seconds, with the day and the seconds of that day beside them."""

    posix_s: np.ndarray          # POSIX seconds (an inserted leap second shares the next second's)
    day: np.ndarray              # days since 1970-01-01
    sod_s: np.ndarray            # seconds of the UTC day, 86400 <= s < 86401 during 23:59:60


def gps_utc_offset_s(gps_s) -> np.ndarray:
    """GPS-UTC in seconds at GPS time gps_s (seconds since the GPS epoch)."""
    k = np.searchsorted(_STEP_GPS_S, np.asarray(gps_s, float), side="right")
    return np.concatenate([[0.0], _STEP_OFFSET])[k]


def leap_seconds_at_utc(utc_posix_s) -> np.ndarray:
    """GPS-UTC in seconds in force at a UTC instant (POSIX seconds)."""
    k = np.searchsorted(_STEP_UTC_POSIX, np.asarray(utc_posix_s, float), side="right")
    return np.concatenate([[0.0], _STEP_OFFSET])[k]


def utc_from_gps(week, sow_s) -> UtcTime:
    """GPS full week number and seconds of week -> UTC (vectorised)."""
    gps_s = np.asarray(week, float) * SECONDS_PER_WEEK + np.asarray(sow_s, float)
    posix = GPS_EPOCH_POSIX_S + gps_s - gps_utc_offset_s(gps_s)         # UTC = GPS - (GPS-UTC)
    in_leap = np.isin(np.floor(gps_s), _STEP_GPS_S)
    day = np.floor(posix / SECONDS_PER_DAY)
    sod = posix - day * SECONDS_PER_DAY
    # Inside 23:59:60 the offset already counts the new second: posix reads 23:59:59 again.
    sod = np.where(in_leap, sod + 1.0, sod)
    posix = np.where(in_leap, posix + 1.0, posix)
    return UtcTime(posix, day.astype(np.int64), sod)


def gps_seconds(day_start_posix_s, sod_s) -> np.ndarray:
    """GPS seconds (since the GPS epoch, no leap seconds) of a UTC time of day on the day that
    starts at day_start_posix_s; 86400 <= sod < 86401 is the inserted second 23:59:60 of a day
    that has one. Unlike POSIX seconds these run on through a leap second, so differences of
    them are elapsed time."""
    day = np.asarray(day_start_posix_s, float)
    sod = np.asarray(sod_s, float)
    inserted = sod >= SECONDS_PER_DAY
    label = day + np.where(inserted, SECONDS_PER_DAY - 1.0, sod)       # 23:59:59 for 23:59:60
    gps = label - GPS_EPOCH_POSIX_S + leap_seconds_at_utc(label)
    return gps + np.where(inserted, sod - (SECONDS_PER_DAY - 1.0), 0.0)


def gps_seconds_at(utc_posix_s) -> np.ndarray:
    """GPS seconds of a UTC instant given as POSIX seconds (not inside an inserted second)."""
    utc = np.asarray(utc_posix_s, float)
    return utc - GPS_EPOCH_POSIX_S + leap_seconds_at_utc(utc)


def utc_parts(gps_s) -> tuple[np.ndarray, np.ndarray]:
    """GPS seconds -> (UTC day start as POSIX seconds, seconds of that day; 86400.x during an
    inserted 23:59:60): what a receiver prints."""
    week = np.floor(np.asarray(gps_s, float) / SECONDS_PER_WEEK)
    u = utc_from_gps(week, np.asarray(gps_s, float) - week * SECONDS_PER_WEEK)
    return u.day.astype(float) * SECONDS_PER_DAY, u.sod_s


def gps_from_utc(utc_posix_s) -> tuple[np.ndarray, np.ndarray]:
    """UTC POSIX seconds -> (full GPS week, seconds of week); the inverse of utc_from_gps outside
    inserted seconds."""
    utc = np.asarray(utc_posix_s, float)
    gps_s = utc - GPS_EPOCH_POSIX_S + leap_seconds_at_utc(utc)            # GPS = UTC + (GPS-UTC)
    week = np.floor(gps_s / SECONDS_PER_WEEK)
    return week.astype(np.int64), gps_s - week * SECONDS_PER_WEEK


def full_week(week, reference: date | datetime) -> np.ndarray:
    """A week number that may have wrapped (10 bits: 0..1023) -> the full week nearest the
    reference date's own week (within 512 weeks); a full week number passes unchanged when it is
    already within 512 weeks of the reference."""
    ref = reference if isinstance(reference, datetime) else \
        datetime(reference.year, reference.month, reference.day, tzinfo=timezone.utc)
    if ref.tzinfo is None:
        ref = ref.replace(tzinfo=timezone.utc)
    ref_week = (ref - GPS_EPOCH).total_seconds() / SECONDS_PER_WEEK
    w = np.asarray(week, np.int64)
    k = np.round((ref_week - w % WEEK_ROLLOVER) / WEEK_ROLLOVER)         # rollovers to add
    return (w % WEEK_ROLLOVER + WEEK_ROLLOVER * k).astype(np.int64)


def sod_from_hhmmss(text: str) -> float:
    """'hhmmss.ss' (NMEA time of day) -> seconds of day; raises ValueError on a bad field."""
    if not re.fullmatch(r"\d{6}(\.\d+)?", text):
        raise ValueError(f"time {text!r} is not hhmmss[.ss]")
    hh, mm, ss = int(text[0:2]), int(text[2:4]), float(text[4:])
    if hh > 23 or mm > 59 or ss >= 61:
        raise ValueError(f"time {text!r} is out of range")
    return hh * 3600 + mm * 60 + ss


def hhmmss(sod_s: float, decimals: int = 2) -> str:
    """Seconds of day -> 'hhmmss.ss' (86400 <= s < 86401 prints 235960.xx)."""
    # Round once on the whole count so 59.999 never prints as 60 without a carry.
    scale = 10 ** decimals
    n = int(round(sod_s * scale))
    leap = n >= SECONDS_PER_DAY * scale
    if leap:
        n -= scale
    hh, rem = divmod(n, 3600 * scale)
    mm, ss = divmod(rem, 60 * scale)
    whole, frac = divmod(ss + (scale if leap else 0), scale)
    return f"{hh:02d}{mm:02d}{whole:02d}" + (f".{frac:0{decimals}d}" if decimals else "")


def posix_from_day_sod(day_start_posix_s, sod_s) -> np.ndarray:
    """UTC POSIX seconds of a time of day on the day starting at day_start_posix_s."""
    return np.asarray(day_start_posix_s, float) + np.asarray(sod_s, float)


def resolve_day(sod_s, near_posix_s) -> np.ndarray:
    """Times of day with no date -> UTC POSIX seconds on the day that puts each nearest
    near_posix_s (a session's clock): a record that crosses midnight keeps counting up."""
    sod = np.asarray(sod_s, float)
    near = np.asarray(near_posix_s, float)
    day0 = np.floor(near / SECONDS_PER_DAY) * SECONDS_PER_DAY
    cand = day0 + sod
    cand = np.where(cand - near > SECONDS_PER_DAY / 2, cand - SECONDS_PER_DAY, cand)
    return np.where(near - cand > SECONDS_PER_DAY / 2, cand + SECONDS_PER_DAY, cand)


# ---------------------------------------------------------------- PC clock in local time

_FIXED = re.compile(r"^(?:UTC|GMT)?\s*([+-])(\d{1,2})(?::?(\d{2}))?$", re.IGNORECASE)


def parse_tz(text: str) -> tzinfo:
    """'UTC', an IANA name ('America/Sao_Paulo', with its DST rules) or a fixed offset
    ('-03:00', '+0530', 'UTC-3')."""
    s = str(text).strip()
    if s.upper() in ("UTC", "Z", "GMT"):
        return timezone.utc
    m = _FIXED.match(s)
    if m:
        sign, hh, mm = m.group(1), int(m.group(2)), int(m.group(3) or 0)
        if hh > 14 or mm > 59:
            raise TimeError(f"time zone {text!r}: offset out of range")
        delta = timedelta(hours=hh, minutes=mm)
        return timezone(-delta if sign == "-" else delta)
    try:
        return ZoneInfo(s)
    except (ZoneInfoNotFoundError, ValueError):
        raise TimeError(f"time zone {text!r}: neither an IANA name such as 'America/Sao_Paulo' "
                        "nor an offset such as '-03:00'") from None


def local_to_utc(local: datetime, tz: tzinfo | str, fold: int = 0) -> datetime:
    """A PC clock reading in local time (naive) -> aware UTC. In the hour a DST change repeats,
    fold=0 takes the first pass (still summer time), fold=1 the second."""
    if isinstance(tz, str):
        tz = parse_tz(tz)
    if local.tzinfo is not None:
        return local.astimezone(timezone.utc)
    return local.replace(tzinfo=tz, fold=fold).astimezone(timezone.utc)


def local_to_utc_posix(local_posix_s, tz: tzinfo | str) -> np.ndarray:
    """PC clock times written as if they were UTC POSIX seconds but kept in local time (what a
    logger that stamps its local wall clock records) -> true UTC POSIX seconds, per element."""
    if isinstance(tz, str):
        tz = parse_tz(tz)
    t = np.asarray(local_posix_s, float)
    out = np.empty_like(t)
    for i, v in np.ndenumerate(t):
        if not np.isfinite(v):
            out[i] = np.nan
            continue
        naive = datetime(1970, 1, 1) + timedelta(seconds=float(v))
        out[i] = local_to_utc(naive, tz).timestamp()
    return out


def parse_utc(text: str, tz: tzinfo | str | None = None) -> datetime:
    """ISO 8601 date-time -> aware UTC. A time without an offset is in `tz` (UTC when None)."""
    s = str(text).strip()
    if s.endswith(("Z", "z")):
        s = s[:-1] + "+00:00"
    try:
        t = datetime.fromisoformat(s)
    except ValueError:
        raise TimeError(f"time {text!r} is not ISO 8601 (e.g. 2006-11-20T14:31:02Z or "
                        "2006-11-20T11:31:02-03:00)") from None
    if t.tzinfo is None:
        return local_to_utc(t, tz) if tz is not None else t.replace(tzinfo=timezone.utc)
    return t.astimezone(timezone.utc)
