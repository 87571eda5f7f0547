"""The deployment files: Dockerfile, compose.yaml and deploy/k8s/ parse, validate and agree with
each other and with the service (probe paths, port, threads = CPUs, image name).

The image itself is built and run by deploy/container_check.sh (`make container-check`), not here.
"""

from __future__ import annotations

import importlib.util
import json
import re
import shlex
from pathlib import Path

import kubernetes_validate
import pytest
import yaml

ROOT = Path(__file__).resolve().parents[1]
K8S_DIR = ROOT / "deploy" / "k8s"
K8S_VERSION = "1.30.0"
PORT = 8080


# ---- helpers ----------------------------------------------------------------------------------


def k8s_docs() -> list[tuple[Path, dict]]:
    out = []
    for path in sorted(K8S_DIR.glob("*.yaml")):
        out += [(path, d) for d in yaml.safe_load_all(path.read_text()) if d is not None]
    return out


def k8s_kind(kind: str) -> dict:
    docs = [d for _, d in k8s_docs() if d["kind"] == kind]
    assert len(docs) == 1, f"expected one {kind}, found {len(docs)}"
    return docs[0]


def compose() -> dict:
    return yaml.safe_load((ROOT / "compose.yaml").read_text())


def pose_container() -> dict:
    (c,) = k8s_kind("Deployment")["spec"]["template"]["spec"]["containers"]
    return c


def cpus(q: str | int | float) -> float:
    """A Kubernetes CPU quantity ("2", "500m", 1.5) in CPUs."""
    q = str(q)
    return int(q[:-1]) / 1000 if q.endswith("m") else float(q)


def dockerfile_stages() -> tuple[list[tuple[str, str]], list[list[tuple[str, str]]]]:
    """Returns (instructions before the first FROM, [instructions of each stage]) as (KEYWORD, args),
    with line continuations joined and comments dropped."""
    text = (ROOT / "Dockerfile").read_text()
    logical, buf = [], ""
    for line in text.splitlines():
        s = line.strip()
        if not buf and (not s or s.startswith("#")):
            continue
        if buf and s.startswith("#"):
            continue
        if s.endswith("\\"):
            buf += s[:-1] + " "
            continue
        logical.append(buf + s)
        buf = ""
    pre, stages = [], []
    for ins in logical:
        kw, _, args = ins.partition(" ")
        kw = kw.upper()
        if kw == "FROM":
            stages.append([])
        (stages[-1] if stages else pre).append((kw, args.strip()))
    return pre, stages


def arg_defaults() -> dict[str, str]:
    pre, stages = dockerfile_stages()
    out = {}
    for kw, args in pre + [i for st in stages for i in st]:
        if kw == "ARG" and "=" in args:
            k, v = args.split("=", 1)
            out[k] = v
    return out


def dockerfile_env(stage: list[tuple[str, str]]) -> dict[str, str]:
    env = {}
    for kw, args in stage:
        if kw == "ENV":
            for tok in shlex.split(args):
                k, v = tok.split("=", 1)
                env[k] = v
    return env


def healthcheck_cmd() -> list[str]:
    """The exec-form command of the runtime stage's HEALTHCHECK."""
    _, stages = dockerfile_stages()
    (hc,) = [a for kw, a in stages[-1] if kw == "HEALTHCHECK"]
    options, sep, cmd = hc.partition(" CMD ")
    assert sep and all(o.startswith("--") for o in options.split()), hc
    return json.loads(cmd)


