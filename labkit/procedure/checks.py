"""Checks a procedure can ask for between steps: data quality of the last record, table state."""
from __future__ import annotations

import numpy as np

from labkit.core.axes import AXES
from labkit.procedure.steps import CheckStep


def run_check(engine, step: CheckStep) -> tuple[bool, str]:
    results = []
    if step.packet_loss_max is not None:
        results.append(_packet_loss(engine, step.packet_loss_max))
    if step.timing_faults_max is not None:
        results.append(_timing(engine, step.timing_faults_max))
    if step.temperature_min_c is not None or step.temperature_max_c is not None:
        results.append(_temperature(engine, step.temperature_min_c, step.temperature_max_c))
    if step.rate_steady_axis is not None:
        results.append(_rate_steady(engine, step))
    ok = all(r[0] for r in results)
    return ok, "; ".join(r[1] for r in results)


def _last_record(engine):
    segs = [s for s in engine.segments if s.kind != "warmup"] or engine.segments
    return segs[-1] if segs else None


def _packet_loss(engine, limit: float) -> tuple[bool, str]:
    seg = _last_record(engine)
    if seg is None:
        return False, "packet loss: nothing recorded yet"
    expected = seg.expected_samples
    bad = engine.imu.stats.bad_packets
    loss = seg.missing_samples / expected if expected > 0 else 0.0
    return loss <= limit, (f"packet loss in {seg.label!r} {loss:.2%} (limit {limit:.2%}; "
                           f"{seg.n_samples} of {expected:.0f} expected, {bad} bad packets so far)")


def _timing(engine, limit: int) -> tuple[bool, str]:
    q = engine.recorder.timing
    return q.faults <= limit, (f"timing faults {q.faults} (limit {limit}): {q.backward} backward, "
                               f"{q.gaps} gaps, {q.duplicates} duplicates, longest interval "
                               f"{1e3 * q.longest_interval_s:.1f} ms")


def _temperature(engine, lo, hi) -> tuple[bool, str]:
    t = engine.recorder.last_temp_c
    if not np.isfinite(t):
        return False, "temperature: no IMU sample yet"
    ok = (lo is None or t >= lo) and (hi is None or t <= hi)
    band = f"[{'-inf' if lo is None else lo}, {'inf' if hi is None else hi}] degC"
    return ok, f"IMU temperature {t:.1f} degC (band {band})"


def _rate_steady(engine, step: CheckStep) -> tuple[bool, str]:
    axis, tol = step.rate_steady_axis, step.rate_steady_tolerance_dps
    if axis is None or tol is None:      # the plan sets both for a rate check
        return False, "rate check: no axis or tolerance in the step"
    want = step.reference.rate_of(axis) if step.reference is not None else 0.0
    _, _, recent = engine.poller.history.last(10)
    if not len(recent):
        return False, f"{axis} rate: no telemetry yet"
    rates = recent[:, AXES.index(axis)]
    err = float(np.max(np.abs(rates - want)))
    return err <= tol, (f"{axis} rate {rates.mean():.4f} deg/s, worst deviation {err:.4f} from "
                        f"{want:g} (tolerance {tol:g})")
