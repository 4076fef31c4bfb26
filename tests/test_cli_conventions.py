"""One convention for every command (docs/cli.md), checked by walking every subcommand's parser:
-o/--out where output is written, --json where a result is printed, --station where a station
is read, -v/-q/--log-file everywhere, the exit status in every --help, errors that name the
command, bare `labkit` listing the commands, shell completion, several files for info."""
from __future__ import annotations

import json
import re
import shutil
import subprocess

import pytest

from conftest import ROOT
from labkit.cli import build_parser
from labkit.cli.exits import codes
from test_cli_errors import cli
from test_cli_help import parsers

ALL = dict(parsers())
# A command of subcommands (registry, station) only lists them; the rest do something.
GROUPS = {"labkit", "labkit registry", "labkit station"}
LEAVES = sorted(set(ALL) - GROUPS)

WRITES_OUTPUT = {"run", "import", "report", "history", "schema", "navigate", "watch"}
PRINTS_A_RESULT = {"info", "check", "procedures", "station check", "calibrate", "navigate",
                   "history", "registry list", "registry show"}
READS_A_STATION = {"run", "check", "procedures", "import", "calibrate", "report", "history",
                   "registry init", "registry upgrade", "registry list", "registry show",
                   "registry supersede", "station check", "stop"}
CLI_DOC = (ROOT / "docs" / "cli.md").read_text()


def words(name: str) -> str:
    return name.split(" ", 1)[1]


def options(name: str) -> dict:
    return {o: a for a in ALL[name]._actions for o in a.option_strings}


def test_the_lists_name_real_commands():
    named = WRITES_OUTPUT | PRINTS_A_RESULT | READS_A_STATION
    assert {f"labkit {w}" for w in named} <= set(LEAVES), named - {words(n) for n in LEAVES}
    assert len(LEAVES) >= 20


@pytest.mark.parametrize("name", LEAVES)
def test_every_command_follows_the_convention(name):
    opts, w = options(name), words(name)
    for flag in ("-v", "--verbose", "-q", "--quiet", "--log-file"):
        assert flag in opts, f"{name}: no {flag}"
    if "--out" in opts or "-o" in opts:
        assert opts.get("-o") is opts.get("--out"), f"{name}: -o and --out must be one option"
    assert ("--out" in opts) == (w in WRITES_OUTPUT), f"{name}: -o/--out"
    if w in PRINTS_A_RESULT:
        assert "--json" in opts, f"{name}: no --json"
    assert ("--station" in opts) == (w in READS_A_STATION), f"{name}: --station"


@pytest.mark.parametrize("name", sorted(ALL))
def test_every_help_ends_with_the_exit_status_table(name):
    text = ALL[name].format_help()
    tail = text[text.index("exit status:"):]
    listed = [int(c) for c in re.findall(r"^  (\d+) ", tail, flags=re.M)]
    key = "labkit" if name == "labkit" else words(name)
    assert listed == [c for c, _ in codes(key)], tail
    assert 0 in listed and 2 in listed


def test_docs_cli_lists_the_same_exit_status_table():
    """docs/cli.md's table: one row per command and status, the words as --help says them."""
    rows = set(re.findall(r"^\| `([a-z -]+)` \| (\d+) \|", CLI_DOC, flags=re.M))
    from labkit.cli.exits import COMMANDS
    want = {(c, str(s)) for c, table in COMMANDS.items() for s, _ in table} | \
        {("every other command", str(s)) for s, _ in codes("schema")}
    assert rows == want, rows ^ want


@pytest.mark.parametrize("name", LEAVES)
def test_a_mistake_names_the_command(name):
    rc, out, err = cli([*words(name).split(), "--no-such-option"])
    assert rc == 2 and not out
    assert err.startswith(f"{name}: error: "), err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1, err


