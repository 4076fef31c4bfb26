"""NMEA 0183 and Ashtech `$PASH` sentences: checksum, line framing, parsing and building (pynmea2).

Pure: no port, no clock. pynmea2 checks the checksum and splits the fields; values are read from
the field text here, because pynmea2 types some fields lossily (its ASHRPOS reads the Z-12's last
field, a 4-character firmware string, as an integer station id; its timestamp rounds
microseconds). A line that fails its checksum, or has none, is never decoded: it is kept as raw
bytes with a status saying why.

| sentence       | fields labkit reads                                                     |
|----------------|-------------------------------------------------------------------------|
| $PASHR,POS     | solution, sats, UTC hhmmss.ss, lat, lon, alt, course, knots, vertical,  |
|                | PDOP HDOP VDOP, firmware                                                |
| $xxGGA         | UTC, lat, lon, quality (0 = no fix), sats, HDOP, MSL altitude + geoid separation |
| $xxGSA         | fix mode (1 = none), PDOP, HDOP, VDOP                                   |
| $xxRMC         | UTC, status (V = no fix), lat, lon, knots, course, date ddmmyy          |
| $xxVTG         | course true, knots                                                      |
| $xxZDA         | UTC, day, month, year                                                   |
| $PASHR,ACK/NAK | the receiver's answer to a $PASHS set command                           |
"""
from __future__ import annotations

import math
import re
from dataclasses import dataclass
from datetime import date
from functools import reduce

import pynmea2

from labkit.core.gpstime import hhmmss, sod_from_hhmmss

KNOT_MPS = 1852.0 / 3600.0
MAX_LINE_BYTES = 160                # NMEA allows 82; $PASHR,POS runs to ~120
LINE_STATUSES = ("good", "bad-checksum", "malformed", "garbage", "partial")
TIME_KINDS = ("POS", "GGA", "RMC", "ZDA")            # sentences that carry the epoch's UTC time
FIX_KINDS = ("POS", "GGA", "GSA", "RMC", "VTG", "ZDA")
VERTICAL_UNITS = {"dm/s": 0.1, "m/s": 1.0}           # $PASHR,POS f12 (unit unconfirmed)
# GGA quality -> $PASHR,POS solution type (0 autonomous, 1 differential, 2 float, 3 fixed).
_GGA_SOLUTION = {1: 0, 2: 1, 4: 3, 5: 2}
NAN = float("nan")


def checksum(body: str | bytes) -> int:
    """XOR of the bytes between '$' and '*'."""
    b = body.encode("ascii") if isinstance(body, str) else body
    return reduce(lambda a, c: a ^ c, b, 0)


def sentence(body: str, with_checksum: bool = True) -> bytes:
    """'PASHS,NME,PER,0.5' -> b'$PASHS,NME,PER,0.5*xx\\r\\n' (no '*xx' when with_checksum=False)."""
    tail = f"*{checksum(body):02X}" if with_checksum else ""
    return f"${body}{tail}\r\n".encode("ascii")


ACK = sentence("PASHR,ACK")          # b'$PASHR,ACK*3D\r\n'
NAK = sentence("PASHR,NAK")          # b'$PASHR,NAK*30\r\n'


# ---------------------------------------------------------------- framing

@dataclass(frozen=True)
class Piece:
    """A run of received bytes: a whole line, bytes outside any line, or a line cut short."""

    raw: bytes
    kind: str                        # 'line' | 'garbage' | 'partial'


class LineFramer:
    """Cuts a byte stream into '$ ... LF' lines. Bytes before a '$' are garbage; a line that a new
    '$' interrupts, or that runs past MAX_LINE_BYTES, is partial. Every byte lands in one piece."""

    def __init__(self):
        self._buf = bytearray()

    def feed(self, data: bytes) -> list[Piece]:
        self._buf += data
        out = []
        while self._buf:
            start = self._buf.find(b"$")
            if start < 0:
                out.append(Piece(bytes(self._buf), "garbage"))
                self._buf.clear()
                break
            if start > 0:
                out.append(Piece(bytes(self._buf[:start]), "garbage"))
                del self._buf[:start]
            nl = self._buf.find(b"\n")
            nxt = self._buf.find(b"$", 1)
            if nxt >= 0 and (nl < 0 or nxt < nl):
                out.append(Piece(bytes(self._buf[:nxt]), "partial"))
                del self._buf[:nxt]
                continue
            if nl < 0:
                if len(self._buf) > MAX_LINE_BYTES:
                    out.append(Piece(bytes(self._buf), "partial"))
                    self._buf.clear()
                break
            end = nl + 1
            kind = "line" if end <= MAX_LINE_BYTES + 2 else "partial"
            out.append(Piece(bytes(self._buf[:end]), kind))
            del self._buf[:end]
        return out

    def flush(self) -> list[Piece]:
        """The stream ended: what is left is a line cut short (or garbage)."""
        if not self._buf:
            return []
        rest, self._buf = bytes(self._buf), bytearray()
        return [Piece(rest, "partial" if rest.startswith(b"$") else "garbage")]


