"""The HTTP pose service: FastAPI + onnxruntime, no torch.

    python -m dclpose.service --model-dir artifacts/demo [--host 127.0.0.1 --port 8080 --threads N]

Layout: ``main`` (create_app, lifespan), ``settings`` (POSE_* environment), ``deps``, ``routes/``
(one module per resource), ``engine`` (the request pipeline), ``loader`` (artefacts -> engine),
``network`` (the onnxruntime sessions), ``batcher``, ``catalog`` / ``onboarding`` (objects),
``inputs`` / ``pipeline`` (bytes -> arrays -> poses), ``problems`` (RFC 9457), ``metrics``, ``logs``.
"""
