"""Imports a script of bench/ (not a package) as a module, for the tests of its pure functions."""

import importlib.util
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def load_bench(name: str):
    """Returns bench/<name>.py as the module ``name`` (loaded once; registered in sys.modules so
    that dataclasses can resolve it by name)."""
    if name not in sys.modules:
        spec = importlib.util.spec_from_file_location(name, ROOT / "bench" / f"{name}.py")
        module = importlib.util.module_from_spec(spec)
        sys.modules[name] = module
        spec.loader.exec_module(module)
    return sys.modules[name]
