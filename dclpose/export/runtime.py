"""onnxruntime on the export side: the exported graphs through the service's own runner.

Export parity, the export-time feature cache and ``dclpose.model.predict`` run the graphs through
``dclpose.runtime.network.OnnxNetwork`` (the class the service serves with) on sessions from
``dclpose.runtime.sessions.build_session``, so what export checks is what is served.
``ort_session`` / ``run_pose`` are the benchmarks' bare-session helpers (bench/export_latency.py times
single graphs, int8 variants included). numpy and onnxruntime only: no torch.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import onnxruntime as ort

from dclpose.runtime.network import OnnxNetwork
from dclpose.runtime.sessions import SessionConfig, build_session


def export_network(
    encoder_path, pose_path, n_obs: int, n_model: int, feature_dim: int, threads: int = 1, model_version: str = "export"
) -> OnnxNetwork:
    """Returns an OnnxNetwork of an encoder and a pose graph that are not (yet) an artefact folder:
    `threads` intra-op threads (explicit: onnxruntime's default counts the host's cores)."""
    return OnnxNetwork(
        Path(encoder_path),
        Path(pose_path),
        model_version,
        n_obs,
        n_model,
        feature_dim,
        SessionConfig(threads=int(threads)),
    )


def ort_session(path, threads: int = 1) -> ort.InferenceSession:
    """Returns ``build_session(path)`` with `threads` intra-op threads (the benchmarks' shorthand)."""
    return build_session(path, SessionConfig(threads=int(threads)))


def run_pose(session: ort.InferenceSession, inputs: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Runs a bare session on the inputs it declares (by name); returns {output name: array}.

    For timing single graphs; a pose graph of an artefact folder runs through OnnxNetwork.pose.
    """
    declared = [i.name for i in session.get_inputs()]
    missing = [n for n in declared if n not in inputs]
    if missing:
        raise KeyError(f"the graph needs inputs {missing}")
    feed = {n: np.ascontiguousarray(inputs[n], np.float32) for n in declared}
    names = [o.name for o in session.get_outputs()]
    return dict(zip(names, session.run(names, feed)))
