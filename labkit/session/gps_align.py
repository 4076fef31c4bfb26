"""Where receiver time sits on the session's time base, from host receive times.

A line leaves the receiver after its epoch and reaches the host later still, never earlier:
    t_host = t_rx + offset + drift * (t_rx - t_ref) + latency,   latency >= 0
so the line through the lowest points (the lower envelope) estimates offset and drift; a mean
fit would be biased late by the mean latency. The envelope is the line below every point that
lies highest at the centroid of the receiver times (a two-variable linear programme). Any constant
latency floor (the receiver's computation time) cannot be told from the offset and stays in it;
a known serial transmission time per line can be taken off first.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

MIN_DRIFT_SPAN_S = 60.0          # shorter records: the drift is not fitted (held at zero)


@dataclass(frozen=True)
class GpsAlignment:
    method: str                  # 'lower-envelope' | 'receiver-utc' (no host times) | 'none'
    offset_s: float              # session time = t_rx + offset_s + drift * (t_rx - t_ref_s)
    drift: float                 # s/s
    t_ref_s: float               # receiver time the offset refers to (centroid of the fit)
    uncertainty_s: float         # 95 % bound on the envelope's lateness at t_ref (NaN: unknown)
    n_fixes: int
    latency_median_s: float      # median height of the points above the envelope
    note: str = ""

    def apply(self, t_rx_s) -> np.ndarray:
        """Receiver times -> session times."""
        t = np.asarray(t_rx_s, float)
        off = 0.0 if not math.isfinite(self.offset_s) else self.offset_s
        drift = 0.0 if not math.isfinite(self.drift) else self.drift
        ref = 0.0 if not math.isfinite(self.t_ref_s) else self.t_ref_s
        return t + off + drift * (t - ref)

    def to_dict(self) -> dict:
        return {k: (None if isinstance(v, float) and not math.isfinite(v) else v)
                for k, v in asdict(self).items()}

    @classmethod
    def from_dict(cls, d: dict) -> "GpsAlignment":
        nan = float("nan")
        return cls(method=str(d.get("method", "none")),
                   **{k: (nan if d.get(k) is None else float(d[k]))
                      for k in ("offset_s", "drift", "t_ref_s", "uncertainty_s",
                                "latency_median_s")},
                   n_fixes=int(d.get("n_fixes", 0)), note=str(d.get("note", "")))

    def summary(self) -> str:
        if self.method != "lower-envelope":
            return f"alignment {self.method}: {self.note}"
        return (f"alignment lower-envelope over {self.n_fixes} epochs: host - receiver = "
                f"{self.offset_s:+.4f} s at t = {self.t_ref_s:.1f} s (95 % within "
                f"+{self.uncertainty_s:.4f} s), drift {self.drift * 1e6:+.2f} ppm, "
                f"median latency above it {self.latency_median_s:.4f} s")


def receiver_utc_only(n_fixes: int) -> GpsAlignment:
    nan = float("nan")
    return GpsAlignment("receiver-utc", 0.0, 0.0, 0.0, nan, n_fixes, nan,
                        "no host receive times: receiver UTC is placed on the session clock "
                        "through the session's start_utc; the host clock's error is not measured")


def fit_lower_envelope(t_rx_s, t_host_s, transmit_s=0.0, fit_drift: bool | None = None) -> GpsAlignment:
    """Lower-envelope fit of d = t_host - transmit - t_rx against t_rx (NaN pairs ignored)."""
    t_rx = np.asarray(t_rx_s, float)
    d = np.asarray(t_host_s, float) - np.broadcast_to(np.asarray(transmit_s, float), t_rx.shape) - t_rx
    ok = np.isfinite(t_rx) & np.isfinite(d)
    x, d = t_rx[ok], d[ok]
    n = len(x)
    if n == 0:
        return GpsAlignment("none", float("nan"), float("nan"), float("nan"), float("nan"), 0,
                            float("nan"), "no epoch has both a receiver time and a host time")
    x_ref = float(np.mean(x))
    xc = x - x_ref
    if fit_drift is None:
        fit_drift = float(np.ptp(x)) >= MIN_DRIFT_SPAN_S
    if fit_drift and n >= 3:
        from scipy.optimize import linprog
        # max a  s.t.  a + b*xc_i <= d_i  (with sum xc = 0 this is min sum of heights above)
        res = linprog(c=[-1.0, 0.0], A_ub=np.column_stack([np.ones(n), xc]), b_ub=d,
                      bounds=[(None, None), (None, None)], method="highs")
        a, b = (float(v) for v in res.x) if res.success else (float(np.min(d)), 0.0)
        # 95 %: both halves' smallest latencies below u, each half's minimum of n/2 exponential
        # latencies (mean mu) exceeding u with probability exp(-u n / (2 mu)): u = 2 mu ln 40 / n.
        factor = 2.0 * math.log(40.0) / n
    else:
        a, b = float(np.min(d)), 0.0
        factor = math.log(20.0) / n        # the minimum of n: exp(-u n / mu) = 0.05
    heights = d - (a + b * xc)
    mu = float(np.mean(heights)) * n / max(n - (2 if fit_drift else 1), 1)
    return GpsAlignment("lower-envelope", a, b, x_ref, mu * factor, n,
                        float(np.median(heights)),
                        "host receive time minus receiver time, lowest envelope; a constant "
                        "latency floor stays in the offset")
