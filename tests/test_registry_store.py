"""The registry on SQLite and PostgreSQL: schema from the migrations, results and their
estimates, never overwritten, superseded with a reason, reports and their inputs."""
import json

import pytest
from sqlalchemy import text
from sqlalchemy.exc import IntegrityError

from labkit import registry
from labkit.flows.calibrate import calibrate_session
from labkit.registry.db import VERSION_TABLE, head_revision
from registry_support import registry_url  # noqa: F401 - fixture
from test_report_support import NOMINAL_ACCEL, NOMINAL_GYRO, SERIAL, write_session


@pytest.fixture(scope="module")
def calibrated(tmp_path_factory):
    """Three sessions of one unit (days 0, 40, 80) and one of another, with their results."""
    out = tmp_path_factory.mktemp("sessions")
    specs = [dict(mounting="M1", seed=1, day=0), dict(mounting="M2", seed=2, day=40),
             dict(mounting="M3", seed=3, day=80), dict(mounting="M1", seed=4, day=10, serial=77)]
    rows = []
    for spec in specs:
        path = write_session(out, rate_hz=20.0, duration_s=20.0, accel_bias=NOMINAL_ACCEL,
                             gyro_drift=NOMINAL_GYRO, **spec)
        res = calibrate_session(path, store=False)
        rows.append((path, res.to_json_dict(session_path=path)))
    return rows


def _record(url, path, result):
    return registry.record_calibration(url, registry.read_session_facts(path), result)


def test_first_use_builds_the_schema_the_models_describe(registry_url):
    from alembic.autogenerate import compare_metadata
    from alembic.runtime.migration import MigrationContext

    from labkit.registry.models import Base

    assert registry.migrate(registry_url) == (None, head_revision())
    with registry.engine(registry_url).connect() as conn:
        assert conn.execute(text(f"SELECT version_num FROM {VERSION_TABLE}")).scalar() == head_revision()
        diff = compare_metadata(MigrationContext.configure(conn, opts={"compare_type": True}),
                                Base.metadata)
    assert [d for d in diff if not (d[0] == "remove_table" and d[1].name == VERSION_TABLE)] == []
    registry.close_all()
    assert registry.migrate(registry_url) == (head_revision(), head_revision())   # idempotent


def test_a_registry_of_the_first_schema_is_upgraded_with_its_rows_kept(registry_url, calibrated):
    """Revision 0002 adds calibration.simulated_by: a row registered before keeps its values and
    reads back with simulated_by None (not recorded then); rows registered after carry it."""
    from alembic import command
    from sqlalchemy import create_engine

    from labkit.registry.db import _alembic_config, _normalised

    eng = create_engine(_normalised(registry_url))
    with eng.begin() as conn:
        command.upgrade(_alembic_config(conn), "0001")
        conn.execute(text(
            "INSERT INTO calibration (recorded_utc, unit_serial, mounting_id, procedure_sha256, "
            "session_path, session_sha256, session_run_id, session_status, software_version, "
            "test_type, simulated, filter_config_json, result_json, result_sha256) VALUES "
            "(:t, 7, 'M1', 'p', '/old.h5', 's', 'old', 'completed', '0.0', 'static', true, "
            "'{}', '{}', 'r')"), {"t": "2026-01-02 03:04:05+00:00"})
    eng.dispose()
    assert registry.migrate(registry_url) == ("0001", head_revision())
    (old,) = registry.calibrations(registry_url, 7)
    assert old.simulated is True and old.simulated_by is None and old.session_run_id == "old"
    path, result = calibrated[0]
    rec = _record(registry_url, path, result)
    new = registry.calibration(registry_url, rec.id)
    assert new.simulated is True and new.simulated_by == {"run": "the run's own simulators"}


def test_a_schema_newer_than_this_labkit_is_refused(registry_url):
    registry.engine(registry_url)
    with registry.engine(registry_url).begin() as conn:
        conn.execute(text(f"UPDATE {VERSION_TABLE} SET version_num = '9999'"))
    registry.close_all()
    with pytest.raises(registry.RegistryError, match="schema revision 9999 is newer"):
        registry.engine(registry_url)


def test_a_result_is_stored_with_its_provenance_and_every_estimate(registry_url, calibrated):
    path, result = calibrated[0]
    facts = registry.read_session_facts(path)
    extra = dict(result, scale_factor={"value": [120.0, -80.0, 15.0], "sigma": [9.0, 9.0, 9.5],
                                       "unit": "ppm"},
                 temperature_coefficient={"value": 0.002, "sigma": 0.0004, "unit": "deg/s/K"})
    rec = registry.record_calibration(registry_url, facts, extra)
    assert rec.new and rec.superseded == ()
    e = registry.calibration(registry_url, rec.id)
    assert (e.unit_serial, e.mounting_id, e.test_type, e.nominal_rate_hz) == (SERIAL, "M1", "static", 20.0)
    assert e.unit_model == "test" and e.operator == facts.operator
    assert e.procedure_name == "static_20hz_test" and len(e.procedure_sha256) == 64
    assert e.session_path == facts.path and e.session_sha256 == facts.sha256
    assert e.session_start_utc.isoformat() == "2026-03-02T09:00:00+00:00"
    assert e.filter_config == result["config"]
    assert e.result()["accel_bias"] == result["accel_bias"]
    for q, unit in (("accel_bias", "m/s^2"), ("gyro_drift", "deg/s")):
        for i, ax in enumerate("xyz"):
            x = e.estimates[f"{q}_{ax}"]
            assert (x["value"], x["sigma"], x["unit"]) == (result[q]["value"][i], result[q]["sigma"][i], unit)
    assert e.estimates["scale_factor_y"] == {"quantity": "scale_factor", "axis": "y", "value": -80.0,
                                             "sigma": 9.0, "unit": "ppm"}
    assert e.estimates["temperature_coefficient"]["value"] == 0.002
    assert len(e.estimates) == 6 + 3 + 1


