"""The lean install: `pip install labkit` is what run, calibrate and report need; PostgreSQL,
dask and the live page are extras, and a command that needs one names it.

The commands run here in an interpreter that cannot import the extras' packages nor the tests'
oracles (allantools), as on a technician's fresh `pip install labkit`: the packages are
refused at import, whatever this environment has installed."""
from __future__ import annotations

import json
import re
import shutil
import subprocess
import sys

import pytest

from conftest import ROOT
from pg_server import free_port

try:
    import tomllib
except ImportError:                               # Python 3.10
    import tomli as tomllib

pytestmark = pytest.mark.e2e

# The extras' packages and the test oracles: none of them in the core install.
NOT_IN_CORE = {
    "postgres": ["psycopg"],
    "fleet": ["dask", "distributed", "cloudpickle"],
    "watch": ["starlette", "uvicorn", "plotly"],
    "test": ["allantools", "filterpy", "pytest"],
}
ABSENT = sorted({m for mods in NOT_IN_CORE.values() for m in mods} | {"psycopg_binary", "numpydoc",
                                                                      "sphinx"})
WITHOUT_EXTRAS = f"""
import importlib.machinery, runpy, sys
ABSENT = {ABSENT!r}
class Absent(importlib.machinery.PathFinder):
    @classmethod
    def find_spec(cls, name, path=None, target=None):
        if name.partition(".")[0] in ABSENT:
            return None
        return importlib.machinery.PathFinder.find_spec(name, path, target)
sys.meta_path[:] = [Absent if f is importlib.machinery.PathFinder else f for f in sys.meta_path]
sys.argv[0] = "labkit"
runpy.run_module("labkit", run_name="__main__", alter_sys=True)
"""


def project() -> dict:
    with open(ROOT / "pyproject.toml", "rb") as f:
        return tomllib.load(f)["project"]


def names(requirements) -> set[str]:
    return {re.match(r"[A-Za-z0-9_.-]+", r).group(0).lower().replace("_", "-")
            for r in requirements}


def test_the_core_install_holds_no_extra_and_no_test_oracle():
    p = project()
    core, extras = names(p["dependencies"]), p["optional-dependencies"]
    for extra, modules in NOT_IN_CORE.items():
        assert not core & set(modules), (extra, core & set(modules))
        if extra != "test":
            assert set(modules) <= names(extras[extra]), extra
    assert names(extras["postgres"]) == {"psycopg"}
    assert set(extras["all"]) == {"labkit[postgres,fleet,watch]"}
    assert "labkit[all]" in extras["test"] and {"allantools", "filterpy"} <= names(extras["test"])


def without_extras(*args, cwd):
    return subprocess.run([sys.executable, "-c", WITHOUT_EXTRAS, *map(str, args)], cwd=cwd,
                          capture_output=True, text=True, timeout=240)


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    folder = tmp_path_factory.mktemp("lean")
    return shutil.copy(ROOT / "fixtures" / "sessions" / "m3_static_20hz.h5", folder)


def test_calibrate_and_report_need_no_extra(session, tmp_path):
    cal = without_extras("calibrate", session, "--json", "--recompute", cwd=tmp_path)
    assert cal.returncode == 0 and "Traceback" not in cal.stderr, cal.stderr
    rep = without_extras("report", session, "-o", tmp_path / "r", cwd=tmp_path)
    assert rep.returncode == 0 and "Traceback" not in rep.stderr, rep.stderr
    doc = json.loads((tmp_path / "r" / "summary.json").read_text())
    (s,) = doc["sessions"]
    assert s["calibration"] is not None and (tmp_path / "r" / "plots" / s["plots"]["allan"]["png"]).exists()
    for c in s["allan"]["gyro"] + s["allan"]["accel"]:           # intervals without allantools
        assert len(c["tau_s"]) > 10
        assert all(lo < d < hi for lo, d, hi in zip(c["ci_low"], c["adev"], c["ci_high"]))


@pytest.mark.parametrize("extra, args", [
    ("fleet", ["calibrate", "{session}", "--scheduler", "tcp://127.0.0.1:{port}"]),
    ("postgres", ["registry", "list", "--registry", "postgresql://labkit@127.0.0.1:{port}/x"]),
    ("watch", ["watch", "{session}"]),
])
def test_a_command_that_needs_an_extra_names_it(session, tmp_path, extra, args):
    port = free_port()
    r = without_extras(*[a.format(session=session, port=port) for a in args], cwd=tmp_path)
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
    assert len(lines) == 1 and f"pip install 'labkit[{extra}]'" in lines[0], r.stderr
