"""`labkit station check`: talk to the station's real instruments and say who answered."""
from __future__ import annotations

from labkit.core.errors import LabkitError


def identify_station(station) -> list[str]:
    lines = []
    if station.is_simulated_imu:
        lines.append("IMU: simulator (nothing to identify)")
    else:
        from labkit.instruments.imu400 import Imu400
        c = station.imu
        try:
            with Imu400(c.port, unit=station.imu_unit(c.expected_serial), baudrate=c.baudrate,
                        bytesize=c.bytesize, parity=c.parity, stopbits=c.stopbits,
                        timeout_s=c.timeout_s) as imu:
                ident = imu.identify()
            ok = c.expected_serial is None or ident.serial == c.expected_serial
            lines.append(f"IMU on {c.port}: serial {ident.serial}, firmware {ident.firmware!r}"
                         + ("" if ok else f"  MISMATCH: station expects {c.expected_serial}"))
        except LabkitError as e:
            lines.append(f"IMU on {c.port}: not identified: {e}")
    if station.is_simulated_table:
        lines.append("table: simulator (nothing to identify)")
    else:
        from labkit.instruments.acutrol import Acl3000
        t = station.table
        try:
            with Acl3000(t.resource, framing=t.framing, axes=station.axis_configs(),
                         tcp_length_byteorder=t.tcp_length_byteorder) as table:
                lines.append(f"table on {t.resource}: {table.identify()}; axes "
                             f"{table.query_axes()}")
        except LabkitError as e:
            lines.append(f"table on {t.resource}: not identified: {e}")
    if station.has_gps:
        lines.append(_identify_gps(station))
    return lines


def _identify_gps(station) -> str:
    if station.is_simulated_gps:
        return "GPS: simulator (nothing to identify)"
    from labkit.instruments.gps_receivers import receiver_for
    g = station.gps
    try:
        with receiver_for(g) as gps:
            ident = gps.identify()
        heard = ident.details.get("sentences")
        return (f"GPS ({g.kind}) on {g.port}: {ident.model}"
                + (f", firmware {ident.firmware!r}" if ident.firmware else "")
                + (f", sentences {' '.join(heard)}" if heard else ""))
    except LabkitError as e:
        return f"GPS ({g.kind}) on {g.port}: not identified: {e}"
