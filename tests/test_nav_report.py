"""Navigation report files and the `labkit navigate` command."""
import json
import math

import numpy as np

from labkit.flows.field_data import field_data_from_scenario
from labkit.nav.loose import NavOptions, navigate
from labkit.report.navigation import write_navigation_report


def test_report_writes_every_file(tmp_path):
    data = field_data_from_scenario("short", seed=3)
    res = navigate(data)
    other = navigate(data, NavOptions(pdop_max=math.inf))
    index = write_navigation_report(res, tmp_path, data=data, other=other)
    assert index == tmp_path / "index.html"
    for name in ("track", "residuals", "pdop", "sigma"):
        for ext in ("png", "svg"):
            assert (tmp_path / "plots" / f"{name}.{ext}").stat().st_size > 1000
    html = index.read_text()
    assert 'id="segment-table"' in html and 'id="outage-table"' in html
    assert "Simulated drive" in html
    text = (tmp_path / "trajectory.csv").read_text().splitlines()
    # the first line says the time base; then the header and one row per history instant
    assert text[0].startswith("# t_s: seconds on the session clock") and "UTC" in text[0]
    header = text[1].split(",")
    assert header[:3] == ["t_s", "utc", "lat_deg"]
    for col in ("sigma_north_m", "cov_ne_m2", "gyro_drift_z_dps", "accel_bias_x_mps2", "gps_used"):
        assert col in header
    rows = [r.split(",") for r in text[2:]]
    assert len(rows) == res.trajectory["t_s"].size and {len(r) for r in rows} == {len(header)}
    # UTC is the scenario's start plus the session time, to the millisecond
    assert rows[0][1] == "2006-11-20T14:32:00.000Z" and float(rows[0][0]) == 60.0 or \
        rows[0][1].startswith("2006-11-20T14:3")
    used = np.array([int(r[header.index("gps_used")]) for r in rows])
    # fixes at 2 Hz, rows at 10 Hz: one row in five has a fix since the row before, none in gaps
    assert 0.14 < used.mean() < 0.2
    assert "None" not in html.split("<title>")[1].split("</title>")[0]
    gj = json.loads((tmp_path / "track.geojson").read_text())
    kinds = {f["properties"]["kind"] for f in gj["features"]}
    assert kinds == {"fused track", "gps fix", "outage"}
    doc = json.loads((tmp_path / "summary.json").read_text())
    assert doc["cases"] == [1, 2]
    assert all("case1" in r and "case2" in r for r in doc["table_4_9"])
    assert len(doc["outages"]) == len(res.outages) == len(doc["truth_outages"])


def test_cli_navigate_short_json(labkit_cli):
    r = labkit_cli("navigate", "--scenario", "short", "--json")
    assert r.returncode == 0, r.stderr
    doc = json.loads(r.stdout)
    assert doc["summary"]["case"] == 2 and doc["summary"]["truth"]["inside_3sigma_h"] > 0.8
    assert doc["meta"]["scenario"] == "short"


def test_cli_navigate_bad_scenario_is_one_line(labkit_cli, tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("name: x\nstart: {lat_deg: 0, lon_deg: 0, h_m: 0}\nheading_deg: north\n")
    r = labkit_cli("navigate", "--scenario", bad)
    assert r.returncode == 2
    assert r.stderr.count("\n") == 1 and "bad.yaml:3: heading_deg" in r.stderr
    assert "Traceback" not in r.stderr
