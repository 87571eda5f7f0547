#!/usr/bin/env bash
# Builds the service image with buildah (no Docker engine needed), inspects it, runs it on
# 127.0.0.1 and checks the poses it returns for rendered frames. Idempotent; every step is
# bounded in time. Usage (as root, from anywhere):
#
#   deploy/container_check.sh            # or: make container-check
#
# Steps: (a) apt-get install buildah + debootstrap if missing; (b) a minimal Debian bookworm base
# image (debootstrap, cached as $BASE_IMAGE_NAME and reused); (c) buildah bud of ./Dockerfile on
# it; (d) the image size, and du of the venv, its largest packages and the model; (e) buildah
# inspect: non-root USER, HEALTHCHECK on /livez, ENTRYPOINT, port 8080; (f) the image's
# ENTRYPOINT + CMD run in a container on 127.0.0.1:<free port> (host network), /readyz awaited,
# the image's HEALTHCHECK command run, then `python -m dclpose.clients.demo --url ...` on the host (.venv;
# it renders the frames with pybullet if missing) posts the frames, and the check fails unless at
# least $MIN_OK_FRACTION of the targets (and >= $MIN_TARGETS targets) are within ADD(-S) < 0.1 d;
# (g) the server stopped by its pid, the container removed, the image removed (KEEP_IMAGE=1 keeps
# it) and dangling layers pruned. The base image is kept.
#
# Also bounded: the image size (MAX_IMAGE_MB, 400) and the cold start, container start to /readyz
# 200 (MAX_COLD_START_S, 3; a start over it is measured once more in a fresh container, both logged,
# and fails only if that one is over too), and the server must say it serves on openvino.
#
# Knobs (environment): IMAGE, BASE_IMAGE_NAME, CA_BUNDLE, PY, READY_TIMEOUT, BUILD_TIMEOUT,
# MIN_OK_FRACTION, MIN_TARGETS, MAX_IMAGE_MB, MAX_COLD_START_S, KEEP_IMAGE, REBUILD_BASE=1 (make
# the base again).
set -euo pipefail

ROOT=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
cd "$ROOT"

IMAGE=${IMAGE:-localhost/dclpose-service:check}
BASE_IMAGE_NAME=${BASE_IMAGE_NAME:-localhost/dclpose-base:bookworm-py311}
CA_BUNDLE=${CA_BUNDLE:-/etc/ssl/certs/ca-certificates.crt}
PY=${PY:-$ROOT/.venv/bin/python}
READY_TIMEOUT=${READY_TIMEOUT:-180}
BUILD_TIMEOUT=${BUILD_TIMEOUT:-1800}
QUERY_TIMEOUT=${QUERY_TIMEOUT:-600}
MIN_OK_FRACTION=${MIN_OK_FRACTION:-0.7}
MIN_TARGETS=${MIN_TARGETS:-5}
MAX_IMAGE_MB=${MAX_IMAGE_MB:-400}
MAX_COLD_START_S=${MAX_COLD_START_S:-3}
KEEP_IMAGE=${KEEP_IMAGE:-0}
NICE=${NICE:-nice -n 10}
B=(buildah --storage-driver vfs)

T0=$SECONDS
WORK=$(mktemp -d /tmp/dclpose-container-check.XXXXXX)
CTR=""
SERVER_PID=""

log() { printf '[container-check %4ds] %s\n' "$((SECONDS - T0))" "$*"; }
fail() { log "FAIL: $*"; exit 1; }

# The processes under the background `buildah run` (its chroot helper, then the server itself).
descendants() {
    local kids k
    kids=$(ps -o pid= --ppid "$1" 2>/dev/null || true)
    for k in $kids; do echo "$k"; descendants "$k"; done
}

service_pids() {
    local p
    for p in $(descendants "$SERVER_PID"); do
        tr "\0" " " <"/proc/$p/cmdline" 2>/dev/null | grep -q -- "-m dclpose.service" && echo "$p"
    done || true
}

