"""Station files: the built-in LABSIM station, lab files, and errors that name file:line:field."""
from __future__ import annotations

import math
try:
    import tomllib
except ModuleNotFoundError:          # Python 3.10
    import tomli as tomllib
from importlib import resources
from pathlib import Path

import pytest

from labkit.core.errors import ConfigError
from labkit.core.axes import AXES
from labkit.core.station import (Station, default_station, load_station, load_station_text,
                            station_report)

ROOT = Path(__file__).resolve().parents[1]
MARK = "#<-"


def marked_line(text: str) -> int:
    hits = [i + 1 for i, line in enumerate(text.splitlines()) if MARK in line]
    assert len(hits) == 1
    return hits[0]


# ------------------------------------------------------------------------------ the default

def test_default_station_is_labsim_with_both_simulators():
    st = default_station()
    assert st.is_simulated_imu and st.is_simulated_table
    assert st.source_path is None and "LABSIM" in st.source_text
    assert (st.site.latitude_deg, st.site.longitude_deg, st.site.height_m) == \
        (-23.21132308, -45.85917610, 641.2032368)
    assert st.imu.baudrate == 38400 and (st.imu.bytesize, st.imu.parity, st.imu.stopbits) == (8, "N", 1)


@pytest.mark.parametrize("axis, rate_dps, accel_rps2, number", [
    ("outer", 500.0, 4.8, 1), ("middle", 750.0, 6.4, 2), ("inner", 1000.0, 15.0, 3)])
def test_default_axes_are_the_53m2b(axis, rate_dps, accel_rps2, number):
    a = default_station().axis(axis)
    assert a.number == number and a.max_rate_dps == rate_dps
    assert a.max_accel_dps2 == pytest.approx(math.degrees(accel_rps2), abs=1e-3)
    assert a.position_min_deg is None and a.position_max_deg is None


def test_default_file_matches_the_code_defaults():
    # A key a lab file leaves at its documented default means what the shipped file says.
    assert Station().model_dump() == default_station().model_dump()


def test_load_station_none_is_the_default():
    assert load_station(None).model_dump() == default_station().model_dump()


def test_default_station_is_package_data():
    files = resources.files("labkit").joinpath("data")
    assert files.joinpath("default_station.yaml").is_file()
    cfg = tomllib.loads((ROOT / "pyproject.toml").read_text())
    assert "data/*.yaml" in cfg["tool"]["setuptools"]["package-data"]["labkit"]


def test_snapshot_loads_back_identical():
    lab = load_station_text("imu:\n  port: /dev/ttyUSB0\n  expected_serial: 4242\n"
                            "  units:\n    4242: {rate_range_dps: 300.0}\n"
                            "table:\n  resource: GPIB0::1::INSTR\n  framing: gpib\n")
    again = load_station_text(lab.snapshot_yaml(), "snap.yaml")
    assert again.model_dump() == lab.model_dump()
    assert again.imu.units[4242].rate_range_dps == 300.0


def test_world_site_and_misalignment():
    from labkit.core.site import LABSIM
    st = load_station_text("mounting:\n  misalignment_deg: {x: 0.1, y: -0.2, z: 0.0}\n")
    assert default_station().world_site() == LABSIM
    assert st.misalignment_rad() == pytest.approx((math.radians(0.1), math.radians(-0.2), 0.0))


# ------------------------------------------------------------------------------ lab files

LAB = """\
site: {name: LAB2, latitude_deg: 10.5, longitude_deg: 20.25, height_m: 5}
imu:
  port: rfc2217://127.0.0.1:4001
  expected_serial: 12345
  units:
    12345: {rate_range_dps: 100.0, divisor: 32767.0}
    default: {rate_range_dps: 200.0}
table:
  resource: TCPIP0::10.0.0.2::9878::SOCKET
  axes:
    outer: {number: 3, max_rate_dps: 100, max_accel_dps2: 50}
    middle: {number: 2, max_rate_dps: 90, max_accel_dps2: 40, position_min_deg: -90, position_max_deg: 90}
    inner: {number: 1, max_rate_dps: 80, max_accel_dps2: 30}
"""


@pytest.fixture
def lab(tmp_path):
    path = tmp_path / "lab.yaml"
    path.write_text(LAB)
    return load_station(str(path)), path


