"""Start both simulators over one simulated world, in this process or in a child process.

`labkit run` on simulators uses a child process so the instruments live outside the process under
test, exactly as real ones do, and keep running (and logging) if labkit itself is killed. The child
prints one JSON line with the addresses and its clock, then serves until its stdin closes (every
process holding it has gone: the run and its guardian). It runs in a session of its own, so a
closed terminal or a signal to the run's process group does not take the table away from the
run's safe stop.

With a scenario (`SimConfig.scenario`, a built-in name or a file) the world is a drive
(labkit.sim.drive): the vehicle world moves the IMU and feeds the GPS receiver, and there is no
table simulator, as there is no table in a car.

The world's clock is virtual (`speed` None: the lockstep hub of labkit.sim.lockstep, as fast as
the traffic allows, the same bytes for one seed at any machine load) or a scaled wall clock.
"""
from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import threading
from dataclasses import asdict, dataclass, field

import numpy as np

from labkit.core.clock import LockstepClock, SimClock
from labkit.core.jsonconv import to_jsonable
from labkit.core.site import Site
from labkit.sim.world import HeldGimbal, World


@dataclass
class SimConfig:
    speed: float | None = None        # None: virtual time (lockstep); a number: x wall time
    seed: int = 0
    site: Site = field(default_factory=Site)
    framing: str = "tcp"
    table_log_path: str | None = None
    mount_misalignment_deg: tuple = (0.0, 0.0, 0.0)
    imu_faults: dict = field(default_factory=dict)     # keyword arguments of ImuFaults
    table_faults: dict = field(default_factory=dict)   # keyword arguments of TableFaults
    imu_serial: int = 0x00A1B2C3
    # The simulated unit: ImuErrorModel field overrides, and its counter and read pattern
    # (labkit.sim.imu_link.split_sim_unit; a station units entry's sim_errors); empty: defaults.
    imu_errors: dict = field(default_factory=dict)
    # None: no GPS receiver. A dict: keyword arguments of GpsSimulator (start_utc as ISO 8601
    # text, faults as GpsFaults keywords), e.g. {"messages": ["POS"], "period_s": 0.5}.
    gps: dict | None = None
    # A drive (labkit.sim.scenario: built-in name or file): the vehicle world drives the IMU and
    # the GPS simulators (started with defaults if `gps` is None), and no table is simulated.
    scenario: str | None = None
    # Another program fills the session's disk: {"folder", "fill_at_s", "leave_bytes"}.
    disk: dict | None = None


@dataclass
class SimHandle:
    imu_port: str
    table_resource: str | None         # None: a drive, no table simulated
    clock_info: dict               # {"kind": "lockstep", "address"} or {"kind": "wall", speed, t0}
    truth: dict
    table_log_path: str | None = None
    _stop: object = None
    _proc: subprocess.Popen | None = None
    imu_sim: object = None      # the simulator objects, when they run in this process
    table_sim: object = None
    hub: object = None

    @property
    def virtual(self) -> bool:
        return self.clock_info["kind"] == "lockstep"

    @property
    def speed(self) -> float | None:
        return self.clock_info.get("speed")

    def make_clock(self):
        """The clock a process talking to these simulators must use."""
        if self.virtual:
            return LockstepClock(self.clock_info["address"])
        return SimClock(speed=self.clock_info["speed"], t0_mono_s=self.clock_info["t0_mono_s"])

    @property
    def stdin_fd(self) -> int | None:
        """The write end of the child's stdin: a guardian holding it keeps the simulators up."""
        return self._proc.stdin.fileno() if self._proc is not None else None

    gps_port: str | None = None  # the GPS simulator's pty (SimConfig.gps set)
    gps_sim: object = None

    @property
    def pid(self) -> int:
        """The simulators' process (this one when they run on threads here)."""
        return self._proc.pid if self._proc is not None else os.getpid()

    def release(self) -> None:
        """Let go of a child process's simulators without waiting: another holder of their
        stdin (a guardian still stopping the table) keeps them until it is done."""
        if self._proc is not None:
            proc, self._proc = self._proc, None
            try:
                proc.stdin.close()
            except OSError:
                pass

    def stop(self) -> None:
        if self._stop is not None:
            self._stop()
            self._stop = None
        if self.hub is not None:
            self.hub.close()
            self.hub = None
        if self._proc is not None:
            proc, self._proc = self._proc, None
            try:
                proc.stdin.close()
            except OSError:
                pass
            try:
                proc.wait(timeout=5)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.stop()


