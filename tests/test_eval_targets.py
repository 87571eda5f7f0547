"""The batch client and the evaluator count the same targets (dclpose.core.bop.scene.TargetFilter),
report what they skip, refuse or miss by reason, and turn bad BOP inputs into one error line."""

import json
import shutil

import numpy as np
import pytest
from bop_fixture import write_ycbv_like

from dclpose.clients.batch import build_parser, make_plan
from dclpose.clients.batch import main as batch_main
from dclpose.clients.evaluate import main as evaluate_main
from dclpose.clients.evaluate import run_evaluation
from dclpose.clients.sources import SKIPPED_NOTE
from dclpose.core.bop.results import PoseResult, write_results_csv
from dclpose.core.bop.scene import BopSplit


@pytest.fixture()
def ycbv(tmp_path):
    return write_ycbv_like(tmp_path / "ycbv")


def _gt_results(fx, path, scale_t=1.0):
    """A results CSV with every ground-truth pose of the fixture as the estimate."""
    rows = [
        PoseResult(
            fx.scene_id,
            im_id,
            g["obj_id"],
            1.0,
            np.array(g["cam_R_m2c"]).reshape(3, 3),
            np.array(g["cam_t_m2c"]) / 1000 * scale_t,
            0.1,
        )
        for im_id in fx.im_ids
        for g in fx.gts[im_id]
    ]
    write_results_csv(path, rows)
    return rows


def test_batch_plan_sends_the_targets_the_evaluator_scores(ycbv, tmp_path):
    plan = make_plan(build_parser().parse_args(["--dataset", str(ycbv.root), "--out", str(tmp_path / "o")]))
    sent = sorted((j.im_id, t.obj_id) for j in plan.jobs for t in j.targets)
    assert sent == [(1, 13), (2, 13)]
    assert plan.notes[SKIPPED_NOTE] == {"px_count_visib < 100": 2}
    every = make_plan(
        build_parser().parse_args(["--dataset", str(ycbv.root), "--out", str(tmp_path / "o"), "--all-targets"])
    )
    assert sum(len(j.targets) for j in every.jobs) == 4 and not every.notes[SKIPPED_NOTE]

    _gt_results(ycbv, tmp_path / "results.csv")
    ev, text = run_evaluation(ycbv.root, "test", tmp_path / "results.csv")
    assert ev.n_gt == 2 and ev.n_missed == 0 and len(ev.records) == 2
    assert ev.skipped_by_reason == {"px_count_visib < 100": 2}
    assert ev.extra_by_reason == {"of a ground-truth instance not scored": 2}
    assert "not scored: px_count_visib < 100 2" in text
    assert all(r.adds_m < 1e-9 and r.mssd_m < 1e-9 for r in ev.records)


def test_evaluator_reports_refused_and_unsent_targets_by_reason(ycbv, tmp_path):
    rows = _gt_results(ycbv, tmp_path / "all.csv")
    write_results_csv(tmp_path / "results.csv", [r for r in rows if r.im_id == 2])  # image 1: none
    journal = [
        {
            "scene_id": 48,
            "im_id": 1,
            "frame": "000048/000001",
            "status": "ok",
            "csv_rows": [],
            "targets": [{"obj_id": 13, "gt_idx": 0, "mask": "m"}],
            "response": {"results": [{"object_id": 13, "R": None, "error": {"code": "too_few_points"}}]},
        }
    ]
    (tmp_path / "results.jsonl").write_text("".join(json.dumps(r) + "\n" for r in journal))
    ev, text = run_evaluation(ycbv.root, "test", tmp_path / "results.csv", min_px_visib=None)
    assert ev.n_gt == 4 and ev.n_missed == 2  # without the pixel filter both objects count
    assert ev.missed_by_reason == {"not sent (no such target in the batch journal)": 1, "refused: too_few_points": 1}
    assert "missed: " in text and "refused: too_few_points 1" in text
    ev2, _ = run_evaluation(ycbv.root, "test", tmp_path / "results.csv", min_px_visib=None, journal=None)
    assert ev2.missed_by_reason == {"no estimate": 2}


