"""Orientations named by where the IMU's axes point, as table angles; and a plan's records.

Table angles (outer, middle, inner) are the yaw, pitch, roll Euler angles of the inner gimbal
relative to local NED (station `mounting.angle_convention`), so C_n^t = R1(inner) R2(middle)
R3(outer); the IMU's nominal axes are r = P t with P from `mounting.imu_axes_at_zero`.

`orient: {x: up, y: north}` names one or two IMU axes. Two fix the orientation (the third axis
completes a right-handed frame). One leaves a turn about that axis free; labkit takes the smallest
rotation from table zero that brings the axis there (a half turn is made about Down, or about
North for an axis that is vertical), so `x: up` is middle +90, `x: south` outer 180 and `z: up`
inner 180.
At middle +-90 deg the outer and inner axes are parallel; the outer angle is then taken as 0.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from labkit.calib.fullmodel import mounting_matrix
from labkit.core.errors import LabkitError
from labkit.core import earth

DIRECTIONS = {"north": (1.0, 0.0, 0.0), "east": (0.0, 1.0, 0.0), "down": (0.0, 0.0, 1.0),
              "south": (-1.0, 0.0, 0.0), "west": (0.0, -1.0, 0.0), "up": (0.0, 0.0, -1.0)}
AXIS_INDEX = {"x": 0, "y": 1, "z": 2}


class OrientError(LabkitError):
    """An orientation request that names no orientation; `field` is the offending key."""

    def __init__(self, field: str, message: str):
        self.field, self.detail = field, message
        super().__init__(f"orient.{field}: {message}" if field else f"orient: {message}")


@dataclass(frozen=True)
class GimbalAngles:
    outer_deg: float
    middle_deg: float
    inner_deg: float

    def as_tuple(self) -> tuple[float, float, float]:
        return (self.outer_deg, self.middle_deg, self.inner_deg)


def imu_axes_ned(angles_deg, mounting=None) -> np.ndarray:
    """(3, 3): row i is the NED direction of IMU axis i at table angles (outer, middle, inner)."""
    outer, middle, inner = (math.radians(a) for a in angles_deg)
    return mounting_matrix(mounting) @ earth.dcm_ned_to_body(inner, middle, outer)


def _clean(deg: float) -> float:
    d = round(deg, 9)
    d = (d + 180.0) % 360.0 - 180.0          # [-180, 180)
    d = 180.0 if d == -180.0 else d           # (-180, 180]
    return 0.0 if d == 0.0 else d


def euler_from_dcm(c_nt) -> GimbalAngles:
    """Table angles of C_n^t (NED to inner gimbal); outer = 0 at middle +-90 deg."""
    c = np.asarray(c_nt, float)
    s = float(np.clip(-c[0, 2], -1.0, 1.0))
    if abs(s) < 1.0 - 1e-12:
        yaw = math.atan2(c[0, 1], c[0, 0])
        roll = math.atan2(c[1, 2], c[2, 2])
        pitch = math.asin(s)
    else:          # gimbal lock: with yaw 0, c10 = +-sin roll, c11 = cos roll
        yaw, pitch = 0.0, math.copysign(math.pi / 2.0, s)
        roll = math.atan2(c[1, 0] if s > 0 else -c[1, 0], c[1, 1])
    return GimbalAngles(_clean(math.degrees(yaw)), _clean(math.degrees(pitch)),
                        _clean(math.degrees(roll)))


def _rotation(axis, angle) -> np.ndarray:
    """Right-handed rotation of vectors about a unit axis (Rodrigues)."""
    k = np.array([[0.0, -axis[2], axis[1]], [axis[2], 0.0, -axis[0]], [-axis[1], axis[0], 0.0]])
    return np.eye(3) + math.sin(angle) * k + (1.0 - math.cos(angle)) * (k @ k)


def smallest_rotation(a, b) -> np.ndarray:
    """The smallest rotation taking unit vector a to b; a half turn about Down (North if a is
    vertical)."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    a, b = a / np.linalg.norm(a), b / np.linalg.norm(b)
    cross, dot = np.cross(a, b), float(np.clip(a @ b, -1.0, 1.0))
    n = np.linalg.norm(cross)
    if n > 1e-12:
        return _rotation(cross / n, math.atan2(n, dot))
    if dot > 0:
        return np.eye(3)
    for cand in (np.array([0.0, 0.0, 1.0]), np.array([1.0, 0.0, 0.0])):
        perp = cand - (cand @ a) * a
        if np.linalg.norm(perp) > 0.5:
            return _rotation(perp / np.linalg.norm(perp), math.pi)
    raise AssertionError("unreachable")


