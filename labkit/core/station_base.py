"""What a station file must state itself, and what it may take from the built-in station.

Gravity and Earth rate follow from the site, the instruments from the port and the resource,
every move's envelope from the axes: a lab file that leaves one of them out would silently run
with LABSIM's latitude, on a simulator, or at the 53M-2B's factory limits. So a station file
states every value of REQUIRED ('sim' included: a simulator is chosen, never fallen into), or it
says `base: builtin` and takes what it leaves out from the built-in station
(labkit/data/default_station.yaml); `labkit station check` then lists each value so taken.
Every other key has a documented default (the instruments' factory settings, the data sheet's
figures: docs/station.md), listed too.
"""
from __future__ import annotations

from dataclasses import dataclass
from importlib import resources

from labkit.core import yamlsrc

DEFAULT_STATION_FILE = "default_station.yaml"
BUILTIN = "builtin"
# The station's own facts: where it is, what answers on its links, the envelope of its axes.
REQUIRED: tuple[tuple[str, ...], ...] = (
    ("site", "name"), ("site", "latitude_deg"), ("site", "longitude_deg"), ("site", "height_m"),
    ("imu", "port"),
    ("table", "resource"),
    ("table", "axes", "outer"), ("table", "axes", "middle"), ("table", "axes", "inner"),
)
REQUIRED_WITH_GPS: tuple[tuple[str, ...], ...] = (("gps", "port"),)
RULE = ("a station file states its site (name, latitude_deg, longitude_deg, height_m), imu.port, "
        "table.resource and table.axes (outer, middle, inner); write it in, or put `base: "
        "builtin` in the file to take what it leaves out from the built-in LABSIM station "
        "(`labkit station check` lists each value taken)")


@dataclass(frozen=True)
class Provenance:
    """Where a station file's values came from: `inherited` from the built-in station (base:
    builtin) and `defaulted` (a key's documented default), each as 'path value' texts."""

    base: str | None
    inherited: tuple[str, ...] = ()
    defaulted: tuple[str, ...] = ()


def builtin_loaded() -> yamlsrc.LoadedYaml:
    text = resources.files("labkit").joinpath("data").joinpath(DEFAULT_STATION_FILE).read_text("utf-8")
    return yamlsrc.load_yaml_text(text, f"<built-in {DEFAULT_STATION_FILE}>")


def _has(data, path) -> bool:
    for key in path:
        if not isinstance(data, dict) or key not in data:
            return False
        data = data[key]
    return True


def leaves(data, prefix: tuple = ()):
    """(path, value) of every value that is not itself a non-empty mapping."""
    if isinstance(data, dict) and data:
        for k, v in data.items():
            yield from leaves(v, prefix + (k,))
    else:
        yield prefix, data


# An axis the file gives is the file's whole: its envelope is never completed from the
# built-in table's (a stated axis without its acceleration limit is an error, as without a base).
WHOLE = {("table", "axes", name) for name in ("outer", "middle", "inner")}


def merged(base, over, path: tuple = ()):
    """`over` laid on `base`: mappings merge key by key (but those of WHOLE), anything else
    `over` replaces."""
    if not (isinstance(base, dict) and isinstance(over, dict)) or path in WHOLE:
        return over
    out = dict(base)
    for k, v in over.items():
        out[k] = merged(base[k], v, path + (k,)) if k in base else v
    return out


def missing_required(data: dict) -> list[tuple[str, ...]]:
    wanted = REQUIRED + (REQUIRED_WITH_GPS if isinstance(data.get("gps"), dict) else ())
    return [p for p in wanted if not _has(data, p)]


def refuse_missing(loaded: yamlsrc.LoadedYaml):
    """The ConfigError for the first REQUIRED value the file leaves out (None: none missing)."""
    gone = missing_required(loaded.data)
    if not gone:
        return None
    more = [yamlsrc.format_path(p) for p in gone[1:]]
    return loaded.error(gone[0], "not stated" + (f" (nor {', '.join(more)})" if more else "")
                        + ": " + RULE)


def with_base(loaded: yamlsrc.LoadedYaml) -> tuple[yamlsrc.LoadedYaml, tuple]:
    """A `base: builtin` file laid on the built-in station (the file's own lines kept), and the
    (path, value) of every value taken from the built-in one."""
    builtin = builtin_loaded().data
    data = merged(builtin, loaded.data)
    own = {p for p, _ in leaves(loaded.data)}

    def stated(path) -> bool:
        return any(path[:i] in own for i in range(1, len(path) + 1))

    taken = tuple((p, v) for p, v in leaves(data) if not stated(p))
    return yamlsrc.LoadedYaml(loaded.file, loaded.text, data, loaded.lines), taken


def defaulted(dumped: dict, given: dict) -> tuple[tuple[tuple, object], ...]:
    """The values of the effective station (`dumped`) that `given` (the file, the base laid
    under it) does not hold: each key's documented default. Empty and absent ones are left out."""
    have = {p for p, _ in leaves(given)}

    def held(path) -> bool:
        return any(path[:i] in have for i in range(1, len(path) + 1))

    return tuple((p, v) for p, v in leaves(dumped)
                 if v is not None and v != {} and p != ("base",) and not held(p))


def format_values(items, data=None) -> tuple[str, ...]:
    """'path value' texts, paths as the error messages print them."""
    out = []
    for path, value in items:
        shown = value if not isinstance(value, float) else f"{value:.10g}"
        if value is None:
            shown = "null"
        elif isinstance(value, list):
            shown = "[" + ", ".join(str(v) for v in value) + "]"
        out.append(f"{yamlsrc.format_path(path, data)} {shown}")
    return tuple(out)
