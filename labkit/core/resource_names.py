"""VISA resource names in one canonical form, so that one controller has one name however it
was written: `TCPIP0::localhost::9878::SOCKET`, `TCPIP::127.0.0.1::9878::socket` and
`tcpip0::LOCALHOST::9878::SOCKET` are one table; so are `GPIB::1`, `GPIB0::1::INSTR` and
`gpib0::01::INSTR`. VISA resource names are case-insensitive; pyvisa's parser is not, so the
interface and class words are upper-cased before it reads them.
"""
from __future__ import annotations

import ipaddress
import os
import socket


class BadResourceName(ValueError):
    """A resource string no VISA library would open."""


def parse(resource: str):
    """pyvisa's parsed resource name (rname.ResourceName); BadResourceName with the expected
    forms when it is not one."""
    from pyvisa import rname

    parts = resource.strip().split("::")
    if len(parts) >= 2:
        parts[0] = parts[0].upper() if not parts[0].upper().startswith("ASRL") else \
            "ASRL" + parts[0][4:]
        if parts[-1].upper() in ("INSTR", "SOCKET", "INTFC", "RAW", "BACKPLANE", "SERVANT"):
            parts[-1] = parts[-1].upper()
    try:
        return rname.parse_resource_name("::".join(parts))
    except rname.InvalidResourceName:
        raise BadResourceName(
            f"{resource!r} is not a VISA resource name: expected e.g. "
            "TCPIP0::192.168.0.10::9878::SOCKET (the controller's TCP port), GPIB0::1::INSTR "
            "(board 0, address 1) or ASRL/dev/ttyUSB0::INSTR") from None


def _host(name: str) -> str:
    """A host as an address: an IP literal in its normal form; a name resolved (the first IPv4
    address, else the first one), or lower-cased when it cannot be resolved here."""
    try:
        return str(ipaddress.ip_address(name.strip("[]")))
    except ValueError:
        pass
    try:
        infos = socket.getaddrinfo(name, None, type=socket.SOCK_STREAM)
    except (OSError, UnicodeError):
        return name.lower()
    addrs = [str(i[4][0]) for i in infos]
    v4 = sorted(a for a in addrs if ":" not in a)
    return (v4 or sorted(addrs) or [name.lower()])[0]


def normalized(resource: str) -> str:
    """The resource as pyvisa opens it (class and interface words upper-cased, the board
    number written): BadResourceName when it is not one."""
    return str(parse(resource))


def canonical(resource: str) -> str:
    """The one name of the instrument a resource string reaches (see the module's doc)."""
    p = parse(resource)
    kind = type(p).__name__
    if kind == "TCPIPSocket":
        return f"TCPIP{int(p.board)}::{_host(p.host_address)}::{int(p.port)}::SOCKET"
    if kind == "TCPIPInstr":
        return f"TCPIP{int(p.board)}::{_host(p.host_address)}::{p.lan_device_name.lower()}::INSTR"
    if kind == "GPIBInstr":
        sec = f"::{int(p.secondary_address)}" if p.secondary_address not in (None, "") else ""
        return f"GPIB{int(p.board)}::{int(p.primary_address)}{sec}::INSTR"
    if kind == "ASRLInstr":
        board = p.board
        return f"ASRL{os.path.realpath(board) if os.path.exists(board) else board}::INSTR"
    return str(p)
