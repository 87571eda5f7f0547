#!/usr/bin/env bash
# Side-by-side service latency and throughput of two checkouts of this project, alternated in
# rounds so both see the same machine minutes (this VM's speed drifts over the day).
#
# Usage:
#   git worktree add /tmp/base <commit>                 # the "before" checkout
#   bash bench/service_ab.sh /tmp/base runs/ab [ROUNDS]
#
# Per round, for "base" (the other checkout, with uvloop hidden when it predates the uvloop
# dependency: BASE_HIDE_UVLOOP=1), "head" (this checkout), "head_asyncio" (this checkout with uvloop
# hidden: asyncio's loop), "head_t1" (one graph thread) and "head_w2" (POSE_WORKERS=2 processes of
# one graph thread each; server CPU summed over the workers), "head_ov" / "head_ort" (this checkout
# with the pose graph on OpenVINO fp32 / onnxruntime fp32, whatever auto picks here): the demo
# test frame's objects one per request, cropped by the Python client (bench/load_test.py
# --per-target), 1 client then 16 clients, 15 s each, the server started by load_test on 127.0.0.1.
# VARIANTS (default all five) picks some. Writes one JSON per run into OUT and prints load_test's table rows. Then the pose graph alone
# (bench/infer_streams.py), for the end-to-end / graph ratio of the same minutes.
set -euo pipefail
BASE=${1:?usage: service_ab.sh BASE_CHECKOUT OUT_DIR [ROUNDS]}
OUT=${2:?usage: service_ab.sh BASE_CHECKOUT OUT_DIR [ROUNDS]}
ROUNDS=${3:-2}
HEAD=$(cd "$(dirname "$0")/.." && pwd)
PY=${PY:-$HEAD/.venv/bin/python}
DATA=${DATA:-$HEAD/data/demo/test/000000}
DURATION=${DURATION:-15}
mkdir -p "$OUT"
OUT=$(cd "$OUT" && pwd)
HIDE=$(mktemp -d)
printf 'raise ImportError("hidden by bench/service_ab.sh")\n' > "$HIDE/uvloop.py"
trap 'rm -rf "$HIDE"' EXIT

run() {  # name checkout clients graph-threads [env...]
    local name=$1 dir=$2 clients=$3 threads=$4
    shift 4
    local pp=""
    if { [ "$name" = base ] && [ "${BASE_HIDE_UVLOOP:-1}" = 1 ]; } || [ "$name" = head_asyncio ]; then pp=$HIDE; fi
    # each checkout's own dclpose for the load generator too (its client builds the requests: the
    # installed package is this checkout's, whose requests an older service may refuse)
    pp="$dir${pp:+:$pp}"
    (cd "$dir" && env PYTHONPATH="$pp" "$@" "$PY" bench/load_test.py --serve artifacts/demo --threads "$threads" --bop "$DATA" \
        --per-target --clients "$clients" --duration "$DURATION" --max-requests 5000 \
        --out "$OUT/${name}_c${clients}_r${ROUND}.json" | tail -1 | sed "s/^/$name c=$clients r$ROUND: /")
}

echo "start $(date -u +%FT%TZ), load average $(cut -d' ' -f1-3 /proc/loadavg)"
VARIANTS=${VARIANTS:-base head head_asyncio head_t1 head_w2}
variant() {  # name clients
    case $1 in
        base) run base "$BASE" "$2" 2 ;;
        head) run head "$HEAD" "$2" 2 ;;
        head_asyncio) run head_asyncio "$HEAD" "$2" 2 ;;
        head_t1) run head_t1 "$HEAD" "$2" 1 ;;
        head_w2) run head_w2 "$HEAD" "$2" 1 POSE_WORKERS=2 ;;
        head_ov) run head_ov "$HEAD" "$2" 2 POSE_BACKEND=openvino POSE_PRECISION=fp32 ;;
        head_ort) run head_ort "$HEAD" "$2" 2 POSE_BACKEND=onnxruntime POSE_PRECISION=fp32 ;;
        *) echo "unknown variant $1" >&2; exit 2 ;;
    esac
}
for ROUND in $(seq 1 "$ROUNDS"); do
    for clients in 1 16; do
        for v in $VARIANTS; do variant "$v" "$clients"; done
    done
done
(cd "$HEAD" && "$PY" bench/infer_streams.py --artifacts artifacts/demo --seconds 4 --reps 60 | tail -6)
echo "end $(date -u +%FT%TZ), load average $(cut -d' ' -f1-3 /proc/loadavg)"
