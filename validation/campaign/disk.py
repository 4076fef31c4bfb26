"""A disk that fills during the record. Two ways to make one:

- `tmpfs`: the sessions folder is a small tmpfs (mounting one needs root, or CAP_SYS_ADMIN); at
  FILL_AT_S of the simulators' clock, during the record, another program fills what is left but
  LEFT_FREE_BYTES (`--sim-fault disk.fill_at_s=...`: the simulated world's own event, so in
  virtual time it comes at the same simulated instant whatever the machine's load). The run
  sees the free space fall below its reserve and ends the record, the session closed in the
  file. The simulators' command log is kept on another disk (`.labkit` is a link to it) so that
  it survives as the witness, or, with `sidecars_on_full_disk`, on the full disk too.
- `rlimit`: RLIMIT_FSIZE on the run (inherited by its simulators): a write past the limit fails
  with EFBIG, which needs no privilege and which the free space does not show: the run finds it
  at the failed write, and the file keeps exactly what was written.
"""
from __future__ import annotations

import contextlib
import os
import resource
import shutil
import subprocess
from dataclasses import dataclass, field
from pathlib import Path

from campaign.runs import (PROCEDURES, LiveRun, clocks_of, end_lines, read_sim_log, run_labkit,
                           session_in, sim_logs_in)

PROCEDURE = PROCEDURES / "exit_static.yaml"
TMPFS_BYTES = 16 << 20            # above the run's own estimate (about 10.6 MB) and its reserve
LEFT_FREE_BYTES = 1 << 20         # what the filler leaves: below the run's 2 MB reserve
FILL_AT_S = 12.0                  # simulators' clock: 11 s into the record
RLIMIT_BYTES = 600_000            # a session passes this some 30 s into the record
DETECT_WINDOW_S = 1.0             # from the first failed write to the safe state
CLOSED_WITHIN_S = 2.0             # from the disk filling to a safe, closed session


def tmpfs_unavailable(probe_dir: Path) -> str | None:
    """Why a tmpfs cannot be mounted here (None: it can)."""
    if os.geteuid() != 0:
        return "mounting a tmpfs needs root"
    probe = Path(probe_dir) / "tmpfs-probe"
    probe.mkdir(parents=True, exist_ok=True)
    p = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=64k", "tmpfs", str(probe)],
                       capture_output=True, text=True)
    if p.returncode != 0:
        return f"mount -t tmpfs failed: {p.stderr.strip()}"
    subprocess.run(["umount", str(probe)], capture_output=True)
    return None


@contextlib.contextmanager
def tmpfs(path: Path, size_bytes: int):
    path.mkdir(parents=True, exist_ok=True)
    subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size_bytes}", "tmpfs", str(path)],
                   check=True, capture_output=True)
    try:
        yield path
    finally:
        subprocess.run(["umount", "-l", str(path)], capture_output=True)


from labkit.sim.disk import fill  # noqa: E402,F401  (the world's filler, for the harness too)


@dataclass
class DiskFullRun:
    how: str
    rc: int
    console: str
    stdout: str
    end_lines: list
    session: Path | None                 # a copy on a disk with room, taken before unmounting
    sidecars: dict = field(default_factory=dict)
    log: list = field(default_factory=list)
    t0_s: float | None = None            # session time 0 on the simulators' clock


def run_disk_full(work: Path, how: str = "tmpfs", *, sidecars_on_full_disk: bool = False,
                  seed: int = 8, timeout_s: float = 240.0) -> DiskFullRun:
    work = Path(work)
    keep = work / "kept"
    keep.mkdir(parents=True, exist_ok=True)
    if how == "rlimit":
        out = work / "sessions"

        def limit():
            resource.setrlimit(resource.RLIMIT_FSIZE, (RLIMIT_BYTES, RLIMIT_BYTES))

        run = LiveRun("run", PROCEDURE, "--out", out, "--seed", seed, "--no-calibrate",
                      preexec_fn=limit)
        rc = _finish(run, timeout_s)
        return _collect(how, run, rc, out, keep)
    with tmpfs(work / "disk", TMPFS_BYTES) as disk:
        out = disk / "sessions"
        out.mkdir()
        if not sidecars_on_full_disk:
            (work / "labkit-dir").mkdir()
            (out / ".labkit").symlink_to(work / "labkit-dir")
        run = LiveRun("run", PROCEDURE, "--out", out, "--seed", seed, "--no-calibrate",
                      "--sim-fault", f"disk.fill_at_s={FILL_AT_S:g}",
                      "--sim-fault", f"disk.leave_bytes={LEFT_FREE_BYTES}")
        rc = _finish(run, timeout_s)
        return _collect(how, run, rc, out, keep)


