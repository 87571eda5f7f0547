"""DCLConfig: every size, switch and loss weight of DCL-Net in one frozen dataclass (and TrainConfig,
every option that shapes a training run).

The config is saved inside every checkpoint (``to_dict`` / ``from_dict``, format in
``dclpose.model.checkpoint``) so a checkpoint rebuilds its own network. ``TrainConfig`` (below) is its
training counterpart: every option that shapes a run, saved in the checkpoint too. Presets:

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
from pathlib import Path
from typing import Any

FDA_MODES = ("none", "p2p", "c2c", "both")
POSE_HEADS = ("direct", "lsq")


#: The tiny and paper presets, field by field: (tiny, paper); None leaves the field at its default.
_PRESETS: dict[str, tuple[Any, Any]] = {
    "n_obs": (64, 1024),
    "n_model": (64, 1024),
    "grid": (8, 32),
    "voxel_channels": ((8, 16), (32, 64, 128, 256)),
    "convs_per_stage": (1, None),
    "point_channels": ((16,), (64, 64)),
    "disengage_hidden": (32, 256),
    "pose_dim": (32, 256),
    "match_dim": (16, 64),
    "decoder_channels": ((32,), (256, 128)),
    "conf_channels": ((32,), (128, 128)),
    "fuse_channels": ((64, 64), (512, 512, 1024)),
    "head_channels": ((32,), (512, 128)),
    "refine_channels": ((64, 64), (512, 512, 1024)),
}


def _preset(column: int) -> dict[str, Any]:
    return {name: values[column] for name, values in _PRESETS.items() if values[column] is not None}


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
    def tiny(cls, **overrides: Any) -> DCLConfig:
        """Unit-test size: 64 points, 8^3 grid, two stages."""
        return cls(**{**_preset(0), **overrides})

    @classmethod
    def demo(cls, **overrides: Any) -> DCLConfig:
        """Trainable on 2 CPU cores: 512 points, 16^3 grid, ~3 M parameters."""
        base: dict[str, Any] = dict(n_obs=512, n_model=512)
        base.update(overrides)
        return cls(**base)

    @classmethod
    def paper(cls, **overrides: Any) -> DCLConfig:
        """Paper-like sizes: 1024 points, 32^3 grid, 4 stages, D_p = 256, D_m = 64."""
        return cls(**{**_preset(1), **overrides})

    # ----------------------------------------------------------------- checkpoints
    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-able dict (tuples become lists)."""
        out = {}
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            out[f.name] = list(v) if isinstance(v, tuple) else v
        return out

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> DCLConfig:
        """Inverse of ``to_dict``; unknown keys raise ``ValueError``."""
        names = {f.name: f for f in dataclasses.fields(cls)}
        unknown = set(d) - set(names)
        if unknown:
            raise ValueError(f"unknown DCLConfig keys: {sorted(unknown)}")
        kwargs: dict[str, Any] = {}
        for k, v in d.items():
            kwargs[k] = tuple(v) if isinstance(getattr(cls, k), tuple) and isinstance(v, list) else v
        return cls(**kwargs)


# ===================================================================== training
AUGMENTS = ("realistic", "classic", "none")
VAL_MASKS = ("exact", "segmenter")
FREEZES = ("none", "model_backbone", "backbones", "model_encoder")  # TrainConfig.freeze
_INT_FIELDS = ("val_samples", "val_every", "batch_size", "warmup_steps", "seed")
_FLOAT_FIELDS = ("lr", "epochs")
_OPTIONAL_FIELDS = ("data", "init", "max_steps")