stop_server() {
    [ -n "$SERVER_PID" ] || return 0
    local pids p
    # SIGTERM to the service process itself (uvicorn shuts down gracefully), then to buildah
    pids=$(service_pids)
    if [ -n "$pids" ]; then
        log "stopping the server (pid $(echo $pids), under buildah run pid $SERVER_PID)"
        kill -TERM $pids 2>/dev/null || true
    fi
    for _ in $(seq 1 60); do kill -0 "$SERVER_PID" 2>/dev/null || break; sleep 0.25; done
    if kill -0 "$SERVER_PID" 2>/dev/null; then
        log "buildah run (pid $SERVER_PID) still there after 15 s: killing it"
        pids="$(descendants "$SERVER_PID")"
        kill -TERM "$SERVER_PID" 2>/dev/null || true
        sleep 2
        kill -KILL "$SERVER_PID" $pids 2>/dev/null || true
    fi
    wait "$SERVER_PID" 2>/dev/null || true
    SERVER_PID=""
}

cleanup() {
    local rc=$?
    stop_server
    if [ -n "$CTR" ]; then
        "${B[@]}" rm "$CTR" >/dev/null 2>&1 || true
    fi
    if [ "$KEEP_IMAGE" != 1 ] && command -v buildah >/dev/null; then
        "${B[@]}" rmi "$IMAGE" >/dev/null 2>&1 || true
    fi
    command -v buildah >/dev/null && "${B[@]}" rmi --prune >/dev/null 2>&1 || true
    if [ "$rc" = 0 ]; then
        log "PASS (wall time $((SECONDS - T0)) s)"
    else
        if [ -s "$WORK/server.log" ]; then log "server log (last lines):"; tail -15 "$WORK/server.log"; fi
        log "failed with code $rc (wall time $((SECONDS - T0)) s)"
    fi
    rm -rf "$WORK"
    exit "$rc"
}
trap cleanup EXIT
trap 'exit 130' INT TERM

[ "$(id -u)" = 0 ] || fail "run as root (buildah with vfs storage and chroot isolation, apt-get)"
[ -x "$PY" ] || fail "no $PY: run 'make setup' first (the host renders and scores the frames)"

# (a) tools ------------------------------------------------------------------------------------
if ! command -v buildah >/dev/null || ! command -v debootstrap >/dev/null; then
    log "(a) installing buildah and debootstrap"
    timeout 300 apt-get update -qq
    DEBIAN_FRONTEND=noninteractive timeout 600 apt-get install -y -qq buildah debootstrap >/dev/null
fi
log "(a) $(buildah --version)"

# (b) the base image: minimal Debian bookworm with python3 + venv, made once --------------------
if [ "${REBUILD_BASE:-0}" = 1 ]; then "${B[@]}" rmi "$BASE_IMAGE_NAME" >/dev/null 2>&1 || true; fi
if "${B[@]}" inspect --type image "$BASE_IMAGE_NAME" >/dev/null 2>&1; then
    log "(b) reusing the base image $BASE_IMAGE_NAME"
