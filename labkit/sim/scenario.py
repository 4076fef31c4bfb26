"""Drive scenarios: where the car starts, the road it follows, how fast, and what the GPS sees.

A scenario is a YAML file (schema below, errors as file:line:field). Built-in scenarios live in
labkit/sim/scenarios/ and are found by name (`short`, `thesis-route`); anything else is a path.

Conventions: NED, angles in degrees at this edge. A curve with a positive angle turns right
(heading increases, clockwise seen from above). Lever arm and mount are in the IMU body frame
(x forward along the road, y right, z down). Times are seconds from the start of the scenario.
"""
from __future__ import annotations

import math
from importlib import resources
from pathlib import Path
from typing import Annotated, Literal, Optional

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from labkit.core.errors import ConfigError
from labkit.core.yamlsrc import load_mapping, validate

_STRICT = ConfigDict(extra="forbid", allow_inf_nan=False, frozen=True)
Pos = Annotated[float, Field(gt=0)]
NonNeg = Annotated[float, Field(ge=0)]
Vec3 = tuple[float, float, float]


class StartPoint(BaseModel):
    model_config = _STRICT
    lat_deg: Annotated[float, Field(ge=-85, le=85)]
    lon_deg: Annotated[float, Field(ge=-180, le=360)]
    h_m: Annotated[float, Field(ge=-500, le=9000)]


class Leg(BaseModel):
    """One piece of road: `straight_m`, or a curve of `curve_deg` on `radius_m`."""

    model_config = _STRICT
    straight_m: Optional[Pos] = None
    curve_deg: Optional[Annotated[float, Field(ge=-360, le=360)]] = None
    radius_m: Optional[Annotated[float, Field(ge=5)]] = None

    @model_validator(mode="after")
    def _one_kind(self):
        if (self.straight_m is None) == (self.curve_deg is None):
            raise ValueError("a leg is either straight_m or curve_deg with radius_m")
        if self.curve_deg is not None and self.radius_m is None:
            raise ValueError("a curve needs radius_m")
        if self.curve_deg == 0:
            raise ValueError("curve_deg must not be 0 (use straight_m)")
        return self

    @property
    def length_m(self) -> float:
        if self.straight_m is not None:
            return self.straight_m
        return math.radians(abs(self.curve_deg)) * self.radius_m

    @property
    def curvature_1pm(self) -> float:
        return 0.0 if self.curve_deg is None else math.copysign(1.0 / self.radius_m,
                                                                self.curve_deg)


class Road(BaseModel):
    model_config = _STRICT
    legs: Annotated[list[Leg], Field(min_length=1)]
    # Length over which curvature ramps between legs (a clothoid): keeps the lateral
    # acceleration, and so the specific force, continuous.
    transition_m: Annotated[float, Field(gt=0)] = 20.0
    # Height above the start along the road: (distance_m, dh_m) knots, joined smoothly.
    height: list[tuple[NonNeg, float]] = [(0.0, 0.0)]

    @model_validator(mode="after")
    def _fits(self):
        short = [i for i, leg in enumerate(self.legs) if leg.length_m < self.transition_m]
        if short:
            raise ValueError(f"leg {short[0]} is shorter than transition_m "
                             f"({self.legs[short[0]].length_m:.1f} m < {self.transition_m} m)")
        d = [k[0] for k in self.height]
        if any(b <= a for a, b in zip(d, d[1:])):
            raise ValueError("height knots need increasing distance_m")
        return self


class Phase(BaseModel):
    """Change speed to `speed_mps` (default: keep it), then hold it for `hold_s`."""

    model_config = _STRICT
    speed_mps: Optional[Annotated[float, Field(ge=0, le=15)]] = None
    hold_s: NonNeg = 0.0


class Motion(BaseModel):
    model_config = _STRICT
    # Peak acceleration of each speed change; a change takes pi |dv| / (2 max_accel).
    max_accel_mps2: Annotated[float, Field(gt=0, le=4)] = 1.0
    phases: Annotated[list[Phase], Field(min_length=1)]


