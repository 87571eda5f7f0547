"""dclpose.runtime.onboarding.OnboardStore shared by several processes (``dclpose serve --workers N``):
ids never collide, nothing is overwritten, and each process answers the objects the others onboarded.

Two stores on one folder stand for two processes (the flock belongs to each open file, so two stores
of one process exclude each other as two processes do); the last test runs real processes at once.
The encoder is tests/test_feature_cache.py's numpy stand-in: no ONNX, no torch."""

from __future__ import annotations

import json
import multiprocessing as mp
from pathlib import Path

import numpy as np
import pytest
from bop_fixture import write_raw_ply
from mesh_fixtures import box_mesh_mm
from test_feature_cache import N, fake_encoder

from dclpose.api.models import SymmetrySpec
from dclpose.core.feature_cache import FeatureCache
from dclpose.runtime import onboarding as onboarding_mod
from dclpose.runtime.catalog import ObjectCatalog
from dclpose.runtime.errors import PoseError
from dclpose.runtime.onboarding import OnboardStore


def mesh_bytes(tmp_path: Path, size=(60.0, 60.0, 90.0), seed=0) -> bytes:
    v, f = box_mesh_mm(*size)
    col = np.random.default_rng(seed).integers(0, 256, (len(v), 3)).astype(np.uint8)
    path = tmp_path / f"box_{seed}.ply"
    write_raw_ply(path, v, f, {"red": col[:, 0], "green": col[:, 1], "blue": col[:, 2]})
    return path.read_bytes()


def open_store(root: Path) -> tuple[OnboardStore, ObjectCatalog]:
    """What dclpose.runtime.loading.open_model makes of an onboarding folder: the store, and a
    catalogue that refreshes from it."""
    store = OnboardStore(root, FeatureCache(root / "features", "enc-a", fake_encoder(), N, 0))
    return store, store.attach(ObjectCatalog(store.load()))


def onboard(store, catalog, data: bytes, obj_id=None):
    entry, _ = store.onboard(catalog, data, "box.ply", "mm", obj_id, SymmetrySpec())
    return entry.obj_id


def test_each_process_answers_what_the_other_onboarded_and_ids_do_not_collide(tmp_path):
    root = tmp_path / "onboarded"
    a, cat_a = open_store(root)
    b, cat_b = open_store(root)
    assert onboard(a, cat_a, mesh_bytes(tmp_path, seed=1)) == 1
    e = cat_b.usable(1)  # unknown to b until asked: read from the folder on the miss
    assert e.source == "onboarded" and e.cache_status == "ok"
    np.testing.assert_array_equal(e.features.points_m, cat_a.get(1).features.points_m)
    # b's next id comes after a's object, whatever b's catalogue held before
    assert onboard(b, cat_b, mesh_bytes(tmp_path, (40.0, 80.0, 30.0), seed=2)) == 2
    cat_a.refresh()  # the listing's refresh
    assert [x.obj_id for x in cat_a.entries()] == [1, 2]
    np.testing.assert_array_equal(cat_a.get(2).features.points_m, cat_b.get(2).features.points_m)


def test_an_id_another_process_took_is_refused_and_its_files_are_kept(tmp_path):
    root = tmp_path / "onboarded"
    a, cat_a = open_store(root)
    b, cat_b = open_store(root)  # opened before a's object existed
    onboard(a, cat_a, mesh_bytes(tmp_path, seed=1), obj_id=7)
    ply = root / "models" / "obj_000007.ply"
    before = ply.read_bytes(), (root / "features" / "obj_000007.npz").read_bytes()
    with pytest.raises(PoseError) as err:
        onboard(b, cat_b, mesh_bytes(tmp_path, (40.0, 80.0, 30.0), seed=2), obj_id=7)
    assert err.value.code == "object_exists"
    assert (ply.read_bytes(), (root / "features" / "obj_000007.npz").read_bytes()) == before
    assert sorted(json.loads((root / "models" / "models_info.json").read_text())) == ["7"]


def test_sync_reads_the_folder_only_when_models_info_changed(tmp_path, monkeypatch):
    root = tmp_path / "onboarded"
    a, cat_a = open_store(root)
    b, cat_b = open_store(root)
    reads = []
    real = onboarding_mod.read_models_info
    monkeypatch.setattr(onboarding_mod, "read_models_info", lambda p: reads.append(p) or real(p))
    assert b.sync(cat_b) == [] and reads == []  # no folder content yet: a stat, nothing read
    onboard(a, cat_a, mesh_bytes(tmp_path, seed=1))
    n = len(reads)
    assert b.sync(cat_b) == [1] and len(reads) == n + 1
    assert b.sync(cat_b) == [] and len(reads) == n + 1  # unchanged since: one stat
    with pytest.raises(PoseError) as err:  # an id nobody onboarded is still unknown, after one stat
        cat_b.get(99)
    assert err.value.code == "unknown_object" and len(reads) == n + 1


def _onboard_in_a_process(root: str, seeds: list[int], tmp: str, out) -> None:
    store, catalog = open_store(Path(root))
    out.put([onboard(store, catalog, mesh_bytes(Path(tmp), (50.0 + s, 60.0, 70.0), seed=s)) for s in seeds])


def test_processes_onboarding_at_once_get_distinct_ids(tmp_path):
    root = tmp_path / "onboarded"
    ctx = mp.get_context("spawn")
    out = ctx.Queue()
    procs = [
        ctx.Process(target=_onboard_in_a_process, args=(str(root), [10 * i + k for k in range(3)], str(tmp_path), out))
        for i in range(3)
    ]
    for p in procs:
        p.start()
    got = [out.get(timeout=120) for _ in procs]
    for p in procs:
        p.join(timeout=60)
        assert p.exitcode == 0
    ids = sorted(i for ids in got for i in ids)
    assert ids == list(range(1, 10))  # nine objects, nine ids, none given twice
    info = json.loads((root / "models" / "models_info.json").read_text())
    assert sorted(map(int, info)) == ids  # every commit kept: none overwrote another's models_info.json
    _, catalog = open_store(root)
    assert [e.obj_id for e in catalog.entries() if e.available] == ids


def test_a_folder_that_cannot_be_written_is_onboarding_unavailable_not_a_crash(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("a file where the folder should be")
    store, catalog = open_store(blocker / "onboarded")  # cannot be created: its parent is a file
    with pytest.raises(PoseError) as err:
        onboard(store, catalog, mesh_bytes(tmp_path))
    assert err.value.code == "onboarding_unavailable" and len(catalog) == 0