def test_the_same_result_twice_is_one_row_and_a_new_one_supersedes_it(registry_url, calibrated):
    path, result = calibrated[0]
    first = _record(registry_url, path, result)
    again = _record(registry_url, path, dict(result, session="moved/elsewhere.h5"))
    assert again == registry.Recorded(first.id, False)
    changed = json.loads(json.dumps(result))
    changed["accel_bias"]["value"][0] += 1e-4
    newer = _record(registry_url, path, changed)
    assert newer.new and newer.superseded == (first.id,)
    assert [e.id for e in registry.calibrations(registry_url, SERIAL)] == [newer.id]
    old, new = (registry.calibration(registry_url, i) for i in (first.id, newer.id))
    assert not old.current and old.superseded_by["id"] == newer.id
    assert "recalibrated" in old.superseded_by["reason"]
    assert new.supersedes[0]["id"] == first.id
    assert old.estimates["accel_bias_x"]["value"] == result["accel_bias"]["value"][0]   # kept
    both = registry.calibrations(registry_url, SERIAL, history=True)
    assert [e.id for e in both] == [first.id, newer.id]


def test_supersede_needs_a_reason_and_a_current_result_of_the_same_unit(registry_url, calibrated):
    ids = [_record(registry_url, p, r).id for p, r in calibrated]
    a, b, c, other = ids
    for args, what in (((a, b, " "), "reason is required"), ((a, a, "x"), "cannot supersede itself"),
                       ((a, 999, "x"), "no calibration 999"), ((a, other, "x"), "of unit 77")):
        with pytest.raises(registry.RegistryError, match=what):
            registry.supersede(registry_url, *args)
    registry.supersede(registry_url, a, b, "mounting M1 was loose", operator="ana")
    for args, what in (((a, c, "x"), f"{a} is already superseded by {b}"),
                       ((c, a, "x"), f"{a} is already superseded")):
        with pytest.raises(registry.RegistryError, match=what):
            registry.supersede(registry_url, *args)
    assert [e.id for e in registry.calibrations(registry_url, SERIAL)] == [b, c]
    by = registry.calibration(registry_url, a).superseded_by
    assert (by["id"], by["reason"], by["operator"]) == (b, "mounting M1 was loose", "ana")


def test_the_database_itself_refuses_a_second_supersession(registry_url, calibrated):
    from sqlalchemy.orm import Session

    from labkit.registry.models import Supersession
    from labkit.registry.store import now_utc

    a, b, c = (_record(registry_url, p, r).id for p, r in calibrated[:3])
    registry.supersede(registry_url, a, b, "first")
    with pytest.raises(IntegrityError), Session(registry.engine(registry_url)) as s, s.begin():
        s.add(Supersession(superseded_id=a, superseding_id=c, reason="second", recorded_utc=now_utc()))


def test_queries_by_unit_and_time_and_the_reports_built(registry_url, calibrated):
    ids = [_record(registry_url, p, r).id for p, r in calibrated]
    assert [e.id for e in registry.calibrations(registry_url)] == [ids[0], ids[3], ids[1], ids[2]]
    assert [e.id for e in registry.calibrations(registry_url, 77)] == [ids[3]]
    assert [e.id for e in registry.calibrations(registry_url, SERIAL, since="2026-04-01")] == ids[1:3]
    until = "2026-04-11T09:00:00Z"
    assert [e.id for e in registry.calibrations(registry_url, SERIAL, until=until)] == ids[:2]
    paths = registry.session_paths(registry_url, SERIAL, since="2026-04-01")
    assert paths == [registry.calibration(registry_url, i).session_path for i in ids[1:3]]
    with pytest.raises(registry.RegistryError, match="no current calibration of unit 5"):
        registry.session_paths(registry_url, 5)
    rid = registry.record_report(registry_url, "/r/out", "/r/out/index.html", [
        {"session_path": "/s/a.h5", "session_sha256": "0" * 64, "calibration_id": ids[0]},
        {"session_path": "/s/b.h5", "session_sha256": None, "calibration_id": None}])
    assert registry.calibration(registry_url, ids[0]).reports[0]["id"] == rid
    assert registry.calibration(registry_url, ids[1]).reports == []
