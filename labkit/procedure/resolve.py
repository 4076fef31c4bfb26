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


def _folders(lab_dir: str | None) -> list[tuple[str, Path]]:
    lab = [("lab folder", Path(lab_dir).expanduser())] if lab_dir else []
    return lab + [("shipped with labkit", shipped_dir())]


def resolve_procedure(name: str, lab_dir: str | None = None) -> ResolvedProcedure:
    name = str(name)
    p = Path(name)
    if p.is_file():
        return ResolvedProcedure(p, "path", _sha256(p))
    folders = _folders(lab_dir)
    bare = p.parent == Path(".")
    if bare:                                        # a bare name: look it up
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
    what = (f"no such procedure file, and no procedure of that name in {where}" if bare else
            "no such procedure file (a name without a folder is also looked up among the "
            "lab's and the shipped procedures)")
    raise ConfigError(name, None, "", f"{what}{hint} (`labkit procedures` lists them)")


@dataclass(frozen=True)
class ProcedureEntry:
    name: str
    source: str                  # "lab folder" or "shipped with labkit"
    path: Path
    summary: str                 # the description's first sentence, or why it cannot be read


def list_procedures(lab_dir: str | None = None) -> list[ProcedureEntry]:
    """Every procedure a name finds, for `labkit procedures`: a lab's procedure hides a shipped
    one of the same name, as it does when resolving."""
    from labkit.core.yamlsrc import load_yaml

    out, seen = [], set()
    for source, folder in _folders(lab_dir):
        if not folder.is_dir():
            continue
        for f in sorted(folder.glob("*.y*ml")):
            if f.stem in seen:
                continue
            seen.add(f.stem)
            try:
                doc = load_yaml(f).data
                desc = " ".join(str(doc.get("description", "") if isinstance(doc, dict) else "")
                                .split())
            except ConfigError as e:
                desc = f"(cannot be read: {e.message})"
            out.append(ProcedureEntry(f.stem, source, f, _first_sentence(desc)))
    return out


def _first_sentence(text: str) -> str:
    head, dot, _ = text.partition(". ")
    return head + "." if dot else text
