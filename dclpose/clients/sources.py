"""What the batch client estimates: a plan of frames, each with its images, K and targets (object + mask).

Three inputs, each turned into a list of ``FrameJob`` keyed by (scene_id, im_id) — the key of
the BOP results CSV:

1. A BOP split with ground truth (``bop_plan``): one target per ``scene_gt.json`` instance that
   counts (``dclpose.core.bop.scene.TargetFilter``, by default visib_fract >= 0.1 and >= 100 visible
   pixels: the instances ``dclpose.clients.evaluate`` scores; the others are skipped and counted by
   reason in ``Plan.notes``), its mask ``mask_visib/{im_id:06d}_{gt_idx:06d}.png``; optionally
   restricted by ``test_targets_bop19.json`` (its images and objects).
2. A BOP split with masks from elsewhere, e.g. a segmenter (``mask_dir_plan``), in one of two
   namings under MASK_DIR:

   - ``bop``: ``<scene_id:06d>/mask_visib/<im_id:06d>_<gt_idx:06d>.png`` — the split's own
     naming; the object of mask k is the split's ``scene_gt.json`` entry k (a drop-in
     replacement of the ground-truth masks), the same instances as ``bop_plan``. A missing file
     skips that target (counted in ``Plan.notes``).
   - ``obj``: ``<scene_id:06d>/<im_id:06d>_<obj_id:06d>_<k:06d>.png`` (any number of digits) —
     one file per detected instance, the object id in the name; no ground truth needed (private
     test sets), so no visibility filter: every mask is a target. The images are those of the
     targets file, else of ``scene_camera.json``.

3. A plain folder of frames (``frames_plan``)::

       FOLDER/camera.json        {"K": [fx, 0, cx, 0, fy, cy, 0, 0, 1], "depth_scale_mm": 1.0}
                                 (BOP's camera.json keys fx, fy, cx, cy, depth_scale also work)
       FOLDER/cameras.json       optional: {"<stem>": {"K": ..., "depth_scale_mm": ...}} per frame
       FOLDER/rgb/<stem>.png     (or .jpg) 8-bit colour
       FOLDER/depth/<stem>.png   16-bit, millimetres = value x depth_scale_mm
                   <stem>.npy    or float32 metres (then depth_scale_mm is not used)
       FOLDER/masks/<stem>_<obj_id>_<k>.png   one per instance; non-zero = object

   scene_id is given (default 0); im_id is int(stem) when every stem is a number, else the
   frame's position in sorted stem order (so do not add frames to such a folder between a run
   and its resumption: the journal records each frame's stem and a rerun checks them).
"""

from __future__ import annotations

import json
import re
from collections import defaultdict
from collections.abc import Iterable
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from dclpose.core.bop.scene import BopSplit, GtPose, TargetFilter, read_test_targets

MASK_NAMINGS = ("auto", "bop", "obj")


def add_visibility_options(group, default_fract: float | None, default_px: int | None, fract_help: str, px_help: str):
    """Adds --min-visib-fract / --min-px-visib (the TargetFilter of the batch CLI and the evaluator)."""
    group.add_argument("--min-visib-fract", type=float, default=default_fract, help=fract_help)
    group.add_argument("--min-px-visib", type=int, default=default_px, help=px_help)


#: Plan.notes key of the ground-truth instances a BOP plan leaves out (reason -> count)
SKIPPED_NOTE = "targets skipped, not counted (clients.evaluate does not score them either)"
_OBJ_MASK = re.compile(r"^(?P<im>\d+)_(?P<obj>\d+)_(?P<k>\d+)\.png$")
_FRAME_MASK = re.compile(r"^(?P<stem>.+)_(?P<obj>\d+)_(?P<k>\d+)\.png$")
_RGB_EXTS = (".png", ".jpg", ".jpeg")


@dataclass(frozen=True, eq=False)
class JobTarget:
    """One object instance: its id, its mask file and (when known) its ground truth."""

    obj_id: int
    mask_path: Path
    gt_idx: int | None = None
    gt: GtPose | None = None
    visib_fract: float | None = None


@dataclass(frozen=True, eq=False)
class FrameJob:
    """One image to estimate. ``index`` is its position in the full plan (stable across reruns).
    ``depth_scale_mm`` None means the depth file is a float32 ``.npy`` in metres."""

    index: int
    scene_id: int
    im_id: int
    frame: str
    rgb_path: Path
    depth_path: Path
    K: np.ndarray
    depth_scale_mm: float | None
    targets: tuple[JobTarget, ...]
    gt_poses: tuple[GtPose, ...] = ()  # every ground-truth pose of the image (overlays)

    @property
    def key(self) -> tuple[int, int]:
        return self.scene_id, self.im_id


@dataclass
class Plan:
    jobs: list[FrameJob]
    source: str
    notes: dict = field(default_factory=dict)  # e.g. targets skipped for want of a mask
    has_gt: bool = False


