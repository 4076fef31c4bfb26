"""YAML 1.2 core-schema scalars: what a plain value in a labkit file means.

One reading per spelling: `045` is 45 (not YAML 1.1's octal 37), `1:30` is text (not 90), `0o17`
is 15, `0x1F` is 31, `.5`, `+1` and `1e3` are numbers, dates and `1_000` are text. The one
departure from the core schema: `on`/`off` and `yes`/`no` are booleans like `true`/`false`
(hand-written procedures say `servo: on`).
"""
from __future__ import annotations

import re
from typing import Callable

# YAML 1.2 core schema; on/off and yes/no are booleans too (as values; keys stay names).
_NULL = re.compile(r"(?:~|null|Null|NULL|)")
_BOOL = re.compile(r"(?:true|True|TRUE|false|False|FALSE|on|On|ON|off|Off|OFF|yes|Yes|YES|no|No|NO)")
_INT = re.compile(r"(?:[-+]?[0-9]+|0o[0-7]+|0x[0-9a-fA-F]+)")
_FLOAT = re.compile(r"(?:[-+]?(?:\.[0-9]+|[0-9]+(?:\.[0-9]*)?)(?:[eE][-+]?[0-9]+)?"
                    r"|[-+]?\.(?:inf|Inf|INF)|\.(?:nan|NaN|NAN))")
_TRUE = {"true", "on", "yes"}


def _null(text: str):
    if not _NULL.fullmatch(text):
        raise ValueError(f"{text!r} is not null")
    return None


def _bool(text: str) -> bool:
    if not _BOOL.fullmatch(text):
        raise ValueError(f"{text!r} is not a boolean (true/false, on/off, yes/no)")
    return text.lower() in _TRUE


def _int(text: str) -> int:
    if not _INT.fullmatch(text):
        raise ValueError(f"{text!r} is not a whole number")
    if text.startswith("0o"):
        return int(text[2:], 8)
    if text.startswith("0x"):
        return int(text[2:], 16)
    return int(text, 10)


def _float(text: str) -> float:
    if not (_FLOAT.fullmatch(text) or _INT.fullmatch(text)):
        raise ValueError(f"{text!r} is not a number")
    low = text.lower()
    if low.endswith(".inf"):
        return float("-inf") if low.startswith("-") else float("inf")
    if low == ".nan":
        return float("nan")
    return float(_int(text)) if _INT.fullmatch(text) else float(text)


def resolve_plain(text: str):
    """A plain (unquoted, untagged) scalar as the core schema resolves it."""
    for pattern, make in ((_NULL, _null), (_BOOL, _bool), (_INT, _int), (_FLOAT, _float)):
        if pattern.fullmatch(text):
            return make(text)
    return text


_PREFIX = "tag:yaml.org,2002:"
_TAGGED: dict[str, Callable[[str], object]] = {"str": str, "null": _null, "bool": _bool, "int": _int,
                                               "float": _float}


def unsupported_tag(tag: str) -> str:
    return (f"the tag {tag} is not supported: labkit files hold text, numbers, booleans, lists "
            "and mappings")


def resolve_tagged(tag: str, text: str):
    """A scalar with an explicit tag (`!!int 5`); ValueError for a tag or value it cannot be."""
    make = _TAGGED.get(tag.removeprefix(_PREFIX)) if tag.startswith(_PREFIX) else None
    if make is None:
        raise ValueError(unsupported_tag(tag))
    return make(text)
