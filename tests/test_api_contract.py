"""The wire contract, kept once: docs/API.md against the code, both ways, and the Python client on
the api models.

- every field of every request / answer model of ``dclpose.api.models`` (recursively) is named in
  the section of docs/API.md that documents its body, and every field the doc lists (its field
  tables, the answer's field bullets, the keys of its JSON examples) exists in a model;
- every warning code the runtime and the service can emit is in the doc's warnings table (pose
  answers and onboarding answers apart) and the ``Warning_.code`` description, and the reverse;
- every problem code of ``dclpose.service.problems.PROBLEMS`` is in the doc's error table with its
  status, and the reverse;
- every environment variable of the doc's table is a field of the service's ``Settings`` (with the
  default the doc gives), every field is in the table, and every flag of ``dclpose serve`` is one;
- every file, module and command docs/API.md and dclpose/clients/README.md cite exists;
- the client builds its request with the api's request models and reads answers through its answer
  models, and imports nothing of the service.

Each check is a function of the doc's text (and the sources) that returns what disagrees, so the
tests at the end can show that each one fires on a broken copy.
"""

from __future__ import annotations

import ast
import contextlib
import io
import json
import re
import subprocess
import sys
import typing
from pathlib import Path

import httpx
import numpy as np
import pytest
from pydantic import BaseModel, ValidationError

from dclpose.api import models as api

ROOT = Path(__file__).resolve().parents[1]
DOC_PATH = ROOT / "docs" / "API.md"
CLIENT_README = ROOT / "dclpose" / "clients" / "README.md"
#: where warnings are made: the runtime, the service, and dclpose.core's preprocessing (whose notes the
#: runtime passes on with their codes)
SCANNED = (ROOT / "dclpose" / "runtime", ROOT / "dclpose" / "service", ROOT / "dclpose" / "core" / "preprocess.py")

#: the section of docs/API.md (its "## " heading, without backticks) that documents each body
ROOT_SECTIONS: dict[type[BaseModel], str] = {
    api.FrameSpec: "POST /v1/pose",
    api.JsonPoseRequest: "POST /v1/pose",
    api.PoseResponse: "POST /v1/pose",
    api.ObjectList: "Objects",
    api.ObjectOnboarded: "Objects",
    api.SymmetrySpec: "Objects",
    api.Health: "Health and metrics",
    api.Problem: "Errors",
}
#: the models a section's field tables (first column `field`) and field bullets ("- `path`: ...") describe
FIELD_LISTS: dict[str, tuple[type[BaseModel], ...]] = {
    "POST /v1/pose": (api.FrameSpec, api.PoseResponse, api.TargetPose),
    "Objects": (api.ObjectOnboarded,),
}
#: sections whose "- `x`: ..." bullets are routes, not fields
ROUTE_BULLETS = ("Objects", "Health and metrics")
WARNINGS_SECTION = "Warnings"
ERRORS_SECTION = "Errors"


# ----------------------------------------------------------------------------- reading the doc
def _lines_outside_fences(text: str):
    """Yields (line, inside_a_fence) for each line."""
    fence = False
    for line in text.splitlines():
        if line.lstrip().startswith("```"):
            fence = not fence
            yield line, True
            continue
        yield line, fence


def sections(text: str) -> dict[str, str]:
    """Returns heading -> text of each "## " section (backticks dropped; "### " stay in their parent)."""
    out: dict[str, list[str]] = {"": []}
    current = ""
    for line, fenced in _lines_outside_fences(text):
        if not fenced and line.startswith("## "):
            current = line[3:].replace("`", "").strip()
            out[current] = []
        else:
            out[current].append(line)
    return {k: "\n".join(v) for k, v in out.items()}


def fenced_blocks(text: str) -> list[str]:
    blocks, cur, fence = [], [], False
    for line in text.splitlines():
        if line.lstrip().startswith("```"):
            if fence:
                blocks.append("\n".join(cur))
                cur = []
            fence = not fence
        elif fence:
            cur.append(line)
    return blocks


def prose(text: str) -> str:
    return "\n".join(line for line, fenced in _lines_outside_fences(text) if not fenced)


def code_spans(text: str) -> list[str]:
    """Returns the inline `code` of the text's prose (tables included) and its fenced blocks."""
    return re.findall(r"`((?:[^`\n]|\n(?!\s*\n))+)`", prose(text)) + fenced_blocks(text)  # may wrap lines


def named(text: str) -> set[str]:
    """Returns every identifier written as code (inline or fenced)."""
    return {w for span in code_spans(text) for w in re.findall(r"[A-Za-z_][A-Za-z0-9_]*", span)}


