"""Procedures by name: `labkit run static_133hz.yaml` from any folder.

A name resolves to, in order: a file at that path; the lab's procedure folder (station
`procedures_dir`); the procedures shipped with labkit. `.yaml` may be left off. A name that matches
nothing is refused with the close matches.
"""
from __future__ import annotations

import difflib
import hashlib
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

from labkit.core.errors import ConfigError


@dataclass(frozen=True)
class ResolvedProcedure:
    path: Path
    source: str                   # "path", "lab folder" or "shipped with labkit"
    sha256: str


def shipped_dir() -> Path:
    return Path(str(resources.files("labkit").joinpath("data").joinpath("procedures")))


def _candidates(name: str) -> list[str]:
    return [name] if name.endswith((".yaml", ".yml")) else [name, name + ".yaml", name + ".yml"]


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def resolve_procedure(name: str, lab_dir: str | None = None) -> ResolvedProcedure:
    name = str(name)
    p = Path(name)
    if p.is_file():
        return ResolvedProcedure(p, "path", _sha256(p))
    folders = ([("lab folder", Path(lab_dir).expanduser())] if lab_dir else []) + \
              [("shipped with labkit", shipped_dir())]
    if p.parent == Path("."):                       # a bare name: look it up
        for source, folder in folders:
            for cand in _candidates(name):
                f = folder / cand
                if f.is_file():
                    return ResolvedProcedure(f, source, _sha256(f))
    known = sorted({f.stem for _, folder in folders if folder.is_dir()
                    for f in folder.glob("*.y*ml")})
    close = difflib.get_close_matches(p.stem, known, n=3, cutoff=0.5)
    hint = (f"; did you mean {', '.join(close)}?" if close else
            f"; known procedures: {', '.join(known)}" if known else "")
    where = " or ".join(str(f) for _, f in folders)
    raise ConfigError(name, None, "", f"no such procedure file, and no procedure of that name in "
                                      f"{where}{hint} (`labkit procedures` lists them)")


def list_procedures(lab_dir: str | None = None) -> list[tuple[str, str, str]]:
    """(name, source, first line of the description) for `labkit procedures`."""
    import yaml

    out, seen = [], set()
    folders = ([("lab folder", Path(lab_dir).expanduser())] if lab_dir else []) + \
              [("shipped with labkit", shipped_dir())]
    for source, folder in folders:
        if not folder.is_dir():
            continue
        for f in sorted(folder.glob("*.y*ml")):
            if f.stem in seen:
                continue                           # a lab's procedure of the same name wins
            seen.add(f.stem)
            try:
                doc = yaml.safe_load(f.read_text(encoding="utf-8")) or {}
                desc = " ".join(str(doc.get("description", "")).split())
            except (OSError, yaml.YAMLError):
                desc = "(unreadable)"
            out.append((f.stem, source, desc))
    return out
