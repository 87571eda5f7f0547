"""Bring your own objects: meshes in, a fine-tuned, evaluated and exported model out (``dclpose objects train``).

The stages, in order (each records its wall time and settings in ``<out>/state.json``):

============  ==================================================================================
stage         what it does / writes under ``<out>``
============  ==================================================================================
meshes        reads every mesh of MESHES_DIR (:func:`dclpose.objects.mesh_formats.read_mesh`),
              centres it on its bounding box and checks its size against ``--unit``
              (``normalize_mesh``); per-file errors; ``meshes/obj_XXXXXX.ply`` (mm, colours, uv) +
              texture PNG, ``meshes/summary.json``
symmetries    the symmetries MESHES_DIR/symmetries.json declares, else the ones
              :func:`dclpose.objects.symmetry_detect.detect_symmetries` proposes; printed for a
              person to confirm; ``symmetries.json`` (the same format, centred frame),
              ``symmetries_report.json`` (every candidate with its measured error)
dataset       a BOP dataset ``data/``: the demo objects (``dclpose.synth.objects.write_demo_models``)
              and the new ones (ids after the demo's), ``models/`` dense PLY in mm (no edge over
              ``MODEL_MAX_EDGE_M``, as the demo models), ``models_sim/`` OBJ (m) for pybullet,
              ``models_info.json`` with the symmetries
render        ``data/train`` (+ ``train_cam``: other cameras) of mixed scenes (the new objects with
              demo objects and clutter), ``data/train_replay`` of demo objects only (so the
              fine-tune keeps them: replay against forgetting), ``data/val`` and the held-out ``test``, ``test_noisy``
              (``--depth-noise sensor``), ``test_masks`` (``--mask-noise``), ``test_cam``
              (``--camera-variety``); scene by scene, so an interrupted render resumes
baseline      exports the ``--init`` weights with every object's features (``artifacts_init/``: the
              demo model with the objects onboarded only) and evaluates it on the test splits,
              network + ICP as served (``eval/before/<split>/``)
train         fine-tunes from ``--init`` (``dclpose.model.train``, run folder ``train/``; resumes from
              ``train/last.pt``)
export        ``artifacts/`` (``dclpose serve --model-dir <out>/artifacts``; the objects' meshes in
              ``artifacts/models`` for the ICP) and the fp16 release ``checkpoint/model.pt``
evaluate      the exported model on the same splits (``eval/after/<split>/``)
report        ``report.md`` + ``report.json``: per object ADD(-S) < 0.1 d before and after, stage times
============  ==================================================================================

Resuming: a stage is marked ``running`` in state.json when it starts and ``done`` with its wall
time when it ends; a rerun of the same command skips the done stages and resumes the interrupted
one from what it left (rendered scenes, ``train/last.pt``, evaluated splits). Each stage records the
settings it ran with: a rerun whose settings differ for a done stage stops and names them;
``--from-stage NAME`` redoes NAME and every stage after it (their outputs are removed first).
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import json
import math
import multiprocessing as mp
import os
import shutil
import time
import zlib
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import Any

import numpy as np

from dclpose.core.bop.models import ModelInfo, load_model, read_models_info, write_models_info
from dclpose.core.fileio import atomic_write_text
from dclpose.core.ply import Mesh, write_ply
from dclpose.core.units import MM_PER_M
from dclpose.objects.mesh_formats import SUPPORTED_SUFFIXES, MeshLoadError, MeshSizeError, normalize_mesh, read_mesh

__all__ = [
    "FIRST_NEW_ID",
    "PRESETS",
    "STAGES",
    "TEST_SPLITS",
    "ObjectsConfig",
    "PipelineError",
    "Pipeline",
    "find_mesh_files",
    "parse_symmetries_json",
    "run_pipeline",
]

STAGES = ("meshes", "symmetries", "dataset", "render", "baseline", "train", "export", "evaluate", "report")
STAGE_HELP = {
    "meshes": "check and normalise the meshes",
    "symmetries": "declared or proposed symmetries",
    "dataset": "BOP models: demo objects + new ones",
    "render": "training, validation and held-out test splits",
    "baseline": "the init weights with the objects onboarded, evaluated",
    "train": "fine-tune from the init weights",
    "export": "the served artefact folder",
    "evaluate": "the fine-tuned model on the test splits",
    "report": "report.md + report.json",
}
TEST_SPLITS = ("test", "test_noisy", "test_masks", "test_cam")
TRAIN_SPLITS = ("train", "train_cam", "train_replay")
FREEZES = ("none", "model_backbone", "backbones", "model_encoder")  # dclpose.model.config.FREEZES (torch-free here)
#: the first id of a new object: after every demo object's (dclpose.synth.objects.DEMO_OBJECTS)
FIRST_NEW_ID = 9
STATE_FORMAT = 1
DEFAULT_INIT = Path(__file__).resolve().parents[2] / "checkpoints" / "demo" / "model.pt"
#: split -> offset of its seed from the run's base seed (distinct scenes in every split)
_SPLIT_SEEDS = {
    **{"train": 0, "train_cam": 1, "val": 2, "test": 3, "test_noisy": 4, "test_masks": 5, "test_cam": 6},
    "train_replay": 7,
}
_SYMMETRY_KEYS = {"symmetries_discrete", "symmetries_continuous"}
_SYMMETRY_EXTRA_KEYS = {"frame", "source", "note", "name"}


class PipelineError(RuntimeError):
    """A problem the user can fix (bad meshes, settings that differ from a finished stage's, ...)."""


# ============================================================================ settings
@dataclass(frozen=True)
class ObjectsConfig:
    """Every setting of a run (``dclpose objects train --help`` lists them); ``PRESETS`` holds the defaults.

    Sizes: ``*_scenes`` x ``frames_per_scene`` (train, train_cam) or ``test_frames_per_scene``
    (val and the four test splits); ``new_per_scene`` new objects (all when there are fewer) and
    ``demo_per_scene`` demo objects in every scene, plus ``distractors`` unannotated primitives;
    ``replay_scenes`` more training scenes hold ``replay_per_scene`` demo objects and no new one
    (their share of the training targets is what keeps the demo objects from being forgotten).
    """

    meshes_dir: Path
    out: Path
    unit: str
    preset: str = "demo"
    init: Path | None = None
    demo_objects: tuple[int, ...] = (1, 2, 3, 4, 5, 6, 7, 8)
    # --- render
    train_scenes: int = 200
    train_cam_scenes: int = 30
    replay_scenes: int = 120
    replay_per_scene: tuple[int, int] = (3, 6)
    val_scenes: int = 4
    test_scenes: int = 16
    frames_per_scene: int = 8
    test_frames_per_scene: int = 5
    width: int = 640
    height: int = 480
    distance_m: tuple[float, float] = (0.4, 1.2)
    cam_resolutions: tuple[tuple[int, int], ...] = ((640, 480), (1280, 720))
    cam_distance_m: tuple[float, float] = (0.3, 1.5)
    new_per_scene: int = 4
    demo_per_scene: tuple[int, int] = (1, 3)
    distractors: tuple[int, int] = (0, 3)
    color_jitter: float = 0.15
    # --- train
    steps: int = 5000
    batch_size: int = 16
    lr: float = 5e-4
    warmup_steps: int = 100
    val_every: int = 500
    val_samples: int = 150
    max_minutes: float | None = 58.0
    bf16: bool | None = None  # None: bf16 where the CPU multiplies it natively (AMX / AVX512-BF16), else fp32
    # none | model_backbone | backbones | model_encoder: what keeps the init's weights (None: the default,
    # FINETUNE_DEFAULTS with an init, none from scratch)
    freeze: str | None = None
    # DCL-Net refinement iterations of the fine-tuned model, trained, validated and served (None: the default,
    # FINETUNE_DEFAULTS with an init, at most the init's; from scratch the preset network's)
    refine_iters: int | None = None
    use: str = "best"  # the checkpoint exported: best.pt (validation) or last.pt
    # --- evaluation / export
    icp: bool = True
    hypotheses: str = "auto"  # the rotation search after the ICP (POSE_HYPOTHESES), as served
    parity_batches: tuple[int, ...] = (1, 8)
    # --- checks
    sym_max_error: float = 0.03
    skip_broken: bool = False
    seed: int = 0
    # --- session (not part of any stage's settings)
    workers: int | None = None
    threads: int | None = None
    from_stage: str | None = None
    stop_after: str | None = None
    progress: bool = True

    SESSION = ("workers", "threads", "from_stage", "stop_after", "progress", "max_minutes")

    def __post_init__(self) -> None:
        if self.unit not in ("mm", "m"):
            raise PipelineError(f"--unit must be mm or m, got {self.unit!r}")
        for name in ("from_stage", "stop_after"):
            v = getattr(self, name)
            if v is not None and v not in STAGES:
                raise PipelineError(f"--{name.replace('_', '-')} must be one of {', '.join(STAGES)}, got {v!r}")
        if self.freeze is not None and self.freeze not in FREEZES:
            raise PipelineError(f"--freeze must be one of {', '.join(FREEZES)}, got {self.freeze!r}")
        if self.freeze not in (None, "none") and self.init is None:
            raise PipelineError(f"--freeze {self.freeze} keeps weights of --init: it needs --init (not none)")
        if self.refine_iters is not None and self.refine_iters < 0:
            raise PipelineError(f"--refine-iters must be >= 0, got {self.refine_iters}")
        if self.use not in ("best", "last"):
            raise PipelineError(f"--use must be best or last, got {self.use!r}")
        counts = ("train_scenes", "frames_per_scene", "test_frames_per_scene", "test_scenes", "steps", "batch_size")
        for name in counts:
            if getattr(self, name) < 1:
                raise PipelineError(f"{name.replace('_', '-')} must be >= 1")
        if self.train_cam_scenes < 0 or self.val_scenes < 0 or self.replay_scenes < 0:
            raise PipelineError("--train-cam-scenes, --replay-scenes and --val-scenes must be >= 0")
        if not 1 <= self.replay_per_scene[0] <= self.replay_per_scene[1]:
            raise PipelineError("need 1 <= MIN <= MAX for --replay-per-scene")
        if self.new_per_scene < 1 or not 0 <= self.demo_per_scene[0] <= self.demo_per_scene[1]:
            raise PipelineError("need --new-per-scene >= 1 and 0 <= MIN <= MAX for --demo-per-scene")
        unknown = sorted(set(self.demo_objects) - set(range(1, FIRST_NEW_ID)))
        if unknown:
            raise PipelineError(f"--demo-objects: no demo object has the id(s) {unknown} (1..{FIRST_NEW_ID - 1})")

    @property
    def render_workers(self) -> int:
        return self.workers or len(os.sched_getaffinity(0))

    @property
    def train_bf16(self) -> bool:
        """Whether the fine-tune autocasts to bf16: as set, else where the CPU has native bf16. Without
        it torch emulates bf16: on an AVX2-only AMD EPYC (2026-12-22) a step of 16 took 51 s against
        1.4 s in fp32."""
        if self.bf16 is not None:
            return bool(self.bf16)
        from dclpose.runtime.sessions import cpu_has_native_bf16

        return cpu_has_native_bf16()

    @property
    def train_freeze(self) -> str:
        """What the fine-tune keeps of the init: as set, else FINETUNE_DEFAULTS's with an init and none
        from scratch (nothing to keep)."""
        if self.freeze is not None:
            return self.freeze
        return FINETUNE_DEFAULTS["freeze"] if self.init is not None else "none"

    @property
    def cpu_threads(self) -> int:
        return self.threads or len(os.sched_getaffinity(0))


#: The fine-tune's defaults where it starts from an init (a run from scratch has nothing to freeze and
#: keeps its network's iterations). Both make a step cheaper, and so buy more steps of the time budget
#: (the fine-tune is budget-bound on a 2-core CPU): a step of 16 in fp32 1.45x cheaper on an AVX2-only
#: AMD EPYC, and more accurate on held-out renders of four new objects with the demo objects kept
#: (docs/OWN_OBJECTS.md, "One refinement iteration, model backbone frozen"). ``refine_iters`` is at most
#: the init's (an init without a refiner keeps none).
FINETUNE_DEFAULTS: dict[str, Any] = {"freeze": "model_backbone", "refine_iters": 1}

#: preset -> defaults (the ObjectsConfig fields); "tiny" makes every size tiny (tests: a minute or two)
PRESETS: dict[str, dict[str, Any]] = {
    "demo": {"init": DEFAULT_INIT},
    "tiny": {
        "init": None,
        "demo_objects": (5,),
        "train_scenes": 2,
        "train_cam_scenes": 0,
        "replay_scenes": 1,
        "replay_per_scene": (1, 1),
        "val_scenes": 1,
        "test_scenes": 1,
        "frames_per_scene": 2,
        "test_frames_per_scene": 1,
        "width": 160,
        "height": 120,
        "distance_m": (0.35, 0.45),
        "cam_resolutions": ((160, 120), (192, 144)),
        "cam_distance_m": (0.35, 0.45),
        "new_per_scene": 2,
        "demo_per_scene": (1, 1),
        "distractors": (0, 0),
        "steps": 4,
        "batch_size": 2,
        "lr": 1e-3,
        "warmup_steps": 1,
        "val_every": 2,
        "val_samples": 4,
        "max_minutes": None,
        "bf16": False,
        "use": "last",
        "parity_batches": (1,),
    },
}


def make_config(meshes_dir, out, unit: str, preset: str = "demo", **given: Any) -> ObjectsConfig:
    """An ObjectsConfig from a preset's defaults and the options given (None: the preset's)."""
    if preset not in PRESETS:
        raise PipelineError(f"--preset must be one of {', '.join(PRESETS)}, got {preset!r}")
    names = {f.name for f in fields(ObjectsConfig)}
    unknown = set(given) - names
    if unknown:
        raise TypeError(f"unknown settings {sorted(unknown)}")
    values = {**PRESETS[preset], **{k: v for k, v in given.items() if v is not None}}
    init = values.get("init")
    values["init"] = None if init is None or str(init).lower() in ("none", "") else Path(init)
    pairs = ("distance_m", "cam_distance_m", "demo_per_scene", "replay_per_scene", "distractors", "parity_batches")
    for k in ("demo_objects", *pairs):
        if k in values:
            values[k] = tuple(values[k])
    if "cam_resolutions" in values:
        values["cam_resolutions"] = tuple(tuple(r) for r in values["cam_resolutions"])
    return ObjectsConfig(meshes_dir=Path(meshes_dir), out=Path(out), unit=unit, preset=preset, **values)


# ============================================================================ small helpers
def _now() -> str:
    return _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _json(data: Any) -> str:
    return json.dumps(data, indent=2, default=_json_default) + "\n"


def _json_default(o: Any):
    if isinstance(o, Path):
        return str(o)
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, tuple):
        return list(o)
    raise TypeError(f"not JSON-serialisable: {type(o).__name__}")


