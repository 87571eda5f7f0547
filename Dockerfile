# dclpose pose service: OpenVINO on the CPU (bf16 on AMX / AVX512-BF16 hosts, fp32 elsewhere), no torch.
# See deploy/README.md.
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
# Only what the serving path needs: `pip install .[openvino]` then finds just the dclpose packages
# copied here (core, runtime, api, service; pyproject's include list is dclpose*), so the base
# dependencies and the openvino extra are installed: no torch, and no OpenCV or scipy either (the
# `cv` extra; images are decoded with Pillow, geometry is numpy).
# One inference runtime: OpenVINO runs both graphs (fp32, and bf16 where the CPU has it: 2x faster
# at equal accuracy, docs/BENCHMARKS.md), so onnxruntime (69 MB) is removed, and of OpenVINO only
# the CPU plugin and the ONNX / IR readers are kept (its GPU / NPU plugins and other frontends are
# 66 MB): the image stays under 400 MB (deploy/container_check.sh measures it).
COPY pyproject.toml README.md ./
COPY dclpose/__init__.py ./dclpose/__init__.py
COPY dclpose/core ./dclpose/core
COPY dclpose/api ./dclpose/api
COPY dclpose/runtime ./dclpose/runtime
COPY dclpose/service ./dclpose/service
COPY deploy/entrypoint.py /opt/dclpose/entrypoint.py
# a one-op graph: the build checks that the stripped OpenVINO still reads and compiles ONNX
COPY deploy/probe.onnx /src/probe.onnx
RUN set -eu; \
    [ -n "${PIP_CERT:-}" ] || unset PIP_CERT; \
    python3 -m venv /opt/venv; \
    /opt/venv/bin/python -m pip install --no-compile ".[openvino]" ; \
    /opt/venv/bin/python -m pip uninstall --yes onnxruntime >/dev/null; \
    /opt/venv/bin/python -m pip uninstall --yes pip setuptools wheel >/dev/null 2>&1 || true; \
    site=$(/opt/venv/bin/python -c "import sysconfig; print(sysconfig.get_paths()['purelib'])"); \
    find "$site/numpy" -depth -type d -name tests -exec rm -rf {} +; \
    ov="$site/openvino"; \
    rm -f "$ov"/libs/libopenvino_intel_gpu_plugin.so "$ov"/libs/libopenvino_intel_npu_plugin.so "$ov"/libs/cache.json; \
    for f in gguf jax paddle pytorch tensorflow tensorflow_lite; do \
        rm -rf "$ov"/libs/libopenvino_${f}_frontend.so* "$ov/frontend/$f"; \
    done; \
    rm -rf "$ov/include"; \
    for m in torch cv2 scipy onnxruntime; do \
        if /opt/venv/bin/python -c "import $m" 2>/dev/null; then echo "$m must not be in the image" >&2; exit 1; fi; \
    done; \
    /opt/venv/bin/python -c "import sys, numpy, openvino, PIL, dclpose.service.main, dclpose.core.imageio, dclpose.core.mesh; \
from dclpose.runtime.sessions import SessionConfig, open_graph; \
open_graph('/src/probe.onnx', SessionConfig(1, backend='openvino')); \
bad = sorted({m.split('.')[0] for m in sys.modules} & {'torch', 'cv2', 'scipy', 'onnxruntime'}); assert not bad, bad; \
print('imports ok (no torch, cv2, scipy or onnxruntime): numpy', numpy.__version__, 'openvino', openvino.__version__, 'Pillow', PIL.__version__)"; \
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
