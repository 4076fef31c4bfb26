"""The end of a run, as the console prints it and `labkit run --json` writes it: one `EndSummary`
for both.

In order: the status; the table's state read back; the data quality (said the moment the safe
stop is confirmed); any error; the calibration's tables and its verdict against the station's
pass limits (after "calibrating <session> ...", which the console prints itself); the session
path, always the last line.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

from labkit.core.jsonconv import to_jsonable

QUANTITY_WORDS = {"accel_bias": "accel bias", "gyro_drift": "gyro drift"}


@dataclass
class Verdict:
    """Each bias estimate against the station's bound for it (labkit.report.verdicts.conformity,
    the report's rule for one mounting: |x| + 2 sigma within the limit passes, |x| - 2 sigma
    beyond it fails, inconclusive between), and the worst of them."""

    verdict: str                     # pass, inconclusive or fail
    limits: dict                     # {"accel_bias_mg": ..., "gyro_drift_deg_h": ...}
    limits_source: str
    axes: dict                       # quantity -> [verdict of x, y, z]
    not_passed: list = field(default_factory=list)   # in words, each estimate that did not pass

    def line(self) -> tuple[str, str]:
        lim = (f"pass limits accel bias {self.limits['accel_bias_mg']:g} mg, gyro drift "
               f"{self.limits['gyro_drift_deg_h']:g} deg/h: {self.limits_source}")
        if self.verdict == "pass":
            return (f"verdict: pass: every bias estimate, +- 2 sigma, within the pass limits "
                    f"({lim})", "bold green")
        word = "FAIL" if self.verdict == "fail" else "inconclusive"
        return (f"verdict: {word}: " + "; ".join(self.not_passed) + f" ({lim})",
                "bold red" if self.verdict == "fail" else "yellow")

    def to_json_dict(self) -> dict:
        return {"verdict": self.verdict, "pass": {"pass": True, "fail": False}.get(self.verdict),
                "rule": "|estimate| +- 2 sigma against the pass limit (labkit.report.verdicts)",
                "limits": self.limits, "limits_source": self.limits_source, "axes": self.axes,
                "not_passed": list(self.not_passed)}


def pass_verdict(calibration, limits, source: str | None) -> Verdict | None:
    """The verdict of one session's bias estimates, or None without a result or limits."""
    if calibration is None or limits is None:
        return None
    from labkit.report import verdicts as V
    from labkit.report.stats import QUANTITIES, USER_UNITS

    estimates = {"accel_bias": (calibration.accel_bias_mps2, calibration.accel_bias_sigma_mps2),
                 "gyro_drift": (calibration.gyro_drift_dps, calibration.gyro_drift_sigma_dps)}
    axes, not_passed = {}, []
    for q in QUANTITIES:
        unit, to_user = USER_UNITS[q]
        bound = limits.bound(q)
        x, u = estimates[q]
        axes[q] = []
        for ax, xi, ui in zip("xyz", x, u):
            xv, uv = float(xi) * to_user, float(ui) * to_user
            v = V.conformity(xv, uv, bound) if math.isfinite(xv) and math.isfinite(uv) \
                else "inconclusive"
            axes[q].append(v)
            if v != "pass":
                where = "beyond" if v == "fail" else "within 2 sigma of"
                not_passed.append(f"{QUANTITY_WORDS[q]} {ax} {xv:+.4g} +- {uv:.2g} {unit} "
                                  f"{where} {bound:g} {unit}")
    verdict = V.worst(v for vs in axes.values() for v in vs)
    return Verdict(verdict, {"accel_bias_mg": limits.bound("accel_bias"),
                             "gyro_drift_deg_h": limits.bound("gyro_drift")},
                   source or "the station's pass limits", axes, not_passed)


