"""Safe YAML loading that remembers where every key and list item came from.

Station and procedure files are written by hand, so every complaint about them must point at a
line. `load_yaml` returns the plain data together with a map from data paths (tuples of keys and
list indices) to 1-based line numbers; `config_error` turns a pydantic ValidationError into a
ConfigError(file, line, field, message) aimed at the offending key.

Scalars mean what the YAML 1.2 core schema says (labkit.core.yamlcore): `045` is 45, `1:30` is
text. Mapping keys are names, never booleans: `on:` stays the key "on".

Refused, each with one file:line message and before the work grows with the input:
- anchors and aliases (`&name`, `*name`, and so `<<:` merges): a labkit file spells every value
  out, and an alias bomb has nothing to expand;
- files over MAX_BYTES, nesting deeper than MAX_DEPTH, more than MAX_NODES values, more than one
  document, tags other than the core schema's (`!!python/...`);
- a key given twice in one mapping (PyYAML would silently keep the last).
"""
from __future__ import annotations

import difflib
import os
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml
from pydantic import BaseModel, ValidationError

from labkit.core.errors import ConfigError
from labkit.core.yamlcore import resolve_plain, resolve_tagged, unsupported_tag

DataPath = tuple  # of str | int

# The largest shipped file is 13 kB (under 1000 values, 6 levels deep). The caps leave ample room
# for hand-written files and bound the work for anything else: events come from libyaml (linear
# time) when PyYAML has it, and MAX_NODES values cost under 20 MB and well under a second.
MAX_BYTES = 1_000_000
MAX_DEPTH = 32
MAX_NODES = 50_000

try:
    from yaml import CSafeLoader as _EventSource
except ImportError:                          # PyYAML built without libyaml: same events, slower
    from yaml import SafeLoader as _EventSource


class _Builder:
    """Plain data and the line of every key and item, straight from the parser's events.

    Working on events (not PyYAML's node graph) is what lets every cap act before the work
    grows: an anchor is refused where it stands, nesting where it gets too deep."""

    def __init__(self, source, file: str):
        self.src, self.file = source, file
        self.lines: dict = {}
        self.nodes = 0

    def refuse(self, event, message: str, path: DataPath = ()):
        raise ConfigError(self.file, event.start_mark.line + 1, format_path(path), message)

    def document(self):
        self.src.get_event()                                   # stream start
        if self.src.check_event(yaml.StreamEndEvent):
            return None
        self.src.get_event()                                   # document start
        self.lines[()] = self.src.peek_event().start_mark.line + 1
        data = self.value((), 1)
        self.src.get_event()                                   # document end
        if not self.src.check_event(yaml.StreamEndEvent):
            self.refuse(self.src.peek_event(), "more than one YAML document (---) in the file")
        return data

    def value(self, path: DataPath, depth: int):
        ev = self.src.get_event()
        if isinstance(ev, yaml.AliasEvent) or ev.anchor is not None:
            sign = "*" if isinstance(ev, yaml.AliasEvent) else "&"
            self.refuse(ev, f"anchors and aliases ({sign}{ev.anchor}) are not supported in labkit "
                            "files: write the value out in full", path)
        self.nodes += 1
        if self.nodes > MAX_NODES:
            self.refuse(ev, f"more than {MAX_NODES} values in one file")
        if depth > MAX_DEPTH:
            self.refuse(ev, f"nested deeper than {MAX_DEPTH} levels")
        if isinstance(ev, yaml.ScalarEvent):
            return self.scalar(ev, path)
        if isinstance(ev, yaml.SequenceStartEvent):
            self.collection_tag(ev, "seq", path)
            items: list = []
            while not self.src.check_event(yaml.SequenceEndEvent):
                self.lines[path + (len(items),)] = self.src.peek_event().start_mark.line + 1
                items.append(self.value(path + (len(items),), depth + 1))
            self.src.get_event()
            return items
        self.collection_tag(ev, "map", path)
        out: dict = {}
        while not self.src.check_event(yaml.MappingEndEvent):
            key_ev = self.src.peek_event()
            if not isinstance(key_ev, yaml.ScalarEvent) or key_ev.anchor is not None:
                self.refuse(key_ev, "a key must be a plain name", path)
            self.src.get_event()
            key = self.scalar(key_ev, path)
            if isinstance(key, bool) or key is None or not isinstance(key, (str, int)):
                key = key_ev.value                 # keys are names: `on:` means "on", not True
            line = key_ev.start_mark.line + 1
            if key in out:
                where = f"{format_path(path)}.{key}" if path else str(key)
                raise ConfigError(self.file, line, where,
                                  f"key {key!r} given twice (first at line {self.lines[path + (key,)]})")
            self.lines[path + (key,)] = line
            out[key] = self.value(path + (key,), depth + 1)
        self.src.get_event()
        return out

    def scalar(self, ev, path: DataPath):
        if ev.tag is None:
            return resolve_plain(ev.value) if ev.implicit[0] else ev.value   # quoted: text
        if ev.tag == "!":
            return ev.value                                            # non-specific tag: text
        try:
            return resolve_tagged(ev.tag, ev.value)
        except ValueError as e:
            self.refuse(ev, str(e), path)

    def collection_tag(self, ev, kind: str, path: DataPath) -> None:
        if ev.tag not in (None, "!", f"tag:yaml.org,2002:{kind}"):
            self.refuse(ev, unsupported_tag(ev.tag), path)