def test_lab_file_overrides_and_keeps_defaults(lab):
    st, path = lab
    assert st.source_path == str(path) and st.source_text == LAB
    assert not st.is_simulated_imu and not st.is_simulated_table
    assert st.site.name == "LAB2" and st.site.latitude_deg == 10.5
    assert st.imu.baudrate == 38400 and st.table.framing == "tcp"
    assert st.mounting.imu_axes_at_zero.x == "N"


def test_imu_unit_by_serial(lab):
    st, _ = lab
    own, other, anyone = st.imu_unit(12345), st.imu_unit(999), st.imu_unit(None)
    assert (own.rate_range_dps, own.divisor) == (100.0, 32767.0)
    assert other.rate_range_dps == 200.0 and other.divisor == 32768.0
    assert anyone == other
    assert own.rate_dps_per_count == pytest.approx(100.0 * 1.5 / 32767.0)


def test_axis_configs_follow_the_file(lab):
    st, _ = lab
    cfg = st.axis_configs()
    assert list(cfg) == list(AXES)
    assert [cfg[a].number for a in AXES] == [3, 2, 1]
    assert (cfg["middle"].position_min_deg, cfg["middle"].position_max_deg) == (-90, 90)
    assert cfg["inner"].max_accel_dps2 == 30


def test_station_report_names_what_matters(lab):
    st, path = lab
    text = station_report(st)
    for needle in (str(path), "LAB2", "rfc2217://127.0.0.1:4001", "12345",
                   "TCPIP0::10.0.0.2::9878::SOCKET", "axis 3", "-90 .. 90 deg", "continuous"):
        assert needle in text, needle
    assert "simulator" not in text
    assert "simulator" in station_report(default_station())


def test_missing_station_file(tmp_path):
    with pytest.raises(ConfigError) as e:
        load_station(str(tmp_path / "absent.yaml"))
    assert "absent.yaml" in str(e.value)


# ------------------------------------------------------------------------------ bad files

BAD_STATIONS = [
    ("sight: {name: X}  #<-\n", "sight", "did you mean 'site'"),
    ("site:\n  latitude_deg: 95  #<-\n", "site.latitude_deg", "90"),
    ("site:\n  name: X\n  height_m: .nan  #<-\n", "site.height_m", "finite"),
    ("site:\n  longitude_deg: east  #<-\n", "site.longitude_deg", "number"),
    ("imu:\n  baudrate: 38401  #<-\n", "imu.baudrate", "38400"),
    ("imu:\n  port: 5  #<-\n", "imu.port", "text"),
    ("imu:\n  port: ''  #<-\n", "imu.port", "at least 1"),
    ("imu:\n  parity: X  #<-\n", "imu.parity", "'N'"),
    ("imu:\n  timeout_s: -1  #<-\n", "imu.timeout_s", "greater than 0"),
    ("imu:\n  expected_serial: abc  #<-\n", "imu.expected_serial", "whole number"),
    ("imu:\n  units:\n    default: {rate_rang_dps: 200}  #<-\n", "imu.units.default.rate_rang_dps",
     "did you mean 'rate_range_dps'"),
    ("imu:\n  units:\n    12345:\n      divisor: -1  #<-\n", "imu.units.12345.divisor", "greater than 0"),
    ("imu:\n  units:\n    someone: {}  #<-\n", "imu.units.someone", "serial number or 'default'"),
    ("imu:\n  units:\n    default:\n      g_mps2: .inf  #<-\n", "imu.units.default.g_mps2", "finite"),
    ("table:\n  framing: serial  #<-\n", "table.framing", "'tcp'"),
    ("table:\n  resource: 192.168.0.1  #<-\n", "table.resource", "VISA"),
    ("table:\n  resource: GPIB0::1::INSTR\n  framing: tcp  #<-\n", "table.framing", "gpib"),
    ("table:  #<-\n  resource: GPIB0::1::INSTR\n", "table.framing", "gpib"),
    ("table:\n  axes:\n    outer: {number: 1, max_rate_dps: 0, max_accel_dps2: 100}  #<-\n",
     "table.axes.outer.max_rate_dps", "greater than 0"),
    ("table:\n  axes:\n    inner:  #<-\n      number: 3\n", "table.axes.inner.max_rate_dps", "missing"),
    ("table:\n  axes:\n    middle:  #<-\n      number: 2\n      max_rate_dps: 10\n      max_accel_dps2: 10\n"
     "      position_min_deg: -10\n", "table.axes.middle.position_max_deg", "both"),
    ("table:\n  axes:\n    middle:\n      number: 2\n      max_rate_dps: 10\n      max_accel_dps2: 10\n"
     "      position_min_deg: 10\n      position_max_deg: -10  #<-\n",
     "table.axes.middle.position_max_deg", "below"),
    ("table:\n  axes:\n    middle: {number: 1, max_rate_dps: 10, max_accel_dps2: 10}  #<-\n",
     "table.axes.middle", "already the outer axis"),
    ("table:\n  axes:\n    outer: {number: 1, max_rate_dps: 10, max_accel_dps2: 10, brake: 1}  #<-\n",
     "table.axes.outer.brake", "unknown key"),
    ("mounting:\n  imu_axes_at_zero: {x: N, y: E, z: U}  #<-\n", "mounting.imu_axes_at_zero.z",
     "right-handed"),
    ("mounting:\n  misalignment_deg: {x: 45}  #<-\n", "mounting.misalignment_deg.x", "10"),
    ("mounting:\n  angle_convention: left  #<-\n", "mounting.angle_convention", "yaw_pitch_roll"),
    ("site: {name: X\nimu: {}  #<-\n", "", "syntax"),
    ("imu:\n  port: sim\n  port: /dev/ttyS0  #<-\n", "imu.port", "given twice"),
    ("- site  #<-\n", "", "mapping"),
]


