"""ACL command lines for the ACL3000 controller, built as plain strings (no I/O), and the
controller's mode vocabulary.

These are the lines labkit sends: the plan compiler (labkit.procedure.plan) forms every command
of a run with them, checked against the station first, and the driver sends what the plan
carries. `labkit check` prints them without touching the table. The short forms are unambiguous
prefixes of the full mnemonics (`:Dem:Pos` = `:Demand:Position`). Lines that move several axes
are chained with `;` so the controller starts them in the same frame.
"""
from __future__ import annotations

import re
from dataclasses import dataclass
from typing import Iterable, Mapping

from labkit.core.axes import AxisKey, AxisLimits
from labkit.core.station import LimitForm

DEFAULT_LIMIT_FORM = LimitForm()


@dataclass(frozen=True)
class AclMode:
    """One controller mode: its `:Limit` letter, its word and the `:Mode?` answers read as it.
    The word is what labkit reports (`AxisState.mode`) and what goes out for a station whose
    limit form asks for words (public drivers send `rate` and `pos`; the controller takes any
    unambiguous prefix). The manual shows one-letter answers, public drivers see words: both
    are read, in any case."""

    letter: str | None           # the profiler mode letter; None: no limit of its own
    word: str
    replies: tuple[str, ...]     # upper case


# The controller's mode vocabulary, the one place labkit names it. The letter `A` is the
# absolute-rate profiler in `:Limit` lines; a one-letter `:Mode?` answer `A` is read as abort,
# the mode of an axis stopped by an opened interlock or a fault (which of the two the controller
# means by it is not confirmed; labkit never selects absolute rate).
MODES = (AclMode("P", "position", ("P", "POSITION")),
         AclMode("R", "rate", ("R", "RATE")),
         AclMode("A", "arate", ("ARATE",)),
         AclMode("S", "synthesis", ("S", "SYNTHESIS")),
         AclMode("T", "tracking", ("T", "TRACKING")),
         AclMode("O", "off", ("O", "OFF")),
         AclMode(None, "abort", ("A", "ABORT")))
PROFILER_MODES = tuple(m.letter for m in MODES if m.letter is not None)   # P R A S T O
_BY_LETTER = {m.letter: m for m in MODES if m.letter is not None}
_BY_REPLY = {r: m.word for m in MODES for r in m.replies}
# `:Interlock?` answers, words or letters
_INTERLOCKS = {"C": "close", "CLOSE": "close", "CLOSED": "close", "O": "open", "OPEN": "open",
               "F": "fault", "FAULT": "fault"}


def mode_word(letter: str) -> str:
    """The word of a profiler mode letter (`R` -> `rate`)."""
    return _BY_LETTER[letter].word


def mode_of_reply(text: str) -> str:
    """A `:Mode?` answer as the mode's word; one labkit does not know, lower-cased as it came."""
    t = text.strip()
    return _BY_REPLY.get(t.upper(), t.lower())


def interlock_of_reply(text: str) -> str:
    """An `:Interlock?` answer: close, open or fault; one labkit does not know, lower-cased."""
    t = text.strip()
    return _INTERLOCKS.get(t.upper(), t.lower())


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
    return ["*CLS", ":Util:Lock ON", ":Util:Form Float", ":Int:Reset",
            _chain(":Mode:Off", map(str, axis_numbers))]


def commands_servo(axis_numbers, on: bool) -> list[str]:
    """Servo on: OFF mode then interlock closed (the axis holds). Off: OFF mode then open."""
    n = [str(a) for a in axis_numbers]
    return [_chain(":Mode:Off", n), _chain(":Int:Close" if on else ":Int:Open", n)]


def commands_move_to(demands_deg: dict[int, float]) -> list[str]:
    d = _chain(":Dem:Pos", (f"{a},{num(v)}" for a, v in demands_deg.items()))
    return [d + ";" + _chain(":Mode:Pos", map(str, demands_deg))]


def commands_rate(axis_number: int, rate_dps: float) -> list[str]:
    return [f":Dem:Rate {axis_number},{num(rate_dps)};:Mode:Rate {axis_number}"]


def commands_stop(axis_numbers) -> list[str]:
    """OFF mode: brake at the OFF limit and hold position."""
    return [_chain(":Mode:Off", map(str, axis_numbers))]


