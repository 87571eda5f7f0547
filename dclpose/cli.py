"""The one command-line entry: ``dclpose <command> ...`` (or ``python -m dclpose <command> ...``).

Each command is the ``main(argv)`` of one module, so ``dclpose serve --help`` and
``python -m dclpose.service --help`` are the same program. The module is imported only when its
command runs: ``dclpose serve`` and ``dclpose batch`` never import torch.
"""

from __future__ import annotations

import importlib
import runpy
import sys
from pathlib import Path

# command -> (module with main(argv), one line of help). Torch-side commands need the `train` extra.
COMMANDS: dict[str, tuple[str, str]] = {
    "serve": ("dclpose.service.__main__", "run the HTTP pose service on an exported model folder"),
    "batch": ("dclpose.clients.batch", "a BOP split or folder of frames -> BOP results CSV (HTTP or Ray engine)"),
    "evaluate": ("dclpose.clients.evaluate", "score a results CSV against a split's ground truth (bop_toolkit-exact)"),
    "demo": ("dclpose.clients.demo", "render new frames, serve the demo model, query it (the README's main job)"),
    "synth": ("dclpose.synth.cli", "render a synthetic BOP split [train extra]"),
    "train": ("dclpose.model.train", "train DCL-Net on a BOP split [train extra]"),
    "eval-model": ("dclpose.model.evaluate", "evaluate a torch checkpoint on a BOP split [train extra]"),
    "export": ("dclpose.export.cli", "checkpoint -> ONNX graphs, manifest and feature cache [train extra]"),
    "release": ("dclpose.model.release", "checkpoint -> fp16 release weights + model card [train extra]"),
    "objects": ("dclpose.objects.cli", "your own meshes -> data, fine-tune, report, served model [train extra]"),
}

#: what the extras add (pyproject.toml): a command that needs one of them says so instead of a traceback
OPTIONAL_PACKAGES = {
    "torch",
    "pybullet",
    "trimesh",
    "matplotlib",
    "onnx",
    "onnxscript",
    "cv2",
    "scipy",
    "ray",
    "open3d",
}

BENCH_DIR = Path(__file__).resolve().parents[1] / "bench"


def _usage() -> str:
    width = max(map(len, COMMANDS)) + 2
    lines = ["usage: dclpose <command> [options]   (dclpose <command> --help for its options)", "", "commands:"]
    lines += [f"  {name:<{width}}{text}" for name, (_, text) in COMMANDS.items()]
    lines.append(f"  {'bench':<{width}}run a benchmark script from a source checkout: dclpose bench NAME [options]")
    return "\n".join(lines)


def _bench(argv: list[str]) -> int:
    names = sorted(p.stem for p in BENCH_DIR.glob("*.py")) if BENCH_DIR.is_dir() else []
    if not names:
        print(
            "dclpose bench: the benchmarks are scripts in a source checkout (bench/), not in this install",
            file=sys.stderr,
        )
        return 2
    if not argv or argv[0] in ("-h", "--help"):
        print("usage: dclpose bench NAME [options]\n\nbenchmarks: " + ", ".join(names))
        return 0 if argv else 2
    name, rest = argv[0], argv[1:]
    if name not in names:
        print(f"dclpose bench: no benchmark {name!r}; one of: {', '.join(names)}", file=sys.stderr)
        return 2
    sys.argv = [str(BENCH_DIR / f"{name}.py"), *rest]
    try:
        runpy.run_path(sys.argv[0], run_name="__main__")
    except SystemExit as exc:
        return exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1)
    return 0


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help"):
        print(_usage())
        return 0 if argv else 2
    if argv[0] in ("-V", "--version"):
        from dclpose import __version__

        print(f"dclpose {__version__}")
        return 0
    command, rest = argv[0], argv[1:]
    if command == "bench":
        return _bench(rest)
    if command not in COMMANDS:
        print(f"dclpose: unknown command {command!r}\n\n{_usage()}", file=sys.stderr)
        return 2
    module_name = COMMANDS[command][0]
    try:
        module = importlib.import_module(module_name)
    except ImportError as exc:
        missing = (exc.name or "").split(".")[0]
        if missing not in OPTIONAL_PACKAGES:  # a real bug, not a missing extra: show it
            raise
        print(
            f"dclpose {command}: needs {missing}, which is not installed; install the extra, "
            f"e.g. pip install 'dclpose[train]'",
            file=sys.stderr,
        )
        return 2
    sys.argv = [f"dclpose {command}", *rest]
    result = module.main(rest)
    return int(result or 0)


if __name__ == "__main__":
    raise SystemExit(main())