# ---------------------------------------------------------------- parsing

@dataclass(frozen=True)
class Sentence:
    raw: bytes
    status: str                      # one of LINE_STATUSES
    kind: str = ""                   # 'POS', 'GGA', ..., 'ACK', 'NAK', 'RID', or another id
    fields: tuple = ()               # the data fields (text) of a good sentence
    error: str = ""                  # why the line is not good

    @property
    def good(self) -> bool:
        return self.status == "good"


def parse_line(raw: bytes) -> Sentence:
    """Classify and split one framed line; the checksum is required and verified."""
    try:
        text = raw.decode("ascii").strip()
    except UnicodeDecodeError:
        return Sentence(raw, "malformed", error="non-ASCII bytes")
    m = re.fullmatch(r"\$([^*]*)\*([0-9A-Fa-f]{2})", text)
    if not m:
        why = "no '*hh' checksum" if "*" not in text else "checksum is not two hex digits"
        return Sentence(raw, "bad-checksum", error=why)
    if int(m.group(2), 16) != checksum(m.group(1)):
        return Sentence(raw, "bad-checksum",
                        error=f"checksum {m.group(2).upper()}, computed {checksum(m.group(1)):02X}")
    try:
        msg = pynmea2.parse(text, check=True)
    except pynmea2.ParseError as e:
        return Sentence(raw, "malformed", error=f"not NMEA 0183: {e.args[0][0]}")
    if isinstance(msg, pynmea2.ProprietarySentence):
        data = list(msg.data)
        if msg.manufacturer != "ASH" or len(data) < 2 or data[0] != "R":
            return Sentence(raw, "good", "P" + msg.manufacturer, tuple(data))
        return Sentence(raw, "good", data[1], tuple(data[2:]))
    return Sentence(raw, "good", msg.sentence_type, tuple(msg.data))


def split_command(raw: bytes) -> list[str]:
    """A host command line ('$PASHS,NME,PER,0.5[*cc]') -> its fields; a checksum, when there, must
    match. Raises ValueError on anything else."""
    text = raw.decode("ascii").strip()
    m = re.fullmatch(r"\$([A-Z0-9.,+-]*)(?:\*([0-9A-Fa-f]{2}))?", text)
    if not m:
        raise ValueError(f"not a command line: {text!r}")
    if m.group(2) is not None and int(m.group(2), 16) != checksum(m.group(1)):
        raise ValueError(f"command checksum mismatch: {text!r}")
    return m.group(1).split(",")


def _num(text: str) -> float:
    return float(text) if text.strip() else NAN


def _int(text: str, default: int = -1) -> int:
    return int(text) if text.strip() else default


def _dm(value: str, hemi: str, negative: str) -> float:
    """ddmm.mmmm / dddmm.mmmm with a hemisphere letter -> signed degrees (NaN when empty)."""
    if not value.strip() and not hemi.strip():
        return NAN
    v = float(value)
    deg = math.floor(v / 100.0)
    minutes = v - 100.0 * deg
    if not 0 <= minutes < 60 or hemi not in ("NS" if negative == "S" else "EW"):
        raise ValueError(f"bad coordinate {value!r} {hemi!r}")
    return -(deg + minutes / 60.0) if hemi == negative else deg + minutes / 60.0


def _sod(text: str) -> float:
    return sod_from_hhmmss(text) if text.strip() else NAN


def _velocity(course_deg: float, speed_kn: float, up_mps: float) -> tuple:
    """Course over ground (deg true) and speed -> (north, east); down = -up."""
    speed = speed_kn * KNOT_MPS
    if speed == 0 and math.isnan(course_deg):
        n = e = 0.0                  # standing still: a receiver leaves the course empty
    else:
        c = math.radians(course_deg)
        n, e = speed * math.cos(c), speed * math.sin(c)    # v_N = s cos(cog), v_E = s sin(cog)
    return (n, e, -up_mps)