def commands_safe_stop(axis_numbers) -> list[str]:
    """One unit per line, so that one refused axis does not keep the others running."""
    n = [str(a) for a in axis_numbers]
    return [f":Mode:Off {a}" for a in n] + [f":Int:Open {a}" for a in n] + [":Util:Lock OFF"]


def query_axis_state(axis_numbers) -> str:
    """Mode then interlock of every axis, one round trip: `Off;Off;Off;Open;Open;Open`."""
    n = list(axis_numbers)
    return ":" + ";".join(f"Mode? {a}" for a in n) + ";:" + ";".join(f"Int? {a}" for a in n)


# --- station limits: what the controller is told at start, and how it is asked back ----------

def _mode_arg(letter: str, form: LimitForm) -> str:
    return letter if form.mode_names == "letters" else mode_word(letter)


def limit_mode_lines(axis_number: int, letter: str, rate_dps: float, accel_dps2: float,
                     form: LimitForm = DEFAULT_LIMIT_FORM) -> list[str]:
    """One profiler mode's rate and acceleration limit of one axis, in the station's form."""
    m, rate, acc = _mode_arg(letter, form), num(rate_dps), num(accel_dps2)
    if form.style == "combined":
        return [f":Limit {axis_number},{m},{rate},{acc}"]
    return [f":Limit:Rate {m},{axis_number},{rate}", f":Limit:Acceleration {m},{axis_number},{acc}"]


def limit_program_lines(limits: Mapping[AxisKey, AxisLimits],
                        form: LimitForm = DEFAULT_LIMIT_FORM) -> list[str]:
    """Every axis's max rate and acceleration for each profiler mode of the form, then High and
    Low position on limited axes. One unit per line: each is acknowledged (or refused) alone."""
    out: list[str] = []
    for a in limits.values():
        n = a.number
        for letter in form.modes:
            out += limit_mode_lines(n, letter, a.max_rate_dps, a.max_accel_dps2, form)
        bounds = a.position_bounds()
        if bounds is not None:
            low_deg, high_deg = bounds
            out += [f":Limit:HighPosition {n},{num(high_deg)}",
                    f":Limit:LowPosition {n},{num(low_deg)}"]
    return out


@dataclass(frozen=True)
class _Ask:
    """One query unit of a read-back line and what its reply means."""

    unit: str
    mode: str | None        # profiler mode letter; None for a position limit
    what: str               # 'mode' (rate,acc[,jerk]), 'rate', 'accel', 'high', 'low'


def _readback_plan(limits: Mapping[AxisKey, AxisLimits],
                   form: LimitForm) -> list[tuple[AxisKey, str, list[_Ask]]]:
    """(axis name, line, units) per axis: one round trip per axis, units chained in the line."""
    plan: list[tuple[AxisKey, str, list[_Ask]]] = []
    for name, a in limits.items():
        n, asks = a.number, []
        for letter in form.modes:
            m = _mode_arg(letter, form)
            if form.style == "combined":
                asks.append(_Ask(f"Limit? {n},{m}", letter, "mode"))
            else:
                asks += [_Ask(f"Rate? {m},{n}", letter, "rate"),
                         _Ask(f"Acceleration? {m},{n}", letter, "accel")]
        pos = ([_Ask(f"HighPosition? {n}", None, "high"), _Ask(f"LowPosition? {n}", None, "low")]
               if a.limited else [])
        if form.style == "combined":
            line = ":" + ";".join(x.unit for x in asks)
            line += ";:Limit:" + ";".join(x.unit for x in pos) if pos else ""
        else:
            line = ":Limit:" + ";".join(x.unit for x in asks + pos)
        plan.append((name, line, asks + pos))
    return plan


def limit_readback_queries(limits: Mapping[AxisKey, AxisLimits],
                           form: LimitForm = DEFAULT_LIMIT_FORM) -> list[str]:
    """The query lines that read back what `limit_program_lines` set, one line per axis."""
    return [line for _, line, _ in _readback_plan(limits, form)]


@dataclass(frozen=True)
class ModeLimits:
    rate_dps: float
    accel_dps2: float


@dataclass(frozen=True)
class AxisLimitReadback:
    """What the controller holds for one axis."""

    number: int
    modes: dict[str, ModeLimits]              # profiler mode letter -> limits
    position_min_deg: float | None = None     # None: not asked (continuous axis) or no limit
    position_max_deg: float | None = None


