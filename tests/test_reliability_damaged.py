"""Session files truncated or corrupted: `labkit info`, `calibrate` and `report` fail with one
clear line naming the file and what is wrong, never a traceback; a byte damaged where no check
can see it (sample values) may pass, but never crashes a tool.
"""
import json
import os
import random
import shutil
import subprocess
import sys
from pathlib import Path

import h5py
import pytest

from conftest import ROOT

sys.path.insert(0, str(ROOT / "validation"))
from campaign import corruption  # noqa: E402
from campaign import runs as fc  # noqa: E402

pytestmark = pytest.mark.timeout(300)


@pytest.fixture(scope="module")
def good(tmp_path_factory):
    """A closed session of its own (2 s warm-up, 20 s record at 133 Hz, ~1 MB, no stored
    calibration), so that shared fixtures being rebuilt cannot change what is damaged."""
    out = tmp_path_factory.mktemp("good")
    with corruption.labkit_in_process():
        rc, _, err, raised = fc.cli(["run", corruption.FAULT_PROCEDURE, "--out", out,
                                     "--seed", 9, "--no-calibrate", "--quiet"])
    assert rc == 0 and not raised, err
    (path,) = out.glob("*.h5")
    return path


def _commands(path, tmp):
    return {"info": ["info", path], "calibrate": ["calibrate", path],
            "report": ["report", path, "-o", tmp / "report"]}


def _assert_clear_failure(path, tmp, what):
    for name, argv in _commands(path, tmp).items():
        rc, out, err, raised = fc.cli(argv)
        lines = err.strip().splitlines()
        assert rc == 2 and not raised and "Traceback" not in err, (name, err)
        assert len(lines) == 1 and lines[0].startswith(f"labkit {name}: error: {path}"), (name, err)
        assert what in lines[0], (name, lines[0])


def test_the_intact_copy_works_with_every_tool(good, tmp_path):
    path = tmp_path / "copy.h5"            # `report` stores a calibration in the file it reads
    shutil.copy(good, path)
    for name, argv in _commands(path, tmp_path).items():
        rc, out, err, raised = fc.cli(argv)
        assert rc == 0 and not raised, (name, err)


def _damaged(good, tmp_path, name, damage):
    path = tmp_path / f"{name}.h5"
    shutil.copy(good, path)
    damage(path)
    return path


def _zero(offset, n):
    def damage(path):
        with open(path, "r+b") as f:
            f.seek(offset)
            f.write(b"\0" * n)
    return damage


@pytest.mark.parametrize("fraction", [0.0, 0.001, 0.3, 0.9, 0.99999])
def test_truncated_session(good, tmp_path, fraction):
    size = good.stat().st_size
    path = _damaged(good, tmp_path, "cut", lambda p: os.truncate(p, int(size * fraction)))
    _assert_clear_failure(path, tmp_path, "not an HDF5 file" if fraction == 0 else "truncated")


@pytest.mark.parametrize("name, damage, what", [
    ("superblock_zeroed", _zero(0, 48), "not an HDF5 file"),
    ("metadata_checksum", _zero(100, 8), "corrupt"),
    ("heap_zeroed", _zero(2048, 4096), "corrupt"),
])
def test_corrupted_session(good, tmp_path, name, damage, what):
    _assert_clear_failure(_damaged(good, tmp_path, name, damage), tmp_path, what)


def test_not_a_session_at_all(tmp_path):
    text = tmp_path / "notes.h5"
    text.write_text("hello, not HDF5\n")
    _assert_clear_failure(text, tmp_path, "not an HDF5 file")
    other = tmp_path / "other.h5"
    with h5py.File(other, "w") as f:
        f["x"] = [1, 2, 3]
    _assert_clear_failure(other, tmp_path, "not a labkit session")
    _assert_clear_failure(tmp_path / "missing.h5", tmp_path, "no such session file")


def test_session_with_a_dataset_removed(good, tmp_path):
    def drop(path):
        with h5py.File(path, "r+") as f:
            del f["imu/counter"]
    _assert_clear_failure(_damaged(good, tmp_path, "nocounter", drop), tmp_path, "imu/counter")


def _global_heaps(path) -> list[tuple[int, int]]:
    """Byte ranges of the HDF5 global heap collections ('GCOL'), where string attributes live."""
    data, out, i = Path(path).read_bytes(), [], -1
    while (i := data.find(b"GCOL", i + 1)) >= 0:
        out.append((i, i + int.from_bytes(data[i + 8:i + 16], "little")))
    return out