def entrypoint_module():
    spec = importlib.util.spec_from_file_location("dclpose_entrypoint", ROOT / "deploy" / "entrypoint.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def service_client():
    """The service app without its lifespan (no model loaded): a route answers anything but 404."""
    from fastapi.testclient import TestClient

    from dclpose.service.main import create_app
    from dclpose.service.settings import Settings

    return TestClient(create_app(Settings()))


def has_route(client, path: str) -> bool:
    return client.get(path).status_code != 404


# ---- Kubernetes -------------------------------------------------------------------------------


def test_k8s_manifests_validate_against_the_schemas():
    docs = k8s_docs()
    assert {d["kind"] for _, d in docs} >= {"Deployment", "Service", "HorizontalPodAutoscaler"}
    for path, doc in docs:
        try:
            kubernetes_validate.validate(doc, K8S_VERSION, strict=True)
        except kubernetes_validate.ValidationError as e:
            pytest.fail(f"{path.name}: {doc['kind']}: {e.message} at {list(e.path)}")


def test_k8s_probes_hit_routes_of_the_service(service_client):
    c = pose_container()
    assert not has_route(service_client, "/no-such-probe")
    assert c["readinessProbe"]["httpGet"]["path"] == "/readyz"
    assert c["livenessProbe"]["httpGet"]["path"] == "/livez"
    # /livez answers while the model loads; /readyz says 503 until it is loaded and warmed
    assert service_client.get("/livez").status_code == 200
    assert service_client.get("/readyz").status_code == 503
    for probe in ("startupProbe", "readinessProbe", "livenessProbe"):
        if probe in c:
            assert has_route(service_client, c[probe]["httpGet"]["path"])
            assert c[probe]["httpGet"]["port"] in ("http", PORT)


def test_k8s_port_service_and_hpa_agree():
    c, svc, hpa = pose_container(), k8s_kind("Service"), k8s_kind("HorizontalPodAutoscaler")
    dep = k8s_kind("Deployment")
    (port,) = c["ports"]
    assert port["containerPort"] == PORT and port["name"] == "http"
    assert svc["spec"]["ports"][0]["targetPort"] in ("http", PORT)
    labels = dep["spec"]["template"]["metadata"]["labels"]
    assert svc["spec"]["selector"].items() <= labels.items()
    assert dep["spec"]["selector"]["matchLabels"].items() <= labels.items()
    ref = hpa["spec"]["scaleTargetRef"]
    assert (ref["kind"], ref["name"]) == ("Deployment", dep["metadata"]["name"])
    assert hpa["apiVersion"] == "autoscaling/v2"
    (metric,) = hpa["spec"]["metrics"]
    assert metric["resource"]["name"] == "cpu" and metric["resource"]["target"]["type"] == "Utilization"
    assert hpa["spec"]["minReplicas"] <= hpa["spec"]["maxReplicas"]


def test_k8s_cpu_matches_threads_and_runs_as_non_root():
    c = pose_container()
    env = {e["name"]: e.get("value") for e in c["env"]}
    threads = int(env["POSE_THREADS"])
    res = c["resources"]
    assert cpus(res["requests"]["cpu"]) == threads == cpus(res["limits"]["cpu"])
    assert "memory" in res["requests"] and "memory" in res["limits"]
    pod = k8s_kind("Deployment")["spec"]["template"]["spec"]
    assert pod["securityContext"]["runAsNonRoot"] is True
    assert pod["securityContext"]["runAsUser"] == int(arg_defaults()["APP_UID"])
    assert c["securityContext"]["allowPrivilegeEscalation"] is False
    assert c["securityContext"]["capabilities"]["drop"] == ["ALL"]


# ---- compose ----------------------------------------------------------------------------------


def test_compose_matches_k8s_and_the_image():
    svc = compose()["services"]["pose"]
    c = pose_container()
    assert svc["image"] == c["image"]
    env = {k: str(v) for k, v in svc["environment"].items()}
    assert float(svc["cpus"]) == int(env["POSE_THREADS"])
    k8s_env = {e["name"]: e.get("value") for e in c["env"]}
    assert env["POSE_THREADS"] == k8s_env["POSE_THREADS"]
    published = [p.rsplit(":", 1)[-1] for p in svc["ports"]]
    assert str(PORT) in published
    _, stages = dockerfile_stages()
    assert svc["healthcheck"]["test"] == ["CMD", *healthcheck_cmd()]
    for vol in svc["volumes"]:
        assert vol.split(":")[1].startswith("/var/lib/dclpose/") or vol.split(":")[1].startswith("/models/")


# ---- Dockerfile -------------------------------------------------------------------------------


def test_dockerfile_args_stages_and_user():
    pre, stages = dockerfile_stages()
    assert ("ARG", "BASE_IMAGE=python:3.11-slim-bookworm") in pre
    assert len(stages) >= 2, "multi-stage build expected"
    builder, runtime = stages[0], stages[-1]
    assert builder[0][1].startswith("${BASE_IMAGE}") and runtime[0][1].startswith("${BASE_IMAGE}")
    kws = [kw for kw, _ in builder]
    pip_at = next(i for i, (kw, a) in enumerate(builder) if kw == "RUN" and "pip install" in a)
    assert ("ARG", "PIP_CERT") in builder[:pip_at], "ARG PIP_CERT must come before pip install"
    assert "python3 -m venv" in builder[pip_at][1]
    # the base dependencies and the openvino extra only (no torch anywhere), and onnxruntime removed:
    # one inference runtime in the image
    (extras,) = re.findall(r'pip install [^;&|]*\s"?\.\[([a-z,]+)\]"?\s*(?:;|$)', builder[pip_at][1])
    assert extras == "openvino"
    assert re.search(r"pip uninstall --yes onnxruntime", builder[pip_at][1])
    assert "RUN" in kws
    (user,) = [a for kw, a in runtime if kw == "USER"]
    uid = user.split(":")[0]
    uid = arg_defaults().get(uid.strip("${}"), uid)
    assert uid not in ("", "0", "root") and int(uid) > 0
    assert ("EXPOSE", str(PORT)) in runtime
    env = dockerfile_env(runtime)
    assert env["POSE_MODEL_DIR"] == "/models/demo" and env["POSE_PORT"] == str(PORT)
    assert any(kw == "COPY" and "artifacts/demo" in a and env["POSE_MODEL_DIR"] in a for kw, a in runtime)


def test_dockerfile_healthcheck_and_entrypoint_use_one_script():
    _, stages = dockerfile_stages()
    runtime = stages[-1]
    hc = healthcheck_cmd()
    (ep,) = [json.loads(a) for kw, a in runtime if kw == "ENTRYPOINT"]
    assert hc == [*ep, "healthcheck"], "HEALTHCHECK must call the entry script"
    src = (ROOT / "deploy" / "entrypoint.py").read_text()
    assert "/livez" in src and "urllib.request" in src  # stdlib only: no curl in the image


def test_runtime_stage_installs_no_torch():
    _, stages = dockerfile_stages()
    for kw, args in stages[-1]:
        if kw == "RUN":
            assert "pip" not in args and "apt-get" not in args
        assert "torch" not in args.lower()
    # the base dependency set (what `pip install .` installs) is torch-free
    import tomllib

    deps = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["dependencies"]
    assert not [d for d in deps if re.match(r"(torch|pybullet|onnx\b|onnx[<>=!~ ]|trimesh)", d)]


def test_image_gets_neither_opencv_nor_scipy_but_the_make_install_does():
    import tomllib

    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    names = lambda specs: {re.split(r"[<>=!~\[ ;]", s, maxsplit=1)[0].lower() for s in specs}  # noqa: E731
    base, extras = names(project["dependencies"]), project["optional-dependencies"]
    assert not base & {"opencv-python", "opencv-python-headless", "scipy"}, base
    assert {"pillow", "numpy", "onnxruntime"} <= base
    assert names(extras["cv"]) == {"opencv-python-headless", "scipy"}
    # `make setup` / `make test` install the extras named in the Makefile: they hold OpenCV and scipy
    make = (ROOT / "Makefile").read_text()
    # the main venv's install (the STAMP rule); `make test-fast` has its own base-only venv (.venv-fast)
    (installed,) = re.findall(r'\$\(PY\) -m pip install [^\n]*-e "\.\[([a-z,-]+)\]"', make)
    (fast,) = re.findall(r'\$\(FAST_VENV\)/bin/python -m pip install [^\n]*-e "\.\[([a-z,-]+)\]"', make)
    assert fast == "test" and not names(extras["test"]) & {"torch", "opencv-python-headless", "scipy", "pybullet"}
    have = set().union(*(names(extras[e]) for e in installed.split(",")))
    assert names(extras["cv"]) <= have, installed
    # the builder proves it: it refuses cv2 and scipy and imports the service without them
    _, stages = dockerfile_stages()
    (run,) = [a for kw, a in stages[0] if kw == "RUN" and "pip install" in a]
    assert "for m in torch cv2 scipy" in run and "must not be in the image" in run
    check = re.search(r'python -c "(import sys, [^"]*)"', run).group(1)
    assert "dclpose.service.main" in check and not re.search(r"import [^;]*\b(cv2|scipy)\b", check)


def test_dockerignore_keeps_local_state_out():
    lines = {s.strip() for s in (ROOT / ".dockerignore").read_text().splitlines()}
    for name in (".git", ".venv", "data", "runs", "checkpoints", ".pytest_cache"):
        assert name in lines
    # what the Dockerfile copies is not ignored
    assert not {"dclpose", "dclpose/core", "dclpose/api", "dclpose/runtime", "dclpose/service"} & lines
    assert "!artifacts/demo" in lines
    assert {"dclpose/model", "dclpose/export", "dclpose/synth"} <= lines  # the torch side stays out


# ---- the entrypoint's thread count ------------------------------------------------------------


def test_threads_follow_the_cgroup_quota(tmp_path):
    ep = entrypoint_module()
    proc = tmp_path / "cgroup"
    # cgroup v2, limited to 1.5 CPUs: 2 threads; unlimited: None
    v2 = tmp_path / "v2"
    v2.mkdir()
    proc.write_text("0::/\n")
    (v2 / "cpu.max").write_text("150000 100000\n")
    assert ep.cgroup_cpu_limit(v2, proc) == 1.5
    (v2 / "cpu.max").write_text("max 100000\n")
    assert ep.cgroup_cpu_limit(v2, proc) is None
    # cgroup v1
    v1 = tmp_path / "v1"
    (v1 / "cpu,cpuacct").mkdir(parents=True)
    proc.write_text("4:cpu,cpuacct:/\n")
    (v1 / "cpu,cpuacct" / "cpu.cfs_quota_us").write_text("300000\n")
    (v1 / "cpu,cpuacct" / "cpu.cfs_period_us").write_text("100000\n")
    assert ep.cgroup_cpu_limit(v1, proc) == 3.0
    (v1 / "cpu,cpuacct" / "cpu.cfs_quota_us").write_text("-1\n")
    assert ep.cgroup_cpu_limit(v1, proc) is None
    assert ep.cgroup_cpu_limit(tmp_path / "none", proc) is None
    assert ep.container_threads(1.5, 16) == 2
    assert ep.container_threads(2.0, 16) == 2
    assert ep.container_threads(0.5, 16) == 1
    assert ep.container_threads(8.0, 4) == 4
    assert ep.container_threads(None, 3) == 3


def test_threads_env_overrides():
    ep = entrypoint_module()
    assert ep.resolve_threads({"POSE_THREADS": "3"}) == (3, "POSE_THREADS")
    n, source = ep.resolve_threads({})
    assert n >= 1 and source != "POSE_THREADS"


# ---- secrets, cache, memory ---------------------------------------------------------------------


def _mib(q: str) -> float:
    units = {"Ki": 1 / 1024, "Mi": 1, "Gi": 1024, "k": 1e3 / 2**20, "M": 1e6 / 2**20, "G": 1e9 / 2**20}
    for u, f in sorted(units.items(), key=lambda kv: -len(kv[0])):
        if q.endswith(u):
            return float(q[: -len(u)]) * f
    return float(q) / 2**20


def test_k8s_reads_the_api_keys_from_a_required_secret():
    c = pose_container()
    (key,) = [e for e in c["env"] if e["name"] == "POSE_API_KEYS"]
    ref = key["valueFrom"]["secretKeyRef"]
    assert ref["name"] and ref["key"] and not ref.get("optional", False)
    assert "value" not in key
    from dclpose.service.settings import Settings

    assert "api_keys" in Settings.model_fields  # the variable the service reads is POSE_API_KEYS
    text = (ROOT / "deploy" / "README.md").read_text()
    assert f"kubectl create secret generic {ref['name']}" in text and ref["key"] in text


def test_k8s_mounts_a_writable_cache_dir_for_rebuilt_features():
    c = pose_container()
    env = {e["name"]: e.get("value") for e in c["env"]}
    cache_dir = env["POSE_CACHE_DIR"]
    pod = k8s_kind("Deployment")["spec"]["template"]["spec"]
    volumes = {v["name"]: v for v in pod["volumes"]}
    (mount,) = [m for m in c["volumeMounts"] if m["mountPath"] == cache_dir]
    assert "emptyDir" in volumes[mount["name"]] and not mount.get("readOnly", False)
    assert c["securityContext"]["readOnlyRootFilesystem"] is True  # why the cache dir is needed


def test_k8s_memory_limit_covers_the_request_budgets():
    c = pose_container()
    env = {e["name"]: e.get("value") for e in c["env"]}
    limit = _mib(c["resources"]["limits"]["memory"])
    pool, per_request = float(env["POSE_MEMORY_POOL_MB"]), float(env["POSE_MAX_DECODED_MB"])
    idle = 300  # MiB: measured idle RSS 150-260 MiB with the demo model (docs/API.md, "Memory")
    assert 2 * per_request <= pool  # one request at both of its limits fits the pool
    assert idle + pool + 128 <= limit  # + room for request bodies and allocator slack
    assert env["MALLOC_ARENA_MAX"] == "2"
    assert int(env["POSE_MAX_CONCURRENT_ONBOARDING"]) >= 1


def test_compose_needs_an_api_key_and_has_a_cache_tmpfs():
    svc = compose()["services"]["pose"]
    env = svc["environment"]
    assert env["POSE_API_KEYS"].startswith("${POSE_API_KEYS:?")  # `compose up` fails when unset
    assert any(t.split(":")[0] == env["POSE_CACHE_DIR"] for t in svc["tmpfs"])
    assert svc["read_only"] is True
    assert (
        env["POSE_MEMORY_POOL_MB"]
        == {e["name"]: e.get("value") for e in pose_container()["env"]}["POSE_MEMORY_POOL_MB"]
    )


def test_the_image_creates_the_cache_dir_for_the_app_user():
    text = (ROOT / "Dockerfile").read_text()
    assert "POSE_CACHE_DIR=/var/cache/dclpose" in text and "/var/cache/dclpose" in text.split("chown", 1)[1]


def test_the_image_copies_every_package_the_service_imports():
    # the service's layers (tests/test_layering.py): core <- api <- runtime <- service, nothing else
    import ast

    copied = set(re.findall(r"^COPY dclpose/(\w+) ", (ROOT / "Dockerfile").read_text(), re.M))
    needed, todo = set(), ["service"]
    while todo:
        pkg = todo.pop()
        needed.add(pkg)
        for path in (ROOT / "dclpose" / pkg).rglob("*.py"):
            for node in ast.walk(ast.parse(path.read_text())):
                mods = (
                    [a.name for a in node.names]
                    if isinstance(node, ast.Import)
                    else ([node.module] if isinstance(node, ast.ImportFrom) and node.module and not node.level else [])
                )
                for m in mods:
                    parts = m.split(".")
                    if parts[0] == "dclpose" and len(parts) > 1 and parts[1] not in needed | set(todo):
                        todo.append(parts[1])
    assert copied == needed == {"core", "api", "runtime", "service"}, (copied, needed)
