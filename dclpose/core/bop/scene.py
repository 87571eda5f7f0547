"""BOP scenes: ``scene_camera.json``, ``scene_gt.json``, ``scene_gt_info.json`` and the images.

Layout: ``<root>/<split>/<scene_id:06d>/{rgb|gray,depth,mask,mask_visib}/...``. Everything
returned is in metres (``t_m``, ``depth_m``); the writers produce BOP's millimetres.

A scene whose ``scene_gt_info.json`` lacks fields, or is missing, gets them from its masks, as
bop_toolkit's ``calc_gt_info`` computes them: ``mask_visib`` gives px_count_visib and bbox_visib,
``mask`` px_count_all and bbox_obj, ``mask`` and the depth image px_count_valid, and visib_fract
= px_count_visib / px_count_all (0 when px_count_all is 0). What cannot be derived raises a
one-line ``ValueError`` naming the file and the field.

Which instances count (are estimated by the batch client and scored by the evaluators) is one
definition, ``TargetFilter``: visib_fract >= 0.1 and >= 100 visible pixels by default, the
selection ``dclpose.model.crops.extract_crops`` trains and evaluates on.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numpy as np

from dclpose.core.bop._io import bop_json_text, load_json
from dclpose.core.fileio import atomic_write_text
from dclpose.core.imageio import read_depth, read_mask, read_rgb
from dclpose.core.units import MM_PER_M  # noqa: F401 (also re-exported here)

__all__ = [
    "CameraInfo",
    "GtPose",
    "GtInfo",
    "Target",
    "TestTarget",
    "BopScene",
    "BopSplit",
    "TargetFilter",
    "read_scene_camera",
    "read_scene_gt",
    "read_scene_gt_info",
    "read_test_targets",
    "write_scene_camera",
    "write_scene_gt",
    "write_scene_gt_info",
    "GT_INFO_FIELDS",
    "MIN_VISIB_FRACT",
    "MIN_PX_VISIB",
]

#: the fields of a scene_gt_info.json entry
GT_INFO_FIELDS = ("bbox_obj", "bbox_visib", "px_count_all", "px_count_valid", "px_count_visib", "visib_fract")
#: the instances that count by default: model.crops.extract_crops' selection (BOP also uses 0.1)
MIN_VISIB_FRACT = 0.1
MIN_PX_VISIB = 100
_RGB_DIRS = ("rgb", "gray")
_RGB_EXTS = (".png", ".jpg", ".jpeg", ".tif", ".tiff")
_DEPTH_EXTS = (".png", ".tif", ".tiff")


@dataclass(frozen=True, eq=False)
class CameraInfo:
    """Intrinsics K (3, 3); depth_png * depth_scale_mm = millimetres; optional world -> camera."""

    K: np.ndarray
    depth_scale_mm: float = 1.0
    R_w2c: np.ndarray | None = None
    t_w2c_m: np.ndarray | None = None


@dataclass(frozen=True, eq=False)
class GtPose:
    """X_cam = R @ X_obj + t_m."""

    obj_id: int
    R: np.ndarray
    t_m: np.ndarray


@dataclass(frozen=True)
class GtInfo:
    bbox_obj_xywh: tuple
    bbox_visib_xywh: tuple
    px_count_all: int
    px_count_valid: int
    px_count_visib: int
    visib_fract: float


@dataclass(frozen=True)
class TestTarget:
    """One entry of ``test_targets_bop19.json``."""

    scene_id: int
    im_id: int
    obj_id: int
    inst_count: int


@dataclass(frozen=True, eq=False)
class Target:
    """One object instance to estimate. ``gt_idx``/``pose``/``info`` are None when the image has
    no ground truth (private test sets read through a targets file)."""

    scene_id: int
    im_id: int
    gt_idx: int | None
    obj_id: int
    pose: GtPose | None
    info: GtInfo | None
    inst_count: int | None = None


@dataclass(frozen=True)
class TargetFilter:
    """Which ground-truth instances count: the one definition the batch client (what it sends),
    ``dclpose.clients.evaluate`` and ``dclpose.model.crops`` (what they score) share.

    An instance counts if its visib_fract >= ``min_visib_fract`` and its px_count_visib >=
    ``min_px_visib`` (``scene_gt_info.json``, or derived from the masks); None switches a test
    off. Instances without ground truth (a private test set) are not filtered.
    """

    min_visib_fract: float | None = MIN_VISIB_FRACT
    min_px_visib: int | None = MIN_PX_VISIB

    @classmethod
    def everything(cls) -> TargetFilter:
        """The filter that keeps every instance."""
        return cls(None, None)

    @property
    def active(self) -> bool:
        return self.min_visib_fract is not None or self.min_px_visib is not None

    def reasons(self) -> list[str]:
        """The skip reasons this filter can give, in the order they are tested."""
        out = []
        if self.min_visib_fract is not None:
            out.append(f"visib_fract < {self.min_visib_fract:g}")
        if self.min_px_visib is not None:
            out.append(f"px_count_visib < {self.min_px_visib}")
        return out

    def skip_reason(self, target: Target) -> str | None:
        """Returns why ``target`` does not count (e.g. "visib_fract < 0.1"), or None if it counts."""
        if not self.active or target.pose is None:
            return None
        info = target.info
        if info is None:
            raise ValueError(
                f"scene {target.scene_id} image {target.im_id} gt {target.gt_idx}: "
                f"no scene_gt_info.json entry and no masks to derive it from"
            )
        if self.min_visib_fract is not None and info.visib_fract < self.min_visib_fract:
            return f"visib_fract < {self.min_visib_fract:g}"
        if self.min_px_visib is not None and info.px_count_visib < self.min_px_visib:
            return f"px_count_visib < {self.min_px_visib}"
        return None

    def split(self, targets) -> tuple[list[Target], Counter]:
        """Returns (the targets that count, Counter of skip reason -> instances skipped)."""
        kept: list[Target] = []
        skipped: Counter[str] = Counter()
        for t in targets:
            why = self.skip_reason(t)
            if why is None:
                kept.append(t)
            else:
                skipped[why] += 1
        return kept, skipped


# ----------------------------------------------------------------------------- parsing
def _int_keys(raw, path) -> dict:
    if not isinstance(raw, dict):
        raise ValueError(f"{path}: expected a JSON object keyed by image id")
    try:
        return {int(k): v for k, v in raw.items()}
    except ValueError:
        raise ValueError(f"{path}: image keys must be integers") from None


def _arr(v, n: int, where: str) -> np.ndarray:
    a = np.asarray(v, np.float64).reshape(-1)
    if a.size != n:
        raise ValueError(f"{where}: expected {n} numbers, got {a.size}")
    return a


def read_scene_camera(path) -> dict[int, CameraInfo]:
    out = {}
    for im_id, e in sorted(_int_keys(load_json(path), path).items()):
        where = f"{path} image {im_id}"
        if "cam_K" not in e:
            raise ValueError(f"{where}: no 'cam_K'")
        R = t = None
        if "cam_R_w2c" in e and "cam_t_w2c" in e:
            R = _arr(e["cam_R_w2c"], 9, where).reshape(3, 3)
            t = _arr(e["cam_t_w2c"], 3, where) / MM_PER_M
        out[im_id] = CameraInfo(
            K=_arr(e["cam_K"], 9, where).reshape(3, 3),
            depth_scale_mm=float(e.get("depth_scale", 1.0)),
            R_w2c=R,
            t_w2c_m=t,
        )
    return out


def read_scene_gt(path) -> dict[int, list[GtPose]]:
    out = {}
    for im_id, lst in sorted(_int_keys(load_json(path), path).items()):
        poses = []
        for gt_idx, e in enumerate(lst):
            where = f"{path} image {im_id} gt {gt_idx}"
            try:
                poses.append(
                    GtPose(
                        obj_id=int(e["obj_id"]),
                        R=_arr(e["cam_R_m2c"], 9, where).reshape(3, 3),
                        t_m=_arr(e["cam_t_m2c"], 3, where) / MM_PER_M,
                    )
                )
            except (KeyError, TypeError) as err:
                raise ValueError(f"{where}: missing or bad field {err}") from None
        out[im_id] = poses
    return out


def _gt_info(e: dict) -> GtInfo:
    return GtInfo(
        bbox_obj_xywh=tuple(int(x) for x in e["bbox_obj"]),
        bbox_visib_xywh=tuple(int(x) for x in e["bbox_visib"]),
        px_count_all=int(e["px_count_all"]),
        px_count_valid=int(e["px_count_valid"]),
        px_count_visib=int(e["px_count_visib"]),
        visib_fract=float(e["visib_fract"]),
    )


def mask_bbox_xywh(mask: np.ndarray) -> list[int]:
    """BOP's box of a mask, [x, y, w, h] in pixels; [-1, -1, -1, -1] for an empty mask."""
    ys, xs = np.nonzero(mask)
    if len(xs) == 0:
        return [-1, -1, -1, -1]
    return [int(xs.min()), int(ys.min()), int(xs.max() - xs.min() + 1), int(ys.max() - ys.min() + 1)]