else
    log "(b) building the base image $BASE_IMAGE_NAME with debootstrap"
    mkdir -p "$WORK/base/root"
    timeout 900 $NICE debootstrap --variant=minbase --include=python3,python3-venv,ca-certificates \
        bookworm "$WORK/base/root" http://deb.debian.org/debian >"$WORK/debootstrap.log" 2>&1 \
        || { tail -20 "$WORK/debootstrap.log"; fail "debootstrap"; }
    # what a container never needs: the downloaded .debs, apt lists, docs, man pages, locales
    rm -rf "$WORK/base/root"/var/cache/apt/archives/*.deb "$WORK/base/root"/var/lib/apt/lists/* \
           "$WORK/base/root"/usr/share/doc/* "$WORK/base/root"/usr/share/man/* \
           "$WORK/base/root"/usr/share/info/* "$WORK/base/root"/usr/share/locale/*
    tar -C "$WORK/base/root" -cf "$WORK/base/rootfs.tar" .
    rm -rf "$WORK/base/root"
    printf 'FROM scratch\nADD rootfs.tar /\nENV LANG=C.UTF-8\nCMD ["python3"]\n' >"$WORK/base/Dockerfile"
    timeout 600 "${B[@]}" bud --quiet --format docker --isolation chroot -t "$BASE_IMAGE_NAME" \
        -f "$WORK/base/Dockerfile" "$WORK/base" >/dev/null
    rm -f "$WORK/base/rootfs.tar"
fi
BASE_CTR=$("${B[@]}" from --pull=never --quiet "$BASE_IMAGE_NAME")
log "(b) base: $(timeout 60 "${B[@]}" run --isolation chroot "$BASE_CTR" -- python3 --version 2>&1 || true)"
"${B[@]}" rm "$BASE_CTR" >/dev/null

# (c) the project image ------------------------------------------------------------------------
CA_ARGS=()
if [ -f "$CA_BUNDLE" ]; then
    CA_ARGS=(-v "$CA_BUNDLE:/run/host-ca.crt:ro" --build-arg PIP_CERT=/run/host-ca.crt)
fi
log "(c) building $IMAGE from Dockerfile (BASE_IMAGE=$BASE_IMAGE_NAME)"
TB=$SECONDS
timeout "$BUILD_TIMEOUT" $NICE "${B[@]}" bud --format docker --isolation chroot --network host \
    --pull=never "${CA_ARGS[@]}" --build-arg BASE_IMAGE="$BASE_IMAGE_NAME" \
    -t "$IMAGE" -f Dockerfile . >"$WORK/build.log" 2>&1 \
    || { tail -40 "$WORK/build.log"; fail "buildah bud"; }
grep -E "imports ok|Successfully installed" "$WORK/build.log" | sed 's/^/    /' | cut -c1-400
log "(c) built in $((SECONDS - TB)) s"

# (d) size ---------------------------------------------------------------------------------------
SIZE=$("${B[@]}" images --format '{{.Size}}' "$IMAGE" | head -1)
BASE_SIZE=$("${B[@]}" images --format '{{.Size}}' "$BASE_IMAGE_NAME" | head -1)
log "(d) image size: $SIZE (base image $BASE_SIZE)"
# buildah prints e.g. "378 MB" (decimal units): the bound is checked on that figure
SIZE_MB=$(python3 -c 'import re, sys
m = re.fullmatch(r"\s*([0-9.]+)\s*([kMG]?B)\s*", sys.argv[1])
print(round(float(m[1]) * {"B": 1e-6, "kB": 1e-3, "MB": 1.0, "GB": 1e3}[m[2]]) if m else "")' "$SIZE")
[ -n "$SIZE_MB" ] || fail "could not read the image size from '$SIZE'"
[ "$SIZE_MB" -le "$MAX_IMAGE_MB" ] || fail "the image is $SIZE_MB MB, over the $MAX_IMAGE_MB MB bound"
log "(d) $SIZE_MB MB <= $MAX_IMAGE_MB MB"
# where the rest goes: the venv and its largest packages, the model (du -sm inside the image)
SIZE_CTR=$("${B[@]}" from --pull=never --quiet "$IMAGE")
timeout 120 "${B[@]}" run --isolation chroot "$SIZE_CTR" -- sh -c \
    'du -sm /opt/venv /models | awk "{printf \"%s %s MB; \", \$2, \$1}"; echo;
     cd /opt/venv/lib/python3*/site-packages && du -sm -- * | sort -rn | head -8 |
     awk "{printf \"%s %s MB; \", \$2, \$1}"; echo' 2>&1 | sed 's/^/    /' || log "(d) note: could not measure the venv"
"${B[@]}" rm "$SIZE_CTR" >/dev/null

