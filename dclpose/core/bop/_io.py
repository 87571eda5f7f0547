"""JSON helpers shared by the BOP readers and writers: bop_toolkit's layout and errors naming the file."""

from __future__ import annotations

import json
from pathlib import Path


def bop_json_text(content) -> str:
    """bop_toolkit's ``save_json`` layout: one top-level entry per line, integer keys sorted
    numerically and written as strings, nested objects with sorted keys."""
    if isinstance(content, dict):
        items = sorted(
            content.items(),
            key=lambda kv: (int(kv[0]) if str(kv[0]).lstrip("-").isdigit() else float("inf"), str(kv[0])),
        )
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
        with open(path, encoding="utf-8") as f:
            return json.load(f)
    except FileNotFoundError:
        raise FileNotFoundError(f"BOP file not found: {path}") from None
    except json.JSONDecodeError as e:
        raise ValueError(f"invalid JSON in {path}: {e}") from None