def _plain(data: Any) -> Any:
    """JSON round trip: tuples -> lists, paths -> str (what a stored stage key reads back as)."""
    return json.loads(json.dumps(data, default=_json_default))


def _fmt_s(seconds: float | None) -> str:
    if seconds is None:
        return "-"
    if seconds < 60:
        return f"{seconds:.1f} s"
    if seconds < 3600:
        return f"{int(seconds // 60)} min {int(round(seconds % 60)):02d} s"
    return f"{int(seconds // 3600)} h {int(round(seconds % 3600 / 60)):02d} min"


def _table(header: Sequence[str], rows: Sequence[Sequence[Any]], align: str | None = None) -> str:
    """A GitHub markdown table (``align``: one letter per column, l or r; default l then r)."""
    align = align or ("l" + "r" * (len(header) - 1))
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" if a == "l" else "---:" for a in align) + "|"]
    lines += ["| " + " | ".join(str(c) for c in r) + " |" for r in rows]
    return "\n".join(lines)


def _vec(v, digits: int = 1) -> str:
    return "(" + ", ".join(f"{float(x):.{digits}f}" for x in v) + ")"


def _axis_angle_deg(R: np.ndarray) -> tuple[np.ndarray, float]:
    angle = math.degrees(math.acos(max(-1.0, min(1.0, (float(np.trace(R)) - 1.0) / 2.0))))
    if angle < 1e-6:
        return np.array([0.0, 0.0, 1.0]), 0.0
    if 180.0 - angle < 1e-4:
        w, vecs = np.linalg.eigh((R + R.T) / 2.0)
        a = vecs[:, -1]
    else:
        a = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    a = a / np.linalg.norm(a)
    if a[np.argmax(np.abs(a))] < 0 and 180.0 - angle < 1e-4:  # a flip's axis has no sign: show it positive
        a = -a
    return np.round(a, 4) + 0.0, angle


def describe_symmetries(entry: dict) -> str:
    """One line for a models_info entry's symmetries (mm): 'continuous about (0, 0, 1); 180 deg about (1, 0, 0)'."""
    parts = []
    for c in entry.get("symmetries_continuous") or []:
        off = c.get("offset", [0, 0, 0])
        through = "" if np.allclose(off, 0, atol=1e-6) else f" through {_vec(off)} mm"
        parts.append(f"continuous about {_vec(c['axis'], 3)}{through}")
    for T in entry.get("symmetries_discrete") or []:
        M = np.asarray(T, np.float64).reshape(4, 4)
        axis, angle = _axis_angle_deg(M[:3, :3])
        parts.append(f"{angle:.0f} deg about {_vec(axis, 3)}")
    return "; ".join(parts) if parts else "none (asymmetric: ADD)"


# ============================================================================ meshes
def find_mesh_files(meshes_dir: Path) -> list[Path]:
    """The mesh files of a folder: its own files with a supported suffix, and those of its
    immediate subfolders (an OBJ with its MTL and textures in a folder of its own), sorted."""
    meshes_dir = Path(meshes_dir)
    if not meshes_dir.is_dir():
        raise PipelineError(f"{meshes_dir} is not a folder")
    out: list[Path] = []
    for p in sorted(meshes_dir.iterdir()):
        if p.name.startswith("."):
            continue
        if p.is_file() and p.suffix.lower() in SUPPORTED_SUFFIXES:
            out.append(p)
        elif p.is_dir():
            out += sorted(q for q in p.iterdir() if q.is_file() and q.suffix.lower() in SUPPORTED_SUFFIXES)
    if not out:
        raise PipelineError(f"no mesh files ({', '.join(SUPPORTED_SUFFIXES)}) in {meshes_dir} or its subfolders")
    return out


def _rel(path: Path, root: Path) -> str:
    return path.relative_to(root).as_posix()


# ============================================================================ symmetries.json
def _transform(values, where: str) -> np.ndarray:
    try:
        M = np.asarray(values, np.float64).reshape(4, 4)
    except (TypeError, ValueError):
        raise PipelineError(f"{where}: a discrete symmetry must be 16 numbers (a row-major 4x4)") from None
    R = M[:3, :3]
    if not np.isfinite(M).all() or not np.allclose(M[3], [0, 0, 0, 1], atol=1e-6):
        raise PipelineError(f"{where}: the last row of a 4x4 transform must be 0 0 0 1")
    if not np.allclose(R @ R.T, np.eye(3), atol=1e-3) or np.linalg.det(R) < 0:
        raise PipelineError(f"{where}: the 3x3 part must be a rotation (orthonormal, determinant +1)")
    return M


