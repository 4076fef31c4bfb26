"""Procedures by name, from any folder: a path, then the lab's folder, then the shipped ones;
and the shipped ones really are in what pip installs."""
from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import sys

import pytest

from conftest import ROOT, run_labkit
from labkit.procedure.resolve import list_procedures, resolve_procedure, shipped_dir
from labkit.core.errors import ConfigError

SHIPPED = sorted(p.stem for p in (ROOT / "labkit" / "data" / "procedures").glob("*.yaml"))


def first_line(proc) -> str:
    assert proc.returncode == 0, proc.stdout + proc.stderr
    return proc.stdout.splitlines()[0]


@pytest.mark.parametrize("typed", ["static_133hz.yaml", "static_133hz"])
def test_a_shipped_name_resolves_from_any_folder(tmp_path, typed):
    line = first_line(run_labkit("check", typed, cwd=tmp_path, timeout=60))
    assert line.startswith(f"procedure static_133hz ({shipped_dir() / 'static_133hz.yaml'}, sha256 ")


def test_a_file_in_the_current_folder_wins_over_a_shipped_name(tmp_path):
    mine = tmp_path / "static_133hz.yaml"
    mine.write_text((shipped_dir() / "static_133hz.yaml").read_text()
                    .replace("duration_s: 600", "duration_s: 42"))
    r = run_labkit("check", "static_133hz.yaml", cwd=tmp_path, timeout=60)
    assert first_line(r).startswith("procedure static_133hz (static_133hz.yaml, ")
    assert "record 'static' for 42 s" in r.stdout


@pytest.fixture
def lab(tmp_path):
    """A station in its own folder whose procedures_dir is relative to the station file."""
    (tmp_path / "lab" / "procs").mkdir(parents=True)
    (tmp_path / "lab" / "station.yaml").write_text("base: builtin\nprocedures_dir: procs\n")
    (tmp_path / "lab" / "procs" / "static_133hz.yaml").write_text(
        (shipped_dir() / "static_133hz.yaml").read_text().replace("duration_s: 600", "duration_s: 77"))
    (tmp_path / "lab" / "procs" / "our_tumble.yaml").write_text(
        "name: our_tumble\ndescription: The lab's own. Second sentence.\nsteps:\n  - servo: on\n")
    (tmp_path / "elsewhere").mkdir()
    return tmp_path


def test_the_lab_folder_comes_before_the_shipped_ones(lab):
    station = lab / "lab" / "station.yaml"
    r = run_labkit("check", "static_133hz", "--station", station, cwd=lab / "elsewhere", timeout=60)
    assert first_line(r).startswith(f"procedure static_133hz ({lab / 'lab' / 'procs' / 'static_133hz.yaml'}")
    assert "record 'static' for 77 s" in r.stdout


def test_procedures_lists_the_lab_s_first_then_the_shipped(lab):
    r = run_labkit("procedures", "--station", lab / "lab" / "station.yaml", cwd=lab / "elsewhere",
                   timeout=60)
    assert r.returncode == 0, r.stderr
    lines = r.stdout.splitlines()
    names = [ln.split()[0] for ln in lines[0::2]]
    assert names == ["our_tumble", "static_133hz"] + [n for n in SHIPPED if n != "static_133hz"]
    assert lines[0].split(None, 1)[1] == "The lab's own."          # the first sentence
    assert lines[1].strip() == f"{lab / 'lab' / 'procs' / 'our_tumble.yaml'} (lab folder)"
    assert lines[3].strip().endswith("static_133hz.yaml (lab folder)")   # hides the shipped one


def test_procedures_without_a_station_lists_the_shipped_ones(tmp_path):
    r = run_labkit("procedures", cwd=tmp_path, timeout=60)
    assert r.returncode == 0, r.stderr
    assert [ln.split()[0] for ln in r.stdout.splitlines()[0::2]] == SHIPPED


@pytest.mark.parametrize("typed, hint", [
    ("static_133", "did you mean static_133hz"),
    ("stati_20hz.yaml", "did you mean static_20hz"),
    ("zzzz", "known procedures: " + ", ".join(SHIPPED)),
    ("nowhere/static_20hz.yaml", "did you mean static_20hz"),
])
def test_a_name_that_matches_nothing_lists_the_close_matches(tmp_path, typed, hint):
    r = run_labkit("run", typed, "--out", tmp_path / "s", cwd=tmp_path, timeout=60)
    assert r.returncode == 2 and "Traceback" not in r.stderr
    err = r.stderr.strip()
    assert len(err.splitlines()) == 1 and err.startswith(f"labkit run: error: {typed}: "), err
    assert hint in err and "`labkit procedures` lists them" in err
    assert not (tmp_path / "s").exists()                 # refused before anything was made


def test_an_unreadable_lab_procedure_is_listed_as_such(tmp_path):
    (tmp_path / "bad.yaml").write_text("name: bad\nsteps: [\n")
    entry = next(e for e in list_procedures(str(tmp_path)) if e.name == "bad")
    assert entry.summary.startswith("(cannot be read: YAML syntax error")


def test_resolution_records_the_file_s_sha256(tmp_path):
    f = tmp_path / "p.yaml"
    f.write_text("name: p\nsteps:\n  - servo: on\n")
    got = resolve_procedure("p", str(tmp_path))
    assert (got.path, got.source) == (tmp_path / "p.yaml", "lab folder")
    assert got.sha256 == hashlib.sha256(f.read_bytes()).hexdigest()
    with pytest.raises(ConfigError):
        resolve_procedure("q", str(tmp_path))


def test_pip_installs_the_shipped_procedures(tmp_path):
    """Build and install labkit as pip does (no network: the build uses the installed
    setuptools), then find a procedure by name with only the installed copy importable."""
    src = tmp_path / "src"
    src.mkdir()
    for name in ("pyproject.toml", "README.md"):
        shutil.copy(ROOT / name, src / name)
    shutil.copytree(ROOT / "labkit", src / "labkit",
                    ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
    target = tmp_path / "installed"
    pip = subprocess.run([sys.executable, "-m", "pip", "install", "--quiet", "--no-deps",
                          "--no-build-isolation", "--no-index", "--target", target, src],
                         capture_output=True, text=True, timeout=240)
    assert pip.returncode == 0, pip.stdout + pip.stderr
    installed = sorted(p.stem for p in (target / "labkit" / "data" / "procedures").glob("*.yaml"))
    assert installed == SHIPPED
    static = sorted(p.name for p in (target / "labkit" / "watch" / "static").iterdir())
    assert static == ["index.html", "watch.css", "watch.js"]      # the live page's own files
    env = {**os.environ, "PYTHONPATH": str(target)}
    cwd = tmp_path / "anywhere"
    cwd.mkdir()
    r = subprocess.run([sys.executable, "-m", "labkit", "check", "static_20hz.yaml"], cwd=cwd,
                       env=env, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert r.stdout.startswith(f"procedure static_20hz ({target / 'labkit' / 'data' / 'procedures'}")


def test_a_missing_lab_folder_is_said(tmp_path):
    station = tmp_path / "lab.yaml"
    station.write_text("base: builtin\nprocedures_dir: nowhere\n")
    r = run_labkit("procedures", "--station", station, cwd=tmp_path, timeout=60)
    assert r.returncode == 0
    assert r.stderr.strip() == (f"labkit procedures: warning: the station's procedures_dir "
                                f"{tmp_path / 'nowhere'} is not a folder")
    assert [ln.split()[0] for ln in r.stdout.splitlines()[0::2]] == SHIPPED