def read_scene_gt_info(path) -> dict[int, list[GtInfo]]:
    """``scene_gt_info.json`` -> {im_id: [GtInfo per gt]}, every field required (``BopScene``
    derives missing ones from the masks)."""
    out = {}
    for im_id, lst in sorted(_int_keys(load_json(path), path).items()):
        infos = []
        for gt_idx, e in enumerate(lst):
            try:
                infos.append(_gt_info(e))
            except (KeyError, TypeError, ValueError) as err:
                raise ValueError(f"{path} image {im_id} gt {gt_idx}: missing or bad field {err}") from None
        out[im_id] = infos
    return out


def read_test_targets(path) -> list[TestTarget]:
    raw = load_json(path)
    if not isinstance(raw, list):
        raise ValueError(f"{path}: expected a JSON list of targets")
    try:
        return [
            TestTarget(int(e["scene_id"]), int(e["im_id"]), int(e["obj_id"]), int(e.get("inst_count", 1))) for e in raw
        ]
    except (KeyError, TypeError, ValueError) as err:
        raise ValueError(f"{path}: bad target entry ({err})") from None


# ----------------------------------------------------------------------------- writing
def _floats(a, scale: float = 1.0, nd: int | None = None) -> list:
    vals = (np.asarray(a, np.float64).reshape(-1) * scale).tolist()
    return [round(v, nd) for v in vals] if nd is not None else vals


