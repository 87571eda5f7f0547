"""Live services and fake servers for the client tests (no tests here).

``build_artefacts`` renders a tiny BOP split and exports a random-init tiny model (the recipe of
tests/test_service_e2e.py, with more frames); ``ServiceProcess`` runs ``python -m dclpose.service`` in a
subprocess the test controls (so it can be killed mid-run); ``ThreadServer`` runs an ASGI app
(the real service or a fake) with uvicorn in a daemon thread. Every server listens on 127.0.0.1
and stops when its context ends; every wait is bounded.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import threading
import time
from dataclasses import replace
from pathlib import Path

import httpx

ROOT = Path(__file__).resolve().parents[1]
OBJ_IDS = [1, 5, 7]
N_FRAMES = 8


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def quiet_env() -> dict:
    """The environment for child processes: one thread each, low priority (a training run shares the CPUs)."""
    env = dict(os.environ)
    env.update(OMP_NUM_THREADS="1", MKL_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1", PYTHONUNBUFFERED="1")
    return env


def build_artefacts(root: Path, n_frames: int = N_FRAMES) -> Path:
    """Renders <root>/test (one scene, n_frames 160x120 frames of objects 1, 5, 7) and exports a
    random-init tiny model into <root>/art; returns root."""
    import torch

    from dclpose.export.pipeline import export_artifacts
    from dclpose.model.config import DCLConfig
    from dclpose.model.network import DCLNet
    from dclpose.synth.cli import generate
    from dclpose.synth.scenes import SceneConfig

    torch.set_num_threads(1)
    scene = replace(
        SceneConfig(),
        width=160,
        height=120,
        frames_per_scene=n_frames,
        objects_per_scene=(3, 3),
        distractors_per_scene=(0, 0),
        distance_m=(0.35, 0.45),
    )
    generate(root, "test", 1, scene, seed=2, workers=1, progress=False, obj_ids=OBJ_IDS)
    torch.manual_seed(0)
    cfg = DCLConfig.tiny()
    ckpt = root / "tiny.pt"
    torch.save(
        {
            "config": cfg.to_dict(),
            "model": DCLNet(cfg).state_dict(),
            "args": {"preset": "tiny"},
            "schedule": {"step": 0},
        },
        ckpt,
    )
    export_artifacts(ckpt, root / "models", root / "art", parity_batches=(1,), threads=1)
    return root


def wait_ready(url: str, timeout_s: float = 60.0, proc: subprocess.Popen | None = None) -> None:
    """Polls /readyz until 200; raises after timeout_s (or when proc exits)."""
    deadline = time.monotonic() + timeout_s
    with httpx.Client(base_url=url, timeout=2) as c:
        while time.monotonic() < deadline:
            if proc is not None and proc.poll() is not None:
                raise RuntimeError(f"the service exited with {proc.returncode}")
            try:
                if c.get("/readyz").status_code == 200:
                    return
            except httpx.TransportError:
                pass
            time.sleep(0.05)
    raise TimeoutError(f"{url} not ready after {timeout_s} s")


class ServiceProcess:
    """``python -m dclpose.service`` on 127.0.0.1:port in a subprocess.

    ``kill()`` is SIGKILL, ``start()`` restarts it.
    """

    def __init__(
        self, artefacts: Path, port: int | None = None, log_path: Path | None = None, extra_env: dict | None = None
    ):
        self.artefacts = artefacts
        self.port = port or free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.log_path = log_path or artefacts / f"service-{self.port}.log"
        self.extra_env = extra_env or {}
        self.proc: subprocess.Popen | None = None

    def start(self, wait: bool = True, timeout_s: float = 60.0) -> ServiceProcess:
        env = {**quiet_env(), **self.extra_env}
        log = open(self.log_path, "ab")
        self.proc = subprocess.Popen(
            [
                "nice",
                "-n",
                "10",
                sys.executable,
                "-m",
                "dclpose.service",
                "--model-dir",
                str(self.artefacts / "art"),
                "--models-dir",
                str(self.artefacts / "models"),
                "--onboard-dir",
                str(self.artefacts / "onboarded"),
                "--host",
                "127.0.0.1",
                "--port",
                str(self.port),
                "--threads",
                "1",
                "--log-format",
                "text",
            ],
            cwd=ROOT,
            env=env,
            stdout=log,
            stderr=subprocess.STDOUT,
            start_new_session=True,
        )
        log.close()
        if wait:
            wait_ready(self.url, timeout_s, self.proc)
        return self

    def kill(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            os.killpg(self.proc.pid, signal.SIGKILL)  # its own session: only the service and its children
            self.proc.wait(10)

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.kill()

    def __enter__(self) -> ServiceProcess:
        return self.start() if self.proc is None else self

    def __exit__(self, *exc) -> None:
        self.stop()


class ThreadServer:
    """An ASGI app served by uvicorn on 127.0.0.1 in a daemon thread, for a ``with`` block."""

    def __init__(self, app, port: int | None = None, lifespan: str = "on", settings=None):
        """With ``settings``, the server is configured as ``python -m dclpose.service`` configures it
        (``dclpose.service.server.uvicorn_config``: header timeout, keep-alive, concurrency limit)."""
        import uvicorn

        self.port = port or free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        if settings is not None:
            from dclpose.service.server import uvicorn_config

            config = uvicorn_config(app, settings, "127.0.0.1", self.port, lifespan=lifespan)
        else:
            config = uvicorn.Config(
                app, host="127.0.0.1", port=self.port, log_config=None, access_log=False, lifespan=lifespan
            )
        self.server = uvicorn.Server(config)
        self.thread = threading.Thread(target=self.server.run, daemon=True)

    def __enter__(self) -> ThreadServer:
        self.thread.start()
        deadline = time.monotonic() + 30
        while not self.server.started:
            if time.monotonic() > deadline or not self.thread.is_alive():
                raise RuntimeError("the test server did not start")
            time.sleep(0.01)
        return self

    def __exit__(self, *exc) -> None:
        self.server.should_exit = True
        self.thread.join(10)


def real_service_app(artefacts: Path):
    """The service's ASGI app on the tiny model (one onnxruntime thread)."""
    from dclpose.service.main import create_app
    from dclpose.service.settings import Settings

    return create_app(
        Settings(
            model_dir=artefacts / "art",
            models_dir=artefacts / "models",
            onboard_dir=artefacts / "onboarded",
            threads=1,
            log_format="text",
        )
    )


