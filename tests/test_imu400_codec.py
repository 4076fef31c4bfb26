"""IMU400CD packet codec: conversions, framing guarantees (G1-G3 of imu400_codec), clock model."""
from __future__ import annotations

import numpy as np
import pytest
from pydantic import ValidationError
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from labkit.core.errors import ImuError
from labkit.instruments.imu400_codec import (PACKET_LEN, ImuUnit, StreamDecoder, counts_from_si,
                                             decode_buffer, encode_packets, fit_clock_model,
                                             sample_times, unwrap_counter, volts_from_counts)

SETTINGS = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def valid_windows(buf: bytes) -> set[int]:
    """Brute force: every offset holding 0xFF and a matching checksum."""
    return {p for p in range(len(buf) - PACKET_LEN + 1)
            if buf[p] == 0xFF and sum(buf[p + 1:p + 17]) & 0xFF == buf[p + 17]}


def greedy_reference(buf: bytes) -> list[int]:
    """The naive framer: first valid window wins, resynchronise one byte on."""
    out, p = [], 0
    while p + PACKET_LEN <= len(buf):
        if buf[p] == 0xFF and sum(buf[p + 1:p + 17]) & 0xFF == buf[p + 17]:
            out.append(p)
            p += PACKET_LEN
        else:
            p += 1
    return out


# ---------------------------------------------------------------- conversions

def test_encode_layout_is_header_big_endian_words_and_additive_checksum():
    counts = np.array([[1, -2, 0x1234, -32768, 32767, 0, 0x0ABC, 0xFFFF]])
    pkt = encode_packets(counts)
    assert len(pkt) == PACKET_LEN and pkt[0] == 0xFF
    assert pkt[1:3] == b"\x00\x01" and pkt[3:5] == b"\xff\xfe" and pkt[5:7] == b"\x12\x34"
    assert pkt[7:9] == b"\x80\x00" and pkt[9:11] == b"\x7f\xff" and pkt[15:17] == b"\xff\xff"
    assert pkt[17] == sum(pkt[1:17]) % 256


def test_si_round_trip_within_half_a_count_and_saturates():
    unit = ImuUnit()
    rng = np.random.default_rng(1)
    rate = rng.uniform(-250, 250, (500, 3))
    acc = rng.uniform(-45, 45, (500, 3))
    temp = rng.uniform(-20, 70, 500)
    ctr = rng.integers(0, 65536, 500)
    res = decode_buffer(encode_packets(counts_from_si(rate, acc, temp, ctr, unit)), unit, final=True)
    s = res.samples
    assert res.stats.good_packets == 500
    # the scale: RR * 1.5 / 2^15 deg/s per count; GR * 1.5 / 2^15 * 9.80 m/s^2 per count
    assert np.all(np.abs(s.rate_dps - rate) <= 200 * 1.5 / 32768 / 2 + 1e-12)
    assert np.all(np.abs(s.accel_mps2 - acc) <= 4 * 1.5 / 32768 * 9.80 / 2 + 1e-12)
    assert np.all(np.abs(s.temp_c - temp) <= 5 / 4096 * 44.44 / 2 + 1e-9)
    assert np.array_equal(s.counter, ctr)
    big = counts_from_si([[1e4, -1e4, 0]], [[1e3, -1e3, 0]], [25.0], [70000], unit)
    assert big[0, :6].view(np.int16).tolist() == [32767, -32768, 0, 32767, -32768, 0]
    assert big[0, 7] == 70000 % 65536


def test_temperature_formula_of_the_reference():
    counts = np.zeros((1, 8), np.uint16)
    counts[0, 6] = 1000
    s = decode_buffer(encode_packets(counts), final=True).samples
    assert s.temp_c[0] == pytest.approx(((1000 * 5 / 4096) - 1.375) * 44.44)


def test_unit_constants_are_configuration():
    c = np.zeros((1, 8), np.int64)
    c[0, 0] = 16384
    pkt = encode_packets(c)
    assert decode_buffer(pkt, ImuUnit(), final=True).samples.rate_dps[0, 0] == pytest.approx(150.0)
    alt = ImuUnit(rate_range_dps=100.0, divisor=32767.0)
    assert decode_buffer(pkt, alt, final=True).samples.rate_dps[0, 0] == pytest.approx(
        16384 * 100 * 1.5 / 32767)
    assert volts_from_counts(np.array([[4096]]))[0, 0] == pytest.approx(5.0)
    assert ImuUnit.model_validate({"g_range": 2, "divisor": 32767}) == ImuUnit(g_range=2.0, divisor=32767.0)
    with pytest.raises(ValidationError, match="g_rnage"):
        ImuUnit.model_validate({"g_rnage": 2})
    with pytest.raises(ValidationError, match="g_mps2"):
        ImuUnit.model_validate({"g_mps2": "9.8"})