def _cells(line: str) -> list[str]:
    line = line.strip()
    line = line.removeprefix("|")
    if line.endswith("|") and not line.endswith("\\|"):
        line = line[:-1]
    return [c.strip() for c in re.split(r"(?<!\\)\|", line)]


def tables(text: str) -> list[tuple[list[str], list[list[str]]]]:
    """Returns (header cells, rows of cells) of every markdown table outside fences."""
    out, block = [], []
    for line, fenced in [*_lines_outside_fences(text), ("", False)]:
        if not fenced and line.strip().startswith("|"):
            block.append(_cells(line))
            continue
        if len(block) >= 2:
            rows = [r for r in block[1:] if not all(re.fullmatch(r":?-+:?", c) for c in r if c)]
            out.append((block[0], rows))
        block = []
    return out


def tables_headed(text: str, first: str) -> list[list[list[str]]]:
    """Returns the rows of every table whose first header cell is ``first``."""
    return [rows for head, rows in tables(text) if head and head[0].lower() == first]


def first_code(cell: str) -> str | None:
    m = re.search(r"`([^`]+)`", cell)
    return m.group(1) if m else None


# ----------------------------------------------------------------------------- the models
def submodels(annotation) -> list[type[BaseModel]]:
    """Returns the pydantic models an annotation holds (list[X], X | None, dict[str, X], ...)."""
    if isinstance(annotation, type) and issubclass(annotation, BaseModel):
        return [annotation]
    return [m for arg in typing.get_args(annotation) for m in submodels(arg)]


def reachable() -> dict[type[BaseModel], set[str]]:
    """Returns every model reachable from ROOT_SECTIONS -> the sections that may document its fields."""
    out: dict[type[BaseModel], set[str]] = {}
    for root, section in ROOT_SECTIONS.items():
        todo = [root]
        while todo:
            m = todo.pop()
            if section in out.setdefault(m, set()):
                continue
            out[m].add(section)
            for f in m.model_fields.values():
                todo.extend(submodels(f.annotation))
    return out


def api_models() -> list[type[BaseModel]]:
    """Returns the body models defined in dclpose.api.models (their common bases excluded)."""
    bases = {b for m in vars(api).values() if isinstance(m, type) for b in m.__mro__[1:]}
    return [
        m
        for m in vars(api).values()
        if isinstance(m, type)
        and issubclass(m, BaseModel)
        and m.__module__ == api.__name__
        and (m.model_fields or m not in bases)
    ]


def resolve(path: str, models: tuple[type[BaseModel], ...]) -> bool:
    """Returns whether a dotted field path (``options.t_unit``, ``warnings[].code``) exists in one of models."""
    parts = [p.removesuffix("[]") for p in path.split(".")]
    if not all(re.fullmatch(r"[A-Za-z_]\w*", p) for p in parts):
        return False
    for model in models:
        current: list[type[BaseModel]] = [model]
        for part in parts:
            nxt = [
                sub
                for m in current
                if part in m.model_fields
                for sub in (submodels(m.model_fields[part].annotation) or [None])
            ]
            if not nxt:
                break
            current = [m for m in nxt if m is not None]
        else:
            return True
    return False


# ----------------------------------------------------------------------------- checks: fields
def undocumented_fields(doc: str) -> list[str]:
    """Fields of the api models that the section documenting their body does not name."""
    secs = sections(doc)
    problems = [
        f"ROOT_SECTIONS names section {s!r}, which docs/API.md lacks"
        for s in set(ROOT_SECTIONS.values())
        if s not in secs
    ]
    names = {s: named(t) for s, t in secs.items()}
    models = reachable()
    problems += [
        f"{m.__name__} is not reachable from ROOT_SECTIONS: add its body there" for m in api_models() if m not in models
    ]
    for model, where in models.items():
        for name, f in model.model_fields.items():
            wire = f.alias or name
            if not any(wire in names.get(s, ()) for s in where):
                problems.append(f"{model.__name__}.{wire} is not named in docs/API.md section(s) {sorted(where)}")
    return problems


