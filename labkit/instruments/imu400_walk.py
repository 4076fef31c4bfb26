"""The IMU400CD framing walk in plain Python, for the few packets of one read: the same walk as
the compiled kernel (labkit.instruments.imu400_frame), which a large buffer gets instead. A
process that only reads a live unit then never starts the compiler (about 1.5 s of CPU)."""
from __future__ import annotations

import numpy as np

from labkit.instruments.imu400_codec import _N_WORDS, HEADER, PACKET_LEN

_HEADER_BYTE = bytes([HEADER])
_WORD = 1 + 2 * np.arange(_N_WORDS)        # each word's high byte, from the header


def _window(buf: bytes, n: int, p: int) -> int:
    """1: valid window at p; 0: not one; -1: the window runs past the end of the buffer."""
    if p >= n:
        return -1
    if buf[p] != HEADER:
        return 0
    if p + PACKET_LEN > n:
        return -1
    # checksum: the low byte of the sum of the 16 bytes after the header
    return 1 if (sum(buf[p + 1:p + PACKET_LEN - 1]) & 0xFF) == buf[p + PACKET_LEN - 1] else 0


def frame(buf: bytes, final: bool, linked0: bool, bad_skip0: int):
    """As imu400_frame._frame: (offsets, words, consumed, bad, skipped, linked, bad_skip)."""
    n = len(buf)
    p = 0
    prev_end = 0 if linked0 else -1
    bad_until = bad_skip0            # failing windows starting before this are not recounted
    offsets: list[int] = []
    bad = skipped = 0
    while p < n:
        # 1. the first valid window at or after p
        i, state = p, 0              # 0 none found, 1 found, -1 undecidable
        while i < n:
            j = buf.find(_HEADER_BYTE, i)
            if j < 0:
                i = n
                break
            i = j
            v = _window(buf, n, i)
            if v == 1:
                state = 1
                break
            if v == -1:
                if not final:
                    state = -1
                    break
            elif i >= bad_until:     # a complete header window that fails: a bad packet
                bad += 1
                bad_until = i + PACKET_LEN
            i += 1
        skipped += i - p
        if state != 1:
            if state == -1:
                if i != prev_end:
                    prev_end = -1
                p = i
                break
            p = n
            break
        p = i
        # 2. rank i against the valid windows that overlap it
        best, best_score, undecided = i, -1, False
        k = buf.find(_HEADER_BYTE, i + 1, i + PACKET_LEN)
        while k >= 0:
            v = _window(buf, n, k)
            if v == -1 and not final:
                undecided = True
                break
            if v == 1:
                if best_score < 0:   # score i lazily: most packets have no rival
                    f = _window(buf, n, i + PACKET_LEN)
                    if f == -1 and not final:
                        undecided = True
                        break
                    best_score = 2 * (f == 1) + (i == prev_end)
                f = _window(buf, n, k + PACKET_LEN)
                if f == -1 and not final:
                    undecided = True
                    break
                sk = 2 * (f == 1)
                if sk > best_score:
                    best, best_score = k, sk
            k = buf.find(_HEADER_BYTE, k + 1, i + PACKET_LEN)
        if undecided:
            if i != prev_end:
                prev_end = -1
            break
        if best != i:                # a rival won: i was a false window; re-rank from the rival
            skipped += best - i
            p = best
            continue
        offsets.append(i)
        p = i + PACKET_LEN
        prev_end = p
    offs = np.asarray(offsets, dtype=np.int64)
    arr = np.frombuffer(buf, dtype=np.uint8)
    at = offs[:, None] + _WORD
    words = (arr[at].astype(np.uint16) << 8) | arr[at + 1]
    return offs, words.reshape(-1, _N_WORDS), p, bad, skipped, prev_end == p, max(bad_until - p, 0)
