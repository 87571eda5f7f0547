"""Runs the pose service with uvicorn.

Usage:
    dclpose serve --model-dir DIR   (or python -m dclpose.service)
                      [--host 127.0.0.1] [--port 8080] [--threads N]
                      [--max-batch 1] [--max-queue-delay-ms 0] [--log-format json|text]

Every flag overrides the matching POSE_* environment variable (dclpose/service/settings.py); one
process holds one onnxruntime session per graph. Scale out with more processes (each loads its
own sessions after the fork), not with uvicorn --workers inside one container of 2 cores.
"""

from __future__ import annotations

import argparse
import sys

import uvicorn

from dclpose.service.logs import configure_logging
from dclpose.service.main import create_app
from dclpose.service.server import uvicorn_config
from dclpose.service.settings import Settings, get_settings


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m dclpose.service", description=__doc__.split("\n")[0])
    p.add_argument("--model-dir", help="artefact folder (POSE_MODEL_DIR)")
    p.add_argument("--models-dir", help="BOP models folder of the exported objects (POSE_MODELS_DIR)")
    p.add_argument("--onboard-dir", help="folder for onboarded objects (POSE_ONBOARD_DIR)")
    p.add_argument("--host", help="address to listen on (POSE_HOST; default 127.0.0.1)")
    p.add_argument("--port", type=int, help="TCP port (POSE_PORT; default 8080)")
    p.add_argument("--threads", type=int, help="inference intra-op threads (POSE_THREADS; 0 = all usable CPUs)")
    p.add_argument(
        "--backend", choices=("auto", "onnxruntime", "openvino"), help="inference backend (POSE_BACKEND; default auto)"
    )
    p.add_argument(
        "--precision",
        choices=("auto", "fp32", "bf16", "int8"),
        help="pose graph precision (POSE_PRECISION; default auto: bf16 on openvino with AMX / AVX512-BF16, else fp32)",
    )
    p.add_argument("--pose-variant", choices=("fp32", "int8"), help="deprecated: use --precision")
    p.add_argument("--max-batch", type=int)
    p.add_argument("--max-queue-delay-ms", type=float)
    p.add_argument("--queue-limit", type=int)
    p.add_argument("--icp", choices=("auto", "on", "off"), help="ICP refinement after the network (POSE_ICP)")
    p.add_argument("--log-format", choices=("json", "text"))
    p.add_argument("--log-level")
    return p.parse_args(argv)


def build_settings(args: argparse.Namespace) -> Settings:
    """Returns the environment's settings with the given flags applied on top."""
    overrides = {k: v for k, v in vars(args).items() if v is not None}
    base = get_settings()
    return Settings(**{**base.model_dump(), **overrides})


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    settings = build_settings(args)
    if settings.model_dir is None:
        print("error: no model folder: pass --model-dir or set POSE_MODEL_DIR", file=sys.stderr)
        return 2
    configure_logging(settings.log_format, settings.log_level)
    app = create_app(settings)
    uvicorn.Server(uvicorn_config(app, settings, settings.host, settings.port)).run()
    return 0


if __name__ == "__main__":
    sys.exit(main())
