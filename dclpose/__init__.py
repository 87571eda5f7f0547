"""dclpose: DCL-Net 6D object pose, trained in PyTorch and served through ONNX Runtime.

Packages, in data-flow order (the torch side depends on the torch-free side, never the reverse):

- ``dclpose.core``     numpy + Pillow only: conventions, camera, preprocessing, BOP I/O, metrics, ICP.
- ``dclpose.runtime``  torch-free inference: sessions, object catalogue and feature cache, frame → poses.
- ``dclpose.api``      the HTTP wire models (pydantic), shared by the service and the Python client.
- ``dclpose.service``  FastAPI routes, micro-batcher and problem+json around the runtime.
- ``dclpose.clients``  the Python client, batch CLI (HTTP or Ray engine), evaluation, the demo.
- ``dclpose.synth``, ``dclpose.model``, ``dclpose.export``  data generation, training, ONNX export (torch).

``python -m dclpose`` (or the ``dclpose`` command) is the one command-line entry.
"""

__version__ = "0.2.0"