@dataclass(frozen=True)
class TrainConfig:
    """Everything that shapes a training run: what ``python -m dclpose.model.train`` was asked for,
    less the options of one session (run folder, threads, log cadence, --max-minutes, --resume).

    Saved whole in every checkpoint (``train``) and in the run folder's config.json; a resumed run
    reads it back (``resume_with``) instead of its command line's defaults.
    """

    # --- data
    data: str | None = None  # BOP dataset root (with models/)
    train_split: str = "train"  # split folder(s), comma-separated
    val_split: str = "val"  # "" = no validation
    val_samples: int = 400  # validation targets per evaluation
    val_masks: str = "segmenter"  # "exact" | "segmenter" (what best.pt is chosen on)
    val_every: int = 1000  # steps between validations (and last.pt writes)
    # --- model
    preset: str = "demo"  # the DCLConfig preset ...
    overrides: tuple[str, ...] = ()  # ... and its --set KEY=VALUE items (the config itself is saved whole)
    init: str | None = None  # weights the run started from (not their schedule)
    # --- optimisation
    batch_size: int = 16  # per process
    lr: float = 1e-3  # Adam
    warmup_steps: int = 200  # linear warm-up, then cosine decay to 5 %
    epochs: float = 50.0  # schedule length ...
    max_steps: int | None = None  # ... in steps (overrides epochs)
    seed: int = 0
    augment: str = "realistic"  # "realistic" | "classic" | "none"
    bf16: bool = False  # bfloat16 autocast
    # What of the CAD side keeps the init's weights, in eval mode, its output computed once per object
    # (a fine-tune's step then skips it): "none"; "model_backbone" (the model-side voxel backbone; the
    # FDA modules' model halves still train); "backbones" (both voxel backbones: the model side's is
    # cached, the observation side's runs every step but without its backward); "model_encoder" (all
    # of DCLNet.model_encoder_modules: the served CAD features stay the init's).
    freeze: str = "none"

    # A resumed run may change these (extend its schedule, add training data, validate differently);
    # any other option given with --resume must equal the run's.
    RESUMABLE = ("epochs", "max_steps", "train_split", "val_every", "val_samples")

    def __post_init__(self) -> None:
        if self.augment not in AUGMENTS:
            raise ValueError(f"augment must be one of {AUGMENTS}, got {self.augment!r}")
        if self.freeze not in FREEZES:
            raise ValueError(f"freeze must be one of {FREEZES}, got {self.freeze!r}")
        if self.val_masks not in VAL_MASKS:
            raise ValueError(f"val_masks must be one of {VAL_MASKS}, got {self.val_masks!r}")
        if self.preset not in ("tiny", "demo", "paper"):
            raise ValueError(f"preset must be tiny, demo or paper, got {self.preset!r}")
        if self.batch_size < 1 or self.val_every < 1 or self.val_samples < 1:
            raise ValueError("batch_size, val_every and val_samples must be >= 1")
        if not self.lr > 0 or not self.epochs > 0 or self.warmup_steps < 0:
            raise ValueError("lr and epochs must be > 0 and warmup_steps >= 0")
        if self.max_steps is not None and self.max_steps < 0:
            raise ValueError(f"max_steps must be >= 0, got {self.max_steps}")

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-able dict (tuples become lists)."""
        return {
            f.name: list(v) if isinstance(v := getattr(self, f.name), tuple) else v for f in dataclasses.fields(self)
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> TrainConfig:
        """Inverse of ``to_dict``; unknown keys raise ``ValueError``, missing ones take the defaults."""
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = set(d) - names
        if unknown:
            raise ValueError(f"unknown TrainConfig keys: {sorted(unknown)}")
        return cls(**{k: _coerce(k, v) for k, v in d.items()})

    @classmethod
    def from_legacy_args(cls, args: dict[str, Any]) -> TrainConfig:
        """Returns the TrainConfig of a checkpoint written before it existed, from its ``args`` (the
        argparse namespace of the run's last invocation). Options older runs lacked take the values
        those runs used: ``augment`` "classic", ``val_masks`` "exact"."""
        names = {f.name for f in dataclasses.fields(cls)}
        d = {k: v for k, v in args.items() if k in names}
        d.setdefault("augment", "classic")
        d.setdefault("val_masks", "exact")
        if _bool(args.get("no_augment", False)):
            d["augment"] = "none"
        if "set" in args:
            d["overrides"] = args["set"] or ()
        return cls.from_dict(d)

    def resume_with(self, given: dict[str, Any]) -> TrainConfig:
        """Returns the config a resumed run trains with: this one, changed where ``given`` (the
        options given on the resuming command line, as TrainConfig fields) may change it.

        A new schedule length takes both ``epochs`` and ``max_steps`` from the command line (an
        ``--epochs`` alone then ends a run that had ``--max-steps``). Raises ``ValueError`` naming
        every other option given with a value that differs from the run's.
        """
        given = {k: _coerce(k, v) for k, v in given.items()}
        conflicts = [
            f"{k}={v!r} (the run has {getattr(self, k)!r})"
            for k, v in given.items()
            if k not in self.RESUMABLE and not _same(k, getattr(self, k), v)
        ]
        if conflicts:
            raise ValueError("a resumed run keeps its training config; these differ: " + ", ".join(conflicts))
        changes = {k: v for k, v in given.items() if k in self.RESUMABLE}
        if "epochs" in changes or "max_steps" in changes:
            changes.setdefault("epochs", TrainConfig.epochs)
            changes.setdefault("max_steps", None)
        return dataclasses.replace(self, **changes)


def _coerce(name: str, v: Any) -> Any:
    """Types a TrainConfig value (config.json of older runs held every option as a string)."""
    if v is None or (v == "None" and name in _OPTIONAL_FIELDS):
        return None
    if name in _INT_FIELDS or name == "max_steps":
        return int(v)
    if name in _FLOAT_FIELDS:
        return float(v)
    if name == "bf16":
        return _bool(v)
    if name == "overrides":
        return tuple(str(x) for x in v)
    if name in ("data", "init"):
        return str(v)
    return v


def _bool(v: Any) -> bool:
    if isinstance(v, str):
        if v.lower() not in ("true", "false", "1", "0"):
            raise ValueError(f"not a boolean: {v!r}")
        return v.lower() in ("true", "1")
    return bool(v)


def _same(name: str, a: Any, b: Any) -> bool:
    """Whether two values of a TrainConfig field are the same option (paths compared resolved)."""
    if name in ("data", "init") and a is not None and b is not None:
        return Path(a).resolve() == Path(b).resolve()
    return a == b