def unknown_documented_fields(doc: str) -> list[str]:
    """Fields docs/API.md lists (field tables, field bullets, JSON example keys) that no model has."""
    problems = []
    secs = sections(doc)
    for section, text in secs.items():
        models = FIELD_LISTS.get(section)
        field_rows = [row for rows in tables_headed(text, "field") for row in rows]
        if field_rows and models is None:
            problems.append(f"section {section!r} has a field table: map it to its models in FIELD_LISTS")
            continue
        for row in field_rows:
            path = first_code(row[0])
            if path is None or not resolve(path, models):
                problems.append(
                    f"{section}: field table row {row[0]!r} is not a field of {[m.__name__ for m in models]}"
                )
        if models is not None and section not in ROUTE_BULLETS:
            for path in re.findall(r"^\s*- `([^`]+)`", prose(text), re.MULTILINE):
                if not resolve(path, models):
                    problems.append(f"{section}: bullet `{path}` is not a field of {[m.__name__ for m in models]}")
    models = reachable()
    for section in sorted(set(ROOT_SECTIONS.values())):
        known = {name for m, where in models.items() if section in where for name in m.model_fields}
        for block in fenced_blocks(secs.get(section, "")):
            for key in re.findall(r'"([A-Za-z_]\w*)"\s*:', block):
                if key not in known:
                    problems.append(f"{section}: the example's key {key!r} is not a field of its models")
    return sorted(set(problems))


# ----------------------------------------------------------------------------- checks: warnings
def _warning_dict_code(node: ast.AST) -> str | None:
    """Returns the code of a {"code": "<const>", "message": ...} display."""
    if not isinstance(node, ast.Dict):
        return None
    keys = [k.value if isinstance(k, ast.Constant) else None for k in node.keys]
    if "code" not in keys or "message" not in keys:
        return None
    value = node.values[keys.index("code")]
    return value.value if isinstance(value, ast.Constant) and isinstance(value.value, str) else None


def _string_values(node: ast.AST) -> set[str]:
    """Returns the strings an expression can evaluate to (constants, both arms of a conditional, the
    default of ``getattr(x, "code", "<default>")``)."""
    if isinstance(node, ast.Constant) and isinstance(node.value, str):
        return {node.value}
    if isinstance(node, ast.IfExp):
        return _string_values(node.body) | _string_values(node.orelse)
    if isinstance(node, ast.Call) and getattr(node.func, "id", None) == "getattr" and len(node.args) == 3:
        return _string_values(node.args[2])
    return set()


def _warning_makers(tree: ast.AST) -> set[str]:
    """Returns the functions that return {"code": <their parameter>, "message": ...} (e.g. ``_warn``) and
    the *Warning classes built from (code, message) (e.g. ``PreprocessWarning``)."""
    out = set()
    for cls in ast.walk(tree):
        if isinstance(cls, ast.ClassDef) and cls.name.endswith("Warning"):
            for fn in cls.body:
                if isinstance(fn, ast.FunctionDef) and fn.name in ("__new__", "__init__"):
                    if [a.arg for a in fn.args.args[1:2]] == ["code"]:
                        out.add(cls.name)
    for fn in ast.walk(tree):
        if not isinstance(fn, ast.FunctionDef):
            continue
        params = {a.arg for a in fn.args.args}
        for ret in ast.walk(fn):
            if isinstance(ret, ast.Return) and isinstance(ret.value, ast.Dict):
                keys = [k.value if isinstance(k, ast.Constant) else None for k in ret.value.keys]
                if "code" in keys and "message" in keys:
                    v = ret.value.values[keys.index("code")]
                    if isinstance(v, ast.Name) and v.id in params:
                        out.add(fn.name)
    return out


def warning_constants(sources: dict[str, str]) -> dict[str, str]:
    """Returns NAME -> code of module-level warning documents (``UNSEEN_WARNING = {"code": ...}``)."""
    out = {}
    for text in sources.values():
        for node in ast.parse(text).body:
            if isinstance(node, ast.Assign) and (code := _warning_dict_code(node.value)):
                out.update({t.id: code for t in node.targets if isinstance(t, ast.Name)})
    return out


def emitted_warnings(text: str, constants: dict[str, str], makers: set[str] = frozenset()) -> set[str]:
    """Returns the warning codes one module can emit: calls of a warning maker with a constant (or a
    local assigned from constants), {"code": ..., "message": ...} displays, uses of warning constants."""
    tree = ast.parse(text)
    makers = set(makers) | _warning_makers(tree) | {"_warn"}
    codes = set()
    module_level = ast.Module(
        body=[n for n in tree.body if not isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef))],
        type_ignores=[],
    )
    scopes = [module_level, *(n for n in ast.walk(tree) if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef)))]
    for scope in scopes:  # a local resolves within its own function (and the functions nested in it)
        local: dict[str, set[str]] = {}
        for node in ast.walk(scope):
            if isinstance(node, ast.Assign):
                for t in node.targets:
                    if isinstance(t, ast.Name):
                        local.setdefault(t.id, set()).update(_string_values(node.value))
        for node in ast.walk(scope):
            if isinstance(node, ast.Call) and node.args:
                name = getattr(node.func, "id", None) or getattr(node.func, "attr", None)
                if name in makers:
                    arg = node.args[0]
                    codes |= _string_values(arg) or (local.get(arg.id, set()) if isinstance(arg, ast.Name) else set())
    for node in ast.walk(tree):
        if code := _warning_dict_code(node):
            codes.add(code)
        ref = (
            node.id
            if isinstance(node, ast.Name) and isinstance(node.ctx, ast.Load)
            else node.attr
            if isinstance(node, ast.Attribute)
            else None
        )
        if ref in constants:
            codes.add(constants[ref])
    return codes


