"""Registry test fixtures: every registry test runs on SQLite and on PostgreSQL.

PostgreSQL comes from LABKIT_TEST_POSTGRES_URL (an account that may create databases), else from
a throwaway server the tests start from PostgreSQL's server programs (tests/pg_server.py); each
test gets a database of its own, dropped after. With neither the PostgreSQL cases skip, saying
why."""
from __future__ import annotations

import uuid

import pytest

import pg_server

BACKENDS = ["sqlite", "postgresql"]


def _pg_admin(url: str):
    import psycopg
    from sqlalchemy.engine import make_url

    u = make_url(url)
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
    base, admin = _pg_admin(pg_server.url_or_skip(request.config))
    name = f"labkit_test_{uuid.uuid4().hex[:10]}"
    with admin:
        admin.execute(f'CREATE DATABASE "{name}"')
        try:
            yield base.set(database=name).render_as_string(hide_password=False)
        finally:
            registry.close_all()
            admin.execute(f'DROP DATABASE "{name}" WITH (FORCE)')