def sentence_values(s: Sentence, vertical_unit: str = "dm/s") -> dict:
    """The fix fields one good sentence gives. Raises ValueError on a field that does not read."""
    f = list(s.fields) + [""] * 20
    if s.kind == "POS":
        # d1 solution, d2 sats, m3 time, m4 c5 lat, m6 c7 lon, f8 alt, f9 reserved, f10 course,
        # f11 knots, f12 vertical, f13-f16 PDOP HDOP VDOP TDOP, s17 firmware
        lat, lon, h = _dm(f[3], f[4], "S"), _dm(f[5], f[6], "W"), _num(f[7])
        up = _num(f[11]) * VERTICAL_UNITS[vertical_unit]
        return {"sod": _sod(f[2]), "lat": lat, "lon": lon, "h": h,
                "vel": _velocity(_num(f[9]), _num(f[10]), up),
                "pdop": _num(f[12]), "hdop": _num(f[13]), "vdop": _num(f[14]),
                "sats": _int(f[1], 0), "solution": _int(f[0]),
                "fix": all(map(math.isfinite, (lat, lon, h))), "firmware": f[16].strip()}
    if s.kind == "GGA":
        q = _int(f[5], 0)
        lat, lon = _dm(f[1], f[2], "S"), _dm(f[3], f[4], "W")
        alt, sep = _num(f[8]), _num(f[10])
        h = alt + (sep if math.isfinite(sep) else 0.0)     # ellipsoidal = MSL + geoid separation
        return {"sod": _sod(f[0]), "lat": lat, "lon": lon, "h": h, "sats": _int(f[6]),
                "hdop": _num(f[7]), "solution": _GGA_SOLUTION.get(q, -1),
                "fix": q > 0 and math.isfinite(lat) and math.isfinite(lon)}
    if s.kind == "GSA":
        return {"pdop": _num(f[14]), "hdop": _num(f[15]), "vdop": _num(f[16]),
                "fix": _int(f[1], 1) > 1}
    if s.kind == "RMC":
        lat, lon = _dm(f[2], f[3], "S"), _dm(f[4], f[5], "W")
        out = {"sod": _sod(f[0]), "lat": lat, "lon": lon, "fix": f[1] == "A",
               "vel": _velocity(_num(f[7]), _num(f[6]), NAN)}
        if f[8].strip():
            out["date"] = date(2000 + int(f[8][4:6]), int(f[8][2:4]), int(f[8][0:2]))
        return out
    if s.kind == "VTG":
        return {"vel": _velocity(_num(f[0]), _num(f[4]), NAN)}
    if s.kind == "ZDA":
        out = {"sod": _sod(f[0])}
        if f[1].strip():
            out["date"] = date(int(f[3]), int(f[2]), int(f[1]))
        return out
    return {}



# ---------------------------------------------------------------- building (what a receiver sends)

def _dm_text(deg: float, width: int, decimals: int, pos: str, neg: str) -> tuple[str, str]:
    if not math.isfinite(deg):
        return "", ""
    a = abs(deg)
    d = math.floor(a)
    minutes = round((a - d) * 60.0, decimals)
    if minutes >= 60.0:                       # rounding carried into the next degree
        d, minutes = d + 1, 0.0
    return f"{d:0{width}d}{minutes:0{3 + decimals}.{decimals}f}", (neg if deg < 0 else pos)


def _fmt(v: float, spec: str) -> str:
    return format(v, spec) if math.isfinite(v) else ""


def _course_speed(vel_ned_mps) -> tuple[float, float]:
    n, e = float(vel_ned_mps[0]), float(vel_ned_mps[1])
    course = math.degrees(math.atan2(e, n)) % 360.0
    return course, math.hypot(n, e) / KNOT_MPS


def _render(msg) -> bytes:
    return msg.render(checksum=True, dollar=True, newline=True).encode("ascii")


