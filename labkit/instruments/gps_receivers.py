"""The GPS driver a station's `gps:` section names (kind `ashtech` or `nmea`), not yet opened;
and how late its lines reach the host (`resolve_line_delay`, the station's gps.line_delay)."""
from __future__ import annotations

import os
import stat
from dataclasses import dataclass

from labkit.instruments.ashtech_z12 import AshtechZ12
from labkit.instruments.nmea_gps import NmeaGps

KINDS = {"ashtech": AshtechZ12, "nmea": NmeaGps}


def receiver_for(cfg, port: str | None = None, clock=None, serial_factory=None) -> NmeaGps:
    """cfg: labkit.core.station.GpsConfig; port overrides cfg.port (the simulator's pty)."""
    common = dict(cfg.serial_settings(), period_s=cfg.period_s,
                  messages=cfg.effective_messages(),
                  vertical_velocity_unit=cfg.vertical_velocity_unit, clock=clock,
                  serial_factory=serial_factory)
    gps: NmeaGps
    if cfg.kind == "ashtech":
        gps = AshtechZ12(port or cfg.port, receiver_port=cfg.receiver_port,
                         command_checksum=cfg.command_checksum, rid_query=cfg.identify_query,
                         **common)
    else:
        gps = NmeaGps(port or cfg.port, **common)
    bits = 1 + cfg.bytesize + (0 if cfg.parity == "N" else 1) + cfg.stopbits
    # the port as configured decides auto (a simulated receiver is 'sim' however it is reached)
    gps.line_delay = resolve_line_delay(cfg.line_delay, cfg.port, cfg.baudrate, bits)
    return gps


PTY_MAJORS = range(136, 144)        # Unix98 pseudo-terminal slaves (Linux)
CDC_ACM_MAJOR = 166                 # USB CDC-ACM: a receiver on USB, no serial line behind it


@dataclass(frozen=True)
class LineDelay:
    """What is taken off each epoch's first-line receive time: seconds per byte (the line
    rate's transmission time) plus a constant. method: none, line-rate or constant."""

    method: str
    per_byte_s: float = 0.0
    constant_s: float = 0.0
    why: str = ""

    def seconds(self, nbytes):
        return nbytes * self.per_byte_s + self.constant_s

    def describe(self) -> str:
        if self.method == "line-rate":
            return (f"line-rate: {self.per_byte_s * 1e3:.4f} ms a byte taken off ({self.why})")
        if self.method == "constant":
            return f"constant: {self.constant_s * 1e3:.3f} ms taken off ({self.why})"
        return f"none ({self.why})"


def _whole_lines(port: str) -> str | None:
    """Why this port hands over whole lines at once (no line rate to undo), or None."""
    if port == "sim":
        return "labkit's simulator on a pseudo-terminal"
    if "://" in port:
        return f"a {port.split('://')[0]}:// URL"
    real = os.path.realpath(port)
    if real.startswith("/dev/pts/") or os.path.basename(real).startswith("ttyACM"):
        return "a pseudo-terminal" if "/pts/" in real else "a USB CDC-ACM device"
    try:
        st = os.stat(real)
    except OSError:
        return None
    if stat.S_ISCHR(st.st_mode):
        major = os.major(st.st_rdev)
        if major in PTY_MAJORS:
            return "a pseudo-terminal"
        if major == CDC_ACM_MAJOR:
            return "a USB CDC-ACM device"
    return None


def resolve_line_delay(setting, port: str, baudrate: float, bits_per_char: int = 10) -> LineDelay:
    """The station's gps.line_delay for this port: auto takes the line rate only where bytes
    really arrive at it (a serial device), none where whole lines arrive at once."""
    per_byte = bits_per_char / float(baudrate)
    if isinstance(setting, (int, float)) and not isinstance(setting, bool):
        return LineDelay("constant", 0.0, float(setting), "the station's gps.line_delay")
    if setting == "none":
        return LineDelay("none", why="the station's gps.line_delay")
    if setting == "line-rate":
        return LineDelay("line-rate", per_byte, 0.0, f"{baudrate:g} baud, {bits_per_char} bits "
                         "a byte, the station's gps.line_delay")
    whole = _whole_lines(str(port))
    if whole is not None:
        return LineDelay("none", why=f"auto: {whole} delivers whole lines")
    return LineDelay("line-rate", per_byte, 0.0, f"auto: a serial device at {baudrate:g} baud, "
                     f"{bits_per_char} bits a byte")