def start_in_process(cfg: SimConfig) -> SimHandle:
    """The simulators on threads of this process (tests, and the child of start_subprocess)."""
    hub = None
    if cfg.speed is None:
        from labkit.sim.lockstep import LockstepHub
        hub = LockstepHub()
        clock, clock_info = hub.clock, {"kind": "lockstep", "address": hub.address}
    else:
        clock = SimClock(speed=cfg.speed)
        clock_info = {"kind": "wall", "speed": clock.speed, "t0_mono_s": clock.t0_mono_s}
    try:
        if cfg.scenario is not None:
            return _start_drive(cfg, hub, clock, clock_info)
        return _start_lab(cfg, hub, clock, clock_info)
    except BaseException:
        if hub is not None:
            hub.close()
        raise


def _start_lab(cfg: SimConfig, hub, clock, clock_info) -> SimHandle:
    from labkit.sim.acutrol import TableFaults, TableSimulator

    world = World(clock=clock, site=cfg.site,
                  mount_misalignment_rad=tuple(np.deg2rad(cfg.mount_misalignment_deg)))
    table = TableSimulator(world, framing=cfg.framing, faults=TableFaults(**cfg.table_faults),
                           log_path=cfg.table_log_path, hub=hub)
    resource = table.start()
    imu = _imu_simulator(world, cfg, hub)
    port = imu.start()
    gps = _start_gps(world, cfg.gps, hub) if cfg.gps is not None else None
    filler = _fill_disk_later(cfg.disk, clock, hub) if cfg.disk else None

    def stop():
        if filler is not None:
            filler.stop()
            remove_filler(cfg.disk["folder"])
        if gps is not None:
            gps.stop()
        imu.stop()
        table.stop()

    truth = {"seed": cfg.seed, "imu": to_jsonable(getattr(imu, "truth", {})),
             "mount_misalignment_deg": list(cfg.mount_misalignment_deg),
             "static_zero": _static_zero_offsets(world, imu),
             "sensor": to_jsonable(imu.sensor_truth()),
             "errors": to_jsonable(asdict(imu.errors))}
    return SimHandle(port, resource, clock_info, truth, cfg.table_log_path, stop,
                     imu_sim=imu, table_sim=table, gps_port=gps.path if gps else None,
                     gps_sim=gps, hub=hub)


def _imu_simulator(world, cfg: SimConfig, hub, **kw):
    """The simulated unit: the config's faults, error model, counter and read pattern."""
    from labkit.sim.imu400 import ImuFaults, ImuSimulator
    from labkit.sim.imu_errors import ImuErrorModel
    from labkit.sim.imu_link import split_sim_unit

    errors, bench = split_sim_unit(cfg.imu_errors or {})
    return ImuSimulator(world, seed=cfg.seed, faults=ImuFaults(**cfg.imu_faults),
                        serial_number=cfg.imu_serial, hub=hub,
                        errors=ImuErrorModel.from_mapping(errors), **bench.simulator_kwargs(),
                        **kw)


def _start_drive(cfg: SimConfig, hub, clock, clock_info) -> SimHandle:
    """A car on the scenario's road: the IMU and the GPS receiver on one vehicle world."""
    from labkit.sim.drive import IMU_POWER_ON_S, start_drive

    drive = start_drive(cfg.scenario, cfg.seed, clock=clock)
    sc = drive.scenario
    imu = _imu_simulator(drive.world, cfg, hub, power_on_at_s=IMU_POWER_ON_S)
    port = imu.start()
    # In virtual time the receiver starts with its output off, as the driver leaves it before
    # configuring it: a line sent before a host opens the pty would be flushed by the open,
    # unseen by the clock's byte counts. On wall time it talks at once, for a terminal.
    options = {"messages": ["POS"] if hub is None else [], "period_s": 1.0 / sc.gps.rate_hz,
               "seed": cfg.seed, **(cfg.gps or {})}
    options.setdefault("start_utc", sc.start_utc)
    options.setdefault("clock_offset_s", sc.gps.clock_offset_s)
    options["source"] = drive.gps
    try:
        gps = _start_gps(drive.world, options, hub)
    except BaseException:
        imu.stop()
        raise

    def stop():
        gps.stop()
        imu.stop()

    truth = {"seed": cfg.seed, "imu": to_jsonable(getattr(imu, "truth", {})),
             "drive": drive.truth()}
    return SimHandle(port, None, clock_info, truth, None, stop, imu_sim=imu,
                     gps_port=gps.path, gps_sim=gps, hub=hub)


