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


MATRIX_CONVENTION = (
    "y_a = u_a + k_a .* u_a^2 + b_a, u_a = accel_T f_r;  y_g = u_g + k_g .* u_g^2 + b_g + "
    "gyro_G (mounting_R f_r), u_g = gyro_T w_r.  f_r (m/s^2) and w_r (rad/s, or deg/s: the "
    "matrices are unitless) are the true specific force and rate in the nominal IMU frame r "
    "(r = P t, P the station's imu_axes_at_zero; t the table's inner gimbal frame), y_a and "
    "y_g what the sensors read.  Row i is sensor axis i (x, y, z), column j the input axis j "
    "of r.  accel_T = accel_K mounting_R and gyro_T = gyro_K mounting_R, with accel_K = "
    "D_a (I + L_a) (scale factor, lower-triangular non-orthogonality) and gyro_K = "
    "D_g (I + N_g) (scale factor, misalignment) the maps from the body frame b (x_b along the "
    "x accelerometer, y_b in the plane of x and y), and mounting_R = exp(-[theta x]) the "
    "rotation r -> b.  gyro_G acts on the specific force in b, in (deg/s)/(m/s^2).  To "
    "compensate: invert the quadratic, then apply the inverse of accel_K (gyro_K) for the "
    "body frame, or of accel_T (gyro_T) for the r frame; sigma: 1 sigma of each element.")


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
    record_test: dict | None = None   # batch: the record-by-record residual test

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
                            "matrix": self.correlation(), "unit": "1"}
        d.update(white_psd_si=self.white_psd, n_segments=self.n_segments, chi2=self.chi2,
                 dof=self.dof, condition=self.condition, notes=list(self.notes))
        d["matrices"] = self.matrices()
        if self.record_test is not None:
            d["record_test"] = self.record_test
        d["units"] = {"white_psd_si": ["(m/s^2)^2/Hz"] * 3 + ["(rad/s)^2/Hz"] * 3,
                      "chi2": "1", "dof": "1", "condition": "1", "sigma": "1 sigma, in the "
                      "unit of its value"}
        return to_jsonable(d)

    def matrices(self) -> dict:
        """The model as whole 3x3 matrices, with their 1-sigma (linear propagation of the
        parameter covariance) and the convention they follow."""
        p = self.params
        mats = {"accel_T": lambda q: fm.accel_matrix(q), "gyro_T": lambda q: fm.gyro_matrix(q),
                "accel_K": lambda q: fm.body_matrices(q)[0],
                "gyro_K": lambda q: fm.body_matrices(q)[1],
                "mounting_R": lambda q: fm.mount_rotation(q[..., fm.group_slice("mounting")]),
                "gyro_G": lambda q: fm.gsens_matrix(q) * math.degrees(1.0)}
        out = {}
        for name, f in mats.items():
            value = np.asarray(f(p))
            jac = np.zeros((9, self.estimated.size))
            for j, i in enumerate(self.estimated):
                h = 1e-6 * fm.TYPICAL[i]
                up, dn = p.copy(), p.copy()
                up[i] += h
                dn[i] -= h
                jac[:, j] = (np.asarray(f(up)) - np.asarray(f(dn))).ravel() / (2 * h)
            var = np.einsum("ij,jk,ik->i", jac, self.covariance, jac)
            out[name] = {"value": value, "sigma": np.sqrt(np.clip(var, 0, None)).reshape(3, 3),
                         "unit": "(deg/s)/(m/s^2)" if name == "gyro_G" else "1"}
        out["convention"] = MATRIX_CONVENTION
        return out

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
