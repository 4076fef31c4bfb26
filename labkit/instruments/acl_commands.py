"""ACL command lines for the ACL3000 controller, built as plain strings (no I/O).

`labkit check` prints these to show a procedure's plan without touching the table. The short forms
are unambiguous prefixes of the full mnemonics (`:Dem:Pos` = `:Demand:Position`). Lines that move
several axes are chained with `;` so the controller starts them in the same frame.
"""
from __future__ import annotations

from typing import Iterable


LIMIT_MODES = {"P": "position", "R": "rate", "A": "absolute rate", "S": "synthesis",
               "T": "tracking", "O": "off"}
MAX_DELTA_DEG = 180.0  # larger relative moves would take the short way round


def num(x: float) -> str:
    """Fixed-point text, six decimals at most (0.0036 arcsec), no trailing zeros."""
    s = f"{float(x):.6f}".rstrip("0").rstrip(".")
    return "0" if s in ("-0", "") else s


def _chain(cmd: str, items: Iterable[str]) -> str:
    """`:Sub:Leaf a;Leaf b` - one line, the later units relative to the same subsystem."""
    sub, leaf = cmd.rsplit(":", 1)
    return sub + ":" + ";".join(f"{leaf} {it}" for it in items)


def commands_start(axis_numbers) -> list[str]:
    """Status cleared, exclusive remote control, ASCII replies, latched faults reset, axes in OFF."""
    return ["*CLS", ":Util:Lock ON", ":Util:Form Float", ":Int:Reset", _chain(":Mode:Off", map(str, axis_numbers))]


def commands_servo(axis_numbers, on: bool) -> list[str]:
    """Servo on: OFF mode then interlock closed (the axis holds). Off: OFF mode then open."""
    n = [str(a) for a in axis_numbers]
    return [_chain(":Mode:Off", n), _chain(":Int:Close" if on else ":Int:Open", n)]


def commands_move_to(demands_deg: dict[int, float]) -> list[str]:
    d = _chain(":Dem:Pos", (f"{a},{num(v)}" for a, v in demands_deg.items()))
    return [d + ";" + _chain(":Mode:Pos", map(str, demands_deg))]


def commands_move_by(deltas_deg: dict[int, float]) -> list[str]:
    d = _chain(":Dem:Delta", (f"{a},{num(v)}" for a, v in deltas_deg.items()))
    return [d + ";" + _chain(":Mode:Pos", map(str, deltas_deg))]


def commands_rate(axis_number: int, rate_dps: float) -> list[str]:
    return [f":Dem:Rate {axis_number},{num(rate_dps)};:Mode:Rate {axis_number}"]


def commands_sine(axis_number: int, amplitude_deg: float, frequency_hz: float, phase_deg: float) -> list[str]:
    """Oscillator demand then synthesis mode; the controller enters it from position mode."""
    return [f":Dem:Osc {axis_number},{num(amplitude_deg)},{num(frequency_hz)},{num(phase_deg)};"
            f":Mode:Synth {axis_number}"]


def commands_stop(axis_numbers) -> list[str]:
    """OFF mode: brake at the OFF limit and hold position."""
    return [_chain(":Mode:Off", map(str, axis_numbers))]


def commands_safe_stop(axis_numbers) -> list[str]:
    """One unit per line, so that one refused axis does not keep the others running."""
    n = [str(a) for a in axis_numbers]
    return [f":Mode:Off {a}" for a in n] + [f":Int:Open {a}" for a in n] + [":Util:Lock OFF"]


def commands_limits(axis_number: int, mode: str, rate_dps: float, accel_dps2: float, jerk=None) -> list[str]:
    args = [str(axis_number), mode, num(rate_dps), num(accel_dps2)] + ([num(jerk)] if jerk is not None else [])
    return [":Limit " + ",".join(args)]


def commands_position_limits(axis_number: int, low_deg: float, high_deg: float) -> list[str]:
    """Soft position limits: the controller trips the axis (fault latched) at either one."""
    return [f":Limit:LowPosition {axis_number},{num(low_deg)}",
            f":Limit:HighPosition {axis_number},{num(high_deg)}"]


def query_limits(axis_number: int, mode: str) -> str:
    """Rate, acceleration and jerk limit of one profiler mode: `rate,acc,jerk`."""
    return f":Limit? {axis_number},{mode}"


def query_axis_state(axis_numbers) -> str:
    """Mode then interlock of every axis, one round trip: `Off;Off;Off;Open;Open;Open`."""
    n = list(axis_numbers)
    return ":" + ";".join(f"Mode? {a}" for a in n) + ";:" + ";".join(f"Int? {a}" for a in n)