def parse_symmetries_json(path: Path, objects: list[dict]) -> dict[int, dict | None]:
    """MESHES_DIR/symmetries.json -> {obj_id: models_info symmetry keys in the *centred* frame (mm),
    or None (propose them)}; objects it does not name are None. ``objects``: the meshes stage's rows.

    Keys name a mesh by its path under MESHES_DIR, its file name or its stem; a value is ``"detect"``
    or an object with BOP's ``symmetries_discrete`` / ``symmetries_continuous`` (translations and
    offsets in mm; ``{}`` declares the object asymmetric) and optionally ``"frame"``: ``"file"`` (the
    default: the mesh file's own coordinates) or ``"centred"`` (after the bounding-box centring, as
    ``<out>/symmetries.json`` writes them).
    """
    try:
        raw = json.loads(Path(path).read_text())
    except (OSError, ValueError) as e:
        raise PipelineError(f"{path}: not readable JSON ({e})") from None
    if not isinstance(raw, dict):
        raise PipelineError(f"{path}: expected an object keyed by mesh file name")
    by_name: dict[str, dict] = {}
    for o in objects:
        for k in {o["file"], Path(o["file"]).name, Path(o["file"]).stem, o["name"]}:
            by_name.setdefault(k, o)
    out: dict[int, dict | None] = {int(o["obj_id"]): None for o in objects}
    for key, value in raw.items():
        where = f"{path}: {key!r}"
        if key not in by_name:
            known = ", ".join(o["file"] for o in objects)
            raise PipelineError(f"{where} names no mesh of the folder (meshes: {known})")
        obj = by_name[key]
        if value == "detect" or value is None:
            continue
        if not isinstance(value, dict):
            raise PipelineError(f'{where}: expected "detect" or an object with symmetries_discrete / _continuous')
        bad = set(value) - _SYMMETRY_KEYS - _SYMMETRY_EXTRA_KEYS
        if bad:
            raise PipelineError(f"{where}: unknown keys {sorted(bad)} (allowed: {sorted(_SYMMETRY_KEYS | {'frame'})})")
        frame = value.get("frame", "file")
        if frame not in ("file", "centred"):
            raise PipelineError(f'{where}: "frame" must be "file" or "centred", got {frame!r}')
        o_mm = np.zeros(3) if frame == "centred" else np.asarray(obj["offset_mm"], np.float64)
        entry: dict[str, Any] = {}
        disc = []
        for i, t in enumerate(value.get("symmetries_discrete") or []):
            M = _transform(t, f"{where} symmetries_discrete[{i}]")
            R = M[:3, :3]
            M[:3, 3] = M[:3, 3] + o_mm - R @ o_mm  # T' = Tr(o) T Tr(-o): the same turn about the moved point
            disc.append([round(float(x), 9) + 0.0 for x in M.reshape(-1)])
        cont = []
        for i, c in enumerate(value.get("symmetries_continuous") or []):
            try:
                axis = np.asarray(c["axis"], np.float64).reshape(3)
                off = np.asarray(c.get("offset", [0, 0, 0]), np.float64).reshape(3)
            except (KeyError, TypeError, ValueError, AttributeError):
                raise PipelineError(
                    f'{where} symmetries_continuous[{i}]: expected {{"axis": [x, y, z], "offset": [x, y, z]}}'
                ) from None
            n = float(np.linalg.norm(axis))
            if not n > 0 or not np.isfinite(off).all():
                raise PipelineError(f"{where} symmetries_continuous[{i}]: the axis must be a non-zero vector")
            cont.append({"axis": [float(x) for x in axis / n], "offset": [round(float(x), 9) for x in off + o_mm]})
        if disc:
            entry["symmetries_discrete"] = disc
        if cont:
            entry["symmetries_continuous"] = cont
        out[int(obj["obj_id"])] = entry
    return out


def _symmetry_transforms_m(entry: dict) -> tuple[np.ndarray, list]:
    disc = np.array(entry.get("symmetries_discrete") or [], np.float64).reshape(-1, 4, 4)
    disc[:, :3, 3] /= MM_PER_M
    cont = [
        (np.asarray(c["axis"], np.float64), np.asarray(c.get("offset", [0, 0, 0]), np.float64) / MM_PER_M)
        for c in entry.get("symmetries_continuous") or []
    ]
    return disc, cont


def check_declared(mesh_m: Mesh, entry: dict, diameter_m: float, seed: int = 0) -> float:
    """The largest 95th-percentile distance (relative to the diameter) from surface samples moved by
    each declared symmetry to the nearest of 12,000 other samples (sampling gaps included: about
    1-2 % for a symmetry that holds): a check that a declared symmetry is in the right frame."""
    from dclpose.core.mesh import sample_surface
    from dclpose.core.spatial import nearest_distances
    from dclpose.core.symmetry import axis_angle_matrix

    rng = np.random.default_rng(seed)
    ref = sample_surface(mesh_m.vertices, mesh_m.faces, 12000, rng)[0]
    q = sample_surface(mesh_m.vertices, mesh_m.faces, 1000, rng)[0]
    disc, cont = _symmetry_transforms_m(entry)
    moves = [(T[:3, :3], T[:3, 3]) for T in disc]
    for axis, off in cont:
        for angle in (0.61, 1.7, 2.9, 4.4):
            R = axis_angle_matrix(axis / np.linalg.norm(axis), angle)
            moves.append((R, off - R @ off))
    worst = 0.0
    for R, t in moves:
        d = nearest_distances(q @ R.T + t, ref)
        worst = max(worst, float(np.percentile(d, 95)) / diameter_m)
    return worst


# ============================================================================ models of the new objects
def _bake(texture: np.ndarray, uv: np.ndarray) -> np.ndarray:
    from dclpose.core.mesh import _texture_lookup

    return np.rint(_texture_lookup(texture, np.asarray(uv, np.float64)) * 255.0).clip(0, 255).astype(np.uint8)


def face_color_atlas(vertices: np.ndarray, faces: np.ndarray, colors: np.ndarray):
    """A mesh with per-vertex colours as a textured one (pybullet draws textures, not vertex colours):
    every triangle gets its own 2 x 2 px cell of the atlas in the mean colour of its corners, and its
    three (unshared) corners the uv of the cell's centre. Returns (vertices (3F, 3), faces (F, 3),
    uv (3F, 2), image (S, S, 3) uint8); the surface is the same."""
    F = len(faces)
    cells = int(math.ceil(math.sqrt(F)))
    size = 2 * cells
    mean = np.rint(np.asarray(colors, np.float64)[faces].mean(axis=1)).clip(0, 255).astype(np.uint8)
    image = np.zeros((size, size, 3), np.uint8)
    k = np.arange(F)
    ci, cj = k % cells, k // cells
    for dy in (0, 1):
        for dx in (0, 1):
            image[2 * cj + dy, 2 * ci + dx] = mean
    u = (2 * ci + 1) / size
    v = 1.0 - (2 * cj + 1) / size  # uv's v points up, the image's rows down
    uv = np.repeat(np.stack([u, v], axis=1), 3, axis=0)
    return vertices[faces].reshape(-1, 3), np.arange(3 * F).reshape(F, 3), uv, image


def _texture_visuals(trimesh, uv: np.ndarray, image: np.ndarray):
    """uv + image as trimesh visuals whose material is white (the MTL's Kd 1 1 1: the texture as is)."""
    from PIL import Image

    material = trimesh.visual.material.SimpleMaterial(image=Image.fromarray(image), diffuse=(255, 255, 255, 255))
    return trimesh.visual.TextureVisuals(uv=uv, material=material)


def write_new_model(
    dataset_root: Path, obj_id: int, mesh_m: Mesh, texture: np.ndarray | None, max_edge_m: float
) -> dict[str, Any]:
    """Writes one new object like ``write_demo_models`` writes a demo one: ``models/obj_X.ply`` (mm,
    dense: no edge longer than ``max_edge_m``, vertex colours, normals) and ``models_sim/obj_X/``
    (``obj_X.obj`` in metres for pybullet, with its texture: the file's own, or an atlas of the
    vertex colours; ``obj_X.ply`` the same coarse mesh in mm, for the silhouettes). Returns facts."""
    import trimesh

    from dclpose.core.mesh import subdivide_to_edge_length, weld_vertices

    v = np.asarray(mesh_m.vertices, np.float64)
    f = np.asarray(mesh_m.faces, np.int64)
    textured = texture is not None and mesh_m.uv is not None and len(mesh_m.uv) == len(v)
    colors = mesh_m.colors if mesh_m.colors is not None else np.full((len(v), 3), 128, np.uint8)
    if textured:
        assert texture is not None and mesh_m.uv is not None
        colors = _bake(texture, mesh_m.uv)
    attrs: dict[str, np.ndarray] = {"colors": colors.astype(np.float64)}
    if textured:
        attrs["uv"] = np.asarray(mesh_m.uv, np.float64)
    dv, df, dattrs = subdivide_to_edge_length(v, f, max_edge_m, attrs)
    if textured:
        assert texture is not None
        dcol = _bake(texture, dattrs["uv"])
    else:
        dcol = np.clip(np.round(dattrs["colors"]), 0, 255).astype(np.uint8)
    dv, df, wattrs, _ = weld_vertices(dv, df, {"colors": dcol})
    dcol = wattrs["colors"]
    normals = np.asarray(trimesh.Trimesh(dv, df, process=False).vertex_normals)
    models_dir = Path(dataset_root) / "models"
    models_dir.mkdir(parents=True, exist_ok=True)
    write_ply(models_dir / f"obj_{obj_id:06d}.ply", dv * MM_PER_M, df, normals=normals, colors=dcol)

    sim_dir = Path(dataset_root) / "models_sim" / f"obj_{obj_id:06d}"
    shutil.rmtree(sim_dir, ignore_errors=True)
    sim_dir.mkdir(parents=True)
    coarse_normals = np.asarray(trimesh.Trimesh(v, f, process=False).vertex_normals)
    write_ply(sim_dir / f"obj_{obj_id:06d}.ply", v * MM_PER_M, f, normals=coarse_normals, colors=colors)
    uniform = len(colors) > 0 and int(np.ptp(colors, axis=0).max()) == 0
    if textured:
        assert texture is not None
        assert mesh_m.uv is not None
        tm = trimesh.Trimesh(v, f, visual=_texture_visuals(trimesh, mesh_m.uv, texture), process=False)
        sim_look = f"its texture ({texture.shape[1]} x {texture.shape[0]} px)"
    elif uniform:
        tm = trimesh.Trimesh(v, f, process=False)  # SimObject renders it in its one colour
        sim_look = f"uniform colour {tuple(int(c) for c in colors[0])}"
    else:
        av, af, auv, image = face_color_atlas(v, f, colors)
        tm = trimesh.Trimesh(av, af, visual=_texture_visuals(trimesh, auv, image), process=False)
        sim_look = f"vertex colours as a per-face atlas ({image.shape[0]} px)"
    tm.export(sim_dir / f"obj_{obj_id:06d}.obj", include_texture=True)
    return {"dense_vertices": int(len(dv)), "dense_faces": int(len(df)), "sim": sim_look}


