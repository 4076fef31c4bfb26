"""The plan a session ran and where the run is in it; the safe stop and its read-back.

The plan is compiled again from what the session keeps (the procedure text exactly as run, the
station snapshot, a simulated drive's scenario), so the page lists the steps `labkit check`
printed, with their expected durations. Where the run is comes from the event log: the engine
logs `step k/N (line L): ...` as each step starts.
"""
from __future__ import annotations

import re
from dataclasses import dataclass

from labkit.core.errors import LabkitError

STEP_EVENT = re.compile(r"^step (\d+)/(\d+) \(line (\d+)\): (.*)$")
SAFE_LINE = "safe stop: "
READ_BACK_OK = "table safe: "
READ_BACK_BAD = "TABLE NOT CONFIRMED SAFE"


@dataclass(frozen=True)
class PlanStep:
    index: int
    line: int
    kind: str
    description: str
    expected_s: float
    worst_s: float


@dataclass(frozen=True)
class PlanView:
    name: str
    steps: tuple
    total_s: float

    def to_dict(self) -> dict:
        return {"name": self.name, "total_s": self.total_s,
                "steps": [vars(s) for s in self.steps]}


def plan_of(procedure_text: str, station, metadata: dict, file: str):
    """(PlanView, None), or (None, why not) when the session's procedure does not compile
    here (no station snapshot, a procedure from another labkit version)."""
    if not procedure_text.strip():
        return None, "the session holds no procedure text"
    if station is None:
        return None, "the session's station snapshot does not load; steps are shown as they start"
    from labkit.procedure.plan import compile_plan_text

    scenario = None
    drive = ((metadata.get("sim_truth") or {}).get("drive") or {})
    if drive.get("scenario_model"):
        from labkit.sim.scenario import Scenario
        try:
            scenario = Scenario.model_validate(drive["scenario_model"])
        except ValueError:
            scenario = None
    try:
        plan = compile_plan_text(procedure_text, station, f"{file}:meta/procedure_text", scenario)
    except (LabkitError, ValueError) as e:
        return None, f"the procedure does not compile here ({e}); steps are shown as they start"
    steps = tuple(PlanStep(s.index, s.line, s.kind, s.description, float(s.expected_s),
                           float(s.worst_s)) for s in plan.steps)
    return PlanView(plan.name, steps, float(sum(s.expected_s for s in steps))), None


def step_starts(events) -> dict:
    """step index (0-based) -> (start time, description, steps in all), from the event log."""
    out = {}
    for e in events:
        m = STEP_EVENT.match(e["message"])
        if m:
            out[int(m.group(1)) - 1] = (e["t_s"], m.group(4), int(m.group(2)), int(m.group(3)))
    return out


def progress(plan: PlanView | None, events, segments, now_s: float, ended: bool) -> dict:
    """The current step, how long it has run, and the time left in it and in the procedure
    (expected durations; a step that runs late has 0 s left, not a negative time)."""
    starts = step_starts(events)
    for s in segments:                  # a step whose start event is gone: its segment's start
        k = s["step_index"]
        if k >= 0 and k not in starts:
            starts[k] = (s["t_start_s"], s["label"], None, None)
    current = max(starts) if starts else None
    steps = list(plan.steps) if plan is not None else []
    total = len(steps) or max((v[2] or 0 for v in starts.values()), default=0)
    out = {"current": current, "steps_total": total,
           "started": {str(k): v[0] for k, v in sorted(starts.items())},
           "descriptions": {str(k): v[1] for k, v in sorted(starts.items())},
           "step_elapsed_s": None, "step_left_s": None, "total_left_s": None}
    if current is None:
        if plan is not None and not ended:
            out["total_left_s"] = plan.total_s
        return out
    elapsed = max(0.0, now_s - starts[current][0])
    out["step_elapsed_s"] = elapsed
    if ended:
        out["step_left_s"] = out["total_left_s"] = 0.0
        return out
    if plan is not None and current < len(steps):
        left = max(0.0, steps[current].expected_s - elapsed)
        out["step_left_s"] = left
        out["total_left_s"] = left + sum(s.expected_s for s in steps[current + 1:])
    return out


def safe_stop_view(events, end: dict, sidecars: dict, table: bool, ended: bool) -> dict:
    """The table's safe stop as the session tells it: the lines sent and each outcome, and the
    read-back (mode and interlock of every axis): from the end record once the run closed it,
    from the guardian's record after a killed run, from the event log before."""
    lines = [e for e in events if e["message"].startswith(SAFE_LINE)]
    back = [e for e in events if e["message"].startswith((READ_BACK_OK, READ_BACK_BAD))]
    view = {"state": "pending", "summary": None, "t_s": None, "by": None,
            "lines": [{"t_s": e["t_s"], "text": e["message"][len(SAFE_LINE):],
                       "ok": e["level"] != "error"} for e in lines]}
    if not table:
        return {**view, "state": "none", "summary": "a field run: no table was commanded"}
    if back:
        last = back[-1]
        ok = last["message"].startswith(READ_BACK_OK)
        view.update(state="confirmed" if ok else "not-confirmed", summary=last["message"],
                    t_s=last["t_s"], by="run")
    stop = end.get("safe_stop") if isinstance(end, dict) else None
    if isinstance(stop, dict):
        ok = bool(stop.get("confirmed"))
        view.update(state="confirmed" if ok else "not-confirmed", by="run",
                    summary=view["summary"] or (READ_BACK_OK if ok else READ_BACK_BAD + ": ")
                    + str(stop.get("summary", "")), read_back=stop.get("states"))
    elif "safe_stop" in end and stop is None and end.get("status"):
        if view["state"] == "pending":
            view.update(state="never-commanded", summary="the run never commanded the table")
    guardian = sidecars.get("guardian")
    if isinstance(guardian, dict) and "confirmed" in guardian:
        ok = bool(guardian["confirmed"])
        view.update(state="confirmed" if ok else "not-confirmed", by="guardian",
                    summary=f"{guardian.get('summary', '')} (by the guardian, after the run "
                            f"process ended without closing the run)",
                    read_back=guardian.get("states"))
    elif ended and view["state"] == "pending":
        view.update(state="unknown", summary="the run ended without a safe stop in the record")
    return view