def _numbered(jobs: list[FrameJob]) -> list[FrameJob]:
    seen = set()
    out = []
    for i, j in enumerate(sorted(jobs, key=lambda j: j.key)):
        if j.key in seen:
            raise ValueError(f"two frames share (scene_id, im_id) = {j.key}")
        seen.add(j.key)
        out.append(replace(j, index=i))
    return out


def _bop_job(scene, sid: int, im: int, targets: tuple[JobTarget, ...], gt_poses: tuple[GtPose, ...]) -> FrameJob:
    """The (unnumbered) job of image ``im`` of BOP scene ``sid``."""
    cam = scene.camera(im)
    rgb, depth = scene.rgb_path(im), scene.depth_path(im)
    return FrameJob(0, sid, im, f"{sid:06d}/{im:06d}", rgb, depth, cam.K, cam.depth_scale_mm, targets, gt_poses)


def bop_plan(
    root,
    split: str,
    targets_file=None,
    target_filter: TargetFilter = TargetFilter(),
    obj_ids: Iterable[int] | None = None,
    scene_ids: Iterable[int] | None = None,
) -> Plan:
    """Returns the frames of a BOP split with their ground-truth instances that count
    (``target_filter``; ``TargetFilter.everything()`` for all) and their mask_visib masks."""
    bop = BopSplit(root, split)
    per_image: dict[tuple[int, int], list] = defaultdict(list)
    counted, skipped = bop.counted_targets(
        target_filter, obj_ids=obj_ids, targets_file=targets_file, scene_ids=scene_ids
    )
    for t in counted:
        if t.gt_idx is None:
            raise ValueError(
                f"scene {t.scene_id} image {t.im_id} has no ground truth, so no masks: pass "
                f"--mask-dir with a segmenter's masks"
            )
        per_image[(t.scene_id, t.im_id)].append(t)
    jobs = []
    for (sid, im), targets in per_image.items():
        sc = bop.scene(sid)
        jts = tuple(
            JobTarget(
                t.obj_id,
                sc.mask_path(im, t.gt_idx, visib=True),
                t.gt_idx,
                t.pose,
                None if t.info is None else t.info.visib_fract,
            )
            for t in targets
        )
        jobs.append(_bop_job(sc, sid, im, jts, tuple(sc.gt(im))))
    return Plan(_numbered(jobs), f"bop:{Path(root) / split}", {SKIPPED_NOTE: dict(skipped)}, has_gt=True)


def _detect_naming(mask_dir: Path) -> str:
    for d in sorted(mask_dir.iterdir()) if mask_dir.is_dir() else ():
        if d.is_dir() and (d / "mask_visib").is_dir():
            return "bop"
    return "obj"


def mask_dir_plan(
    root,
    split: str,
    mask_dir,
    naming: str = "auto",
    targets_file=None,
    target_filter: TargetFilter | None = None,
    obj_ids: Iterable[int] | None = None,
    scene_ids: Iterable[int] | None = None,
) -> Plan:
    """Returns the frames of a BOP split with masks from mask_dir (see the module docstring).

    ``target_filter``: bop naming: which ground-truth instances count (None: the default
    ``TargetFilter()``); obj naming has no ground truth, so an active filter is an error.
    """
    mask_dir = Path(mask_dir)
    if not mask_dir.is_dir():
        raise FileNotFoundError(f"mask folder not found: {mask_dir}")
    if naming not in MASK_NAMINGS:
        raise ValueError(f"mask naming must be one of {MASK_NAMINGS}, got {naming!r}")
    naming = _detect_naming(mask_dir) if naming == "auto" else naming
    if naming == "bop":
        plan = bop_plan(root, split, targets_file, target_filter or TargetFilter(), obj_ids, scene_ids)
        jobs, missing = [], 0
        for j in plan.jobs:
            kept = []
            for t in j.targets:
                p = mask_dir / f"{j.scene_id:06d}" / "mask_visib" / f"{j.im_id:06d}_{t.gt_idx:06d}.png"
                if p.is_file():
                    kept.append(JobTarget(t.obj_id, p, t.gt_idx, t.gt, t.visib_fract))
                else:
                    missing += 1
            if kept:
                jobs.append(
                    FrameJob(
                        0,
                        j.scene_id,
                        j.im_id,
                        j.frame,
                        j.rgb_path,
                        j.depth_path,
                        j.K,
                        j.depth_scale_mm,
                        tuple(kept),
                        j.gt_poses,
                    )
                )
        return Plan(
            _numbered(jobs),
            f"bop:{Path(root) / split} masks:{mask_dir} (bop naming)",
            {**plan.notes, "targets_without_mask": missing},
            has_gt=True,
        )

    if target_filter is not None and target_filter.active:
        raise ValueError(
            "--min-visib-fract / --min-px-visib need ground-truth instances; masks named by object id have none"
        )
    bop = BopSplit(root, split)
    objs = None if obj_ids is None else {int(o) for o in obj_ids}
    scenes = None if scene_ids is None else {int(s) for s in scene_ids}
    wanted: dict[tuple[int, int], set[int]] | None = None
    if targets_file is not None:
        wanted = defaultdict(set)
        for tt in read_test_targets(targets_file):
            wanted[(tt.scene_id, tt.im_id)].add(tt.obj_id)
        images = sorted(wanted)
    else:
        images = [(sid, im) for sid in bop.scene_ids() for im in bop.scene(sid).im_ids()]
    masks: dict[tuple[int, int], list[tuple[int, int, Path]]] = defaultdict(list)
    for sid in sorted({s for s, _ in images}):
        d = mask_dir / f"{sid:06d}"
        for p in sorted(d.iterdir()) if d.is_dir() else ():
            m = _OBJ_MASK.match(p.name)
            if m:
                masks[(sid, int(m["im"]))].append((int(m["obj"]), int(m["k"]), p))
    jobs, outside = [], 0
    for sid, im in images:
        if scenes is not None and sid not in scenes:
            continue
        found = masks.get((sid, im), [])
        keep = [
            (o, k, p) for o, k, p in found if (objs is None or o in objs) and (wanted is None or o in wanted[(sid, im)])
        ]
        outside += len(found) - len(keep)
        if not keep:
            continue
        sc = bop.scene(sid)
        jts = tuple(JobTarget(o, p) for o, k, p in sorted(keep))
        jobs.append(_bop_job(sc, sid, im, jts, tuple(sc.gt(im)) if sc.has_gt else ()))
    has_gt = all(bop.scene(s).has_gt for s in {j.scene_id for j in jobs}) and bool(jobs)
    return Plan(
        _numbered(jobs),
        f"bop:{Path(root) / split} masks:{mask_dir} (obj naming)",
        {"masks_not_targeted": outside},
        has_gt=has_gt,
    )


