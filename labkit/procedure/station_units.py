"""A station's IMU units read whole before a run: every full-model file, and every simulated
unit's error model (the simulator's own validation, its messages without its class names)."""
from __future__ import annotations

from labkit.calib.unit_model import load_model
from labkit.core.errors import LabkitError
from labkit.sim.imu_errors import ImuErrorModel
from labkit.sim.imu_link import split_sim_unit


def check_station_units(station) -> None:
    """Every model file and simulated error model of a station's units, before a run starts."""
    for key, unit in station.imu.units.items():
        if getattr(unit, "model", None) is not None:
            load_model(unit.model)
        errs = getattr(unit, "sim_errors", None)
        if errs is not None:
            try:
                model_fields, _ = split_sim_unit(errs)
                ImuErrorModel.from_mapping(model_fields)
            except LabkitError as e:
                msg = str(e)
                for head in ("ImuErrorModel: ", "ImuErrorModel.", "ImuSimulator.",
                             "ReadPattern."):
                    msg = msg[len(head):] if msg.startswith(head) else msg
                raise station.error(("imu", "units", key, "sim_errors"), msg) from None
