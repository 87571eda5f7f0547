#!/bin/bash
# One service on one port, driven by two load generators of 8 clients each at once (16 clients in
# all; one generator process of 16 clients is itself a bottleneck on 2 cores). Prints the summed
# objects/s and each generator's status counts and latency.
#   bash bench/two_generators.sh NAME [VAR=value ...]     e.g. w2 POSE_WORKERS=2 POSE_THREADS=1
set -u
name=$1; shift
PORT=${PORT:-18411}
env "$@" .venv/bin/python -m dclpose.service --model-dir artifacts/demo --port $PORT --queue-limit 32 --log-format text --log-level WARNING > runs/two_gen_$name.log 2>&1 &
SP=$!
for i in $(seq 1 120); do sleep 0.5; curl -sf 127.0.0.1:$PORT/readyz >/dev/null && break; done
sleep 3  # every worker loaded
for k in 1 2; do .venv/bin/python bench/load_test.py --url http://127.0.0.1:$PORT --server-pid $SP --bop data/demo/test/000000 --per-target --clients 8 --duration 15 --max-requests 5000 --out runs/two_gen_${name}_$k.json > /dev/null 2>&1 & done
wait $(jobs -p | grep -v $SP) 2>/dev/null
sleep 0.5
python3 - "$name" <<'PY'
import json,sys
n=sys.argv[1]; r=[json.load(open(f'runs/two_gen_{n}_{k}.json'))['phases'][0] for k in (1,2)]
print(n, 'objects/s', round(sum(x['objects_per_s'] if 'objects_per_s' in x else x.get('accepted_objects_per_s',0) for x in r),1), [ {k:v for k,v in x.items() if k in ('objects_per_s','accepted_objects_per_s','status_counts','latency_ms')} for x in r])
PY
kill -TERM $SP; wait $SP 2>/dev/null
