"""An output folder that cannot be written, a disk too small for the session, a disk that
fills during the record: a clear error before motion where it can be known, a safe stop where
it cannot, and then every tool agrees on what the file holds.

A full disk mid-record (validation/campaign/disk.py): a small tmpfs that the test fills once
the record has started (a real ENOSPC; mounting needs root, as CI has), once with the
simulators' log on another disk (it is the witness of the safe stop) and once with everything
on the full disk (the end record beside the session then needs the bytes set aside for it);
and RLIMIT_FSIZE on the run (EFBIG, no privilege needed).
"""
import re
import shutil
import sys
from collections import namedtuple

import pytest

from conftest import ROOT

sys.path.insert(0, str(ROOT / "validation"))
from campaign import disk  # noqa: E402
from campaign.runs import PROCEDURES, cli  # noqa: E402

from labkit.procedure import prepare, run_session  # noqa: E402
from labkit.sim.serve import SimConfig, start_in_process  # noqa: E402

pytestmark = pytest.mark.timeout(600)
FAULT_PROCEDURE = PROCEDURES / "fault_static.yaml"


@pytest.fixture(scope="module")
def bench():
    """Simulators reached by address, as real instruments are: they count what reaches them."""
    with start_in_process(SimConfig(speed=1.0, seed=3)) as h:
        yield h


def _run_refused(bench, out, tmp_path):
    """Refused with one line; the real table only looked at (queries: a live one would be made
    safe), nothing commanded, and the IMU sent nothing at all."""
    n_cmd, n_imu = len(bench.table_sim.command_log), bench.imu_sim.bytes_received
    rc, stdout, err, raised = cli(["run", FAULT_PROCEDURE, "--imu", bench.imu_port,
                                      "--table", bench.table_resource, "--out", out])
    assert rc == 2 and not raised and "Traceback" not in err, err
    assert len(err.strip().splitlines()) == 1, err
    commands = [ln for _, ln in bench.table_sim.command_log[n_cmd:] if "?" not in ln]
    assert commands == [], f"a command reached the table: {commands}"
    assert bench.imu_sim.bytes_received == n_imu, "a byte reached the IMU"
    return err


def test_output_path_that_is_a_file_is_refused_before_anything_moves(tmp_path, bench):
    blocker = tmp_path / "sessions"
    blocker.write_text("not a folder")
    err = _run_refused(bench, blocker, tmp_path)
    assert f"cannot write sessions to {blocker}" in err
    err = _run_refused(bench, blocker / "sub", tmp_path)
    assert f"{blocker / 'sub'}" in err


def test_output_folder_without_write_access_is_refused_before_anything_moves(tmp_path, bench):
    # /proc refuses new entries even to root, for whom permission bits do not count
    err = _run_refused(bench, "/proc/labkit-sessions", tmp_path)
    assert "cannot write sessions to /proc/labkit-sessions" in err


def test_disk_too_small_for_the_session_is_refused_before_anything_moves(tmp_path, bench,
                                                                          monkeypatch):
    usage = namedtuple("usage", "total used free")
    monkeypatch.setattr(shutil, "disk_usage", lambda p: usage(10**9, 10**9 - 200_000, 200_000))
    err = _run_refused(bench, tmp_path / "out", tmp_path)
    assert "not enough space" in err and str(tmp_path / "out") in err and "MB" in err
    assert not list((tmp_path / "out").glob("*.h5"))


def test_session_size_estimate_bounds_a_real_session():
    """The free-space check must neither let a session overflow nor refuse one that fits."""
    from types import SimpleNamespace

    from labkit.session.store import SessionStore

    path = ROOT / "fixtures" / "sessions" / "m3_static_133hz.h5"   # 133 Hz, with calibrations
    t = SessionStore.open(path).imu.t_s
    plan = SimpleNamespace(worst_duration_s=float(t[-1] - t[0]), imu_rate_hz=133.0,
                           imu_mode="continuous")
    need, real = prepare.estimated_session_bytes(plan), path.stat().st_size
    assert real <= need <= 3 * real, (real, need)


VARIANTS = ["tmpfs", "tmpfs_sidecars_on_full_disk", "rlimit"]


@pytest.fixture(scope="module", params=VARIANTS)
def full(request, tmp_path_factory):
    """One run per variant whose disk fills during the record, and what the tools say after."""
    how = request.param.split("_", 1)[0]
    if how == "tmpfs":
        why = disk.tmpfs_unavailable(tmp_path_factory.mktemp("probe"))
        if why:
            pytest.skip(f"a real full disk needs a tmpfs: {why} (the rlimit variant still runs)")
    work = tmp_path_factory.mktemp(request.param)
    r = disk.run_disk_full(work, how, sidecars_on_full_disk="sidecars" in request.param)
    tools = disk.tools_agree(r.session, work) if r.session is not None else {}
    return request.param, r, tools


def _detail(r, tools) -> str:
    return (f"rc {r.rc}\nend lines {r.end_lines}\nsidecars {list(r.sidecars)}\n"
            f"tools { {k: v for k, v in tools.items() if k not in ('info', 'calibration')} }\n"
            "console tail:\n" + "\n".join(r.console.splitlines()[-10:]))


