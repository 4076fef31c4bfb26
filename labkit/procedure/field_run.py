"""`labkit run` of a field procedure (`table: none`): the IMU and the GPS receiver, no table.

Order, as for a table run less the table: everything checked first (station, plan fitted to the
simulated drive, disk); the simulators of the drive (one vehicle world: labkit.sim.drive); the
IMU and GPS locks (no table lock, no guardian: nothing here can move by itself); the IMU
identified, then the receiver; the session (with its gps/ group) created; the engine run under
the signal handlers; the session closed with the end status and the data quality, IMU and GPS.
Every exit path ends with an end record and the console's end lines.
"""
from __future__ import annotations

import os
import secrets
from dataclasses import replace
from datetime import datetime, timedelta, timezone

from labkit.core.errors import ConfigError, LabkitError
from labkit.core.status import EndStatus
from labkit.core.station import SIM

DEFAULT_SCENARIO = "short"
GPS_FAULT_KEYS = ("corrupt_line_rate", "garbage_rate", "link_loss_at_s")


def split_gps_faults(pairs) -> tuple[dict, list]:
    """`--sim-fault gps.KEY=VALUE` items -> (GpsFaults keywords, the other items)."""
    import math

    gps, rest = {}, []
    for item in pairs or ():
        key, sep, value = str(item).partition("=")
        owner, dot, name = key.strip().rpartition(".")
        if owner != "gps":
            rest.append(item)
            continue
        if not sep or name not in GPS_FAULT_KEYS:
            raise ConfigError("--sim-fault", None, "", f"expected gps.KEY=VALUE with KEY one of "
                              f"{', '.join(GPS_FAULT_KEYS)}, got {item!r}")
        try:
            v = float(value)
        except ValueError:
            v = math.nan
        if not (math.isfinite(v) and v >= 0) or (name.endswith("_rate") and not v < 1):
            raise ConfigError("--sim-fault", None, name, f"expected a number >= 0 (a rate "
                              f"below 1), got {value.strip()!r}")
        gps[name] = v
    return gps, rest


def field_station(station, opts):
    """The station with --gps applied; a simulated IMU brings a simulated receiver along."""
    from labkit.core.station import GpsConfig

    gps = station.gps
    if opts.gps is not None:
        gps = (gps or GpsConfig()).model_copy(update={"port": opts.gps})
    elif gps is None and station.is_simulated_imu:
        gps = GpsConfig()
    station = station.model_copy(update={"gps": gps})
    if station.gps is None:
        raise ConfigError("--gps", None, "", "the field procedure records a GPS receiver and the "
                          "station has no gps: section; give --gps PORT (or sim)")
    imu_sim, gps_sim = station.is_simulated_imu, station.is_simulated_gps
    if gps_sim and station.gps.kind != "ashtech":
        raise ConfigError("--gps", None, "gps.kind", "the GPS simulator is an Ashtech Z-12: "
                          "leave gps.kind out (or ashtech) to run on it")
    if imu_sim != gps_sim:
        raise ConfigError("--gps" if imu_sim else "--imu", None, "",
                          "a simulated drive needs both the IMU and the GPS simulated (one world "
                          "moves both); give real ports for both, or sim for both")
    return station


def prepare_field(opts, prep):
    """prep (labkit.procedure.runner.Prepared) for a table: none procedure, fitted to the drive."""
    from labkit.procedure.plan import compile_plan
    from labkit.procedure.runner import check_free_space, resolve_speed

    station = field_station(prep.station, opts)
    simulated = station.is_simulated_imu
    scenario = None
    if opts.scenario is not None and not simulated:
        raise ConfigError("--scenario", None, "", "a scenario is a simulated drive: it needs "
                          "the IMU and the GPS simulated")
    if simulated:
        from labkit.sim.scenario import load_scenario
        scenario = load_scenario(opts.scenario or DEFAULT_SCENARIO)
    plan = compile_plan(str(prep.procedure.path), station, scenario)
    speed = resolve_speed(opts, not simulated)
    check_free_space(prep.out, plan)
    return replace(prep, station=station, plan=plan, speed=speed), scenario