def _finish(run: LiveRun, timeout_s: float) -> int:
    try:
        return run.finish(timeout_s)
    finally:
        run.kill()


def _collect(how, run, rc, out: Path, keep: Path) -> DiskFullRun:
    """Copy what the run left to a disk with room (the tmpfs goes away)."""
    session = session_in(out)
    res = DiskFullRun(how, rc, run.stderr, run.stdout, end_lines(run.stdout), None)
    if session is not None:
        res.session = Path(shutil.copy2(session, keep / session.name))
        side = out / ".labkit"
        for p in side.glob(f"{session.stem}.*"):
            shutil.copy2(p, keep / p.name)
            res.sidecars[p.name.split(".", 1)[1]] = keep / p.name
    logs = sim_logs_in(out)
    if logs:
        res.log = read_sim_log(logs[-1])
    return res


def tools_agree(session: Path, work: Path) -> dict:
    """`labkit repair`, `info` and `calibrate --json` on a copy: what each says is there."""
    import json
    import re

    copy = Path(shutil.copy2(session, Path(work) / f"tools-{session.name}"))
    rep = run_labkit("repair", copy, timeout_s=120)
    info = run_labkit("info", copy, timeout_s=120)
    cal = run_labkit("calibrate", "--json", copy, timeout_s=300)
    out = {"repair_rc": rep.returncode, "repair": rep.stdout.strip() + rep.stderr.strip(),
           "info_rc": info.returncode, "info": info.stdout, "calibrate_rc": cal.returncode,
           "calibrate_err": cal.stderr.strip()}
    m = re.search(r"(\d+) IMU samples and (\d+) segments readable", out["repair"])
    out["repair_samples"] = int(m.group(1)) if m else None
    m = re.search(r"^samples\s+(\d+) IMU samples", info.stdout, re.M)
    out["info_samples"] = int(m.group(1)) if m else None
    try:
        doc = json.loads(cal.stdout.strip().splitlines()[-1])
        out["calibrate_samples"] = doc["n_samples"]
        out["calibration"] = doc
    except (ValueError, IndexError, KeyError):
        out["calibrate_samples"] = None
    from labkit.session.store import SessionStore

    s = SessionStore.open(copy)
    out["store_samples"] = len(s.imu)
    out["status"], out["reason"] = s.status, s.reason
    out["segments"] = [(g.label, g.t_start_s, g.t_end_s) for g in s.segments]
    out["in_segments"] = sum(int(((s.imu.t_s >= g.t_start_s) & (s.imu.t_s < g.t_end_s)).sum())
                             for g in s.segments if g.kind != "warmup")
    out["end"] = s.end
    out["repaired_copy"] = copy
    return out


def time_check(res: DiskFullRun, session_end: dict, readable_copy: Path) -> dict:
    """The first failed write and the safe-stop lines, both on the simulators' clock (the
    session's clock origin read from a copy that opens: `tools_agree` repairs one)."""
    from labkit.core.station import default_station
    from labkit.procedure.plan import compile_plan

    from campaign.exits import safe_stop_after

    t_fail = session_end.get("write_failed_at_s")
    if t_fail is None or res.session is None:
        return {"known": False}
    t0 = clocks_of(readable_copy).t0_s
    plan = compile_plan(str(PROCEDURE), default_station())
    stop = safe_stop_after(res.log, t0 + t_fail, plan.safe_stop_acl)
    return {"known": True, "t_fail_s": t0 + t_fail, **stop}


def fill_check(res: DiskFullRun, tools: dict) -> dict:
    """From the disk filling (FILL_AT_S, the simulators' clock) to the safe stop's read-back,
    and to the session's end record."""
    from labkit.core.station import default_station
    from labkit.procedure.plan import compile_plan

    from campaign.exits import safe_stop_after

    if res.session is None or not tools:
        return {"known": False}
    clocks = clocks_of(tools["repaired_copy"])
    plan = compile_plan(str(PROCEDURE), default_station())
    stop = safe_stop_after(res.log, FILL_AT_S, plan.safe_stop_acl)
    from labkit.session.store import SessionStore

    s = SessionStore.open(tools["repaired_copy"])
    ends = [e.t_s for e in s.events if e.message.startswith("end: ")]
    closed = clocks.from_session(ends[-1]) - FILL_AT_S if ends else float("inf")
    return {"known": True, **stop, "stop_after_fill_s": stop.get("latency_s", float("inf")),
            "closed_after_fill_s": closed}