def write_scene_camera(path, cameras: dict[int, CameraInfo]) -> None:
    content = {}
    for im_id, c in cameras.items():
        e = {"cam_K": _floats(c.K), "depth_scale": float(c.depth_scale_mm)}
        if c.R_w2c is not None and c.t_w2c_m is not None:
            e["cam_R_w2c"] = _floats(c.R_w2c)
            e["cam_t_w2c"] = _floats(c.t_w2c_m, MM_PER_M, 9)
        content[int(im_id)] = e
    atomic_write_text(path, bop_json_text(content))


def write_scene_gt(path, gts: dict[int, list[GtPose]]) -> None:
    content = {
        int(im_id): [
            {"cam_R_m2c": _floats(g.R), "cam_t_m2c": _floats(g.t_m, MM_PER_M, 9), "obj_id": int(g.obj_id)} for g in lst
        ]
        for im_id, lst in gts.items()
    }
    atomic_write_text(path, bop_json_text(content))


def write_scene_gt_info(path, infos: dict[int, list[GtInfo]]) -> None:
    content = {
        int(im_id): [
            {
                "bbox_obj": [int(x) for x in i.bbox_obj_xywh],
                "bbox_visib": [int(x) for x in i.bbox_visib_xywh],
                "px_count_all": int(i.px_count_all),
                "px_count_valid": int(i.px_count_valid),
                "px_count_visib": int(i.px_count_visib),
                "visib_fract": float(i.visib_fract),
            }
            for i in lst
        ]
        for im_id, lst in infos.items()
    }
    atomic_write_text(path, bop_json_text(content))