def scanned_sources() -> dict[str, str]:
    files = [p for d in SCANNED for p in (sorted(d.rglob("*.py")) if d.is_dir() else [d])]
    return {str(p.relative_to(ROOT)): p.read_text() for p in files}


def _defines(text: str, names: set[str]) -> bool:
    tree = ast.parse(text)
    return any(isinstance(n, (ast.FunctionDef, ast.ClassDef)) and n.name in names for n in ast.walk(tree))


#: where each kind of answer gets its warnings: the modules defining these, and these files
PRODUCERS = {
    "pose": (
        {"finish_target", "prepare_target", "preprocess_crop"},
        {"dclpose/service/engine.py", "dclpose/service/routes/pose.py"},
    ),
    "onboarding": ({"OnboardStore", "check_mesh_m"}, {"dclpose/service/routes/objects.py"}),
}


def documented_warnings(doc: str) -> dict[str, set[str]]:
    """Returns code -> the answers it is documented in (the second column of the warnings table)."""
    out = {}
    for rows in tables_headed(sections(doc).get(WARNINGS_SECTION, ""), "code"):
        for row in rows:
            code = first_code(row[0])
            if code:
                out[code] = {w.strip() for w in re.sub(r"[`*]", "", row[1]).split(",")} if len(row) > 1 else set()
    return out


def warning_drift(doc: str, sources: dict[str, str]) -> list[str]:
    constants = warning_constants(sources)
    makers = set().union(*(_warning_makers(ast.parse(t)) for t in sources.values()))
    by_file = {path: emitted_warnings(text, constants, makers) for path, text in sources.items()}
    emitted = set().union(*by_file.values())
    documented = documented_warnings(doc)
    problems = []
    if not documented:
        problems.append(f"docs/API.md has no warnings table (## {WARNINGS_SECTION}, first column `code`)")
    problems += [
        f"warning {c!r} is emitted ({', '.join(p for p, cs in by_file.items() if c in cs)}) but not "
        f"in docs/API.md's warnings table"
        for c in sorted(emitted - set(documented))
    ]
    problems += [f"warning {c!r} is documented but no code emits it" for c in sorted(set(documented) - emitted)]
    for kind, (defs, files) in PRODUCERS.items():
        paths = {p for p, text in sources.items() if p in files or _defines(text, defs)}
        if not paths:
            problems.append(f"no module produces {kind} answers (PRODUCERS is stale)")
            continue
        produced = set().union(*(by_file[p] for p in paths))
        said = {c for c, where in documented.items() if kind in where}
        problems += [
            f"warning {c!r} is documented on {kind} answers but {sorted(paths)} never emit it"
            for c in sorted(said - produced)
        ]
        problems += [
            f"warning {c!r} is emitted on {kind} answers ({sorted(paths)}) but documented only for "
            f"{sorted(documented.get(c, ()))}"
            for c in sorted(produced - said)
            if c in documented
        ]
    described = {c.strip() for c in (api.Warning_.model_fields["code"].description or "").split("|")}
    problems += [f"api.Warning_.code's description lacks {c!r}" for c in sorted(set(documented) - described)]
    problems += [
        f"api.Warning_.code's description lists {c!r}, which is not documented"
        for c in sorted(described - set(documented))
    ]
    return problems


# ----------------------------------------------------------------------------- checks: problems
def problem_drift(doc: str) -> list[str]:
    from dclpose.service.problems import PROBLEMS

    table = {}
    for rows in tables_headed(sections(doc).get(ERRORS_SECTION, ""), "code"):
        for row in rows:
            if (code := first_code(row[0])) and len(row) > 1:
                table[code] = row[1]
    problems = [
        f"problem {k!r} (status {p.status}) is not in docs/API.md's error table"
        for k, p in PROBLEMS.items()
        if k not in table
    ]
    problems += [f"problem {k!r} is documented but not in PROBLEMS" for k in table if k not in PROBLEMS]
    problems += [
        f"problem {k!r}: docs/API.md says status {table[k]}, PROBLEMS {p.status}"
        for k, p in PROBLEMS.items()
        if k in table and table[k] != str(p.status)
    ]
    return problems


