"""index.html from the report document (the same dict as summary.json), through jinja2.

The page is static: plain HTML and CSS, images referenced relatively, so it opens from disk."""
from __future__ import annotations

import math
import pathlib

import jinja2

from labkit.report.allan import TABLE_ROWS
from labkit.report.stats import AXES, TABLE_42_KEYS

TEMPLATES = pathlib.Path(__file__).with_name("templates")
STATE_HEADS = {"height_m": ("height", "m"), "v_n_mps": ("V<sub>N</sub>", "m/s"),
               "v_e_mps": ("V<sub>E</sub>", "m/s"), "v_d_mps": ("V<sub>D</sub>", "m/s"),
               "roll_deg": ("roll", "deg"), "pitch_deg": ("pitch", "deg"), "yaw_deg": ("yaw", "deg")}


def _ok(v) -> bool:
    return v is not None and isinstance(v, (int, float)) and math.isfinite(v)


def num(v, digits: int = 3) -> str:
    """Significant digits, a true minus sign, an em dash for missing values."""
    if not _ok(v):
        return "—"
    if v == 0:
        return "0"
    a = abs(v)
    if 1e-3 <= a < 1e5:
        decimals = max(0, digits - 1 - math.floor(math.log10(a)))
        text = f"{v:.{decimals}f}"
    else:
        text = f"{v:.{digits - 1}e}"
    return text.replace("-", "−")


def pm(v, sd) -> str:
    """value ± sigma, the value to the decimals of sigma's two significant digits."""
    if not _ok(v):
        return "—"
    if not _ok(sd) or sd <= 0:
        return num(v, 4)
    decimals = max(0, 1 - math.floor(math.log10(sd)))
    return f"{v:.{decimals}f} ± {sd:.{decimals}f}".replace("-", "−")


def pct(v, digits: int = 1) -> str:
    return "—" if not _ok(v) else f"{v:.{digits}f} %"


def times(v, k):
    """v x k, missing values staying missing (a unit change in the template)."""
    return v * k if _ok(v) and _ok(k) else None


def verdict_class(v) -> str:
    return {"pass": "pass", True: "pass", "fail": "fail", False: "fail",
            "outlier": "fail", "inconclusive": "warn", "excluded": "warn"}.get(v, "neutral")


def render_index(doc: dict, plot_prefix: str = "plots/") -> str:
    # finalize: a value the session does not have (an import's operator, serial) prints as a
    # dash, never as "None"
    env = jinja2.Environment(loader=jinja2.FileSystemLoader(str(TEMPLATES)),
                             autoescape=jinja2.select_autoescape(["html", "j2"]),
                             undefined=jinja2.StrictUndefined, trim_blocks=True, lstrip_blocks=True,
                             finalize=lambda v: "—" if v is None else v)
    env.filters.update(num=num, pm=pm, pct=pct, verdict=verdict_class, times=times)
    return env.get_template("index.html.j2").render(
        doc=doc, plot=plot_prefix, axes=AXES, table42=TABLE_42_KEYS, state_heads=STATE_HEADS,
        allan_rows=TABLE_ROWS)


# --- checking the page in a real browser ----------------------------------------------------
_CHECK_ID = "labkit-render-check"
_CHECK_SCRIPT = """<script>
window.addEventListener("load", function () {
  var imgs = Array.prototype.map.call(document.images, function (im) {
    return {src: im.getAttribute("src"), complete: im.complete,
            width: im.naturalWidth, height: im.naturalHeight};
  });
  var t = document.getElementById("summary-table");
  var out = {title: document.title, images: imgs,
             summary_rows: t ? t.tBodies[0].rows.length : -1,
             simulated_banner: !!document.getElementById("simulated-banner")};
  var pre = document.createElement("pre");
  pre.id = "%s";
  pre.textContent = JSON.stringify(out);
  document.body.appendChild(pre);
});
</script>
""" % _CHECK_ID
CHROMIUM_FLAGS = ("--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
                  "--disable-component-update", "--disable-sync", "--no-first-run",
                  "--hide-scrollbars", "--mute-audio")


def find_chromium() -> str | None:
    import shutil
    for name in ("chromium", "chromium-browser", "google-chrome", "chrome"):
        path = shutil.which(name)
        if path:
            return path
    return None


def _chromium(args: list, timeout_s: float):
    import subprocess
    import tempfile

    exe = find_chromium()
    if exe is None:
        raise FileNotFoundError("no chromium on PATH (Debian: apt-get install -y chromium)")
    with tempfile.TemporaryDirectory(prefix="labkit-chromium-") as profile:
        return subprocess.run([exe, *CHROMIUM_FLAGS, f"--user-data-dir={profile}", *args],
                              capture_output=True, text=True, timeout=timeout_s)


def browser_check(index_html, timeout_s: float = 60.0) -> dict:
    """Open the page in headless Chromium from disk and report what rendered: every <img> with
    its natural size (0 = broken), the summary table's row count, the simulated banner."""
    import html as _html
    import json
    import re

    index = pathlib.Path(index_html).resolve()
    probe = index.with_name("_render_check.html")   # beside the page: same relative images
    probe.write_text(index.read_text(encoding="utf-8").replace("</body>", _CHECK_SCRIPT + "</body>"),
                     encoding="utf-8")
    try:
        run = _chromium(["--virtual-time-budget=15000", "--dump-dom", probe.as_uri()], timeout_s)
    finally:
        probe.unlink(missing_ok=True)
    m = re.search(rf'<pre id="{_CHECK_ID}">(.*?)</pre>', run.stdout, re.S)
    if m is None:
        raise RuntimeError(f"the page's check did not run in chromium (exit {run.returncode}): "
                           f"{run.stderr[-2000:]}")
    return json.loads(_html.unescape(m.group(1)))


def screenshot(index_html, png_path, width_px: int = 1280, height_px: int = 2400,
               timeout_s: float = 60.0) -> str:
    """A PNG of the top of the page as Chromium draws it."""
    index = pathlib.Path(index_html).resolve()
    out = pathlib.Path(png_path).resolve()
    run = _chromium([f"--window-size={width_px},{height_px}", "--virtual-time-budget=15000",
                     f"--screenshot={out}", index.as_uri()], timeout_s)
    if not out.exists():
        raise RuntimeError(f"chromium wrote no screenshot (exit {run.returncode}): {run.stderr[-2000:]}")
    return str(out)
