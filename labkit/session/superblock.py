"""The HDF5 superblock: enough of it to tell a truncated file from a damaged one and to clear
the consistency flags a killed writer leaves set (what `h5clear -s` does)."""
from __future__ import annotations

import os
import pathlib
import struct
from dataclasses import dataclass

from labkit.core.errors import SessionError

_SIGNATURE = b"\x89HDF\r\n\x1a\n"


@dataclass(frozen=True)
class Superblock:
    offset: int          # where the signature sits (0 unless there is a user block)
    version: int
    flags: int           # file-consistency flags: bit 0 open for write, bit 2 open for SWMR write
    eof: int             # absolute end-of-file address the header promises


def read_superblock(path) -> Superblock:
    path = pathlib.Path(path)
    if not path.exists():
        raise SessionError(f"{path}: no such session file")
    if not path.is_file():
        raise SessionError(f"{path}: not a file")
    size = path.stat().st_size
    with open(path, "rb") as f:
        pos = 0
        while pos + 8 <= size:        # the signature sits at 0, 512, 1024, 2048, ...
            f.seek(pos)
            if f.read(8) == _SIGNATURE:
                break
            pos = 512 if pos == 0 else 2 * pos
        else:
            raise SessionError(f"{path}: not an HDF5 file ({size} bytes, no HDF5 signature)")
        head = f.read(120)
    try:
        version = head[0]
        if version >= 2:
            n_off, flags = head[1], head[3]
            base, eof = (int.from_bytes(head[4 + k * n_off: 4 + (k + 1) * n_off], "little")
                         for k in (0, 2))
        else:
            n_off = head[5]
            flags = struct.unpack_from("<I", head, 12)[0]
            at = 16 if version == 0 else 20
            base = int.from_bytes(head[at:at + n_off], "little")
            eof = int.from_bytes(head[at + 2 * n_off:at + 3 * n_off], "little")
        if n_off not in (2, 4, 8) or len(head) < 4 + 5 * n_off:
            raise IndexError
    except (IndexError, struct.error):
        raise SessionError(f"{path}: truncated: the HDF5 header is incomplete ({size} bytes)") from None
    return Superblock(pos, version, flags, pos + base + eof)


def clear_flags(path) -> int:
    """Zero the consistency flags of a version 2/3 superblock and re-seal its checksum (the
    `h5clear -s` repair). Returns the flags it found."""
    sb = read_superblock(path)
    if sb.version < 2:
        raise SessionError(f"{path}: superblock version {sb.version} has no SWMR flags to clear")
    with open(path, "r+b") as f:
        f.seek(sb.offset)
        head = bytearray(f.read(12))
        n = 12 + 4 * head[9]                   # signature..root address, then the checksum
        f.seek(sb.offset)
        block = bytearray(f.read(n + 4))
        if struct.unpack_from("<I", block, n)[0] != _lookup3(bytes(block[:n])):
            raise SessionError(f"{path}: superblock checksum does not match; not touching it")
        old, block[11] = block[11], 0
        struct.pack_into("<I", block, n, _lookup3(bytes(block[:n])))
        f.seek(sb.offset)
        f.write(block)
        f.flush()
        os.fsync(f.fileno())
    return old


def _rot(x: int, k: int) -> int:
    return ((x << k) | (x >> (32 - k))) & 0xFFFFFFFF


def _lookup3(data: bytes, initval: int = 0) -> int:
    """Bob Jenkins' lookup3 hashlittle, the checksum HDF5 seals its metadata with."""
    m = 0xFFFFFFFF
    a = b = c = (0xDEADBEEF + len(data) + initval) & m
    i, n = 0, len(data)
    while n - i > 12:
        a = (a + int.from_bytes(data[i:i + 4], "little")) & m
        b = (b + int.from_bytes(data[i + 4:i + 8], "little")) & m
        c = (c + int.from_bytes(data[i + 8:i + 12], "little")) & m
        a = ((a - c) & m) ^ _rot(c, 4); c = (c + b) & m      # noqa: E702 - the mix, as published
        b = ((b - a) & m) ^ _rot(a, 6); a = (a + c) & m      # noqa: E702
        c = ((c - b) & m) ^ _rot(b, 8); b = (b + a) & m      # noqa: E702
        a = ((a - c) & m) ^ _rot(c, 16); c = (c + b) & m     # noqa: E702
        b = ((b - a) & m) ^ _rot(a, 19); a = (a + c) & m     # noqa: E702
        c = ((c - b) & m) ^ _rot(b, 4); b = (b + a) & m      # noqa: E702
        i += 12
    if i == n:
        return c
    tail = data[i:] + bytes(12 - (n - i))
    a = (a + int.from_bytes(tail[0:4], "little")) & m
    b = (b + int.from_bytes(tail[4:8], "little")) & m
    c = (c + int.from_bytes(tail[8:12], "little")) & m
    c ^= b; c = (c - _rot(b, 14)) & m        # noqa: E702 - the final mix
    a ^= c; a = (a - _rot(c, 11)) & m        # noqa: E702
    b ^= a; b = (b - _rot(a, 25)) & m        # noqa: E702
    c ^= b; c = (c - _rot(b, 16)) & m        # noqa: E702
    a ^= c; a = (a - _rot(c, 4)) & m         # noqa: E702
    b ^= a; b = (b - _rot(a, 14)) & m        # noqa: E702
    c ^= b; c = (c - _rot(b, 24)) & m        # noqa: E702
    return c
