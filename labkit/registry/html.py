"""index.html of a unit's history (jinja2), from the history document; static, opens from disk."""
from __future__ import annotations

import pathlib

import jinja2

from labkit.report.html import num, pm, verdict_class

TEMPLATES = pathlib.Path(__file__).with_name("templates")


def render_history(doc: dict, plot_prefix: str = "plots/") -> str:
    env = jinja2.Environment(loader=jinja2.FileSystemLoader(str(TEMPLATES)),
                             autoescape=jinja2.select_autoescape(["html", "j2"]),
                             undefined=jinja2.StrictUndefined, trim_blocks=True, lstrip_blocks=True)
    env.filters.update(num=num, pm=pm, verdict=verdict_class)
    return env.get_template("history.html.j2").render(doc=doc, plot=plot_prefix)