@dataclass
class LoadedYaml:
    """Plain data from a YAML file plus the line of every key and list item."""

    file: str
    text: str
    data: Any
    lines: dict = field(default_factory=dict)   # DataPath -> 1-based line

    def line_of(self, path) -> int:
        """Line of `path`, or of its deepest prefix present in the file (1 if none)."""
        path = tuple(path)
        while path:
            if path in self.lines:
                return self.lines[path]
            path = path[:-1]
        return self.lines.get((), 1)

    def error(self, path, message: str) -> ConfigError:
        return ConfigError(self.file, self.line_of(path), format_path(path, self.data), message)


def format_path(path, data=None) -> str:
    """('steps', 3, 'record', 'duration_s') -> 'steps[3].record.duration_s'.

    With the data, integer keys of mappings (serial numbers) print as `.12345`, not `[12345]`.
    """
    out, cur = "", data
    for p in path:
        index = isinstance(p, int) and (data is None or isinstance(cur, list))
        out += f"[{p}]" if index else (f".{p}" if out else str(p))
        try:
            cur = cur[p] if cur is not None else None
        except (KeyError, IndexError, TypeError):
            cur = None
    return out


def _too_big(file: str, size: int) -> ConfigError:
    return ConfigError(file, None, "", f"the file is {size / 1e6:.1f} MB; labkit files are at "
                                       f"most {MAX_BYTES / 1e6:g} MB")


def _library_refusal(problem: str) -> str:
    """The parser's own complaint in labkit's words where labkit has a cap for the same thing.

    libyaml (0.2.5 as PyYAML 6.0.5 ships it) refuses nesting past 1000 levels, and in a flow
    collection its scanner looks up to 1024 characters ahead for a possible key before the
    first event, so on `[[[[...` its refusal comes before labkit's own count of levels."""
    if "nesting depth" in problem:
        return f"nested deeper than {MAX_DEPTH} levels"
    return f"YAML syntax error: {problem}"


def load_yaml_text(text: str, file: str) -> LoadedYaml:
    """Parse YAML text safely; syntax errors and refusals become ConfigError with the line."""
    if len(text) > MAX_BYTES or len(text.encode("utf-8", "surrogatepass")) > MAX_BYTES:
        raise _too_big(file, len(text.encode("utf-8", "surrogatepass")))
    source = _EventSource(text)
    builder = _Builder(source, file)
    try:
        data = builder.document()
    except yaml.MarkedYAMLError as exc:
        mark = exc.problem_mark or exc.context_mark
        line = mark.line + 1 if mark else None
        problem = exc.problem or exc.context or "not valid YAML"
        raise ConfigError(file, line, "", _library_refusal(problem)) from None
    except yaml.YAMLError as exc:
        raise ConfigError(file, None, "", f"YAML error: {exc}") from None
    finally:
        source.dispose()
    lines = builder.lines
    return LoadedYaml(file=file, text=text, data=data, lines=lines)


