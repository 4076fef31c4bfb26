"""No traceback for a user mistake: every subcommand is handed missing files, folders where a
file belongs, files that are not what they should be (not HDF5, not a session, truncated, not
JSON, several JSON documents, JSON of the wrong shape, broken YAML), read-only files and
folders, malformed resources and URLs. Each answer is a line `labkit <command>: error: ...`
naming the file or the option, an exit status of 2, and no library wording.

In process (labkit.cli.main), on small files made here: nothing starts an instrument, a
simulator or a run that records."""
from __future__ import annotations

import contextlib
import io
import os
import shutil
import subprocess
from dataclasses import dataclass
from pathlib import Path

import pytest

from conftest import ROOT
from labkit.cli import main
from labkit.instruments.nmea_codec import checksum
from test_report_support import write_session

# What a technician must never read: a traceback, a library's own words for what went wrong.
LIBRARY_WORDING = ("Traceback", "Resource", "errno", "Errno", "Extra data", "synchronously",
                   "object header", "KeyError", "ValueError", "TypeError", "(char ",
                   "OSError", "h5py", "pyvisa", "ValidationError", "yaml.")

FIELD_SESSION_SCENARIO = ROOT / "tests" / "scenarios" / "field_short.yaml"
GOOD_PROCEDURE = ROOT / "fixtures" / "procedures" / "static_20hz_short.yaml"


@dataclass
class Files:
    root: Path
    missing: Path            # does not exist (nor does its folder)
    folder: Path             # an empty folder
    garbage: Path            # bytes that are nothing (named .h5)
    empty: Path              # zero bytes (named .h5)
    bare_h5: Path            # HDF5, but not a labkit session
    truncated: Path          # the first half of a session
    session: Path            # a small lab session (table records)
    ro_session: Path         # a copy of it that cannot be written
    ro_folder: Path          # a folder nothing can be written into
    multi_json: Path         # two result documents, one per line (calibrate --json of two)
    not_json: Path
    list_json: Path          # JSON, but a list of numbers
    wrong_json: Path         # a JSON object that is no calibration result
    bad_yaml: Path           # a YAML syntax error
    list_yaml: Path          # YAML, but a list where a mapping belongs
    gps_log: Path            # a good receiver log (five $PASHR,POS fixes)


def _make_read_only(path: Path) -> None:
    """Unwritable for this process: permission bits, and for root (whom they do not stop) the
    file system's immutable flag."""
    path.chmod(0o555 if path.is_dir() else 0o444)
    if os.geteuid() == 0:
        subprocess.run(["chattr", "+i", str(path)], check=True, capture_output=True)


