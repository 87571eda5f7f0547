"""The two ONNX graphs behind one small interface, ``PoseNetwork`` (route tests use a fake).

One onnxruntime session per graph per process (``dclpose.runtime.sessions.build_session``), with
explicit thread counts: onnxruntime's default counts the host's cores, not the container's. Inputs
are fed by the names each session declares, so a pose graph that does not read ``points_model``
(the direct head) is not given it.
"""

from __future__ import annotations

import logging
import time
from pathlib import Path
from typing import Protocol

import numpy as np
import onnxruntime as ort

from dclpose.runtime.sessions import SessionConfig, build_session, session_options  # noqa: F401 (re-exported)

log = logging.getLogger(__name__)

POSE_OUTPUTS = ("R", "t_norm", "conf_obs", "pose_confidence")


class PoseNetwork(Protocol):
    """What the service needs from the network; shapes in the docstrings of OrtNetwork."""

    model_version: str
    n_obs: int
    n_model: int
    feature_dim: int
    max_graph_batch: int | None

    def encode(self, points_model: np.ndarray, colors_model: np.ndarray) -> np.ndarray: ...

    def pose(
        self, points_obs: np.ndarray, colors_obs: np.ndarray, model_features: np.ndarray, points_model: np.ndarray
    ) -> dict[str, np.ndarray]: ...


def _static_batch(session: ort.InferenceSession) -> int | None:
    dims = [i.shape[0] for i in session.get_inputs() if i.shape]
    fixed = [d for d in dims if isinstance(d, int)]
    return min(fixed) if fixed else None


class OrtNetwork:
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
        self.encoder = build_session(encoder_path, session)
        self.pose_session = build_session(pose_path, session)
        self.model_version = model_version
        self.n_obs, self.n_model, self.feature_dim = n_obs, n_model, feature_dim
        self.session_config = session
        self.threads = session.intra_op_threads
        self.pose_inputs = [i.name for i in self.pose_session.get_inputs()]
        self.encoder_inputs = [i.name for i in self.encoder.get_inputs()]
        outputs = [o.name for o in self.pose_session.get_outputs()]
        missing = [n for n in POSE_OUTPUTS if n not in outputs]
        if missing:
            raise ValueError(f"{pose_path} lacks outputs {missing} (has {outputs})")
        unknown = set(self.pose_inputs) - {"points_obs", "colors_obs", "model_features", "points_model"}
        if unknown:
            raise ValueError(f"{pose_path} declares unknown inputs {sorted(unknown)}")
        # A graph exported with a fixed batch of 1 is run one target at a time.
        self.max_graph_batch = _static_batch(self.pose_session)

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
        """Returns R (B, 3, 3), t_norm (B, 3), conf_obs (B, N_X), pose_confidence (B,).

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
        out = self.pose_session.run(list(POSE_OUTPUTS), feeds)
        return dict(zip(POSE_OUTPUTS, out))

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