@pytest.mark.parametrize("text, field, message", BAD_STATIONS)
def test_bad_station_points_at_file_line_field(tmp_path, text, field, message):
    path = tmp_path / "station.yaml"
    path.write_text(text)
    with pytest.raises(ConfigError) as e:
        load_station(str(path))
    err = e.value
    assert (err.file, err.line, err.field) == (str(path), marked_line(text), field), str(err)
    assert message in err.message, str(err)


def test_empty_station_file(tmp_path):
    path = tmp_path / "station.yaml"
    path.write_text("# nothing yet\n")
    with pytest.raises(ConfigError, match="empty"):
        load_station(str(path))


# ------------------------------------------------------------------------------ explicit stations

def _write(tmp_path, text):
    path = tmp_path / "lab.yaml"
    path.write_text(text)
    return path


def test_a_station_missing_its_latitude_is_refused_at_its_line(tmp_path):
    text = LAB.replace("site: {name: LAB2, latitude_deg: 10.5, longitude_deg: 20.25, height_m: 5}",
                       "site:  #<-\n  name: MYLAB\n  longitude_deg: 11.5\n  height_m: 5")
    with pytest.raises(ConfigError) as e:
        load_station(str(_write(tmp_path, text)))
    err = e.value
    assert (err.line, err.field) == (marked_line(text), "site.latitude_deg"), str(err)
    assert "not stated" in err.message and "base: builtin" in err.message
    assert str(err).startswith(f"{tmp_path / 'lab.yaml'}:{marked_line(text)}: site.latitude_deg: ")


@pytest.mark.parametrize("drop, field", [
    ("  port: rfc2217://127.0.0.1:4001\n", "imu.port"),
    ("  resource: TCPIP0::10.0.0.2::9878::SOCKET\n", "table.resource"),
    ("    middle: {number: 2, max_rate_dps: 90, max_accel_dps2: 40, position_min_deg: -90, "
     "position_max_deg: 90}\n", "table.axes.middle"),
])
def test_a_station_must_state_its_ports_and_every_axis(tmp_path, drop, field):
    assert drop in LAB
    text = LAB.replace(drop, "")
    with pytest.raises(ConfigError) as e:
        load_station(str(_write(tmp_path, text)))
    assert e.value.field == field and "not stated" in e.value.message, str(e.value)
    parent = field.rsplit(".", 1)[0].split(".")[-1] + ":"
    line = next(i + 1 for i, ln in enumerate(text.splitlines()) if ln.strip().startswith(parent))
    assert e.value.line == line


