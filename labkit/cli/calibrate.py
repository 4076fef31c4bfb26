"""labkit calibrate: the biases and drifts (and the full model) of sessions."""
from __future__ import annotations

import json
import os
import sys

from labkit.cli.common import (add_command, skip_teardown, failure_status, print_failure, registry_options,
                               registry_url, session_inputs)
from labkit.cli.values import positive, sigma_deg
from labkit.core import fleet
from labkit.core.errors import LabkitError


def add_calibrate(sub) -> None:
    reg = registry_options()
    k = add_command(sub, "calibrate", help="estimate biases and drifts of sessions", parents=[reg])
    k.add_argument("sessions", nargs="+", help="session files or folders of them (a glob such as "
                   "sessions/* is fine: other files are skipped with a warning)")
    k.add_argument("--json", action="store_true", help="one JSON document per session")
    k.add_argument("--compare-integration", action="store_true",
                   help="free integration versus filter (thesis table 4.5 cases)")
    k.add_argument("--recompute", action="store_true",
                   help="run the filter even if the file holds a result of the same configuration")
    k.add_argument("--store", action="store_true",
                   help="record the results in the registry and append each to its session file "
                   "(never overwriting one)")
    fleet.add_arguments(k)
    k.add_argument("--tilt-sigma", type=sigma_deg, metavar="DEG",
                   help="1-sigma of the IMU case's tilt on the table (deg), replacing the "
                   "procedure's and the station's mounting.tilt_sigma_deg")
    k.add_argument("--heading-sigma", type=sigma_deg, metavar="DEG",
                   help="1-sigma of its heading on the table (deg), likewise")
    k.add_argument("--warm-start", metavar="SESSION|RESULT.json",
                   help="start the filter from a previous estimate: a session file (its stored "
                   "result) or a result JSON (labkit calibrate --json); the thesis reran each "
                   "stage from the one before. Stored apart from the zero-start result")
    k.add_argument("--warm-start-scale", type=positive, default=1.0, metavar="K",
                   help="prior 1-sigma = K x the previous result's sigma (default 1)")
    k.add_argument("--model", choices=["auto", "bias", "full"], default="auto",
                   help="the full error model (scale factors, misalignments, mounting, "
                   "non-linearity, g-sensitivity; docs/calibration.md): auto (default) fits it "
                   "when the records hold at least two table states (orientation, outer rate) "
                   "and their design is well conditioned (condition number < 1e4); full fits it "
                   "whenever there are two states; bias: the biases alone, as for one "
                   "orientation. A single-orientation session gives the biases alone either way")
    k.add_argument("--export-model", metavar="FILE.yaml",
                   help="one session: write its full model as a model file a station's "
                   "imu.units entry can name (`model: FILE.yaml`)")
    k.add_argument("--noise-model", choices=["measured", "station", "datasheet"],
                   help="the white noise the sigmas assume: measured from the records (the "
                   "full model's default), the station's figures for the unit (imu.units.<serial>"
                   ".noise; the 15-state filter's default) or the data sheet's bounds (and no "
                   "bias instability); printed beside the result and kept in the JSON")
    k.add_argument("--arw", type=positive, metavar="DEG_PER_RTHR", dest="arw_deg_rthr",
                   help="angle random walk the sigmas assume (deg/sqrt(h)), replacing the "
                   "noise model's")
    k.add_argument("--vrw", type=positive, metavar="MPS_PER_RTHR", dest="vrw_mps_rthr",
                   help="velocity random walk (m/s/sqrt(h)), likewise")
    k.add_argument("--gyro-bias-instability", type=sigma_deg, metavar="DPS",
                   dest="gyro_bias_instability_dps",
                   help="gyro bias instability (Gauss-Markov 1-sigma, deg/s) the full model "
                   "carries between its records, replacing the station's")
    k.add_argument("--accel-bias-instability", type=sigma_deg, metavar="MPS2",
                   dest="accel_bias_instability_mps2",
                   help="accelerometer bias instability (m/s^2), likewise")
    k.add_argument("--bias-correlation-time", type=positive, metavar="S",
                   dest="bias_correlation_time_s",
                   help="the bias instability's correlation time (s), likewise")
    k.set_defaults(handler=cmd_calibrate)


