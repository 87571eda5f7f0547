"""onnxruntime against torch, per output and in physical units.

Both graphs are chained as the service chains them, through the service's own runner
(``dclpose.runtime.network.OnnxNetwork``: encode -> pose), and compared
with the unfolded torch network (``encode_model`` -> ``forward_with_model_features``) on

- ``fixed``: deterministic, realistic inputs: a model cloud (an exported object's sampled points,
  or a built-in box) seen from fixed poses, the camera-facing half as the observation;
- ``random``: uniform points in [-0.5, 0.5]^3 and uniform colours,

at each batch size. Tolerances (``Tolerances``): R within 0.01 deg (geodesic), t within 0.01 mm
(|t_norm difference| * diameter), conf_obs and pose_confidence within 1e-4 (absolute).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from dclpose.core.rotations import random_rotations
from dclpose.export.runtime import export_network
from dclpose.model.network import DCLNet


class ParityError(AssertionError):
    """The exported graphs do not match torch within the tolerances."""


@dataclass(frozen=True)
class Tolerances:
    R_deg: float = 0.01
    t_mm: float = 0.01
    conf_obs: float = 1e-4
    pose_confidence: float = 1e-4


@dataclass
class ParityReport:
    """Rows of {case, batch, R_deg, t_mm, conf_obs, pose_confidence, features} (max errors) and verdict.

    ``features`` (max |ORT - torch| of the encoder output, normalised units) is informational.
    """

    rows: list[dict]
    tolerances: Tolerances
    diameter_m: float
    graph: str = "pose.onnx"
    failures: list[str] = field(default_factory=list)

    @property
    def passed(self) -> bool:
        return not self.failures

    def to_dict(self) -> dict:
        return {
            "graph": self.graph,
            "passed": self.passed,
            "diameter_m": self.diameter_m,
            "tolerances": asdict(self.tolerances),
            "rows": self.rows,
            "failures": self.failures,
        }

    def format_table(self) -> str:
        """Returns a fixed-width table, one row per (case, batch), failing cells marked with '!'."""
        tol = asdict(self.tolerances)
        cols = ["R_deg", "t_mm", "conf_obs", "pose_confidence", "features"]
        head = f"{'case':<8}{'batch':>6}" + "".join(f"{c:>17}" for c in cols)
        lines = [f"parity {self.graph} vs torch (diameter {self.diameter_m * 1000:.0f} mm)", head]
        for r in self.rows:
            cells = "".join(f"{r[c]:>16.2e}{'!' if c in tol and r[c] > tol[c] else ' '}" for c in cols)
            lines.append(f"{r['case']:<8}{r['batch']:>6}{cells}")
        lines.append(
            "tolerances: "
            + ", ".join(f"{k} {v:g}" for k, v in tol.items())
            + f"  ->  {'PASS' if self.passed else 'FAIL'}"
        )
        return "\n".join(lines)

    def raise_if_failed(self) -> None:
        if self.failures:
            raise ParityError("ONNX parity failed:\n" + "\n".join(self.failures) + "\n" + self.format_table())


def rotation_error_deg(R_a: np.ndarray, R_b: np.ndarray) -> np.ndarray:
    """Geodesic angle (B,) in degrees, from the chord |R_a - R_b|_F = 2 sqrt(2) sin(theta / 2).

    Unlike arccos((trace - 1) / 2) this resolves angles far below 0.01 deg for float32 matrices
    (arccos near 1 turns a 1e-7 trace error into 0.02 deg).
    """
    chord = np.linalg.norm((np.asarray(R_a, np.float64) - np.asarray(R_b, np.float64)).reshape(-1, 9), axis=1)
    return np.degrees(2.0 * np.arcsin(np.clip(chord / (2.0 * np.sqrt(2.0)), 0.0, 1.0)))


def _box_cloud(n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """A box-like cloud of diameter ~1 with colours = position in the box."""
    p = (rng.random((n, 3)) - 0.5) * np.array([1.0, 0.6, 0.3])
    p /= np.linalg.norm(p.max(0) - p.min(0))
    c = (p - p.min(0)) / (p.max(0) - p.min(0))
    return p.astype(np.float32), c.astype(np.float32)


def make_inputs(
    case: str,
    batch: int,
    n_obs: int,
    n_model: int,
    seed: int = 0,
    model_clouds: Sequence[tuple[np.ndarray, np.ndarray]] | None = None,
) -> dict[str, np.ndarray]:
    """Returns float32 network inputs {points_obs, colors_obs, points_model, colors_model} for a case.

    Args:
        case: "fixed" (model clouds seen from fixed poses) or "random" (uniform).
        model_clouds: (points_norm (N_Y, 3), colors (N_Y, 3)) per object for "fixed"; a box if None.
    """
    rng = np.random.default_rng([seed, batch, 0 if case == "fixed" else 1])
    if case == "random":
        u = lambda n, lo: (rng.random((batch, n, 3)) + lo).astype(np.float32)  # noqa: E731
        return {
            "points_obs": u(n_obs, -0.5),
            "colors_obs": u(n_obs, 0.0),
            "points_model": u(n_model, -0.5),
            "colors_model": u(n_model, 0.0),
        }
    if case != "fixed":
        raise ValueError(f"case must be 'fixed' or 'random', got {case!r}")
    clouds = list(model_clouds) if model_clouds else [_box_cloud(n_model, rng)]
    Rs = random_rotations(batch, rng)
    out: dict[str, list[np.ndarray]] = {k: [] for k in ("points_obs", "colors_obs", "points_model", "colors_model")}
    for b in range(batch):
        pm, cm = clouds[b % len(clouds)]
        if pm.shape != (n_model, 3):
            raise ValueError(f"model cloud {b % len(clouds)} has shape {pm.shape}, expected ({n_model}, 3)")
        cam = pm.astype(np.float64) @ Rs[b].T + np.array([0.0, 0.0, 5.0])
        visible = np.flatnonzero(cam[:, 2] <= np.median(cam[:, 2]))  # the camera-facing half
        idx = rng.choice(visible, n_obs, replace=len(visible) < n_obs)
        obs = cam[idx] + rng.normal(0, 0.002, (n_obs, 3))
        out["points_obs"].append(obs - obs.mean(0))
        out["colors_obs"].append(cm[idx])
        out["points_model"].append(pm)
        out["colors_model"].append(cm)
    return {k: np.stack(v).astype(np.float32) for k, v in out.items()}


def _torch_outputs(net: DCLNet, x: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    t = {k: torch.from_numpy(v) for k, v in x.items()}
    with torch.no_grad():
        mf = net.encode_model(t["points_model"], t["colors_model"])
        out = net.forward_with_model_features(t["points_obs"], t["colors_obs"], mf, t["points_model"])
    conf = out["conf_obs"] if out["conf_obs"] is not None else torch.ones_like(t["points_obs"][..., 0])
    return {
        "model_features": mf.numpy(),
        "R": _tensor(out, "R").numpy(),
        "t_norm": _tensor(out, "t_norm").numpy(),
        "conf_obs": conf.numpy(),
        "pose_confidence": _tensor(out, "pose_confidence").numpy(),
    }


def _tensor(out: dict[str, torch.Tensor | None], key: str) -> torch.Tensor:
    """``out[key]``, an output the network always has (only the confidences may be None)."""
    v = out[key]
    assert v is not None, key
    return v


def check_parity(
    net: DCLNet,
    encoder_path,
    pose_path,
    *,
    diameter_m: float = 0.15,
    batches: Sequence[int] = (1, 8),
    cases: Sequence[str] = ("fixed", "random"),
    model_clouds=None,
    tolerances: Tolerances = Tolerances(),
    threads: int = 1,
    seed: int = 0,
) -> ParityReport:
    """Returns the parity report of (encoder_path -> pose_path) against the torch network.

    Args:
        net: the *unfolded* torch network (put in eval mode here).
        diameter_m: object size that turns t_norm differences into millimetres (use the largest
            exported object's: the strictest).
        model_clouds: optional (points_norm, colors) per object for the "fixed" case.
    Never raises on a mismatch; call ``raise_if_failed``.
    """
    net = net.eval()
    cfg = net.cfg
    network = export_network(encoder_path, pose_path, cfg.n_obs, cfg.n_model, net.model_feature_dim, threads)
    rows, failures = [], []
    tol = asdict(tolerances)
    for case in cases:
        for batch in batches:
            x = make_inputs(case, batch, cfg.n_obs, cfg.n_model, seed, model_clouds)
            ref = _torch_outputs(net, x)
            feats = network.encode(x["points_model"], x["colors_model"])
            got = network.pose(x["points_obs"], x["colors_obs"], feats, x["points_model"])
            row: dict[str, Any] = {
                "case": case,
                "batch": batch,
                "R_deg": float(rotation_error_deg(got["R"], ref["R"]).max()),
                "t_mm": float(
                    np.linalg.norm(got["t_norm"].astype(np.float64) - ref["t_norm"], axis=-1).max()
                    * diameter_m
                    * 1000.0
                ),
                "conf_obs": float(np.abs(got["conf_obs"] - ref["conf_obs"]).max()),
                "pose_confidence": float(np.abs(got["pose_confidence"] - ref["pose_confidence"]).max()),
                "features": float(np.abs(feats - ref["model_features"]).max()),
            }
            if not all(np.isfinite(v) for k, v in row.items() if k not in ("case", "batch")):
                failures.append(f"{case} batch {batch}: non-finite outputs")
            for k, limit in tol.items():
                if not row[k] <= limit:
                    failures.append(f"{case} batch {batch}: {k} error {row[k]:.3g} > {limit:g}")
            rows.append(row)
    return ParityReport(rows, tolerances, float(diameter_m), graph=Path(pose_path).name, failures=failures)
