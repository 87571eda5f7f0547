"""Export: a trained DCLNet checkpoint -> ONNX graphs, feature cache and manifest for the service.

    from dclpose.export import export_artifacts
    manifest = export_artifacts("runs/demo/best.pt", "data/demo/models", "artifacts/demo")

or ``python -m dclpose.export.cli --help``. See export/README.md for the exporter / opset choice.
Names are imported lazily, so ``dclpose.export.runtime`` (numpy + onnxruntime only) does not pull in torch.
"""

from importlib import import_module

_LAZY = {
    "export_artifacts": "dclpose.export.pipeline",
    "check_parity": "dclpose.export.parity",
    "ParityError": "dclpose.export.parity",
    "ParityReport": "dclpose.export.parity",
    "Tolerances": "dclpose.export.parity",
}

__all__ = list(_LAZY)


def __getattr__(name):
    if name in _LAZY:
        return getattr(import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'export' has no attribute {name!r}")