def test_clis_print_one_error_line_for_underivable_gt_info(ycbv, tmp_path, capsys):
    _gt_results(ycbv, tmp_path / "results.csv")
    raw = json.loads((ycbv.scene_dir / "scene_gt_info.json").read_text())
    for lst in raw.values():
        for e in lst:
            del e["visib_fract"], e["px_count_visib"]
    (ycbv.scene_dir / "scene_gt_info.json").write_text(json.dumps(raw))
    shutil.rmtree(ycbv.scene_dir / "mask_visib")
    rc = evaluate_main(["--dataset", str(ycbv.root), "--split", "test", "--results", str(tmp_path / "results.csv")])
    err = capsys.readouterr().err
    assert rc == 2 and err.count("\n") == 1 and err.startswith("error: ")
    assert "scene_gt_info.json image 1 gt 0" in err and "'px_count_visib'" in err and "Traceback" not in err
    rc = batch_main(
        ["--dataset", str(ycbv.root), "--out", str(tmp_path / "run"), "--no-progress", "--url", "http://127.0.0.1:9"]
    )
    err = capsys.readouterr().err
    assert rc == 2 and err.count("\n") == 1 and "scene_gt_info.json image 1 gt 0" in err

    # a split without scene_gt_info.json: derived from the masks; without masks either, one line
    (ycbv.scene_dir / "scene_gt_info.json").unlink()
    rc = evaluate_main(["--dataset", str(ycbv.root), "--split", "test", "--results", str(tmp_path / "results.csv")])
    err = capsys.readouterr().err
    assert rc == 2 and err.count("\n") == 1 and "scene_gt_info.json: no entry for image 1 gt 0" in err


def test_a_split_without_gt_info_is_scored_from_its_masks(ycbv, tmp_path, capsys):
    _gt_results(ycbv, tmp_path / "results.csv")
    (ycbv.scene_dir / "scene_gt_info.json").unlink()
    assert (
        evaluate_main(
            [
                "--dataset",
                str(ycbv.root),
                "--split",
                "test",
                "--results",
                str(tmp_path / "results.csv"),
                "--out-json",
                str(tmp_path / "e.json"),
            ]
        )
        == 0
    )
    out = json.loads((tmp_path / "e.json").read_text())
    assert out["n_gt"] == 2 and out["skipped_by_reason"] == {"px_count_visib < 100": 2}
    assert {t.obj_id for t in BopSplit(ycbv.root, "test").targets(min_visib_fract=0.5)} == {13}


def test_mspd_width_is_each_images_own(tmp_path):
    """A split that mixes resolutions (test_cam: 640 and 1280 px wide) scales MSPD per image, not by
    the dataset's camera.json width."""
    import json

    import cv2
    from bop_fixture import write_bop_dataset

    from dclpose.clients.evaluate import _image_width
    from dclpose.core.bop.scene import BopSplit

    fx = write_bop_dataset(
        tmp_path, split="test", scene_id=0, im_ids=[0, 1], obj_ids=[1, 2], depth_scale=1.0, textured=False
    )
    wide = np.zeros((720, 1280, 3), np.uint8)
    cv2.imwrite(str(fx.scene_dir / "rgb" / "000001.png"), wide)
    (tmp_path / "camera.json").write_text(json.dumps({"width": 640, "height": 480}))
    bop, cache = BopSplit(tmp_path, "test"), {}
    first = float(read_png_width(fx.scene_dir / "rgb" / "000000.png"))
    assert _image_width(bop, 0, 0, cache) == first
    assert _image_width(bop, 0, 1, cache) == 1280.0


def read_png_width(path) -> int:
    from PIL import Image

    with Image.open(path) as im:
        return im.size[0]
