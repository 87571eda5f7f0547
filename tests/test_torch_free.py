"""The serving path (posecore, service, clients) must import with torch made unimportable."""

import subprocess
import sys
import textwrap
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SERVING_PACKAGES = ("posecore", "service", "clients")
FORBIDDEN = ("torch", "pybullet", "trimesh", "onnx")  # onnx (not onnxruntime) is export-only

SCRIPT = textwrap.dedent(
    """
    import importlib, pkgutil, sys
    from importlib.abc import MetaPathFinder

    FORBIDDEN = {forbidden!r}

    class Block(MetaPathFinder):
        def find_spec(self, name, path=None, target=None):
            if name.split(".")[0] in FORBIDDEN:
                raise ImportError(f"{{name}} is not allowed on the serving path")
            return None

    sys.meta_path.insert(0, Block())
    imported = []
    for pkg_name in {packages!r}:
        try:
            pkg = importlib.import_module(pkg_name)
        except ModuleNotFoundError as err:
            if err.name == pkg_name:
                continue  # a package that does not exist yet
            raise
        imported.append(pkg_name)
        for mod in pkgutil.walk_packages(pkg.__path__, pkg_name + "."):
            importlib.import_module(mod.name)
            imported.append(mod.name)
    leaked = sorted(m for m in sys.modules if m.split(".")[0] in FORBIDDEN)
    assert not leaked, leaked
    print("\\n".join(imported))
    """
)


def test_serving_path_imports_without_torch():
    code = SCRIPT.format(forbidden=FORBIDDEN, packages=SERVING_PACKAGES)
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    imported = out.stdout.split()
    for module in ("posecore.camera", "posecore.preprocess", "posecore.rotations", "posecore.metrics",
                   "posecore.bop.scene", "posecore.bop.models", "posecore.bop.results"):
        assert module in imported


def test_the_blocker_really_blocks():
    # the same script with a serving module that imports torch must fail
    code = SCRIPT.format(forbidden=FORBIDDEN, packages=("synth",))
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert out.returncode != 0 and "not allowed on the serving path" in out.stderr
