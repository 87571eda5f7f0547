# dclpose pose service: onnxruntime on the CPU, no torch. See deploy/README.md.
#
#   docker build -t dclpose-service .
#   docker run --rm -p 8080:8080 --cpus 2 dclpose-service
#
# BASE_IMAGE must provide python3 (3.10+) with the venv module; the runtime stage uses the same
# base so the venv's interpreter link resolves. deploy/container_check.sh builds it on a minimal
# Debian bookworm root instead (no image registry there).
ARG BASE_IMAGE=python:3.11-slim-bookworm

# ---- builder: a venv with the serving dependencies and the torch-free dclpose packages ----------
FROM ${BASE_IMAGE} AS builder
# A CA bundle for pip where the package index is reached through a custom CA (mount it into the
# build and pass its path); unset, pip uses its own bundle.
ARG PIP_CERT
ENV PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PIP_NO_CACHE_DIR=1 \
    PYTHONDONTWRITEBYTECODE=1
WORKDIR /src
# Only what the serving path needs: `pip install .` then finds just the dclpose packages copied
# here (core, runtime, api, service; pyproject's include list is dclpose*), so the base dependencies are installed and no extra: no torch, and
# no OpenCV or scipy either (the `cv` extra; images are decoded with Pillow, geometry is numpy).
COPY pyproject.toml README.md ./
COPY dclpose/__init__.py ./dclpose/__init__.py
COPY dclpose/core ./dclpose/core
COPY dclpose/api ./dclpose/api
COPY dclpose/runtime ./dclpose/runtime
COPY dclpose/service ./dclpose/service
COPY deploy/entrypoint.py /opt/dclpose/entrypoint.py
RUN set -eu; \
    [ -n "${PIP_CERT:-}" ] || unset PIP_CERT; \
    python3 -m venv /opt/venv; \
    /opt/venv/bin/python -m pip install --no-compile . ; \
    /opt/venv/bin/python -m pip uninstall --yes pip setuptools wheel >/dev/null 2>&1 || true; \
    site=$(/opt/venv/bin/python -c "import sysconfig; print(sysconfig.get_paths()['purelib'])"); \
    find "$site/numpy" -depth -type d -name tests -exec rm -rf {} +; \
    rm -rf "$site/onnxruntime/transformers" "$site/onnxruntime/quantization" "$site/onnxruntime/tools"; \
    for m in torch cv2 scipy; do \
        if /opt/venv/bin/python -c "import $m" 2>/dev/null; then echo "$m must not be in the image" >&2; exit 1; fi; \
    done; \
    /opt/venv/bin/python -c "import sys, numpy, onnxruntime, PIL, dclpose.service.main, dclpose.core.imageio, dclpose.core.mesh; \
bad = sorted({m.split('.')[0] for m in sys.modules} & {'torch', 'cv2', 'scipy'}); assert not bad, bad; \
print('imports ok (no torch, cv2 or scipy): numpy', numpy.__version__, 'onnxruntime', onnxruntime.__version__, 'Pillow', PIL.__version__)"; \
    /opt/venv/bin/python -m compileall -q -j 0 /opt/venv/lib /opt/dclpose >/dev/null

# ---- runtime ----------------------------------------------------------------------------------
FROM ${BASE_IMAGE} AS runtime
ARG APP_UID=10001
RUN set -eu; \
    groupadd --system --gid ${APP_UID} dclpose; \
    useradd --system --uid ${APP_UID} --gid ${APP_UID} --no-create-home --home-dir /nonexistent \
        --shell /usr/sbin/nologin dclpose; \
    mkdir -p /var/lib/dclpose/onboarded /var/cache/dclpose; \
    chown -R ${APP_UID}:${APP_UID} /var/lib/dclpose /var/cache/dclpose
COPY --from=builder /opt /opt
# The bundled demo model; mount another export folder and point POSE_MODEL_DIR at it.
COPY artifacts/demo /models/demo
ENV PATH=/opt/venv/bin:$PATH \
    PYTHONUNBUFFERED=1 \
    POSE_MODEL_DIR=/models/demo \
    POSE_ONBOARD_DIR=/var/lib/dclpose/onboarded \
    POSE_CACHE_DIR=/var/cache/dclpose \
    MALLOC_ARENA_MAX=2 \
    POSE_HOST=0.0.0.0 \
    POSE_PORT=8080 \
    POSE_LOG_FORMAT=json
WORKDIR /opt/dclpose
USER ${APP_UID}:${APP_UID}
EXPOSE 8080
HEALTHCHECK --interval=15s --timeout=5s --start-period=60s --retries=3 \
    CMD ["/opt/venv/bin/python", "/opt/dclpose/entrypoint.py", "healthcheck"]
ENTRYPOINT ["/opt/venv/bin/python", "/opt/dclpose/entrypoint.py"]
CMD ["serve"]
