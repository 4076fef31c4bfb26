"""labkit.flows.calibrate: `labkit calibrate --store --export-model M.yaml --registry R S.h5`
opens the session file once to read it and writes it once, and a long record is streamed once.

Counted in process (labkit.cli.main) with h5py.File instrumented: every h5py open of S.h5 and of
the copy a session write goes through (`.S.h5.partial-<pid>`, labkit.session.rewrite), with its
mode. A write is the copy's one "r+" open; the rewrite also reads S.h5 once itself, just before
copying it, to refuse a session still being recorded (its guard, counted and named below)."""
import pathlib
import shutil

import h5py
import numpy as np
import pytest
import yaml

from fullmodel_cases import errors_only, unit
from labkit.cli import main
from labkit.session.store import SessionStore
from labkit.session.writer import SessionWriter
from test_long_records import START, STATION, write_static

# Ten static orientations: the full model applies (rule auto) and --export-model has a model.
ORIENTS = [(0, 0, 0), (0, 90, 0), (0, -90, 0), (0, 0, 90), (0, 0, -90), (0, 0, 180),
           (0, 45, 0), (0, 0, 45), (0, -45, 0), (0, 0, -135)]


@pytest.fixture(scope="module")
def session_file(tmp_path_factory):
    sim = unit(errors_only(), seed=5, dwell_s=4.0, orientations=ORIENTS)
    d = sim.data
    w = SessionWriter.create(tmp_path_factory.mktemp("flow"), start_utc=START,
                             procedure_name="p", imu_serial=7, mounting_id="M1",
                             procedure_text="steps: []\n", station_yaml=STATION,
                             metadata={"stream_mode": "continuous", "nominal_rate_hz": 133.0})
    n = len(d.t_s)
    w.append_imu(d.t_s + 0.002, np.arange(n) % 65536, np.arange(n), d.rate_dps, d.accel_mps2,
                 np.full(n, 30.0))
    for i, s in enumerate(d.segments):
        roll, pitch, yaw = s.attitude_deg
        w.add_segment(s.label, s.kind, i, s.t_start_s, s.t_end_s, (yaw, pitch, roll))
    w.set_clock_model({"tick_s": 1.0 / 133.0, "offset_s": 0.0, "applied_to_t_s": True})
    w.close("completed", "done")
    return pathlib.Path(w.path)


@pytest.fixture
def counted(monkeypatch):
    opened = []
    real = h5py.File

    class Counting(real):
        def __init__(self, name, mode="r", *a, **k):
            opened.append((pathlib.Path(str(name)).name, mode))
            super().__init__(name, mode, *a, **k)

    monkeypatch.setattr(h5py, "File", Counting)
    return opened


def _calibrate(session_file, tmp_path, capsys, *extra, rc=0):
    path = pathlib.Path(shutil.copy(session_file, tmp_path / "S.h5"))
    model = tmp_path / "M.yaml"
    registry = f"sqlite:///{tmp_path / 'registry.db'}"
    extra = extra or ("--export-model", str(model))
    got = main(["calibrate", "--store", *extra, "--registry", registry, str(path)])
    out, err = capsys.readouterr()
    assert got == rc, err
    return path, model, out + err


def _opens(opened, name):
    copy = f".{name}.partial-"
    return ([m for f, m in opened if f == name],
            [m for f, m in opened if f.startswith(copy)])


def test_calibrate_store_export_opens_the_session_once_and_writes_it_once(
        session_file, tmp_path, capsys, counted):
    path, model, out = _calibrate(session_file, tmp_path, capsys)
    reads, copies = _opens(counted, "S.h5")
    # the flow's one open, and the rewrite's guard before its copy; the copy written once
    assert reads == ["r", "r"], counted
    assert copies == ["r+"], counted
    # what that one write stored: the full model (the biases are its own here: a record with
    # an axis vertical is one the 15-state filter cannot take, so no spkf result is new)
    assert [r.name.split("_")[0] for r in SessionStore.open(path).results] == ["fullmodel"]
    assert yaml.safe_load(model.read_text()) and "registered as calibration 1" in out


@pytest.mark.parametrize("mode", ["bias", "auto"])
def test_a_long_record_is_streamed_once(tmp_path, capsys, counted, monkeypatch, mode):
    """LONG_RECORD_SAMPLES lowered: a level static record's samples stay in the file (LazyImu)
    and the calibration input is streamed from it once, for the bias filter and (auto) the full
    model's decision both (one table state: no full model), then stored in one write. A pass
    is a LazyImu.blocks() over the sample columns (streamed_input's look at the last sample's
    time reads no sample column and is not one)."""
    from labkit.calib import run, stream
    from labkit.session.store import LazyImu

    static, _ = write_static(tmp_path / "w", seconds=30.0)
    monkeypatch.setattr(run, "LONG_RECORD_SAMPLES", 1000)
    streamed, passes = [], []
    real_input, real_blocks = stream.streamed_input, LazyImu.blocks
    monkeypatch.setattr(stream, "streamed_input",
                        lambda *a, **k: streamed.append(1) or real_input(*a, **k))

    def blocks(self, *a, **k):
        if k.get("columns", ("rate_dps", "accel_mps2")):
            passes.append(1)
        return real_blocks(self, *a, **k)

    monkeypatch.setattr(LazyImu, "blocks", blocks)
    path, _, said = _calibrate(static, tmp_path, capsys, "--model", mode)
    assert streamed == [1] and passes == [1], said
    assert _opens(counted, "S.h5")[1] == ["r+"], counted
    assert [r.name.split("_")[0] for r in SessionStore.open(path).results] == ["spkf15"]
