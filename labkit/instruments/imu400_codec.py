"""Crossbow IMU400CD data packets: encoding, vectorised framing and decoding, and the unit's clock.

Packet (18 bytes): 0xFF, eight big-endian 16-bit words (roll, pitch, yaw rate; accel x, y, z:
int16; temperature, time counter: uint16), checksum = sum of bytes 1..16 mod 256.

Framing rule (see docs/imu400.md, "Framing")
--------------------------------------------
A *valid window* at offset p is buf[p] == 0xFF with a matching checksum over buf[p+1:p+17].
The walker scans forward for the first valid window i. When no other valid window starts inside
it (i+1..i+17) it is accepted. Otherwise i and its overlapping rivals are ranked by

    score(c) = 2 * [a valid window starts at c + 18] + [c is where the last accepted packet ended]

the highest score wins, ties go to the earliest; if a rival wins, the walk moves to it and ranks
it against its own rivals. Guarantees, whatever the bytes:
  G1. every emitted packet is a valid window, so a packet whose byte sum changed mod 256 (any
      single-byte change, any change of the header) is never emitted;
  G2. an intact packet that no other valid window overlaps is always emitted;
  G3. an intact packet immediately followed by another intact packet is lost only if a false
      valid window overlapping it is itself followed by a valid window 18 bytes later (two
      independent checksum coincidences, about 1/65536 per stray 0xFF that lines up).
A decision needs at most 52 bytes beyond a window's start; without `final` the walk stops where
a decision would need bytes not yet received, so chunked and bulk decoding agree exactly.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from labkit.core.errors import ImuError
from labkit.core.units import ImuUnit  # noqa: F401  (the codec's unit type)
from labkit.instruments.protocols import ImuSamples, StreamStats

# One ASCII byte per command (the driver's table, here so the plan can print it without I/O).
COMMANDS: dict[str, bytes] = {
    "ping": b"R", "voltage": b"r", "scaled": b"c", "polled": b"P", "continuous": b"C",
    "get": b"G", "serial": b"S", "version": b"v", "autobaud": b"b", "autobaud_confirm": b"a",
}
REPLIES: dict[str, bytes] = {"ping": b"H", "voltage": b"R", "scaled": b"C", "autobaud": b"B",
                             "autobaud_confirm": b"A"}
PACKET_LEN = 18
HEADER = 0xFF
_N_WORDS = 8


@dataclass
class DecodeResult:
    samples: ImuSamples
    offsets: np.ndarray          # byte offset of each good packet in the buffer
    stats: StreamStats
    consumed: int                # bytes fully processed; the rest waits for more data
    counts: np.ndarray           # (N, 8) uint16 raw words (voltage mode: ADC counts)


# ---------------------------------------------------------------- encoding

def encode_packets(counts) -> bytes:
    """(N, 8) words (int16 or uint16; wider ints are taken mod 2^16) -> N framed packets."""
    c = np.asarray(counts)
    if c.ndim != 2 or c.shape[1] != _N_WORDS:
        raise ValueError(f"counts must have shape (N, 8), got {c.shape}")
    words = (c.astype(np.int64) & 0xFFFF).astype(">u2")
    n = len(words)
    out = np.empty((n, PACKET_LEN), np.uint8)
    out[:, 0] = HEADER
    out[:, 1:17] = words.view(np.uint8).reshape(n, 16)
    out[:, 17] = out[:, 1:17].sum(axis=1, dtype=np.int64) & 0xFF
    return out.tobytes()


def counts_from_si(rate_dps, accel_mps2, temp_c, counter, unit: ImuUnit = ImuUnit()) -> np.ndarray:
    """Engineering units -> (N, 8) uint16 words, rounded to the count and saturated like the unit."""
    rate = np.atleast_2d(np.asarray(rate_dps, float))
    acc = np.atleast_2d(np.asarray(accel_mps2, float))
    n = len(rate)
    out = np.empty((n, _N_WORDS), np.int64)
    out[:, 0:3] = np.clip(np.rint(rate / unit.rate_dps_per_count), -32768, 32767)
    out[:, 3:6] = np.clip(np.rint(acc / unit.accel_mps2_per_count), -32768, 32767)
    # invert T = (counts * vref / adc - offset) * gain
    t_counts = (np.asarray(temp_c, float) / unit.temp_gain_c_per_v + unit.temp_offset_v) \
        * unit.temp_adc_counts / unit.temp_vref_v
    out[:, 6] = np.clip(np.rint(np.broadcast_to(t_counts, (n,))), 0, 65535)
    out[:, 7] = np.broadcast_to(np.asarray(counter, np.int64), (n,)) & 0xFFFF
    return (out & 0xFFFF).astype(np.uint16)


def si_from_counts(words: np.ndarray, unit: ImuUnit) -> ImuSamples:
    """(N, 8) uint16 scaled-mode words -> engineering units."""
    w = np.ascontiguousarray(words, dtype=np.uint16)
    signed = w.view(np.int16)
    return ImuSamples(
        rate_dps=signed[:, 0:3] * unit.rate_dps_per_count,
        accel_mps2=signed[:, 3:6] * unit.accel_mps2_per_count,
        temp_c=(w[:, 6] * (unit.temp_vref_v / unit.temp_adc_counts) - unit.temp_offset_v)
        * unit.temp_gain_c_per_v,
        counter=w[:, 7].copy(),
    )


def volts_from_counts(words: np.ndarray, unit: ImuUnit = ImuUnit()) -> np.ndarray:
    """Voltage-mode words (unsigned 12-bit ADC counts) -> volts, same (N, 8) layout."""
    return np.asarray(words, float) * (unit.adc_vref_v / unit.adc_counts)


def empty_samples() -> ImuSamples:
    return ImuSamples(np.empty((0, 3)), np.empty((0, 3)), np.empty(0), np.empty(0, np.uint16))


def _as_u8(buf) -> np.ndarray:
    if isinstance(buf, np.ndarray):
        return np.ascontiguousarray(buf, dtype=np.uint8).reshape(-1)
    return np.frombuffer(buf, dtype=np.uint8)


# A buffer up to this long is framed in plain Python (imu400_walk: a live read's few packets);
# a longer one by the compiled kernel, loaded on first use (a file, a burst after a stall).
WALK_MAX_BYTES = 4096


def _frame_call(arr, final, linked, bad_skip):
    if arr.shape[0] <= WALK_MAX_BYTES:
        from labkit.instruments.imu400_walk import frame

        offsets, words, consumed, bad, skipped, linked, bad_skip = frame(
            arr.tobytes(), final, linked, bad_skip)
        return offsets, words, int(consumed), int(bad), int(skipped), bool(linked), int(bad_skip)
    # The compiled kernel is loaded on first use: a simulator only encodes, and starts faster.
    from labkit.instruments.imu400_frame import _frame

    cap = arr.shape[0] // PACKET_LEN + 1
    offsets = np.empty(cap, np.int64)
    words = np.empty((cap, _N_WORDS), np.uint16)
    m, consumed, bad, skipped, linked, bad_skip = _frame(arr, final, linked, bad_skip, offsets, words)
    return offsets[:m], words[:m], int(consumed), int(bad), int(skipped), bool(linked), int(bad_skip)


def decode_buffer(buf, unit: ImuUnit = ImuUnit(), *, final: bool = False) -> DecodeResult:
    """Frame and convert a whole buffer. With final=True the end of the buffer is the end of the
    stream: an incomplete tail counts as skipped and `consumed == len(buf)`."""
    arr = _as_u8(buf)
    offsets, words, consumed, bad, skipped, _, _ = _frame_call(arr, final, True, 0)
    stats = StreamStats(good_packets=len(offsets), bad_packets=bad, skipped_bytes=skipped)
    return DecodeResult(si_from_counts(words, unit), offsets, stats, consumed, words)


class StreamDecoder:
    """Stateful framing over a byte stream delivered in arbitrary chunks (the reader thread's).

    Gives exactly the packets, offsets and counts of `decode_buffer` on the concatenated stream.
    """

    def __init__(self, unit: ImuUnit = ImuUnit()):
        self.unit = unit
        self.stats = StreamStats()
        self._pending = b""
        self._base = 0               # stream offset of _pending[0]
        self._linked = True
        self._bad_skip = 0
        self.last_offsets = np.empty(0, np.int64)   # stream offsets of the last call's packets
        self.last_counts = np.empty((0, _N_WORDS), np.uint16)

    def feed(self, data: bytes, *, final: bool = False) -> ImuSamples:
        buf = self._pending + bytes(data) if self._pending else bytes(data)
        arr = np.frombuffer(buf, dtype=np.uint8)
        offsets, words, consumed, bad, skipped, self._linked, self._bad_skip = _frame_call(
            arr, final, self._linked, self._bad_skip)
        self.stats.good_packets += len(offsets)
        self.stats.bad_packets += bad
        self.stats.skipped_bytes += skipped
        self.last_offsets = offsets + self._base
        self.last_counts = words
        self._pending = buf[consumed:]
        self._base += consumed
        return si_from_counts(words, self.unit)

    def flush(self) -> ImuSamples:
        """End of stream: decide what is pending as if nothing more will come."""
        return self.feed(b"", final=True)

    @property
    def pending_bytes(self) -> int:
        return len(self._pending)

    @property
    def fed_bytes(self) -> int:
        """Bytes of the stream fed so far (the offset just past the last byte)."""
        return self._base + len(self._pending)


def warm_up() -> None:
    """Compile (or load from cache) the framing kernel before any time-critical read: on a
    wall clock a burst longer than WALK_MAX_BYTES must not wait for the compiler."""
    filler = b"\x00" * (WALK_MAX_BYTES + 1)
    decode_buffer(encode_packets(np.zeros((2, _N_WORDS), np.uint16)) + filler, final=True)


# ---------------------------------------------------------------- the unit's clock

def unwrap_counter(counter) -> np.ndarray:
    """uint16 counter -> int64, assuming fewer than 2^15 ticks between consecutive samples.

    Works for either counting direction (steps are taken as the nearest signed 16-bit value)."""
    c = np.asarray(counter).astype(np.int64) & 0xFFFF
    if c.size == 0:
        return c
    step = (np.diff(c) + 32768) % 65536 - 32768  # shortest signed step mod 2^16
    return np.concatenate(([c[0]], c[0] + np.cumsum(step)))


@dataclass
class ClockModel:
    """t_s = offset_s + tick_s * counter_unwrapped (tick_s < 0 for a counter that counts down)."""

    tick_s: float
    offset_s: float
    residual_rms_s: float        # RMS residual of the points the robust fit kept
    n: int                       # points given to the fit

    def to_dict(self) -> dict:
        return {"tick_s": float(self.tick_s), "offset_s": float(self.offset_s),
                "residual_rms_s": float(self.residual_rms_s), "n": int(self.n)}

    @classmethod
    def from_dict(cls, d: dict) -> "ClockModel":
        return cls(float(d["tick_s"]), float(d["offset_s"]), float(d["residual_rms_s"]), int(d["n"]))


def fit_clock_model(counter_unwrapped, t_host_s, *, n_iter: int = 50) -> ClockModel:
    """Robust straight-line fit t_host = offset + tick * counter.

    Iteratively reweighted least squares with a MAD scale: Huber weights (k = 1.345) to converge
    from the least-squares start, then Tukey's bisquare (c = 4.685), which gives late reads (host
    receive times carry one-sided, bursty latency) zero weight instead of a bounded pull.
    `offset_s` absorbs the typical latency."""
    c = np.asarray(counter_unwrapped, float).reshape(-1)
    t = np.asarray(t_host_s, float).reshape(-1)
    if c.shape != t.shape:
        raise ValueError(f"counter and time lengths differ: {c.size} vs {t.size}")
    if c.size < 2 or np.ptp(c) == 0:
        raise ImuError(f"clock model needs samples with at least two counter values, got {c.size}")
    c0, t0 = c.mean(), t.mean()
    x, y = c - c0, t - t0
    w = np.ones_like(x)
    a = b = 0.0
    for phase, k in (("huber", 1.345), ("bisquare", 4.685)):
        for it in range(n_iter):
            sw = w.sum()
            xm, ym = (w * x).sum() / sw, (w * y).sum() / sw
            b_new = (w * (x - xm) * (y - ym)).sum() / (w * (x - xm) ** 2).sum()
            a_new = ym - b_new * xm
            r = y - a_new - b_new * x
            scale = 1.4826 * np.median(np.abs(r - np.median(r)))
            if not scale > 0:
                scale = np.sqrt(np.mean(r ** 2)) or 1e-300
            u = np.abs(r) / (k * scale)
            if phase == "huber":
                w = np.where(u <= 1.0, 1.0, 1.0 / np.maximum(u, 1e-300))
            else:
                w = np.where(u < 1.0, (1.0 - u ** 2) ** 2, 0.0)
            # a fit with this phase's weights must have run before convergence counts
            done = it > 0 and abs(b_new - b) <= 1e-10 * abs(b_new) \
                and abs(a_new - a) <= 1e-10 * (abs(a_new) + scale)
            a, b = a_new, b_new
            if done or (w > 0).sum() < 2:
                break
    r = y - a - b * x
    inlier = w > 0 if (w > 0).sum() >= 2 else np.ones_like(w, bool)
    return ClockModel(tick_s=float(b), offset_s=float(t0 + a - b * c0),
                      residual_rms_s=float(np.sqrt(np.mean(r[inlier] ** 2))), n=int(c.size))


def sample_times(counter_unwrapped, model: ClockModel) -> np.ndarray:
    """Sample instants from the unit's counter (the fitted line)."""
    return model.offset_s + model.tick_s * np.asarray(counter_unwrapped, float)
