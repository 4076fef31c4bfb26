"""The Earth model against values derived independently of it, the compiled kernels against the
Earth model, and numba's cache against edits of the Earth model.

The simulators and every filter use labkit.core.earth, so an error in it cancels in every
simulated test (the world and the filter agree on the wrong gravity) and shows only on hardware:
these tests compare it with published WGS-84 quantities instead.
"""
from __future__ import annotations

import ast
import math
import os
import pathlib
import shutil
import subprocess
import sys

import numpy as np
import pytest

from labkit.core import earth
from labkit.core.jitcache import tracked

ROOT = pathlib.Path(__file__).resolve().parents[1]

# WGS-84 defining and derived constants (NIMA TR8350.2, tables 3.1 and 3.3), typed in here from
# the standard, not taken from labkit.
WGS84_A_M = 6378137.0
WGS84_INV_F = 298.257223563
WGS84_GAMMA_E = 9.7803253359            # normal gravity at the equator, m/s^2
WGS84_K = 0.00193185265241              # Somigliana's constant
WGS84_E2 = 0.00669437999013
WGS84_M = 0.00344978650684              # omega^2 a^2 b / GM
SIDEREAL_DAY_S = 86164.0905

LATS_RAD = np.deg2rad(np.linspace(-90.0, 90.0, 181))


def somigliana_mps2(lat_rad):
    """Closed-form normal gravity on the ellipsoid (Somigliana)."""
    s2 = np.sin(lat_rad) ** 2
    return WGS84_GAMMA_E * (1.0 + WGS84_K * s2) / np.sqrt(1.0 - WGS84_E2 * s2)


def free_air_mps2(lat_rad, h_m):
    """Normal gravity change with height above the ellipsoid, WGS-84 second-order form."""
    s2 = np.sin(lat_rad) ** 2
    f = 1.0 / WGS84_INV_F
    return somigliana_mps2(lat_rad) * (-2.0 / WGS84_A_M * (1.0 + f + WGS84_M - 2.0 * f * s2) * h_m
                                       + 3.0 * h_m ** 2 / WGS84_A_M ** 2)


def test_gravity_on_the_ellipsoid_is_somigliana_s():
    # The thesis's series form (appendix B) truncates Somigliana's closed form after the
    # sin^2(2 phi) term: the two differ by 2.11e-6 m/s^2 at most over all latitudes (worked out
    # on the 1-degree grid: 1.66e-6 at the equator, 2.11e-6 at 45 deg, 1.27e-6 at the poles).
    # 3e-6 m/s^2 (0.3 micro-g) holds that with room; a wrong equatorial value or coefficient
    # (9.80665, the standard gravity, is 0.026 m/s^2 off) is 10^4 times beyond it.
    g = earth.gravity_mps2(LATS_RAD, 0.0)
    assert np.max(np.abs(g - somigliana_mps2(LATS_RAD))) < 3e-6
    assert earth.gravity_mps2(0.0, 0.0) == pytest.approx(WGS84_GAMMA_E, abs=3e-6)


@pytest.mark.parametrize("h_m", [100.0, 1000.0])
def test_gravity_falls_with_height_as_the_wgs84_free_air_gradient(h_m):
    # Below 1 km the series' height terms and the WGS-84 second-order form differ by at most
    # 6.6e-7 m/s^2 (at the equator, 1000 m), 0.2 % of the 3.09e-3 m/s^2 change: 1e-6 bounds it.
    d = earth.gravity_mps2(LATS_RAD, h_m) - earth.gravity_mps2(LATS_RAD, 0.0)
    assert np.max(np.abs(d - free_air_mps2(LATS_RAD, h_m))) < 1e-6 * h_m / 1000.0 + 1e-9


def test_earth_rate_is_one_turn_per_sidereal_day():
    # The thesis's 7.2921115e-5 and WGS-84's 7.292115e-5 both sit within 4.4e-11 rad/s
    # (0.0091 deg/h, 1/500 of the gyros' 4.5 deg/sqrt(h) ARW over an hour) of 2 pi per sidereal
    # day; 1e-10 rad/s bounds them and catches any digit error.
    assert abs(earth.OMEGA_IE_RPS - 2.0 * math.pi / SIDEREAL_DAY_S) < 1e-10
    w = earth.earth_rate_ned_rps(np.deg2rad(30.0))
    assert w == pytest.approx([earth.OMEGA_IE_RPS * math.cos(math.pi / 6), 0.0,
                               -earth.OMEGA_IE_RPS * 0.5], abs=1e-18)


def test_ellipsoid_constants_and_radii():
    assert earth.A_M == WGS84_A_M and 1.0 / earth.F == pytest.approx(WGS84_INV_F, rel=1e-15)
    assert earth.E2 == pytest.approx(WGS84_E2, rel=1e-11)
    # meridian radius b^2/a at the equator, a^2/b at the pole; prime vertical a, then a^2/b
    b = WGS84_A_M * (1.0 - 1.0 / WGS84_INV_F)
    r_m, r_n = earth.radii_m(np.array([0.0, math.pi / 2]))
    assert r_m == pytest.approx([b * b / WGS84_A_M, WGS84_A_M ** 2 / b], rel=1e-12)
    assert r_n == pytest.approx([WGS84_A_M, WGS84_A_M ** 2 / b], rel=1e-12)


