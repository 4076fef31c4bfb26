"""Whether a session's data came from labkit's simulators: decided by what answered, not by how
the run was started (a run's own simulators, or `labkit sim`'s addresses given as real ones).

A labkit simulator says what it is over its own link, in the text the real instrument's
protocol keeps for its identity, so a driver reads it with the command it sends a real unit:
the ACL3000's `*IDN?` reply, the IMU400CD's `v` (firmware version) reply and the Z-12's
`$PASHR,RID` reply each carry SIMULATOR_MARK. Earlier IMU simulators answered `v` with
"... labkit-sim ...": that signature is known too, so sessions they recorded are found. The
IMU's serial number decides nothing: the simulator's default (0x00A1B2C3) is an ordinary 32-bit
number a real unit may have. An NMEA receiver that only talks has no identity reply: the IMU
beside it (a field run needs both simulated or both real) tells.
"""
from __future__ import annotations

import json
from typing import Mapping

SIMULATOR_MARK = "labkit simulator"
SIGNATURES = (SIMULATOR_MARK, "labkit-sim")        # the second: IMU simulators before the mark
INSTRUMENTS = ("IMU", "table", "GPS receiver")


def _marked(text) -> bool:
    return bool(text) and any(sig in str(text) for sig in SIGNATURES)


def declarations(imu_firmware: str | None = None, table_idn: str | None = None,
                 gps_identity: Mapping | None = None) -> dict[str, str]:
    """{instrument: the identity text that declared a simulator} of what answered."""
    gps = json.dumps(dict(gps_identity), sort_keys=True, default=str) if gps_identity else None
    return {name: str(text) for name, text in zip(INSTRUMENTS, (imu_firmware, table_idn, gps))
            if _marked(text)}


def session_origin(meta: Mapping) -> dict:
    """A session's {"simulated", "simulated_by"}: simulated when the run started its simulators
    (the recorded flag) or an instrument's identity declared one; `simulated_by` says which
    (instrument -> identity text, or "run" -> "the run's own simulators")."""
    inner = meta.get("metadata")
    by = dict((inner.get("simulated_by") if isinstance(inner, Mapping) else None) or {})
    by.update(declarations(meta.get("imu_firmware"), meta.get("table_idn"),
                           meta.get("gps_identity")))
    if meta.get("simulated") and not by:
        by["run"] = "the run's own simulators"
    return {"simulated": bool(meta.get("simulated")) or bool(by), "simulated_by": by}


def origin_words(meta: Mapping) -> str:
    """'simulated (...)' or 'real instruments', for a one-line summary."""
    o = session_origin(meta)
    if not o["simulated"]:
        return "real instruments"
    who = [k for k in o["simulated_by"] if k != "run"]
    if not who:
        return "simulated (the run's own simulators)"
    return f"simulated ({', '.join(who)} identified as {SIMULATOR_MARK})"