def remove_filler(folder) -> None:
    from labkit.sim.disk import remove

    remove(folder)


def _fill_disk_later(disk: dict, clock, hub):
    from labkit.sim.disk import fill
    from labkit.sim.timed import TimedActions

    actions = TimedActions(clock, hub, "disk")
    actions.at(float(disk["fill_at_s"]),
               lambda t: fill(disk["folder"], int(disk.get("leave_bytes", 256 << 10))))
    actions.start()
    return actions


def _start_gps(world, options: dict, hub=None):
    from labkit.core.gpstime import parse_utc
    from labkit.sim.gps import GpsFaults, GpsSimulator

    kw = dict(options)
    if isinstance(kw.get("start_utc"), str):
        kw["start_utc"] = parse_utc(kw["start_utc"])
    if isinstance(kw.get("faults"), dict):
        kw["faults"] = GpsFaults(**kw["faults"])
    sim = GpsSimulator(world, kw.pop("source", None), hub=hub, **kw)
    sim.start()
    return sim


def _static_zero_offsets(world: World, imu) -> dict:
    """The constant errors a static calibration with the table at (0, 0, 0) should recover."""
    from labkit.sim.imu_errors import constant_offsets

    table = world.gimbals
    world.gimbals = {a: HeldGimbal() for a in table}
    try:
        omega_rps, f_mps2 = world.imu_inputs([0.0])
    finally:
        world.gimbals = table
    u = imu.unit
    gyro_dps, accel_mps2 = constant_offsets(imu.errors, imu.truth.turn_on,
                                            np.rad2deg(omega_rps[0]), f_mps2[0],
                                            u.rate_range_dps, u.g_range, u.g_mps2)
    return {"gyro_drift_dps": gyro_dps.tolist(), "accel_bias_mps2": accel_mps2.tolist(),
            "note": "bias + scale factor, misalignment and non-linearity at the static input; "
                    "excludes the warm-up transient and in-run wander"}


def start_subprocess(cfg: SimConfig, timeout_s: float = 60.0) -> SimHandle:
    """Run the simulators in a child process; returns once both are listening."""
    return spawn_subprocess(cfg).wait_ready(timeout_s)


@dataclass
class BootingSims:
    """The simulators' child process, started; wait_ready() once its addresses are needed."""

    proc: subprocess.Popen

    def wait_ready(self, timeout_s: float = 60.0) -> SimHandle:
        proc = self.proc
        line = _readline_with_timeout(proc, timeout_s)
        if not line:
            proc.kill()
            raise RuntimeError("the simulators did not start (no address line from the child "
                               "process)")
        info = json.loads(line)
        return SimHandle(info["imu_port"], info.get("table_resource"), info["clock"], info["truth"],
                         info.get("table_log_path"), None, proc, gps_port=info.get("gps_port"))


def spawn_subprocess(cfg: SimConfig) -> BootingSims:
    args = [sys.executable, "-m", "labkit.sim.serve", "--json", json.dumps(to_jsonable(cfg))]
    return BootingSims(subprocess.Popen(args, stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                        text=True, start_new_session=True))


def _readline_with_timeout(proc, timeout_s):
    out = []
    t = threading.Thread(target=lambda: out.append(proc.stdout.readline()), daemon=True)
    t.start()
    t.join(timeout_s)
    return out[0] if out else ""


def _config_from_json(text: str) -> SimConfig:
    d = json.loads(text)
    d["site"] = Site(**d.get("site", {}))
    d["mount_misalignment_deg"] = tuple(d.get("mount_misalignment_deg", (0, 0, 0)))
    return SimConfig(**d)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m labkit.sim.serve")
    p.add_argument("--json", required=True, help="SimConfig as JSON")
    a = p.parse_args(argv)
    cfg = _config_from_json(a.json)
    # The run owns the signals; the simulators end when every holder of stdin lets go.
    for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP, signal.SIGQUIT):
        signal.signal(sig, signal.SIG_IGN)
    handle = start_in_process(cfg)
    print(json.dumps({"imu_port": handle.imu_port, "table_resource": handle.table_resource,
                      "clock": handle.clock_info, "truth": handle.truth,
                      "table_log_path": cfg.table_log_path, "gps_port": handle.gps_port}), flush=True)
    try:
        # stdin closes when the parent exits, however it exits (even kill -9).
        while sys.stdin.read(1):
            pass
    finally:
        handle.stop()
    # Everything is closed and written: skip the interpreter's teardown, which the run that
    # waits for this process would otherwise sit through.
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(0)


if __name__ == "__main__":
    sys.exit(main())