def test_the_issue_s_partial_site_is_refused_and_lists_all_it_lacks(tmp_path):
    with pytest.raises(ConfigError) as e:
        load_station(str(_write(tmp_path, "site: {name: MYLAB, longitude_deg: 11.5}\n")))
    err = e.value
    assert (err.line, err.field) == (1, "site.latitude_deg")
    for other in ("site.height_m", "imu.port", "table.resource", "table.axes.outer"):
        assert other in err.message


def test_a_gps_section_states_its_port(tmp_path):
    with pytest.raises(ConfigError) as e:
        load_station(str(_write(tmp_path, LAB + "gps:\n  kind: nmea\n")))
    assert (e.value.field, e.value.line) == ("gps.port", len(LAB.splitlines()) + 1)


def test_base_builtin_inherits_and_station_check_lists_each_value(tmp_path):
    path = _write(tmp_path, "base: builtin\nsite: {name: MYLAB, longitude_deg: 11.5}\n"
                            "imu: {port: sim}\n")
    st = load_station(str(path))
    assert st.site.name == "MYLAB" and st.site.longitude_deg == 11.5
    assert st.site.latitude_deg == default_station().site.latitude_deg     # taken, and said
    text = station_report(st)
    inherited = text.split("inherited from the built-in station (base: builtin)", 1)[1]
    for value in ("site.latitude_deg -23.21132308", "site.height_m 641.2032368",
                  "table.resource sim", "table.axes.inner.max_rate_dps 1000",
                  "mounting.imu_axes_at_zero.x N"):
        assert f"\n  {value}\n" in inherited, value
    # what the file states is not listed as taken
    for stated in ("site.name", "site.longitude_deg", "imu.port"):
        assert f"\n  {stated} " not in inherited, stated
    # the session's snapshot says which values were taken, and loads back the same
    snap = st.snapshot_yaml()
    assert "# inherited from the built-in station (base: builtin): site.latitude_deg, " in snap
    assert load_station_text(snap, "snap.yaml").model_dump() == st.model_dump()


def test_a_complete_file_inherits_nothing_and_lists_its_defaults(lab):
    st, _ = lab
    text = station_report(st)
    assert "inherited from the built-in station: nothing" in text
    assert "\ndefaults (not in the file; docs/station.md):\n  imu: baudrate 38400, " in text
    units = next(ln for ln in text.splitlines() if ln.startswith("  imu.units.12345: "))
    assert "full_scale_factor 1.5" in units          # a units entry's unstated constants too


def test_base_takes_one_value_only(tmp_path):
    with pytest.raises(ConfigError) as e:
        load_station(str(_write(tmp_path, "base: labsim\n" + LAB)))
    assert (e.value.line, e.value.field) == (1, "base") and "'builtin'" in e.value.message


def test_a_snapshot_is_read_as_written_but_station_text_can_be_held_to_the_rules():
    partial = "imu:\n  port: sim\n"
    assert load_station_text(partial).site.name == "LABSIM"       # a snapshot: labkit wrote it
    with pytest.raises(ConfigError, match="site.name: not stated"):
        load_station_text(partial, "lab.yaml", explicit=True)


def test_base_builtin_never_completes_an_axis_the_file_gives(tmp_path):
    path = _write(tmp_path, "base: builtin\ntable:\n  axes:\n    outer: {number: 1, "
                            "max_rate_dps: 5.0}  #<-\n")
    with pytest.raises(ConfigError) as e:
        load_station(str(path))
    assert (e.value.line, e.value.field) == (marked_line(path.read_text()),
                                             "table.axes.outer.max_accel_dps2"), str(e.value)
    # an axis left out entirely is the built-in's, and said so
    st = load_station(str(_write(tmp_path, "base: builtin\ntable:\n  axes:\n    outer: "
                                           "{number: 1, max_rate_dps: 5.0, max_accel_dps2: 5.0}\n")))
    assert st.axis("outer").max_accel_dps2 == 5.0 and st.axis("inner").max_accel_dps2 == 859.437
    inherited = station_report(st).split("(base: builtin)", 1)[1]
    assert "\n  table.axes.inner.max_accel_dps2 859.437\n" in inherited
    assert "table.axes.outer." not in inherited