WORKER = """
import json, shutil, sys
sys.path.insert(0, sys.argv[1])
from campaign import runs as fc
good, tmp, cases = sys.argv[2], sys.argv[3], json.loads(sys.argv[4])
for off, n, fill in cases:
    path = f"{tmp}/random.h5"
    shutil.copy(good, path)
    with open(path, "r+b") as f:
        f.seek(off)
        f.write(bytes([fill]) * n)
    for argv in (["info", path], ["calibrate", path]):
        print(json.dumps({"case": [off, n, fill], "cmd": argv[0], "started": True}), flush=True)
        rc, out, err, raised = fc.cli(argv)
        print(json.dumps({"case": [off, n, fill], "cmd": argv[0], "rc": rc, "err": err,
                          "raised": raised, "path": path}), flush=True)
"""


def test_random_damage_never_crashes_or_hangs_info_or_calibrate(good, tmp_path):
    """Seeded random damage anywhere but the global heap (see the xfail below), in a child
    process so that a hang is reported instead of stopping the test run."""
    size, heaps, rng = good.stat().st_size, _global_heaps(good), random.Random(7)
    cases = []
    while len(cases) < 40:
        off, n = rng.randrange(size), rng.choice([1, 2, 8, 64, 512])
        if not any(off < hi and off + n > lo for lo, hi in heaps):
            cases.append((off, n, rng.randrange(256)))
    try:
        p = subprocess.run([sys.executable, "-c", WORKER, str(ROOT / "validation"), str(good),
                            str(tmp_path), json.dumps(cases)], capture_output=True, text=True,
                           cwd=ROOT, timeout=120)
        lines = [json.loads(ln) for ln in p.stdout.splitlines() if ln.startswith("{")]
    except subprocess.TimeoutExpired as e:
        out = e.stdout.decode() if isinstance(e.stdout, bytes) else (e.stdout or "")
        lines = [json.loads(ln) for ln in out.splitlines() if ln.startswith("{")]
        pytest.fail(f"hung on damage {lines[-1] if lines else '?'}")
    done = [r for r in lines if "rc" in r]
    assert len(done) == 2 * len(cases), p.stderr[-2000:]
    for r in done:
        assert not r["raised"] and "Traceback" not in r["err"], r
        assert r["rc"] in (0, 2, 4), r          # 4: read, but its records refused
        if r["rc"] != 0:
            assert len(r["err"].strip().splitlines()) == 1, r
            assert r["err"].startswith(f"labkit {r['cmd']}: error: {r['path']}"), r


def test_session_files_hold_no_global_heap_to_hang_on(good, tmp_path):
    """HDF5 keeps variable-length strings in a global heap without checksums; one damaged heap
    object header made the library loop forever. Sessions store fixed-length strings only, so
    there is no heap: a damaged attribute fails a checksum instead (tested above)."""
    assert _global_heaps(good) == []
    path = tmp_path / "calibrated.h5"
    shutil.copy(good, path)
    rc, out, err, raised = fc.cli(["calibrate", "--store", path])   # a result added after the run
    assert rc == 0, err
    assert _global_heaps(path) == []


def _bad_values(good, tmp_path, value):
    def damage(path):
        with h5py.File(path, "r+") as f:
            f["imu/rate_dps"][2000:2003] = value
    return _damaged(good, tmp_path, "values", damage)


@pytest.mark.parametrize("value", [float("nan"), 1e300])
def test_calibrate_names_the_file_whose_samples_are_damaged(good, tmp_path, value):
    path = _bad_values(good, tmp_path, value)
    rc, out, err, raised = fc.cli(["calibrate", path])
    assert rc == 4 and not raised, err          # read, the calibration failed on its samples
    assert err.startswith(f"labkit calibrate: error: {path}: "), err


def test_report_on_damaged_sample_values_is_a_clear_error(good, tmp_path):
    path = _bad_values(good, tmp_path, 1e300)
    rc, out, err, raised = fc.cli(["report", path, "-o", tmp_path / "report"])
    assert not raised and "Traceback" not in err, err
    assert rc == 2 and str(path) in err, err


def test_a_damaged_stored_calibration_is_skipped_with_a_clear_warning(good, tmp_path):
    path = tmp_path / "calibrated.h5"
    shutil.copy(good, path)
    rc, out, err, raised = fc.cli(["calibrate", "--store", path])   # stores calibration/<name>/
    assert rc == 0, err
    with h5py.File(path, "r") as f:
        chunks = []
        f["calibration"].visititems(lambda n, o: chunks.extend(
            o.id.get_chunk_info(i) for i in range(o.id.get_num_chunks()))
            if isinstance(o, h5py.Dataset) and o.chunks else None)
    big = max(chunks, key=lambda c: c.size)
    _zero(big.byte_offset + big.size // 2, 4)(path)
    rc, out, err, raised = fc.cli(["calibrate", path])
    # the broken result is left out, named, and the session calibrated afresh
    assert not raised and "Traceback" not in err, err
    assert rc == 0 and f"{path}: calibration/" in err and "unreadable stored result" in err, err
    assert "labkit calibration" in out
