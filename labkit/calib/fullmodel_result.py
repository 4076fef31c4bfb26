"""FullModel: the estimated error model with 1-sigma and correlations, in SI with user views."""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from labkit.calib import fullmodel as fm
from labkit.core.jsonconv import to_jsonable

# group -> (factor SI -> user unit, user unit, JSON key)
USER_UNITS = {
    "accel_bias": (1.0, "m/s^2", "accel_bias"),
    "accel_scale": (1e6, "ppm", "accel_scale_factor"),
    "accel_nonorth": (1e3, "mrad", "accel_nonorthogonality"),
    "mounting": (1e3, "mrad", "mounting_rotation"),
    "accel_quad": (1.0, "1/(m/s^2)", "accel_quadratic"),
    "gyro_bias": (math.degrees(1.0), "deg/s", "gyro_drift"),
    "gyro_scale": (1e6, "ppm", "gyro_scale_factor"),
    "gyro_misalign": (1e3, "mrad", "gyro_misalignment"),
    "gyro_quad": (math.radians(1.0), "1/(deg/s)", "gyro_quadratic"),
    "gyro_gsens": (math.degrees(1.0), "(deg/s)/(m/s^2)", "gyro_g_sensitivity"),
}


@dataclass
class FullModel:
    """params: the whole parameter vector (SI, fm.NAMES order; groups not estimated hold the
    values they were fixed at). estimated: indices of the estimated parameters; covariance: their
    covariance (SI). method: 'batch' or 'filter'. white_psd: per channel (accel x y z, gyro x y z)
    the white-noise density^2 used (SI, (m/s^2)^2/Hz and (rad/s)^2/Hz)."""

    params: np.ndarray
    estimated: np.ndarray
    covariance: np.ndarray
    method: str
    white_psd: np.ndarray = field(default_factory=lambda: np.zeros(6))
    n_segments: int = 0
    chi2: float | None = None
    dof: int | None = None
    condition: float | None = None
    notes: list = field(default_factory=list)

    @property
    def groups(self) -> list[str]:
        est = set(self.estimated.tolist())
        return [g for g in fm.GROUPS if set(range(fm.N_PARAMS)[fm.group_slice(g)]) <= est]

    def sigmas(self) -> np.ndarray:
        """1-sigma of every parameter (SI); 0 where a parameter was held fixed."""
        s = np.zeros(fm.N_PARAMS)
        s[self.estimated] = np.sqrt(np.diag(self.covariance))
        return s

    def correlation(self) -> np.ndarray:
        sd = np.sqrt(np.diag(self.covariance))
        return self.covariance / np.outer(sd, sd)

    def value(self, group: str) -> np.ndarray:
        return self.params[fm.group_slice(group)].copy()

    def sigma(self, group: str) -> np.ndarray:
        return self.sigmas()[fm.group_slice(group)]

    def user(self, group: str) -> tuple[np.ndarray, np.ndarray, str]:
        """(value, sigma, unit) of a group in its user unit (ppm, mrad, deg/s, ...)."""
        k, unit, _ = USER_UNITS[group]
        return self.value(group) * k, self.sigma(group) * k, unit

    def to_json_dict(self) -> dict:
        """accel_bias and gyro_drift keep the CalibResult keys and units; one key per group more,
        each {value, sigma, unit, components, estimated}; the correlation matrix of the estimated
        parameters under `correlation` with their names."""
        d = {"method": self.method, "model": "labkit full IMU model v1"}
        est = set(self.estimated.tolist())
        for g in fm.GROUPS:
            v, s, unit = self.user(g)
            _, _, labels = fm.GROUPS[g]
            d[USER_UNITS[g][2]] = {"value": v, "sigma": s, "unit": unit,
                                   "components": list(labels),
                                   "estimated": all(i in est for i in
                                                    range(fm.N_PARAMS)[fm.group_slice(g)])}
        d["correlation"] = {"names": [fm.NAMES[i] for i in self.estimated],
                            "matrix": self.correlation()}
        d.update(white_psd_si=self.white_psd, n_segments=self.n_segments, chi2=self.chi2,
                 dof=self.dof, condition=self.condition, notes=list(self.notes))
        return to_jsonable(d)

    def summary_table(self) -> str:
        lines = [f"labkit full model ({self.method}): {len(self.estimated)} parameters from "
                 f"{self.n_segments} segments"
                 + (f", chi2/dof {self.chi2 / self.dof:.2f}" if self.chi2 and self.dof else "")]
        for g in self.groups:
            v, s, unit = self.user(g)
            labels = fm.GROUPS[g][2]
            cells = "  ".join(f"{lab} {a:+.5g} +- {b:.2g}" for lab, a, b in zip(labels, v, s))
            lines.append(f"  {g:<14} [{unit}]  {cells}")
        lines += [f"note: {n}" for n in self.notes]
        return "\n".join(lines)
