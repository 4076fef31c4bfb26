"""Alembic environment of the labkit registry. labkit runs it with an open connection
(config.attributes["connection"]); the `alembic` command line gives a URL instead:

    alembic -x url=sqlite:///registry.sqlite -c /dev/null upgrade head   (script_location set)
"""
from __future__ import annotations

from alembic import context
from sqlalchemy import create_engine

from labkit.registry.models import Base

VERSION_TABLE = "labkit_schema_version"


def _run(connection) -> None:
    context.configure(connection=connection, target_metadata=Base.metadata,
                      version_table=VERSION_TABLE, render_as_batch=True,   # SQLite ALTERs
                      compare_type=True)
    with context.begin_transaction():
        context.run_migrations()


config = context.config
conn = config.attributes.get("connection")
if conn is not None:
    _run(conn)
else:
    url = context.get_x_argument(as_dictionary=True).get("url") or config.get_main_option("sqlalchemy.url")
    with create_engine(url).connect() as c:
        _run(c)
