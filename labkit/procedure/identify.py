"""`labkit station check`: talk to the station's real instruments and say who answered; and
first of all, whether its table is live with nobody owning it."""
from __future__ import annotations

from dataclasses import dataclass, field

from labkit.core.errors import LabkitError


@dataclass
class LiveCheck:
    first: str | None = None             # the first line: a live table with no owner
    lines: list = field(default_factory=list)
    owned: bool = False                  # a living labkit process holds the table


def look_first(station) -> LiveCheck:
    """The table's state before anything else (nothing is commanded; a live table is recorded in
    the lab's table log)."""
    from labkit.instruments.locks import describe_holder
    from labkit.procedure.table_look import look_at_station_table

    if station.is_simulated_table:
        return LiveCheck()
    try:
        found = look_at_station_table(station, station.table.resource, "station check",
                                      stop=False)
    except LabkitError:
        return LiveCheck()                # not reachable: the identification below says so
    out = LiveCheck(found.first_line(), owned=found.owner is not None)
    if found.owner is not None:
        out.lines.append(f"table on {station.table.resource}: in use by "
                         f"{describe_holder(found.owner)}; not queried")
    elif found.look.is_live:
        out.lines.append(f"table state: {found.look.summary()}"
                         + (f" (recorded in {found.log})" if found.log else ""))
    else:
        out.lines.append(f"table state: {found.look.summary()}")
    return out


def identify_station(station, skip_table: bool = False) -> list[str]:
    """One line per instrument; `skip_table`: the table is another process's (not queried)."""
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
                         + _declared(imu_firmware=ident.firmware)
                         + ("" if ok else f"  MISMATCH: station expects {c.expected_serial}"))
        except LabkitError as e:
            lines.append(f"IMU on {c.port}: not identified: {e}")
    if station.is_simulated_table:
        lines.append("table: simulator (nothing to identify)")
    elif skip_table:
        pass
    else:
        from labkit.instruments.acutrol import Acl3000
        t = station.table
        try:
            with Acl3000(t.resource, framing=t.framing, axes=station.axis_configs(),
                         tcp_length_byteorder=t.tcp_length_byteorder) as table:
                idn = table.identify()
                lines.append(f"table on {t.resource}: {idn}; axes {table.query_axes()}"
                             + _declared(table_idn=idn))
        except LabkitError as e:
            lines.append(f"table on {t.resource}: not identified: {e}")
    if station.has_gps:
        lines.append(_identify_gps(station))
    return lines


def _declared(**identity) -> str:
    """What a run through this address would record: an instrument that declares itself a
    labkit simulator marks its sessions simulated (labkit.core.simulated)."""
    from labkit.core.simulated import declarations

    if not declarations(**identity):
        return ""
    return ": a labkit simulator (sessions recorded through it are marked simulated)"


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
                + (f", sentences {' '.join(heard)}" if heard else "")
                + _declared(gps_identity={"model": ident.model, "firmware": ident.firmware,
                                          "details": ident.details}))
    except LabkitError as e:
        return f"GPS ({g.kind}) on {g.port}: not identified: {e}"