# ----------------------------------------------------------------------------- one scene
class BopScene:
    """One ``<split>/<scene_id:06d>`` folder; JSON files are read on first use."""

    def __init__(self, scene_dir) -> None:
        self.dir = Path(scene_dir)
        if not self.dir.is_dir():
            raise FileNotFoundError(f"BOP scene folder not found: {self.dir}")
        self.scene_id = int(self.dir.name) if self.dir.name.isdigit() else None
        self._rgb_pattern: tuple[str, str] | None = None

    def __repr__(self) -> str:
        return f"BopScene({str(self.dir)!r})"

    @cached_property
    def cameras(self) -> dict[int, CameraInfo]:
        return read_scene_camera(self.dir / "scene_camera.json")

    @cached_property
    def gts(self) -> dict[int, list[GtPose]]:
        p = self.dir / "scene_gt.json"
        return read_scene_gt(p) if p.is_file() else {}

    @property
    def has_gt(self) -> bool:
        return (self.dir / "scene_gt.json").is_file()

    def im_ids(self) -> list[int]:
        return sorted(self.cameras)

    def camera(self, im_id: int) -> CameraInfo:
        try:
            return self.cameras[int(im_id)]
        except KeyError:
            raise KeyError(f"image {im_id} not in {self.dir / 'scene_camera.json'}") from None

    def gt(self, im_id: int) -> list[GtPose]:
        return self.gts.get(int(im_id), [])

    @property
    def gt_info_path(self) -> Path:
        return self.dir / "scene_gt_info.json"

    @cached_property
    def _gt_info_raw(self) -> dict | None:
        p = self.gt_info_path
        return _int_keys(load_json(p), p) if p.is_file() else None

    @cached_property
    def _gt_info_cache(self) -> dict:
        return {}

    @property
    def gt_infos(self) -> dict[int, list[GtInfo]] | None:
        """{im_id: [GtInfo]} for every image with ground truth (fields missing from the file are
        derived from the masks); None when there is neither a scene_gt_info.json nor masks."""
        if self._gt_info_raw is None and not (self.dir / "mask_visib").is_dir():
            return None
        return {im_id: self.gt_info(im_id) for im_id in sorted(set(self.gts) | set(self._gt_info_raw or {}))}

    def has_gt_info(self, im_id: int) -> bool:
        """True if the image's GtInfo can be had: from the file or from its masks."""
        raw = self._gt_info_raw
        if raw is not None and int(im_id) in raw:
            return True
        return bool(self.gt(im_id)) and (self.dir / "mask_visib").is_dir()

    def gt_info(self, im_id: int) -> list[GtInfo]:
        """The image's GtInfo, one per scene_gt.json instance: from scene_gt_info.json, with
        missing fields (or a missing file) derived from the masks (see the module docstring)."""
        im_id = int(im_id)
        cache = self._gt_info_cache
        if im_id not in cache:
            raw = self._gt_info_raw
            if raw is None and not (self.dir / "mask_visib").is_dir():
                raise FileNotFoundError(f"no scene_gt_info.json in {self.dir}")
            entries = (raw or {}).get(im_id)
            n = max(len(self.gt(im_id)), len(entries or []))
            cache[im_id] = [
                self._info_entry(im_id, k, entries[k] if entries and k < len(entries) else None) for k in range(n)
            ]
        return cache[im_id]

    def _info_entry(self, im_id: int, gt_idx: int, entry) -> GtInfo:
        """One GtInfo from a scene_gt_info.json entry (None: absent), missing fields from masks."""
        where = f"{self.gt_info_path} image {im_id} gt {gt_idx}"
        if entry is not None and not isinstance(entry, dict):
            raise ValueError(f"{where}: expected an object, got {type(entry).__name__}")
        e = dict(entry or {})
        missing = [k for k in GT_INFO_FIELDS if k not in e]
        if not missing:
            try:
                return _gt_info(e)
            except (TypeError, ValueError) as err:
                raise ValueError(f"{where}: bad field ({err})") from None
        derived = self._derive(im_id, gt_idx, missing, e, where)
        e.update(derived)
        try:
            return _gt_info(e)
        except (TypeError, ValueError) as err:
            raise ValueError(f"{where}: bad field ({err})") from None

    def _derive(self, im_id: int, gt_idx: int, missing: list, e: dict, where: str) -> dict:
        """The missing scene_gt_info fields of one instance, from its masks (and depth)."""
        out: dict = {}
        need_visib = {"px_count_visib", "bbox_visib"} & set(missing) or (
            "visib_fract" in missing and "px_count_visib" not in e
        )
        need_full = {"px_count_all", "bbox_obj", "px_count_valid"} & set(missing) or (
            "visib_fract" in missing and "px_count_all" not in e
        )

        def load(visib: bool, field: str) -> np.ndarray:
            p = self.mask_path(im_id, gt_idx, visib=visib)
            if not p.is_file():
                raise ValueError(f"{where}: no '{field}', and no {p} to derive it from")
            return read_mask(p)

        if need_visib:
            field = next(f for f in ("px_count_visib", "bbox_visib", "visib_fract") if f in missing)
            mv = load(True, field)
            out.setdefault("px_count_visib", int(mv.sum()))
            out.setdefault("bbox_visib", mask_bbox_xywh(mv))
        if need_full:
            field = next(f for f in ("px_count_all", "bbox_obj", "px_count_valid", "visib_fract") if f in missing)
            m = load(False, field)
            out["px_count_all"], out["bbox_obj"] = int(m.sum()), mask_bbox_xywh(m)
            if "px_count_valid" in missing:
                try:
                    depth = self.depth_raw(im_id)
                except FileNotFoundError as err:
                    raise ValueError(
                        f"{where}: no 'px_count_valid', and no depth image to derive it from ({err})"
                    ) from None
                out["px_count_valid"] = int((m & (depth > 0)).sum())
        if "visib_fract" in missing:
            visib = int(e.get("px_count_visib", out.get("px_count_visib", 0)))
            full = int(e.get("px_count_all", out.get("px_count_all", 0)))
            out["visib_fract"] = visib / full if full > 0 else 0.0
        return {k: v for k, v in out.items() if k in missing}

    # -- paths
    def rgb_path(self, im_id: int) -> Path:
        name = f"{int(im_id):06d}"
        if self._rgb_pattern is not None:
            p = self.dir / self._rgb_pattern[0] / (name + self._rgb_pattern[1])
            if p.is_file():
                return p
        for d in _RGB_DIRS:
            for ext in _RGB_EXTS:
                p = self.dir / d / (name + ext)
                if p.is_file():
                    self._rgb_pattern = (d, ext)
                    return p
        raise FileNotFoundError(f"no image {self.dir}/{{{','.join(_RGB_DIRS)}}}/{name}{{{','.join(_RGB_EXTS)}}}")

    def depth_path(self, im_id: int) -> Path:
        name = f"{int(im_id):06d}"
        for ext in _DEPTH_EXTS:
            p = self.dir / "depth" / (name + ext)
            if p.is_file():
                return p
        raise FileNotFoundError(f"no depth image {self.dir}/depth/{name}{{{','.join(_DEPTH_EXTS)}}}")

    def mask_path(self, im_id: int, gt_idx: int, visib: bool = False) -> Path:
        return self.dir / ("mask_visib" if visib else "mask") / f"{int(im_id):06d}_{int(gt_idx):06d}.png"

    # -- images
    def rgb(self, im_id: int) -> np.ndarray:
        return read_rgb(self.rgb_path(im_id))

    def depth_raw(self, im_id: int) -> np.ndarray:
        return read_depth(self.depth_path(im_id))

    def depth_m(self, im_id: int) -> np.ndarray:
        """float32 metres: png * depth_scale / 1000 (0 = no measurement)."""
        raw = self.depth_raw(im_id).astype(np.float64)
        return (raw * self.camera(im_id).depth_scale_mm / MM_PER_M).astype(np.float32)

    def mask(self, im_id: int, gt_idx: int) -> np.ndarray:
        return read_mask(self.mask_path(im_id, gt_idx))

    def mask_visib(self, im_id: int, gt_idx: int) -> np.ndarray:
        return read_mask(self.mask_path(im_id, gt_idx, visib=True))