# ============================================================================ rendering
_WORKER: dict[str, Any] = {}


def _init_render_worker(root: str, obj_ids: list[int]) -> None:
    """Loads what pybullet needs per object once per process (as dclpose.synth.cli's workers do)."""
    from dclpose.synth.scenes import SimObject

    base = Path(root)
    meshes = {}
    for obj_id in obj_ids:
        sim_dir = base / "models_sim" / f"obj_{obj_id:06d}"
        coarse = (sim_dir / f"obj_{obj_id:06d}.ply").is_file()
        mesh = load_model(sim_dir if coarse else base / "models", obj_id)  # metres
        meshes[obj_id] = SimObject.from_mesh(sim_dir / f"obj_{obj_id:06d}.obj", mesh.vertices, mesh.faces, mesh.colors)
    _WORKER.update(root=base, meshes=meshes)


def _render_job(job: tuple) -> tuple[str, int]:
    """One scene with exactly the objects of the job (the synth generator draws them at random)."""
    from dclpose.synth.cli import scene_seed
    from dclpose.synth.scenes import render_scene

    split, scene_id, seed, cfg, ids = job
    meshes = {i: _WORKER["meshes"][i] for i in ids}
    cfg = replace(cfg, objects_per_scene=(len(ids), len(ids)))
    n = render_scene(_WORKER["root"] / split / f"{scene_id:06d}", cfg, meshes, scene_seed(seed, split, scene_id))
    return split, n


def scene_objects(
    seed: int, split: str, scene_id: int, new_ids: Sequence[int], demo_ids: Sequence[int], cfg: ObjectsConfig
) -> list[int]:
    """The objects of one scene: ``new_per_scene`` new ones (all if fewer) and ``demo_per_scene``
    demo ones, drawn from a stream of their own (seed, split, scene); a ``train_replay`` scene
    holds ``replay_per_scene`` demo objects and no new one."""
    rng = np.random.default_rng(np.random.SeedSequence([seed, zlib.crc32(split.encode()), scene_id, 0x0B1EC7]))
    replay = split == "train_replay"
    n_new = 0 if replay else min(cfg.new_per_scene, len(new_ids))
    new = rng.choice(np.asarray(new_ids), size=n_new, replace=False) if n_new else np.zeros(0, np.int64)
    lo, hi = cfg.replay_per_scene if replay else cfg.demo_per_scene
    k = min(int(rng.integers(lo, hi + 1)), len(demo_ids))
    demo = rng.choice(np.asarray(demo_ids), size=k, replace=False) if k else np.zeros(0, np.int64)
    return sorted(int(i) for i in (*new, *demo))


def split_plan(cfg: ObjectsConfig) -> list[tuple[str, int, int, Any]]:
    """[(split, scenes, frames per scene, SceneConfig)] of the render stage (splits with 0 scenes left out).

    The realistic test splits are made as ``python -m dclpose.synth.cli`` makes them with
    ``--depth-noise sensor``, ``--mask-noise`` and ``--camera-variety``.
    """
    from dclpose.synth.cli import DEPTH_NOISE
    from dclpose.synth.masks import MaskNoise
    from dclpose.synth.scenes import CameraVariety, SceneConfig

    base = replace(
        SceneConfig(),
        width=cfg.width,
        height=cfg.height,
        distance_m=(float(cfg.distance_m[0]), float(cfg.distance_m[1])),
        distractors_per_scene=(int(cfg.distractors[0]), int(cfg.distractors[1])),
    )
    variety = CameraVariety(
        resolutions=tuple((int(w), int(h)) for w, h in cfg.cam_resolutions),
        distance_m=(float(cfg.cam_distance_m[0]), float(cfg.cam_distance_m[1])),
    )
    plan = [
        ("train", cfg.train_scenes, cfg.frames_per_scene, replace(base, color_jitter=cfg.color_jitter)),
        (
            "train_cam",
            cfg.train_cam_scenes,
            cfg.frames_per_scene,
            replace(base, color_jitter=cfg.color_jitter, camera_variety=variety),
        ),
        ("train_replay", cfg.replay_scenes, cfg.frames_per_scene, replace(base, color_jitter=cfg.color_jitter)),
        ("val", cfg.val_scenes, cfg.test_frames_per_scene, base),
        ("test", cfg.test_scenes, cfg.test_frames_per_scene, base),
        ("test_noisy", cfg.test_scenes, cfg.test_frames_per_scene, replace(base, depth_noise=DEPTH_NOISE["sensor"])),
        ("test_masks", cfg.test_scenes, cfg.test_frames_per_scene, replace(base, mask_noise=MaskNoise.segmenter())),
        ("test_cam", cfg.test_scenes, cfg.test_frames_per_scene, replace(base, camera_variety=variety)),
    ]
    return [(s, n, k, replace(c, frames_per_scene=k)) for s, n, k, c in plan if n > 0]


# ============================================================================ the pipeline
@dataclass
class StageContext:
    """What a stage function gets: the run, and its stage's state entry (``resuming``: it was interrupted)."""

    name: str
    resuming: bool


@dataclass
class RunResult:
    ran: list[str] = field(default_factory=list)
    skipped: list[str] = field(default_factory=list)
    state: dict = field(default_factory=dict)


