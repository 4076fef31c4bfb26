"""A station's full error model for a unit (`imu.units.<serial>.model`): the model a session's
samples are compensated with (labkit.flows.calibrate.compensate_session stores them beside the
raw ones) and what it takes off a bias result.

Also the start-of-run checks of a station's units entries that need more than the station schema
can say: each model file read whole (file:line errors in the model file), each simulated unit's
`sim_errors` read as an ImuErrorModel (errors at the station file's line)."""
from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path

import yaml

from labkit.calib.compensate import compensate
from labkit.calib.fullmodel_result import FullModel
from labkit.calib.model_file import load_model
from labkit.core.errors import LabkitError


@dataclass(frozen=True)
class UnitModel:
    path: str
    sha256: str
    serial: int | None          # the serial the model file names (None: not named)
    units_key: object           # the station's units key it came from (a serial or 'default')
    model: FullModel

    def provenance(self, session_serial) -> dict:
        return {"model_file": self.path, "model_sha256": self.sha256,
                "model_serial": self.serial, "session_serial": session_serial,
                "station_units_key": str(self.units_key), "frame": "body",
                "method": self.model.method}


def _file_serial(path: str):
    try:
        doc = yaml.safe_load(Path(path).read_text(encoding="utf-8"))
    except (OSError, yaml.YAMLError):
        return None
    return doc.get("serial") if isinstance(doc, dict) else None


def unit_model(station, serial: int | None) -> UnitModel | None:
    """The model the station names for this serial (its own entry, else 'default'), or None.
    A model file naming another unit's serial is refused (at the station's `model:` line)."""
    key = station.unit_key(serial)
    unit = station.imu.units.get(key)
    if unit is None or getattr(unit, "model", None) is None:
        return None
    model = load_model(unit.model)
    file_serial = _file_serial(unit.model)
    if file_serial is not None and serial is not None and int(file_serial) != int(serial):
        raise station.error(("imu", "units", key, "model"),
                            f"{unit.model} is the model of unit {file_serial}; this IMU is "
                            f"serial {serial}")
    digest = hashlib.sha256(Path(unit.model).read_bytes()).hexdigest()
    return UnitModel(unit.model, digest, file_serial, key, model)


def compensated(session, ref: UnitModel):
    """An opened session's raw samples compensated with `ref` (labkit.calib.compensate), and
    the provenance to store beside them."""
    if len(session.imu) == 0:
        raise LabkitError(f"{session.path}: no IMU samples to compensate")
    return compensate(session.imu, ref.model), ref.provenance(session.imu_serial)


def model_applied(result, data, ref: UnitModel) -> dict:
    """A bias result from one orientation (the 15-state filter's apparent bias) with the unit's
    full model taken off: at the records' inputs, what the model's scale factors,
    non-orthogonality and misalignments, quadratic terms and g-sensitivity add to the output
    (its biases and its mounting rotation left out: the mounting is this session's, and its
    uncertainty is already in the result's sigma) is subtracted. The sigma adds the model's own
    uncertainty of that term (its covariance through the term's Jacobian) in quadrature."""
    import numpy as np

    from labkit.calib import fullmodel as fm

    m = ref.model
    mom = fm.interval_moments(data, None, None)
    w = np.asarray(mom.duration_s, float) / float(np.sum(mom.duration_s))
    keep = np.ones(fm.N_PARAMS, bool)
    for g in ("accel_bias", "gyro_bias", "mounting"):
        keep[fm.group_slice(g)] = False

    def term(p):
        q = np.where(keep, p, 0.0)
        return w @ (fm.predict(q, mom) - fm.predict(np.zeros(fm.N_PARAMS), mom))

    t0 = term(m.params)
    jac = np.zeros((6, m.estimated.size))
    for j, i in enumerate(m.estimated):
        if not keep[i]:
            continue
        h = 1e-6 * fm.TYPICAL[i]
        up, dn = m.params.copy(), m.params.copy()
        up[i] += h
        dn[i] -= h
        jac[:, j] = (term(up) - term(dn)) / (2 * h)
    sd = np.sqrt(np.clip(np.einsum("ij,jk,ik->i", jac, m.covariance, jac), 0, None))
    ba = np.asarray(result.accel_bias_mps2, float) - t0[:3]
    bg = np.asarray(result.gyro_drift_dps, float) - np.degrees(t0[3:])
    sa = np.hypot(np.asarray(result.accel_bias_sigma_mps2, float), sd[:3])
    sg = np.hypot(np.asarray(result.gyro_drift_sigma_dps, float), np.degrees(sd[3:]))
    return {"kind": "bias with the unit's full model applied (its scale factors, "
                    "misalignments, non-linearity and g-sensitivity at these records' inputs "
                    "taken off; its mounting rotation not: the mounting is this session's)",
            "model_file": ref.path, "model_sha256": ref.sha256, "model_serial": ref.serial,
            "accel_bias": {"value": ba, "sigma": sa, "unit": "m/s^2",
                           "model_term": t0[:3]},
            "gyro_drift": {"value": bg, "sigma": sg, "unit": "deg/s",
                           "model_term": np.degrees(t0[3:])},
            "sigma": "1 sigma: the result's and the model's in quadrature"}
