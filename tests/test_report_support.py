"""Helpers for the report tests: small session files written from synthetic records with
injected biases."""
from __future__ import annotations

from datetime import datetime, timedelta, timezone

import numpy as np

from labkit.testing.synth import make_session
from labkit.session.writer import SessionWriter

SERIAL = 10597059
NOMINAL_ACCEL = np.array([-0.013, 0.055, -0.011])     # thesis table 4.4
NOMINAL_GYRO = np.array([0.17, 0.14, 0.35])


def write_session(out_dir, *, rate_hz=133.0, duration_s=20.0, accel_bias=NOMINAL_ACCEL,
                  gyro_drift=NOMINAL_GYRO, mounting="M1", serial=SERIAL, yaw_rate_dps=0.0,
                  seed=0, day=0, warmup_s=2.0, bad_packets=0, simulated=True,
                  status="completed", planned_s=None, mount_rad=(0.0, 0.0, 0.0)):
    """A session: a warm-up segment then one calibration segment (static, or the outer axis at
    yaw_rate_dps from yaw 6 deg), with the given constant biases and white noise. planned_s:
    the procedure's record length (default: what was recorded); status: how the run ended."""
    attitude = (0.0, 0.0, 6.0 if yaw_rate_dps else 0.0)
    total = warmup_s + duration_s
    data, _ = make_session(total, rate_hz, accel_bias_mps2=accel_bias, gyro_drift_dps=gyro_drift,
                           yaw_rate_dps=yaw_rate_dps, seed=seed,
                           attitude_deg=(attitude[0], attitude[1],
                                         attitude[2] - yaw_rate_dps * warmup_s),
                           mount_rad=mount_rad)
    t = data.t_s
    rng = np.random.default_rng(seed + 1000)
    start = datetime(2026, 3, 2, 9, 0, tzinfo=timezone.utc) + timedelta(days=day)
    proc = ("yaw_rate_6dps" if yaw_rate_dps else f"static_{rate_hz:g}hz") + "_test"
    truth = {"seed": seed, "imu": {"bias_accel_mps2": list(map(float, accel_bias)),
                                   "bias_gyro_dps": list(map(float, gyro_drift))}}
    w = SessionWriter.create(out_dir, start_utc=start, procedure_name=proc, imu_serial=serial,
                             mounting_id=mounting,
                             metadata={"imu_mode": "continuous" if rate_hz == 133.0 else "polled",
                                       "nominal_rate_hz": rate_hz, "simulated": simulated,
                                       "sim_truth": truth},
                             procedure_text=("name: test\nsteps:\n  - warmup: {duration_s: "
                                             f"{warmup_s}}}\n  - record: {{duration_s: "
                                             f"{planned_s or duration_s}, label: x}}\n"),
                             station_yaml="",
                             background_flush=False)
    w.set_identity(serial, "test firmware", "test table")
    w.add_segment("warmup", "warmup", 3, float(t[0]), float(t[0] + warmup_s),
                  attitude_deg=(attitude[2] - yaw_rate_dps * warmup_s, 0, 0),
                  rate_dps=(yaw_rate_dps, 0, 0))
    label = "yaw_rate_6dps" if yaw_rate_dps else "static"
    w.add_segment(label, "rate" if yaw_rate_dps else "static", 4, float(t[0] + warmup_s),
                  float(t[-1]), attitude_deg=(attitude[2], 0, 0), rate_dps=(yaw_rate_dps, 0, 0))
    temp = 25 + 6 * (1 - np.exp(-t / 10.0)) + 0.05 * rng.standard_normal(len(t))
    ticks = np.round(t / 1.3563e-4).astype(np.int64)
    # the samples' own times as receive times (no clock model applies): t_s is t exactly
    w.append_imu(t, (ticks % 65536).astype(np.uint16), ticks, data.rate_dps, data.accel_mps2,
                 temp)
    w.set_quality(len(t), bad_packets, 0)
    w.set_clock_model({"tick_s": 1.3563e-4, "offset_s": 0.0, "residual_rms_s": 3e-4,
                       "applied_to_t_s": False})
    path = w.path
    w.close(status, "all steps done" if status == "completed" else "operator stop")
    return str(path)


def calibration_of(path):
    """The result `labkit calibrate --json` prints for a session (calibrates again, stores)."""
    from labkit.flows.calibrate import calibrate_session
    return calibrate_session(path, store=True)
