"""Run the torch network over samples and score the poses with the core's metric functions.

With an ``IcpEval`` the network's poses are refined by ``dclpose.core.icp.refine_pose`` (the function the
service runs) from the observed points the network saw, and both are scored on the same targets.
"""

from __future__ import annotations

import time
from collections import Counter
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np
import torch
from torch.utils.data import DataLoader

from dclpose.core.evaluation import pose_error_record
from dclpose.core.fit import fit_score, fit_threshold_m, median_spacing_m
from dclpose.core.hypotheses import HypothesisPolicy, search_if_needed
from dclpose.core.icp import IcpModel, IcpParams, refine_pose
from dclpose.core.metrics import chamfer_distance_m
from dclpose.core.objects import ObjectModel


class PosePredictor(Protocol):
    """What ``evaluate_dataset`` / ``predict_batch`` run: the torch ``DCLNet`` (called on a collated
    batch's tensors) or an ``OnnxPosePredictor`` (called on the batch itself, the exported graph).
    Both say how many refinement iterations their poses include."""

    refine_iters: int

    def __call__(self, *args: Any, **kwargs: Any) -> Any: ...


@dataclass
class IcpEval:
    """ICP after the network in an evaluation: per-object models, settings, and what it did.

    ``records_net`` collects the network-only error records of the same targets (the returned
    records are then the refined poses'), ``results`` every target's ``IcpResult``. With
    ``hypotheses`` the rotation search of ``dclpose.core.hypotheses`` runs after the ICP as the
    service runs it (``unseen``: the objects the network was not trained on, whose searches verify
    more poses); ``searches`` has every target's refinement.hypotheses block.
    """

    models: dict[int, IcpModel]
    params: IcpParams = IcpParams()
    hypotheses: HypothesisPolicy | None = None
    unseen: frozenset[int] = frozenset()
    records_net: list = field(default_factory=list)
    results: list = field(default_factory=list)
    searches: list = field(default_factory=list)
    search_seconds: list = field(default_factory=list)  # per target, 0 where the search did not run
    _thresholds: dict = field(default_factory=dict)

    def threshold_m(self, obj: ObjectModel) -> float:
        """The fit threshold of an object (as the service's catalog computes it)."""
        oid = int(obj.obj_id)
        if oid not in self._thresholds:
            self._thresholds[oid] = fit_threshold_m(obj.diameter_m, median_spacing_m(obj.points_m))
        return self._thresholds[oid]

    def search(self, obj: ObjectModel, obs_cam, R_net, t_net, res) -> tuple[np.ndarray, np.ndarray, float]:
        """Returns the pose after the rotation search (the ICP's when there is no policy), its time."""
        if self.hypotheses is None:
            return res.R, res.t, 0.0
        oid = int(obj.obj_id)
        tau = self.threshold_m(obj)
        fit = fit_score(obs_cam, obj.points_m, res.R, res.t, tau)
        R, t, _, block, hres = search_if_needed(
            self.hypotheses,
            self.models[oid],
            obs_cam,
            obj.points_m,
            tau,
            R_net,
            t_net,
            res.R,
            res.t,
            fit,
            oid in self.unseen,
            bool(res.applied),
            float(res.moved_deg),
        )
        self.searches.append(block)
        self.search_seconds.append(0.0 if hres is None else hres.seconds)
        return R, t, self.search_seconds[-1]

    def summary(self) -> dict:
        """Returns what the refinement did over the targets (JSON-able)."""
        res = self.results
        applied = [r for r in res if r.applied]
        ms = [r.seconds * 1e3 for r in res]
        out = {
            "targets": len(res),
            "applied": len(applied),
            "applied_fraction": len(applied) / len(res) if res else float("nan"),
            "not_applied": dict(Counter(r.reason for r in res if not r.applied)),
            "moved_mm_mean": float(np.mean([r.moved_mm for r in applied])) if applied else float("nan"),
            "moved_deg_mean": float(np.mean([r.moved_deg for r in applied])) if applied else float("nan"),
            "iterations_mean": float(np.mean([r.iterations for r in res])) if res else float("nan"),
            "ms_median": float(np.median(ms)) if ms else float("nan"),
            "ms_mean": float(np.mean(ms)) if ms else float("nan"),
            "params": {k: getattr(self.params, k) for k in self.params.__dataclass_fields__},
        }
        if self.hypotheses is not None:
            sr = [b for b in self.searches if b["searched"]]
            out["hypotheses"] = {
                "mode": self.hypotheses.mode,
                "min_fit": self.hypotheses.min_fit,
                "min_fit_refined": self.hypotheses.min_fit_refined,
                "min_turn_deg": self.hypotheses.min_turn_deg,
                "unseen_objects": sorted(self.unseen),
                "searched": len(sr),
                "improved": sum(b["improved"] for b in sr),
                "ms_mean_per_target": 1e3 * float(np.mean(self.search_seconds)) if self.search_seconds else 0.0,
                "ms_mean_per_search": 1e3 * float(np.sum(self.search_seconds)) / len(sr) if sr else 0.0,
            }
        return out


