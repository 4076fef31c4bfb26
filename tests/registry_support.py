"""Registry test fixtures: every registry test runs on SQLite and on PostgreSQL.

PostgreSQL comes from LABKIT_TEST_POSTGRES_URL (an account that may create databases; .ci/run
starts a throwaway server and sets it); each test gets a database of its own, dropped after.
Without the variable the PostgreSQL cases skip, saying why."""
from __future__ import annotations

import os
import uuid

import pytest

PG_ENV = "LABKIT_TEST_POSTGRES_URL"
BACKENDS = ["sqlite", "postgresql"]


def _pg_admin():
    import psycopg
    from sqlalchemy.engine import make_url

    u = make_url(os.environ[PG_ENV])
    return u, psycopg.connect(host=u.host, port=u.port, user=u.username, password=u.password,
                              dbname=u.database or "postgres", autocommit=True)


@pytest.fixture(params=BACKENDS)
def registry_url(request, tmp_path):
    """A fresh, empty registry URL on each backend."""
    from labkit import registry

    if request.param == "sqlite":
        yield f"sqlite:///{tmp_path / 'registry.sqlite'}"
        registry.close_all()
        return
    if not os.environ.get(PG_ENV):
        pytest.skip(f"{PG_ENV} is not set: no PostgreSQL server to test against "
                    "(.ci/run starts one; see docs/registry.md)")
    base, admin = _pg_admin()
    name = f"labkit_test_{uuid.uuid4().hex[:10]}"
    with admin:
        admin.execute(f'CREATE DATABASE "{name}"')
        try:
            yield base.set(database=name).render_as_string(hide_password=False)
        finally:
            registry.close_all()
            admin.execute(f'DROP DATABASE "{name}" WITH (FORCE)')