class ScriptedApp:
    """A fake ASGI service: answers each request with the next scripted (status, headers, body),
    then repeats the last one; records (method, path, headers) of every request."""

    def __init__(self, script: list[tuple[int, dict, bytes]]):
        self.script = list(script)
        self.requests: list[tuple[str, str, dict]] = []
        self.times: list[float] = []

    async def __call__(self, scope, receive, send):
        if scope["type"] == "lifespan":
            while True:
                msg = await receive()
                if msg["type"] == "lifespan.startup":
                    await send({"type": "lifespan.startup.complete"})
                elif msg["type"] == "lifespan.shutdown":
                    await send({"type": "lifespan.shutdown.complete"})
                    return
        more = True
        while more:
            msg = await receive()
            more = msg.get("more_body", False)
        headers = {k.decode().lower(): v.decode() for k, v in scope["headers"]}
        self.requests.append((scope["method"], scope["path"], headers))
        self.times.append(time.monotonic())
        status, extra, body = self.script[min(len(self.requests), len(self.script)) - 1]
        out = [(k.lower().encode(), str(v).encode()) for k, v in extra.items()]
        out.append((b"content-length", str(len(body)).encode()))
        await send({"type": "http.response.start", "status": status, "headers": out})
        await send({"type": "http.response.body", "body": body})
