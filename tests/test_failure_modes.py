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
    assert "| test | 1 | 5 | 4 | 2 (50 %) | 1 (25 %) | 1 (25 %) |" in table