def load_yaml(path: str | Path) -> LoadedYaml:
    """Read and parse a YAML file; a missing, unreadable or oversized file is a ConfigError."""
    file = str(path)
    try:
        size = os.stat(path).st_size
        if size > MAX_BYTES:
            raise _too_big(file, size)
        with open(path, "rb") as f:
            raw = f.read(MAX_BYTES + 1)     # the file may have grown since the stat
        if len(raw) > MAX_BYTES:
            raise _too_big(file, len(raw))
        text = raw.decode("utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(file, None, "", f"cannot read the file: {exc}") from None
    return load_yaml_text(text, file)


def load_mapping(path_or_loaded, what: str) -> LoadedYaml:
    """`load_yaml` plus the check that the document is a mapping (the top of every labkit file)."""
    loaded = path_or_loaded if isinstance(path_or_loaded, LoadedYaml) else load_yaml(path_or_loaded)
    if loaded.data is None:
        raise ConfigError(loaded.file, None, "", f"the file is empty; expected a {what}")
    if not isinstance(loaded.data, dict):
        raise ConfigError(loaded.file, 1, "", f"expected a {what} (a mapping of keys), "
                                              f"got a {type(loaded.data).__name__}")
    return loaded


# ----------------------------------------------------------------- pydantic errors -> ConfigError

def _data_path(data, loc) -> tuple[DataPath, list]:
    """Follow a pydantic `loc` through the data; return (found path, loc parts not in the data).

    Parts that are not in the data are union tags (e.g. a step's kind) or a missing key.
    """
    path: list = []
    rest: list = []
    cur = data
    for part in loc:
        if isinstance(cur, dict) and part in cur:
            path.append(part)
            cur = cur[part]
            rest = []
        elif isinstance(cur, list) and isinstance(part, int) and 0 <= part < len(cur):
            path.append(part)
            cur = cur[part]
            rest = []
        else:
            rest.append(part)
    return tuple(path), rest


def _unwrap(tp) -> list:
    """The model classes or containers reachable from an annotation, one level down."""
    origin = typing.get_origin(tp)
    if origin is typing.Annotated:
        return _unwrap(typing.get_args(tp)[0])
    if origin in (typing.Union, types.UnionType):
        return [t for a in typing.get_args(tp) for t in _unwrap(a)]
    return [tp]


def _allowed_keys(model: type[BaseModel], path: DataPath) -> list[str] | None:
    """The field names of the model that holds the mapping at `path` (best effort)."""
    cands: list = [model]
    for part in path:
        nxt: list = []
        for c in cands:
            origin = typing.get_origin(c)
            if isinstance(c, type) and issubclass(c, BaseModel):
                if isinstance(part, str) and part in c.model_fields:
                    nxt += _unwrap(c.model_fields[part].annotation)
            elif origin in (list, tuple) and isinstance(part, int):
                nxt += _unwrap(typing.get_args(c)[0])
            elif origin is dict:
                nxt += _unwrap(typing.get_args(c)[1])
        cands = nxt
    models = [c for c in cands if isinstance(c, type) and issubclass(c, BaseModel)]
    if not models:
        return None
    return sorted({name for m in models for name in m.model_fields})


def _short(value) -> str:
    text = repr(value)
    return text if len(text) <= 40 else text[:37] + "..."


_PLAIN_MESSAGES = {
    "bool_type": "expected on/off (or true/false)",
    "bool_parsing": "expected on/off (or true/false)",
    "float_type": "expected a number",
    "int_type": "expected a whole number",
    "string_type": "expected text",
    "finite_number": "expected a finite number (not NaN or infinity)",
}


def config_error(exc: ValidationError, loaded: LoadedYaml,
                 model: type[BaseModel] | None = None) -> ConfigError:
    """The first problem of a ValidationError as a ConfigError at the offending key's line."""
    errors = exc.errors(include_url=False)
    err = errors[0]
    path, rest = _data_path(loaded.data, err["loc"])
    if err["type"] == "missing":
        # A misspelt key explains a missing one next to it: report the misspelling.
        for other in errors[1:]:
            opath, _ = _data_path(loaded.data, other["loc"])
            if other["type"] == "extra_forbidden" and opath[:-1] == path:
                err, path, rest = other, opath, []
                break
    kind, msg = err["type"], err["msg"]
    field_path = path
    if kind == "missing" and rest:
        field_path = path + (rest[-1],)
        msg = f"missing required key {rest[-1]!r}"
    elif kind == "extra_forbidden":
        key = path[-1] if path else "?"
        allowed = _allowed_keys(model, path[:-1]) if model is not None else None
        msg = f"unknown key {key!r}"
        if allowed:
            close = difflib.get_close_matches(str(key), allowed, n=1)
            msg += f" (did you mean {close[0]!r}?)" if close else f" (allowed: {', '.join(allowed)})"
    else:
        if rest and model is not None and rest[-1] in (_allowed_keys(model, path) or ()):
            field_path = path + (rest[-1],)      # a defaulted field's own check failed
        msg = _PLAIN_MESSAGES.get(kind, msg)
        if msg.startswith("Value error, "):
            msg = msg[len("Value error, "):]
        inp = err.get("input")
        if not isinstance(inp, (dict, list)) and kind not in ("value_error",) and "got" not in msg:
            msg += f" (got {_short(inp)})"
    # Errors at a prefix of this path are the same mistake seen from another branch of a union.
    others = {p for p in (_data_path(loaded.data, e["loc"])[0] for e in errors)
              if p != path and path[:len(p)] != p}
    if others:
        msg += f" [and {len(others)} more problem{'s' if len(others) > 1 else ''}]"
    return ConfigError(loaded.file, loaded.line_of(path), format_path(field_path, loaded.data), msg)


def validate(model: type[BaseModel], loaded: LoadedYaml, **context):
    """model.model_validate(loaded.data) with errors as ConfigError."""
    try:
        return model.model_validate(loaded.data, context=context or None)
    except ValidationError as exc:
        raise config_error(exc, loaded, model) from None