# ---------------------------------------------------------------- framing properties

words_row = st.lists(st.integers(-300, 300) | st.integers(0, 65535), min_size=8, max_size=8)
segment = st.one_of(
    st.tuples(st.just("good"), words_row),
    st.tuples(st.just("corrupt"), words_row, st.integers(1, 17), st.integers(1, 255)),
    st.tuples(st.just("trunc"), words_row, st.integers(1, 17)),
    st.tuples(st.just("garbage"), st.binary(min_size=1, max_size=40)),
    st.tuples(st.just("lure"), st.integers(2, 17)),
)


def build(segments, garbage_ff: bool):
    """Concatenate segments; returns (buf, good offsets, corrupted offsets, n_trunc, n_lure).

    Generator guarantees: a corrupted packet differs from a valid one in exactly one byte of
    1..17 (so its additive checksum always fails); a truncated packet lost one byte of 1..17;
    garbage holds no 0xFF unless garbage_ff; a lure is 0xFF plus d-1 bytes fixed so that the
    18-byte window it opens over whatever follows passes the checksum (a deliberate false
    window; it fails only when a later lure rewrote its bytes or the buffer ends too soon)."""
    buf, good, bad, n_trunc, lures = bytearray(), [], [], 0, []
    for seg in segments:
        kind = seg[0]
        if kind == "lure":
            lures.append(len(buf))
            buf += bytes([0xFF] + [0x11] * (seg[1] - 1))
            continue
        if kind == "garbage":
            g = seg[1] if garbage_ff else bytes(b if b != 0xFF else 0x00 for b in seg[1])
            buf += g
            continue
        pkt = bytearray(encode_packets(np.array([seg[1]], np.int64)))
        if kind == "good":
            good.append(len(buf))
        elif kind == "corrupt":
            pkt[seg[2]] = (pkt[seg[2]] + seg[3]) % 256
            bad.append(len(buf))
        else:
            del pkt[seg[2]]
            n_trunc += 1
        buf += pkt
    for f in lures:
        if f + PACKET_LEN <= len(buf):
            buf[f + 1] = (buf[f + 1] + buf[f + 17] - sum(buf[f + 1:f + 17])) % 256
    return bytes(buf), good, bad, n_trunc, len(lures)


@SETTINGS
@given(st.lists(segment, max_size=25), st.booleans())
def test_framing_guarantees(segments, garbage_ff):
    buf, good, bad, n_trunc, n_lure = build(segments, garbage_ff)
    res = decode_buffer(buf, final=True)
    out = res.offsets.tolist()
    valid = valid_windows(buf)
    # G1: only valid windows are emitted, in order and without overlap
    assert set(out) <= valid
    assert all(b - a >= PACKET_LEN for a, b in zip(out, out[1:]))
    # every corrupted packet is detected (its window never passes) and never emitted
    assert not set(bad) & valid and not set(bad) & set(out)
    # G2: an intact packet that no other valid window overlaps is emitted
    for g in good:
        if not any(v != g and abs(v - g) < PACKET_LEN for v in valid):
            assert g in out
    # G3: an intact packet followed by an intact one is lost only to a false window that is
    # itself followed by a valid window
    good_set = set(good)
    for g in good:
        if g + PACKET_LEN in good_set and g not in out:
            assert any(v not in good_set and abs(v - g) < PACKET_LEN and v + PACKET_LEN in valid
                       for v in valid), (g, out)
    # accounting: every byte is a good packet's or skipped
    assert res.consumed == len(buf)
    assert res.stats.good_packets == len(out)
    assert res.stats.skipped_bytes == len(buf) - PACKET_LEN * len(out)
    if valid == good_set:           # no false windows at all: exact recovery and exact counts
        assert out == good
        if not garbage_ff and n_lure == 0:
            if n_trunc == 0:
                assert res.stats.bad_packets == len(bad)
            else:
                assert res.stats.bad_packets <= len(bad) + n_trunc


