"""Compensated IMU samples beside the raw ones: the group `imu_compensated/`, written after a run
(or an import) closes, outside SWMR, when the station names a full error model for the unit.

    imu_compensated/rate_dps     float64 (N, 3)  angular rate, IMU body frame, deg/s
    imu_compensated/accel_mps2   float64 (N, 3)  specific force, IMU body frame, m/s^2
    attrs provenance_json        {model_file, model_sha256, model_serial, session_serial,
                                  frame, method, created_utc, labkit_version}

Row k is raw IMU sample k (the imu table's row order; its times are the session's t_s).
The session's raw samples are never changed.
"""
from __future__ import annotations

import json
import pathlib
from dataclasses import dataclass
from datetime import datetime, timezone

import h5py
import numpy as np

import labkit
from labkit.core.errors import SessionError

GROUP = "imu_compensated"


@dataclass(frozen=True)
class CompensatedImu:
    rate_dps: np.ndarray
    accel_mps2: np.ndarray
    provenance: dict

    def __len__(self) -> int:
        return len(self.rate_dps)


def add_compensated(path, rate_dps, accel_mps2, provenance: dict) -> None:
    """Write imu_compensated/ into a closed session, whole or not at all (written under a
    temporary name, then renamed: labkit.session.store.whole_group); never overwritten."""
    from labkit.session.rewrite import whole_group
    from labkit.session.store import SessionStore

    path = pathlib.Path(path)
    n = len(SessionStore.open(path, results=False, lazy_imu=True).imu)
    rate, acc = np.asarray(rate_dps, float), np.asarray(accel_mps2, float)
    if rate.shape != (n, 3) or acc.shape != rate.shape:
        raise SessionError(f"{path}: compensated samples {rate.shape} do not match the "
                           f"{n} raw samples")
    doc = {**provenance, "created_utc": datetime.now(timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"),
           "labkit_version": labkit.__version__}
    with whole_group(path, "", GROUP, f"{GROUP}/") as g:
        for name, v in (("rate_dps", rate), ("accel_mps2", acc)):
            g.create_dataset(name, data=v, compression="gzip", shuffle=True)
        g.attrs["provenance_json"] = json.dumps(doc, sort_keys=True)


def read_compensated(path) -> CompensatedImu | None:
    """The session's compensated samples, or None when it has none."""
    path = pathlib.Path(path)
    try:
        with h5py.File(path, "r") as f:
            if GROUP not in f:
                return None
            g = f[GROUP]
            return CompensatedImu(g["rate_dps"][()], g["accel_mps2"][()],
                                  json.loads(g.attrs["provenance_json"]))
    except (OSError, KeyError, ValueError) as e:
        raise SessionError(f"{path}: {GROUP}/ unreadable: {e}") from e
