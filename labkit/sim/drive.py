"""The simulated drive of a run: one vehicle world feeding the IMU and the GPS simulators, and the
truth a session keeps so the drive can be rebuilt exactly when the session is navigated.

The world is `VehicleWorld(scenario)` on the simulators' clock: the IMU simulator asks it for the
specific force and body rate (Earth and transport rate included); the GPS simulator reports
`ScenarioGps(world, seed)` at each epoch (antenna through the lever arm, the scenario's
time-correlated DOP-scaled errors, outages and PDOP spikes). Both draw from the run's seed, each
from its own stream, so `drive_truth(doc)` rebuilds the same world and the same receiver errors
from what the session stores.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from labkit.sim.scenario import Scenario, load_scenario

GPS_STREAM = 0x6750          # the GPS errors' seed stream beside the IMU's (spawned from the seed)
IMU_POWER_ON_S = -120.0      # the unit has been on a while when the drive starts (warm)


@dataclass
class Drive:
    scenario: Scenario
    source: str                # the built-in name or the file it came from
    world: object              # labkit.sim.vehicle.VehicleWorld
    gps: object                # labkit.sim.gps_errors.ScenarioGps
    seed: int

    def truth(self) -> dict:
        """What a session stores to rebuild this drive (JSON)."""
        sc = self.scenario
        return {"scenario": sc.name, "scenario_source": self.source,
                "scenario_model": sc.model_dump(mode="json"), "seed": self.seed,
                "gps_seed": [self.seed, GPS_STREAM], "start_utc": sc.start_utc,
                "duration_s": float(self.world.duration_s),
                "parked_at_start_s": float(self.world.speed.parked_at_start_s),
                "lever_arm_m": list(sc.lever_arm_m), "mount_deg": list(sc.mount_deg),
                "gps_clock_offset_s": sc.gps.clock_offset_s,
                "imu_power_on_s": IMU_POWER_ON_S}


def start_drive(scenario: str | Scenario, seed: int, clock=None) -> Drive:
    from labkit.sim.gps_errors import ScenarioGps
    from labkit.sim.vehicle import VehicleWorld

    sc = scenario if isinstance(scenario, Scenario) else load_scenario(scenario)
    source = scenario if isinstance(scenario, str) else sc.name
    world = VehicleWorld(sc) if clock is None else VehicleWorld(sc, clock=clock)
    gps = ScenarioGps(world, np.random.SeedSequence([int(seed), GPS_STREAM]))
    return Drive(sc, str(source), world, gps, int(seed))


def drive_truth(doc: dict) -> Drive:
    """The drive a session's stored truth describes (labkit.session: metadata sim_truth.drive)."""
    sc = Scenario.model_validate(doc["scenario_model"])
    return start_drive(sc, int(doc["seed"]))
