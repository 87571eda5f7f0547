"""The two ONNX graphs behind one small interface, ``PoseNetwork`` (route tests use a fake).

One compiled graph per graph per process (``dclpose.runtime.sessions.open_graph``), with explicit
thread counts: onnxruntime's default counts the host's cores, not the container's. The pose graph
runs on the session config's backend and precision; the object encoder on the same backend at fp32
(its features are cached and must not depend on a speed setting). Inputs are fed by the names each graph declares,
so a pose graph that does not read ``points_model`` (the direct head) is not given it. Every R
leaves here re-orthonormalised in float64 (``project_to_so3``): a bf16 graph's is off SO(3) by
up to a few per cent, an fp32 graph's by ~1e-7.
"""

from __future__ import annotations

import logging
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Protocol

import numpy as np

from dclpose.core.rotations import project_to_so3
from dclpose.runtime.sessions import SessionConfig, open_graph, session_options  # noqa: F401 (re-exported)

log = logging.getLogger(__name__)

POSE_OUTPUTS = ("R", "t_norm", "conf_obs", "pose_confidence")


class PoseNetwork(Protocol):
    """What the service needs from the network; shapes in the docstrings of OnnxNetwork."""

    model_version: str
    n_obs: int
    n_model: int
    feature_dim: int
    max_graph_batch: int | None

    def encode(self, points_model: np.ndarray, colors_model: np.ndarray) -> np.ndarray: ...

    def pose(
        self, points_obs: np.ndarray, colors_obs: np.ndarray, model_features: np.ndarray, points_model: np.ndarray
    ) -> dict[str, np.ndarray]: ...


class OnnxNetwork:
    """The object encoder and the pose graph of one artefact folder."""

    def __init__(
        self,
        encoder_path: Path,
        pose_path: Path,
        model_version: str,
        n_obs: int,
        n_model: int,
        feature_dim: int,
        session: SessionConfig = SessionConfig(),
    ):
        self.session_config = session = session.resolved()
        # Both graphs compile at once: each backend's compile releases the GIL, and the two are
        # most of a service's start (measured in commit dafbf8d's message). A failure of either
        # raises here, as it would one at a time.
        with ThreadPoolExecutor(max_workers=2, thread_name_prefix="open-graph") as pool:
            encoder = pool.submit(open_graph, encoder_path, session, fp32=True)
            pose_graph = pool.submit(open_graph, pose_path, session)
            self.encoder, self.pose_graph = encoder.result(), pose_graph.result()
        self.backend, self.precision = session.backend, session.precision
        self.model_version = model_version
        self.n_obs, self.n_model, self.feature_dim = n_obs, n_model, feature_dim
        self.threads = session.intra_op_threads
        self.pose_inputs = list(self.pose_graph.input_names)
        self.encoder_inputs = list(self.encoder.input_names)
        outputs = list(self.pose_graph.output_names)
        missing = [n for n in POSE_OUTPUTS if n not in outputs]
        if missing:
            raise ValueError(f"{pose_path} lacks outputs {missing} (has {outputs})")
        unknown = set(self.pose_inputs) - {"points_obs", "colors_obs", "model_features", "points_model"}
        if unknown:
            raise ValueError(f"{pose_path} declares unknown inputs {sorted(unknown)}")
        # A graph exported with a fixed batch of 1 is run one target at a time.
        self.max_graph_batch = self.pose_graph.static_batch

    def encode(self, points_model: np.ndarray, colors_model: np.ndarray) -> np.ndarray:
        """Returns (B, N_Y, C) model features of (B, N_Y, 3) normalised points and [0, 1] colours."""
        feeds = {
            "points_model": np.ascontiguousarray(points_model, np.float32),
            "colors_model": np.ascontiguousarray(colors_model, np.float32),
        }
        return self.encoder.run(["model_features"], {k: feeds[k] for k in self.encoder_inputs})[0]

    def pose(
        self, points_obs: np.ndarray, colors_obs: np.ndarray, model_features: np.ndarray, points_model: np.ndarray
    ) -> dict[str, np.ndarray]:
        """Returns R (B, 3, 3) float64 rotations, t_norm (B, 3), conf_obs (B, N_X), pose_confidence (B,).

        Args:
            points_obs: (B, N_X, 3) preprocess_crop's points_norm; colors_obs (B, N_X, 3) in [0, 1].
            model_features: (B, N_Y, C) cached features; points_model (B, N_Y, 3) normalised.
        """
        feeds = {
            "points_obs": points_obs,
            "colors_obs": colors_obs,
            "model_features": model_features,
            "points_model": points_model,
        }
        feeds = {k: np.ascontiguousarray(feeds[k], np.float32) for k in self.pose_inputs}
        out = dict(zip(POSE_OUTPUTS, self.pose_graph.run(POSE_OUTPUTS, feeds)))
        out["R"] = project_to_so3(np.asarray(out["R"], np.float64))
        return out

    def warm_up(self, batch_sizes=(1,)) -> float:
        """Runs the encoder once and the pose graph at each batch size; returns the seconds it took."""
        t0 = time.perf_counter()
        rng = np.random.default_rng(0)  # random clouds: zeros could take a degenerate path
        pts = (rng.standard_normal((1, self.n_model, 3)) * 0.2).astype(np.float32)
        feats = self.encode(pts, rng.random((1, self.n_model, 3), np.float32))
        for B in sorted(set(batch_sizes)):
            if self.max_graph_batch is not None:
                B = min(B, self.max_graph_batch)
            obs = (rng.standard_normal((B, self.n_obs, 3)) * 0.2).astype(np.float32)
            self.pose(obs, rng.random((B, self.n_obs, 3), np.float32), np.repeat(feats, B, 0), np.repeat(pts, B, 0))
        return time.perf_counter() - t0
