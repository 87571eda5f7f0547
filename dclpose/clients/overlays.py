"""Overlay PNGs of batch results: estimated poses in one colour, ground truth (when known) in another."""

from __future__ import annotations

import threading
from pathlib import Path

import cv2
import numpy as np

from dclpose.clients.client import TargetPose
from dclpose.clients.sources import FrameJob
from dclpose.core.bop.models import load_model
from dclpose.core.draw import EST_COLOR, GT_COLOR, draw_pose
from dclpose.core.fileio import atomic_write_bytes
from dclpose.core.imageio import encode_rgb, read_rgb
from dclpose.core.mesh import sample_surface

N_DRAW_POINTS = 20000  # dense enough for a closed outline at 640 x 480


def overlay_indices(n_jobs: int, every: int = 0, sample: int = 0) -> set[int]:
    """Returns the plan indices to draw: every ``every``-th frame and/or ``sample`` evenly spaced ones."""
    picked: set[int] = set()
    if every > 0:
        picked.update(range(0, n_jobs, every))
    if sample > 0 and n_jobs > 0:
        picked.update(int(i) for i in np.linspace(0, n_jobs - 1, min(sample, n_jobs)).round())
    return picked


def _legend(rgb: np.ndarray, with_gt: bool) -> np.ndarray:
    """Returns rgb with 'estimate' (and 'ground truth') written in their colours at the bottom left."""
    out = np.ascontiguousarray(rgb)
    y = out.shape[0] - 6
    cv2.rectangle(out, (0, y - 12), (160 if with_gt else 64, out.shape[0] - 1), (0, 0, 0), -1)
    cv2.putText(out, "estimate", (4, y), cv2.FONT_HERSHEY_SIMPLEX, 0.4, EST_COLOR, 1, cv2.LINE_AA)
    if with_gt:
        cv2.putText(out, "ground truth", (70, y), cv2.FONT_HERSHEY_SIMPLEX, 0.4, GT_COLOR, 1, cv2.LINE_AA)
    return out


class OverlayWriter:
    """Draws frames into ``out_dir/<scene_id:06d>_<im_id:06d>.png``; model points come from a BOP models folder."""

    def __init__(self, out_dir, models_dir, n_points: int = N_DRAW_POINTS):
        self.out_dir = Path(out_dir)
        self.models_dir = Path(models_dir)
        if not (self.models_dir / "models_info.json").is_file():
            raise FileNotFoundError(f"overlays need a BOP models folder: no {self.models_dir / 'models_info.json'}")
        self.out_dir.mkdir(parents=True, exist_ok=True)
        self.n_points = n_points
        self._points: dict[int, np.ndarray] = {}
        self._lock = threading.Lock()

    def points(self, obj_id: int) -> np.ndarray:
        """Returns (n, 3) surface points of the object, metres (sampled once, seeded by the id)."""
        with self._lock:
            if obj_id not in self._points:
                mesh = load_model(self.models_dir, obj_id)
                pts, _ = sample_surface(mesh.vertices, mesh.faces, self.n_points, np.random.default_rng(obj_id))
                self._points[obj_id] = pts
            return self._points[obj_id]

    def path(self, job: FrameJob) -> Path:
        return self.out_dir / f"{job.scene_id:06d}_{job.im_id:06d}.png"

    def draw(self, job: FrameJob, results: list[TargetPose]) -> Path:
        """Writes and returns the overlay of one frame: ground truth of its targeted objects, then the estimates."""
        rgb = read_rgb(job.rgb_path)
        targeted = {t.obj_id for t in job.targets}
        for gt in job.gt_poses:
            if gt.obj_id in targeted:
                rgb = draw_pose(rgb, job.K, gt.R, gt.t_m, self.points(gt.obj_id), GT_COLOR, thickness=1)
        for r in results:
            if r.ok:
                assert r.R is not None and r.t_m is not None  # an ok result has a pose
                label = (
                    f"{r.object_id}: c {r.confidence:.2f} fit {r.fit_score:.2f}"
                    if r.confidence is not None and r.fit_score is not None
                    else str(r.object_id)
                )
                rgb = draw_pose(rgb, job.K, r.R, r.t_m, self.points(r.object_id), EST_COLOR, label=label)
        rgb = _legend(rgb, bool(job.gt_poses))
        out = self.path(job)
        atomic_write_bytes(out, encode_rgb(rgb))
        return out