# ----------------------------------------------------------------------------- checks: settings
def _settings():
    from dclpose.service.settings import Settings

    return Settings


UNSTATED = object()


def _literal(cell: str):
    """Returns the value a default cell states (a lone `literal`, or a leading number), else UNSTATED."""
    cell = cell.strip()
    m = re.fullmatch(r"`([^`]*)`", cell)
    text = m.group(1) if m else (re.match(r"-?\d+(\.\d+)?(?![\w.])", cell) or [None])[0]
    if text is None:
        return UNSTATED
    try:
        return json.loads(text)
    except ValueError:
        return text


def _same(doc_value, default) -> bool:
    if isinstance(default, bool) or isinstance(doc_value, bool):
        return doc_value is default or str(doc_value).lower() == str(default).lower()
    if isinstance(default, (int, float)) and isinstance(doc_value, (int, float)):
        return abs(doc_value - default) <= 1e-9 * max(1.0, abs(default))
    if isinstance(default, (tuple, list)) and isinstance(doc_value, list):
        return len(default) == len(doc_value) and all(_same(a, b) for a, b in zip(doc_value, default))
    return str(doc_value) == str(default)


def settings_drift(doc: str, settings=None) -> list[str]:
    settings = settings or _settings()
    prefix = settings.model_config.get("env_prefix", "")
    rows = {}
    for table in tables_headed(doc, "variable"):
        for row in table:
            if var := first_code(row[0]):
                rows[var] = row
    problems = [] if rows else ["docs/API.md has no environment variable table (first column `variable`)"]
    fields = settings.model_fields
    envs = {(f.alias or (prefix + name)).upper(): name for name, f in fields.items()}
    problems += [f"{var} is in docs/API.md but not a field of Settings" for var in rows if var.upper() not in envs]
    problems += [
        f"Settings.{name} ({var}) is not in docs/API.md's environment variable table"
        for var, name in envs.items()
        if var not in {v.upper() for v in rows}
    ]
    for var, row in rows.items():
        name = envs.get(var.upper())
        if name is None or len(row) < 2:
            continue
        f = fields[name]
        if f.default_factory is not None or f.default is None:
            continue  # derived defaults (`<model dir>/models`, the CPUs, empty): said in words
        stated = _literal(row[1])
        if stated is not UNSTATED and not _same(stated, f.default):
            problems.append(f"{var}: docs/API.md's default {row[1]} is not Settings' {f.default!r}")
    return problems


def service_flags() -> list[str]:
    from dclpose.service import __main__ as service_main

    out = io.StringIO()
    with contextlib.redirect_stdout(out), pytest.raises(SystemExit):
        service_main.parse_args(["--help"])
    return sorted(set(re.findall(r"(?<![\w-])--([a-z][a-z0-9-]*)", out.getvalue())) - {"help"})


def flag_drift(flags: list[str], settings=None) -> list[str]:
    fields = (settings or _settings()).model_fields
    return [
        f"dclpose serve --{f} is not a Settings field (POSE_{f.replace('-', '_').upper()}): docs/API.md "
        f"says every flag is also an environment variable"
        for f in flags
        if f.replace("-", "_") not in fields
    ]


# ----------------------------------------------------------------------------- checks: citations
def _module_file(dotted: list[str]) -> Path | None:
    base = ROOT.joinpath(*dotted)
    for p in (base.with_suffix(".py"), base / "__init__.py"):
        if p.is_file():
            return p
    return None


