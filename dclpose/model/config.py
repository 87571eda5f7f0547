"""DCLConfig: every size, switch and loss weight of DCL-Net in one frozen dataclass.

The config is saved inside every checkpoint (``to_dict`` / ``from_dict``) so a checkpoint rebuilds
its own network. Presets:

- ``DCLConfig.tiny()``  tests: 64 points, an 8^3 grid, a few thousand parameters.
- ``DCLConfig.demo()``  trainable on 2 CPU cores: 512 points, 16^3 grid, about 3 M parameters.
- ``DCLConfig.paper()`` the paper's sizes (1024 points; the official 4-stage 32-64-128-256 backbone
  and 256 / 64 pose / match features) on a dense 32^3 grid.

Units: all geometry is in the *normalised* frame, metres divided by the object diameter
(``scale_m``), so ``voxel_half_extent`` = 0.75 spans 1.5 diameters around the observed centroid.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

FDA_MODES = ("none", "p2p", "c2c", "both")
POSE_HEADS = ("direct", "lsq")


@dataclass(frozen=True)
class DCLConfig:
    # --- inputs
    n_obs: int = 1024  # N_X, observed points
    n_model: int = 1024  # N_Y, CAD model points
    # ImageNet statistics; colours arrive in [0, 1].
    color_mean: tuple[float, float, float] = (0.485, 0.456, 0.406)
    color_std: tuple[float, float, float] = (0.229, 0.224, 0.225)

    # --- backbone (dense point-voxel, one instance per coordinate system)
    grid: int = 16  # G: the finest grid is G^3 voxels
    voxel_half_extent: float = 0.75  # grid spans [-h, h]^3 in normalised units; points are clamped
    voxel_channels: tuple[int, ...] = (32, 64, 128)  # one Conv3d stage each; stage s>0 has stride 2
    convs_per_stage: int = 2
    point_channels: tuple[int, ...] = (64, 64)  # per-point MLP on [rgb, xyz]

    # --- FDA
    disengage_hidden: int = 128
    pose_dim: int = 128  # D_p, pose features
    match_dim: int = 64  # D_m, match features
    attention_temperature: float = 1.0  # A = softmax(F_m^X F_m^Y^T / T); the official code has T = 1
    decoder_channels: tuple[int, ...] = (128, 64)  # hidden sizes of the point decoders

    # --- heads
    conf_channels: tuple[int, ...] = (128, 128)
    fuse_channels: tuple[int, ...] = (256, 256, 512)  # MLP(F_p) before the weighted sum
    head_channels: tuple[int, ...] = (256, 128)  # f -> 6D rotation, f -> translation
    refine_channels: tuple[int, ...] = (256, 256, 512)
    refine_iters: int = 2  # K; 0 builds no refiner
    refine_detach: bool = True  # the refiner sees detached pose / features (trained on its own)

    # --- ablation switches (paper Tables 4-6)
    fda: str = "both"  # "none" | "p2p" | "c2c" | "both"
    use_confidence: bool = True
    pose_head: str = "direct"  # "direct" regression | "lsq" weighted Kabsch (not exportable)

    # --- losses: L = w_p2p L_p2p + w_c2c L_c2c + w_pose L_pose + w_conf L_conf + w_refine L_refine
    w_p2p: float = 5.0
    w_c2c: float = 1.0
    w_pose: float = 1.0
    w_conf: float = 1.0
    conf_w: float = 0.01  # w in sigma(d, s) = d s - w log s
    w_refine: float = 1.0  # pose loss of each refinement iteration (mean over iterations)

    def __post_init__(self) -> None:
        if self.fda not in FDA_MODES:
            raise ValueError(f"fda must be one of {FDA_MODES}, got {self.fda!r}")
        if self.pose_head not in POSE_HEADS:
            raise ValueError(f"pose_head must be one of {POSE_HEADS}, got {self.pose_head!r}")
        if self.pose_head == "lsq" and self.fda == "none":
            raise ValueError("pose_head='lsq' needs correspondences: fda must not be 'none'")
        if self.refine_iters < 0:
            raise ValueError(f"refine_iters must be >= 0, got {self.refine_iters}")
        if len(self.voxel_channels) < 1 or self.convs_per_stage < 1:
            raise ValueError("need at least one voxel stage with at least one conv")
        coarsest = self.grid // 2 ** (len(self.voxel_channels) - 1)
        if self.grid % 2 ** (len(self.voxel_channels) - 1) or coarsest < 2:
            raise ValueError(
                f"grid {self.grid} must be divisible by 2^(stages-1) and leave a coarsest grid >= 2,"
                f" got {len(self.voxel_channels)} stages"
            )
        if self.voxel_half_extent <= 0 or self.attention_temperature <= 0:
            raise ValueError("voxel_half_extent and attention_temperature must be > 0")

    # ----------------------------------------------------------------- derived
    @property
    def num_stages(self) -> int:
        return len(self.voxel_channels)

    @property
    def backbone_out_channels(self) -> int:
        return self.point_channels[-1] + sum(self.voxel_channels)

    @property
    def has_p2p(self) -> bool:
        return self.fda in ("p2p", "both")

    @property
    def has_c2c(self) -> bool:
        return self.fda in ("c2c", "both")

    # ----------------------------------------------------------------- presets
    @classmethod
    def tiny(cls, **overrides: Any) -> "DCLConfig":
        """Unit-test size: 64 points, 8^3 grid, two stages."""
        base = dict(
            n_obs=64, n_model=64, grid=8, voxel_channels=(8, 16), convs_per_stage=1,
            point_channels=(16,), disengage_hidden=32, pose_dim=32, match_dim=16,
            decoder_channels=(32,), conf_channels=(32,), fuse_channels=(64, 64),
            head_channels=(32,), refine_channels=(64, 64),
        )
        base.update(overrides)
        return cls(**base)

    @classmethod
    def demo(cls, **overrides: Any) -> "DCLConfig":
        """Trainable on 2 CPU cores: 512 points, 16^3 grid, ~3 M parameters."""
        base = dict(n_obs=512, n_model=512)
        base.update(overrides)
        return cls(**base)

    @classmethod
    def paper(cls, **overrides: Any) -> "DCLConfig":
        """Paper-like sizes: 1024 points, 32^3 grid, 4 stages, D_p = 256, D_m = 64."""
        base = dict(
            n_obs=1024, n_model=1024, grid=32, voxel_channels=(32, 64, 128, 256),
            point_channels=(64, 64), disengage_hidden=256, pose_dim=256, match_dim=64,
            decoder_channels=(256, 128), conf_channels=(128, 128), fuse_channels=(512, 512, 1024),
            head_channels=(512, 128), refine_channels=(512, 512, 1024),
        )
        base.update(overrides)
        return cls(**base)

    # ----------------------------------------------------------------- checkpoints
    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-able dict (tuples become lists)."""
        out = {}
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            out[f.name] = list(v) if isinstance(v, tuple) else v
        return out

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "DCLConfig":
        """Inverse of ``to_dict``; unknown keys raise ``ValueError``."""
        names = {f.name: f for f in dataclasses.fields(cls)}
        unknown = set(d) - set(names)
        if unknown:
            raise ValueError(f"unknown DCLConfig keys: {sorted(unknown)}")
        kwargs = {}
        for k, v in d.items():
            kwargs[k] = tuple(v) if isinstance(getattr(cls, k), tuple) and isinstance(v, list) else v
        return cls(**kwargs)
