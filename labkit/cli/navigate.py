"""labkit navigate: loosely coupled IMU/GPS navigation of a recorded or simulated drive."""
from __future__ import annotations

import json

from labkit.cli.common import add_command
from labkit.cli.values import floats2, floats3, number
from labkit.core.errors import LabkitError

# navigate's model flags: (flag, NavOptions field, help)
_NAV_FLAGS = (
    ("--gps-uere", "gps_uere_m", "slowly varying GPS position error, m per unit DOP"),
    ("--gps-tau", "gps_tau_s", "its correlation time, s"),
    ("--gps-fast", "gps_fast_m", "multipath position error, m per unit DOP"),
    ("--gps-fast-tau", "gps_fast_tau_s", "its correlation time, s"),
    ("--gps-white", "gps_white_m", "white GPS position noise, m per unit DOP"),
    ("--gps-velocity", "gps_velocity_uere_mps", "white GPS velocity noise, m/s per unit DOP"),
    ("--gps-velocity-correlated", "gps_velocity_correlated_mps",
     "correlated GPS velocity error, m/s per unit DOP"),
    ("--gps-velocity-tau", "gps_velocity_tau_s", "its correlation time, s"),
    ("--accel-bias-sigma", "accel_bias_sigma0_mps2",
     "accelerometer bias prior without a calibration, m/s^2"),
    ("--gyro-drift-sigma", "gyro_drift_sigma0_dps", "gyro drift prior without a calibration, "
     "deg/s"),
    ("--gyro-bias-instability", "gyro_bias_instability_dps",
     "gyro bias instability (its random walk), deg/s"),
    ("--accel-bias-instability", "accel_bias_instability_mps2",
     "accelerometer bias instability (its random walk), m/s^2"),
    ("--bias-tau", "bias_correlation_time_s", "the biases' correlation time, s"),
    ("--mount-yaw-sigma", "heading_mount_sigma_deg", "IMU x axis against the car's axis, deg"),
)


def add_navigate(sub) -> None:
    nv = add_command(sub, "navigate", help="loosely coupled IMU/GPS navigation of a drive")
    nv.add_argument("session", nargs="?", help="a recorded field session (.h5: its imu and gps "
                    "groups; errors against the truth when it is a simulated drive)")
    nv.add_argument("--scenario",
                    help="instead of a session: a built-in scenario (short, thesis-route) or a "
                    "scenario YAML file, simulated in-process")
    nv.add_argument("--seed", type=int, help="simulation seed (default: the scenario's)")
    nv.add_argument("-o", "--out", help="folder for the report (default: none written)")
    nv.add_argument("--pdop-max", type=number,
                    help="gate fixes' position above this PDOP (default 5; inf: use every fix)")
    nv.add_argument("--gate-velocity", action="store_true", help="gate the velocity too")
    nv.add_argument("--initial-attitude", type=floats3, metavar="ROLL,PITCH,YAW",
                    help="degrees (default: levelling and the GPS course)")
    nv.add_argument("--calibration", help="calibration JSON (labkit calibrate --json)")
    nv.add_argument("--nav-config", metavar="FILE", help="navigation config (YAML): any of "
                    "the navigator's models by name (docs/navigation.md); flags win over it")
    g = nv.add_argument_group("models (defaults: docs/navigation.md, 'Models and their "
                              "defaults')")
    for flag, name, what in _NAV_FLAGS:
        g.add_argument(flag, dest=name, type=number, metavar="X", help=what)
    g.add_argument("--static-period", type=floats2, metavar="T0,T1", help="seconds on the "
                   "session clock (default: found from the IMU, the GPS speed a check)")
    g.add_argument("--no-nonholonomic", dest="nonholonomic", action="store_const", const=False,
                   help="no lateral-velocity constraint (the vehicle may slide sideways)")
    g.add_argument("--fixed-gps-noise", dest="estimate_gps_noise", action="store_const",
                   const=False, help="the configured GPS noise as it is (no scale estimated "
                   "from the innovations)")
    g.add_argument("--set", action="append", default=[], metavar="NAME=VALUE",
                   help="any navigation option by name (repeatable)")
    nv.add_argument("--json", action="store_true", help="print summary.json")
    nv.set_defaults(handler=cmd_navigate)


def cmd_navigate(a) -> int:
    from labkit.nav.config import load_nav_config, nav_options, parse_setting
    from labkit.flows.navigate import navigate_scenario, navigate_session

    if (a.session is None) == (a.scenario is None):
        raise LabkitError("give a session file or --scenario NAME (one of them)")
    settings = load_nav_config(a.nav_config) if a.nav_config else {}
    settings.update(dict(parse_setting(x) for x in a.set))
    flags = {name: getattr(a, name) for _, name, _ in _NAV_FLAGS}
    flags.update(static_period_s=a.static_period, nonholonomic=a.nonholonomic,
                 estimate_gps_noise=a.estimate_gps_noise, pdop_max=a.pdop_max,
                 gate_velocity=a.gate_velocity or None, initial_attitude_deg=a.initial_attitude)
    options = nav_options(settings, **flags)
    common = dict(out_dir=a.out, options=options, calibration=a.calibration)
    if a.session is not None:
        if a.seed is not None:
            raise LabkitError("--seed is for --scenario: a session holds its own data")
        doc, index = navigate_session(a.session, **common)
    else:
        doc, index = navigate_scenario(a.scenario, seed=a.seed, **common)
    if a.json:
        print(json.dumps(doc))
    else:
        from labkit.report.navigation import format_summary
        print(format_summary(doc))
        if index is not None:
            print(index)
    return 0
