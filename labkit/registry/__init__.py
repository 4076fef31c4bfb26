"""The calibration registry: every result of every unit, where it came from, what replaced it,
and the reports built from it. SQLAlchemy over SQLite (default) or PostgreSQL; the schema is
kept by Alembic migrations shipped in this package and applied on first use.

    from labkit import registry
    url = registry.resolve_url(None, station=None)          # $LABKIT_HOME/registry.sqlite
    rec = registry.record_calibration(url, registry.read_session_facts(path), result_json)
    current = registry.calibrations(url, serial=10597059)
"""
from labkit.registry.db import (RegistryError, close_all, default_url, engine, migrate, resolve_url,
                               shown, upgrade)
from labkit.registry.facts import SessionFacts, read_session_facts
from labkit.registry.queries import Entry, calibration, calibrations, session_paths
from labkit.registry.store import (Recorded, record_calibration, record_report, record_report_folder,
                                  supersede)

__all__ = ["RegistryError", "close_all", "default_url", "engine", "migrate", "resolve_url", "shown",
           "upgrade", "record_report_folder",
           "SessionFacts", "read_session_facts", "Entry", "calibration", "calibrations",
           "session_paths", "Recorded", "record_calibration", "record_report", "supersede"]
