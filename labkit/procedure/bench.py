"""The instruments of one run, opened one by one: the run's own simulators (if any), the clock
they set, the locks that make the instruments this run's alone, and the drivers, each identified
as it opens. Every step hands back what it opened to the run's ExitStack, which closes it."""
from __future__ import annotations

import os
from dataclasses import dataclass, field
from typing import Any

from labkit.procedure.signals import RunRefused

# A silent IMU must stop the table within 0.5 s: the driver's 1 s default would not.
IMU_LINK_TIMEOUT_S = 0.25


@dataclass
class RunBench:
    """What a run has opened so far (None: not yet, or not part of this run)."""

    sims: Any = None                    # labkit.sim.serve.SimHandle
    clock: Any = None
    imu: Any = None
    imu_ident: Any = None               # ImuIdentity
    unit_note: str | None = None
    table: Any = None
    table_idn: str | None = None
    gps: Any = None
    gps_ident: Any = None
    guardian: Any = None                # labkit.procedure.guardian_link.Guardian
    held: list = field(default_factory=list)      # instrument locks
    found: Any = None                   # TableLook: the table as the run found it
    imu_port: str = ""
    table_resource: str = ""
    gps_port: str = ""


def sim_config(prep, opts, seed: int, log_dir):
    """The simulators a run starts for itself: the lab (table, IMU) or a drive (IMU, GPS)."""
    from labkit.sim.serve import SimConfig

    station = prep.station
    if prep.field:
        from labkit.procedure.prepare import DEFAULT_SCENARIO
        return SimConfig(speed=prep.speed, seed=seed, scenario=opts.scenario or DEFAULT_SCENARIO,
                         imu_faults=opts.sim_imu_faults,
                         imu_errors=dict(station.imu_unit(SimConfig.imu_serial).sim_errors or {}),
                         gps=({"faults": opts.sim_gps_faults} if opts.sim_gps_faults else None))
    disk = {"folder": str(prep.out), **opts.sim_disk_faults} if opts.sim_disk_faults else None
    return SimConfig(
        speed=prep.speed, seed=seed, site=station.site, framing=station.table.framing,
        table_log_path=str(log_dir / f"sim-table-{os.getpid()}.log"),
        mount_misalignment_deg=tuple(getattr(station.mounting.misalignment_deg, k) for k in "xyz"),
        imu_faults=opts.sim_imu_faults, table_faults=opts.sim_table_faults,
        imu_errors=dict(station.imu_unit(SimConfig.imu_serial).sim_errors or {}), disk=disk)


def addresses(bench: RunBench, prep) -> None:
    """Where each instrument is: the station's address, or the run's own simulator's."""
    from labkit.core.errors import TableError

    station, sims = prep.station, bench.sims
    bench.imu_port = station.imu.port
    if sims is not None and station.is_simulated_imu:
        bench.imu_port = sims.imu_port
    if prep.field:
        bench.gps_port = sims.gps_port if sims is not None else station.gps.port
        return
    bench.table_resource = station.table.resource
    if sims is not None and station.is_simulated_table:
        if sims.table_resource is None:
            raise TableError("the simulators started without a table")
        bench.table_resource = sims.table_resource


def take_locks(bench: RunBench, prep, stack) -> None:
    """One run per instrument: every lock before the first byte. A simulator's address is
    reused by the system once freed: its lock is keyed by the simulators' process too, or a
    lingering holder of an old run would block a new one."""
    from labkit.instruments import locks

    station, sims = prep.station, bench.sims
    holder = {"procedure": prep.plan.name, "out": str(prep.out.resolve())}
    tag = f" (simulator pid {sims.pid})" if sims is not None else ""
    if prep.field:
        wanted = [("imu", bench.imu_port, station.is_simulated_imu),
                  ("gps", bench.gps_port, station.is_simulated_gps)]
    else:
        wanted = [("table", bench.table_resource, station.is_simulated_table),
                  ("imu", bench.imu_port, station.is_simulated_imu)]
    for kind, address, sim in wanted:
        if kind == "gps" and os.path.exists(address):
            address = os.path.realpath(address)
        lock = locks.acquire(kind, address + (tag if sim else ""), holder, ephemeral=sim)
        bench.held.append(lock)
        stack.callback(lock.release)


