"""`orient:` names where IMU axes point; the plan turns it into table angles. Expected lines are
written out by hand from the station's convention (x North, y East, z Down at table zero; outer
about Down, middle about the outer frame's y, inner about the middle frame's x)."""
import pytest

from labkit.core.errors import ConfigError
from labkit.core.station import default_station
from labkit.procedure.plan import compile_plan_text
from labkit.procedure.steps import MoveStep

STATION = default_station()


def moves(*orients):
    text = "name: o\nsteps:\n  - servo: on\n" + "".join(f"  - orient: {o}\n" for o in orients) \
        + "  - servo: off\n"
    return [s for s in compile_plan_text(text, STATION).steps if isinstance(s, MoveStep)]


@pytest.mark.parametrize("orient, line", [
    ("{x: up}", ":Dem:Pos 1,0;Pos 2,90;Pos 3,0;:Mode:Pos 1;Pos 2;Pos 3"),
    ("{x: down}", ":Dem:Pos 1,0;Pos 2,-90;Pos 3,0;:Mode:Pos 1;Pos 2;Pos 3"),
    ("{y: up}", ":Dem:Pos 1,0;Pos 2,0;Pos 3,-90;:Mode:Pos 1;Pos 2;Pos 3"),
    ("{z: up}", ":Dem:Pos 1,0;Pos 2,0;Pos 3,180;:Mode:Pos 1;Pos 2;Pos 3"),
    ("{x: south}", ":Dem:Pos 1,180;Pos 2,0;Pos 3,0;:Mode:Pos 1;Pos 2;Pos 3"),
    ("{x: east, z: down}", ":Dem:Pos 1,90;Pos 2,0;Pos 3,0;:Mode:Pos 1;Pos 2;Pos 3"),
])
def test_orient_sends_the_angles_that_point_the_axis(orient, line):
    (move,) = moves(orient)
    assert move.acl == (line,)
    assert move.description.startswith("orient ")


def test_orient_and_position_are_the_same_move():
    text = ("name: p\nsteps:\n  - servo: on\n  - position: {outer_deg: 0, middle_deg: 90, "
            "inner_deg: 0}\n  - servo: off\n")
    (pos,) = [s for s in compile_plan_text(text, STATION).steps if isinstance(s, MoveStep)]
    (ori,) = moves("{x: up}")
    assert pos.acl == ori.acl and pos.expected_s == ori.expected_s


@pytest.mark.parametrize("orient, field, words", [
    ("{x: up, y: up}", "steps[1].orient.y", "perpendicular"),
    ("{x: sideways}", "steps[1].orient.x", "'north'"),
    ("{}", "steps[1].orient", "at least one IMU axis"),
    ("{x: up, y: north, z: up}", "steps[1].orient.z", "right-handed"),
])
def test_an_impossible_orientation_names_its_line_and_field(orient, field, words):
    with pytest.raises(ConfigError) as e:
        moves(orient)
    msg = str(e.value)
    assert ":5:" not in msg and ":4:" in msg and field in msg and words in msg
