"""BOP dataset format: models, scenes (camera, ground truth, images) and results CSVs.

Readers return metres; writers take metres and write BOP's millimetres. See
https://github.com/thodan/bop_toolkit/blob/master/docs/bop_datasets_format.md.
"""

from dclpose.core.bop._io import bop_json_text, load_json
from dclpose.core.bop.models import ModelInfo, load_model, model_path, read_models_info, write_models_info
from dclpose.core.bop.results import PoseResult, ResultsWriter, read_results_csv, write_results_csv
from dclpose.core.bop.scene import (
    BopScene,
    BopSplit,
    CameraInfo,
    GtInfo,
    GtPose,
    Target,
    TestTarget,
    read_scene_camera,
    read_scene_gt,
    read_scene_gt_info,
    read_test_targets,
    write_scene_camera,
    write_scene_gt,
    write_scene_gt_info,
)
from dclpose.core.fileio import atomic_write_text

__all__ = [
    "ModelInfo",
    "read_models_info",
    "write_models_info",
    "model_path",
    "load_model",
    "CameraInfo",
    "GtPose",
    "GtInfo",
    "Target",
    "TestTarget",
    "BopScene",
    "BopSplit",
    "read_scene_camera",
    "read_scene_gt",
    "read_scene_gt_info",
    "read_test_targets",
    "write_scene_camera",
    "write_scene_gt",
    "write_scene_gt_info",
    "PoseResult",
    "ResultsWriter",
    "read_results_csv",
    "write_results_csv",
    "atomic_write_text",
    "bop_json_text",
    "load_json",
]
