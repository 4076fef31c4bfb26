"""The GPS driver a station's `gps:` section names (kind `ashtech` or `nmea`), not yet opened."""
from __future__ import annotations

from labkit.instruments.ashtech_z12 import AshtechZ12
from labkit.instruments.nmea_gps import NmeaGps

KINDS = {"ashtech": AshtechZ12, "nmea": NmeaGps}


def receiver_for(cfg, port: str | None = None, clock=None, serial_factory=None) -> NmeaGps:
    """cfg: labkit.core.station.GpsConfig; port overrides cfg.port (the simulator's pty)."""
    common = dict(cfg.serial_settings(), period_s=cfg.period_s,
                  messages=cfg.effective_messages(),
                  vertical_velocity_unit=cfg.vertical_velocity_unit, clock=clock,
                  serial_factory=serial_factory)
    if cfg.kind == "ashtech":
        return AshtechZ12(port or cfg.port, receiver_port=cfg.receiver_port,
                          command_checksum=cfg.command_checksum, rid_query=cfg.identify_query,
                          **common)
    return NmeaGps(port or cfg.port, **common)
