"""A schemathesis campaign against a real service process: every operation of the OpenAPI schema,
all checks, all phases (examples, coverage, fuzzing and the stateful phase that chains the
operations through their links), ``--max-examples`` per operation (docs/API.md, "Hostile input").
Settings in bench/schemathesis.toml (why 422 counts as handled for the two POST bodies).

Starts ``python -m dclpose.service`` on 127.0.0.1 with the demo model (real onnxruntime graphs, real
onboarding into a temporary folder), runs the schemathesis CLI against it, prints its summary and
stops the service. Bounded: a fixed number of examples per operation and a request timeout; the
service log is kept for the 5xx check below.

    .venv/bin/python bench/api_fuzz.py --max-examples 200

The suite's own, shorter run is tests/test_service_schemathesis.py (in-process, fake network).
Exit status: schemathesis's, or 1 if the service logged an unhandled error.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from dclpose.clients.demo import running_service

ROOT = Path(__file__).resolve().parents[1]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--max-examples", type=int, default=200, help="test cases per operation and phase")
    ap.add_argument("--phases", default="examples,coverage,fuzzing,stateful")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=Path("/tmp/dclpose_api_fuzz"), help="reports and the service log")
    args = ap.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    log = args.out / "service.log"
    onboard = Path(tempfile.mkdtemp(prefix="api-fuzz-onboarded-"))
    env = {"POSE_LOG_LEVEL": "INFO", "POSE_ONBOARD_DIR": str(onboard)}
    with running_service(ROOT / "artifacts" / "demo", 1, 240.0, env, log) as url:
        st = Path(sys.executable).with_name("schemathesis")
        opts = f"--checks all --phases {args.phases} --max-examples {args.max_examples} --workers {args.workers}"
        opts += f" --seed {args.seed} --request-timeout 60 --report junit"
        cfg = ROOT / "bench" / "schemathesis.toml"
        run = [
            str(st),
            "--config-file",
            str(cfg),
            "run",
            f"{url}/openapi.json",
            *opts.split(),
            "--report-dir",
            str(args.out),
        ]
        print("$ " + " ".join(run), flush=True)
        t1 = time.monotonic()
        rc = subprocess.run(run, cwd=ROOT).returncode
        print(f"schemathesis exit status {rc} after {time.monotonic() - t1:.0f} s", flush=True)
    unhandled = [ln for ln in log.read_text(errors="replace").splitlines() if "unhandled error" in ln]
    print(f"service log {log}: {len(unhandled)} unhandled errors")
    return rc or (1 if unhandled else 0)


if __name__ == "__main__":
    raise SystemExit(main())
