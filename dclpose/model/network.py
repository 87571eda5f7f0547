"""DCLNet: the whole DCL-Net, split into a cacheable CAD-model encoder and the pose graph.

    forward(obs, model) == forward_with_model_features(obs, encode_model(model), model points)

``encode_model`` depends on the CAD model's points and colours alone, so its output is computed
once per object and cached (the serving object encoder); ``forward_with_model_features`` is the
pose graph (backbone of the observation, FDA alignment, heads, refinement loop).

Frames and units (see ``dclpose.model.geometry``): inputs are normalised by the object diameter
``scale_m``; observed points are centred on their centroid. The network predicts R (object ->
camera) and ``t_norm`` with X_obs_norm ~ R Y_norm + t_norm; t_m = centre_m + scale_m t_norm.

Model-feature layout (channels of ``encode_model``'s output, in order; ``model_feature_layout``):
P2P key pose (D_p) and key match (D_m) features, then C2C query pose (D_p, direct head only) and
query match (D_m); with fda="none" the model's pose (D_p) and match (D_m, with confidence).
"""

from __future__ import annotations

import torch
from torch import nn

from .backbone import VoxelBackbone
from .config import FREEZES, DCLConfig
from .fda import FDA, Disengage
from .heads import ConfidenceHead, DirectPoseHead, Refiner
from .lsq import weighted_kabsch


def _check_points(name: str, x: torch.Tensor, B: int | None = None, N: int | None = None) -> None:
    if torch.jit.is_tracing():  # shapes are traced values during export; checked eagerly
        return
    if x.ndim != 3 or x.shape[-1] != 3 or (B is not None and x.shape[0] != B) or (N is not None and x.shape[1] != N):
        raise ValueError(f"{name} must be (B, N, 3) matching the other inputs, got {tuple(x.shape)}")


