"""numba's on-disk cache, keyed on every source file a compiled function reads.

numba re-validates a cached function against its own source file only. A kernel that folds in a
constant from another module, or compiles a function of another module inline (the Earth model
of labkit.core.earth), would keep running the old machine code after that module changed, until
someone deleted the cache. `tracking_njit(__file__, *depends)` gives a module an `njit` whose
functions carry, in the name numba files them under, a digest of the module's own source and of
every file it depends on: an edit to any of them compiles afresh, and going back to an earlier
source finds its earlier entry again.

A module declares the labkit modules its compiled code reads; tests/test_earth_model.py checks
the declaration against the module's imports.
"""
from __future__ import annotations

import hashlib
import os
import types
from pathlib import Path

import numba

DIGEST_LEN = 16
_TRACKED: dict[str, tuple[str, ...]] = {}     # module file -> the files its digest covers


def source_digest(paths) -> str:
    """SHA-256 over the files' names and contents (not their location: two copies of one tree
    share cache entries), in a fixed order."""
    h = hashlib.sha256()
    for p in sorted({os.path.abspath(p) for p in paths}):
        h.update(os.path.basename(p).encode())
        h.update(Path(p).read_bytes())
    return h.hexdigest()[:DIGEST_LEN]


def tracking_njit(module_file: str, *depends: str):
    """An `njit` for one module (called with the module's `__file__` and the `__file__` of every
    module its compiled code reads, and of what those read in turn). Takes numba.njit's options;
    caching is always on."""
    files = (os.path.abspath(module_file),) + tuple(os.path.abspath(d) for d in depends)
    _TRACKED[files[0]] = files
    digest = source_digest(files)

    def njit(fn=None, **options):
        options["cache"] = True

        def compile_(f):
            # numba names the cache file after the qualified name: the digest keys it on the
            # sources. A copy, so that a function of another module keeps its own name.
            g = types.FunctionType(f.__code__, f.__globals__, f.__name__, f.__defaults__,
                                   f.__closure__)
            g.__kwdefaults__, g.__doc__, g.__module__ = f.__kwdefaults__, f.__doc__, f.__module__
            g.__qualname__ = f"{f.__qualname__}__{digest}"
            return numba.njit(**options)(g)
        return compile_(fn) if fn is not None else compile_

    njit.digest = digest  # type: ignore[attr-defined]  # mypy has no attributes on a function
    njit.files = files  # type: ignore[attr-defined]
    return njit


def tracked() -> dict[str, tuple[str, ...]]:
    """module file -> the source files its cache entries are keyed on (modules imported so far)."""
    return dict(_TRACKED)
