"""The package layering of dclpose, read from every import statement (function-level ones included):

    core  <-  api  <-  runtime  <-  service
                          ^-------  clients (the HTTP client, batch CLI, Ray engine)
    core, runtime  <-  synth, model, export   (the torch side; never the reverse)

A driver may use the layers below it, never a sibling driver: the clients never import the service
(the Ray engine runs the runtime directly), and nothing torch-free imports the torch side.
"""

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1] / "dclpose"

ALLOWED = {
    "core": {"core"},
    "api": {"core", "api"},
    "runtime": {"core", "api", "runtime"},
    "service": {"core", "api", "runtime", "service"},
    "clients": {"core", "api", "runtime", "clients"},
    "synth": {"core", "synth"},
    "model": {"core", "runtime", "synth", "model", "export"},
    "export": {"core", "runtime", "model", "export"},
    # own objects: mesh formats, symmetry detection, and the pipeline that renders, trains and exports
    "objects": {"core", "runtime", "synth", "model", "export", "objects"},
}

# module -> what it may import beyond its package's layers, and why
EXCEPTIONS = {
    "clients/demo.py": ({"synth"}, "the main job renders new frames with the generator (pybullet) to query"),
}


def dclpose_imports(path: Path) -> set[str]:
    """Returns the dclpose subpackages a module imports (absolute and relative imports)."""
    pkg = path.relative_to(ROOT).parts[0]
    out = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:  # relative: within its own package (a level beyond it would be caught below)
                out.add(pkg if node.level <= len(path.relative_to(ROOT).parts) - 1 else "?")
                continue
            names = [node.module or ""]
        else:
            continue
        for n in names:
            parts = n.split(".")
            if parts[0] == "dclpose" and len(parts) > 1:
                out.add(parts[1])
    return out


def modules(pkg: str) -> list[Path]:
    return sorted((ROOT / pkg).rglob("*.py"))


@pytest.mark.parametrize("pkg", sorted(ALLOWED))
def test_each_package_imports_only_the_layers_below(pkg):
    assert modules(pkg), f"dclpose/{pkg} has no modules"
    bad = {}
    for path in modules(pkg):
        rel = str(path.relative_to(ROOT))
        extra = dclpose_imports(path) - ALLOWED[pkg] - EXCEPTIONS.get(rel, (set(), ""))[0]
        if extra:
            bad[rel] = sorted(extra)
    assert not bad, bad


def test_the_clients_never_import_the_service():
    offenders = [str(p.relative_to(ROOT)) for p in modules("clients") if "service" in dclpose_imports(p)]
    assert not offenders, offenders


def test_the_check_sees_function_level_imports(tmp_path):
    # the Ray engine imports inside functions; the scan must see those too
    fake = ROOT / "clients" / "_layering_probe.py"
    try:
        fake.write_text("def f():\n    from dclpose.service.problems import PROBLEMS\n    return PROBLEMS\n")
        assert "service" in dclpose_imports(fake)
    finally:
        fake.unlink()


def test_every_package_is_covered():
    pkgs = {p.name for p in ROOT.iterdir() if p.is_dir() and (p / "__init__.py").is_file()}
    assert pkgs == set(ALLOWED), pkgs ^ set(ALLOWED)