def _camera(entry: dict, where: str) -> tuple[np.ndarray, float | None]:
    if "K" in entry:
        K = np.asarray(entry["K"], np.float64).reshape(-1)
    elif {"fx", "fy", "cx", "cy"} <= entry.keys():
        K = np.array([entry["fx"], 0, entry["cx"], 0, entry["fy"], entry["cy"], 0, 0, 1], np.float64)
    else:
        raise ValueError(f"{where}: give 'K' (9 numbers) or fx, fy, cx, cy")
    if K.size != 9:
        raise ValueError(f"{where}: K needs 9 numbers, got {K.size}")
    scale = entry.get("depth_scale_mm", entry.get("depth_scale"))
    return K.reshape(3, 3), None if scale is None else float(scale)


def frames_plan(folder, scene_id: int = 0) -> Plan:
    """Returns the frames of a plain folder (layout in the module docstring)."""
    folder = Path(folder)
    for sub in ("rgb", "depth", "masks"):
        if not (folder / sub).is_dir():
            raise FileNotFoundError(f"{folder / sub} not found (a frames folder has rgb/, depth/, masks/, camera.json)")
    default = None
    if (folder / "camera.json").is_file():
        default = _camera(json.loads((folder / "camera.json").read_text()), str(folder / "camera.json"))
    per_frame = json.loads((folder / "cameras.json").read_text()) if (folder / "cameras.json").is_file() else {}
    rgbs = {p.stem: p for p in sorted((folder / "rgb").iterdir()) if p.suffix.lower() in _RGB_EXTS}
    masks: dict[str, list[tuple[int, int, Path]]] = defaultdict(list)
    for p in sorted((folder / "masks").iterdir()):
        m = _FRAME_MASK.match(p.name)
        if m:
            masks[m["stem"]].append((int(m["obj"]), int(m["k"]), p))
    stems = sorted(rgbs)
    numeric = all(s.isdigit() for s in stems)
    jobs = []
    for i, stem in enumerate(stems):
        if not masks.get(stem):
            continue
        if stem in per_frame:
            K, scale = _camera(per_frame[stem], f"{folder / 'cameras.json'}[{stem!r}]")
        elif default is not None:
            K, scale = default
        else:
            raise FileNotFoundError(f"no camera for frame {stem!r}: write {folder / 'camera.json'}")
        npy, png = folder / "depth" / f"{stem}.npy", folder / "depth" / f"{stem}.png"
        if npy.is_file():
            depth, scale = npy, None
        elif png.is_file():
            depth = png
            if scale is None:
                raise ValueError(f"{png} is a 16-bit depth PNG: camera.json needs depth_scale_mm")
        else:
            raise FileNotFoundError(f"no depth for frame {stem!r}: {png} or {npy}")
        jts = tuple(JobTarget(o, p) for o, k, p in sorted(masks[stem]))
        jobs.append(FrameJob(0, int(scene_id), int(stem) if numeric else i, stem, rgbs[stem], depth, K, scale, jts))
    return Plan(_numbered(jobs), f"frames:{folder}")