@dataclass
class EndSummary:
    """What a run ended with: everything the end block says and `--json` holds."""

    status: str
    reason: str
    exit_status: int | None
    table: str                       # safe, not confirmed safe, never commanded, none (field run)
    table_state: str
    found_live: str | None
    guardian_note: str | None
    quality: dict
    error: str | None
    calibration: object              # CalibResult, or None
    full_model: dict | None
    calibration_error: str | None
    verdict: Verdict | None
    compensation: dict | None
    compensation_error: str | None
    session: str | None
    mounting: str | None = None
    mounting_source: str | None = None
    simulated: bool | None = None

    @classmethod
    def of(cls, result) -> "EndSummary":
        g = lambda name, default=None: getattr(result, name, default)  # noqa: E731
        if g("no_table", False):
            table = "none"
        elif result.table_safe is None:
            table = "never commanded"
        else:
            table = "safe" if result.table_safe else "not confirmed safe"
        calibration = g("calibration")
        try:
            verdict = pass_verdict(calibration, g("pass_limits"), g("limits_source"))
        except Exception:  # noqa: BLE001 - the end is said whatever a verdict would have cost
            verdict = None
        try:
            code = result.exit_code
        except AttributeError:
            code = None
        path = g("path")
        return cls(result.status, result.reason, code, table, result.table_state,
                   result.found_live, g("guardian_note"), dict(result.quality or {}),
                   result.error, calibration, g("full_model"), result.calibration_error,
                   verdict, g("compensation"), g("compensation_error"),
                   None if path is None else str(path), g("mounting"), g("mounting_source"),
                   g("simulated"))

    # -- text -------------------------------------------------------------------------------
    def lines(self) -> list[tuple[str, str | None]]:
        """(text, style) in order; the path is the last."""
        out = [(f"status: {self.status} ({self.reason})", None)]
        out += self._table_lines()
        q = self.quality
        if q:
            out.append(_quality_line(q))
        if q and "gps_fixes" in q:
            out.append(_gps_line(q))
        if self.error:
            out.append((f"error: {self.error}", "bold red"))
        comp = self.compensation
        if comp:
            out.append((f"compensated samples recorded (imu_compensated/) with the model "
                        f"{comp['model_file']} (sha256 {comp['model_sha256'][:12]})", None))
        if self.compensation_error:
            out.append((f"compensation failed: {self.compensation_error}", "yellow"))
        out += self._calibration_lines()
        out.append((self.session if self.session is not None else "no session file was written",
                    None))
        return out

    def _table_lines(self) -> list[tuple[str, str | None]]:
        if self.table == "none":
            return [("table: none (a field run: no table was opened or commanded)", None)]
        if self.table == "never commanded":
            out = [("table: never commanded by this run", None)]
        elif self.table == "safe":
            out = [(f"table safe: {self.table_state} (read back)", "green")]
        else:
            out = [(f"TABLE NOT CONFIRMED SAFE: {self.table_state}. Check the table before "
                    f"anyone approaches it; exit status 3", "bold white on red")]
            if self.guardian_note:
                out.append((f"note: {self.guardian_note}", "bold red"))
        if self.found_live:
            out.append((f"note: the table was found live at start ({self.found_live}) and made "
                        f"safe first", "yellow"))
        return out

    def _calibration_lines(self) -> list[tuple[str, str | None]]:
        out: list[tuple[str, str | None]] = []
        if self.calibration is not None:
            out.append((self.calibration.summary_table(), None))
            if self.full_model:
                from labkit.calib.full_run import summary_table
                out.append((summary_table(self.full_model), None))
        if self.verdict is not None:
            out.append(self.verdict.line())
        if self.calibration_error:
            out.append((f"calibration failed: {self.calibration_error}; exit status "
                        f"{self.exit_status} (the session is kept; `labkit calibrate` on it tries "
                        "again)", "bold red"))
        return out

    # -- JSON -------------------------------------------------------------------------------
    def to_json_dict(self) -> dict:
        cal = None
        if self.calibration is not None or self.calibration_error:
            cal = {"result": (self.calibration.to_json_dict(self.session)
                              if self.calibration is not None else None),
                   "full_model": self.full_model, "error": self.calibration_error,
                   "verdict": self.verdict.to_json_dict() if self.verdict is not None else None}
        return to_jsonable({
            "status": self.status, "reason": self.reason, "exit_status": self.exit_status,
            "table": {"state": self.table, "read_back": self.table_state,
                      "found_live": self.found_live, "guardian_note": self.guardian_note},
            "data_quality": self.quality, "error": self.error, "calibration": cal,
            "compensation": {"model": self.compensation, "error": self.compensation_error}
            if self.compensation or self.compensation_error else None,
            "mounting": {"id": self.mounting, "source": self.mounting_source},
            "simulated": self.simulated,
            "session": self.session, "session_name": Path(self.session).name
            if self.session else None})


def _quality_line(q: dict) -> tuple[str, str | None]:
    loss = q.get("loss_fraction")
    clock = q.get("timing_clock") or ""
    amb, over = q.get("timing_ambiguous_reads", 0), q.get("timing_conflict_reads", 0)
    times = (f"; sample times: {clock}" if clock else "") + (
        f", {amb} reads fitting several counter wraps (the byte count and the nominal rate "
        "chose)" if amb else "") + (f", {over} reads overruled by their receive time"
                                    if over else "")
    return (f"data quality: {q.get('samples', 0)} samples, "
            f"{q.get('recorded_in_segments', 0)} of {q.get('expected_in_segments', 0)} "
            f"expected in records ({'n/a' if loss is None else f'{100 * loss:.2f} % lost'}), "
            f"{q.get('bad_packets', 0)} bad packets, timing: "
            f"{q.get('timing_backward', 0)} backward, {q.get('timing_gaps', 0)} gaps, "
            f"{q.get('timing_duplicates', 0)} duplicates, longest interval "
            f"{1e3 * q.get('timing_longest_interval_s', 0.0):.1f} ms{times}",
            "yellow" if q.get("timing_faults") or q.get("bad_packets")
            or "refused" in clock or over else None)


def _gps_line(q: dict) -> tuple[str, str | None]:
    a = q.get("gps_alignment") or {}
    align = (f"receiver {-a['offset_s']:+.4f} s from the session clock"
             if a.get("method") == "lower-envelope" and a.get("offset_s") is not None
             else f"alignment {a.get('method', 'none')}")
    return (f"gps: {q['gps_fixes']} epochs with a fix, {q['gps_no_fix']} without, "
            f"{q['gps_bad_lines']} bad lines, link {q['gps_link']}; {align}",
            "yellow" if q["gps_link"] != "ok" or q["gps_bad_lines"] else None)


def end_lines(result) -> list[tuple[str, str | None]]:
    """The whole end block of a RunResult, (text, style) pairs; the path is the last line."""
    return EndSummary.of(result).lines()
