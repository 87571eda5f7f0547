"""bench/fit_calibration.py: each answer of a batch journal is joined to its own ground-truth target
(``mask_i`` is the record's i-th target, whatever order the answers come in), refusals count as wrong,
and the tables' precision / recall / ROC area are what their definitions give."""

import json
from dataclasses import replace

import numpy as np
import pytest
from bench_support import load_bench

from dclpose.core.bop.scene import BopSplit
from dclpose.core.objects import load_object_models


def _load():
    return load_bench("fit_calibration")


def test_auroc_is_the_mann_whitney_probability_with_ties_halved():
    fc = _load()
    rng = np.random.default_rng(0)
    score = np.round(rng.random(120), 1)  # many ties
    positive = rng.random(120) < 0.4
    pos, neg = score[positive], score[~positive]
    brute = np.mean([(p > n) + 0.5 * (p == n) for p in pos for n in neg])
    assert fc.auroc(score, positive) == pytest.approx(brute, abs=1e-12)
    assert fc.auroc(np.array([1.0, 2.0]), np.array([True, True])) != fc.auroc(np.ones(2), np.array([True, True]))


def test_ids_and_groups_parse():
    fc = _load()
    assert fc.parse_ids("9-12") == [9, 10, 11, 12] and fc.parse_ids("1,3,7-8") == [1, 3, 7, 8]
    assert fc.parse_group("new=9-10") == ("new", [9, 10])
    with pytest.raises(Exception, match="NAME=IDS"):
        fc.parse_group("9-12")


@pytest.fixture(scope="module")
def split(tmp_path_factory):
    pytest.importorskip("pybullet")
    from dclpose.synth.cli import generate
    from dclpose.synth.scenes import SceneConfig

    root = tmp_path_factory.mktemp("fitcal")
    scene = replace(
        SceneConfig(),
        width=160,
        height=120,
        frames_per_scene=2,
        objects_per_scene=(3, 3),
        distractors_per_scene=(0, 0),
        distance_m=(0.35, 0.45),
    )
    generate(root, "test", 1, scene, seed=2, workers=1, progress=False, obj_ids=[1, 5, 7])
    return root


@pytest.mark.slow
def test_each_answer_is_scored_against_its_own_target(split, tmp_path):
    fc = _load()
    targets = [t for t in BopSplit(split, "test").targets() if t.pose is not None]
    by_image: dict = {}
    for t in targets:
        by_image.setdefault((t.scene_id, t.im_id), []).append(t)
    expected, lines = {}, []
    for n_image, ((scene_id, im_id), ts) in enumerate(sorted(by_image.items())):
        results = []
        for i, t in enumerate(ts):
            right = i % 2 == 0
            refused = n_image == 0 and i == len(ts) - 1
            key = (scene_id, im_id, t.gt_idx)
            if refused:
                results.append({"mask": f"mask_{i}", "object_id": t.obj_id, "error": {"code": "few_points"}})
                expected[key] = (False, None)
                continue
            t_m = t.pose.t_m + (0.0 if right else np.array([0.5, 0.0, 0.0]))  # 0.5 m off: wrong under ADD-S too
            fit = 0.9 if right else 0.2
            results.append(
                {
                    "mask": f"mask_{i}",
                    "object_id": t.obj_id,
                    "R": t.pose.R.tolist(),
                    "t": (t_m * 1000.0).tolist(),
                    "t_unit": "mm",
                    "fit_score": fit,
                    "confidence": fit / 2,
                    "error": None,
                }
            )
            expected[key] = (right, fit)
        rec = {
            "scene_id": scene_id,
            "im_id": im_id,
            "status": "ok",
            "targets": [{"obj_id": t.obj_id, "gt_idx": t.gt_idx} for t in ts],
            "response": {"results": results[::-1]},  # the answers' order must not matter
        }
        lines.append(json.dumps(rec))
    journal = tmp_path / "results.jsonl"
    journal.write_text("\n".join(lines) + "\n")
    objects = load_object_models(split / "models", 256, seed=0)
    rows = fc.target_rows(split, "test", journal, objects)
    assert len(rows) == len(targets) == len(expected)
    for r in rows:
        right, fit = expected[(r["scene_id"], r["im_id"], r["gt_idx"])]
        assert r["correct"] == right and r["fit"] == fit
        if right:
            assert r["err_mm"] == pytest.approx(0.0, abs=1e-6)
    assert sum(r["refused"] == "few_points" for r in rows) == 1
    table = "\n".join(fc.kept_table(rows, [0.5]))
    n_right = sum(r["correct"] for r in rows)
    n_kept = sum(r["fit"] is not None and r["fit"] >= 0.5 for r in rows)
    assert n_kept == n_right  # the right ones, and only they, have fit 0.9
    assert f"| 0.50 | {100 * n_kept / len(rows):.1f} | 100.0 | 100.0 | 0.0 | 100.0 |" in table