def _noise_figures(a) -> tuple:
    from labkit.calib.noise import FIGURES

    return tuple((k, getattr(a, k)) for k in FIGURES if getattr(a, k, None) is not None)


def cmd_calibrate(a) -> int:
    from labkit.core import fleet
    from labkit.flows.calibrate import CalibrateJob, calibrate_job, compare_integration_session

    if a.compare_integration:
        if a.store or a.workers or a.scheduler:
            raise LabkitError("--compare-integration runs here and registers nothing: drop "
                              "--store, --workers and --scheduler")
        for path in session_inputs("calibrate", a.sessions):
            rows = compare_integration_session(path)
            if a.json:
                print(json.dumps({"session": path, "cases": rows}))
            else:
                from labkit.calib.run import format_comparison
                print(format_comparison(path, rows))
        return 0
    options = fleet.options_from_args(a)
    if a.export_model is not None and len(a.sessions) != 1:
        raise LabkitError("--export-model writes one model file: give one session")
    if a.export_model is not None and a.model == "bias":
        raise LabkitError("--export-model needs the full model: drop --model bias")
    export = os.path.abspath(a.export_model) if a.export_model else None
    # a warm-started result is kept in the session beside the zero-start one and never
    # registered: the calibration of a session is the one from zero
    url = registry_url(a) if a.store and not a.warm_start else None
    warm = (os.path.abspath(a.warm_start) if a.warm_start and options.distributed
            else a.warm_start)
    jobs = [CalibrateJob(p, where=os.path.abspath(p) if options.distributed else None,
                         store_in_file=a.store, reuse=not a.recompute, facts=url is not None,
                         tilt_sigma_deg=a.tilt_sigma, heading_sigma_deg=a.heading_sigma,
                         warm_start=warm, warm_sigma_scale=a.warm_start_scale,
                         model=a.model, export_model=export, noise_model=a.noise_model,
                         noise_figures=_noise_figures(a))
            for p in session_inputs("calibrate", a.sessions)]

    def show(o) -> None:
        if not o.ok:
            print_failure("calibrate", o)
            return
        result = o.value["result"]
        for w in o.value.get("warnings") or ():
            print(f"labkit calibrate: warning: {w}", file=sys.stderr)
        record = result.get("record") or {}
        if not record.get("complete", True):
            print(f"labkit calibrate: warning: {o.item.path}: incomplete record: "
                  f"{record.get('reason')}", file=sys.stderr)
        if a.json:
            print(json.dumps(result), flush=True)
        else:
            from labkit.calib.result import CalibResult
            print(o.item.path)
            print(CalibResult.from_json_dict(result).summary_table(), flush=True)
            if result.get("full_model") is not None:
                from labkit.calib.full_run import summary_table
                print(summary_table(result["full_model"]), flush=True)
        if o.value.get("exported"):
            print(f"{o.item.path}: full model written to {o.value['exported']}",
                  file=sys.stderr if a.json else sys.stdout)
        if url is not None:
            from labkit import registry
            rec = registry.record_calibration(url, registry.SessionFacts.from_dict(o.value["facts"]),
                                              result)
            note = (f"registered as calibration {rec.id}" if rec.new
                    else f"already registered as calibration {rec.id}")
            if rec.superseded:
                note += " (supersedes " + ", ".join(map(str, rec.superseded)) + ")"
            print(f"{o.item.path}: {note}", file=sys.stderr if a.json else sys.stdout)

    outcomes = fleet.run(calibrate_job, jobs, options, on_outcome=show, name="calibrate")
    if any(o.hdf5_write_failed for o in outcomes):
        skip_teardown()
    failed = sum(1 for o in outcomes if not o.ok)
    if failed and len(jobs) > 1:          # one session's own error line says it all
        print(f"labkit calibrate: {failed} of {len(jobs)} sessions failed", file=sys.stderr)
    return failure_status(outcomes)