@SETTINGS
@given(st.lists(segment, max_size=25), st.booleans(), st.lists(st.integers(1, 60), max_size=40))
def test_stream_decoder_matches_bulk_for_any_chunking(segments, garbage_ff, cuts):
    buf, *_ = build(segments, garbage_ff)
    bulk_open = decode_buffer(buf)             # the stream has not ended
    bulk = decode_buffer(buf, final=True)
    dec = StreamDecoder()
    offsets, words, pos = [], [], 0
    for n in cuts + [len(buf)]:
        dec.feed(buf[pos:pos + n])
        offsets += dec.last_offsets.tolist()
        words.append(dec.last_counts)
        pos += n
        if pos >= len(buf):
            break
    assert offsets == bulk_open.offsets.tolist()
    assert dec.pending_bytes == len(buf) - bulk_open.consumed
    dec.flush()
    offsets += dec.last_offsets.tolist()
    words.append(dec.last_counts)
    assert offsets == bulk.offsets.tolist()
    assert np.array_equal(np.concatenate(words), bulk.counts)
    assert dec.stats == bulk.stats


def _rows(rng, n):
    return rng.integers(-300, 300, (n, 8))


def test_false_window_before_a_packet_does_not_swallow_it():
    """Garbage 0xFF + bytes chosen so the window they open passes the checksum and ends inside
    packet P; P is followed by Q. The naive framer loses P, the chain rule keeps it (G3)."""
    rng = np.random.default_rng(3)
    a, p, q = (encode_packets(r[None]) for r in _rows(rng, 3))
    d = 5                                   # the false window starts 5 bytes before P
    garbage = bytearray([0xFF] + [0x11] * (d - 1))
    window = garbage + p[:PACKET_LEN - d]
    fix = (window[17] - sum(window[1:17])) % 256
    garbage[1] = (garbage[1] + fix) % 256   # now sum(window[1:17]) == window[17] mod 256
    buf = a + bytes(garbage) + p + q
    start_p = len(a) + d
    assert len(a) in valid_windows(buf) and start_p - d in valid_windows(buf)
    assert start_p not in greedy_reference(buf)           # the trap is real
    res = decode_buffer(buf, final=True)
    assert res.offsets.tolist() == [0, start_p, start_p + PACKET_LEN]
    assert res.stats.skipped_bytes == d


def test_false_window_inside_a_packet_does_not_displace_it():
    """A 0xFF inside P opens a window that passes the checksum across P's end into Q."""
    rng = np.random.default_rng(4)
    for _ in range(20000):
        rows = _rows(rng, 3)
        buf = encode_packets(rows)
        inner = [k for k in range(1, 17) if buf[PACKET_LEN + k] == 0xFF]
        if any(PACKET_LEN + k in valid_windows(buf) for k in inner):
            break
    else:   # seeded: the search is the same every run, so not finding one is a broken search
        pytest.fail("the seeded search found no buffer with an inner false window")
    res = decode_buffer(buf, final=True)
    assert res.offsets.tolist() == [0, PACKET_LEN, 2 * PACKET_LEN]


def test_stream_withholds_a_packet_only_while_a_rival_is_undecided():
    rng = np.random.default_rng(5)
    clean = np.zeros((3, 8), np.int64)
    clean[:, :6] = rng.integers(0, 100, (3, 6))   # no 0xFF anywhere: nothing to wait for
    buf = encode_packets(clean)
    assert decode_buffer(buf).consumed == len(buf)
    dec = StreamDecoder()
    assert len(dec.feed(buf[:30])) == 1 and dec.pending_bytes == 12
    assert len(dec.feed(buf[30:])) == 2 and dec.pending_bytes == 0


def test_decoder_speed_sanity():
    # not a timing assertion: the kernel accepts large buffers and arbitrary dtypes of input
    rng = np.random.default_rng(6)
    buf = np.frombuffer(encode_packets(_rows(rng, 10000)), np.uint8)
    assert decode_buffer(buf, final=True).stats.good_packets == 10000
    assert decode_buffer(bytearray(buf.tobytes()), final=True).stats.good_packets == 10000


# ---------------------------------------------------------------- counter and clock model

@pytest.mark.parametrize("step", [+1, -1])
def test_unwrap_counter_either_direction(step):
    rng = np.random.default_rng(7)
    true = 60000 + step * np.cumsum(rng.integers(0, 3000, 2000))
    out = unwrap_counter((true & 0xFFFF).astype(np.uint16))
    assert np.array_equal(out - out[0], true - true[0])