# (e) metadata that buildah run does not apply: check it here --------------------------------
"${B[@]}" inspect --type image "$IMAGE" >"$WORK/inspect.json"
python3 - "$WORK/inspect.json" >"$WORK/entry.txt" <<'EOF'
import json, sys
cfg = json.load(open(sys.argv[1]))["Docker"]["config"]
def die(msg):
    sys.exit(f"image metadata: {msg}")
user = cfg.get("User") or ""
if user.split(":")[0] in ("", "0", "root"):
    die(f"USER is {user!r}, not a non-root user")
hc = (cfg.get("Healthcheck") or {}).get("Test") or []
if not hc or hc[0] not in ("CMD", "CMD-SHELL") or "healthcheck" not in " ".join(hc):
    die(f"HEALTHCHECK missing or unexpected: {hc}")
entry, cmd = cfg.get("Entrypoint") or [], cfg.get("Cmd") or []
if not entry and not cmd:
    die("no ENTRYPOINT/CMD")
if "8080/tcp" not in (cfg.get("ExposedPorts") or {}):
    die(f"port 8080 not exposed: {cfg.get('ExposedPorts')}")
env = dict(e.split("=", 1) for e in cfg.get("Env") or [])
if not env.get("POSE_MODEL_DIR"):
    die("POSE_MODEL_DIR not set")
print(f"    USER {user}; ENTRYPOINT {entry}; CMD {cmd}; EXPOSE {list(cfg['ExposedPorts'])}", file=sys.stderr)
print(f"    HEALTHCHECK {hc} interval {(cfg['Healthcheck'].get('Interval') or 0) / 1e9:.0f} s", file=sys.stderr)
print(f"    POSE_MODEL_DIR={env['POSE_MODEL_DIR']}", file=sys.stderr)
print(user)                      # line 1: the user to run as
print("\x1f".join(entry + cmd))  # line 2: the command the image runs
print("\x1f".join(hc[1:]))       # line 3: the health check command
EOF
RUN_USER=$(sed -n 1p "$WORK/entry.txt")
IFS=$'\x1f' read -r -a ENTRY_CMD <<<"$(sed -n 2p "$WORK/entry.txt")"
IFS=$'\x1f' read -r -a HEALTH_CMD <<<"$(sed -n 3p "$WORK/entry.txt")"
log "(e) metadata ok"

# (f) run the image's entry command on 127.0.0.1 and query it ----------------------------------
PORT=$(python3 -c 'import socket; s = socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])')
SERVER_LOG="$WORK/server.log"
URL="http://127.0.0.1:$PORT"

start_fresh() {  # a fresh working container of the image, its entry command started; sets COLD_MS
    CTR=$("${B[@]}" from --pull=never --quiet "$IMAGE")
    # buildah run applies the image's Env but not USER/CMD: set host and port on this working
    # container only, and run ENTRYPOINT + CMD as the image's user.
    "${B[@]}" config --env POSE_HOST=127.0.0.1 --env POSE_PORT="$PORT" --env POSE_LOG_FORMAT=text "$CTR"
    # Flush what the build just wrote (the image's layers, hundreds of MB) before the clock starts:
    # the cold start measured is the container's, not the container's competing with the writeback.
    sync
    log "(f) starting '${ENTRY_CMD[*]}' as user $RUN_USER on 127.0.0.1:$PORT"
    "${B[@]}" run --isolation chroot --network host --user "$RUN_USER" "$CTR" -- "${ENTRY_CMD[@]}" \
        >"$SERVER_LOG" 2>&1 &
    SERVER_PID=$!
    local tr=$SECONDS tr_ns
    tr_ns=$(date +%s%N)
    until [ "$(curl -s -o /dev/null -w '%{http_code}' --max-time 2 "$URL/readyz" || true)" = 200 ]; do
        kill -0 "$SERVER_PID" 2>/dev/null || { cat "$SERVER_LOG"; fail "the server exited before it was ready"; }
        [ $((SECONDS - tr)) -lt "$READY_TIMEOUT" ] || { tail -20 "$SERVER_LOG"; fail "not ready after $READY_TIMEOUT s"; }
        sleep 0.05
    done
    COLD_MS=$((($(date +%s%N) - tr_ns) / 1000000))
    log "(f) ready after $COLD_MS ms (cold start: container start to /readyz 200): $(curl -s --max-time 5 "$URL/readyz")"
    grep -E "^entrypoint:" "$SERVER_LOG" | sed 's/^/    /'
    grep -iE "loaded .* objects usable" "$SERVER_LOG" | sed 's/^/    /' | cut -c1-300 || true
}