def citation_drift(text: str, where: Path) -> list[str]:
    from dclpose.cli import COMMANDS

    problems = []
    body = re.sub(r"\b\w+://\S+", "", text)  # URLs are not files
    for path in sorted(set(re.findall(r"(?<![\w/.<-])((?:[\w.-]+/)*[\w-]+\.(?:md|py))\b", body))):
        if "/" not in path and path.endswith(".py"):
            continue  # a bare file name (bop_toolkit's pose_error.py) is not a repository path
        if not any((base / path).exists() for base in (ROOT, where.parent, ROOT / "docs")):
            problems.append(f"{where.name} cites {path}, which is not in the repository")
    for dotted in sorted(set(re.findall(r"\bdclpose(?:\.[A-Za-z_]\w*)+", body))):
        parts = dotted.split(".")
        for n in range(len(parts), 1, -1):
            if (f := _module_file(parts[:n])) is not None:
                break
        else:
            problems.append(f"{where.name} cites {dotted}, which is not a module of the repository")
            continue
        if n < len(parts):
            attr = parts[n]
            if not re.search(rf"^\s*(?:def|class|async def)\s+{attr}\b|^\s*{attr}\s*[:=]", f.read_text(), re.MULTILINE):
                problems.append(f"{where.name} cites {dotted}: {'.'.join(parts[:n])} has no {attr}")
    commands = set(COMMANDS) | {"bench"}
    for span in code_spans(text):
        for cmd in re.findall(r"(?:^|[\s`$(])dclpose ([a-z][\w-]*)", span):
            if cmd not in commands:
                problems.append(f"{where.name} shows `dclpose {cmd}`, which is not a command ({sorted(commands)})")
        for module in re.findall(r"python -m ([\w.]+)", span):
            if _module_file(module.split(".")) is None:
                problems.append(f"{where.name} shows `python -m {module}`, which is not a module here")
    return problems


# ----------------------------------------------------------------------------- the tests
@pytest.fixture(scope="module")
def doc() -> str:
    return DOC_PATH.read_text()


def test_every_model_field_is_documented(doc):
    assert not undocumented_fields(doc), "\n".join(undocumented_fields(doc))


def test_every_documented_field_exists_in_a_model(doc):
    assert not unknown_documented_fields(doc), "\n".join(unknown_documented_fields(doc))


def test_warning_codes_match_the_code(doc):
    drift = warning_drift(doc, scanned_sources())
    assert not drift, "\n".join(drift)


def test_problem_codes_and_statuses_match_problems(doc):
    # extends tests/test_service_units.py::test_the_user_doc_lists_every_problem_code: both ways, with statuses
    assert not problem_drift(doc), "\n".join(problem_drift(doc))


def test_environment_table_matches_settings(doc):
    assert not settings_drift(doc), "\n".join(settings_drift(doc))


def test_every_service_flag_is_also_an_environment_variable():
    flags = service_flags()
    assert {"model-dir", "port"} <= set(flags), flags  # the --help parse found the flags
    assert not flag_drift(flags), "\n".join(flag_drift(flags))


@pytest.mark.parametrize("path", [DOC_PATH, CLIENT_README], ids=lambda p: p.name)
def test_cited_files_modules_and_commands_exist(path):
    drift = citation_drift(path.read_text(), path)
    assert not drift, "\n".join(drift)


# ----------------------------------------------------------------------------- each check can fail
def _drop(text: str, pattern: str) -> str:
    out = [line for line in text.splitlines() if not re.search(pattern, line)]
    assert len(out) < len(text.splitlines()), f"no line matches {pattern!r}: update this test"
    return "\n".join(out)


def _add_row(text: str, after: str, row: str) -> str:
    lines = text.splitlines()
    i = next(i for i, line in enumerate(lines) if re.search(after, line))
    return "\n".join(lines[: i + 1] + [row] + lines[i + 1 :])


BROKEN_DOCS = {  # name -> (edit of the doc, the check that must fire)
    "field never named": (lambda d: d.replace("depth_scale_mm", "depth scale"), undocumented_fields),
    "unknown field row": (
        lambda d: _add_row(d, r"^\| `depth_unit` \|", "| `depth_scale` | no | typo |"),
        unknown_documented_fields,
    ),
    "unknown answer key": (lambda d: d.replace('"fit_score": 0.93', '"fit_scores": 0.93'), unknown_documented_fields),
    "unknown bullet": (lambda d: d.replace("- `n_points`:", "- `n_point`:"), unknown_documented_fields),
    "problem row dropped": (lambda d: _drop(d, r"^\| `queue_full` \|"), problem_drift),
    "unknown problem row": (
        lambda d: _add_row(d, r"^\| `queue_full` \|", "| `queue_empty` | 503 | no |"),
        problem_drift,
    ),
    "problem status wrong": (lambda d: d.replace("| `queue_full` | 503 |", "| `queue_full` | 429 |"), problem_drift),
    "env row dropped": (lambda d: _drop(d, r"^\| `POSE_ICP` \|"), settings_drift),
    "unknown env row": (
        lambda d: _add_row(d, r"^\| `POSE_ICP` \|", "| `POSE_ICP_MODE` | `on` | typo |"),
        settings_drift,
    ),
    "env default wrong": (
        lambda d: re.sub(r"\| `POSE_MAX_TARGETS` \| 64 \|", "| `POSE_MAX_TARGETS` | 32 |", d),
        settings_drift,
    ),
    "warning row dropped": (lambda d: _drop(d, r"^\| `near_border` \|"), None),
    "unknown warning row": (lambda d: _add_row(d, r"^\| `near_border` \|", "| `far_border` | pose | no |"), None),
    "warning on the wrong answers": (
        lambda d: re.sub(r"^(\| `low_fit` \|)[^|]*\|", r"\1 onboarding |", d, flags=re.MULTILINE),
        None,
    ),
    "stale citation": (lambda d: d + "\nSee DESIGN.md and `python -m dclpose.services`.\n", "citations"),
}