@dataclass(frozen=True)
class LimitReadback:
    """The controller's limits as read back, and every way they differ from the station's."""

    axes: dict[str, AxisLimitReadback]
    mismatches: tuple[str, ...] = ()
    queries: tuple[str, ...] = ()

    @property
    def matches(self) -> bool:
        return not self.mismatches


_NO_LIMIT = 1e37         # the controller prints 1.0E+38 for "no position limit"
_TOKEN = re.compile(r"[+-]?(\d+)?(?:\.(\d*))?(?:[eE]([+-]?\d+))?$")


def _printed(token: str, where: str) -> tuple[float, float]:
    """(value, one unit in the last printed digit) of a number as the controller printed it."""
    t = token.strip()
    m = _TOKEN.match(t)
    if not t or not m or not (m.group(1) or m.group(2)):
        raise ValueError(f"{where}: {token!r} is not a number")
    decimals, exp = len(m.group(2) or ""), int(m.group(3) or 0)
    return float(t), 10.0 ** (exp - decimals)


def _differs(sent: float, read: float, step: float) -> bool:
    # Sent as num() text (rounded to 1e-6, error <= 5e-7), printed back rounded to `step` (error
    # <= step/2): equal values differ by at most their sum; 1e-9 relative covers binary round-off.
    return abs(sent - read) > step / 2 + 5e-7 + 1e-9 * abs(sent)


def parse_limit_readback(limits: Mapping[AxisKey, AxisLimits], replies: Iterable[str],
                         form: LimitForm = DEFAULT_LIMIT_FORM,
                         overrides: Mapping[tuple, tuple] | None = None) -> LimitReadback:
    """Read-back replies (one per `limit_readback_queries` line) against the station's limits,
    or, for an (axis name, mode letter) in `overrides`, against its (rate, acceleration): what
    a step told the controller since. ValueError when a reply does not have the shape its
    query asks for."""
    overrides = overrides or {}
    plan, replies = _readback_plan(limits, form), list(replies)
    if len(replies) != len(plan):
        raise ValueError(f"{len(plan)} limit read-back replies expected, got {len(replies)}")
    axes: dict[str, AxisLimitReadback] = {}
    bad = []
    for (name, line, asks), reply in zip(plan, replies):
        a = limits[name]
        parts = reply.split(";")
        if len(parts) != len(asks):
            raise ValueError(f"reply to {line!r} has {len(parts)} part(s) for {len(asks)} queries: {reply!r}")
        rates, accels, pos = {}, {}, {}
        for ask, part in zip(asks, parts):
            where = f"reply {part!r} to {ask.unit!r}"
            vals = [_printed(v, where) for v in part.split(",")]
            if len(vals) not in ((2, 3) if ask.what == "mode" else (1,)):
                shape = "rate,acceleration[,jerk]" if ask.what == "mode" else "one number"
                raise ValueError(f"{where}: expected {shape}")
            if ask.what in ("mode", "rate"):
                rates[ask.mode] = vals[0]
            if ask.what == "mode":
                accels[ask.mode] = vals[1]
            elif ask.what == "accel":
                accels[ask.mode] = vals[0]
            elif ask.what in ("high", "low"):
                pos[ask.what] = vals[0]
        label = f"{name} axis ({a.number})"
        for letter in form.modes:
            want_rate, want_acc = overrides.get((name, letter), (a.max_rate_dps, a.max_accel_dps2))
            for what, want, (got, step), unit in (("rate", want_rate, rates[letter], "deg/s"),
                                                  ("acceleration", want_acc, accels[letter], "deg/s^2")):
                if _differs(want, got, step):
                    bad.append(f"{label} mode {letter} {what}: sent {num(want)} {unit}, "
                               f"controller holds {got:g} {unit}")
        for what, want_deg in (("high", a.position_max_deg), ("low", a.position_min_deg)):
            # `pos` holds a reply only for a limited axis, whose bounds are both set
            if what in pos and want_deg is not None and _differs(want_deg, *pos[what]):
                bad.append(f"{label} {what} position limit: sent {num(want_deg)} deg, controller holds "
                           f"{pos[what][0]:g} deg")
        held = {k: (v[0] if abs(v[0]) < _NO_LIMIT else None) for k, v in pos.items()}
        axes[name] = AxisLimitReadback(
            a.number, {m: ModeLimits(rates[m][0], accels[m][0]) for m in form.modes},
            position_min_deg=held.get("low"), position_max_deg=held.get("high"))
    return LimitReadback(axes, tuple(bad), tuple(line for _, line, _ in plan))
