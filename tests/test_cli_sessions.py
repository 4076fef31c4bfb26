"""`labkit calibrate sessions/*` and `labkit report sessions/*`: a glob catches other files too;
they are skipped with one warning each, and a session that cannot be read fails at the end."""
from __future__ import annotations

import re

import pytest

from conftest import PROCEDURES, run_labkit, session_of


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    """What a sessions folder looks like after a while: sessions, the simulators' files under
    .labkit/, notes, a copy cut short, a file that only has the extension."""
    tmp = tmp_path_factory.mktemp("glob")
    proc = tmp / "short.yaml"
    proc.write_text((PROCEDURES / "static_133hz.yaml").read_text()
                    .replace("duration_s: 600", "duration_s: 40")
                    .replace("duration_s: 30", "duration_s: 2"))
    out = tmp / "sessions"
    r = run_labkit("run", proc, "--seed", "5", "--no-calibrate", "--quiet", "--out", out, cwd=tmp)
    assert r.returncode == 0, r.stdout + r.stderr
    good = session_of(r)
    (out / "notes.txt").write_text("M1 mounted by ana\n")
    (out / "fake.h5").write_text("not hdf5\n")
    (out / "empty").mkdir()
    cut = out / "cut.h5"
    data = (out / good.name).read_bytes()
    cut.write_bytes(data[: len(data) // 3])
    return tmp, out, out / good.name


def entries(out):
    """The shell's expansion of sessions/* (no dot files), sorted as the shell does."""
    return sorted(str(p.relative_to(out.parent)) for p in out.iterdir() if not p.name.startswith("."))


def warnings_of(stderr: str, command: str) -> list[str]:
    return [ln for ln in stderr.splitlines() if ln.startswith(f"labkit {command}: warning: ")]


def test_calibrate_skips_what_is_not_a_session_and_fails_at_the_end(folder):
    tmp, out, good = folder
    r = run_labkit("calibrate", *entries(out), "--json", cwd=tmp)
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr   # 2: a bad input, not a bug
    assert warnings_of(r.stderr, "calibrate") == [
        "labkit calibrate: warning: sessions/empty: folder holds no session files; skipped",
        "labkit calibrate: warning: sessions/fake.h5: not a session file; skipped",
        "labkit calibrate: warning: sessions/notes.txt: not a session file; skipped"]
    assert "labkit calibrate: error: sessions/cut.h5: truncated" in r.stderr
    assert r.stderr.strip().splitlines()[-1] == "labkit calibrate: 1 of 2 sessions failed"
    assert r.stdout.count('"session"') == 1 and str(good.name) in r.stdout   # the good one went on


def test_calibrate_with_only_good_sessions_exits_0(folder):
    tmp, out, good = folder
    r = run_labkit("calibrate", good, out / "notes.txt", cwd=tmp)
    assert r.returncode == 0, r.stderr
    assert len(warnings_of(r.stderr, "calibrate")) == 1 and str(good) in r.stdout


def test_no_session_at_all_is_one_error(folder):
    tmp, out, _ = folder
    r = run_labkit("calibrate", out / "notes.txt", out / "fake.h5", cwd=tmp)
    assert r.returncode == 2
    assert r.stderr.strip().splitlines()[-1].startswith(
        "labkit calibrate: error: no session files among the inputs: ")


def test_report_skips_what_is_not_a_session(folder):
    tmp, out, good = folder
    inputs = [e for e in entries(out) if not e.endswith("cut.h5")]
    r = run_labkit("report", *inputs, "-o", tmp / "report", cwd=tmp)
    assert r.returncode == 0 and "Traceback" not in r.stderr, r.stderr
    assert len(warnings_of(r.stderr, "report")) == 3
    assert not re.search(r"\b[\w/.-]+\.py:\d+", r.stderr + r.stdout)   # no developer format
    assert r.stdout.strip().splitlines()[-1] == str(tmp / "report" / "index.html")
    summary = (tmp / "report" / "summary.csv").read_text().splitlines()
    assert len(summary) == 2 and good.stem in summary[1]


def test_one_file_named_alone_is_not_skipped_but_explained(folder):
    tmp, out, _ = folder
    r = run_labkit("calibrate", out / "notes.txt", cwd=tmp)
    err = r.stderr.strip().splitlines()
    assert r.returncode == 2 and len(err) == 1, r.stderr
    assert err[0].startswith(f"labkit calibrate: error: {out / 'notes.txt'}: ")
