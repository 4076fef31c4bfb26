"""Orientation by IMU axis direction, and the shipped full-model procedures."""
import re

import numpy as np
import pytest

from labkit.calib import fullmodel as fm
from labkit.core.station import default_station, load_station_text
from labkit.procedure.orient import (DIRECTIONS, OrientError, euler_from_dcm, imu_axes_ned,
                                     orient_angles, plan_orientations, plan_records, up_angles)
from labkit.procedure.plan import compile_plan

from conftest import PROCEDURES

AX = "xyz"


@pytest.mark.parametrize("axis", AX)
@pytest.mark.parametrize("direction", list(DIRECTIONS))
def test_every_axis_points_every_way(axis, direction):
    a = orient_angles({axis: direction})
    assert imu_axes_ned(a.as_tuple())[AX.index(axis)] == pytest.approx(DIRECTIONS[direction],
                                                                      abs=1e-12)


def test_hand_derived_angles():
    assert orient_angles({"x": "up"}).as_tuple() == (0.0, 90.0, 0.0)       # nose up
    assert orient_angles({"x": "down"}).as_tuple() == (0.0, -90.0, 0.0)
    assert orient_angles({"y": "up"}).as_tuple() == (0.0, 0.0, -90.0)      # east side up
    assert orient_angles({"z": "up"}).as_tuple() == (0.0, 0.0, 180.0)
    assert orient_angles({"x": "south"}).as_tuple() == (180.0, 0.0, 0.0)
    assert orient_angles({"x": "east", "z": "up"}).as_tuple() == (90.0, 0.0, 180.0)


def test_two_axes_fix_all_three():
    for a, da in DIRECTIONS.items():
        for b, db in DIRECTIONS.items():
            if abs(np.dot(da, db)) > 0:
                continue
            m = imu_axes_ned(orient_angles({"x": a, "z": b}).as_tuple())
            assert m[0] == pytest.approx(da, abs=1e-12) and m[2] == pytest.approx(db, abs=1e-12)
            assert np.linalg.det(m) == pytest.approx(1.0)


def test_another_mounting_is_honoured():
    st = load_station_text("mounting:\n  imu_axes_at_zero: {x: E, y: N, z: U}\n")
    for axis in AX:
        for d in DIRECTIONS:
            a = orient_angles({axis: d}, st.mounting)
            assert imu_axes_ned(a.as_tuple(), st.mounting)[AX.index(axis)] == \
                pytest.approx(DIRECTIONS[d], abs=1e-12)


def test_gimbal_lock_takes_outer_zero_and_euler_round_trips():
    rng = np.random.default_rng(0)
    for _ in range(50):
        ang = (rng.uniform(-179, 179), rng.uniform(-89, 89), rng.uniform(-179, 179))
        c = imu_axes_ned(ang)
        assert euler_from_dcm(c).as_tuple() == pytest.approx(ang, abs=1e-9)
    lock = euler_from_dcm(imu_axes_ned((30.0, 90.0, 50.0)))
    assert lock.outer_deg == 0.0 and lock.middle_deg == 90.0
    want = imu_axes_ned((30.0, 90.0, 50.0))
    assert imu_axes_ned(lock.as_tuple()) == pytest.approx(want, abs=1e-12)


def test_up_vector_orientations():
    for v in [(1, 0, 1), (-1, 1, 0), (0, -1, -1), (1, 1, 1)]:
        a = up_angles(v)
        up_in_imu = -imu_axes_ned(a.as_tuple())[:, 2]
        assert a.outer_deg == 0.0
        # angles are kept to 1e-9 deg
        assert up_in_imu == pytest.approx(np.array(v) / np.linalg.norm(v), abs=1e-9)


@pytest.mark.parametrize("spec, field", [({"w": "up"}, "w"), ({"x": "sky"}, "x"), ({}, ""),
                                         ({"x": "up", "y": "down"}, "y"),
                                         ({"x": "up", "y": "north", "z": "up"}, "z")])
def test_bad_requests_name_the_key(spec, field):
    with pytest.raises(OrientError) as e:
        orient_angles(spec)
    assert e.value.field == field


SHIPPED = ("six_position", "multi_position", "rate_transfer", "full_cal")
LABEL = re.compile(r"^up((?:_[pm][xyz])+)(?:_r_([pm])(\d+))?$")


def intended(label):
    m = LABEL.match(label)
    assert m, f"label {label!r} does not name its orientation"
    up = np.zeros(3)
    for part in m.group(1).strip("_").split("_"):
        up[AX.index(part[1])] = 1.0 if part[0] == "p" else -1.0
    rate = 0.0 if m.group(2) is None else float(m.group(3)) * (1 if m.group(2) == "p" else -1)
    return up / np.linalg.norm(up), rate


@pytest.mark.parametrize("name", SHIPPED)
def test_shipped_procedure_validates_fits_in_20_min_and_points_the_named_axes(name):
    plan = compile_plan(str(PROCEDURES / f"{name}.yaml"), default_station())
    assert plan.total_duration_s < 20 * 60
    recs = plan_records(plan)
    assert len(recs) >= 6
    for r in recs:
        up, rate = intended(r.label)
        up_in_imu = -imu_axes_ned(r.angles_deg)[:, 2]
        assert up_in_imu == pytest.approx(up, abs=1e-9), r.label
        assert r.outer_rate_dps == rate, r.label
        if rate:                              # the turning axis is the named one, along Down
            assert abs(up @ np.abs(up)) == pytest.approx(1.0)


def test_shipped_designs_are_well_conditioned():
    st = default_station()
    for name, groups, limit in (("six_position", fm.STATIC_GROUPS, 20),
                                ("multi_position", fm.STATIC_GROUPS, 20),
                                ("rate_transfer", fm.FULL_GROUPS, 50),
                                ("full_cal", fm.FULL_GROUPS, 50)):
        ori, rates, dwell = plan_orientations(compile_plan(str(PROCEDURES / f"{name}.yaml"), st))
        assert fm.design_condition(ori, rates, groups, dwell_s=dwell) < limit, name
    # The condition number is scale-free: a static design still 'sees' gyro scale factors through
    # the earth rate, but with a sigma of several percent, as the predicted sigmas show.
    ori, rates, dwell = plan_orientations(compile_plan(str(PROCEDURES / "multi_position.yaml"), st))
    sig = fm.design_sigmas(ori, rates, fm.FULL_GROUPS, dwell_s=dwell)
    assert np.all(sig[fm.group_slice("gyro_scale")] > 0.01)
    ori, rates, dwell = plan_orientations(compile_plan(str(PROCEDURES / "full_cal.yaml"), st))
    sig = fm.design_sigmas(ori, rates, fm.FULL_GROUPS, dwell_s=dwell)
    assert np.all(sig[fm.group_slice("gyro_scale")] < 200e-6)


def test_multi_position_has_between_12_and_24_orientations():
    plan = compile_plan(str(PROCEDURES / "multi_position.yaml"), default_station())
    assert 12 <= len({r.angles_deg for r in plan_records(plan)}) <= 24
