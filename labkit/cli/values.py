"""Option values checked as argparse reads them: a bad one is one line naming the option."""
from __future__ import annotations

import argparse
import math


def _floats_n(n: int, what: str):
    def parse(text: str) -> tuple:
        try:
            vals = tuple(float(v) for v in text.split(","))
        except ValueError:
            vals = ()
        if len(vals) != n:
            raise argparse.ArgumentTypeError(f"expected {what} comma-separated numbers, got "
                                             f"{text!r}")
        return vals
    return parse


floats3 = _floats_n(3, "three")
floats2 = _floats_n(2, "two")


def _number(text: str, ok, what: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not (v == v and abs(v) != float("inf") and ok(v)):
        raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}")
    return v


def sigma_deg(text: str) -> float:
    return _number(text, lambda v: 0 <= v <= 45, "degrees in [0, 45]")


def positive(text: str) -> float:
    return _number(text, lambda v: v > 0, "a number > 0")


def fraction(text: str) -> float:
    return _number(text, lambda v: 0 < v <= 1, "a fraction in (0, 1]")


def number(text: str) -> float:
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None


def serial_number(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        v = -1
    if v < 0:
        raise argparse.ArgumentTypeError(f"expected a unit serial number, got {text!r}")
    return v


def date_text(text: str) -> str:
    from datetime import datetime

    try:
        datetime.fromisoformat(text.replace("Z", "+00:00"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a date such as 2026-03-01 (or an ISO time), "
                                         f"got {text!r}") from None
    return text


def name_limit(text: str) -> tuple:
    name, _, value = text.partition("=")
    try:
        v = float(value)
    except ValueError:
        v = float("nan")
    if not name or not v > 0 or v == float("inf"):
        raise argparse.ArgumentTypeError(f"expected NAME=LIMIT with LIMIT > 0 (e.g. "
                                         f"accel_bias=0.06), got {text!r}")
    return name, v


def speed(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"expected a positive multiple of real time (1 = real "
                                         f"time), got {text!r}")
    return value


def port(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        value = -1
    if not 0 <= value <= 65535:
        raise argparse.ArgumentTypeError(f"expected a TCP port, 0 to 65535 (0: any free one), "
                                         f"got {text!r}")
    return value


def table_resource(text: str) -> str:
    """'sim' or a VISA resource name, checked before anything opens it."""
    from labkit.core.resource_names import BadResourceName, parse

    if text != "sim":
        try:
            parse(text)
        except BadResourceName as e:
            raise argparse.ArgumentTypeError(str(e)) from None
    return text
