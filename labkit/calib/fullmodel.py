"""The full IMU error model on the rate table: parameters, conventions, reference inputs, design.

Frames. t: the table's inner gimbal frame (NED at table zero). r: the nominal IMU frame, r = P t
with P the station's `imu_axes_at_zero` permutation. b: the IMU body frame, defined by the
accelerometer triad: x_b along the x accelerometer's sensitive axis, y_b in the plane of the x and
y sensitive axes. The mounting rotation R (t -> b, applied after P) is exp(-[theta x]), so for small
angles R = I - [theta x], the convention of the station's `mounting.misalignment_deg`.

Sensor model (SI; x_r = reference input in the r frame, u = linear response):
    u_a = D_a (I + L_a) R f_r            y_a = u_a + k_a * u_a^2 + b_a
    u_g = D_g (I + N_g) R w_r            y_g = u_g + k_g * u_g^2 + b_g + G R f_r
D = diag(1 + scale factor); L_a strictly lower triangular (yx, zx, zy: the accelerometer
non-orthogonality); N_g zero-diagonal (xy, xz, yx, yz, zx, zy: gyro misalignment to the body
frame); k the per-axis quadratic non-linearity; G the gyro g-sensitivity (row = gyro axis).
Over an interval of samples the model is averaged exactly from the first two moments of the
reference input (mean x and mean x x^T), so rotating segments need no approximation.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from labkit.calib.data import CalibInput
from labkit.core.errors import LabkitError
from labkit.core import earth

GROUPS = {  # name -> (count, SI unit, labels of the components)
    "accel_bias": (3, "m/s^2", ("x", "y", "z")),
    "accel_scale": (3, "1", ("x", "y", "z")),
    "accel_nonorth": (3, "rad", ("yx", "zx", "zy")),
    "mounting": (3, "rad", ("x", "y", "z")),
    "accel_quad": (3, "1/(m/s^2)", ("x", "y", "z")),
    "gyro_bias": (3, "rad/s", ("x", "y", "z")),
    "gyro_scale": (3, "1", ("x", "y", "z")),
    "gyro_misalign": (6, "rad", ("xy", "xz", "yx", "yz", "zx", "zy")),
    "gyro_quad": (3, "1/(rad/s)", ("x", "y", "z")),
    "gyro_gsens": (9, "(rad/s)/(m/s^2)", ("xx", "xy", "xz", "yx", "yy", "yz", "zx", "zy", "zz")),
}
_OFF = {}
_n = 0
for _g, (_c, _u, _l) in GROUPS.items():
    _OFF[_g] = slice(_n, _n + _c)
    _n += _c
N_PARAMS = _n
NAMES = tuple(f"{g}.{lab}" for g, (_, _, labs) in GROUPS.items() for lab in labs)

# What each procedure family makes observable (the earth rate alone, 4e-3 deg/s, cannot show a
# gyro scale factor or misalignment: a static design estimates the gyro bias and g-sensitivity).
STATIC_GROUPS = ("accel_bias", "accel_scale", "accel_nonorth", "mounting", "accel_quad",
                 "gyro_bias", "gyro_gsens")
FULL_GROUPS = tuple(GROUPS)


class FullModelError(LabkitError):
    """The design or the data cannot give the requested model."""


def group_slice(group: str) -> slice:
    return _OFF[group]


def param_index(groups) -> np.ndarray:
    """Indices into the full parameter vector of the named groups, in vector order."""
    unknown = [g for g in groups if g not in GROUPS]
    if unknown:
        raise FullModelError(f"unknown parameter group {unknown[0]!r}; groups are: "
                             + ", ".join(GROUPS))
    return np.concatenate([np.arange(N_PARAMS)[_OFF[g]] for g in GROUPS if g in groups])


# ------------------------------------------------------------------------------ rotations

def skew(v):
    """[v x] for v (..., 3)."""
    v = np.asarray(v, float)
    z = np.zeros(v.shape[:-1])
    return np.stack([np.stack([z, -v[..., 2], v[..., 1]], -1),
                     np.stack([v[..., 2], z, -v[..., 0]], -1),
                     np.stack([-v[..., 1], v[..., 0], z], -1)], -2)


def mount_rotation(theta):
    """R = exp(-[theta x]) (Rodrigues), (..., 3) -> (..., 3, 3); R ~ I - [theta x] when small."""
    th = np.asarray(theta, float)
    a = np.linalg.norm(th, axis=-1)[..., None, None]
    k = skew(th)
    small = a < 1e-8
    s = np.where(small, 1.0 - a ** 2 / 6.0, np.sin(a) / np.where(small, 1.0, a))
    c = np.where(small, 0.5 - a ** 2 / 24.0, (1.0 - np.cos(a)) / np.where(small, 1.0, a ** 2))
    return np.eye(3) - s * k + c * (k @ k)


def rotation_vector(r):
    """Inverse of mount_rotation for one rotation matrix (angle < pi)."""
    r = np.asarray(r, float)
    # exp(-[th x]) = R  <=>  [th x] = -log(R); log from the antisymmetric part and the trace
    c = np.clip((np.trace(r) - 1.0) / 2.0, -1.0, 1.0)
    a = math.acos(c)
    w = np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]]) / 2.0
    f = 1.0 if a < 1e-8 else a / math.sin(a)
    return -f * w


# ------------------------------------------------------------------------------ matrices

def accel_matrix(p):
    """T_a = D_a (I + L_a) R, (..., N_PARAMS) -> (..., 3, 3)."""
    p = np.asarray(p, float)
    yx, zx, zy = np.moveaxis(p[..., _OFF["accel_nonorth"]], -1, 0)
    one, zero = np.ones_like(yx), np.zeros_like(yx)
    lower = np.stack([np.stack([one, zero, zero], -1), np.stack([yx, one, zero], -1),
                      np.stack([zx, zy, one], -1)], -2)
    d = 1.0 + p[..., _OFF["accel_scale"]]
    return (d[..., :, None] * lower) @ mount_rotation(p[..., _OFF["mounting"]])


def gyro_matrix(p):
    """T_g = D_g (I + N_g) R, (..., N_PARAMS) -> (..., 3, 3)."""
    p = np.asarray(p, float)
    xy, xz, yx, yz, zx, zy = np.moveaxis(p[..., _OFF["gyro_misalign"]], -1, 0)
    one = np.ones_like(xy)
    m = np.stack([np.stack([one, xy, xz], -1), np.stack([yx, one, yz], -1),
                  np.stack([zx, zy, one], -1)], -2)
    d = 1.0 + p[..., _OFF["gyro_scale"]]
    return (d[..., :, None] * m) @ mount_rotation(p[..., _OFF["mounting"]])


def gsens_matrix(p):
    p = np.asarray(p, float)
    return p[..., _OFF["gyro_gsens"]].reshape(p.shape[:-1] + (3, 3))


def body_matrices(p):
    """(K_a, K_g): the sensor maps from the body frame, D (I + L) and D (I + N) (no mounting)."""
    p = np.asarray(p, float)
    q = p.copy()
    q[..., _OFF["mounting"]] = 0.0
    return accel_matrix(q), gyro_matrix(q)


# ------------------------------------------------------------------------------ reference input

@dataclass
class Moments:
    """Per interval: reference inputs in the r frame, first and second moments over its samples.

    w_mean (n, 3) rad/s, w_outer (n, 3, 3); f_mean (n, 3) m/s^2, f_outer (n, 3, 3);
    t_start_s, t_end_s (n,) first sample and one sample interval past the last; n_samples (n,);
    labels (n,) the segment each interval belongs to.
    """

    w_mean: np.ndarray
    w_outer: np.ndarray
    f_mean: np.ndarray
    f_outer: np.ndarray
    t_start_s: np.ndarray
    t_end_s: np.ndarray
    n_samples: np.ndarray
    labels: list = field(default_factory=list)

    def __len__(self):
        return len(self.n_samples)

    @property
    def duration_s(self):
        return self.t_end_s - self.t_start_s

    def take(self, i) -> "Moments":
        """The intervals i (an index, slice or index array) as Moments."""
        i = np.atleast_1d(np.arange(len(self))[i])
        return Moments(self.w_mean[i], self.w_outer[i], self.f_mean[i], self.f_outer[i],
                       self.t_start_s[i], self.t_end_s[i], self.n_samples[i],
                       [self.labels[j] for j in i] if self.labels else [])


def mounting_matrix(mounting=None) -> np.ndarray:
    """P (r = P t) from a station Mounting (or its imu_axes_at_zero); None: x N, y E, z D."""
    if mounting is None:
        return np.eye(3)
    axes = getattr(mounting, "imu_axes_at_zero", mounting)
    vec = {"N": (1, 0, 0), "E": (0, 1, 0), "D": (0, 0, 1),
           "S": (-1, 0, 0), "W": (0, -1, 0), "U": (0, 0, -1)}
    return np.array([vec[axes.x], vec[axes.y], vec[axes.z]], float)


def reference_inputs(t_s, angles_deg, outer_rate_dps, t0_s, site, p_matrix=None):
    """True (w_r rad/s, f_r m/s^2), (N, 3), for the table at angles_deg = (outer, middle, inner)
    at t0_s, the outer axis turning at outer_rate_dps (about Down)."""
    t = np.asarray(t_s, float)
    outer, middle, inner = (math.radians(a) for a in angles_deg)
    rate = math.radians(outer_rate_dps)
    yaw = outer + rate * (t - t0_s)
    c_nt = earth.dcm_ned_to_body(np.full_like(t, inner), np.full_like(t, middle), yaw)
    lat = site.lat_rad
    g = earth.gravity_mps2(lat, site.height_m)
    # w_it^t = C_n^t (w_ie^n + outer rate about Down); f^t = C_n^t (0, 0, -g)
    w_n = earth.earth_rate_ned_rps(lat) + np.array([0.0, 0.0, rate])
    w_t = c_nt @ w_n
    f_t = -g * c_nt[:, :, 2]
    p = np.eye(3) if p_matrix is None else p_matrix
    return w_t @ p.T, f_t @ p.T


def interval_moments(data: CalibInput, block_s: float | None = None, mounting=None) -> Moments:
    """Moments of the reference input over each segment (block_s None) or over blocks of about
    block_s seconds inside each segment, from the samples the segment covers."""
    t = np.asarray(data.t_s, float)
    dt = 1.0 / data.nominal_rate_hz
    p = mounting_matrix(mounting)
    rows = {k: [] for k in ("wm", "wo", "fm", "fo", "t0", "t1", "n", "lab")}
    for seg in sorted(data.segments, key=lambda s: s.t_start_s):
        idx = np.flatnonzero((t >= seg.t_start_s) & (t <= seg.t_end_s))
        if idx.size < 2:
            raise FullModelError(f"segment {seg.label!r} covers {idx.size} sample(s)")
        roll, pitch, yaw = seg.attitude_deg
        rate = seg.yaw_rate_dps if seg.kind == "rate" else 0.0
        w, f = reference_inputs(t[idx], (yaw, pitch, roll), rate, seg.t_start_s, data.site, p)
        n_blk = 1 if block_s is None else max(1, int(round(idx.size * dt / block_s)))
        for part in np.array_split(np.arange(idx.size), n_blk):
            rows["wm"].append(w[part].mean(0))
            rows["wo"].append(np.einsum("ni,nj->ij", w[part], w[part]) / part.size)
            rows["fm"].append(f[part].mean(0))
            rows["fo"].append(np.einsum("ni,nj->ij", f[part], f[part]) / part.size)
            rows["t0"].append(t[idx[part[0]]])
            rows["t1"].append(t[idx[part[-1]]] + dt)
            rows["n"].append(part.size)
            rows["lab"].append(seg.label)
    return Moments(np.array(rows["wm"]), np.array(rows["wo"]), np.array(rows["fm"]),
                   np.array(rows["fo"]), np.array(rows["t0"]), np.array(rows["t1"]),
                   np.array(rows["n"]), rows["lab"])


def interval_means(data: CalibInput, mom: Moments) -> np.ndarray:
    """(n, 6) measured means over the intervals of `mom`: accel x y z (m/s^2), gyro (rad/s)."""
    t = np.asarray(data.t_s, float)
    out = np.empty((len(mom), 6))
    half = 0.5 / data.nominal_rate_hz
    for i in range(len(mom)):
        sel = (t >= mom.t_start_s[i]) & (t < mom.t_end_s[i] - half)
        out[i, :3] = np.asarray(data.accel_mps2)[sel].mean(0)
        out[i, 3:] = np.deg2rad(np.asarray(data.rate_dps)[sel].mean(0))
    return out


# ------------------------------------------------------------------------------ forward model

def predict(p, mom: Moments) -> np.ndarray:
    """Model interval means (..., n, 6) for parameters p (..., N_PARAMS)."""
    p = np.asarray(p, float)
    ta, tg = accel_matrix(p)[..., None, :, :], gyro_matrix(p)[..., None, :, :]
    u_a = np.einsum("...nij,nj->...ni", ta, mom.f_mean)
    u_a2 = np.einsum("...nij,njk,...nik->...ni", ta, mom.f_outer, ta)     # diag(T S T^T)
    u_g = np.einsum("...nij,nj->...ni", tg, mom.w_mean)
    u_g2 = np.einsum("...nij,njk,...nik->...ni", tg, mom.w_outer, tg)
    rf = np.einsum("...ij,nj->...ni", mount_rotation(p[..., _OFF["mounting"]]), mom.f_mean)
    gsens = np.einsum("...ij,...nj->...ni", gsens_matrix(p), rf)
    y_a = u_a + p[..., None, _OFF["accel_quad"]] * u_a2 + p[..., None, _OFF["accel_bias"]]
    y_g = (u_g + p[..., None, _OFF["gyro_quad"]] * u_g2 + p[..., None, _OFF["gyro_bias"]]
           + gsens)
    return np.concatenate([y_a, y_g], -1)


def jacobian(p, mom: Moments, index=None, step=1e-4):
    """d predict / d p[index], (n * 6, len(index)), by central differences of step * TYPICAL.
    The model is at most quadratic in each parameter but the mounting angles, where the
    truncation error is ~ (step * TYPICAL)^2 ~ 1e-12 relative."""
    index = np.arange(N_PARAMS) if index is None else np.asarray(index)
    p = np.asarray(p, float)
    h = step * TYPICAL[index]
    pts = np.repeat(p[None, :], 2 * index.size, 0)
    pts[np.arange(index.size), index] += h
    pts[index.size + np.arange(index.size), index] -= h
    y = predict(pts, mom).reshape(2 * index.size, -1)
    return ((y[:index.size] - y[index.size:]) / (2.0 * h[:, None])).T


# A typical size of each parameter (data-sheet scale): finite-difference steps and column scaling.
TYPICAL = np.concatenate([
    np.full(3, 0.06), np.full(3, 0.01), np.full(3, 5e-3), np.full(3, 0.02), np.full(3, 3e-4),
    np.full(3, math.radians(0.5)), np.full(3, 0.01), np.full(6, 5e-3), np.full(3, 1e-3),
    np.full(9, 1e-4)])


# ------------------------------------------------------------------------------ truth conversion

def _lq(t):
    """T = K Q with K lower triangular (positive diagonal) and Q a rotation."""
    q, u = np.linalg.qr(np.asarray(t, float).T)
    s = np.sign(np.diag(u))
    q, u = q * s, (u.T * s).T
    return u.T, q.T


def params_from_matrices(t_accel, t_gyro, quad_accel=(0, 0, 0), quad_gyro=(0, 0, 0),
                         bias_accel=(0, 0, 0), bias_gyro=(0, 0, 0), gsens=None) -> np.ndarray:
    """The parameter vector of sensor maps given as whole matrices from the r frame (exact).

    quad_*: k on the linear response u (y = u + k u^2); gsens acts on the body-frame force."""
    k, r = _lq(t_accel)
    p = np.zeros(N_PARAMS)
    p[_OFF["accel_scale"]] = np.diag(k) - 1.0
    ku = k / np.diag(k)[:, None]
    p[_OFF["accel_nonorth"]] = (ku[1, 0], ku[2, 0], ku[2, 1])
    p[_OFF["mounting"]] = rotation_vector(r)
    kg = np.asarray(t_gyro, float) @ r.T
    p[_OFF["gyro_scale"]] = np.diag(kg) - 1.0
    ng = kg / np.diag(kg)[:, None]
    p[_OFF["gyro_misalign"]] = (ng[0, 1], ng[0, 2], ng[1, 0], ng[1, 2], ng[2, 0], ng[2, 1])
    p[_OFF["accel_quad"]] = quad_accel
    p[_OFF["gyro_quad"]] = quad_gyro
    p[_OFF["accel_bias"]] = bias_accel
    p[_OFF["gyro_bias"]] = bias_gyro
    if gsens is not None:
        p[_OFF["gyro_gsens"]] = np.asarray(gsens, float).ravel()
    return p


def truth_params(truth: dict, mount_misalignment_rad=(0.0, 0.0, 0.0)) -> np.ndarray:
    """Simulator truth (labkit.sim.imu_errors SensorProcess.to_truth_dict) in this model's
    parameters, with the world's mount rotation. The simulator applies y = (1 + s) M x + k2 (M x)^2
    with M = I + off-diagonal in deg/s and m/s^2; here u = (1 + s) M C x, so k = k2 / (1 + s)^2
    (per deg/s converted to per rad/s for the gyros)."""
    dx, dy, dz = mount_misalignment_rad
    c = np.array([[1.0, dz, -dy], [-dz, 1.0, dx], [dy, -dx, 1.0]])   # the world's small rotation
    sa, sg = np.asarray(truth["scale_factor_accel"]), np.asarray(truth["scale_factor_gyro"])
    ta = (1.0 + sa)[:, None] * np.asarray(truth["misalignment_accel"]) @ c
    tg = (1.0 + sg)[:, None] * np.asarray(truth["misalignment_gyro"]) @ c
    qa = np.asarray(truth["quadratic_accel_per_mps2"]) / (1.0 + sa) ** 2
    qg = np.degrees(np.asarray(truth["quadratic_gyro_per_dps"])) / (1.0 + sg) ** 2
    return params_from_matrices(ta, tg, qa, qg, truth["bias_accel_mps2"],
                                np.deg2rad(truth["bias_gyro_dps"]))


# ------------------------------------------------------------------------------ design

def design_moments(orientations_deg, rates_dps=None, dwell_s=30.0, site=None, mounting=None,
                   rate_hz: float = 133.0) -> Moments:
    """Moments of a planned design: per segment the table angles (outer, middle, inner) and the
    outer-axis rate (0 = static), each held for dwell_s (a number or one per segment)."""
    from labkit.core.site import LABSIM
    site = site or LABSIM
    ori = np.atleast_2d(np.asarray(orientations_deg, float))
    n = len(ori)
    rates = np.zeros(n) if rates_dps is None else np.broadcast_to(np.asarray(rates_dps, float),
                                                                  (n,))
    dwell = np.broadcast_to(np.asarray(dwell_s, float), (n,))
    p = mounting_matrix(mounting)
    rows = []
    t0 = 0.0
    for i in range(n):
        m = max(2, int(round(dwell[i] * rate_hz)))
        t = t0 + np.arange(m) / rate_hz
        w, f = reference_inputs(t, ori[i], rates[i], t0, site, p)
        rows.append((w.mean(0), w.T @ w / m, f.mean(0), f.T @ f / m, t0, t0 + m / rate_hz, m))
        t0 += m / rate_hz
    cols = list(zip(*rows))
    return Moments(*(np.array(c) for c in cols), labels=[f"seg{i}" for i in range(n)])


def white_sigmas(mom: Moments, arw_dps_rthz=4.5 / 60.0, vrw_mps_rthz=1.0 / 60.0) -> np.ndarray:
    """(n, 6) white-noise 1-sigma of each interval mean: density / sqrt(duration)."""
    d = np.asarray(mom.duration_s, float)[:, None]
    dens = np.array([vrw_mps_rthz] * 3 + [math.radians(arw_dps_rthz)] * 3)
    return dens / np.sqrt(d)


def _weighted_design(orientations_deg, rates_dps, groups, dwell_s, site, mounting, arw, vrw):
    mom = design_moments(orientations_deg, rates_dps, dwell_s, site, mounting)
    idx = param_index(groups)
    return idx, jacobian(np.zeros(N_PARAMS), mom, idx) / white_sigmas(mom, arw, vrw).reshape(-1, 1)


def design_condition(orientations_deg, rates_dps=None, groups=FULL_GROUPS, dwell_s=30.0,
                     site=None, mounting=None, arw_dps_rthz=4.5 / 60.0,
                     vrw_mps_rthz=1.0 / 60.0) -> float:
    """Condition number of the noise-weighted design of the estimated groups, each column scaled
    to unit norm (inf when a parameter is not observable), at the nominal (error-free) unit.

    Scale-free: it says how well the parameters are told apart, not how well each is known
    (a column seen only through the earth rate is as good as any once normalised); design_sigmas
    gives the latter."""
    _, j = _weighted_design(orientations_deg, rates_dps, groups, dwell_s, site, mounting,
                            arw_dps_rthz, vrw_mps_rthz)
    norm = np.linalg.norm(j, axis=0)
    if not np.all(norm > 0):           # a parameter the design does not see at all
        return math.inf
    j = j / norm
    s = np.linalg.svd(j, compute_uv=False)
    return float(s[0] / s[-1]) if s[-1] > 0 else math.inf


def design_sigmas(orientations_deg, rates_dps=None, groups=FULL_GROUPS, dwell_s=30.0,
                  site=None, mounting=None, arw_dps_rthz=4.5 / 60.0,
                  vrw_mps_rthz=1.0 / 60.0) -> np.ndarray:
    """Predicted 1-sigma (SI, all N_PARAMS; 0 where not estimated) from white noise alone: the
    Cramer-Rao bound of the design at the given densities (bias instability adds to it)."""
    idx, j = _weighted_design(orientations_deg, rates_dps, groups, dwell_s, site, mounting,
                              arw_dps_rthz, vrw_mps_rthz)
    scale = np.linalg.norm(j, axis=0)
    js = j / scale
    out = np.zeros(N_PARAMS)
    out[idx] = np.sqrt(np.diag(np.linalg.pinv(js.T @ js))) / scale
    return out
