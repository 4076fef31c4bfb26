"""One JSON document from a file the user names, or one line saying what is wrong with it."""
from __future__ import annotations

import json
import pathlib

from labkit.core.errors import LabkitError
from labkit.core.wording import os_error_text


def read_json_document(path, what: str):
    """The one JSON document in `path` (`what` it is for, in the error's words). Refused, naming
    the file: missing or unreadable, not JSON (with its line and column), empty, or holding
    several documents, as `labkit calibrate --json` prints one line per session."""
    p = pathlib.Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as e:
        raise LabkitError(f"{what}: {os_error_text(e) or p}") from None
    except UnicodeDecodeError:
        raise LabkitError(f"{p}: {what}: not a text file (expected JSON)") from None
    decoder, docs, i = json.JSONDecoder(), [], 0
    while True:
        while i < len(text) and text[i].isspace():
            i += 1
        if i >= len(text):
            break
        try:
            doc, i = decoder.raw_decode(text, i)
        except json.JSONDecodeError as e:
            raise LabkitError(f"{p}:{e.lineno}: {what}: not JSON at column {e.colno} "
                              f"({e.msg[0].lower() + e.msg[1:]})") from None
        docs.append(doc)
    if not docs:
        raise LabkitError(f"{p}: {what}: the file is empty (expected JSON)")
    if len(docs) > 1:
        raise LabkitError(f"{p}: {what}: {len(docs)} JSON documents, one per line (as "
                          f"`labkit calibrate --json` prints for several sessions); give a "
                          f"file with one")
    return docs[0]
