"""The full model as a YAML file a station can point at, and back.

Units at this edge are the user's (ppm, mrad, deg/s); the conventions are those of
labkit.calib.fullmodel (docs/calibration.md, "Full model"). A station's per-serial units entry is
names the file (`imu.units.<serial>.model: <path>`, relative to the station file); `labkit run` and
`labkit import` then record compensated samples beside the raw ones (docs/session-format.md).
"""
from __future__ import annotations

import math
from pathlib import Path
from typing import Annotated

import numpy as np
import yaml
from pydantic import BaseModel, ConfigDict, Field

from labkit.calib import fullmodel as fm
from labkit.calib.fullmodel_result import FullModel
from labkit.core import yamlsrc

FORMAT = "labkit-imu-model-1"
Num = Annotated[float, Field(allow_inf_nan=False)]
V3 = Annotated[list[Num], Field(min_length=3, max_length=3)]
V6 = Annotated[list[Num], Field(min_length=6, max_length=6)]
M3 = Annotated[list[V3], Field(min_length=3, max_length=3)]

# (section, key, group, factor SI -> file unit)
LAYOUT = (
    ("accel", "bias_mps2", "accel_bias", 1.0),
    ("accel", "scale_factor_ppm", "accel_scale", 1e6),
    ("accel", "nonorthogonality_mrad", "accel_nonorth", 1e3),
    ("accel", "quadratic_per_mps2", "accel_quad", 1.0),
    ("gyro", "bias_dps", "gyro_bias", math.degrees(1.0)),
    ("gyro", "scale_factor_ppm", "gyro_scale", 1e6),
    ("gyro", "misalignment_mrad", "gyro_misalign", 1e3),
    ("gyro", "quadratic_per_dps", "gyro_quad", math.radians(1.0)),
    ("gyro", "g_sensitivity_dps_per_mps2", "gyro_gsens", math.degrees(1.0)),
    ("mounting", "rotation_mrad", "mounting", 1e3),
)


class _M(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True, allow_inf_nan=False)


class AccelSection(_M):
    bias_mps2: V3
    scale_factor_ppm: V3
    nonorthogonality_mrad: V3 = Field(description="yx, zx, zy")
    quadratic_per_mps2: V3 = [0.0, 0.0, 0.0]


class GyroSection(_M):
    bias_dps: V3
    scale_factor_ppm: V3
    misalignment_mrad: V6 = Field(description="xy, xz, yx, yz, zx, zy")
    quadratic_per_dps: V3 = [0.0, 0.0, 0.0]
    g_sensitivity_dps_per_mps2: M3 = [[0.0] * 3] * 3


class MountingSection(_M):
    rotation_mrad: V3


class SigmaSection(_M):
    accel: dict[str, list] = {}
    gyro: dict[str, list] = {}
    mounting: dict[str, list] = {}


class ModelFile(_M):
    format: str = Field(pattern=f"^{FORMAT}$")
    serial: Annotated[int, Field(ge=0, lt=2**32)] | None = None
    method: str = ""
    source: dict[str, str] | None = None     # where the estimate came from (session, rule)
    accel: AccelSection
    gyro: GyroSection
    mounting: MountingSection
    sigma: SigmaSection | None = None


def _vec(section: dict, key: str) -> np.ndarray:
    return np.asarray(section[key], float).ravel()


def to_file_dict(model: FullModel, serial: int | None = None, source: dict | None = None) -> dict:
    d: dict = {"format": FORMAT, "serial": serial, "method": model.method,
               **({"source": {k: str(v) for k, v in source.items()}} if source else {}),
               "accel": {}, "gyro": {}, "mounting": {}, "sigma": {"accel": {}, "gyro": {},
                                                                     "mounting": {}}}
    sig = model.sigmas()
    for sec, key, group, k in LAYOUT:
        v = model.params[fm.group_slice(group)] * k
        s = sig[fm.group_slice(group)] * k
        if group == "gyro_gsens":
            d[sec][key] = v.reshape(3, 3).tolist()
            d["sigma"][sec][key] = s.reshape(3, 3).tolist()
        else:
            d[sec][key], d["sigma"][sec][key] = v.tolist(), s.tolist()
    return d


def save_model(model: FullModel, path, serial: int | None = None,
               source: dict | None = None) -> Path:
    head = ("# labkit IMU error model; conventions: docs/calibration.md, section Full model.\n"
            "# y_a = D_a (I + L_a) R f + k_a u^2 + b_a;  y_g = D_g (I + N_g) R w + k_g u^2 + b_g"
            " + G R f\n")
    path = Path(path)
    path.write_text(head + yaml.safe_dump(to_file_dict(model, serial, source), sort_keys=False,
                                          default_flow_style=None),
                    encoding="utf-8")
    return path


def _check_sigma(loaded, f: ModelFile) -> None:
    if f.sigma is None:
        return
    known = {(sec, key) for sec, key, _, _ in LAYOUT}
    for sec in ("accel", "gyro", "mounting"):
        for key, val in getattr(f.sigma, sec).items():
            path = ("sigma", sec, key)
            if (sec, key) not in known:
                raise loaded.error(path, f"unknown key {key!r}")
            arr = np.asarray(val, float) if _numeric(val) else None
            ref = np.asarray(getattr(getattr(f, sec), key), float)
            if arr is None or arr.shape != ref.shape or not np.all(np.isfinite(arr)) \
                    or np.any(arr < 0):
                raise loaded.error(path, f"expected {ref.size} finite numbers >= 0 shaped like "
                                         f"{sec}.{key}")


def _numeric(val) -> bool:
    try:
        np.asarray(val, float)
        return True
    except (TypeError, ValueError):
        return False


def load_model(path) -> FullModel:
    """Read a model file; ConfigError(file:line: field: message) when it is wrong."""
    loaded = yamlsrc.load_mapping(yamlsrc.load_yaml(path), "labkit IMU model")
    f = yamlsrc.validate(ModelFile, loaded)
    _check_sigma(loaded, f)
    p = np.zeros(fm.N_PARAMS)
    s = np.zeros(fm.N_PARAMS)
    for sec, key, group, k in LAYOUT:
        p[fm.group_slice(group)] = _vec(getattr(f, sec).model_dump(), key) / k
        if f.sigma is not None and key in getattr(f.sigma, sec):
            s[fm.group_slice(group)] = np.asarray(getattr(f.sigma, sec)[key], float).ravel() / k
    est = np.flatnonzero(s > 0)
    return FullModel(params=p, estimated=est, covariance=np.diag(s[est] ** 2),
                     method=f.method or "file", notes=[f"read from {path}"]
                     + ([f"serial {f.serial}"] if f.serial is not None else []))