def _direction(field: str, name) -> np.ndarray:
    if isinstance(name, str) and name.lower() in DIRECTIONS:
        return np.array(DIRECTIONS[name.lower()])
    raise OrientError(field, f"unknown direction {name!r}; directions are: "
                             + ", ".join(DIRECTIONS))


def orient_angles(spec: dict, mounting=None) -> GimbalAngles:
    """Table angles that point the named IMU axes in the named directions."""
    if not isinstance(spec, dict) or not spec:
        raise OrientError("", "name at least one IMU axis, e.g. {x: up}")
    for key in spec:
        if key not in AXIS_INDEX:
            raise OrientError(str(key), f"unknown IMU axis {key!r}; axes are x, y, z")
    dirs = {k: _direction(k, v) for k, v in spec.items()}
    p = mounting_matrix(mounting)
    if len(dirs) == 1:
        (axis, d), = dirs.items()
        at_zero = p[AXIS_INDEX[axis]]                 # NED direction of the axis at table zero
        return euler_from_dcm(smallest_rotation(at_zero, d).T)
    names = sorted(dirs, key=AXIS_INDEX.__getitem__)
    a, b = names[0], names[1]
    if abs(dirs[a] @ dirs[b]) > 1e-9:
        raise OrientError(b, f"{b} cannot point {spec[b]} while {a} points {spec[a]}: "
                             "the axes are perpendicular")
    c_bn = np.zeros((3, 3))                           # columns: IMU axes in NED
    c_bn[:, AXIS_INDEX[a]], c_bn[:, AXIS_INDEX[b]] = dirs[a], dirs[b]
    third = ({"x", "y", "z"} - {a, b}).pop()
    i, j, k = AXIS_INDEX[a], AXIS_INDEX[b], AXIS_INDEX[third]
    sign = 1.0 if (j - i) % 3 == 1 else -1.0         # x cross y = z, cyclically
    c_bn[:, k] = sign * np.cross(c_bn[:, i], c_bn[:, j])
    if third in dirs and np.linalg.norm(c_bn[:, k] - dirs[third]) > 1e-9:
        raise OrientError(third, f"{third} {spec[third]} does not make a right-handed frame "
                                 f"with {a} {spec[a]} and {b} {spec[b]}")
    return euler_from_dcm(p.T @ c_bn.T)


def up_angles(up_imu, mounting=None) -> GimbalAngles:
    """Table angles that point the IMU-frame vector up_imu straight up with the outer axis at 0:
    down in the table frame is (-sin middle, sin inner cos middle, cos inner cos middle)."""
    u = np.asarray(up_imu, float)
    if not np.linalg.norm(u) > 0:
        raise OrientError("", "the up vector is zero")
    d = -(mounting_matrix(mounting).T @ u) / np.linalg.norm(u)
    middle = math.asin(float(np.clip(-d[0], -1.0, 1.0)))
    inner = 0.0 if math.hypot(d[1], d[2]) < 1e-12 else math.atan2(d[1], d[2])
    return GimbalAngles(0.0, _clean(math.degrees(middle)), _clean(math.degrees(inner)))


# ------------------------------------------------------------------------------ plan records

@dataclass(frozen=True)
class PlannedRecord:
    label: str
    t_start_s: float
    duration_s: float
    angles_deg: tuple           # (outer, middle, inner) at t_start_s
    outer_rate_dps: float


def plan_records(plan) -> list[PlannedRecord]:
    """Each record of a compiled plan: when it starts, the table angles and the outer rate."""
    out, t = [], 0.0
    for s in plan.steps:
        if s.kind == "record":
            ref = s.reference
            outer, middle, inner = ref.rate_dps
            if middle or inner:
                raise LabkitError(f"record {s.label!r}: only the outer axis may turn")
            out.append(PlannedRecord(s.label, t, s.expected_s, tuple(ref.attitude_deg),
                                     float(outer)))
        t += s.expected_s
    return out


def plan_orientations(plan):
    """(angles (n, 3), outer rates (n,), durations (n,)) of a plan's records, for
    labkit.calib.fullmodel.design_condition."""
    recs = plan_records(plan)
    return (np.array([r.angles_deg for r in recs]), np.array([r.outer_rate_dps for r in recs]),
            np.array([r.duration_s for r in recs]))
