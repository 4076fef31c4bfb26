"""The records' checks before any estimate (labkit.calib.checks), on simulated units whose truth
is known: a healthy session passes with its end tests distributed as N(0, 1); a record holding
0.5 s of the next orientation is refused for motion; a unit noisier than its figures is warned
about, then refused; the table's telemetry moving inside a record refuses it."""
from __future__ import annotations

from dataclasses import replace
from types import SimpleNamespace

import numpy as np
import pytest

from labkit.calib.checks import REFUSE_Z, WARN_Z, check_records, summary_lines
from labkit.calib.full_run import default_noise
from labkit.sim.imu_errors import ImuErrorModel
from tests.fullmodel_cases import unit

NOISE = default_noise()                # the units entry's defaults: the simulator's own figures


@pytest.fixture(scope="module")
def healthy():
    """Three units of the 22-record design (statics, tilts, rates), data-sheet noise."""
    return [unit(ImuErrorModel(), seed=s) for s in (1, 2, 3)]


def test_a_healthy_session_passes_and_its_end_tests_are_standard_normal(healthy):
    z, ratios = [], []
    for u in healthy:
        checks = check_records(u.data, NOISE)
        assert [c.verdict for c in checks] == ["ok"] * len(checks), summary_lines(checks)
        z.append(np.concatenate([c.ends_z.ravel() for c in checks]))
        ratios.append(np.concatenate([c.density_ratio for c in checks]))
    z = np.concatenate(z)
    # 3 x 22 x 12 = 792 z-scores: their std has a sampling sd of 1/sqrt(2 x 792) = 0.025, and
    # the sigma they are scaled by must hold to about 15 % for 0.85..1.15 (6 sd)
    assert 0.85 < z.std() < 1.15 and abs(z.mean()) < 0.15
    # the measured white density of the data-sheet unit, over 10 s records (9 block differences
    # each, chi-square(9) / 9: sd 0.47 in PSD, 0.24 in density): about 1
    r = np.concatenate(ratios)
    assert 0.85 < np.median(r) < 1.15


def _extend(data, i: int, by_s: float):
    segs = sorted(data.segments, key=lambda s: s.t_start_s)
    segs[i] = replace(segs[i], t_end_s=segs[i].t_end_s + by_s)
    return replace(data, segments=segs)


@pytest.mark.parametrize("record", [0, 3, 12])
def test_a_record_holding_the_next_motion_is_refused_for_motion(healthy, record):
    """Its end made 0.5 s later: the record now holds the start of the next one (another
    orientation, or another outer rate)."""
    data = _extend(healthy[0].data, record, 0.5)
    checks = check_records(data, NOISE)
    bad = [c for c in checks if c.verdict != "ok"]
    assert [c.label for c in bad] == [f"seg{record}"]
    assert bad[0].verdict == "refused"
    assert np.abs(bad[0].ends_z[1]).max() > REFUSE_Z
    # refused for the motion itself (the noise the motion adds would refuse it too)
    assert any(r.startswith("motion: the last 10 % of the record") and "timed wrong" in r
               for r in bad[0].reasons)


FACES = [(0, 0, 0), (0, 90, 0), (0, -90, 0), (0, 0, 90), (0, 0, -90), (0, 0, 180)]


def test_a_unit_noisier_than_its_figures_is_warned_about_then_refused():
    """40 s records: 39 block differences each, so a measured density is the true one to 11 %
    (1 sd): at 3x the figures it lies above 2 and below 5 with certainty."""
    noisy = unit(replace(ImuErrorModel(), arw_deg_rthr=4.5 * 3.0), seed=4, dwell_s=40.0,
                 orientations=FACES)
    checks = check_records(noisy.data, NOISE)
    # density ratio 3 on the gyros: above the warning (2), below the refusal (5), every record
    assert {c.verdict for c in checks} == {"warning"}
    assert all("noise: gyro" in c.reasons[0] for c in checks)
    # the end tests measure against the session's own noise then: no motion is claimed
    assert max(np.abs(c.ends_z).max() for c in checks) < WARN_Z
    louder = unit(replace(ImuErrorModel(), arw_deg_rthr=4.5 * 8.0), seed=4, dwell_s=40.0,
                  orientations=FACES)
    assert {c.verdict for c in check_records(louder.data, NOISE)} == {"refused"}


def test_the_table_telemetry_moving_inside_a_record_refuses_it(healthy):
    data = healthy[0].data
    seg = sorted(data.segments, key=lambda s: s.t_start_s)[1]
    t = np.arange(seg.t_start_s, seg.t_end_s, 0.1)
    pos = np.zeros((t.size, 3))
    pos[:, 1] = seg.attitude_deg[1]
    pos[:, 2] = seg.attitude_deg[0]
    pos[:, 0] = seg.attitude_deg[2]
    rate = np.zeros((t.size, 3))
    rate[-3:, 1] = 20.0                        # the middle axis starts its next move
    telemetry = SimpleNamespace(t_s=t, position_deg=pos, rate_dps=rate)
    checks = check_records(data, NOISE, telemetry)
    c = next(c for c in checks if c.label == seg.label)
    assert c.verdict == "refused" and "telemetry shows it moving" in c.table_motion
    assert "middle +20" in c.table_motion