class DCLNet(nn.Module):
    """DCL-Net for one configuration (``DCLConfig``), ablation switches included."""

    n_folded_batchnorms: int  # set only on the copies dclpose.export.graphs.fold_batchnorm returns

    def __init__(self, cfg: DCLConfig) -> None:
        super().__init__()
        self.cfg = cfg
        direct = cfg.pose_head == "direct"
        C = cfg.backbone_out_channels
        self.backbone_obs = VoxelBackbone(cfg)
        self.backbone_model = VoxelBackbone(cfg)
        # P2P: query = observation, key = model. C2C: query = model, key = observation.
        self.p2p = FDA(C, C, cfg, with_query_pose=direct) if cfg.has_p2p else None
        self.c2c = FDA(C, C, cfg, with_query_pose=direct) if cfg.has_c2c else None
        self.split_obs: Disengage | None
        self.split_model: Disengage | None
        if cfg.fda == "none":  # baseline: disengaged features paired with the other set's mean
            self.split_obs = Disengage(C, cfg, pose=True, match=cfg.use_confidence)
            self.split_model = Disengage(C, cfg, pose=True, match=cfg.use_confidence)
        else:
            self.split_obs = self.split_model = None

        self.has_obs_half = cfg.fda in ("none", "p2p", "both")  # rows [F_p^Xc, F~_p^Xo]
        self.has_model_half = cfg.fda in ("none", "c2c", "both")  # rows [F~_p^Yc, F_p^Yo]
        use_conf = cfg.use_confidence
        self.conf_obs = ConfidenceHead(cfg) if use_conf and self.has_obs_half else None
        self.conf_model = ConfidenceHead(cfg) if use_conf and self.has_model_half else None
        n_halves = int(self.has_obs_half) + int(self.has_model_half)
        self.pose_head = DirectPoseHead(cfg, n_halves) if direct else None
        self.refiner = Refiner(cfg) if cfg.refine_iters > 0 else None
        self.refine_iters = cfg.refine_iters  # may be lowered at run time (e.g. 0 while pre-training)

        Dp, Dm = cfg.pose_dim, cfg.match_dim
        layout: list[tuple[str, int]] = []
        if cfg.has_p2p:
            layout += [("p2p_key_pose", Dp), ("p2p_key_match", Dm)]
        if cfg.has_c2c:
            layout += [("c2c_query_pose", Dp)] if direct else []
            layout += [("c2c_query_match", Dm)]
        if cfg.fda == "none":
            layout += [("pose", Dp)] + ([("match", Dm)] if use_conf else [])
        self.model_feature_layout = layout
        self.model_feature_dim = sum(d for _, d in layout)

    # ------------------------------------------------------------------ model branch
    def encode_model(self, points_model: torch.Tensor, colors_model: torch.Tensor) -> torch.Tensor:
        """Cacheable CAD-model features (B, N_Y, model_feature_dim) from the model alone.

        Args:
            points_model: (B, N_Y, 3) model points, object frame, metres / scale_m.
            colors_model: (B, N_Y, 3) RGB in [0, 1].
        """
        _check_points("points_model", points_model)
        _check_points("colors_model", colors_model, points_model.shape[0], points_model.shape[1])
        return self.model_features_from_backbone(self.backbone_model(points_model, colors_model))

    def model_features_from_backbone(self, f: torch.Tensor) -> torch.Tensor:
        """``encode_model``'s features (B, N_Y, model_feature_dim) from the model backbone's (B, N_Y, C)."""
        parts: list[torch.Tensor] = []
        if self.p2p is not None:
            parts += list(self.p2p.split_key(f))
        if self.c2c is not None:
            parts += [p for p in self.c2c.split_query(f) if p is not None]
        if self.split_model is not None:
            parts += [p for p in self.split_model(f) if p is not None]
        return torch.cat(parts, dim=-1)  # (B, N_Y, C_mf)

    def model_encoder_modules(self) -> list[nn.Module]:
        """The modules ``encode_model`` runs: the model-side backbone and the model halves of the
        FDA modules (P2P's key, C2C's query) or of the baseline's split. Freezing them (training
        with ``TrainConfig.freeze = "model_encoder"``) keeps every object's cached features fixed."""
        mods: list[nn.Module] = [self.backbone_model]
        if self.p2p is not None:
            mods.append(self.p2p.key)
        if self.c2c is not None:
            mods.append(self.c2c.query)
        if self.split_model is not None:
            mods.append(self.split_model)
        return mods

    def frozen_modules(self, freeze: str) -> list[nn.Module]:
        """What ``TrainConfig.freeze`` keeps as initialised: nothing ("none"), the model backbone
        ("model_backbone"), both voxel backbones ("backbones": the observation's still runs every
        step, without a backward) or every module of ``encode_model`` ("model_encoder")."""
        if freeze not in FREEZES:
            raise ValueError(f"freeze must be one of {FREEZES}, got {freeze!r}")
        modes: dict[str, list[nn.Module]] = {
            "none": [],
            "model_backbone": [self.backbone_model],
            "backbones": [self.backbone_model, self.backbone_obs],
            "model_encoder": self.model_encoder_modules(),
        }
        return modes[freeze]

    def frozen_features(self, freeze: str, points_model: torch.Tensor, colors_model: torch.Tensor) -> dict:
        """The frozen part of the CAD side's output as ``forward``'s keyword ({} for "none"):
        ``model_features`` or ``model_backbone_features`` (the observation backbone, frozen with
        "backbones", depends on the sample and is not cached). Run it without grad and with
        ``frozen_modules`` in eval mode."""
        if freeze == "model_encoder":
            return {"model_features": self.encode_model(points_model, colors_model)}
        if freeze in ("model_backbone", "backbones"):
            return {"model_backbone_features": self.backbone_model(points_model, colors_model)}
        return {}

    def _unpack(self, model_features: torch.Tensor) -> dict[str, torch.Tensor]:
        chunks = torch.split(model_features, [d for _, d in self.model_feature_layout], dim=-1)
        return {name: c for (name, _), c in zip(self.model_feature_layout, chunks)}

    # ------------------------------------------------------------------ pose graph
    def forward_with_model_features(
        self,
        points_obs: torch.Tensor,
        colors_obs: torch.Tensor,
        model_features: torch.Tensor,
        points_model: torch.Tensor,
    ) -> dict[str, torch.Tensor | None]:
        """Pose from an observation and cached model features.

        Args:
            points_obs: (B, N_X, 3) observed points, (camera m - centroid m) / scale_m.
            colors_obs: (B, N_X, 3) RGB in [0, 1].
            model_features: (B, N_Y, model_feature_dim) from ``encode_model``.
            points_model: (B, N_Y, 3) the model points those features belong to (object frame,
                normalised); only the least-squares head reads them.
        Returns:
            dict with
              R (B, 3, 3), t_norm (B, 3): final pose (after ``refine_iters`` refinements),
              R_iters (B, K+1, 3, 3), t_iters (B, K+1, 3): pose of the head (0) and of each step,
              conf_obs, conf_model (B, N_X), (B, N_Y): s in (0, 1) per half, or None,
              conf_obs_logit, conf_model_logit: their logits (for log s in the loss), or None,
              pose_confidence (B,): mean of all s (1 without confidence),
              points_obs_in_object (B, N_X, 3): P~^Xo, or None without P2P-FDA,
              points_model_in_camera (B, N_Y, 3): P~^Yc, or None without C2C-FDA.
        """
        B, N_X, _ = points_obs.shape
        _check_points("points_obs", points_obs)
        _check_points("colors_obs", colors_obs, B, N_X)
        _check_points("points_model", points_model, B)
        N_Y = points_model.shape[1]
        if not torch.jit.is_tracing() and model_features.shape != (B, N_Y, self.model_feature_dim):
            raise ValueError(
                f"model_features must be (B, N_Y, {self.model_feature_dim}) = {(B, N_Y, self.model_feature_dim)},"
                f" got {tuple(model_features.shape)}"
            )
        mf = self._unpack(model_features)
        f_obs = self.backbone_obs(points_obs, colors_obs)  # (B, N_X, C)

        pose_pairs: list[torch.Tensor] = []  # one (B, N_h, 2 D_p) per half, obs half first
        match_pairs: list[torch.Tensor] = []  # one (B, N_h, 2 D_m) per half
        src: list[torch.Tensor] = []  # object-frame ends of the correspondences (lsq head)
        dst: list[torch.Tensor] = []  # camera-frame ends
        p_xo = p_yc = None
        refine_feats: torch.Tensor | None = None  # (B, N_X, D_p)

        if self.p2p is not None:  # P2P-FDA: observation -> object frame
            xc_pose, xc_match = self.p2p.split_query(f_obs)  # (B, N_X, D_p) or None, (B, N_X, D_m)
            xo_pose, xo_match, p_xo, _ = self.p2p.align(xc_match, mf["p2p_key_pose"], mf["p2p_key_match"])
            if xc_pose is not None:
                pose_pairs.append(torch.cat([xc_pose, xo_pose], dim=-1))
            match_pairs.append(torch.cat([xc_match, xo_match], dim=-1))
            src.append(p_xo)
            dst.append(points_obs)
            refine_feats = xo_pose
        if self.c2c is not None:  # C2C-FDA: model -> camera frame
            xc_pose2, xc_match2 = self.c2c.split_key(f_obs)  # (B, N_X, D_p), (B, N_X, D_m)
            yc_pose, yc_match, p_yc, _ = self.c2c.align(mf["c2c_query_match"], xc_pose2, xc_match2)
            if "c2c_query_pose" in mf:
                pose_pairs.append(torch.cat([yc_pose, mf["c2c_query_pose"]], dim=-1))
            match_pairs.append(torch.cat([yc_match, mf["c2c_query_match"]], dim=-1))
            src.append(points_model)
            dst.append(p_yc)
            if refine_feats is None:  # C2C only: the refiner reads the observation's own features
                refine_feats = xc_pose2
        if self.split_obs is not None:  # no FDA: pair each point with the other set's mean feature
            x_pose, x_match = self.split_obs(f_obs)
            y_pose, y_match = mf["pose"], mf.get("match")
            pose_pairs += [
                torch.cat([x_pose, y_pose.mean(dim=1, keepdim=True).expand(-1, N_X, -1)], dim=-1),
                torch.cat([x_pose.mean(dim=1, keepdim=True).expand(-1, N_Y, -1), y_pose], dim=-1),
            ]
            if x_match is not None:
                assert y_match is not None, "the model features lack 'match' (built with use_confidence=False?)"
                match_pairs += [
                    torch.cat([x_match, y_match.mean(dim=1, keepdim=True).expand(-1, N_X, -1)], dim=-1),
                    torch.cat([x_match.mean(dim=1, keepdim=True).expand(-1, N_Y, -1), y_match], dim=-1),
                ]
            refine_feats = x_pose

        # Confidence: one logit per row, s = sigmoid, weights = softmax(s) over all rows.
        logit_obs = logit_model = conf_obs = conf_model = None
        halves = []
        if self.conf_obs is not None:
            logit_obs = self.conf_obs(match_pairs[0])  # (B, N_X)
            conf_obs = torch.sigmoid(logit_obs)
            halves.append(conf_obs)
        if self.conf_model is not None:
            logit_model = self.conf_model(match_pairs[-1])  # (B, N_Y)
            conf_model = torch.sigmoid(logit_model)
            halves.append(conf_model)
        if halves:
            conf = torch.cat(halves, dim=1)  # (B, N_rows)
            weights: torch.Tensor | None = torch.softmax(conf, dim=-1)
            pose_conf = conf.mean(dim=1)  # (B,)
        else:
            weights = None
            pose_conf = points_obs.new_ones(B)

        if self.pose_head is not None:
            R, t = self.pose_head(pose_pairs, weights)  # (B, 3, 3), (B, 3)
        else:  # least squares on the FDA correspondences (ablation, not exportable)
            R, t = weighted_kabsch(torch.cat(src, dim=1), torch.cat(dst, dim=1), weights)

        R_iters, t_iters = [R], [t]
        if self.refiner is not None and self.refine_iters > 0:
            w_obs = torch.softmax(conf_obs, dim=-1) if conf_obs is not None else None  # (B, N_X)
            feats = refine_feats
            assert feats is not None  # set by the P2P, C2C or no-FDA branch: one of them always runs
            if self.cfg.refine_detach:
                feats = feats.detach()
                w_obs = w_obs.detach() if w_obs is not None else None
            for _ in range(self.refine_iters):
                R_in, t_in = (R.detach(), t.detach()) if self.cfg.refine_detach else (R, t)
                R, t = self.refiner(points_obs, feats, w_obs, R_in, t_in)
                R_iters.append(R)
                t_iters.append(t)

        return {
            "R": R,
            "t_norm": t,
            "R_iters": torch.stack(R_iters, dim=1),  # (B, K+1, 3, 3)
            "t_iters": torch.stack(t_iters, dim=1),  # (B, K+1, 3)
            "conf_obs": conf_obs,
            "conf_model": conf_model,
            "conf_obs_logit": logit_obs,
            "conf_model_logit": logit_model,
            "pose_confidence": pose_conf,
            "points_obs_in_object": p_xo,
            "points_model_in_camera": p_yc,
        }

    def forward(
        self,
        points_obs: torch.Tensor,
        colors_obs: torch.Tensor,
        points_model: torch.Tensor,
        colors_model: torch.Tensor,
        model_features: torch.Tensor | None = None,
        model_backbone_features: torch.Tensor | None = None,
    ) -> dict[str, torch.Tensor | None]:
        """``forward_with_model_features(points_obs, colors_obs, encode_model(...), points_model)``.

        Shapes and units as in ``encode_model`` and ``forward_with_model_features``. Given (cached
        while training with a frozen model side): ``model_features`` skips ``encode_model``, or
        ``model_backbone_features`` (B, N_Y, C) skips only the model backbone.
        """
        if model_features is None:
            if model_backbone_features is None:
                model_backbone_features = self.backbone_model(points_model, colors_model)  # (B, N_Y, C)
            model_features = self.model_features_from_backbone(model_backbone_features)  # (B, N_Y, C_mf)
        return self.forward_with_model_features(points_obs, colors_obs, model_features, points_model)