def build_icp_models(models_dir, objects: dict[int, ObjectModel], **kw) -> dict[int, IcpModel]:
    """Returns obj_id -> the ICP model of its BOP mesh (as the service builds it)."""
    from dclpose.core.bop.models import model_path
    from dclpose.core.feature_cache import load_mesh_m
    from dclpose.core.icp import build_icp_model

    out = {}
    for oid, obj in objects.items():
        mesh = load_mesh_m(model_path(models_dir, oid))
        out[oid] = build_icp_model(mesh.vertices, mesh.faces, obj.diameter_m, **kw)
    return out


class OnnxPosePredictor:
    """The exported pose graph as a drop-in for the torch network in `evaluate_dataset`.

    Runs the artefact folder's graphs through the service's runner
    (``dclpose.runtime.network.OnnxNetwork``, sessions from ``dclpose.runtime.sessions``) on its cached
    per-object features, as the service does, so evaluating with it measures exactly what is served:
    encoder features, graph and refinement included.
    """

    def __init__(self, artifacts_dir, precision: str = "fp32", threads: int = 1, backend: str = "onnxruntime"):
        from dclpose.core.artifacts import read_manifest, verify_files
        from dclpose.core.feature_cache import feature_path, read_features
        from dclpose.model.config import DCLConfig
        from dclpose.runtime.loading import load_network
        from dclpose.runtime.sessions import SessionConfig

        self.manifest = m = read_manifest(artifacts_dir)
        # the refinement iterations the exported pose graph runs (fixed at export)
        self.refine_iters: int = int(m.extra.get("refine_iters", DCLConfig.from_dict(m.config).refine_iters))
        verify_files(m)
        self.network = load_network(m, SessionConfig(threads=int(threads), backend=backend, precision=precision))
        feats_dir = m.path(m.features_dir)
        self.features = {oid: read_features(feature_path(feats_dir, oid)) for oid in m.objects}

    def __call__(self, batch: dict) -> dict[str, np.ndarray]:
        ids = batch["obj_id"].tolist()
        missing = sorted(set(ids) - set(self.features))
        if missing:
            raise KeyError(f"objects {missing} are not in the artefacts")
        return self.network.pose(
            batch["points_obs"].numpy(),
            batch["colors_obs"].numpy(),
            np.stack([self.features[i].features for i in ids]),
            np.stack([self.features[i].points_norm for i in ids]),
        )


def predict_batch(net: PosePredictor, batch: dict, autocast_bf16: bool = False) -> dict[str, np.ndarray]:
    """Returns R (B, 3, 3), t_m (B, 3) and pose_conf (B,) for a collated batch of PoseDataset samples.

    `net` is a torch DCLNet or an OnnxPosePredictor (the exported graph).
    """
    if isinstance(net, OnnxPosePredictor):
        out = {k: torch.as_tensor(v) for k, v in net(batch).items()}
    else:
        with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16, enabled=autocast_bf16):
            out = net(batch["points_obs"], batch["colors_obs"], batch["points_model"], batch["colors_model"])
    recon = {
        k: (None if out.get(k) is None else out[k].float().numpy())
        for k in ("points_obs_in_object", "points_model_in_camera")
    }
    R = out["R"].double().numpy()
    t_norm = out["t_norm"].double().numpy()
    scale = batch["scale_m"].numpy()[:, None]
    t_m = batch["centre_m"].numpy() + scale * t_norm
    conf_t = out.get("pose_confidence")
    conf = conf_t.float().numpy() if conf_t is not None else np.full(len(R), np.nan)
    return {"R": R, "t_m": t_m, "pose_conf": conf, **recon}