def test_disk_full_is_exit_1_with_the_reason_and_the_table_safe_on_the_console(full):
    name, r, tools = full
    assert r.rc == 1 and "Traceback" not in r.console + r.stdout, _detail(r, tools)
    e = r.end_lines
    if name.startswith("tmpfs"):       # seen filling: the record ends before a write fails
        assert e[0].startswith("status: aborted (disk almost full: "), e
        assert not any(ln.startswith("error:") for ln in e), e
    else:                              # a file-size limit the free space does not show
        assert e[0].startswith("status: aborted (disk full: writing the session failed ("), e
        assert any(ln.startswith("error: disk full") for ln in e), e
    assert e[1] == "table safe: all axes off, interlocks open (read back)", e
    assert e[2].startswith("data quality: "), e
    assert r.session is not None and e[-1].endswith(r.session.name), e


def test_disk_full_reason_is_recorded_in_the_session_or_beside_it(full):
    name, r, tools = full
    side = r.sidecars.get("end.json")
    in_session = tools["status"] == "aborted" and tools["reason"].startswith("disk")
    if name.startswith("tmpfs"):       # closed in the file, with room to spare
        assert in_session and side is None, _detail(r, tools)
        assert "already closed" in tools["repair"] or tools["repair_rc"] == 0, tools["repair"]
    if not in_session:
        import json
        assert side is not None, _detail(r, tools)
        doc = json.loads(side.read_text())
        assert doc["status"] == "aborted" and doc["reason"].startswith("disk full"), doc
        assert doc["safe_stop"]["confirmed"], doc
    else:
        assert tools["end"]["safe_stop"]["confirmed"], tools["end"]
    assert not any(k.endswith(".reserve") for k in r.sidecars), r.sidecars


@pytest.mark.parametrize("full", ["tmpfs"], indirect=True)
def test_a_disk_that_fills_gives_a_safe_closed_session_within_2_s(full):
    """The requirement: from the disk filling (another program, at an instant of the
    simulators' clock) to the table safe and the session closed, at most 2 s."""
    name, r, tools = full
    t = disk.fill_check(r, tools)
    assert t["known"], _detail(r, tools)
    assert t["found"] and t["readback"] and t["after"] == [], t
    assert t["commands_between"] == [], t
    assert t["stop_after_fill_s"] <= disk.CLOSED_WITHIN_S, t
    assert t["closed_after_fill_s"] <= disk.CLOSED_WITHIN_S, t


@pytest.mark.parametrize("full", ["rlimit"], indirect=True)
def test_a_failed_write_is_detected_and_the_table_safe_within_1_s_of_it(full):
    name, r, tools = full
    t = disk.time_check(r, tools["end"] if tools["end"].get("write_failed_at_s") is not None
                        else _sidecar_doc(r), tools["repaired_copy"])
    assert t["known"], _detail(r, tools)
    assert t["found"] and t["readback"] and t["after"] == [], t
    assert t["commands_between"] == [], t
    assert t["latency_s"] <= disk.DETECT_WINDOW_S, t


def _sidecar_doc(r) -> dict:
    import json
    side = r.sidecars.get("end.json")
    return json.loads(side.read_text()) if side else {}


def test_info_repair_and_calibrate_agree_on_what_the_file_holds(full):
    name, r, tools = full
    m = re.search(r"the file holds the (\d+) IMU samples", "\n".join(r.end_lines))
    said = int(m.group(1)) if m else tools["store_samples"]
    if not name.startswith("tmpfs"):   # a failed write says what is on disk
        assert m, r.end_lines
    assert tools["repair_rc"] == 0 and tools["info_rc"] == 0, _detail(r, tools)
    assert tools["repair_samples"] == tools["info_samples"] == tools["store_samples"] == said, \
        _detail(r, tools)
    # the record was open when the disk filled: its segment reaches the last sample written
    assert [g[0] for g in tools["segments"]] == ["warmup", "static"], tools["segments"]
    assert tools["calibrate_rc"] == 0, tools["calibrate_err"]
    assert tools["calibrate_samples"] == tools["in_segments"] > 0, _detail(r, tools)


def test_the_end_record_beside_a_session_fits_on_a_disk_with_no_byte_left(tmp_path):
    """When the session cannot take its end record, it goes beside it into the bytes set aside
    at the session's creation; without them a full disk takes nothing (the control)."""
    import json

    from labkit.session.store import sidecar_path

    why = disk.tmpfs_unavailable(tmp_path)
    if why:
        pytest.skip(why)
    with disk.tmpfs(tmp_path / "disk", 1 << 20) as d:
        reserved, bare = d / "a.h5", d / "b.h5"
        run_session.reserve_sidecar(reserved)
        disk.fill(d, 0)
        doc = {"status": "aborted", "reason": "disk full: writing the session failed (x)",
               "detail": "y" * 4000}
        run_session.write_sidecar(sidecar_path(bare, "end"), doc)
        assert not sidecar_path(bare, "end").exists()
        run_session.write_sidecar(sidecar_path(reserved, "end"), doc)
        assert json.loads(sidecar_path(reserved, "end").read_text()) == doc
        assert not list(d.glob(".labkit/*.reserve"))