class Window(BaseModel):
    model_config = _STRICT
    start_s: NonNeg
    end_s: NonNeg

    @model_validator(mode="after")
    def _order(self):
        if not self.end_s > self.start_s:
            raise ValueError(f"end_s ({self.end_s}) must be after start_s ({self.start_s})")
        return self


class PdopSpike(Window):
    """PDOP raised to `pdop` (ramps of `ramp_s` at each end); while it is at its peak the fixes
    are off by `jump_m` horizontally (azimuth given or drawn) and `jump_down_m` vertically."""

    pdop: Annotated[float, Field(gt=1, le=50)] = 7.0
    ramp_s: NonNeg = 2.0
    jump_m: NonNeg = 0.0
    jump_azimuth_deg: Optional[float] = None
    jump_down_m: float = 0.0


class ConstellationModel(BaseModel):
    """The second receiver (`model: constellation`): DOPs from the satellites it tracks, which
    rise and set; errors on three time scales, partly re-drawn at each change of the satellite
    set; time-correlated Doppler velocity. See labkit.sim.gps_errors.ConstellationGps."""

    model_config = _STRICT
    sats_min: Annotated[int, Field(ge=4, le=12)] = 5
    sats_max: Annotated[int, Field(ge=4, le=16)] = 11
    sats_start: Annotated[int, Field(ge=4, le=16)] = 8
    change_mean_s: Pos = 40.0            # mean time between changes of the satellite set
    hdop_k: Pos = 2.6                    # HDOP ~ hdop_k / sqrt(n - 3) x a per-set geometry factor
    geometry_sigma: NonNeg = 0.15        # lognormal spread of that factor
    hdop_fraction_range: tuple[Annotated[float, Field(gt=0.2, lt=0.95)],
                               Annotated[float, Field(gt=0.2, lt=0.95)]] = (0.45, 0.7)
    slow_m: NonNeg = 2.0                 # slowly varying error (ionosphere, orbit, clock), per DOP
    slow_tau_s: Pos = 300.0
    fast_m: NonNeg = 1.0                 # multipath: tens of seconds
    fast_tau_s: Pos = 8.0
    white_m: NonNeg = 0.5                # receiver noise per epoch
    change_keep: Annotated[float, Field(ge=0, le=1)] = 0.6   # correlation of the slow error
    #                                      across a change of the satellite set (1: no jump)
    velocity_mps: NonNeg = 0.08          # Doppler velocity error, first-order Gauss-Markov
    velocity_tau_s: Pos = 3.0
    velocity_white_mps: NonNeg = 0.03

    @model_validator(mode="after")
    def _order(self):
        if not self.sats_min <= self.sats_start <= self.sats_max:
            raise ValueError(f"need sats_min <= sats_start <= sats_max, got {self.sats_min}, "
                             f"{self.sats_start}, {self.sats_max}")
        lo, hi = self.hdop_fraction_range
        if not lo <= hi:
            raise ValueError("hdop_fraction_range: give (low, high)")
        return self


class GpsModel(BaseModel):
    """Stand-alone receiver errors: see labkit.sim.gps_errors for the models."""

    model_config = _STRICT
    # gauss-markov: one first-order Gauss-Markov error per axis, DOPs on a slow sinusoid (the
    # fields below); constellation: the second receiver (the `constellation` block). Rate,
    # clock offset, outages and PDOP spikes are common to both.
    model: Literal["gauss-markov", "constellation"] = "gauss-markov"
    constellation: ConstellationModel = ConstellationModel()
    rate_hz: Annotated[float, Field(gt=0, le=20)] = 2.0
    clock_offset_s: float = 0.0          # receiver time minus host time
    uere_m: NonNeg = 1.6                 # time-correlated range error, scaled by the DOPs
    tau_s: Pos = 30.0                    # its correlation time (first-order Gauss-Markov)
    white_m: NonNeg = 0.3                # uncorrelated part per epoch, scaled by the DOPs
    velocity_uere_mps: NonNeg = 0.03     # Doppler velocity noise, scaled by the DOPs
    pdop_nominal: Annotated[float, Field(ge=1, le=5)] = 1.9
    pdop_wander: NonNeg = 0.3            # slow change of the geometry (amplitude)
    wander_period_s: Pos = 1200.0
    hdop_fraction: Annotated[float, Field(gt=0.2, lt=0.95)] = 0.55   # HDOP / PDOP
    outages: list[Window] = []
    pdop_spikes: list[PdopSpike] = []


