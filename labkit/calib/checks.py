"""Checks of each record before anything is estimated from it.

- Motion: the mean of the record's first and last ENDS_FRACTION against its middle, per channel,
  after the nominal model's prediction is removed (gravity and the Earth rate in the record's
  orientation, the outer axis's rate). A table that had not settled, or samples timed wrong
  (the next motion inside the record), shift an end by far more than the noise allows:
  z = difference / its sigma (white noise at the larger of the expected density and the
  session's, measured robustly over all its records, plus the bias wander between the two
  stretches).
- Table: the telemetry read on the host clock during the record must show the table held at the
  record's reference (positions, rates); a row that does not says the record's bounds hold a
  motion.
- Noise: the white-noise density measured in the record (1 s block means) against the density
  expected from the unit's figures (labkit.calib.noise): above warn_ratio a warning, above
  refuse_ratio the record is refused.
A refused record is left out of the calibration and named with the reason; a warning is printed
beside the result, kept in the JSON and shown in the report.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from labkit.calib import fullmodel as fm
from labkit.calib.batch import gm_covariance
from labkit.calib.data import CalibInput

ENDS_FRACTION = 0.1
# 12 end tests per record (6 channels, 2 ends), up to ~800 in a 66-record session: at 4.5 sigma
# a healthy session raises a warning 0.5 % of the time, at 6 sigma it loses a record 2e-6.
WARN_Z, REFUSE_Z = 4.5, 6.0
TABLE_POSITION_TOL_DEG = 0.02
TABLE_RATE_TOL_DPS = 0.02
TABLE_RATE_TOL_FRACTION = 1e-3
CHANNELS = ("accel x", "accel y", "accel z", "gyro x", "gyro y", "gyro z")


@dataclass
class RecordCheck:
    label: str
    t_start_s: float
    t_end_s: float
    ends_z: np.ndarray                      # (2, 6) first / last stretch against the middle
    density_ratio: np.ndarray               # (6,) measured / expected white-noise density
    table_motion: str | None = None         # what the telemetry shows moving, or None
    measured: np.ndarray | None = None      # (6,) the measured density, SI
    verdict: str = "ok"                     # ok | warning | refused
    reasons: list = field(default_factory=list)

    def to_dict(self) -> dict:
        return {"label": self.label, "t_start_s": self.t_start_s, "t_end_s": self.t_end_s,
                "verdict": self.verdict, "reasons": list(self.reasons),
                "ends_z": {"first": self.ends_z[0].tolist(), "last": self.ends_z[1].tolist(),
                           "channels": list(CHANNELS), "unit": "sigma"},
                "density_ratio": {"value": self.density_ratio.tolist(),
                                  "channels": list(CHANNELS), "unit": "1"},
                "measured_density": {"value": None if self.measured is None
                                     else self.measured.tolist(), "channels": list(CHANNELS),
                                     "unit": ["(m/s^2)/sqrt(Hz)"] * 3 + ["(rad/s)/sqrt(Hz)"] * 3},
                "table_motion": self.table_motion}


def _residuals(data: CalibInput, seg, idx, mounting) -> np.ndarray:
    """(n, 6) samples minus the nominal model's prediction (accel m/s^2, gyro rad/s)."""
    t = np.asarray(data.t_s, float)[idx]
    roll, pitch, yaw = seg.attitude_deg
    rate = seg.yaw_rate_dps if seg.kind == "rate" else 0.0
    w, f = fm.reference_inputs(t, (yaw, pitch, roll), rate, seg.t_start_s, data.site,
                               fm.mounting_matrix(mounting))
    acc = np.asarray(data.accel_mps2, float)[idx] - f
    gyr = np.deg2rad(np.asarray(data.rate_dps, float)[idx]) - w
    return np.concatenate([acc, gyr], 1)


