"""The optional parts of labkit and the pip extra that installs each.

`pip install labkit` is what a run, calibrate and report need; a PostgreSQL registry and
dask fleets are extras (pyproject.toml), so a command that needs one says which to install
instead of failing on an import deep inside."""
from __future__ import annotations

import importlib

from labkit.core.errors import LabkitError

# extra -> the modules labkit imports from it
EXTRAS = {
    "postgres": ("psycopg",),
    "fleet": ("distributed", "cloudpickle"),
    "watch": ("starlette", "uvicorn", "plotly"),
}


def install_hint(extra: str) -> str:
    return f"pip install 'labkit[{extra}]'"


def require(extra: str, what: str, error: type[LabkitError] = LabkitError) -> None:
    """Raise `error` naming the extra to install when one of its modules does not import."""
    for name in EXTRAS[extra]:
        try:
            importlib.import_module(name)
        except ImportError as e:
            raise error(f"{what} needs {name}, which is not installed ({e.msg}): "
                        f"{install_hint(extra)}") from None