def take_identity_lock(bench: RunBench, prep, stack):
    """The controller's identity lock, once it has said who it is: one controller reached by
    two addresses is one table. Busy: another run holds it (only *IDN? was sent). A controller
    that gives no identity has only its address lock: an empty name would make every such
    controller one table."""
    from labkit.instruments import locks

    if not (bench.table_idn or "").strip():
        return None
    sim = prep.station.is_simulated_table or "labkit simulator" in (bench.table_idn or "")
    address = locks.identity_address(bench.table_idn or "")
    if prep.station.is_simulated_table and bench.sims is not None:
        address += f" (simulator pid {bench.sims.pid})"
    holder = {"procedure": prep.plan.name, "out": str(prep.out.resolve())}
    lock = locks.acquire("table-idn", address, holder, ephemeral=sim,
                         touched="only *IDN? was sent to it")
    bench.held.append(lock)
    stack.callback(lock.release)
    return lock


def prove_link_survived(bench: RunBench) -> None:
    """After the guardian connected: this run's own link still answers. A controller that
    serves one connection at a time drops the older one (or refuses the newer)."""
    from labkit.core.errors import LinkLost, TableError

    try:
        bench.table.query_axes()
    except (LinkLost, TableError) as e:
        raise TableError(
            f"{bench.table_resource}: this run's connection to the controller failed as soon as "
            f"its guardian opened a second one ({e}): the controller serves one connection at a "
            "time. Set `table.guardian: none` in the station to run without a guardian (a killed "
            "run then leaves the table as it is, and the next run or `labkit stop` makes it "
            "safe)") from None


def identified_imu(station, port, clock, spared: str):
    """The IMU opened and identified, with the scaled-mode constants of its serial's units
    entry, and the note on that choice; a serial other than the station's expected one is
    refused (`spared`: what the refusal left untouched). A refused or silent unit's port is
    closed."""
    from labkit.instruments.imu400 import Imu400

    c = station.imu
    imu = Imu400(port, unit=station.imu_unit(c.expected_serial), baudrate=c.baudrate,
                 bytesize=c.bytesize, parity=c.parity, stopbits=c.stopbits, timeout_s=c.timeout_s,
                 link_timeout_s=IMU_LINK_TIMEOUT_S, clock=clock, native_rate_hz=c.native_rate_hz)
    imu.open()
    try:
        ident = imu.identify()
        expected = station.imu.expected_serial
        if expected is not None and ident.serial != expected:
            raise RunRefused(f"{port}: IMU serial {ident.serial} is not the station's expected "
                             f"serial {expected}; {spared}")
    except BaseException:
        imu.close()
        raise
    imu.unit = station.imu_unit(ident.serial)
    return imu, ident, unit_note(station, ident.serial)


def unit_note(station, serial: int) -> str | None:
    if serial in station.imu.units:
        return f"IMU SN {serial}: scaled-mode constants from the station's entry for this unit"
    return (f"IMU SN {serial}: no units entry for this serial in the station; using 'default' "
            "scaled-mode constants")


def open_table(station, resource, clock):
    from labkit.instruments.acutrol import Acl3000

    framing = "tcp" if station.is_simulated_table else station.table.framing
    table = Acl3000(resource, framing=framing, axes=station.axis_configs(), clock=clock,
                    tcp_length_byteorder=station.table.tcp_length_byteorder,
                    limit_form=station.table.limit_form, watchdog=station.table.watchdog)
    table.open()
    return table


def open_gps(station, port, clock):
    from labkit.instruments.gps_receivers import receiver_for

    gps = receiver_for(station.gps, port=port, clock=clock)
    gps.open()
    return gps


def preload(field_run: bool, virtual: bool) -> None:
    """Import what the run needs next, so it overlaps the simulators' own start-up. In virtual
    time nothing waits for the framing kernel's compiler: it is loaded only if a read is large
    enough to need it."""
    import labkit.instruments.imu400  # noqa: F401
    import labkit.procedure.engine  # noqa: F401
    import labkit.session.writer  # noqa: F401
    from labkit.instruments.imu400_codec import warm_up

    if not field_run:
        import labkit.instruments.acutrol  # noqa: F401
    if not virtual:
        warm_up()              # the framing kernel (numba), which a burst may need at once