def evaluate_dataset(
    net: PosePredictor,
    dataset,
    objects: dict[int, ObjectModel],
    batch_size: int = 16,
    max_samples: int | None = None,
    autocast_bf16: bool = False,
    icp: IcpEval | None = None,
) -> tuple[list, list]:
    """Returns (records, predictions) over a PoseDataset without augmentation.

    The ground truth compared against is the crop's own (R, t in metres), not the normalised
    tensors, so a normalisation bug cannot cancel out. With ``icp`` the records and predictions are
    the ICP-refined poses (the observed points: the sample's points_obs back in the camera frame,
    metres, the ones the network saw), ``icp.records_net`` gets the network's own, and a
    prediction's ``time_s`` includes its refinement.
    """
    if isinstance(net, torch.nn.Module):
        net.eval()
    indices = (
        range(len(dataset))
        if max_samples is None
        else np.linspace(0, len(dataset) - 1, min(max_samples, len(dataset))).astype(int)
    )
    subset = torch.utils.data.Subset(dataset, list(indices))
    records, preds = [], []
    for batch in DataLoader(subset, batch_size=batch_size, shuffle=False):
        t0 = time.perf_counter()
        out = predict_batch(net, batch, autocast_bf16)
        dt = (time.perf_counter() - t0) / len(out["R"])
        for k, idx in enumerate(batch["index"].tolist()):
            crop = dataset.crops[idx]
            obj = objects[crop.obj_id]
            R_k, t_k, dt_k = out["R"][k], out["t_m"][k], dt
            if icp is not None:
                icp.records_net.append(
                    pose_error_record(R_k, t_k, crop.R, crop.t_m, obj, crop.visib_fract, crop.K, crop.image_wh[0])
                )
                obs_cam = (
                    batch["points_obs"][k].double().numpy() * float(batch["scale_m"][k]) + batch["centre_m"][k].numpy()
                )
                res = refine_pose(icp.models[crop.obj_id], obs_cam, R_k, t_k, icp.params)
                icp.results.append(res)
                R_h, t_h, dt_h = icp.search(obj, obs_cam, R_k, t_k, res)
                R_k, t_k, dt_k = R_h, t_h, dt + res.seconds + dt_h
            records.append(
                pose_error_record(R_k, t_k, crop.R, crop.t_m, obj, crop.visib_fract, crop.K, crop.image_wh[0])
            )
            pred = {
                "scene_id": crop.scene_id,
                "im_id": crop.im_id,
                "gt_idx": crop.gt_idx,
                "obj_id": crop.obj_id,
                "R": R_k,
                "t_m": t_k,
                "score": float(out["pose_conf"][k]),
                "time_s": dt_k,
            }
            if icp is not None:
                pred["icp"] = icp.results[-1].summary()
                if icp.hypotheses is not None:
                    pred["hypotheses"] = icp.searches[-1]
            pred.update(_reconstruction_errors(out, k, batch, crop, obj))
            preds.append(pred)
    return records, preds


def _reconstruction_errors(out: dict, k: int, batch: dict, crop, obj: ObjectModel) -> dict:
    """Returns the Chamfer distances (metres) of both FDA reconstructions against the ground truth.

    P~Xo (observed points in the object frame) is compared with the observed points mapped into
    the object frame by the GT pose; P~Yc (the complete model in the camera frame) with the
    GT-posed model points. Both are predicted in normalised units and scaled back here.
    """
    scale, centre = float(batch["scale_m"][k]), batch["centre_m"][k].numpy()
    res = {}
    if out.get("points_obs_in_object") is not None:
        obs_cam = batch["points_obs"][k].double().numpy() * scale + centre
        obs_obj_gt = (obs_cam - crop.t_m) @ crop.R  # R^T (x - t), row-wise
        res["cd_obs_in_object_m"] = chamfer_distance_m(out["points_obs_in_object"][k] * scale, obs_obj_gt)
    if out.get("points_model_in_camera") is not None:
        model_cam_gt = obj.points_m @ crop.R.T + crop.t_m
        pred_cam = out["points_model_in_camera"][k] * scale + centre
        res["cd_model_in_camera_m"] = chamfer_distance_m(pred_cam, model_cam_gt)
    return res