start_fresh
grep -qE "loaded .* on openvino/" "$SERVER_LOG" || fail "the image did not serve on openvino (see the 'loaded' line)"
if [ "$COLD_MS" -gt $((MAX_COLD_START_S * 1000)) ]; then
    # One more fresh container before failing: on this shared 2-core VM the same image started in
    # 1.96-2.0 s idle and 2.7-3.1 s right after the test suite (2026-12-23). Both figures are logged;
    # the check fails when the second start is over the bound too.
    FIRST_MS=$COLD_MS
    log "(f) cold start $FIRST_MS ms, over the ${MAX_COLD_START_S} s bound: once more in a fresh container"
    stop_server
    "${B[@]}" rm "$CTR" >/dev/null
    start_fresh
    [ "$COLD_MS" -le $((MAX_COLD_START_S * 1000)) ] \
        || fail "cold start $FIRST_MS then $COLD_MS ms, over the ${MAX_COLD_START_S} s bound (a loaded machine? MAX_COLD_START_S=...)"
fi

timeout 30 "${B[@]}" run --isolation chroot --network host --user "$RUN_USER" "$CTR" -- "${HEALTH_CMD[@]}" \
    || fail "the image's HEALTHCHECK command failed"
log "(f) HEALTHCHECK command ('${HEALTH_CMD[*]}') exits 0"

log "(f) posting rendered frames: python -m dclpose.clients.demo --url $URL"
timeout "$QUERY_TIMEOUT" $NICE "$PY" -m dclpose.clients.demo --url "$URL" | tee "$WORK/demo.txt" \
    || fail "clients.demo failed"
read -r N_OK N_ALL < <(sed -nE 's/^([0-9]+) of ([0-9]+) targets within ADD\(-S\) < 0\.1 d.*/\1 \2/p' "$WORK/demo.txt") || true
[ -n "${N_ALL:-}" ] || fail "no summary line in the clients.demo output"
python3 - "$N_OK" "$N_ALL" "$MIN_OK_FRACTION" "$MIN_TARGETS" <<'EOF' || fail "pose accuracy below the bound"
import sys
ok, n, frac, min_n = int(sys.argv[1]), int(sys.argv[2]), float(sys.argv[3]), int(sys.argv[4])
print(f"    {ok}/{n} = {ok / max(n, 1):.0%} of targets within ADD(-S) < 0.1 d (bound: >= {frac:.0%}, >= {min_n} targets)")
sys.exit(0 if n >= min_n and ok >= frac * n else 1)
EOF

for p in $(service_pids); do
    log "(f) server pid $p memory: $(grep -E '^(VmHWM|VmRSS)' "/proc/$p/status" | tr -s ' \t' ' ' | paste -sd ';')"
done

# (g) stop and clean up (the EXIT trap does the rest) -------------------------------------------
stop_server
sleep 0.5
if curl -s -o /dev/null --max-time 2 "$URL/livez"; then
    fail "the server still answers after it was stopped"
fi
log "(g) server stopped; port $PORT closed"
grep -E "Application shutdown complete|Finished server process" "$SERVER_LOG" | sed 's/^/    /' \
    || log "(g) note: no graceful-shutdown line in the server log"
