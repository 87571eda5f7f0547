"""bench/failure_modes.py: misses of ADD(-S) < 0.1 d split by the kind of rotation error."""

from types import SimpleNamespace

from tests.bench_support import load_bench

fm = load_bench("failure_modes")


def rec(obj, add_mm, re_deg, symmetric=False, adds_mm=None, d_mm=100.0):
    return SimpleNamespace(
        obj_id=obj,
        add_m=add_mm / 1e3,
        adds_m=(add_mm if adds_mm is None else adds_mm) / 1e3,
        re_deg=re_deg,
        symmetric=symmetric,
        diameter_m=d_mm / 1e3,
    )


def test_misses_are_counted_by_the_rotation_error_of_each():
    records = [
        rec(1, 3.0, 0.5),  # a hit (3 mm < 10 mm)
        rec(1, 12.0, 2.0),  # near miss
        rec(1, 40.0, 12.0),  # partly found rotation
        rec(1, 90.0, 175.0),  # flip
        rec(1, 80.0, 150.0),  # flip
        rec(2, 50.0, 170.0, symmetric=True, adds_mm=4.0),  # ADD-S object: a hit, whatever its ADD
    ]
    rows = {r["obj_id"]: r for r in fm.failure_table(records)}
    one = rows[1]
    assert (one["n"], one["misses"]) == (5, 4)
    assert [one[c] for c in fm.CLASSES] == [2, 1, 1]
    assert one["miss_re_median_deg"] == (12.0 + 150.0) / 2
    assert rows[2]["misses"] == 0 and rows[2]["miss_re_median_deg"] is None
    table = fm.markdown("test", list(rows.values()))
    assert "| test | 1 | 5 | 4 | 2 (50 %) | 1 (25 %) | 1 (25 %) | 0 (0 %) |" in table


def test_a_miss_that_is_a_rejected_near_symmetric_turn_is_counted_as_one():
    import numpy as np

    flip_z = np.diag([-1.0, -1.0, 1.0])  # 180 deg about z
    report = {
        "a.obj": {
            "candidates": [
                {"kind": "discrete", "accepted": False, "max_rel_error": 0.03, "transform_mm": np.eye(4).tolist()},
                {"kind": "discrete", "accepted": True, "max_rel_error": 0.01, "transform_mm": np.eye(4).tolist()},
                {"kind": "continuous", "accepted": False, "max_rel_error": 0.02, "transform_mm": None},
            ]
        }
    }
    T = np.eye(4)
    T[:3, :3] = flip_z
    report["a.obj"]["candidates"][0]["transform_mm"] = T.tolist()
    turns = fm.near_turns(report, "a.obj", near_max=0.1)
    assert len(turns) == 1 and turns[0][1] == 0.03  # the rejected discrete turn only
    assert fm.near_turns(report, "a.obj", near_max=0.02) == []
    R_gt = np.eye(3)
    assert fm.turn_explains(R_gt @ flip_z, R_gt, turns) == 0.03
    c, s = np.cos(np.radians(20)), np.sin(np.radians(20))
    assert fm.turn_explains(np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]]), R_gt, turns) is None
    records = [rec(1, 90.0, 180.0), rec(1, 90.0, 160.0), rec(1, 2.0, 0.1)]
    rows = fm.failure_table(records, near=[0.03, None, None])
    assert rows[0]["misses"] == 2 and rows[0]["near_symmetry"] == 1