def test_bare_labkit_lists_the_commands_and_a_group_its_subcommands():
    rc, out, err = cli([])
    assert rc == 0 and not err
    for w in ("run", "calibrate", "report", "station", "completion"):
        assert re.search(rf"^    {w}\s", out, flags=re.M), out
    rc, out, _ = cli(["registry"])
    assert rc == 0 and all(w in out for w in ("init", "list", "show", "supersede"))


def test_global_options_go_before_or_after_the_command():
    p = build_parser()
    before = p.parse_args(["-q", "-v", "--log-file", "x.log", "check", "static_20hz"])
    after = p.parse_args(["check", "static_20hz", "-q", "-v", "--log-file", "x.log"])
    plain = p.parse_args(["check", "static_20hz"])
    assert (before.quiet, before.verbose, before.log_file) == (True, 1, "x.log")
    assert (after.quiet, after.verbose, after.log_file) == (True, 1, "x.log")
    assert (plain.quiet, plain.verbose, plain.log_file) == (False, 0, None)


def test_mounting_shows_its_default():
    assert "(default: M1)" in " ".join(ALL["labkit run"].format_help().split())


def test_station_check_takes_station_and_the_older_positional():
    p = build_parser()
    assert p.parse_args(["station", "check", "--station", "a.yaml"]).station == "a.yaml"
    assert p.parse_args(["station", "check", "a.yaml"]).file == "a.yaml"


def test_info_takes_several_files_and_json(tmp_path):
    """docs/operator.md's `labkit info sessions/*_M1.h5`: the shell hands over several files."""
    src = sorted((ROOT / "fixtures" / "sessions").glob("m*_static_133hz.h5"))
    assert len(src) >= 2
    rc, out, err = cli(["info", *src])
    assert rc == 0, err
    assert [ln.split()[1] for ln in out.splitlines() if ln.startswith("file ")] == \
        [str(p) for p in src]
    rc, out, err = cli(["info", "--json", src[0], tmp_path / "none.h5", src[1]])
    docs = [json.loads(ln) for ln in out.splitlines()]
    assert rc == 0 and [d["file"] for d in docs] == [str(src[0]), str(src[1])]
    assert all(d["imu_samples"] > 0 and d["status"] for d in docs)
    assert err == f"labkit info: warning: {tmp_path / 'none.h5'}: no such file; skipped\n"


def test_check_and_station_check_print_json():
    rc, out, err = cli(["check", "static_20hz", "--json"])
    doc = json.loads(out)
    assert rc == 0 and doc["procedure"]["name"] == "static_20hz", err
    assert doc["steps"] and all("acl" in s and "line" in s for s in doc["steps"])
    assert doc["safe_stop_acl"] and doc["start_acl"]
    rc, out, err = cli(["station", "check", "--json"])
    doc = json.loads(out)
    assert rc == 0 and doc["exit_status"] == 0 and doc["station"]["site"]["name"], err


def test_log_file_has_every_line_with_its_time(tmp_path):
    log = tmp_path / "labkit.log"
    rc, out, _ = cli(["procedures", "--log-file", log])
    assert rc == 0 and "static_20hz" in out
    lines = log.read_text().splitlines()
    assert lines[0].endswith("labkit procedures --log-file " + str(log))
    assert all(re.match(r"\d{4}-\d\d-\d\dT\d\d:\d\d:\d\d (out|err) ", ln) for ln in lines)
    assert any("static_20hz" in ln for ln in lines)


@pytest.mark.parametrize("shell", ["bash", "zsh"])
def test_completion_knows_every_command(shell, tmp_path):
    rc, out, err = cli(["completion", shell])
    assert rc == 0, err
    for name in LEAVES:
        assert words(name).split()[-1] in out, name
    assert "--json" in out and "--station" in out
    if shutil.which(shell):                # the script is one the shell reads
        script = tmp_path / f"labkit.{shell}"
        script.write_text(out)
        r = subprocess.run([shell, "-n", str(script)], capture_output=True, text=True,
                           timeout=30)
        assert r.returncode == 0, r.stderr
