"""The noise a calibration assumes, where each figure came from, and what it does to a sigma.

`--noise-model` chooses the white noise:
  measured   the white-noise density measured from the session's records (1 s block means,
             pooled): the full model's default;
  station    the unit's figures in the station's units entry (`noise:`): the 15-state filter's
             default (the data sheet's bounds unless the lab gives better);
  datasheet  the data sheet's bounds (ARW 4.5 deg/sqrt(h), VRW 1 m/s/sqrt(h)), no bias wander.
The bias instability (a Gauss-Markov wander the full model carries between its records) comes
from the units entry (datasheet: none), and every figure can be set on the command line. A
polled record's samples carry the native stream's noise: its density is the figure x
sqrt(native rate / poll rate).
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

import numpy as np

from labkit.core.errors import LabkitError
from labkit.core.station import DATASHEET_ARW_DEG_RTHR, DATASHEET_VRW_MPS_RTHR, UnitNoise

NOISE_MODELS = ("measured", "station", "datasheet")
FIGURES = ("arw_deg_rthr", "vrw_mps_rthr", "gyro_bias_instability_dps",
           "accel_bias_instability_mps2", "bias_correlation_time_s")
UNITS = {"arw_deg_rthr": "deg/sqrt(h)", "vrw_mps_rthr": "m/s/sqrt(h)",
         "gyro_bias_instability_dps": "deg/s", "accel_bias_instability_mps2": "m/s^2",
         "bias_correlation_time_s": "s", "polled_factor": "1"}


@dataclass(frozen=True)
class NoiseRequest:
    """What the user asked (`labkit calibrate --noise-model ... --arw ...`): None = defaults."""

    model: str | None = None
    overrides: dict = field(default_factory=dict)     # FIGURES name -> value

    def __post_init__(self):
        if self.model is not None and self.model not in NOISE_MODELS:
            raise LabkitError(f"--noise-model {self.model!r}: choose one of "
                              + ", ".join(NOISE_MODELS))
        for k, v in self.overrides.items():
            if k not in FIGURES:
                raise LabkitError(f"noise figure {k!r}: one of {', '.join(FIGURES)}")
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0) or (
                    k in ("arw_deg_rthr", "vrw_mps_rthr", "bias_correlation_time_s") and v <= 0):
                raise LabkitError(f"noise figure {k}: expected a positive number, got {v!r}")


@dataclass(frozen=True)
class NoiseAssumptions:
    """The figures one calibration uses, each with its source. White densities are the
    native stream's (deg/sqrt(h), m/s/sqrt(h)); `polled_factor` scales them for the record's
    samples (sqrt(native / poll rate), 1 for a continuous stream)."""

    model: str
    arw_deg_rthr: float
    vrw_mps_rthr: float
    gyro_bias_instability_dps: float
    accel_bias_instability_mps2: float
    bias_correlation_time_s: float
    polled_factor: float
    sources: dict
    warn_ratio: float = 2.0
    refuse_ratio: float = 5.0

    # -- what the estimators take ------------------------------------------------------------
    def expected_density_si(self) -> np.ndarray:
        """(6,) white-noise density of the record's samples, accel x y z then gyro, SI
        ((m/s^2)/sqrt(Hz), (rad/s)/sqrt(Hz)): what a measured density is compared with."""
        vrw = self.vrw_mps_rthr / 60.0 * self.polled_factor
        arw = math.radians(self.arw_deg_rthr / 60.0) * self.polled_factor
        return np.array([vrw] * 3 + [arw] * 3)

    def white_psd_si(self) -> np.ndarray | None:
        """The PSD the full model uses (None: measured from the data)."""
        return None if self.model == "measured" else self.expected_density_si() ** 2

    def noise_config(self, block_s: float = 1.0):
        from labkit.calib.batch import NoiseConfig

        return NoiseConfig(accel_bias_instability_mps2=self.accel_bias_instability_mps2,
                           gyro_bias_instability_dps=self.gyro_bias_instability_dps,
                           bias_correlation_time_s=self.bias_correlation_time_s,
                           block_s=block_s)

    def to_dict(self) -> dict:
        d = asdict(self)
        d["units"] = dict(UNITS)
        d["white_noise"] = ("measured from the records (1 s block means)"
                            if self.model == "measured" else f"the {self.model} figures")
        return d

    def line(self) -> str:
        """One line for the console, beside the result."""
        white = ("white noise measured from the records" if self.model == "measured" else
                 f"white noise ARW {self.arw_deg_rthr:g} deg/sqrt(h), VRW "
                 f"{self.vrw_mps_rthr:g} m/s/sqrt(h) ({self.sources['arw_deg_rthr']})")
        if self.polled_factor != 1.0 and self.model != "measured":
            white += f" x {self.polled_factor:.3g} (polled)"
        bi = (f"bias instability {self.gyro_bias_instability_dps:g} deg/s, "
              f"{self.accel_bias_instability_mps2:g} m/s^2, tau "
              f"{self.bias_correlation_time_s:g} s ({self.sources['gyro_bias_instability_dps']})")
        return f"noise model {self.model}: {white}; {bi}"


def unit_noise(session) -> tuple[UnitNoise, str]:
    """The session's units entry noise figures and what to call their source."""
    st = getattr(session, "station", None)
    if st is None:
        return UnitNoise(), "labkit default (no station snapshot)"
    serial = session.imu_serial
    key = st.unit_key(serial)
    return st.imu_unit(serial if key != "default" else None).noise, f"station units entry {key!r}"


def polled_factor(session) -> float:
    native = float(session.native_rate_hz)
    rate = float(session.meta.get("nominal_rate_hz") or native)
    if session.stream_mode == "polled" and rate < native:
        return math.sqrt(native / rate)
    return 1.0


def assumptions(session, request: NoiseRequest | None = None,
                default_model: str = "measured") -> NoiseAssumptions:
    """The figures for one session: the request's, else the model's, with their sources."""
    request = request or NoiseRequest()
    model = request.model or default_model
    unit, where = unit_noise(session)
    values, sources = {}, {}
    for k in FIGURES:
        if k in request.overrides:
            values[k], sources[k] = float(request.overrides[k]), "command line"
        elif model == "datasheet":
            values[k] = {"arw_deg_rthr": DATASHEET_ARW_DEG_RTHR,
                         "vrw_mps_rthr": DATASHEET_VRW_MPS_RTHR,
                         "bias_correlation_time_s": unit.bias_correlation_time_s}.get(k, 0.0)
            sources[k] = "data sheet" if k != "bias_correlation_time_s" else where
        else:
            values[k], sources[k] = float(getattr(unit, k)), where
    if model == "measured":
        sources["white"] = "measured from the records"
    return NoiseAssumptions(model=model, polled_factor=polled_factor(session), sources=sources,
                            warn_ratio=unit.warn_ratio, refuse_ratio=unit.refuse_ratio, **values)