def _block_differences(t, r, block_s: float = 1.0) -> np.ndarray:
    """(m, 6) differences of consecutive block means, scaled so that each is q (the white PSD)
    on average: Var(m_k - m_(k+1)) = 2 q / T for white noise."""
    nb = int((t[-1] - t[0]) // block_s)
    if nb < 2:
        return np.empty((0, 6))
    k = np.minimum(((t - t[0]) // block_s).astype(int), nb - 1)
    counts = np.bincount(k, minlength=nb).astype(float)
    ok = counts > 0
    means = np.stack([np.bincount(k, weights=r[:, c], minlength=nb) for c in range(6)], 1)
    means = means[ok] / counts[ok, None]
    return np.diff(means, axis=0) ** 2 * block_s / 2.0


# the median of a chi-square(1) variable is this times its mean
_MEDIAN_CHI2_1 = 0.4549


def _ends_z(t, r, density, noise, t0, t1) -> np.ndarray:
    span = t1 - t0
    te = ENDS_FRACTION * span
    first, last = t < t0 + te, t > t1 - te
    mid = ~first & ~last
    out = np.zeros((2, 6))
    if first.sum() < 2 or last.sum() < 2 or mid.sum() < 2:
        return out
    gm = np.array([noise.accel_bias_instability_mps2] * 3
                  + [math.radians(noise.gyro_bias_instability_dps)] * 3)
    tm = float(mid.sum() / max(len(t), 1) * span)
    for j, end in enumerate((first, last)):
        d = r[end].mean(0) - r[mid].mean(0)
        tend = float(end.sum() / max(len(t), 1) * span)
        var = density ** 2 * (1.0 / tend + 1.0 / tm)
        e0, e1 = (t0, t0 + te) if j == 0 else (t1 - te, t1)
        starts, ends = np.array([e0, t0 + te]), np.array([e1, t1 - te])   # the end, the middle
        for c in range(6):
            if gm[c] > 0:
                k = gm_covariance(starts, ends, gm[c], noise.bias_correlation_time_s)
                var[c] += k[0, 0] + k[1, 1] - 2 * k[0, 1]
        out[j] = d / np.sqrt(var)
    return out


def _table_motion(seg, telemetry) -> str | None:
    """What the telemetry read during the record shows off its reference, or None."""
    if telemetry is None or not len(telemetry.t_s):
        return None
    t = np.asarray(telemetry.t_s, float)
    inside = (t >= seg.t_start_s) & (t <= seg.t_end_s)
    if not inside.any():
        return None
    pos = np.asarray(telemetry.position_deg, float)[inside]
    rate = np.asarray(telemetry.rate_dps, float)[inside]
    roll, pitch, yaw = seg.attitude_deg
    ref_rate = np.array([seg.yaw_rate_dps if seg.kind == "rate" else 0.0, 0.0, 0.0])
    tol = TABLE_RATE_TOL_DPS + TABLE_RATE_TOL_FRACTION * np.abs(ref_rate)
    bad_rate = np.abs(rate - ref_rate) > tol
    held = np.array([pitch, roll])                     # middle, inner
    dpos = np.abs((pos[:, 1:] - held + 180.0) % 360.0 - 180.0)
    bad_pos = dpos > TABLE_POSITION_TOL_DEG
    if seg.kind != "rate":
        d0 = np.abs((pos[:, 0] - yaw + 180.0) % 360.0 - 180.0)
        bad_pos = np.concatenate([(d0 > TABLE_POSITION_TOL_DEG)[:, None], bad_pos], 1)
    rows = np.flatnonzero(bad_rate.any(1) | bad_pos.any(1))
    if not rows.size:
        return None
    i = rows[0]
    axes = ("outer", "middle", "inner")
    return (f"the table telemetry shows it moving during the record: {rows.size} of "
            f"{inside.sum()} reads, the first at t = {t[inside][i]:.2f} s (rates "
            + ", ".join(f"{a} {v:+.3g}" for a, v in zip(axes, rate[i])) + " deg/s; reference "
            + ", ".join(f"{a} {v:+.3g}" for a, v in zip(axes, ref_rate)) + ")")


def check_records(data: CalibInput, noise, telemetry=None, mounting=None) -> list[RecordCheck]:
    """One RecordCheck per segment of `data`, in time order. Damaged samples (values near the
    float's range) overflow to inf here: the verdict refuses the record saying so, so numpy's
    warning would only repeat it."""
    with np.errstate(over="ignore", invalid="ignore"):
        return _check_records(data, noise, telemetry, mounting)


def _check_records(data: CalibInput, noise, telemetry, mounting) -> list[RecordCheck]:
    t_all = np.asarray(data.t_s, float)
    expected = noise.expected_density_si()
    out, parts = [], []
    for seg in sorted(data.segments, key=lambda s: s.t_start_s):
        idx = np.flatnonzero((t_all >= seg.t_start_s) & (t_all <= seg.t_end_s))
        chk = RecordCheck(seg.label, float(seg.t_start_s), float(seg.t_end_s), np.zeros((2, 6)),
                          np.full(6, np.nan))
        out.append(chk)
        if idx.size < 4:
            parts.append(None)
            continue
        t = t_all[idx]
        r = _residuals(data, seg, idx, mounting)
        d2 = _block_differences(t, r)
        if len(d2) >= 2:
            chk.measured = np.sqrt(d2.mean(0))
            chk.density_ratio = chk.measured / expected
        parts.append((seg, t, r, d2))
    # The noise the end tests measure against: the unit's figures, or the session's own if it
    # is noisier, measured robustly (the median over every record's blocks: a few contaminated
    # ones, all in a minority of records, do not move it).
    pooled = np.concatenate([p[3] for p in parts if p is not None and len(p[3])] or
                            [np.empty((0, 6))])
    robust = np.sqrt(np.median(pooled, axis=0) / _MEDIAN_CHI2_1) if len(pooled) >= 8 \
        else np.zeros(6)
    density = np.fmax(expected, robust)
    for chk, p in zip(out, parts):
        if p is None:
            continue
        seg, t, r, _ = p
        chk.ends_z = _ends_z(t, r, density, noise, float(t[0]), float(t[-1]))
        chk.table_motion = _table_motion(seg, telemetry)
        _verdict(chk, noise)
    return out


def _verdict(chk: RecordCheck, noise) -> None:
    z = np.abs(chk.ends_z)
    j, c = np.unravel_index(int(np.argmax(z)), z.shape)
    where = f"{'first' if j == 0 else 'last'} {100 * ENDS_FRACTION:.0f} % of the record"
    ratio = np.nan_to_num(chk.density_ratio, nan=0.0)
    k = int(np.argmax(ratio))
    refused, warned = [], []
    if chk.table_motion:
        refused.append(chk.table_motion)
    if z[j, c] > REFUSE_Z:
        refused.append(f"motion: the {where} differs from its middle by {z[j, c]:.1f} sigma "
                       f"({CHANNELS[c]}): the table was not held, or the samples are timed "
                       "wrong (the next motion inside the record)")
    elif z[j, c] > WARN_Z:
        warned.append(f"motion: the {where} differs from its middle by {z[j, c]:.1f} sigma "
                      f"({CHANNELS[c]})")
    what = (f"{CHANNELS[k]} white-noise density {ratio[k]:.2g} x the expected "
            f"({noise.model} figures of the unit)" if noise.model != "measured" else
            f"{CHANNELS[k]} white-noise density {ratio[k]:.2g} x the unit's figures")
    if ratio[k] > noise.refuse_ratio:
        refused.append(f"noise: {what}, above the refusal limit {noise.refuse_ratio:g}")
    elif ratio[k] > noise.warn_ratio:
        warned.append(f"noise: {what}, above {noise.warn_ratio:g}")
    chk.reasons = refused + warned
    chk.verdict = "refused" if refused else "warning" if warned else "ok"


def summary_lines(checks: list[RecordCheck]) -> list[str]:
    """The console's lines: one per record that is not ok."""
    return [f"record {c.label!r} {c.verdict}: " + "; ".join(c.reasons)
            for c in checks if c.verdict != "ok"]


def without_refused(data: CalibInput, checks: list[RecordCheck]) -> CalibInput:
    """`data` with the refused records' segments left out."""
    from dataclasses import replace

    refused = {c.label for c in checks if c.verdict == "refused"}
    return replace(data, segments=[s for s in data.segments if s.label not in refused])