class Pipeline:
    """One ``dclpose objects train`` run over ``cfg.out`` (see the module doc)."""

    def __init__(self, cfg: ObjectsConfig, argv: Sequence[str] | None = None):
        self.cfg = cfg
        self.out = Path(cfg.out)
        self.argv = list(argv) if argv is not None else None
        self.t0 = time.perf_counter()
        self.data = self.out / "data"
        self.state_path = self.out / "state.json"
        self.state: dict = {}
        self._init_info: dict | None = None
        self._init_refine_iters: int | None = None

    # ------------------------------------------------------------------ logging
    def log(self, stage: str, msg: str) -> None:
        line = f"[{stage} +{time.perf_counter() - self.t0:.0f}s] {msg}"
        print(line, flush=True)
        try:
            with open(self.out / "log.txt", "a") as f:
                f.write(f"{_now()} {line}\n")
        except OSError:
            pass

    def say(self, text: str) -> None:
        """Prints a block (a table) and keeps it in log.txt."""
        print(text, flush=True)
        try:
            with open(self.out / "log.txt", "a") as f:
                f.write(text + "\n")
        except OSError:
            pass

    # ------------------------------------------------------------------ state
    def _load_state(self) -> dict:
        if self.state_path.is_file():
            try:
                state = json.loads(self.state_path.read_text())
            except ValueError as e:
                raise PipelineError(f"{self.state_path} is unreadable ({e}); remove it to start over") from None
            if state.get("format") != STATE_FORMAT:
                raise PipelineError(f"{self.state_path} is of another format ({state.get('format')!r})")
            return state
        return {"format": STATE_FORMAT, "created_utc": _now(), "stages": {}, "sessions": []}

    def _save_state(self) -> None:
        atomic_write_text(self.state_path, _json(self.state))

    @property
    def new_objects(self) -> list[dict]:
        return json.loads((self.out / "meshes" / "summary.json").read_text())["objects"]

    def init_info(self) -> dict | None:
        """The --init checkpoint: path, sha256, its model config and the train preset it implies."""
        if self.cfg.init is None:
            return None
        if self._init_info is None:
            path = Path(self.cfg.init)
            if not path.is_file():
                hint = " (the demo weights ship in a source checkout: pass --init PATH, or --init none)"
                raise PipelineError(f"--init {path}: no such file{hint if path == DEFAULT_INIT else ''}")
            self._init_info = {"path": str(path.resolve()), "sha256": _sha256(path)}
        return self._init_info

    def stage_key(self, name: str) -> dict:
        """The settings a stage's outputs depend on (a done stage is redone only when asked to)."""
        c = self.cfg
        if name == "meshes":
            files = find_mesh_files(c.meshes_dir)
            return {
                "meshes_dir": str(Path(c.meshes_dir).resolve()),
                "unit": c.unit,
                "files": {_rel(p, c.meshes_dir): _sha256(p) for p in files},
                "skip_broken": c.skip_broken,
            }
        if name == "symmetries":
            sym = Path(c.meshes_dir) / "symmetries.json"
            return {"symmetries_json": _sha256(sym) if sym.is_file() else None, "max_rel_error": c.sym_max_error}
        if name == "dataset":
            return {"demo_objects": sorted(c.demo_objects)}
        if name == "render":
            keys = (
                "train_scenes train_cam_scenes replay_scenes replay_per_scene val_scenes test_scenes frames_per_scene "
                "test_frames_per_scene width height distance_m cam_resolutions cam_distance_m new_per_scene "
                "demo_per_scene distractors color_jitter seed"
            ).split()
            return _plain({k: getattr(c, k) for k in keys})
        if name in ("baseline", "train"):
            info = self.init_info()
            key: dict[str, Any] = {"init_sha256": None if info is None else info["sha256"]}
            if name == "baseline":
                return {**key, "icp": c.icp, "hypotheses": c.hypotheses}
            keys = "steps batch_size lr warmup_steps val_every val_samples seed".split()
            # Options newer than the first runs enter the key only where they differ from what those runs
            # did (nothing frozen, the init's iterations): `--freeze none --refine-iters 2` resumes them.
            k = self.train_refine_iters()
            newer: dict[str, Any] = {"freeze": c.train_freeze} if c.train_freeze != "none" else {}
            newer |= {"refine_iters": k} if k is not None and k != self.init_refine_iters() else {}
            return _plain({**key, **{k: getattr(c, k) for k in keys}, "bf16": c.train_bf16, **newer})
        if name == "export":
            return {"use": c.use}
        if name == "evaluate":
            return {"icp": c.icp, "hypotheses": c.hypotheses}
        return {}

    def outputs(self, name: str) -> list[Path]:
        """What a stage writes (removed before it is redone)."""
        o, d = self.out, self.data
        return {
            "meshes": [o / "meshes"],
            "symmetries": [o / "symmetries.json", o / "symmetries_report.json"],
            "dataset": [d / "models", d / "models_sim", d / "camera.json"],
            "render": [d / s for s in (*TRAIN_SPLITS, "val", *TEST_SPLITS)],
            "baseline": [o / "artifacts_init", o / "eval" / "before"],
            "train": [o / "train"],
            "export": [o / "artifacts", o / "checkpoint"],
            "evaluate": [o / "eval" / "after"],
            "report": [o / "report.md", o / "report.json"],
        }[name]

    def _clean(self, name: str) -> None:
        for p in self.outputs(name):
            if p.is_dir():
                shutil.rmtree(p)
            elif p.exists():
                p.unlink()

    # ------------------------------------------------------------------ driver
    def run(self) -> RunResult:
        c = self.cfg
        self.check_refine_iters()  # before the first stage, not after the render an hour later
        self.out.mkdir(parents=True, exist_ok=True)
        self.state = self._load_state()
        stages: dict = self.state.setdefault("stages", {})
        session: dict[str, Any] = {"started_utc": _now(), "argv": self.argv, "ran": [], "skipped": []}
        self.state.setdefault("sessions", []).append(session)
        self.state["settings"] = _plain({k: v for k, v in asdict(c).items() if k not in ObjectsConfig.SESSION})
        from_idx = STAGES.index(c.from_stage) if c.from_stage else len(STAGES)
        # the settings of every done stage that is not to be redone must match; an interrupted stage
        # with other settings starts over (nothing after it ran)
        for name in STAGES[:from_idx]:
            st = stages.get(name)
            if st is None:
                continue
            key = _plain(self.stage_key(name))
            stored = st.get("key") or {}
            if stored != key:
                diff = sorted(k for k in set(key) | set(stored) if key.get(k) != stored.get(k))
                if st.get("status") != "done":
                    self.log(name, f"interrupted earlier with other settings ({', '.join(diff)}): starting it over")
                    stages.pop(name)
                    continue
                raise PipelineError(
                    f"stage {name!r} ran with other settings ({', '.join(diff)} differ) in "
                    f"{self.out}; rerun with --from-stage {name} to redo it and every stage after it, or use "
                    "another --out"
                )
        if c.from_stage:
            for name in STAGES[from_idx:]:
                if name in stages or any(p.exists() for p in self.outputs(name)):
                    self.log(name, "removing its outputs (--from-stage)")
                self._clean(name)
                stages.pop(name, None)
        self._save_state()
        result = RunResult(state=self.state)
        funcs: dict[str, Callable[[StageContext], dict]] = {
            "meshes": self.stage_meshes,
            "symmetries": self.stage_symmetries,
            "dataset": self.stage_dataset,
            "render": self.stage_render,
            "baseline": self.stage_baseline,
            "train": self.stage_train,
            "export": self.stage_export,
            "evaluate": self.stage_evaluate,
            "report": self.stage_report,
        }
        for i, name in enumerate(STAGES):
            st = stages.get(name)
            tag = f"{name} {i + 1}/{len(STAGES)}"
            if st is not None and st.get("status") == "done":
                self.log(tag, f"done earlier ({_fmt_s(st.get('seconds'))}): skipped")
                result.skipped.append(name)
                session["skipped"].append(name)
            else:
                resuming = st is not None and st.get("status") == "running"
                for later in STAGES[i + 1 :]:  # nothing after a stage that (re)runs can stand
                    if later in stages:
                        self._clean(later)
                        stages.pop(later)
                if not resuming:
                    self._clean(name)
                st = stages[name] = {
                    "status": "running",
                    "key": _plain(self.stage_key(name)),
                    "seconds": float((st or {}).get("seconds", 0.0)) if resuming else 0.0,
                    "sessions": int((st or {}).get("sessions", 0)) + 1 if resuming else 1,
                    "started_utc": (st or {}).get("started_utc", _now()) if resuming else _now(),
                }
                self._save_state()
                self.log(tag, f"{'resuming' if resuming else 'starting'}: {STAGE_HELP[name]}")
                t = time.perf_counter()
                try:
                    out = funcs[name](StageContext(name, resuming))
                except BaseException:
                    st["seconds"] = round(st["seconds"] + time.perf_counter() - t, 2)
                    st["interrupted_utc"] = _now()
                    self._save_state()
                    raise
                st.update(
                    status="done",
                    seconds=round(st["seconds"] + time.perf_counter() - t, 2),
                    finished_utc=_now(),
                    result=_plain(out),
                )
                self._save_state()
                self.log(tag, f"done in {_fmt_s(time.perf_counter() - t)} (stage total {_fmt_s(st['seconds'])})")
                result.ran.append(name)
                session["ran"].append(name)
                self._save_state()
            if c.stop_after == name:
                self.log(tag, "stopping here (--stop-after); rerun without it to go on")
                break
        return result

    # ------------------------------------------------------------------ 1. meshes
    def stage_meshes(self, ctx: StageContext) -> dict:
        c = self.cfg
        files = find_mesh_files(c.meshes_dir)
        dest = self.out / "meshes"
        dest.mkdir(parents=True, exist_ok=True)
        rows: list[dict[str, Any]] = []
        errors: list[dict[str, str]] = []
        stems = [p.stem for p in files]
        for k, path in enumerate(files):
            rel = _rel(path, c.meshes_dir)
            obj_id = FIRST_NEW_ID + len(rows)  # contiguous ids over the usable meshes
            t = time.perf_counter()
            try:
                loaded = read_mesh(path, c.unit)  # type: ignore[arg-type]
                mesh, norm = normalize_mesh(loaded.mesh, c.unit)
            except (MeshLoadError, MeshSizeError) as e:
                reason = e.reason if isinstance(e, MeshLoadError) else str(e)
                errors.append({"file": rel, "error": reason})
                self.log(ctx.name, f"[{k + 1}/{len(files)}] {rel}: ERROR {reason}")
                continue
            except ImportError as e:
                errors.append({"file": rel, "error": str(e)})
                self.log(ctx.name, f"[{k + 1}/{len(files)}] {rel}: ERROR {e}")
                continue
            textured = loaded.texture is not None and mesh.uv is not None and len(mesh.uv) == len(mesh.vertices)
            name = path.stem if stems.count(path.stem) == 1 else rel.rsplit(".", 1)[0].replace("/", "_")
            tex_name = None
            if textured:
                from PIL import Image

                assert loaded.texture is not None
                tex_name = f"obj_{obj_id:06d}.png"
                Image.fromarray(loaded.texture).save(dest / tex_name)
            write_ply(
                dest / f"obj_{obj_id:06d}.ply",
                mesh.vertices * MM_PER_M,
                mesh.faces,
                colors=mesh.colors,
                uv=mesh.uv if textured else None,
                texture_file=tex_name,
                float_type="double",  # the normalised mesh exactly (the dense models are float, as BOP's)
            )
            rows.append(
                {
                    "obj_id": obj_id,
                    "name": name,
                    "file": rel,
                    "format": loaded.format,
                    "vertices": int(len(mesh.vertices)),
                    "faces": int(len(mesh.faces)),
                    "size_mm": [round(float(x) * MM_PER_M, 3) for x in norm.size_m],
                    "diagonal_mm": round(norm.diagonal_m * MM_PER_M, 3),
                    "color_source": loaded.color_source,
                    "textured": bool(textured),
                    "offset_mm": [round(float(x), 4) for x in norm.offset_mm],
                    "welded": int(loaded.n_welded + norm.n_welded),
                    "warnings": list(loaded.warnings),
                }
            )
            self.log(
                ctx.name,
                f"[{k + 1}/{len(files)}] {rel}: obj {obj_id}, {len(mesh.vertices):,} vertices, "
                f"{' x '.join(f'{x * MM_PER_M:.1f}' for x in norm.size_m)} mm ({time.perf_counter() - t:.1f} s)",
            )
        table = [
            (
                r["obj_id"],
                r["name"],
                r["file"],
                f"{r['vertices']:,}",
                f"{r['faces']:,}",
                " x ".join(f"{x:.1f}" for x in r["size_mm"]),
                r["color_source"],
                _vec(r["offset_mm"]),
                "; ".join(r["warnings"]) or "",
            )
            for r in rows
        ]
        header = ("obj", "name", "file", "vertices", "faces", "size (mm)", "colours", "centring offset (mm)", "notes")
        if table:
            self.say(_table(header, table, "llllrrlll"))
        if errors:
            self.say(_table(("file", "error"), [(e["file"], e["error"]) for e in errors], "ll"))
        atomic_write_text(dest / "summary.json", _json({"unit": c.unit, "objects": rows, "errors": errors}))
        if errors and not (c.skip_broken and rows):
            what = "no mesh is usable" if not rows else "pass --skip-broken to go on without them"
            raise PipelineError(
                f"{len(errors)} of {len(files)} mesh files cannot be used ({what}):\n"
                + "\n".join(f"  {e['file']}: {e['error']}" for e in errors)
            )
        return {"objects": len(rows), "errors": errors, "obj_ids": [r["obj_id"] for r in rows]}

    # ------------------------------------------------------------------ 2. symmetries
    def _normalised_mesh(self, obj_id: int) -> tuple[Mesh, np.ndarray | None]:
        mesh = load_model(self.out / "meshes", obj_id)  # metres
        texture = None
        if mesh.texture_file is not None and mesh.uv is not None:
            from PIL import Image

            with Image.open(mesh.texture_file) as img:
                texture = np.asarray(img.convert("RGB"), np.uint8)
        return mesh, texture

    def stage_symmetries(self, ctx: StageContext) -> dict:
        from dclpose.core.mesh import estimate_mesh_diameter_m
        from dclpose.objects.symmetry_detect import detect_symmetries

        c = self.cfg
        objects = self.new_objects
        sym_file = Path(c.meshes_dir) / "symmetries.json"
        declared = parse_symmetries_json(sym_file, objects) if sym_file.is_file() else {}
        chosen: dict[str, dict] = {}
        report: dict[str, Any] = {}
        lines = []
        for k, o in enumerate(objects):
            obj_id = int(o["obj_id"])
            mesh, _ = self._normalised_mesh(obj_id)
            t = time.perf_counter()
            entry = declared.get(obj_id)
            if entry is not None:
                diameter = estimate_mesh_diameter_m(mesh.vertices, 5.0).diameter_m
                err = check_declared(mesh, entry, diameter, c.seed) if entry else 0.0
                source = "declared"
                info: dict[str, Any] = {"source": source, **entry, "check_p95_rel_error": round(err, 5)}
                note = f"check: moved samples within {100 * err:.1f} % of the diameter (p95)"
                if err > 2 * c.sym_max_error:
                    note += (
                        " -- LARGE: is it in the right frame? (symmetries.json is in the mesh file's frame "
                        'unless "frame": "centred")'
                    )
            else:
                prop = detect_symmetries(mesh, c.sym_max_error, seed=c.seed)
                entry = prop.models_info_entry()
                source = "proposed"
                info = {"source": source, **prop.to_json()}
                accepted = [x for x in prop.candidates if x.accepted]
                if accepted:
                    note = "measured: " + ", ".join(
                        f"{x.angle_deg:.0f} deg" if x.angle_deg is not None else "continuous" for x in accepted
                    )
                    note += f" within {100 * max(x.max_rel_error for x in accepted):.1f} % of the diameter"
                else:
                    misses = [x for x in prop.candidates if not x.accepted]
                    note = ""
                    if misses:
                        m = misses[0]
                        turn = "every turn" if m.angle_deg is None else f"{m.angle_deg:.0f} deg"
                        more = "" if m.complete else "at least "
                        note = (
                            f"nearest miss: {turn} about {_vec(m.axis, 2)} moves the surface by {more}"
                            f"{100 * m.max_rel_error:.1f} % of the diameter (bound {100 * c.sym_max_error:g} %)"
                        )
                if prop.notes:
                    note += " (" + "; ".join(prop.notes) + ")"
            report[o["file"]] = info
            chosen[o["file"]] = {"frame": "centred", "source": source, "name": o["name"], **entry}
            desc = describe_symmetries(entry)
            lines.append((obj_id, o["name"], source, desc, note))
            self.log(
                ctx.name,
                f"[{k + 1}/{len(objects)}] obj {obj_id} {o['name']}: {source}: {desc} "
                f"({time.perf_counter() - t:.1f} s)",
            )
        atomic_write_text(self.out / "symmetries.json", _json(chosen))
        atomic_write_text(self.out / "symmetries_report.json", _json(report))
        self.say(_table(("obj", "name", "source", "symmetries (centred frame, mm)", "notes"), lines, "lllll"))
        self.say(
            "Please check these symmetries: a wrong one costs accuracy (ADD-S instead of ADD, or a pose the\n"
            f"network cannot learn). To change them, write {sym_file} (format: docs/OWN_OBJECTS.md;\n"
            f"{self.out / 'symmetries.json'} holds the ones above in that format) and rerun with\n"
            "--from-stage symmetries."
        )
        return {
            str(o["obj_id"]): {"source": chosen[o["file"]]["source"], "symmetries": line[3]}
            for o, line in zip(objects, lines)
        }

    # ------------------------------------------------------------------ 3. dataset
    def stage_dataset(self, ctx: StageContext) -> dict:
        from dclpose.core.mesh import estimate_mesh_diameter_m
        from dclpose.synth.objects import DEMO_OBJECTS, MODEL_MAX_EDGE_M, write_demo_models

        c = self.cfg
        demo = tuple(o for o in DEMO_OBJECTS if o.obj_id in c.demo_objects)
        t = time.perf_counter()
        write_demo_models(self.data, demo)
        names = ", ".join(o.name for o in demo)
        self.log(ctx.name, f"{len(demo)} demo objects ({names}) written ({time.perf_counter() - t:.1f} s)")
        infos = read_models_info(self.data / "models" / "models_info.json")
        chosen = json.loads((self.out / "symmetries.json").read_text())
        objects = self.new_objects
        facts = {}
        for k, o in enumerate(objects):
            t = time.perf_counter()
            obj_id = int(o["obj_id"])
            mesh, texture = self._normalised_mesh(obj_id)
            fact = write_new_model(self.data, obj_id, mesh, texture, MODEL_MAX_EDGE_M)
            v = np.asarray(mesh.vertices, np.float64)
            lo, hi = v.min(0), v.max(0)
            diameter = estimate_mesh_diameter_m(v, 10.0)
            disc, cont = _symmetry_transforms_m(chosen[o["file"]])
            infos[obj_id] = ModelInfo(
                obj_id=obj_id,
                diameter_m=diameter.diameter_m,
                min_m=lo,
                size_m=hi - lo,
                symmetries_discrete=disc,
                symmetries_continuous=cont,
            )
            facts[str(obj_id)] = {**fact, "diameter_mm": round(diameter.diameter_m * MM_PER_M, 3)}
            self.log(
                ctx.name,
                f"[{k + 1}/{len(objects)}] obj {obj_id} {o['name']}: model {fact['dense_vertices']:,} vertices "
                f"(edges <= {MODEL_MAX_EDGE_M * MM_PER_M:g} mm), diameter {diameter.diameter_m * MM_PER_M:.1f} mm; "
                f"pybullet mesh with {fact['sim']} ({time.perf_counter() - t:.1f} s)",
            )
        write_models_info(self.data / "models" / "models_info.json", infos)  # last: the dataset's commit point
        return {"demo_objects": [o.obj_id for o in demo], "new_objects": facts}

    # ------------------------------------------------------------------ 4. render
    def stage_render(self, ctx: StageContext) -> dict:
        from tqdm import tqdm

        from dclpose.synth.cli import _write_camera_json, camera_stats, mask_noise_stats

        c = self.cfg
        new_ids = [int(o["obj_id"]) for o in self.new_objects]
        demo_ids = sorted(c.demo_objects)
        jobs, per_split = [], {}
        for split, n_scenes, frames, scfg in split_plan(c):
            seed = c.seed * 1000 + 100 + _SPLIT_SEEDS[split]
            (self.data / split).mkdir(parents=True, exist_ok=True)
            comp = {s: scene_objects(seed, split, s, new_ids, demo_ids, c) for s in range(n_scenes)}
            settings = {
                "split": split,
                "seed": seed,
                "n_scenes": n_scenes,
                "first_scene": 0,
                "obj_ids": sorted(set(new_ids) | set(demo_ids)),
                "scene_objects": {str(k): v for k, v in comp.items()},
                "generator": "dclpose.objects.pipeline (mixed scenes: new objects + demo objects)",
                "config": asdict(scfg),
            }
            atomic_write_text(self.data / split / "generation.json", json.dumps(settings, indent=2, default=str))
            if scfg.camera_variety is None:
                _write_camera_json(self.data, scfg)
            todo = [s for s in range(n_scenes) if not (self.data / split / f"{s:06d}" / "scene_gt_info.json").exists()]
            per_split[split] = {
                "scenes": n_scenes,
                "frames_per_scene": frames,
                "skipped": n_scenes - len(todo),
                "todo": len(todo),
                "done": 0,
                "t0": None,
                "cfg": scfg,
            }
            jobs += [(split, s, seed, scfg, comp[s]) for s in todo]
        total = sum(j[3].frames_per_scene for j in jobs)
        for split, p in per_split.items():
            if p["skipped"]:
                self.log(ctx.name, f"{split}: {p['skipped']} of {p['scenes']} scenes rendered earlier, kept")
        workers = min(c.render_workers, max(1, len(jobs)))
        self.log(ctx.name, f"rendering {len(jobs)} scenes, {total} frames, {workers} process(es)")
        t0 = time.perf_counter()
        bar = tqdm(total=total, unit="frame", desc="render", disable=not c.progress)
        ids = sorted(set(new_ids) | set(demo_ids))

        def finished(split: str, n: int) -> None:
            bar.update(n)
            p = per_split[split]
            p["done"] += 1
            if p["done"] == p["todo"]:
                self.log(
                    ctx.name,
                    f"{split}: {p['todo']} scenes x {p['frames_per_scene']} frames rendered "
                    f"({time.perf_counter() - t0:.0f} s since the render started)",
                )

        if jobs and workers == 1:
            _init_render_worker(str(self.data), ids)
            for job in jobs:
                finished(*_render_job(job))
        elif jobs:
            ctx_mp = mp.get_context("spawn")  # pybullet clients must not be forked mid-use
            with ctx_mp.Pool(workers, initializer=_init_render_worker, initargs=(str(self.data), ids)) as pool:
                for split, n in pool.imap_unordered(_render_job, jobs):
                    finished(split, n)
        bar.close()
        out: dict[str, Any] = {}
        for split, p in per_split.items():
            dirs = [self.data / split / f"{s:06d}" for s in range(p["scenes"])]
            stats: dict[str, Any] = {}
            if p["cfg"].mask_noise is not None:
                stats["mask_noise"] = mask_noise_stats(dirs)
            if p["cfg"].camera_variety is not None:
                stats["cameras"] = camera_stats(dirs)
            if stats:
                gen = json.loads((self.data / split / "generation.json").read_text())
                gen["stats"] = stats
                atomic_write_text(self.data / split / "generation.json", json.dumps(gen, indent=2, default=str))
            frames = p["scenes"] * p["frames_per_scene"]
            out[split] = {"scenes": p["scenes"], "frames": frames, "rendered_now": p["todo"]}
        return {"splits": out, "frames_rendered": total, "render_s": round(time.perf_counter() - t0, 1)}

    # ------------------------------------------------------------------ evaluation (baseline and evaluate)
    def _test_splits(self) -> list[str]:
        return [s for s in TEST_SPLITS if (self.data / s).is_dir()]

    def _export(self, ckpt: Path, dest: Path, name: str) -> dict:
        import logging

        import torch

        from dclpose.export.pipeline import export_artifacts

        logging.getLogger("dclpose.export").setLevel(logging.INFO)  # its steps, as `dclpose export` logs them
        torch.set_num_threads(self.cfg.cpu_threads)
        t = time.perf_counter()
        manifest = export_artifacts(
            ckpt,
            self.data / "models",
            dest,
            name=name,
            threads=self.cfg.cpu_threads,
            parity_batches=self.cfg.parity_batches,
            overwrite=True,
        )
        return {
            "model_version": manifest.model_version,
            "objects": sorted(int(i) for i in manifest.objects),
            "seconds": round(time.perf_counter() - t, 1),
        }

    def _evaluate_all(
        self, ctx: StageContext, artifacts: Path, dest: Path, unseen: frozenset[int] = frozenset()
    ) -> dict:
        """Evaluates every test split; ``unseen``: objects the network was not trained on (searched as
        the service searches an onboarded object)."""
        out = {}
        splits = self._test_splits()
        for k, split in enumerate(splits):
            t = time.perf_counter()
            summary = evaluate_split(
                self.data,
                split,
                artifacts,
                dest / split,
                self.cfg.icp,
                self.cfg.cpu_threads,
                self.cfg.hypotheses,
                unseen,
            )
            n = summary.get("n_targets", 0)
            mean = (summary.get("mean") or {}).get("add_s_lt_0_1d")
            res = "no targets" if not n else f"{n} targets, ADD(-S) < 0.1 d {mean:.1f} % (mean over objects)"
            self.log(ctx.name, f"[{k + 1}/{len(splits)}] {split}: {res} ({time.perf_counter() - t:.1f} s)")
            out[split] = {"n_targets": n, "add_s_01d_mean": mean}
        return out

    # ------------------------------------------------------------------ 5. baseline
    def stage_baseline(self, ctx: StageContext) -> dict:
        info = self.init_info()
        if info is None:
            self.log(ctx.name, "no --init: nothing to compare against (the report has no 'before' column)")
            return {"skipped": "no --init"}
        art = self.out / "artifacts_init"
        if (art / "manifest.json").is_file():  # written last by the (atomic) export
            self.log(ctx.name, f"{art} exported earlier: kept")
            exp = {"kept": True}
        else:
            self.log(ctx.name, f"exporting {info['path']} with every object's features -> {art}")
            exp = self._export(Path(info["path"]), art, f"{self.cfg.preset}-onboarded")
        unseen = frozenset(int(o["obj_id"]) for o in self.new_objects)  # onboarded only: never trained on
        return {"export": exp, "splits": self._evaluate_all(ctx, art, self.out / "eval" / "before", unseen)}

    # ------------------------------------------------------------------ 6. train
    def train_argv(self) -> list[str]:
        """The ``dclpose train`` command line of the fine-tune (without --resume)."""
        from dclpose.model.checkpoint import load_checkpoint
        from dclpose.model.train import build_config

        c = self.cfg
        splits = [s for s in TRAIN_SPLITS if (self.data / s).is_dir()]
        argv = ["--data", str(self.data), "--out", str(self.out / "train"), "--train-split", ",".join(splits)]
        argv += ["--val-split", "val" if (self.data / "val").is_dir() else ""]
        preset = "demo" if c.preset == "demo" else "tiny"
        info = self.init_info()
        if info is not None:
            ckpt = load_checkpoint(info["path"])
            preset = (ckpt.get("train") or {}).get("preset") or preset
            base = build_config(preset, {}).to_dict()
            trained = ckpt["config"].get("refine_iters", base["refine_iters"])
            self.check_refine_iters(trained)
            k = self.train_refine_iters(trained)
            model = {**ckpt["config"], **({} if k is None else {"refine_iters": k})}
            sets = [f"{k}={json.dumps(v)}" for k, v in model.items() if base.get(k) != v]
            argv += ["--init", info["path"]]
            if sets:
                argv += ["--set", *sets]
        elif c.refine_iters is not None:  # from scratch: any number, 0 builds no refiner
            argv += ["--set", f"refine_iters={c.refine_iters}"]
        argv += ["--preset", preset]
        argv += ["--batch-size", str(c.batch_size), "--lr", str(c.lr), "--warmup-steps", str(c.warmup_steps)]
        argv += ["--max-steps", str(c.steps), "--val-every", str(c.val_every), "--val-samples", str(c.val_samples)]
        argv += ["--augment", "realistic", "--val-masks", "segmenter", "--seed", str(c.seed)]
        argv += ["--freeze", c.train_freeze] if c.train_freeze != "none" else []
        return argv + (["--bf16"] if c.train_bf16 else [])

    def init_refine_iters(self) -> int | None:
        """The refinement iterations the init was trained with (None: no init)."""
        info = self.init_info()
        if info is None:
            return None
        if self._init_refine_iters is None:
            from dclpose.model.checkpoint import load_checkpoint
            from dclpose.model.config import DCLConfig

            cfg = load_checkpoint(info["path"])["config"]
            self._init_refine_iters = int(cfg.get("refine_iters", DCLConfig.refine_iters))
        return self._init_refine_iters

    def train_refine_iters(self, trained: int | None = None) -> int | None:
        """The fine-tuned model's refinement iterations: as set, else FINETUNE_DEFAULTS's with an init
        (at most the init's ``trained``, read from it when None); None: the network's own (from scratch,
        or an init without a refiner)."""
        c = self.cfg
        if c.refine_iters is not None or self.init_info() is None:
            return c.refine_iters
        n = self.init_refine_iters() if trained is None else trained
        return min(int(FINETUNE_DEFAULTS["refine_iters"]), n or 0) or None

    def check_refine_iters(self, trained: int | None = None) -> None:
        """Refuses a --refine-iters the init cannot give: 1 up to its trained number (``trained``; read
        from the init checkpoint when None). From scratch any number goes."""
        k, info = self.cfg.refine_iters, self.init_info()
        if k is None or info is None:
            return
        trained = self.init_refine_iters() if trained is None else trained
        if not 1 <= k <= (trained or 0):
            raise PipelineError(
                f"--refine-iters {k}: 1 up to the {trained} refinement iterations of --init (its refiner's weights)"
            )

    def stage_train(self, ctx: StageContext) -> dict:
        from dclpose.model.checkpoint import load_checkpoint
        from dclpose.model.train import main as train_main

        c = self.cfg
        run = self.out / "train"
        session = ["--threads", str(c.cpu_threads), "--log-every", str(max(1, min(20, c.steps // 10)))]
        session += [] if c.progress else ["--no-progress"]
        last = run / "last.pt"
        minutes = c.max_minutes
        if last.is_file():
            sched = load_checkpoint(last)["schedule"]
            if minutes is not None:
                minutes = minutes - float(sched.get("elapsed_s", 0.0)) / 60.0
            self.log(ctx.name, f"resuming {last} at step {sched.get('step')} of {c.steps}")
            argv = ["--out", str(run), "--resume", *session]
        else:
            argv = [*self.train_argv(), *session]
        if minutes is not None and minutes <= 0:
            self.log(ctx.name, f"the --max-minutes {c.max_minutes:g} budget is spent: training stops here")
        else:
            if minutes is not None:
                argv += ["--max-minutes", f"{minutes:.3f}"]
            self.log(ctx.name, "dclpose train " + " ".join(argv))
            train_main(argv)
        ckpt = load_checkpoint(last)
        sched = ckpt["schedule"]
        return {
            "steps": sched.get("step"),
            "steps_scheduled": c.steps,
            "samples": sched.get("samples"),
            "train_s": round(float(sched.get("elapsed_s", 0.0)), 1),
            "best_val_add_01d": sched.get("best"),
            "freeze": c.train_freeze,
            "refine_iters": ckpt["config"].get("refine_iters"),
            "command": "dclpose train " + " ".join(self.train_argv()),
        }

    # ------------------------------------------------------------------ 7. export
    def stage_export(self, ctx: StageContext) -> dict:
        from dclpose.model.release import release

        run = self.out / "train"
        ckpt = run / "best.pt" if self.cfg.use == "best" and (run / "best.pt").is_file() else run / "last.pt"
        self.log(ctx.name, f"exporting {ckpt} -> {self.out / 'artifacts'}")
        exp = self._export(ckpt, self.out / "artifacts", f"{self.cfg.preset}-objects")
        path = release(ckpt, self.out / "checkpoint", command=f"dclpose objects train ({self.out})")
        self.log(ctx.name, f"fp16 release {path} (usable as --init for the next objects)")
        return {"checkpoint": str(ckpt), "release": str(path), **exp}

    # ------------------------------------------------------------------ 8. evaluate
    def stage_evaluate(self, ctx: StageContext) -> dict:
        return {"splits": self._evaluate_all(ctx, self.out / "artifacts", self.out / "eval" / "after")}

    # ------------------------------------------------------------------ 9. report
    def stage_report(self, ctx: StageContext) -> dict:
        report = build_report(self)
        atomic_write_text(self.out / "report.json", _json(report))
        atomic_write_text(self.out / "report.md", report_markdown(report))
        self.log(ctx.name, f"wrote {self.out / 'report.md'} and report.json")
        self.say(_headline(report))
        return {"report": str(self.out / "report.md")}


def evaluate_split(
    data: Path,
    split: str,
    artifacts: Path,
    out: Path,
    icp: bool,
    threads: int,
    hypotheses: str = "auto",
    unseen: frozenset[int] = frozenset(),
) -> dict:
    """metrics.json of the artefacts on one split (kept if there already: an interrupted stage resumes)."""
    if (out / "metrics.json").is_file():
        return json.loads((out / "metrics.json").read_text())
    from dclpose.model.crops import load_or_build_crops
    from dclpose.model.evaluate import evaluate_checkpoint, write_outputs

    if not load_or_build_crops(data, split, min_visib_fract=0.1, progress=False):
        summary: dict[str, Any] = {"split": split, "n_targets": 0, "per_object": [], "mean": {}}
        out.mkdir(parents=True, exist_ok=True)  # a file of its own: written atomically
        atomic_write_text(out / "metrics.json", _json(summary))
        return summary
    summary, records, preds = evaluate_checkpoint(
        None,
        data,
        split,
        artifacts=artifacts,
        threads=threads,
        icp=icp,
        min_visib_fract=0.1,
        hypotheses=hypotheses,
        unseen_objects=unseen,
    )
    partial = out.with_name(f".{out.name}.partial")  # renamed into place whole: a split is done or absent
    shutil.rmtree(partial, ignore_errors=True)
    write_outputs(partial, summary, records, preds)
    shutil.rmtree(out, ignore_errors=True)
    partial.rename(out)
    return json.loads((out / "metrics.json").read_text())


# ============================================================================ report
def _per_object(summary: dict) -> dict[int, dict]:
    """{obj_id: {"n", "served", "network"}} of one metrics.json (served = network + ICP with --icp)."""
    out: dict[int, dict] = {}
    net = {int(r["obj_id"]): r for r in (summary.get("network_only") or {}).get("per_object", [])}
    for r in summary.get("per_object", []):
        i = int(r["obj_id"])
        out[i] = {
            "n": int(r["n"]),
            "served": float(r["add_s_lt_0_1d"]),
            "network": float(net[i]["add_s_lt_0_1d"]) if i in net else float(r["add_s_lt_0_1d"]),
            "re_median_deg": r.get("re_median_deg"),
            "te_mean_mm": r.get("te_mean_mm"),
        }
    return out


def build_report(p: Pipeline) -> dict:
    """The report's numbers (report.json): objects, per split and object before / after, stage times."""
    from dclpose.synth.objects import DEMO_OBJECTS

    infos = json.loads((p.data / "models" / "models_info.json").read_text())
    new = {int(o["obj_id"]): o for o in p.new_objects}
    names = {o.obj_id: o.name for o in DEMO_OBJECTS}
    objects = {}
    for k, e in infos.items():
        i = int(k)
        sym = bool(e.get("symmetries_discrete") or e.get("symmetries_continuous"))
        objects[i] = {
            "name": new[i]["name"] if i in new else names.get(i, str(i)),
            "kind": "new" if i in new else "demo",
            "diameter_mm": e["diameter"],
            "metric": "ADD-S" if sym else "ADD",
            "symmetries": describe_symmetries(e),
        }
        if i in new:
            objects[i].update(
                file=new[i]["file"],
                vertices=new[i]["vertices"],
                size_mm=new[i]["size_mm"],
                color_source=new[i]["color_source"],
                offset_mm=new[i]["offset_mm"],
            )
    splits: dict[str, dict] = {}
    for split in TEST_SPLITS:
        row: dict[str, Any] = {}
        for when in ("before", "after"):
            path = p.out / "eval" / when / split / "metrics.json"
            if path.is_file():
                row[when] = {str(i): v for i, v in _per_object(json.loads(path.read_text())).items()}
        if row:
            splits[split] = row
    means: dict[str, dict] = {}
    for split, row in splits.items():
        means[split] = {}
        for when, per in row.items():
            for kind in ("new", "demo"):
                for stage in ("served", "network"):
                    vals = [v[stage] for i, v in per.items() if objects.get(int(i), {}).get("kind") == kind]
                    means[split].setdefault(when, {})[f"{kind}_{stage}"] = float(np.mean(vals)) if vals else None
    stages = p.state.get("stages", {})
    times = {
        s: {"seconds": stages[s].get("seconds"), "sessions": stages[s].get("sessions")} for s in STAGES if s in stages
    }
    train = (stages.get("train") or {}).get("result") or {}
    return {
        "meshes_dir": str(p.cfg.meshes_dir),
        "out": str(p.out),
        "preset": p.cfg.preset,
        "init": None if p.init_info() is None else p.init_info(),
        "icp": p.cfg.icp,
        "hypotheses": p.cfg.hypotheses if p.cfg.icp else "off",
        "objects": {str(i): v for i, v in sorted(objects.items())},
        "splits": splits,
        "means": means,
        "train": train,
        "export": (stages.get("export") or {}).get("result"),
        "baseline_export": ((stages.get("baseline") or {}).get("result") or {}).get("export"),
        "stages": times,
        "total_s": round(sum(float(t["seconds"] or 0.0) for t in times.values()), 1),
        "created_utc": _now(),
    }


def _cell(per: dict, i: str, key: str) -> str:
    v = per.get(i)
    return "-" if v is None else f"{v[key]:.1f}"


def report_markdown(r: dict) -> str:
    """report.md from build_report's dict."""
    objects = r["objects"]
    lines = [
        f"# Own objects: {r['meshes_dir']}",
        "",
        f"Run folder `{r['out']}` (preset `{r['preset']}`); init weights: "
        + (f"`{r['init']['path']}`" if r["init"] else "none (trained from scratch)")
        + ". Serve the result: `dclpose serve --model-dir "
        + f"{Path(r['out']) / 'artifacts'}`.",
        "",
        "## Objects",
        "",
    ]
    rows = []
    for i, o in objects.items():
        size = " x ".join(f"{x:.1f}" for x in o["size_mm"]) if "size_mm" in o else ""
        rows.append(
            (
                i,
                o["name"],
                o["kind"],
                o.get("file", ""),
                f"{o['diameter_mm']:.1f}",
                size,
                o.get("color_source", ""),
                _vec(o["offset_mm"]) if "offset_mm" in o else "",
                o["metric"],
                o["symmetries"],
            )
        )
    header = ("obj", "name", "kind", "file", "diameter (mm)", "size (mm)", "colours", "centring offset (mm)", "metric")
    lines += [_table((*header, "symmetries (mm)"), rows, "llllrrllll"), ""]
    searched = r["icp"] and r.get("hypotheses", "off") != "off"
    stage_label = (
        ("network + ICP + rotation search, as served" if searched else "network + ICP, as served")
        if r["icp"]
        else "network"
    )
    for key, title in (("served", stage_label), ("network", "the network alone (before ICP)")):
        if key == "network" and not r["icp"]:
            continue
        lines += [
            f"## ADD(-S) < 0.1 d (%), {title}: before -> after the fine-tune",
            "",
            "Before: the init weights with the objects onboarded only (their features, no training on them); "
            "after: the fine-tuned model. Targets per object in brackets (visib_fract >= 0.1, >= 100 px).",
            "",
        ]
        splits = list(r["splits"])
        head = ["obj", "name", "metric", *splits]
        body = []
        for i, o in objects.items():
            cells = []
            for s in splits:
                b, a = r["splits"][s].get("before", {}), r["splits"][s].get("after", {})
                n = (a.get(i) or b.get(i) or {}).get("n")
                cells.append(f"{_cell(b, i, key)} -> {_cell(a, i, key)}" + (f" ({n})" if n else ""))
            body.append((i, o["name"], o["metric"], *cells))
        for kind in ("new", "demo"):
            cells = []
            for s in splits:
                m = r["means"].get(s, {})
                b, a = (m.get("before") or {}).get(f"{kind}_{key}"), (m.get("after") or {}).get(f"{kind}_{key}")
                cells.append(f"{'-' if b is None else f'{b:.1f}'} -> {'-' if a is None else f'{a:.1f}'}")
            body.append((f"**mean, {kind} objects**", "", "", *cells))
        lines += [_table(head, body, "lll" + "r" * len(splits)), ""]
    t = r.get("train") or {}
    if t:
        lines += [
            "## Fine-tune",
            "",
            f"{t.get('steps')} of {t.get('steps_scheduled')} steps, {t.get('samples')} samples, "
            f"{_fmt_s(t.get('train_s'))} of training; best validation ADD(-S) < 0.1 d {t.get('best_val_add_01d')} % "
            f"(segmenter-like masks). Frozen (kept as the init has it): {t.get('freeze', 'none')}; refinement "
            f"iterations of the fine-tuned model: {t.get('refine_iters', '-')}. Command: `{t.get('command')}` "
            "(run folder `train/`: log.csv, curve.png).",
            "",
        ]
    lines += ["## Wall time per stage", ""]
    times: list[tuple[str, str, Any]] = [(s, _fmt_s(v["seconds"]), v["sessions"]) for s, v in r["stages"].items()]
    times.append(("**total**", _fmt_s(r["total_s"]), ""))
    lines += [_table(("stage", "wall time", "sessions"), times), ""]
    lines += [
        "## Caveats",
        "",
        "- 'Before' is what onboarding alone gives (`POST /v1/objects`, or an export with the objects' features): "
        "the network never saw these objects, so expect it far below the trained objects; only the fine-tune "
        "makes them trained objects.",
        "- The test splits are synthetic (rendered like the training data, other scenes) and small: with n "
        "targets an object's rate is known to about +-100/sqrt(n) points (10 at n = 100). Real images of the "
        "objects (lighting, sensor, segmenter) will score lower.",
        "- The demo objects' rows check the fine-tune did not make the model forget them (their scenes here "
        "include the new objects as clutter).",
        "",
    ]
    return "\n".join(lines)


def _headline(r: dict) -> str:
    lines = ["ADD(-S) < 0.1 d, mean over the new objects (before -> after):"]
    for s, m in r["means"].items():
        b, a = (m.get("before") or {}).get("new_served"), (m.get("after") or {}).get("new_served")
        lines.append(f"  {s:<11} {'-' if b is None else f'{b:5.1f}'} -> {'-' if a is None else f'{a:5.1f}'} %")
    return "\n".join(lines)


def run_pipeline(cfg: ObjectsConfig, argv: Sequence[str] | None = None) -> RunResult:
    """Runs (or resumes) the stages of ``cfg`` (the module doc); returns which ran and which were skipped."""
    return Pipeline(cfg, argv).run()