@pytest.mark.parametrize("name", sorted(BROKEN_DOCS))
def test_each_check_fires_on_a_broken_doc(doc, name):
    edit, check = BROKEN_DOCS[name]
    broken = edit(doc)
    assert broken != doc, f"{name}: the edit changed nothing: update this test"
    if check is None:
        assert len(warning_drift(broken, scanned_sources())) > len(warning_drift(doc, scanned_sources()))
    elif check == "citations":
        assert len(citation_drift(broken, DOC_PATH)) >= len(citation_drift(doc, DOC_PATH)) + 2
    else:
        assert len(check(broken)) > len(check(doc)), name


def test_each_check_fires_on_broken_code(doc):
    sources = scanned_sources()
    pose_file = next(p for p, t in sources.items() if _defines(t, PRODUCERS["pose"][0]))
    more = {**sources, pose_file: sources[pose_file] + '\n\ndef _x():\n    return _warn("brand_new", "m")\n'}
    assert any("'brand_new'" in p for p in warning_drift(doc, more))
    dict_form = {**sources, "x.py": 'W = [{"code": "dict_new", "message": "m"}]\n'}
    assert any("'dict_new'" in p for p in warning_drift(doc, dict_form))
    assert flag_drift(["model-dir", "no-such-setting"]) and not flag_drift(["model-dir"])

    class Fewer(_settings()):
        pass

    assert settings_drift(doc, Fewer) == settings_drift(doc)  # a subclass reads the same fields

    class More(_settings()):
        brand_new_knob: int = 3

    assert any("POSE_BRAND_NEW_KNOB" in p for p in settings_drift(doc, More))


def test_the_warning_scan_reads_the_forms_the_code_uses():
    src = """
W = {"code": "const_one", "message": "m"}

def _w(code, message):
    return {"code": code, "message": message}

class NoteWarning(str):
    def __new__(cls, code, message):
        return super().__new__(cls, message)

def f(x):
    kind = "a_one" if "valid" in x else "b_one" if x else "c_one"
    out = [_w(kind, x), _w("direct", x), dict(W), _w(getattr(x, "code", "fallback"), x), NoteWarning("note", x)]
    return out
"""
    assert emitted_warnings(src, warning_constants({"m.py": src})) == {
        "const_one",
        "a_one",
        "b_one",
        "c_one",
        "direct",
        "fallback",
        "note",
    }


# ----------------------------------------------------------------------------- the client on the api models
def test_the_client_and_the_api_import_nothing_of_the_service():
    code = (
        "import sys, dclpose.api.models, dclpose.clients, dclpose.clients.client; "
        "bad = sorted(m for m in sys.modules if m.startswith(('dclpose.service', 'torch'))); "
        "assert not bad, bad"
    )
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert res.returncode == 0, res.stderr
    for path in (ROOT / "dclpose" / "api").rglob("*.py"):
        assert "dclpose.service" not in path.read_text(), path


