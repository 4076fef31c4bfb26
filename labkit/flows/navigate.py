"""Navigate a field drive: a recorded session or a scenario simulated in-process, then (with
an output folder) the navigation report. The same outputs either way: the summary document and
the report's index.html."""
from __future__ import annotations

import json
import math
import pathlib
from dataclasses import replace

from labkit.calib.result import CalibResult
from labkit.core.errors import LabkitError
from labkit.core.jsondoc import read_json_document
from labkit.flows.field_data import field_data_from_scenario, field_data_from_session
from labkit.nav.loose import NavOptions, navigate
from labkit.report.navigation import summary_document, write_navigation_report


def navigate_scenario(scenario, seed=None, out_dir=None, options=None, calibration=None):
    """Simulate a drive in-process, navigate it (and the other PDOP case for table 4.9), and
    write the report if out_dir is given. Returns (summary document, index.html path | None)."""
    calibration = _load_calibration(calibration) if calibration else None
    data = field_data_from_scenario(scenario, seed=seed)
    return navigate_data(data, f"scenario {scenario}", out_dir, options, calibration)


def navigate_session(path, out_dir=None, options=None, calibration=None):
    """Navigate a recorded field session (its imu and gps groups; the truth too when it is a
    simulated drive); the same outputs as navigate_scenario."""
    calibration = _load_calibration(calibration) if calibration else None
    data = field_data_from_session(path)
    return navigate_data(data, str(path), out_dir, options, calibration)


def navigate_data(data, what, out_dir=None, options=None, calibration=None):
    opts = options or NavOptions()
    if calibration:
        opts = replace(opts, calibration=_load_calibration(calibration))
    try:
        result = navigate(data, opts)
        other_gate = 5.0 if not math.isfinite(opts.pdop_max) else math.inf
        other = navigate(data, replace(opts, pdop_max=other_gate))
    except LabkitError as e:
        raise LabkitError(f"{what}: {e}") from None
    index = None
    if out_dir is not None:
        index = write_navigation_report(result, out_dir, data=data, other=other)
        doc = json.loads((pathlib.Path(out_dir) / "summary.json").read_text(encoding="utf-8"))
    else:
        doc = json.loads(json.dumps(summary_document(result, other)))
    return doc, index


def _load_calibration(path):
    """The --calibration document, checked before any navigating (or simulating) begins."""
    if isinstance(path, dict):
        return path
    doc = read_json_document(path, "--calibration")
    if isinstance(doc, list) and len(doc) == 1:
        doc = doc[0]
    if not isinstance(doc, dict):
        raise LabkitError(f"{path}: --calibration: expected one result object (labkit "
                          "calibrate --json of one session)")
    try:
        CalibResult.from_json_dict(doc)
    except (KeyError, TypeError, ValueError) as e:
        raise LabkitError(f"{path}: --calibration: not a labkit calibration result: missing "
                          f"or bad {e}") from None
    return doc