# ----------------------------------------------------------------------------- one split
class BopSplit:
    """``<root>/<split>``: its 6-digit scene folders and the object instances in them."""

    def __init__(self, root, split: str):
        self.root = Path(root)
        self.split = split
        self.dir = self.root / split
        if not self.dir.is_dir():
            raise FileNotFoundError(f"BOP split folder not found: {self.dir}")
        self._scenes: dict[int, BopScene] = {}

    def __repr__(self) -> str:
        return f"BopSplit({str(self.root)!r}, {self.split!r})"

    @property
    def default_targets_path(self) -> Path:
        return self.root / "test_targets_bop19.json"

    def scene_ids(self) -> list[int]:
        return sorted(int(p.name) for p in self.dir.iterdir() if p.is_dir() and len(p.name) == 6 and p.name.isdigit())

    def scene(self, scene_id: int) -> BopScene:
        sid = int(scene_id)
        if sid not in self._scenes:
            self._scenes[sid] = BopScene(self.dir / f"{sid:06d}")
        return self._scenes[sid]

    def targets(
        self,
        obj_ids: Iterable[int] | None = None,
        min_visib_fract: float | None = None,
        targets_file=None,
        scene_ids: Iterable[int] | None = None,
    ) -> Iterator[Target]:
        """Object instances in (scene_id, im_id, gt_idx) order.

        ``targets_file`` (e.g. ``default_targets_path``) restricts to its (scene, image, object)
        entries; images without ground truth then give one Target per entry with pose None.
        ``min_visib_fract`` needs ``scene_gt_info.json`` or the masks (see ``BopScene.gt_info``).
        Use :meth:`counted_targets` for the shared definition of the instances that count.
        """
        objs = None if obj_ids is None else {int(o) for o in obj_ids}
        scenes = None if scene_ids is None else {int(s) for s in scene_ids}
        plan: Mapping[tuple[int, int], dict[int, int] | None]
        if targets_file is not None:
            listed: dict[tuple[int, int], dict[int, int]] = {}
            for tt in read_test_targets(targets_file):
                listed.setdefault((tt.scene_id, tt.im_id), {})[tt.obj_id] = tt.inst_count
            plan = listed
        else:
            plan = {(sid, im): None for sid in self.scene_ids() for im in self.scene(sid).im_ids()}
        for sid, im_id in sorted(plan):
            if scenes is not None and sid not in scenes:
                continue
            wanted = plan[(sid, im_id)]
            sc = self.scene(sid)
            gts = sc.gt(im_id)
            if not gts and wanted is not None and not sc.has_gt:
                if min_visib_fract is not None:
                    raise ValueError(f"min_visib_fract needs ground truth, none in {sc.dir}")
                for obj_id, count in sorted(wanted.items()):
                    if objs is None or obj_id in objs:
                        yield Target(sid, im_id, None, obj_id, None, None, count)
                continue
            infos = sc.gt_info(im_id) if sc.has_gt_info(im_id) else None
            if min_visib_fract is not None and infos is None:
                raise ValueError(f"min_visib_fract needs scene_gt_info.json for image {im_id} in {sc.dir}")
            for gt_idx, pose in enumerate(gts):
                if objs is not None and pose.obj_id not in objs:
                    continue
                if wanted is not None and pose.obj_id not in wanted:
                    continue
                info = infos[gt_idx] if infos is not None and gt_idx < len(infos) else None
                if min_visib_fract is not None and (info is None or info.visib_fract < min_visib_fract):
                    continue
                inst_count = wanted[pose.obj_id] if wanted is not None else None
                yield Target(sid, im_id, gt_idx, pose.obj_id, pose, info, inst_count)

    def counted_targets(
        self,
        flt: TargetFilter = TargetFilter(),
        obj_ids: Iterable[int] | None = None,
        targets_file=None,
        scene_ids: Iterable[int] | None = None,
    ) -> tuple[list[Target], Counter]:
        """Returns (the ground-truth instances that count under ``flt``, Counter of skip reason ->
        instances skipped), in :meth:`targets` order. The batch client sends these and
        ``dclpose.clients.evaluate`` scores these (``TargetFilter``'s defaults, as ``dclpose.model.crops``)."""
        targets = list(self.targets(obj_ids=obj_ids, targets_file=targets_file, scene_ids=scene_ids))
        for t in targets:
            if flt.active and t.pose is not None and t.info is None:
                sc = self.scene(t.scene_id)
                field = "visib_fract" if flt.min_visib_fract is not None else "px_count_visib"
                raise ValueError(
                    f"{sc.gt_info_path}: no entry for image {t.im_id} gt {t.gt_idx} and no "
                    f"{sc.dir / 'mask_visib'} to derive '{field}' from"
                )
        return flt.split(targets)