def _jittered_counter(rng, n, tick_s, jitter_s):
    ctr = np.cumsum(rng.integers(50, 62, n)) + 40000         # ~133 Hz at ~136 us ticks
    t = 12.5 + tick_s * ctr + rng.normal(0.0, jitter_s, n)
    return ctr, t


def test_clock_model_recovers_tick_within_jitter_bound():
    rng = np.random.default_rng(8)
    tick, jitter = 1.0 / 7372.8, 2e-3
    ctr, t = _jittered_counter(rng, 20000, tick, jitter)
    u = unwrap_counter((ctr & 0xFFFF).astype(np.uint16))
    m = fit_clock_model(u, t)
    # least-squares slope sigma = jitter / sqrt(sum (c - mean c)^2); the robust fit is >= 90 %
    # efficient on Gaussian data
    sigma_tick = jitter / np.sqrt(np.sum((u - u.mean()) ** 2)) / np.sqrt(0.9)
    assert abs(m.tick_s - tick) < 5 * sigma_tick
    assert m.residual_rms_s == pytest.approx(jitter, rel=0.05)
    mid = len(u) // 2
    truth_mid = 12.5 + tick * ctr[mid]
    assert abs(sample_times(u[mid:mid + 1], m)[0] - truth_mid) < 5 * jitter / np.sqrt(len(u)) * 2
    assert m.to_dict()["n"] == len(u)


def test_clock_model_ignores_late_reads():
    rng = np.random.default_rng(9)
    tick, jitter = 1.0 / 7372.8, 1e-3
    ctr, t = _jittered_counter(rng, 20000, tick, jitter)
    late = rng.random(len(t)) < 0.1
    late[: len(t) // 2] = False                   # late reads cluster at the end: tilts LSQ
    t = t + late * rng.uniform(0.05, 0.5, len(t))
    m = fit_clock_model(ctr, t)
    sigma_tick = jitter / np.sqrt(np.sum((ctr - ctr.mean()) ** 2)) / np.sqrt(0.9)
    ols = np.polyfit(ctr, t, 1)[0]
    assert abs(ols - tick) > 50 * sigma_tick      # the outliers do matter to plain LSQ
    assert abs(m.tick_s - tick) < 5 * sigma_tick


def test_clock_model_needs_two_counter_values():
    with pytest.raises(ImuError, match="two counter values"):
        fit_clock_model([5, 5, 5], [0.0, 1.0, 2.0])


def test_the_python_walk_frames_exactly_as_the_compiled_kernel():
    """A live read's few packets are framed in plain Python, a large buffer by the compiled
    kernel: on damaged streams (bytes changed, dropped, inserted, headers injected, cut short)
    both give the same packets, words and counts, with and without a stream's state."""
    import random

    from labkit.instruments.imu400_frame import _frame
    from labkit.instruments.imu400_walk import frame

    def compiled(buf, final, linked, bad_skip):
        arr, cap = np.frombuffer(buf, np.uint8), len(buf) // 18 + 1
        offsets, words = np.empty(cap, np.int64), np.empty((cap, 8), np.uint16)
        m, *rest = _frame(arr, final, linked, bad_skip, offsets, words)
        return offsets[:m], words[:m], [int(x) for x in rest]

    rng = random.Random(3)
    for _ in range(1500):
        words = np.array([[rng.randrange(65536) for _ in range(8)]
                          for _ in range(rng.randint(0, 10))], np.uint16).reshape(-1, 8)
        buf = bytearray(encode_packets(words))
        for _ in range(rng.randint(0, 6)):
            if not buf:
                break
            i, op = rng.randrange(len(buf)), rng.random()
            if op < 0.3:
                buf[i] = rng.randrange(256)
            elif op < 0.5:
                del buf[i]
            elif op < 0.7:
                buf.insert(i, 0xFF)
            else:
                buf[i:i] = bytes(rng.randrange(256) for _ in range(rng.randint(1, 20)))
        buf = bytes(buf[:rng.randint(0, len(buf))] if rng.random() < 0.3 else buf)
        for final in (False, True):
            for linked in (False, True):
                skip = rng.choice([0, 5, 17])
                o1, w1, rest1 = compiled(buf, final, linked, skip)
                o2, w2, *rest2 = frame(buf, final, linked, skip)
                assert np.array_equal(o1, o2) and np.array_equal(w1, w2), buf.hex()
                assert rest1 == [int(x) for x in rest2], (buf.hex(), final, linked, skip)