def build_pos(sod_s: float, *, has_fix: bool, lat_deg: float, lon_deg: float, h_m: float,
              vel_ned_mps, pdop: float, hdop: float, vdop: float, n_sats: int,
              solution_type: int, firmware: str, vertical_unit: str = "dm/s",
              tdop: float = NAN) -> bytes:
    """$PASHR,POS for one epoch; no fix: empty position, velocity and DOP fields."""
    t = hhmmss(sod_s) if math.isfinite(sod_s) else ""
    if has_fix:
        lat, ns = _dm_text(lat_deg, 2, 6, "N", "S")
        lon, ew = _dm_text(lon_deg, 3, 6, "E", "W")
        course, knots = _course_speed(vel_ned_mps)
        up = -float(vel_ned_mps[2]) / VERTICAL_UNITS[vertical_unit]
        vals = [lat, ns, lon, ew, _fmt(h_m, "+09.3f"), "", _fmt(course, "05.1f"),
                _fmt(knots, "05.1f"), _fmt(up, "+06.1f"), _fmt(pdop, "04.1f"),
                _fmt(hdop, "04.1f"), _fmt(vdop, "04.1f"), _fmt(tdop, "04.1f")]
    else:
        vals = [""] * 13
    data = ["R", "POS", str(int(solution_type)), f"{int(n_sats):02d}", t, *vals, firmware]
    return _render(pynmea2.ProprietarySentence("ASH", data))


def build_gga(sod_s: float, *, has_fix: bool, lat_deg: float, lon_deg: float, h_m: float,
              n_sats: int, hdop: float, solution_type: int, geoid_sep_m: float = 0.0,
              talker: str = "GP") -> bytes:
    """GGA with MSL altitude = h - geoid separation; quality 0 and empty position without a fix."""
    quality = {0: 1, 1: 2, 2: 5, 3: 4}.get(int(solution_type), 1) if has_fix else 0
    if has_fix:
        lat, ns = _dm_text(lat_deg, 2, 5, "N", "S")
        lon, ew = _dm_text(lon_deg, 3, 5, "E", "W")
        pos = [lat, ns, lon, ew, str(quality), f"{int(n_sats):02d}", _fmt(hdop, ".1f"),
               _fmt(h_m - geoid_sep_m, ".3f"), "M", _fmt(geoid_sep_m, ".3f"), "M", "", ""]
    else:
        pos = ["", "", "", "", "0", f"{int(n_sats):02d}", "", "", "", "", "", "", ""]
    return _render(pynmea2.GGA(talker, "GGA", [hhmmss(sod_s), *pos]))


def build_gsa(*, has_fix: bool, pdop: float, hdop: float, vdop: float, prns=(),
              talker: str = "GP") -> bytes:
    sats = [f"{p:02d}" for p in list(prns)[:12]]
    sats += [""] * (12 - len(sats))
    dops = [_fmt(pdop, ".1f"), _fmt(hdop, ".1f"), _fmt(vdop, ".1f")] if has_fix else ["", "", ""]
    return _render(pynmea2.GSA(talker, "GSA", ["A", "3" if has_fix else "1", *sats, *dops]))


def build_rmc(sod_s: float, day: date, *, has_fix: bool, lat_deg: float, lon_deg: float,
              vel_ned_mps, talker: str = "GP") -> bytes:
    if has_fix:
        lat, ns = _dm_text(lat_deg, 2, 5, "N", "S")
        lon, ew = _dm_text(lon_deg, 3, 5, "E", "W")
        course, knots = _course_speed(vel_ned_mps)
        body = ["A", lat, ns, lon, ew, f"{knots:.2f}", f"{course:.1f}"]
    else:
        body = ["V", "", "", "", "", "", ""]
    data = [hhmmss(sod_s), *body, day.strftime("%d%m%y"), "", "", "A" if has_fix else "N"]
    return _render(pynmea2.RMC(talker, "RMC", data))


def build_vtg(*, has_fix: bool, vel_ned_mps, talker: str = "GP") -> bytes:
    if has_fix:
        course, knots = _course_speed(vel_ned_mps)
        data = [f"{course:.1f}", "T", "", "M", f"{knots:.2f}", "N",
                f"{knots * KNOT_MPS * 3.6:.2f}", "K", "A"]
    else:
        data = ["", "T", "", "M", "", "N", "", "K", "N"]
    return _render(pynmea2.VTG(talker, "VTG", data))


def build_zda(sod_s: float, day: date, talker: str = "GP") -> bytes:
    data = [hhmmss(sod_s), f"{day.day:02d}", f"{day.month:02d}", f"{day.year:04d}", "00", "00"]
    return _render(pynmea2.ZDA(talker, "ZDA", data))
