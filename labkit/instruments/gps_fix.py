"""One receiver epoch as labkit records it, and its assembly from the sentences of that epoch.

A `$PASHR,POS` line is a whole fix. An NMEA receiver spreads one epoch over GGA, GSA, RMC/VTG and
ZDA; sentences that carry a UTC time (GGA, RMC, ZDA, POS) name the epoch, the others (GSA, VTG)
join the epoch they arrive in. An epoch ends when every expected sentence is in, when a sentence
with another time arrives, or when a sentence type repeats.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from datetime import date

from labkit.instruments.nmea_codec import TIME_KINDS, Sentence, sentence_values

NAN = float("nan")

# Which sentence a fix field is taken from first.
_PRIORITY = {
    "sod": ("POS", "GGA", "RMC", "ZDA"), "date": ("ZDA", "RMC"),
    "lat": ("POS", "GGA", "RMC"), "lon": ("POS", "GGA", "RMC"), "h": ("POS", "GGA"),
    "vel": ("POS", "RMC", "VTG"), "pdop": ("POS", "GSA"), "hdop": ("POS", "GSA", "GGA"),
    "vdop": ("POS", "GSA"), "sats": ("POS", "GGA"), "solution": ("POS", "GGA"),
    "fix": ("POS", "GGA", "RMC", "GSA"), "firmware": ("POS",),
}


@dataclass(frozen=True)
class GpsFix:
    """Decoded receiver output for one epoch (NaN / -1 where the receiver said nothing)."""

    utc_sod_s: float                 # UTC seconds of the day of the fix
    utc_date: date | None            # from ZDA or RMC; None when the receiver sent no date
    lat_deg: float
    lon_deg: float
    h_m: float                       # ellipsoidal height (GGA: MSL altitude + geoid separation)
    vel_ned_mps: tuple               # from course, speed and vertical velocity; down NaN if unknown
    pdop: float
    hdop: float
    vdop: float
    n_sats: int
    solution_type: int               # 0 autonomous, 1 differential, 2 float, 3 fixed; -1 unknown
    has_fix: bool                    # False: the receiver computed no position this epoch
    sentences: tuple = ()            # the sentence kinds it was built from
    firmware: str = ""               # $PASHR,POS s17


@dataclass(frozen=True)
class Epoch:
    """A fix with the receive time of the first line of its epoch (caller's time base) and that
    line's length, from which its transmission time on the serial line follows."""

    fix: GpsFix
    t_rx_s: float
    first_line_nbytes: int
    first_line_index: int = -1


def fix_from_values(parts: dict) -> GpsFix:
    """Merge sentence_values() of one epoch's sentences (kind -> values) into a GpsFix."""
    def pick(key, default):
        for kind in _PRIORITY[key]:
            v = parts.get(kind, {}).get(key)
            if v is None:
                continue
            if isinstance(v, float) and math.isnan(v):
                continue
            if key == "vel" and not math.isfinite(v[0]):
                continue
            return v
        return default
    vel = pick("vel", (NAN, NAN, NAN))
    fix = bool(pick("fix", False))
    lat, lon = pick("lat", NAN), pick("lon", NAN)
    has_fix = fix and math.isfinite(lat) and math.isfinite(lon)
    return GpsFix(
        utc_sod_s=pick("sod", NAN), utc_date=pick("date", None),
        lat_deg=lat if has_fix else NAN, lon_deg=lon if has_fix else NAN,
        h_m=pick("h", NAN) if has_fix else NAN,
        vel_ned_mps=tuple(float(x) for x in vel) if has_fix else (NAN, NAN, NAN),
        pdop=pick("pdop", NAN), hdop=pick("hdop", NAN), vdop=pick("vdop", NAN),
        n_sats=int(pick("sats", -1)), solution_type=int(pick("solution", -1)),
        has_fix=has_fix, sentences=tuple(parts), firmware=pick("firmware", ""))


@dataclass
class _Open:
    sod: float
    t_rx_s: float
    nbytes: int
    index: int
    parts: dict = field(default_factory=dict)


class EpochAssembler:
    """Feed good fix sentences in arrival order; get whole epochs back."""

    def __init__(self, expected=("POS",), vertical_unit: str = "dm/s"):
        self.expected = frozenset(expected)
        self.vertical_unit = vertical_unit
        self._open: _Open | None = None

    def feed(self, s: Sentence, t_rx_s: float, line_index: int = -1) -> list[Epoch]:
        """Raises ValueError when a field of the sentence does not read (the caller keeps the line
        as malformed)."""
        values = sentence_values(s, self.vertical_unit)
        if not values:
            return []
        out = []
        sod = values.get("sod", NAN) if s.kind in TIME_KINDS else NAN
        cur = self._open
        if cur is not None and (s.kind in cur.parts or (
                math.isfinite(sod) and math.isfinite(cur.sod) and abs(sod - cur.sod) > 1e-3)):
            out.append(self._close(cur))
            cur = None
        if cur is None:
            cur = self._open = _Open(sod, t_rx_s, len(s.raw), line_index)
        elif math.isfinite(sod) and not math.isfinite(cur.sod):
            cur.sod = sod
        cur.parts[s.kind] = values
        if self.expected <= set(cur.parts):
            out.append(self._close(cur))
        return out

    def flush(self) -> list[Epoch]:
        return [self._close(self._open)] if self._open is not None else []

    def _close(self, cur: _Open) -> Epoch:
        """The open epoch `cur` as an Epoch; none is open afterwards."""
        self._open = None
        return Epoch(fix_from_values(cur.parts), cur.t_rx_s, cur.nbytes, cur.index)
