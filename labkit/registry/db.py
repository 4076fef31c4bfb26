"""Where the registry is, opening it, and keeping its schema current (Alembic, on first use).

The URL, first found wins: the command's `--registry URL`; the station file's `registry:` key;
`$LABKIT_HOME/registry.sqlite` (LABKIT_HOME defaults to ~/.labkit). PostgreSQL URLs
(`postgresql://` or `postgresql+psycopg://`) use psycopg 3, from `pip install 'labkit[postgres]'`.
"""
from __future__ import annotations

import os
import pathlib
import threading
from importlib import resources

from sqlalchemy import Engine, create_engine, event, text
from sqlalchemy.engine import make_url
from sqlalchemy.exc import ArgumentError, DatabaseError, SQLAlchemyError

from labkit.core import extras
from labkit.core.errors import LabkitError

VERSION_TABLE = "labkit_schema_version"
MIGRATIONS = "migrations"
_PG_LOCK_KEY = 0x6C61626B6974          # "labkit": one schema upgrade at a time per database


class RegistryError(LabkitError):
    """The registry cannot be reached, is of an unknown schema, or refused a change."""


def default_url() -> str:
    home = pathlib.Path(os.environ.get("LABKIT_HOME") or pathlib.Path.home() / ".labkit")
    return f"sqlite:///{home.expanduser() / 'registry.sqlite'}"


def resolve_url(url: str | None = None, station: str | None = None) -> str:
    """The registry URL a command uses (see the module doc)."""
    if url:
        return url
    if station:
        from labkit.core.station import load_station

        found = load_station(station).registry
        if found:
            return found
    return default_url()


def shown(url: str) -> str:
    """The URL for messages: any password replaced by ***."""
    try:
        return make_url(url).render_as_string(hide_password=True)
    except ArgumentError:
        return url


def _normalised(url: str):
    try:
        u = make_url(url)
    except ArgumentError:
        raise RegistryError(f"{url!r} is not a registry URL (e.g. sqlite:///path/registry.sqlite, "
                            "postgresql://user@host/dbname)") from None
    if u.drivername in ("postgresql", "postgres"):
        u = u.set(drivername="postgresql+psycopg")
    if u.get_backend_name() not in ("sqlite", "postgresql"):
        raise RegistryError(f"{shown(url)}: the registry runs on SQLite or PostgreSQL, "
                            f"not {u.get_backend_name()}")
    return u


def _sqlite_file_ready(u, url: str, is_default: bool) -> None:
    if not u.database or u.database == ":memory:":
        raise RegistryError(f"{url}: an in-memory registry would be lost at exit; give a file")
    folder = pathlib.Path(u.database).expanduser().parent
    if is_default:
        folder.mkdir(parents=True, exist_ok=True)
    elif not folder.is_dir():
        raise RegistryError(f"{url}: folder {folder} does not exist")


_ENGINES: dict[str, Engine] = {}
_LOCK = threading.Lock()


def engine(url: str) -> Engine:
    """An engine on the registry, its schema upgraded to this labkit's (one per URL)."""
    return _cached(url)[0]


def migrate(url: str) -> tuple[str | None, str]:
    """Open the registry and bring its schema to head: (revision before, revision now)."""
    with _LOCK:
        if url not in _ENGINES:
            _ENGINES[url] = _open(url)
            return _ENGINES[url][1]
    return upgrade(_ENGINES[url][0])


def _cached(url: str):
    with _LOCK:
        if url not in _ENGINES:
            _ENGINES[url] = _open(url)
        return _ENGINES[url]


def close_all() -> None:
    """Close every registry connection this process holds."""
    with _LOCK:
        for eng, _ in _ENGINES.values():
            eng.dispose()
        _ENGINES.clear()


def _open(url: str) -> tuple[Engine, tuple[str | None, str]]:
    u = _normalised(url)
    if u.get_backend_name() == "sqlite":
        _sqlite_file_ready(u, url, url == default_url())
        eng = create_engine(u, connect_args={"timeout": 30})

        @event.listens_for(eng, "connect")
        def _foreign_keys(dbapi_conn, _record):
            dbapi_conn.execute("PRAGMA foreign_keys = ON")
    else:
        extras.require("postgres", f"{shown(url)}: a PostgreSQL registry", RegistryError)
        eng = create_engine(u, pool_pre_ping=True, connect_args={"connect_timeout": 10})
    try:
        revisions = upgrade(eng)
    except DatabaseError as e:     # OperationalError among them; a file that is no database
        eng.dispose()
        raise RegistryError(f"{shown(url)}: cannot open the registry: {_first_line(e)}") from e
    except BaseException:
        eng.dispose()
        raise
    return eng, revisions


def _first_line(e: SQLAlchemyError) -> str:
    return str(getattr(e, "orig", None) or e).strip().splitlines()[0]


def _alembic_config(connection=None):
    from alembic.config import Config

    cfg = Config()
    cfg.set_main_option("script_location",
                        str(resources.files("labkit.registry").joinpath(MIGRATIONS)))
    cfg.attributes["connection"] = connection
    return cfg


def head_revision() -> str:
    from alembic.script import ScriptDirectory

    return ScriptDirectory.from_config(_alembic_config()).get_current_head()


def current_revision(connection) -> str | None:
    from alembic.runtime.migration import MigrationContext

    return MigrationContext.configure(
        connection, opts={"version_table": VERSION_TABLE}).get_current_revision()


def upgrade(eng: Engine) -> tuple[str | None, str]:
    """Bring the schema to head; returns (revision before, revision now)."""
    from alembic import command
    from alembic.script import ScriptDirectory

    script = ScriptDirectory.from_config(_alembic_config())
    head = script.get_current_head()
    with eng.connect() as conn:
        before = current_revision(conn)
    if before == head:
        return before, head
    with eng.begin() as conn:
        if conn.dialect.name == "postgresql":
            conn.execute(text("SELECT pg_advisory_xact_lock(:k)"), {"k": _PG_LOCK_KEY})
        before = current_revision(conn)
        if before is not None and before not in {r.revision for r in script.walk_revisions()}:
            raise RegistryError(f"{shown(str(eng.url))}: schema revision {before} is newer than "
                                f"this labkit knows (head {head}): upgrade labkit")
        if before != head:
            command.upgrade(_alembic_config(conn), "head")
    return before, head
