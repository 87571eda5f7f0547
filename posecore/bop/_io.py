"""Small file helpers shared by the BOP readers and writers: atomic writes and bop_toolkit's JSON layout."""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path


def atomic_write_text(path, text: str) -> None:
    """Writes ``text`` to a temporary file in the same directory, then ``os.replace``s it."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "w", encoding="utf-8", newline="\n") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise


def bop_json_text(content) -> str:
    """bop_toolkit's ``save_json`` layout: one top-level entry per line, integer keys sorted
    numerically and written as strings, nested objects with sorted keys."""
    if isinstance(content, dict):
        items = sorted(content.items(), key=lambda kv: (int(kv[0]) if str(kv[0]).lstrip("-").isdigit()
                                                        else float("inf"), str(kv[0])))
        lines = [f"  {json.dumps(str(k))}: {json.dumps(v, sort_keys=True)}" for k, v in items]
        return "{\n" + ",\n".join(lines) + ("\n}" if lines else "}")
    if isinstance(content, list):
        lines = [f"  {json.dumps(v, sort_keys=True)}" for v in content]
        return "[\n" + ",\n".join(lines) + ("\n]" if lines else "]")
    return json.dumps(content, sort_keys=True)


def load_json(path):
    """``json.load`` with errors that name the file."""
    path = Path(path)
    try:
        with open(path, "r", encoding="utf-8") as f:
            return json.load(f)
    except FileNotFoundError:
        raise FileNotFoundError(f"BOP file not found: {path}") from None
    except json.JSONDecodeError as e:
        raise ValueError(f"invalid JSON in {path}: {e}") from None
