"""ruff, with the pyproject configuration ([tool.ruff]), finds nothing in labkit, tests,
benchmarks and validation, except in the files of PENDING.

PENDING are files another engineer was editing when the lint came in (issue 25, item 6), left
with their findings so as not to collide with that work. The test fails when any other file has
a finding, and also when a PENDING file has become clean: then its entry must go, so the set
only shrinks. The configuration excludes nothing for them; `ruff check labkit/calib/filter.py`
shows what is left.
"""
import importlib.util
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
CHECKED = ["labkit", "tests", "benchmarks", "validation"]

# Paths relative to the repository root.
PENDING = {
    "labkit/calib/filter.py",       # B008: a FilterConfig() default (FilterConfig is not frozen)
}


@pytest.mark.timeout(120)
def test_ruff_finds_nothing_outside_the_pending_files():
    if importlib.util.find_spec("ruff") is None:
        pytest.skip("ruff is not installed (it is in the `test` extra: pip install 'labkit[test]')")
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    proc = subprocess.run([sys.executable, "-m", "ruff", "check", "--output-format", "json", *CHECKED],
                          cwd=ROOT, env=env, capture_output=True, text=True)
    assert proc.returncode in (0, 1), f"ruff did not run:\n{proc.stdout}\n{proc.stderr}"
    findings = json.loads(proc.stdout or "[]")
    by_file: dict[str, list[str]] = {}
    for f in findings:
        path = Path(f["filename"]).resolve().relative_to(ROOT).as_posix()
        row = f["location"]["row"]
        by_file.setdefault(path, []).append(f"{path}:{row}: {f['code']} {f['message']}")
    unexpected = [line for path, lines in sorted(by_file.items()) if path not in PENDING for line in lines]
    assert not unexpected, "ruff findings:\n" + "\n".join(unexpected) + "\n\n" + proc.stderr
    cleaned = sorted(PENDING - set(by_file))
    assert not cleaned, f"no finding left in {cleaned}: remove them from PENDING in tests/test_lint.py"
