"""Read by mypy, never run: each real driver and each test double handed to the engine is
assigned to the contract it stands for, so one that drifts from its Protocol fails type checking
(tests/test_types.py runs mypy with the pyproject configuration, which lists this file)."""
from __future__ import annotations

from labkit.core.clock import Clock, LockstepClock, RealClock, SimClock, WallClock
from labkit.instruments.acutrol import Acl3000, _VisaLink
from labkit.instruments.ashtech_z12 import AshtechZ12
from labkit.instruments.imu400 import Imu400
from labkit.instruments.nmea_gps import NmeaGps
from labkit.instruments.protocols import Gps, Imu, SerialPort, Table
from labkit.testing import ScriptedResource, ScriptedSerial, SimulatedBench, StepClock, VirtualLab


# -- the real drivers -----------------------------------------------------------------------------
def imu400(x: Imu400) -> Imu:
    return x


def acl3000(x: Acl3000) -> Table:
    return x


def nmea_gps(x: NmeaGps) -> Gps:
    return x


def ashtech_z12(x: AshtechZ12) -> Gps:
    return x


# -- what the drivers are handed: ports, resources, clocks -----------------------------------------
def scripted_serial(x: ScriptedSerial) -> SerialPort:
    return x


def scripted_resource(x: ScriptedResource) -> _VisaLink:
    return x


def wall_clock(x: WallClock) -> Clock:
    return x


def real_clock(x: RealClock) -> Clock:
    return x


def sim_clock(x: SimClock) -> Clock:
    return x


def lockstep_clock(x: LockstepClock) -> Clock:
    return x


def step_clock(x: StepClock) -> Clock:
    return x


def virtual_lab_clock(x: VirtualLab) -> Clock:
    return x.clock


# -- what the in-process bench hands the engine ----------------------------------------------------
def bench_imu(x: SimulatedBench) -> Imu:
    return x.imu


def bench_table(x: SimulatedBench) -> Table:
    return x.table


def bench_clock(x: SimulatedBench) -> Clock:
    return x.clock
