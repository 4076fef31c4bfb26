"""ACL (Acutrol Command Language) parsing, as the controller does it.

A line is one or more program units separated by `;`. A unit is a header (`:Main:Sub`, any
unambiguous prefix of each mnemonic, any case, `?` for the query form) then, after whitespace,
comma-separated arguments. A relative header resolves under the subsystem of the previous unit; a
leading `:` returns to the root. The whole line is parsed before anything runs, so a parse error
executes nothing and the units of a good line act in the same controller frame.
"""
from __future__ import annotations

import re
from dataclasses import dataclass
from functools import lru_cache

# SCPI-style error codes; the texts are what `:Query:Error? <code>` answers.
ERRORS = {
    0: "No error",
    -102: "Syntax error",
    -104: "Data type error",
    -108: "Parameter not allowed",
    -109: "Missing parameter",
    -110: "Command header error",
    -113: "Undefined header",
    -141: "Invalid character data",
    -200: "Execution error",
    -221: "Settings conflict",
    -222: "Data out of range",
    -224: "Illegal parameter value",
    -300: "Device-specific error",
    -350: "Queue overflow",
}


class AclParseError(Exception):
    def __init__(self, code: int, text: str):
        super().__init__(f"{code}: {text}")
        self.code, self.text = code, text


@dataclass(frozen=True)
class Node:
    name: str
    children: tuple = ()
    command: tuple | None = None   # argument types of the command form; None: no command form
    query: tuple | None = None     # argument types of the query form; None: no query form

    def child(self, mnemonic: str) -> "Node":
        m = mnemonic.upper()
        exact = [c for c in self.children if c.name.upper() == m]
        if exact:
            return exact[0]
        hits = [c for c in self.children if c.name.upper().startswith(m)]
        where = f":{self.name}" if self.name else "the root"
        if not hits:
            raise AclParseError(-113, f"undefined header {mnemonic!r} under {where}")
        if len(hits) > 1:
            raise AclParseError(-110, f"ambiguous mnemonic {mnemonic!r} under {where}: "
                                      + ", ".join(c.name for c in hits))
        return hits[0]


# Argument types: axis (1..n), axis* (or ALL), num, int, mode (profiler mode: P/R/A/S/T/O or its
# word), servo (servo mode word), onoff, fmt, reg; a leading '[' marks an optional trailing argument.
AX = ("axis",)
TREE = Node("", (
    Node("Demand", (
        Node("Position", command=("axis*", "num"), query=AX),
        Node("Rate", command=("axis*", "num"), query=AX),
        Node("DeltaPosition", command=("axis*", "num")),
        Node("Oscillator", command=("axis*", "num", "num", "num"), query=AX),
    )),
    Node("Mode", (
        Node("Off", command=("axis*",)),
        Node("Position", command=("axis*",)),
        Node("Rate", command=("axis*",)),
        Node("Synthesis", command=("axis*",)),
        Node("Abort", command=("axis*",)),
    ), command=("axis*", "servo"), query=AX),
    Node("Interlock", (
        Node("Close", command=("axis*",)),
        Node("Open", command=("axis*",)),
        Node("Reset", command=()),
    ), query=AX),
    Node("Read", (
        Node("Position", query=AX),
        Node("Rate", query=AX),
        Node("Acceleration", query=AX),
        Node("Variable", query=("int",)),
    )),
    Node("Limit", (
        Node("Rate", command=("mode", "axis*", "num"), query=("mode", "axis")),
        Node("Acceleration", command=("mode", "axis*", "num"), query=("mode", "axis")),
        Node("HighPosition", command=("axis*", "num"), query=AX),
        Node("LowPosition", command=("axis*", "num"), query=AX),
        Node("Vtrip", command=("axis*", "num"), query=AX),
        Node("Absolute", query=AX),
    ), command=("axis*", "mode", "num", "num", "[num"), query=("axis", "mode")),
    Node("Query", (
        Node("System", query=()),
        Node("Error", query=("[int",)),
    )),
    Node("Status", (
        Node("CSR", query=("reg", "[int")),
    )),
    Node("Utility", (
        Node("Lockout", command=("onoff",), query=()),
        Node("Format", command=("fmt",), query=()),
    )),
))

COMMONS = {  # name: (command argument types or None, query argument types or None)
    "*IDN": (None, ()), "*STB": (None, ()), "*ESR": (None, ()), "*OPC": (None, ()),
    "*ESE": (("int",), ()), "*SRE": (("int",), ()), "*CLS": ((), None),
}


@dataclass(frozen=True)
class Unit:
    path: tuple[str, ...]    # canonical mnemonics, e.g. ('Demand', 'Position'); ('*IDN',) for commons
    query: bool
    args: tuple

    @property
    def key(self) -> str:
        return ":".join(self.path) + ("?" if self.query else "")


_MNEMONIC = re.compile(r"[A-Za-z][A-Za-z0-9]*$")
_NUMBER = re.compile(r"[+-]?(\d+\.?\d*|\.\d+)([eE][+-]?\d+)?$")
_INT = re.compile(r"[+-]?\d+$")
_WORDS = {"onoff": {"ON": True, "OFF": False, "1": True, "0": False},
          "fmt": {"FLOAT": "Float", "BINARY": "Binary"}}
