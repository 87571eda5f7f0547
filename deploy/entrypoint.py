"""Entry point of the container image (standard library only, so it runs before anything is imported).

Usage (the image's ENTRYPOINT is ``python /opt/dclpose/entrypoint.py``):
    entrypoint.py [serve] [python -m dclpose.service flags...]   start the service (the default)
    entrypoint.py healthcheck                          exit 0 if GET /livez answers 200 (HEALTHCHECK)
    entrypoint.py threads                              print the inference threads serve would use

serve runs ``python -m dclpose.service --host $POSE_HOST --port $POSE_PORT`` (defaults 0.0.0.0 and 8080)
with the model folder from POSE_MODEL_DIR (the image sets /models/demo) and, unless POSE_THREADS
is set, POSE_THREADS set to the CPUs this container may use: the cgroup CPU quota (cpu.max, or
cpu.cfs_quota_us / cpu.cfs_period_us on cgroup v1) rounded up, capped by the CPUs in the affinity
mask. Flags given after ``serve`` are passed on and override the environment. The process execs
into the service, so signals (SIGTERM from docker stop / the kubelet) reach uvicorn directly.
"""

from __future__ import annotations

import math
import os
import sys
import urllib.error
import urllib.request
from pathlib import Path

CGROUP_ROOT = Path("/sys/fs/cgroup")


def _cgroup_paths(proc_cgroup: Path) -> dict[str, str]:
    """Returns {controller: path} from /proc/self/cgroup ('' is the unified v2 hierarchy)."""
    out: dict[str, str] = {}
    try:
        for line in proc_cgroup.read_text().splitlines():
            parts = line.split(":", 2)
            if len(parts) == 3:
                for ctrl in parts[1].split(","):
                    out[ctrl] = parts[2].lstrip("/")
    except OSError:
        pass
    return out


def cgroup_cpu_limit(root: Path = CGROUP_ROOT, proc_cgroup: Path = Path("/proc/self/cgroup")) -> float | None:
    """Returns the CPU quota of this process's cgroup in CPUs (e.g. 1.5), or None when unlimited."""
    rel = _cgroup_paths(proc_cgroup)
    # cgroup v2: "<quota> <period>" or "max <period>"; inside a container's cgroup namespace the
    # file sits at the root, outside it under the process's own path.
    for d in (root / rel.get("", ""), root):
        f = d / "cpu.max"
        if f.is_file():
            try:
                quota, period = f.read_text().split()[:2]
            except (OSError, ValueError):
                return None
            return None if quota == "max" else int(quota) / int(period)
    # cgroup v1: cpu.cfs_quota_us is -1 when unlimited
    for name in ("cpu", "cpu,cpuacct", "cpuacct,cpu"):
        for d in (root / name / rel.get("cpu", ""), root / name):
            q, p = d / "cpu.cfs_quota_us", d / "cpu.cfs_period_us"
            if q.is_file() and p.is_file():
                try:
                    quota, period = int(q.read_text()), int(p.read_text())
                except (OSError, ValueError):
                    return None
                return None if quota <= 0 or period <= 0 else quota / period
    return None


def affinity_cpus() -> int:
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)


def container_threads(quota_cpus: float | None, affinity: int) -> int:
    """The intra-op threads for a CPU quota (None = unlimited) and an affinity mask of `affinity` CPUs."""
    if quota_cpus is None:
        return affinity
    return max(1, min(affinity, math.ceil(quota_cpus - 1e-9)))


def resolve_threads(env: dict[str, str] | None = None) -> tuple[int, str]:
    """Returns (threads, where from): POSE_THREADS if set, else the container's CPUs."""
    env = os.environ if env is None else env
    given = env.get("POSE_THREADS", "").strip()
    if given:
        return int(given), "POSE_THREADS"
    quota = cgroup_cpu_limit()
    n = container_threads(quota, affinity_cpus())
    return n, (f"cgroup quota {quota:.2f} CPUs" if quota is not None else "CPU affinity")


def serve(args: list[str]) -> int:
    threads, source = resolve_threads()
    env = dict(os.environ, POSE_THREADS=str(threads))
    host = env.get("POSE_HOST", "0.0.0.0")
    port = env.get("POSE_PORT", "8080")
    cmd = [sys.executable, "-m", "dclpose.service", "--host", host, "--port", port, *args]
    print(f"entrypoint: inference threads {threads} ({source}); exec {' '.join(cmd[1:])}", file=sys.stderr, flush=True)
    os.execve(sys.executable, cmd, env)
    return 127  # not reached


def healthcheck(timeout_s: float = 3.0) -> int:
    port = os.environ.get("POSE_PORT", "8080")
    try:
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/livez", timeout=timeout_s) as r:
            return 0 if r.status == 200 else 1
    except (urllib.error.URLError, OSError) as e:
        print(f"healthcheck: {e}", file=sys.stderr)
        return 1


def main(argv: list[str]) -> int:
    if argv and argv[0] == "healthcheck":
        return healthcheck()
    if argv and argv[0] == "threads":
        n, source = resolve_threads()
        print(f"{n} ({source})")
        return 0
    if argv and argv[0] == "serve":
        argv = argv[1:]
    return serve(argv)


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
