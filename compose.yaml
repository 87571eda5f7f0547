# One host: the pose service with the bundled demo model (see deploy/README.md).
#   docker compose up -d --build      # then: curl http://127.0.0.1:8080/readyz
# POSE_THREADS (onnxruntime intra-op threads) matches `cpus`; change both together.
name: dclpose

services:
  pose:
    image: dclpose-service:0.1.0
    build:
      context: .
      args:
        BASE_IMAGE: python:3.11-slim-bookworm
    ports:
      - "127.0.0.1:8080:8080"      # drop "127.0.0.1:" to serve other hosts
    environment:
      POSE_THREADS: "2"
      POSE_MAX_BATCH: "1"
      POSE_LOG_FORMAT: json
      # The /v1 routes need a key: `docker compose up` stops with this message when it is unset,
      # e.g. POSE_API_KEYS="$(openssl rand -hex 32)" docker compose up -d  (or put it in .env)
      POSE_API_KEYS: ${POSE_API_KEYS:?set POSE_API_KEYS to one or more comma-separated API keys}
      POSE_CACHE_DIR: /var/cache/dclpose      # rebuilt feature entries (/models/demo is read-only)
      POSE_MAX_DECODED_MB: "128"              # per request; POSE_MEMORY_POOL_MB for all in flight
      POSE_MEMORY_POOL_MB: "384"              # 384 + idle ~260 MiB fits mem_limit 1g with headroom
      POSE_MAX_CONCURRENT_ONBOARDING: "1"
      MALLOC_ARENA_MAX: "2"
      # Another exported model (manifest.json, *.onnx, features/): mount it and point at it.
      # POSE_MODEL_DIR: /models/mymodel
    volumes:
      - onboarded:/var/lib/dclpose/onboarded  # objects added through POST /v1/objects
      # - ./artifacts/mymodel:/models/mymodel:ro
    cpus: 2
    mem_limit: 1g
    read_only: true
    tmpfs:
      - /tmp
      - /var/cache/dclpose:uid=10001,gid=10001,mode=0700,size=256m
    cap_drop:
      - ALL
    security_opt:
      - no-new-privileges:true
    healthcheck:
      test: ["CMD", "/opt/venv/bin/python", "/opt/dclpose/entrypoint.py", "healthcheck"]
      interval: 15s
      timeout: 5s
      retries: 3
      start_period: 60s
    stop_grace_period: 15s
    restart: unless-stopped

volumes:
  onboarded: {}
