"""IMU400CD scaled-mode conversion constants (one unit's calibration sheet) and unit factors.

A station lists these per serial number; nothing here is assumed of a particular unit beyond
the published defaults of the -200 model.
"""
from __future__ import annotations

from typing import Annotated

from pydantic import BaseModel, ConfigDict, Field

STANDARD_GRAVITY_MPS2 = 9.80665          # 1 g by definition (mg and deg/h conversions)
MG_MPS2 = STANDARD_GRAVITY_MPS2 / 1000.0
S_PER_H = 3600.0

Positive = Annotated[float, Field(gt=0, allow_inf_nan=False)]


class ImuUnit(BaseModel):
    """Conversion constants of one unit (by serial number in the station file)."""

    model_config = ConfigDict(extra="forbid", strict=True, allow_inf_nan=False, frozen=True)

    rate_range_dps: Positive = 200.0         # RR: the -200 unit measures +-200 deg/s
    g_range: Positive = 4.0                  # GR: +-4 g (unconfirmed for the CD variant)
    full_scale_factor: Positive = 1.5        # counts span 1.5 x range
    divisor: Positive = 32768.0              # 2^15; some sheets use 32767
    g_mps2: Annotated[float, Field(gt=9.0, lt=10.5)] = 9.80   # the unit's own 1 g
    temp_vref_v: Positive = 5.0              # temperature: T = ((counts*vref/adc) - offset) * gain
    temp_adc_counts: Positive = 4096.0
    temp_offset_v: Annotated[float, Field(allow_inf_nan=False)] = 1.375
    temp_gain_c_per_v: Positive = 44.44
    adc_vref_v: Positive = 5.0               # voltage mode: V = counts * vref / adc (12-bit, 0-5 V)
    adc_counts: Positive = 4096.0
    # The time counter (unconfirmed): where it rolls over, and its tick if the lab knows it
    # (None: learnt from the stream; a polled unit whose counter wraps within two polls needs it)
    counter_rollover: Annotated[int, Field(ge=2, le=1 << 16)] = 1 << 16
    counter_tick_s: Positive | None = None
    # A polled reply's sample instant minus the send instant of its G, and how well that is
    # known (1 sigma). Undocumented: None takes the newest of the unit's native-rate samples
    # at the G, -1 / (2 native rate) +- 1 / (native rate sqrt(12)) (docs/imu400.md).
    poll_delay_s: Annotated[float, Field(ge=-1.0, le=1.0, allow_inf_nan=False)] | None = None
    poll_delay_sigma_s: Annotated[float, Field(ge=0, le=1.0, allow_inf_nan=False)] | None = None

    @property
    def rate_dps_per_count(self) -> float:
        return self.rate_range_dps * self.full_scale_factor / self.divisor

    @property
    def accel_mps2_per_count(self) -> float:
        return self.g_range * self.full_scale_factor / self.divisor * self.g_mps2

    def to_dict(self) -> dict:
        return self.model_dump()
