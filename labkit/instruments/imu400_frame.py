"""The IMU400CD stream framing kernel, compiled: find the valid 18-byte packets in a buffer,
ranking overlapping candidate windows (see labkit.instruments.imu400_codec, which calls it)."""
from __future__ import annotations

import numpy as np

from labkit.core.jitcache import tracking_njit
from labkit.instruments import imu400_codec
from labkit.instruments.imu400_codec import _N_WORDS, HEADER, PACKET_LEN

# The packet constants are compiled in: key the cache on the codec's source too.
njit = tracking_njit(__file__, imu400_codec.__file__)


@njit(nogil=True, inline="always")
def _window(buf, n, p):
    """1: valid window at p; 0: not one; -1: the window runs past the end of the buffer."""
    if p >= n:
        return -1
    if buf[p] != HEADER:
        return 0
    if p + PACKET_LEN > n:
        return -1
    s = 0
    for k in range(p + 1, p + 17):
        s += buf[k]
    return 1 if (s & 0xFF) == buf[p + 17] else 0


@njit(nogil=True)
def _frame(buf, final, linked0, bad_skip0, offsets, words):
    """Walk buf; fills offsets/words; returns (m, consumed, bad, skipped, linked, bad_skip)."""
    n = buf.shape[0]
    p = 0
    prev_end = 0 if linked0 else -1
    bad_until = bad_skip0            # failing windows starting before this are not recounted
    m = 0
    bad = 0
    skipped = 0
    while p < n:
        # 1. the first valid window at or after p
        i = p
        state = 0                    # 0 none found, 1 found, -1 undecidable
        while i < n:
            if buf[i] == HEADER:
                v = _window(buf, n, i)
                if v == 1:
                    state = 1
                    break
                if v == -1:
                    if not final:
                        state = -1
                        break
                elif i >= bad_until:  # a complete header window that fails: a bad packet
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
        best = i
        best_score = -1
        undecided = False
        for k in range(i + 1, i + PACKET_LEN):
            if buf[k] != HEADER:
                continue
            v = _window(buf, n, k)
            if v == -1 and not final:
                undecided = True
                break
            if v != 1:
                continue
            if best_score < 0:       # score i lazily: most packets have no rival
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
        if undecided:
            if i != prev_end:
                prev_end = -1
            break
        if best != i:                # a rival won: i was a false window; re-rank from the rival
            skipped += best - i
            p = best
            continue
        offsets[m] = i
        for j in range(_N_WORDS):
            words[m, j] = (np.uint16(buf[i + 1 + 2 * j]) << 8) | np.uint16(buf[i + 2 + 2 * j])
        m += 1
        p = i + PACKET_LEN
        prev_end = p
    return m, p, bad, skipped, prev_end == p, max(bad_until - p, 0)
