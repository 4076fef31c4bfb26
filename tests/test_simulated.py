"""Simulated is decided by what answered: the identity texts a session keeps mark it, whichever
way the run reached its instruments, also in sessions recorded before the flag followed them."""
from datetime import datetime, timezone

import pytest

from labkit.core.simulated import SIMULATOR_MARK, declarations, origin_words, session_origin
from labkit.session.store import SessionStore
from labkit.session.summary import summarize
from labkit.session.writer import SessionWriter

REAL_IDN = "ACUTRONIC,ACL3000,53M2B-0042,3.1"          # how a controller's *IDN? reads
REAL_IMU = "IMU400CD-200 v2.1"


@pytest.mark.parametrize("identity, found", [
    ({"imu_firmware": f"IMU400CD-200 ({SIMULATOR_MARK}) 1.0"}, {"IMU"}),
    ({"imu_firmware": "IMU400CD-200 labkit-sim 1.0"}, {"IMU"}),      # the earlier simulator
    ({"table_idn": f"ACUTRONIC,ACL3000 ({SIMULATOR_MARK}),SIM-53M2B,1.0"}, {"table"}),
    ({"gps_identity": {"model": "UZ12", "details": {"rid": ["UZ", "12", "ZX02", "----", "BC03",
                                                             SIMULATOR_MARK]}}}, {"GPS receiver"}),
    ({"imu_firmware": REAL_IMU, "table_idn": REAL_IDN, "gps_identity": {"model": "UZ12"}}, set()),
    ({"imu_firmware": None, "table_idn": ""}, set()),
])
def test_an_identity_text_declares_a_simulator(identity, found):
    assert set(declarations(**identity)) == found


def _session(tmp_path, firmware, idn, simulated):
    meta = {"stream_mode": "continuous", "nominal_rate_hz": 133.0, "simulated": simulated}
    w = SessionWriter.create(tmp_path, start_utc=datetime(2026, 12, 14, tzinfo=timezone.utc),
                             procedure_name="p", imu_serial=10597059, mounting_id="M1",
                             metadata=meta, procedure_text="name: p\n", station_yaml="{}\n")
    w.set_identity(10597059, firmware, idn)
    w.close("completed")
    return w.path


def test_a_session_whose_instruments_declared_simulators_reads_as_simulated(tmp_path):
    # recorded before the flag followed the identities: the run thought it had real instruments
    path = _session(tmp_path, "IMU400CD-200 labkit-sim 1.0",
                    f"ACUTRONIC,ACL3000 ({SIMULATOR_MARK}),SIM-53M2B-1-2,1.0", simulated=False)
    meta = SessionStore.open(path).meta
    assert meta["simulated"] is True and set(meta["simulated_by"]) == {"IMU", "table"}
    assert "simulated (IMU, table identified as labkit simulator)" in summarize(path)


def test_real_identities_stay_real_and_a_run_s_own_simulators_say_so(tmp_path):
    path = _session(tmp_path / "real", REAL_IMU, REAL_IDN, simulated=False)
    assert SessionStore.open(path).meta["simulated"] is False
    assert "real instruments" in summarize(path)
    assert origin_words({"simulated": True}) == "simulated (the run's own simulators)"
    assert session_origin({"simulated": True})["simulated_by"] == {"run": "the run's own simulators"}