def test_the_compiled_kernels_hold_the_earth_model_s_values():
    """What the filters' compiled code computes against labkit.core.earth at run time: a stale
    compiled copy of an edited constant or formula fails here."""
    from labkit.nav import kernels, loose_kernels

    for lat in np.deg2rad([-89.0, -23.2, 0.0, 23.2, 45.0, 89.0]):
        for h in (0.0, 812.0, 9000.0):
            g, r_m, r_n, om = kernels.earth_terms(lat, h)
            assert g == pytest.approx(earth.gravity_mps2(lat, h), rel=1e-15)
            assert (r_m, r_n) == pytest.approx(earth.radii_m(lat), rel=1e-15)
            assert om == earth.OMEGA_IE_RPS
            assert loose_kernels._radii(lat) == pytest.approx(earth.radii_m(lat), rel=1e-15)


def test_the_compiled_mechanization_at_rest_feels_the_earth_model_s_gravity():
    """At rest, level, north-pointing, measuring exactly -g on z: the velocity derivative is
    zero only if the kernel's gravity is the Python gravity (a 1e-6 m/s^2 slip shows)."""
    from labkit.nav import kernels

    lat, h = np.deg2rad(-23.2), 650.0
    x = np.zeros(15)
    x[0], x[2] = lat, h
    g = earth.gravity_mps2(lat, h)
    w_ie = earth.earth_rate_ned_rps(lat)          # the body frame is NED here
    d = kernels.nav_derivative(x, w_ie, np.array([0.0, 0.0, -g]))
    assert np.all(np.abs(d[3:6]) < 1e-12)
    assert np.all(np.abs(d[6:9]) < 1e-17)          # sincos vs numpy: an ulp of Omega


def _labkit_imports(path: pathlib.Path) -> set[str]:
    mods = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("labkit"):
            for a in node.names:
                full = f"{node.module}.{a.name}"
                mods.add(full if (ROOT / (full.replace(".", "/") + ".py")).exists()
                         else node.module)
        elif isinstance(node, ast.Import):
            mods.update(a.name for a in node.names if a.name.startswith("labkit"))
    return mods


def test_every_compiled_module_keys_its_cache_on_what_it_imports():
    """A module with compiled code lists every labkit module it imports among the files its
    cache is keyed on (and, transitively, what those are keyed on); jitcache itself only
    renames."""
    import labkit.instruments.imu400_frame  # noqa: F401
    import labkit.nav.loose_kernels  # noqa: F401
    import labkit.report.allan_long  # noqa: F401

    compiled = [p for p in (ROOT / "labkit").rglob("*.py")
                if "njit" in p.read_text() and p.name != "jitcache.py"]
    table = tracked()
    assert {os.path.abspath(p) for p in compiled} <= set(table), "a compiled module without tracking"
    for mod, files in table.items():
        needed = set()
        for m in _labkit_imports(pathlib.Path(mod)) - {"labkit.core.jitcache"}:
            f = os.path.abspath(ROOT / (m.replace(".", "/") + ".py"))
            needed.add(f)
            needed.update(table.get(f, ()))
        assert needed <= set(files), (mod, sorted(needed - set(files)))


# --- the cache follows the source ----------------------------------------------------------

_PROBE = """
import json
from labkit.nav import kernels
g = kernels.earth_terms(0.7, 0.0)[0]
st = kernels.earth_terms.stats
print(json.dumps({"g": g, "hits": sum(st.cache_hits.values()), "misses": sum(st.cache_misses.values())}))
"""


def _probe(tree: pathlib.Path, cache: pathlib.Path) -> dict:
    import json

    env = {**os.environ, "PYTHONPATH": str(tree), "NUMBA_CACHE_DIR": str(cache)}
    out = subprocess.run([sys.executable, "-c", _PROBE], capture_output=True, text=True, env=env,
                         timeout=120, cwd=tree)
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout.strip().splitlines()[-1])


@pytest.mark.e2e      # compiles the kernels in subprocesses with empty caches: a minute when loaded
def test_an_edit_of_the_earth_model_reaches_the_cached_kernels(tmp_path):
    """Measured, not assumed: a copy of the package with one cache directory; the second run
    loads from the cache, an edit of G0 in earth.py compiles afresh with the new value, and
    the original source finds its entry again."""
    tree = tmp_path / "tree"
    shutil.copytree(ROOT / "labkit", tree / "labkit",
                    ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
    cache = tmp_path / "numba-cache"
    first = _probe(tree, cache)
    again = _probe(tree, cache)
    assert (first["misses"], again["hits"], again["misses"]) == (1, 1, 0)
    assert again["g"] == first["g"] == pytest.approx(earth.gravity_mps2(0.7, 0.0), rel=1e-15)
    src = tree / "labkit" / "core" / "earth.py"
    text = src.read_text()
    line = f"G0_MPS2 = {earth.G0_MPS2!r}"
    assert text.count(line) == 1
    src.write_text(text.replace(line, "G0_MPS2 = 9.80665"))
    edited = _probe(tree, cache)
    assert edited["misses"] == 1 and edited["hits"] == 0
    assert edited["g"] == pytest.approx(first["g"] * 9.80665 / earth.G0_MPS2, rel=1e-12)
    src.write_text(text)
    back = _probe(tree, cache)
    assert back["hits"] == 1 and back["g"] == first["g"]
