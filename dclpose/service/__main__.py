"""Runs the pose service with uvicorn.

Usage:
    dclpose serve --model-dir DIR   (or python -m dclpose.service)
                      [--host 127.0.0.1] [--port 8080] [--threads N]
                      [--max-batch 1] [--max-queue-delay-ms 0] [--log-format json|text]

Every flag overrides the matching POSE_* environment variable (dclpose/service/settings.py); one
process holds one session per graph. ``--workers N`` (POSE_WORKERS) runs N such processes on one
port (uvicorn's supervisor: the kernel hands each new connection to one of them, a process that
dies is restarted); each loads the model itself, and they share the onboarding folder (an object
onboarded through any of them is answered by all: dclpose.runtime.onboarding). On 2 cores,
``--workers 2 --threads 1`` served 1.4x the objects per second of one process with 2 graph
threads (docs/BENCHMARKS.md 0.6, 0.8).
"""

from __future__ import annotations

import argparse
import os
import sys

import uvicorn
from uvicorn.supervisors import Multiprocess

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
    p.add_argument("--workers", type=int, help="service processes on the port (POSE_WORKERS; default 1)")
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
    overrides = build_overrides(args)
    base = get_settings()
    return Settings(**{**base.model_dump(), **overrides})


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    settings = build_settings(args)
    if settings.model_dir is None:
        print("error: no model folder: pass --model-dir or set POSE_MODEL_DIR", file=sys.stderr)
        return 2
    configure_logging(settings.log_format, settings.log_level)
    if settings.workers > 1:
        # each worker builds its app from the environment: hand it the flags given here
        os.environ.update(settings_environment(build_overrides(args)))
        config = uvicorn_config(WORKER_APP, settings, settings.host, settings.port, factory=True)
        Multiprocess(config, sockets=[config.bind_socket()]).run()
        return 0
    app = create_app(settings)
    uvicorn.Server(uvicorn_config(app, settings, settings.host, settings.port)).run()
    return 0


#: what each worker process of --workers N imports (uvicorn calls it: factory=True)
WORKER_APP = "dclpose.service.main:create_worker_app"


def build_overrides(args: argparse.Namespace) -> dict:
    return {k: v for k, v in vars(args).items() if v is not None}


def settings_environment(overrides: dict) -> dict[str, str]:
    """The POSE_* variables that give a fresh process these settings overrides."""
    env = {}
    for name, value in overrides.items():
        if isinstance(value, (list, tuple)):
            value = ",".join(str(v) for v in value)
        elif isinstance(value, bool):
            value = "true" if value else "false"
        env[f"POSE_{name.upper()}"] = str(value)
    return env


if __name__ == "__main__":
    sys.exit(main())