class Scenario(BaseModel):
    model_config = _STRICT
    name: str
    seed: int = 0
    # UTC at world time 0 of a simulated run (the receiver's clock, and a simulated field
    # session's start): whole seconds, so the receiver's epochs fall on the world's grid.
    start_utc: str = "2006-11-20T14:31:00Z"
    start: StartPoint
    heading_deg: float                   # of the first leg, from north
    mount_deg: Vec3 = (0.0, 0.0, 0.0)    # IMU case roll, pitch, yaw relative to the car body
    lever_arm_m: Vec3 = (0.0, 0.0, 0.0)  # IMU -> GPS antenna, IMU body axes
    path: Road
    motion: Motion
    gps: GpsModel = GpsModel()

    @field_validator("start_utc")
    @classmethod
    def _whole_seconds(cls, text: str):
        from labkit.core.gpstime import parse_utc

        try:
            t = parse_utc(text)
        except Exception as e:  # TimeError: its message says what an ISO time looks like
            raise ValueError(str(e)) from None
        if t.microsecond:
            raise ValueError(f"{text!r}: give whole seconds")
        return text

    @property
    def start_posix_s(self) -> float:
        from labkit.core.gpstime import parse_utc

        return parse_utc(self.start_utc).timestamp()

    @property
    def duration_s(self) -> float:
        from labkit.sim.vehicle import SpeedProfile

        return SpeedProfile(self.motion).duration_s


BUILT_IN = ("short", "short-constellation", "thesis-route")


def _builtin_path(name: str):
    return resources.files("labkit.sim") / "scenarios" / f"{name}.yaml"


def load_scenario(name_or_path: str | Path) -> Scenario:
    """A built-in scenario by name or a scenario file; every mistake is a ConfigError."""
    text = str(name_or_path)
    if text in BUILT_IN:
        src = _builtin_path(text)
        from labkit.core.yamlsrc import load_yaml_text
        loaded = load_mapping(load_yaml_text(src.read_text(encoding="utf-8"), f"{text}.yaml"),
                              "scenario")
    else:
        if not Path(text).exists() and not text.endswith((".yaml", ".yml")):
            raise ConfigError(text, None, "", "no such scenario file; built-in scenarios: "
                              + ", ".join(BUILT_IN))
        loaded = load_mapping(text, "scenario")
    sc = validate(Scenario, loaded)
    _check_fits(sc, loaded)
    return sc


def _check_fits(sc: Scenario, loaded) -> None:
    """The drive must stay on the road and the GPS windows inside the drive."""
    from labkit.sim.vehicle import SpeedProfile

    prof = SpeedProfile(sc.motion)
    road = sum(leg.length_m for leg in sc.path.legs)
    if prof.distance_m > road:
        raise loaded.error(("motion", "phases"), f"the phases drive {prof.distance_m:.0f} m but "
                           f"the path is {road:.0f} m long")
    for key in ("outages", "pdop_spikes"):
        for i, w in enumerate(getattr(sc.gps, key)):
            if w.end_s > prof.duration_s:
                raise loaded.error(("gps", key, i, "end_s"), f"after the end of the drive "
                                   f"({prof.duration_s:.0f} s)")