def _writable(path: Path) -> bool:
    try:
        if path.is_dir():
            (path / ".probe").write_text("x")
            (path / ".probe").unlink()
        else:
            with open(path, "ab"):
                pass
        return True
    except OSError:
        return False


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    import h5py

    root = tmp_path_factory.mktemp("careless")
    session = write_session(root, rate_hz=20.0, duration_s=20.0)
    assert main(["calibrate", str(session)]) == 0                 # a result stored in it
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        assert main(["calibrate", "--json", str(session)]) == 0
    result = out.getvalue().strip()
    (root / "multi.json").write_text(result + "\n" + result + "\n")
    (root / "garbage.h5").write_bytes(b"this is no HDF5 file\n" * 50)
    (root / "empty.h5").write_bytes(b"")
    with h5py.File(root / "bare.h5", "w") as f:
        f["x"] = [1, 2, 3]
    data = Path(session).read_bytes()
    (root / "truncated.h5").write_bytes(data[:len(data) // 2])
    (root / "folder").mkdir()
    (root / "not.json").write_text("calibration: yes\n")
    (root / "list.json").write_text("[1, 2, 3]\n")
    (root / "wrong.json").write_text('{"accel_bias": "small"}\n')
    (root / "bad.yaml").write_text("site: {name: LAB\nimu: [\n")
    (root / "list.yaml").write_text("- 1\n- 2\n")
    fixes = [f"PASHR,POS,0,08,1330{14 + k:02d}.50,2312.679385,S,04551.550566,W,+0641.200,,"
             "090.0,010.0,+005.0,01.8,01.0,01.5,,ZX02" for k in range(5)]
    (root / "gps.log").write_text("".join(f"${b}*{checksum(b):02X}\r\n" for b in fixes))
    ro_session = root / "ro" / "session.h5"
    ro_session.parent.mkdir()
    shutil.copy(session, ro_session)
    ro_folder = root / "ro_folder"
    ro_folder.mkdir()
    made = Files(root, root / "none" / "missing.h5", root / "folder", root / "garbage.h5",
                 root / "empty.h5", root / "bare.h5", root / "truncated.h5", Path(session),
                 ro_session, ro_folder, root / "multi.json", root / "not.json",
                 root / "list.json", root / "wrong.json", root / "bad.yaml", root / "list.yaml",
                 root / "gps.log")
    try:
        for p in (ro_session, ro_folder):
            _make_read_only(p)
    except (OSError, subprocess.CalledProcessError):
        pass                         # said by the cases that need it (skipped, with the reason)
    yield made
    for p in (ro_session, ro_folder):
        if os.geteuid() == 0:
            subprocess.run(["chattr", "-i", str(p)], capture_output=True)
        p.chmod(0o755 if p.is_dir() else 0o644)


def cli(argv) -> tuple[int, str, str]:
    """labkit.cli.main(argv) in this process: (exit status, stdout, stderr)."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            rc = main([str(a) for a in argv])
        except SystemExit as e:
            rc = e.code if isinstance(e.code, int) else 2
    return rc, out.getvalue(), err.getvalue()


# (case id, the command's words, its arguments with {placeholders} of Files, what the error
# line must name). Every subcommand appears at least once (test_every_subcommand_is_fed).
CASES = [
    ("run/missing-procedure", "run", ["{missing}"], "{missing}"),
    ("run/station-missing", "run", ["static_20hz", "--station", "{missing}"], "{missing}"),
    ("run/station-bad-yaml", "run", ["static_20hz", "--station", "{bad_yaml}"], "{bad_yaml}"),
    ("run/station-list", "run", ["static_20hz", "--station", "{list_yaml}"], "{list_yaml}"),
    ("run/procedure-folder", "run", ["{folder}"], "{folder}"),
    ("run/resource", "run", ["static_20hz", "--table", "TCPIP0::127.0.0.1::1::SOKET",
                             "--out", "{root}/s1"], "TCPIP0::127.0.0.1::1::SOKET"),
    ("run/out-read-only", "run", ["static_20hz", "--out", "{ro_folder}"], "{ro_folder}"),
    ("run/out-is-a-file", "run", ["static_20hz", "--out", "{garbage}"], "{garbage}"),
    ("check/missing", "check", ["{missing}"], "{missing}"),
    ("check/bad-yaml", "check", ["{bad_yaml}"], "{bad_yaml}"),
    ("check/scenario-missing", "check", ["field_gps", "--scenario", "{missing}"], "{missing}"),
    ("procedures/station", "procedures", ["--station", "{bad_yaml}"], "{bad_yaml}"),
    ("sim/scenario-missing", "sim", ["--scenario", "{missing}"], "{missing}"),
    ("sim/scenario-bad", "sim", ["--scenario", "{bad_yaml}"], "{bad_yaml}"),
    ("info/missing", "info", ["{missing}"], "{missing}"),
    ("info/garbage", "info", ["{garbage}"], "{garbage}"),
    ("info/empty", "info", ["{empty}"], "{empty}"),
    ("info/bare", "info", ["{bare_h5}"], "{bare_h5}"),
    ("info/truncated", "info", ["{truncated}"], "{truncated}"),
    ("info/folder", "info", ["{folder}"], "{folder}"),
    ("watch/missing", "watch", ["{missing}", "--port", "0"], "{missing}"),
    ("watch/garbage", "watch", ["{garbage}", "--port", "0"], "{garbage}"),
    ("watch/latest-missing", "watch", ["--latest", "--out", "{missing}", "--port", "0"],
     "{missing}"),
    ("watch/port", "watch", ["{session}", "--port", "99999"], "99999"),
    ("import/missing", "import", ["{missing}", "--rate-hz", "20", "--mode", "polled",
                                  "--out", "{root}/i1"], "{missing}"),
    ("import/folder", "import", ["{folder}", "--rate-hz", "20", "--mode", "polled",
                                 "--out", "{root}/i2"], "{folder}"),
    ("import/out-read-only", "import", ["{garbage}", "--rate-hz", "20", "--mode", "polled",
                                        "--out", "{ro_folder}"], "{ro_folder}"),
    ("import/station", "import", ["{garbage}", "--rate-hz", "20", "--mode", "polled",
                                  "--station", "{bad_yaml}", "--out", "{root}/i3"], "{bad_yaml}"),
    ("import-gps/missing", "import-gps", ["{missing}", "--into", "{session}"], "{missing}"),
    ("import-gps/into-missing", "import-gps", ["{not_json}", "--into", "{missing}"],
     "{missing}"),
    ("import-gps/into-garbage", "import-gps", ["{not_json}", "--into", "{garbage}"],
     "{garbage}"),
    ("import-gps/into-read-only", "import-gps", ["{gps_log}", "--into", "{ro_session}"],
     "{ro_session}"),
    ("calibrate/missing", "calibrate", ["{missing}"], "{missing}"),
    ("calibrate/garbage", "calibrate", ["{garbage}"], "{garbage}"),
    ("calibrate/bare", "calibrate", ["{bare_h5}"], "{bare_h5}"),
    ("calibrate/truncated", "calibrate", ["{truncated}"], "{truncated}"),
    ("calibrate/store-read-only", "calibrate", ["{ro_session}", "--store", "--recompute",
                                                "--registry", "sqlite:///{root}/r1.sqlite"],
     "{ro_session}"),
    ("calibrate/warm-start-multi", "calibrate", ["{session}", "--warm-start", "{multi_json}"],
     "{multi_json}"),
    ("calibrate/warm-start-not-json", "calibrate", ["{session}", "--warm-start", "{not_json}"],
     "{not_json}"),
    ("calibrate/warm-start-list", "calibrate", ["{session}", "--warm-start", "{list_json}"],
     "{list_json}"),
    ("calibrate/registry-url", "calibrate", ["{session}", "--store", "--registry", "bogus://x"],
     "bogus://x"),
    ("calibrate/registry-folder", "calibrate", ["{session}", "--store", "--registry",
                                                "sqlite:///{missing}.sqlite"], "{missing}"),
    ("calibrate/registry-read-only", "calibrate", ["{session}", "--store", "--registry",
                                                   "sqlite:///{ro_folder}/r.sqlite"],
     "{ro_folder}"),
    ("report/out-read-only", "report", ["{session}", "-o", "{ro_folder}/rep"], "{ro_folder}"),
    ("report/out-is-a-file", "report", ["{session}", "-o", "{garbage}"], "{garbage}"),
    ("report/missing", "report", ["{missing}", "-o", "{root}/rep2"], "{missing}"),
    ("report/garbage", "report", ["{garbage}", "-o", "{root}/rep3"], "{garbage}"),
    ("history/registry-url", "history", ["1", "--registry", "bogus://x"], "bogus://x"),
    ("history/registry-missing", "history", ["1", "--registry", "sqlite:///{missing}.sqlite"],
     "{missing}"),
    ("registry-init/read-only", "registry init", ["--registry", "sqlite:///{ro_folder}/r.sqlite"],
     "{ro_folder}"),
    ("registry-list/garbage", "registry list", ["--registry", "sqlite:///{garbage}"],
     "{garbage}"),
    ("registry-show/station", "registry show", ["1", "--station", "{bad_yaml}"], "{bad_yaml}"),
    ("registry-supersede/url", "registry supersede", ["1", "--by", "2", "--reason", "x",
                                                      "--registry", "bogus://x"], "bogus://x"),
    ("registry-upgrade/url", "registry upgrade", ["--registry", "bogus://x"], "bogus://x"),
    ("station-check/missing", "station check", ["{missing}"], "{missing}"),
    ("station-check/bad-yaml", "station check", ["{bad_yaml}"], "{bad_yaml}"),
    ("station-check/list", "station check", ["{list_yaml}"], "{list_yaml}"),
    ("station-check/folder", "station check", ["{folder}"], "{folder}"),
    ("stop/resource", "stop", ["--table", "TCPIP0::127.0.0.1::1::SOKET"],
     "TCPIP0::127.0.0.1::1::SOKET"),
    ("stop/station", "stop", ["--station", "{missing}"], "{missing}"),
    ("schema/missing-folder", "schema", ["-o", "{missing}.json"], "{missing}"),
    ("schema/read-only", "schema", ["-o", "{ro_folder}/x.json"], "{ro_folder}"),
    ("schema/folder", "schema", ["-o", "{folder}"], "{folder}"),
    ("navigate/missing", "navigate", ["{missing}"], "{missing}"),
    ("navigate/garbage", "navigate", ["{garbage}"], "{garbage}"),
    ("navigate/lab-session", "navigate", ["{session}"], "{session}"),
    ("navigate/calibration-multi", "navigate", ["--scenario", "short", "--calibration",
                                                "{multi_json}"], "{multi_json}"),
    ("navigate/calibration-not-json", "navigate", ["--scenario", "short", "--calibration",
                                                   "{not_json}"], "{not_json}"),
    ("navigate/calibration-wrong", "navigate", ["--scenario", "short", "--calibration",
                                                "{wrong_json}"], "{wrong_json}"),
    ("navigate/calibration-missing", "navigate", ["--scenario", "short", "--calibration",
                                                  "{missing}"], "{missing}"),
    ("navigate/nav-config-bad", "navigate", ["--scenario", "short", "--nav-config",
                                             "{bad_yaml}"], "{bad_yaml}"),
    ("navigate/nav-config-list", "navigate", ["--scenario", "short", "--nav-config",
                                              "{list_yaml}"], "{list_yaml}"),
    ("navigate/scenario-missing", "navigate", ["--scenario", "{missing}"], "{missing}"),
    ("repair/missing", "repair", ["{missing}"], "{missing}"),
    ("schema/log-file", "schema", ["-o", "{root}/schema.json", "--log-file", "{missing}.log"],
     "{missing}.log"),
    ("info/log-file-read-only", "info", ["{session}", "--log-file", "{ro_folder}/x.log"],
     "{ro_folder}"),
    ("completion/shell", "completion", ["fish"], "fish"),
    ("station-check/two-files", "station check", ["{bad_yaml}", "--station", "{list_yaml}"],
     "{bad_yaml}"),
    ("repair/garbage", "repair", ["{garbage}"], "{garbage}"),
    ("repair/truncated", "repair", ["{truncated}"], "{truncated}"),
    ("repair/folder", "repair", ["{folder}"], "{folder}"),
]


def _fill(text: str, f: Files) -> str:
    return text.format(**{k: str(v) for k, v in vars(f).items()})


@pytest.mark.parametrize("case, command, args, names", CASES, ids=[c[0] for c in CASES])
def test_a_careless_input_is_one_error_line(files, case, command, args, names):
    argv = [_fill(a, files) for a in args]
    if "ro_" in " ".join(args) and any(_writable(p) for p in (files.ro_session, files.ro_folder)):
        pytest.skip("this machine cannot make a file read-only for this process")
    rc, out, err = cli(command.split() + argv)
    said = out + err
    assert not [w for w in LIBRARY_WORDING if w in said], said
    errors = [ln for ln in err.splitlines() if ln.startswith(f"labkit {command}: error: ")]
    # a session read whose result cannot be stored is exit 4 (labkit/cli/exits.py), the rest 2
    assert rc == (4 if case == "calibrate/store-read-only" else 2) and errors, (rc, out, err)
    assert _fill(names, files) in errors[0], errors


def test_every_subcommand_is_fed():
    from test_cli_help import COMMANDS as ALL

    fed = {f"labkit {c[1]}" for c in CASES}
    groups = {"labkit", "labkit registry", "labkit station"}
    assert set(ALL) - groups <= fed, set(ALL) - groups - fed


def test_a_file_error_no_handler_foresaw_is_one_line(capsys):
    """The one place (cli.app) turns an OSError about a file into `FILE: what is wrong`."""
    import argparse

    from labkit.cli.app import _call

    def handler(_):
        raise PermissionError(13, "Permission denied", "/lab/out/summary.json")

    rc = _call(argparse.Namespace(handler=handler), "labkit report")
    assert rc == 2
    assert capsys.readouterr().err == ("labkit report: error: /lab/out/summary.json: not allowed "
                                       "(read-only, or not yours to change)\n")

    def bug(_):
        raise OSError("no file named here: a bug, and its traceback is for the bug report")

    with pytest.raises(OSError):
        _call(argparse.Namespace(handler=bug), "labkit report")


@pytest.mark.parametrize("library, plain", [
    ("s.h5: cannot store result 'r': [Errno 13] Unable to synchronously open file (unable to "
     "open file: name = 's.h5', errno = 13, error message = 'Permission denied', flags = 1, "
     "o_flags = 2)", "s.h5: cannot store result 'r': cannot open the file for writing: "
     "permission denied"),
    ("a.yaml: cannot read the file: [Errno 2] No such file or directory: 'a.yaml'",
     "a.yaml: cannot read the file: no such file or directory"),
    ("cannot read: [Errno 21] Is a directory: 'x'", "cannot read: is a directory: x"),
    ("m.json: Extra data: line 2 column 1 (char 14464)",
     "m.json: more than one JSON document (the next begins on line 2)"),
    ("n.json: Expecting value: line 1 column 1 (char 0)",
     "n.json: not JSON at line 1, column 1 (expecting value)"),
    ("g.h5: Unable to synchronously open file (file signature not found)",
     "g.h5: cannot open the file: not an HDF5 file"),
    ("cannot store result 'f': Unable to synchronously create attribute (object header message "
     "is too large)", "cannot store result 'f': cannot create the attribute: too large for an "
     "HDF5 attribute"),
    ("r: cannot open the registry: (sqlite3.DatabaseError) file is not a database\n(Background "
     "on this error at: https://sqlalche.me/e/21/4xp6)", "r: cannot open the registry: file is "
     "not a database"),
    ("nothing to change here", "nothing to change here"),
])
def test_library_wording_in_plain_words(library, plain):
    from labkit.core.wording import plain as say

    assert say(library) == plain