def test_the_client_sends_the_api_request_model():
    from dclpose.clients.client import _onboard_parts, build_pose_request

    depth = np.zeros((8, 8), np.uint16)
    depth[2:6, 2:6] = 500
    rgb, mask = np.zeros((8, 8, 3), np.uint8), depth > 0
    files = build_pose_request(
        rgb, depth, np.eye(3), [(3, mask, (0, 0, 4, 4))], depth_scale_mm=1.0, crop_offset_xy=(2, 3), seed=7, t_unit="mm"
    )
    spec = api.FrameSpec.model_validate_json(files["request"][1])  # what the service parses
    assert (spec.targets[0].object_id, spec.targets[0].bbox_xywh, spec.crop_offset_xy) == (3, [0, 0, 4, 4], (2, 3))
    assert (spec.options.seed, spec.options.t_unit, spec.depth_unit) == (7, "mm", "scaled")
    bare = json.loads(build_pose_request(rgb, depth, np.eye(3), [(3, mask)], depth_scale_mm=1.0)["request"][1])
    assert "crop_offset_xy" not in bare and "bbox_xywh" not in bare["targets"][0]  # only what was given
    for bad in (dict(t_unit="cm"), dict(seed=-1), dict(seed=2**32)):  # the api's limits, before sending
        with pytest.raises(ValueError):
            build_pose_request(rgb, depth, np.eye(3), [(3, mask)], depth_scale_mm=1.0, **bad)
    with pytest.raises(ValueError):
        build_pose_request(rgb, depth, np.eye(3), [(-1, mask)], depth_scale_mm=1.0)
    form, _ = _onboard_parts(b"ply", "mm", 9, {"symmetries_discrete": [list(np.eye(4).ravel())]}, "a.ply")
    assert api.SymmetrySpec.model_validate_json(form["symmetries"]).symmetries_discrete[0][0] == 1.0
    with pytest.raises(ValueError):  # a misspelt key is refused here, as the service would
        _onboard_parts(b"ply", "mm", 9, {"symmetries_discreet": []}, "a.ply")


def _example(model: type[BaseModel]) -> dict:
    return model.model_config["json_schema_extra"]["examples"][0]


def test_the_client_reads_answers_through_the_api_models():
    from dclpose.clients.client import (
        ObjectInfo,
        PoseAnswer,
        PoseClient,
        PoseServiceError,
    )

    body = _example(api.PoseResponse)
    failed = {
        "object_id": 2,
        "mask": "m1",
        "t_unit": "mm",
        "warnings": [],
        "error": {
            "type": "/problems/empty_mask",
            "code": "empty_mask",
            "title": "Empty",
            "status": 422,
            "detail": "no pixel",
            "instance": "/v1/pose",
            "request_id": "r",
            "field": "targets[1]",
        },
    }
    body = {**body, "results": [*body["results"], failed]}
    a = PoseAnswer.from_json(body)
    r, f = a.results
    assert (
        r.ok
        and np.allclose(r.t_m, np.asarray(body["results"][0]["t"]) / 1000)
        and r.fit_threshold_m == pytest.approx(0.0056)
    )
    assert not f.ok and (f.error.code, f.error.status, f.error.field) == ("empty_mask", 422, "targets[1]")
    assert a.timing_ms == body["timing_ms"] and a.raw == body
    ray_body = {**body, "timing_ms": {"read": 1.0, "decode": 2.0, "total": 3.0}}  # the Ray engine's stages
    assert PoseAnswer.from_json(ray_body).timing_ms["read"] == 1.0
    for broken in (
        {**body, "results": [{**body["results"][0], "t_unit": "cm"}]},
        {k: v for k, v in body.items() if k != "model_version"},
    ):
        with pytest.raises(ValidationError):
            PoseAnswer.from_json(broken)
    o = ObjectInfo.from_json({**_example(api.ObjectInfo), "warnings": [{"code": "unseen_object", "message": "m"}]})
    assert o.diameter_m == pytest.approx(0.1182) and o.symmetries["continuous"][0]["axis"] == [0, 0, 1]
    assert [w.code for w in o.warnings] == ["unseen_object"]

    def handler(request: httpx.Request) -> httpx.Response:
        if request.url.path == "/v1/objects":
            return httpx.Response(200, json={"objects": [_example(api.ObjectInfo)]})
        if request.url.path == "/v1/objects/5":
            return httpx.Response(200, json={**_example(api.ObjectInfo), "diameter_mm": "big"})
        if request.url.path == "/v1/objects/6":
            return httpx.Response(404, json={"detail": "Not Found"})  # not a problem document
        return httpx.Response(200, text="<html>a captive portal</html>")

    with PoseClient("http://svc", transport=httpx.MockTransport(handler)) as c:
        assert [o.object_id for o in c.objects()] == [5]
        with pytest.raises(PoseServiceError) as e:
            c.object(5)
        assert (e.value.status, e.value.code) == (200, "invalid_answer") and "diameter_mm" in e.value.detail
        assert e.value.request_id  # the id the client sent
        with pytest.raises(PoseServiceError) as e:
            c.object(6)
        assert (e.value.status, e.value.code) == (404, "http_404")
        depth = np.full((8, 8), 500, np.uint16)
        with pytest.raises(PoseServiceError) as e:
            c.pose(np.zeros((8, 8, 3), np.uint8), depth, np.eye(3), [(1, depth > 0)], depth_scale_mm=1.0)
        assert e.value.code == "invalid_answer" and "not JSON" in e.value.detail
