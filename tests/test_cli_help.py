"""Help for everything, one-line mistakes, and a README that says what the code does."""
from __future__ import annotations

import argparse
import re

import pytest

from conftest import PROCEDURES, ROOT, run_labkit
from labkit.cli import build_parser


def parsers(parser=None, name="labkit"):
    """(command words, parser) for labkit and every subcommand, depth first."""
    parser = parser or build_parser()
    yield name, parser
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for word, sub in action.choices.items():
                yield from parsers(sub, f"{name} {word}")


def subcommand_helps(parser):
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            return {a.dest: a.help for a in action._choices_actions}, set(action.choices)
    return {}, set()


COMMANDS = [name for name, _ in parsers()]


def test_the_walk_finds_every_command():
    assert {"labkit run", "labkit check", "labkit procedures", "labkit calibrate", "labkit report",
            "labkit station check", "labkit info", "labkit sim"} <= set(COMMANDS)


@pytest.mark.parametrize("name", COMMANDS)
def test_every_option_and_subcommand_has_help(name):
    parser = dict(parsers())[name]
    missing = [a.option_strings or a.dest for a in parser._actions
               if not isinstance(a, argparse._SubParsersAction)
               and (not a.help or a.help == argparse.SUPPRESS)]
    assert not missing, f"{name}: no help for {missing}"
    helps, words = subcommand_helps(parser)
    assert all(helps.get(w) for w in words), f"{name}: a subcommand without help: {helps}"
    text = parser.format_help()
    assert "usage: " + name in text.replace("\n", " ")


def test_help_is_printed_by_the_command():
    r = run_labkit("run", "--help", timeout=60)
    assert r.returncode == 0 and "--speed" in r.stdout and "virtual time" in r.stdout


@pytest.mark.parametrize("args, says", [
    (["run", "static_20hz", "--bogus"], "labkit run: error: unrecognized arguments: --bogus"),
    (["registry", "list", "--bogus"], "labkit registry list: error: unrecognized arguments"),
    (["run", "static_20hz", "--speed", "fast"], "labkit run: error: argument --speed: expected a "
                                                "positive multiple of real time (1 = real time), got 'fast'"),
    (["run", "static_20hz", "--speed", "0"], "argument --speed: expected a positive multiple"),
    (["run", "static_20hz", "--speed", "nan"], "argument --speed: expected a positive multiple"),
    (["sim", "--speed", "-3"], "labkit sim: error: argument --speed: expected a positive multiple"),
    (["check"], "labkit check: error: the following arguments are required: procedure"),
    (["import", "x.bin", "--rate-hz", "133", "--table-position", "0,0"],
     "three comma-separated numbers"),
])
def test_a_command_line_mistake_is_one_line(tmp_path, args, says):
    r = run_labkit(*args, cwd=tmp_path, timeout=60)
    assert r.returncode == 2 and "Traceback" not in r.stderr
    err = r.stderr.strip()
    assert len(err.splitlines()) == 1, err
    assert says in err and err.endswith("--help' lists the options)"), err


def test_speed_with_a_real_instrument_is_one_clean_message(tmp_path):
    r = run_labkit("run", "static_20hz", "--imu", "/dev/ttyLABKIT_NONE", "--speed", "10",
                   "--out", tmp_path, cwd=tmp_path, timeout=60)
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert r.stderr.strip() == ("labkit run: error: --speed: time acceleration is only possible "
                                "when every instrument is simulated; a real instrument runs in "
                                "real time")


# ------------------------------------------------------------------------------ the README

README = (ROOT / "README.md").read_text()


def words(text: str) -> str:
    return " ".join(text.split())
THESIS = ('Walter Einwoegerer, "Inertial navigation mechanization through the integration of an '
          'IMU MEMS and a GPS receiver"')


def test_the_readme_claims_no_fixed_speed_up():
    assert not re.search(r"\b\d+\s*x\b(?! *real)", README.replace("x86", "")), \
        re.findall(r".{30}\b\d+\s*x\b.{30}", README)
    assert "virtual time" in README and "as fast as" in README


def test_every_command_in_the_readme_is_one_labkit_has():
    words = {name.split()[1] for name in COMMANDS if name != "labkit"}
    used = set(re.findall(r"^ {4}labkit ([a-z-]+)", README, flags=re.M))
    assert used and used <= words, used - words


def test_every_option_in_the_readme_exists():
    known = {opt for _, p in parsers() for a in p._actions for opt in a.option_strings}
    used = set(re.findall(r"(?<![\w-])(--[a-z][a-z-]+)", README))
    assert used and used <= known, used - known


def test_every_procedure_the_readme_names_is_shipped():
    named = {n for n in re.findall(r"\b(\w+)\.yaml\b", README) if not n.endswith("_model")} - \
        {"lab", "procedure", "mine", "default_station"}          # *_model.yaml: a unit's model file
    shipped = {p.stem for p in PROCEDURES.glob("*.yaml")}
    assert named <= shipped, named - shipped


def test_the_thesis_is_cited_once_in_the_readme_and_once_in_the_docs():
    assert README.count("Einwoegerer") == 1 and THESIS in words(README)
    assert "INPE-15763-TDI/1506" in README and "2009" in README
    docs = {p.name: p.read_text() for p in (ROOT / "docs").glob("*.md")}
    citing = [name for name, text in docs.items() if "Einwoegerer" in text]
    assert len(citing) == 1, citing
    assert docs[citing[0]].count("Einwoegerer") == 1 and THESIS in words(docs[citing[0]])


def test_a_library_warning_has_no_developer_format():
    import subprocess
    import sys

    code = ("import os, warnings; from labkit.cli import main; main(['schema', '-o', os.devnull]); "
            "warnings.warn('the sky is falling', RuntimeWarning)")
    r = subprocess.run([sys.executable, "-W", "always", "-c", code], capture_output=True,
                       text=True, timeout=60)
    assert r.stderr == "labkit: warning: the sky is falling\n", r.stderr