# Character data naming a mode: value -> the words that name it; any unambiguous prefix of a
# word, any case, inner spaces collapsed. Profiler modes also go by their letter.
_PROFILER_WORDS = {"P": ("POSITION",), "R": ("RATE",), "A": ("ARATE", "ABSOLUTE RATE"),
                   "S": ("SYNTHESIS",), "T": ("TRACKING",), "O": ("OFF",)}
_SERVO_WORDS = {"off": ("OFF",), "position": ("POSITION",), "rate": ("RATE",),
                "synthesis": ("SYNTHESIS",), "abort": ("ABORT",), "arate": ("ARATE", "ABSOLUTE RATE")}
_CHARACTER = re.compile(r"[A-Z][A-Z ]*$")


def _character(raw: str, vocabulary: dict, letters: bool, what: str, header: str):
    word = " ".join(raw.upper().split())
    if not _CHARACTER.match(word):
        raise AclParseError(-104, f"{header}: {raw!r} is not a valid {what} argument")
    if letters and word in vocabulary:
        return word
    hits: dict[str, list[str]] = {}
    for value, names in vocabulary.items():
        for name in names:
            if name.startswith(word):
                hits.setdefault(value, []).append(name)
    if not hits:
        raise AclParseError(-141, f"{header}: {raw!r} is not a {what} "
                                  f"({', '.join(n.lower() for ns in vocabulary.values() for n in ns)})")
    if len(hits) > 1:
        raise AclParseError(-141, f"{header}: {what} {raw!r} is ambiguous: "
                                  + ", ".join(n.lower() for ns in hits.values() for n in ns))
    return next(iter(hits))


def _convert(kind: str, raw: str, header: str):
    bad = AclParseError(-104, f"{header}: {raw!r} is not a valid {kind} argument")
    if kind in ("axis", "axis*"):
        if kind == "axis*" and raw.upper() == "ALL":
            return "ALL"
        if not _INT.match(raw) or int(raw) < 1:
            raise AclParseError(-104, f"{header}: {raw!r} is not an axis number"
                                + (" (ALL is accepted by commands, not queries)"
                                   if raw.upper() == "ALL" else ""))
        return int(raw)
    if kind == "num":
        if not _NUMBER.match(raw):
            raise bad
        return float(raw)
    if kind == "int":
        if not _INT.match(raw):
            raise bad
        return int(raw)
    if kind == "mode":
        return _character(raw, _PROFILER_WORDS, True, "profiler mode", header)
    if kind == "servo":
        return _character(raw, _SERVO_WORDS, False, "servo mode", header)
    if kind == "reg":
        if not _MNEMONIC.match(raw):
            raise bad
        return raw.upper()
    if kind == "fmt":  # words may be abbreviated too
        hits = [v for k, v in _WORDS["fmt"].items() if k.startswith(raw.upper()) and raw]
        if len(hits) != 1:
            raise bad
        return hits[0]
    if raw.upper() not in _WORDS[kind]:
        raise bad
    return _WORDS[kind][raw.upper()]


def _args(spec: tuple, argstr: str, header: str) -> tuple:
    raw = [a.strip() for a in argstr.split(",")] if argstr.strip() else []
    if any(a == "" for a in raw):
        raise AclParseError(-102, f"{header}: empty argument in {argstr!r}")
    need = sum(1 for s in spec if not s.startswith("["))
    if len(raw) < need:
        raise AclParseError(-109, f"{header}: needs {need} argument(s), got {len(raw)}")
    if len(raw) > len(spec):
        raise AclParseError(-108, f"{header}: takes at most {len(spec)} argument(s), got {len(raw)}")
    return tuple(_convert(s.lstrip("["), a, header) for s, a in zip(spec, raw))


def _unit(text: str, current: tuple[Node, ...]) -> tuple[Unit, tuple[Node, ...]]:
    m = re.match(r"\s*(\S+)(?:\s+(.*?))?\s*$", text)
    if not m:
        raise AclParseError(-102, "empty command")
    header, argstr = m.group(1), m.group(2) or ""
    if "," in header:
        raise AclParseError(-102, f"{header!r}: arguments must follow the header after a space")
    query = header.endswith("?")
    name = header[:-1] if query else header
    if name.startswith("*"):
        forms = COMMONS.get(name.upper())
        spec = forms and forms[1 if query else 0]
        if spec is None:
            raise AclParseError(-113, f"undefined header {header!r}")
        return Unit((name.upper(),), query, _args(spec, argstr, header)), current
    absolute = name.startswith(":")
    parts = (name[1:] if absolute else name).split(":")
    if not all(_MNEMONIC.match(p) for p in parts):
        raise AclParseError(-102, f"invalid header {header!r}")
    chain = (TREE,) if absolute else current
    for p in parts:
        chain = chain + (chain[-1].child(p),)
    node = chain[-1]
    spec = node.query if query else node.command
    if spec is None:
        form = "query" if query else "command"
        raise AclParseError(-113, f"{header!r}: :{':'.join(n.name for n in chain[1:])} has no {form} form")
    path = tuple(n.name for n in chain[1:])
    return Unit(path, query, _args(spec, argstr, header)), chain[:-1]


@lru_cache(maxsize=4096)
def parse_line(line: str) -> tuple[Unit, ...]:
    """All units of one line, or AclParseError for the first fault (nothing is executed then)."""
    texts = line.strip().split(";")
    if not line.strip():
        return ()
    units, current = [], (TREE,)
    for text in texts:
        unit, current = _unit(text, current)
        units.append(unit)
    return tuple(units)
