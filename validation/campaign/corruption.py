"""`labkit run` with its simulators on threads of this process, so that their ground truth (every
IMU packet sent, with the bytes altered or dropped in it) stays reachable: corrupted and dropped
bytes against what the session kept, and the data of a run cut short against what was sent.
Virtual time unless a speed is given."""
from __future__ import annotations

import contextlib
from pathlib import Path

import numpy as np

from campaign.runs import PROCEDURES, cli, session_in

FAULT_PROCEDURE = PROCEDURES / "fault_static.yaml"     # 2 s warm-up, 20 s record, 133 Hz


class Capture:
    def __init__(self):
        self.sims = None


@contextlib.contextmanager
def labkit_in_process():
    """`labkit run` here, its simulators started in this process instead of a child."""
    import labkit.sim.serve as serve

    cap = Capture()
    real = serve.start_subprocess, serve.spawn_subprocess

    def start(cfg, timeout_s: float = 60.0):
        cap.sims = serve.start_in_process(cfg)
        return cap.sims

    class Booting:                          # what spawn_subprocess hands back, on threads here
        def __init__(self, cfg):
            self.cfg = cfg

        def wait_ready(self, timeout_s: float = 60.0):
            return start(self.cfg)

    serve.start_subprocess, serve.spawn_subprocess = start, Booting
    try:
        yield cap
    finally:
        serve.start_subprocess, serve.spawn_subprocess = real


def run_in_process(work: Path, *args, procedure: Path = FAULT_PROCEDURE, seed: int = 5):
    argv = ["run", procedure, "--out", work, "--seed", seed, "--no-calibrate", "--quiet", *args]
    with labkit_in_process() as cap:
        rc, out, err, raised = cli(argv)
    return cap, rc, out, err, raised


def corruption_run(work: Path, *, corrupt: float = 1e-3, drop: float = 2e-4, seed: int = 5,
                   procedure: Path = FAULT_PROCEDURE) -> dict:
    """A run with corrupted and dropped IMU bytes; the session against the packet ground truth."""
    from labkit.session.store import SessionStore

    cap, rc, out, err, raised = run_in_process(
        work, "--sim-fault", f"corrupt_byte_rate={corrupt}", "--sim-fault",
        f"drop_byte_rate={drop}", procedure=procedure, seed=seed)
    s = SessionStore.open(session_in(work))
    got = s.imu.counter
    truth = cap.sims.imu_sim.truth.packets.arrays()
    damaged = (truth["corrupted_bytes"] > 0) | (truth["dropped_bytes"] > 0)
    m = match_packets(got, truth["counter"], damaged)
    return {"rc": rc, "status": s.status, "traceback": raised or "Traceback" in err,
            "corrupt_byte_rate": corrupt, "drop_byte_rate": drop, "packets_sent": len(damaged),
            "packets_damaged": int(damaged.sum()), "packets_intact": int((~damaged).sum()),
            "samples_in_session": len(got), "quality": s.quality, **m}


def match_packets(got, sent, damaged, window: int = 64) -> dict:
    """Walk the session's counters along the packets sent: each must be the next intact one."""
    j, matched, undetected, invented = 0, np.zeros(len(sent), bool), 0, 0
    for c in got:
        hits = np.flatnonzero(sent[j:j + window] == c)
        if not len(hits):
            invented += 1                  # a sample no packet carried
            continue
        k = j + int(hits[0])
        if damaged[k]:
            undetected += 1                # a damaged packet passed as good
        matched[k] = True
        j = k + 1
    return {"damaged_accepted": undetected, "samples_invented": invented,
            "intact_lost": int(np.count_nonzero(~damaged & ~matched))}


IN_FLIGHT_S = 0.1   # the simulators produce output one clock step (a telemetry tick) at a time


def cut_short_run(work: Path, imu_fault: str, at_s: float, *, seed: int = 5) -> dict:
    """A run whose IMU goes silent (or its port closes) at `at_s` of simulated time: the session
    holds the simulator's packets in order, every one sent up to the fault but those still in
    the unit's output when the line died (the last clock step's), none invented."""
    from labkit.session.store import SessionStore

    cap, rc, out, err, raised = run_in_process(work, "--sim-fault", f"{imu_fault}={at_s}",
                                               seed=seed)
    s = SessionStore.open(session_in(work))
    got = s.imu.counter
    truth = cap.sims.imu_sim.truth.packets.arrays()
    sent, t_sent = truth["counter"], truth["t_s"]
    n_before = int(np.count_nonzero(t_sent <= at_s - IN_FLIGHT_S))
    return {"rc": rc, "status": s.status, "reason": s.reason,
            "traceback": raised or "Traceback" in err, "samples": len(got),
            "sent_before_fault": n_before, "sent": len(sent),
            "prefix_of_sent": bool(len(got) <= len(sent) and np.array_equal(got, sent[:len(got)])),
            "all_sent_before_fault_kept": len(got) >= n_before,
            "emitted_up_to_fault": int(np.count_nonzero(t_sent <= at_s))}