def run_field(opts, ui, guard, prep):
    from labkit.instruments import locks
    from labkit.procedure.runner import RunResult, _identified_imu, _quiet

    prep, scenario = prepare_field(opts, prep)
    station, plan = prep.station, prep.plan
    simulated = station.is_simulated_imu
    seed = opts.seed if opts.seed is not None else secrets.randbits(31)
    sims = clock = imu = gps = writer = engine = None
    held: list = []
    result = RunResult(None, EndStatus.FAILED.value, "did not start", simulated,
                       procedure=prep.procedure)
    result.no_table = True
    try:
        guard.check()
        if simulated:
            from labkit.sim.serve import SimConfig, spawn_subprocess
            sims = spawn_subprocess(SimConfig(
                speed=prep.speed, seed=seed, scenario=opts.scenario or DEFAULT_SCENARIO,
                imu_faults=opts.sim_imu_faults,
                gps=({"faults": opts.sim_gps_faults} if opts.sim_gps_faults else None))
            ).wait_ready()
            clock = sims.make_clock()
        else:
            from labkit.core.clock import RealClock
            clock = RealClock()
        imu_port = sims.imu_port if simulated else station.imu.port
        gps_port = sims.gps_port if simulated else station.gps.port
        ui.banner(station, prep, sims)
        holder = {"procedure": plan.name, "out": str(prep.out.resolve())}
        tag = f" (simulator pid {sims.pid})" if sims is not None else ""
        for kind, address in (("imu", imu_port), ("gps", gps_port)):
            real = os.path.realpath(address) if os.path.exists(address) else address
            held.append(locks.acquire(kind, real + tag, holder, ephemeral=simulated))
        guard.check()
        imu, ident, unit_note = _identified_imu(station, imu_port, clock, "not recording")
        gps = _open_gps(station, gps_port, clock)
        gps_ident = gps.identify()
        guard.check()
        writer, t0_s = _create_field_session(opts, station, prep, ident, gps_ident, sims, seed,
                                             clock, unit_note, scenario, gps_port)
        from labkit.procedure.field import FieldEngine
        engine = FieldEngine(plan, imu, gps, writer, clock, t0_s=t0_s, ui=ui)
        guard.engine = engine
        ui.attach(clock, t0_s)
        if unit_note:
            engine.event(unit_note, "warning" if "default" in unit_note else "info")
        _note_start(engine, scenario, sims, t0_s)
        if guard.pending is not None:
            engine.request_stop(guard.pending[0], immediate=True)
        with ui.live():
            end = engine.run()
        result = _finish_field(writer, engine, end, simulated, prep)
    except LabkitError as e:
        if engine is None:
            raise                                 # nothing recorded yet: a plain refusal
        result.error = str(e)
    finally:
        if engine is not None and not engine.shut_down:
            _quiet(engine.shutdown)
        for dev in (imu, gps):
            if dev is not None:
                _quiet(dev.close)
        if writer is not None and not writer.closed:
            _quiet(lambda: writer.close("failed", result.error or "labkit stopped before the run "
                                                                  "ended"))
        if clock is not None and hasattr(clock, "close"):
            _quiet(clock.close)
        if sims is not None:
            sims.stop()
        for lock in held:
            lock.release()
    return result


def _open_gps(station, port, clock):
    from labkit.instruments.gps_receivers import receiver_for

    gps = receiver_for(station.gps, port=port, clock=clock)
    gps.open()
    return gps


def _note_start(engine, scenario, sims, t0_s) -> None:
    if scenario is None:
        return
    drive = sims.truth["drive"]
    parked = drive["parked_at_start_s"]
    engine.event(f"simulated drive {scenario.name!r}: the session starts {t0_s:.3f} s into it; "
                 f"the car moves off at session time {parked - t0_s:.3f} s, the drive ends at "
                 f"{drive['duration_s'] - t0_s:.3f} s")
    from labkit.procedure.plan import START_ALLOWANCE_S
    if t0_s > START_ALLOWANCE_S:
        engine.event(f"the run took {t0_s:.1f} s to start, more than the {START_ALLOWANCE_S:g} s "
                     "allowed for: the parked record holds the first moments of the drive",
                     "warning")


def _create_field_session(opts, station, prep, ident, gps_ident, sims, seed, clock, unit_note,
                          scenario, gps_port):
    from labkit.procedure.runner import run_metadata
    from labkit.session.writer import SessionWriter

    plan = prep.plan
    t0_s = clock.now()
    simulated = sims is not None
    if scenario is not None:
        # A simulated drive's host clock is the simulation's: the session starts at the
        # scenario's UTC plus the world time already gone, so one seed gives one session.
        start = (datetime.fromtimestamp(scenario.start_posix_s, timezone.utc)
                 + timedelta(seconds=t0_s))
    else:
        start = datetime.now(timezone.utc)
    g = station.gps
    lever = (sims.truth["drive"]["lever_arm_m"] if scenario is not None else list(g.lever_arm_m))
    meta = {
        **run_metadata(opts, station, prep, sims, seed, clock, unit_note),
        "sim_world_t0_s": t0_s if simulated else None,
        "sim_scenario": scenario.name if scenario is not None else None,
        "table": "none",
        "table_resource": None,
        "guardian": False,
        "gps_port": g.port,
        "gps_kind": g.kind,
        "gps_period_s": plan.gps_step.period_s if plan.gps_step is not None else None,
        "lever_arm_m": [float(v) for v in lever],
    }
    writer = SessionWriter.create(prep.out, start_utc=start, procedure_name=plan.name,
                                  imu_serial=ident.serial, mounting_id=opts.mounting,
                                  metadata=meta, procedure_text=plan.procedure_text,
                                  station_yaml=station.snapshot_yaml(), gps=True)
    writer.set_identity(ident.serial, ident.firmware, None)
    writer.set_gps_identity({"kind": gps_ident.kind, "model": gps_ident.model,
                             "firmware": gps_ident.firmware, "details": gps_ident.details})
    return writer, t0_s


def _finish_field(writer, engine, end, simulated, prep):
    from labkit.procedure.runner import RunResult, _write_sidecar, quality_summary
    from labkit.session.layout import sidecar_path

    q = quality_summary(engine)
    q.pop("telemetry_rows", None)
    q.update(engine.gps_quality())
    result = RunResult(writer.path, end.status.value, end.reason, simulated, table_safe=None,
                       table_state="no table (field run)", quality=q, procedure=prep.procedure)
    result.no_table = True
    extra = {"safe_stop": None, "table": "none", "found_live": None, "data_quality": q}
    try:
        if engine.clock_model is not None:
            writer.set_clock_model(engine.clock_model)
        writer.close(end.status.value, end.reason, end.traceback, extra=extra)
    except Exception as e:  # a full disk surfaces here: keep the end record beside the file
        why = " ".join(str(e).split())
        result.error = (f"{writer.path}: writing the session failed ({why}); the run ended "
                        f"'{end.status.value}'")
        _write_sidecar(sidecar_path(writer.path, "end"), {"status": end.status.value,
                                                          "reason": end.reason, "error": why,
                                                          **extra})
        result.hdf5_write_failed = True
    return result
