"""dclpose.core.feature_cache: round trip, corruption, staleness (mesh / encoder / sampling), atomic writes.

The encoder here is a deterministic numpy function, so these tests need neither torch nor ONNX;
tests/test_export.py checks the same cache against the exported onnxruntime encoder.
"""

import json
import os
from dataclasses import replace

import cv2
import numpy as np
import pytest
from bop_fixture import box_mesh_mm, write_raw_ply

from dclpose.core import artifacts, fileio
from dclpose.core.bop.models import load_model, model_path, read_models_info
from dclpose.core.feature_cache import (
    CacheError,
    FeatureCache,
    MissingEntryError,
    ObjectFeatures,
    StaleCacheError,
    feature_path,
    mesh_sha256,
    read_features,
    write_features,
)
from dclpose.core.preprocess import normalise_model_points

N = 64
SIZES_MM = {1: (60.0, 60.0, 90.0), 5: (100.0, 50.0, 40.0)}


def write_models(root, sizes=SIZES_MM, seed=0):
    """A BOP models folder of vertex-coloured boxes (mm); object 1 has a continuous z symmetry."""
    root.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    info = {}
    for oid, size in sizes.items():
        v, f = box_mesh_mm(*size)
        col = rng.integers(0, 256, (len(v), 3)).astype(np.uint8)
        write_raw_ply(root / f"obj_{oid:06d}.ply", v, f, {"red": col[:, 0], "green": col[:, 1], "blue": col[:, 2]})
        info[str(oid)] = {
            "diameter": float(np.linalg.norm(size)),
            **{f"min_{a}": -s / 2 for a, s in zip("xyz", size)},
            **{f"size_{a}": s for a, s in zip("xyz", size)},
        }
    if 1 in sizes:
        info["1"]["symmetries_continuous"] = [{"axis": [0, 0, 1], "offset": [0, 0, 0]}]
    (root / "models_info.json").write_text(json.dumps(info))
    return root


def fake_encoder(scale=1.0):
    def encode(points, colors):
        assert points.shape == colors.shape == (1, N, 3) and points.dtype == np.float32
        return (scale * np.concatenate([points, colors, np.sin(3 * points)], -1)).astype(np.float32)

    return encode


@pytest.fixture
def models(tmp_path):
    return write_models(tmp_path / "models")


def make_cache(tmp_path, encoder_sha="enc-a", scale=1.0, seed=0):
    return FeatureCache(tmp_path / "features", encoder_sha, fake_encoder(scale), N, seed)


def build(cache, models, oid):
    infos = read_models_info(models / "models_info.json")
    return cache.build(oid, load_model(models, oid), infos[oid], mesh_sha256(model_path(models, oid)))


def assert_same(a: ObjectFeatures, b: ObjectFeatures):
    for k in ("points_m", "colors", "features", "syms_R", "syms_t_m"):
        np.testing.assert_array_equal(getattr(a, k), getattr(b, k), err_msg=k)
    for k in ("obj_id", "diameter_m", "symmetric", "continuous", "mesh_sha256", "encoder_sha256", "n_points", "seed"):
        assert getattr(a, k) == getattr(b, k), k


def test_round_trip(tmp_path, models):
    cache = make_cache(tmp_path)
    built = build(cache, models, 1)
    path = feature_path(tmp_path / "features", 1)
    assert path.name == "obj_000001.npz" and path.is_file()
    got = read_features(path)
    assert_same(built, got)
    assert got.points_m.dtype == got.colors.dtype == got.features.dtype == np.float32
    assert got.points_m.shape == (N, 3) and got.features.shape == (N, 9)
    assert got.symmetric and got.continuous and got.syms_R.shape[1:] == (3, 3)
    assert got.diameter_m == pytest.approx(np.linalg.norm(SIZES_MM[1]) / 1000)
    np.testing.assert_array_equal(got.points_norm, normalise_model_points(got.points_m, got.diameter_m))
    # the encoder saw exactly points_norm / colours of the stored entry
    np.testing.assert_array_equal(got.features, fake_encoder()(got.points_norm[None], got.colors[None])[0])
    assert cache.status(1, model_path(models, 1)) == "ok"
    assert_same(cache.get(1, model_path(models, 1)), built)


def test_missing_entry(tmp_path):
    cache = make_cache(tmp_path)
    assert cache.status(7) == "missing"
    with pytest.raises(MissingEntryError):
        cache.get(7)


@pytest.mark.parametrize("damage", ["truncate", "flip_byte", "edit_array", "drop_key", "garbage"])
def test_damaged_entry_is_corrupt(tmp_path, models, damage):
    cache = make_cache(tmp_path)
    build(cache, models, 5)
    path = cache.path(5)
    data = bytearray(path.read_bytes())
    if damage == "truncate":
        path.write_bytes(data[: len(data) // 2])
    elif damage == "flip_byte":
        data[len(data) // 2] ^= 0xFF
        path.write_bytes(bytes(data))
    elif damage in ("edit_array", "drop_key"):  # a well-formed npz whose content was changed
        with np.load(path) as z:
            raw = {k: z[k] for k in z.files}
        if damage == "edit_array":
            raw["features"] = raw["features"] + 1e-3
        else:
            raw.pop("mesh_sha256")
        np.savez(path, **raw)
    else:
        path.write_bytes(b"not an npz")
    assert cache.status(5) == "corrupt"
    with pytest.raises(CacheError) as err:
        cache.get(5)
    assert not isinstance(err.value, (StaleCacheError, MissingEntryError))
    with pytest.raises(CacheError):
        read_features(path)


def test_changed_mesh_is_stale_and_rebuilt(tmp_path, models):
    cache = make_cache(tmp_path)
    before = build(cache, models, 5)
    write_models(models, {5: (110.0, 50.0, 40.0)}, seed=3)  # the object's mesh (and info) changed
    mesh = model_path(models, 5)
    assert cache.status(5) == "ok"  # without a mesh path only the encoder is checked
    assert cache.status(5, mesh) == "stale_mesh"
    with pytest.raises(StaleCacheError) as err:
        cache.get(5, mesh)
    assert err.value.reason == "stale_mesh"
    info = read_models_info(models / "models_info.json")[5]
    entry, tag = cache.ensure(5, mesh, info)
    assert tag == "rebuilt:stale_mesh"
    assert entry.mesh_sha256 == mesh_sha256(mesh) != before.mesh_sha256
    assert entry.diameter_m == pytest.approx(info.diameter_m)
    assert cache.status(5, mesh) == "ok"
    assert_same(read_features(cache.path(5)), entry)


def test_changed_encoder_is_stale_and_rebuilt(tmp_path, models):
    build(make_cache(tmp_path, "enc-a"), models, 1)
    new = make_cache(tmp_path, "enc-b", scale=2.0)
    assert new.status(1) == "stale_encoder"
    with pytest.raises(StaleCacheError) as err:
        new.get(1)
    assert err.value.reason == "stale_encoder"
    info = read_models_info(models / "models_info.json")[1]
    entry, tag = new.ensure(1, model_path(models, 1), info)
    assert tag == "rebuilt:stale_encoder" and entry.encoder_sha256 == "enc-b"
    np.testing.assert_array_equal(entry.features, fake_encoder(2.0)(entry.points_norm[None], entry.colors[None])[0])


def test_other_sampling_seed_is_stale(tmp_path, models):
    build(make_cache(tmp_path, seed=0), models, 1)
    other = make_cache(tmp_path, seed=1)
    assert other.status(1) == "stale_params"
    with pytest.raises(StaleCacheError):
        other.get(1)


def test_changed_diameter_is_rebuilt(tmp_path, models):
    cache = make_cache(tmp_path)
    build(cache, models, 1)
    info = json.loads((models / "models_info.json").read_text())
    info["1"]["diameter"] *= 1.1
    (models / "models_info.json").write_text(json.dumps(info))
    new_info = read_models_info(models / "models_info.json")[1]
    entry, tag = cache.ensure(1, model_path(models, 1), new_info)
    assert tag == "rebuilt:stale_info" and entry.diameter_m == pytest.approx(new_info.diameter_m)


def test_ensure_returns_the_export_time_features(tmp_path, models):
    exported = {oid: build(make_cache(tmp_path), models, oid) for oid in SIZES_MM}  # "export"
    serving = make_cache(tmp_path)  # a fresh process with the same encoder
    infos = read_models_info(models / "models_info.json")
    for oid, e in exported.items():
        entry, tag = serving.ensure(oid, model_path(models, oid), infos[oid])
        assert tag == "ok"
        assert_same(entry, e)
    os.unlink(serving.path(5))  # lost entry: the rebuild is bit-identical (same seed, same encoder)
    entry, tag = serving.ensure(5, model_path(models, 5), infos[5])
    assert tag.startswith("rebuilt:")  # "corrupt": the unreadable path
    assert_same(entry, exported[5])


def test_crash_during_write_keeps_the_old_file(tmp_path, models, monkeypatch):
    cache = make_cache(tmp_path)
    old = build(cache, models, 1)
    path = cache.path(1)
    old_bytes = path.read_bytes()

    def crash(src, dst):
        raise OSError("simulated crash before the rename")

    monkeypatch.setattr(fileio.os, "replace", crash)
    changed = ObjectFeatures(**{**old.__dict__, "features": old.features + 1})
    with pytest.raises(OSError, match="simulated crash"):
        write_features(path, changed)
    with pytest.raises(OSError, match="simulated crash"):
        write_features(cache.path(2), changed)  # a new entry: nothing at all is left
    assert path.read_bytes() == old_bytes
    assert sorted(p.name for p in path.parent.iterdir()) == ["obj_000001.npz"]
    monkeypatch.undo()
    assert_same(read_features(path), old)


def test_written_files_are_world_readable(tmp_path, models):
    cache = make_cache(tmp_path)
    build(cache, models, 1)
    assert cache.path(1).stat().st_mode & 0o044 == 0o044


def test_mesh_hash_covers_the_texture(tmp_path):
    v, f = box_mesh_mm(10, 20, 30)
    uv = {"texture_u": (v[:, 0] > 0).astype(np.float32), "texture_v": (v[:, 1] > 0).astype(np.float32)}
    ply = tmp_path / "obj_000003.ply"
    write_raw_ply(ply, v, f, uv, texture_file="obj_000003.png")
    cv2.imwrite(str(tmp_path / "obj_000003.png"), np.zeros((4, 4, 3), np.uint8))
    h0 = mesh_sha256(ply)
    cv2.imwrite(str(tmp_path / "obj_000003.png"), np.full((4, 4, 3), 255, np.uint8))
    assert mesh_sha256(ply) != h0
    plain = tmp_path / "plain.ply"
    write_raw_ply(plain, v, f, {})
    assert mesh_sha256(plain) == artifacts.sha256_file(plain)


def test_bad_encoder_output_is_refused(tmp_path, models):
    cache = FeatureCache(tmp_path / "features", "x", lambda p, c: np.zeros((1, N - 1, 4), np.float32), N, 0)
    with pytest.raises(ValueError, match="encoder returned shape"):
        build(cache, models, 1)
    assert not cache.path(1).exists()


def test_an_entry_that_is_not_the_manifests_file_is_refused_or_rebuilt(tmp_path, models):
    """The manifest's sha256 of the exported file is checked last: an entry rewritten for another
    object (self-consistent checksum and all) or a zeroed hash is never served as ok."""
    cache = make_cache(tmp_path)
    build(cache, models, 1)
    built5 = build(cache, models, 5)
    exported = artifacts.sha256_file(cache.path(5))
    assert cache.status(5, expected_sha256=exported) == "ok"
    # object 1's entry rewritten as object 5 (obj_id, mesh hash and checksum made consistent)
    forged = replace(read_features(cache.path(1)), obj_id=5, mesh_sha256=built5.mesh_sha256)
    write_features(cache.path(5), forged)
    assert cache.status(5) == "ok"  # what the entry alone can tell
    assert cache.status(5, expected_sha256=exported) == "hash_mismatch"
    with pytest.raises(StaleCacheError) as err:
        cache.get(5, expected_sha256=exported)
    assert err.value.reason == "hash_mismatch"
    info = read_models_info(models / "models_info.json")[5]
    entry, tag = cache.ensure(5, model_path(models, 5), info, exported)
    assert tag == "rebuilt:hash_mismatch"
    assert_same(entry, built5)
    assert cache.status(5, expected_sha256="0" * 64) == "hash_mismatch"  # a zeroed hash
    assert cache.ensure(5, model_path(models, 5), info, "0" * 64)[1] == "rebuilt:hash_mismatch"


def test_a_read_only_features_dir_rebuilds_into_the_fallback_dir(tmp_path, models):
    """A stale entry in a folder that cannot be written (the image's /models/demo) is rebuilt into
    POSE_CACHE_DIR and served from memory; the fallback entry is never read back as trusted."""
    blocker = tmp_path / "ro"
    blocker.write_text("a file: nothing can be created below it, even by root")
    info = read_models_info(models / "models_info.json")[5]
    mesh = model_path(models, 5)
    no_fallback = FeatureCache(blocker / "features", "enc-a", fake_encoder(), N, 0)
    with pytest.raises(OSError):
        no_fallback.ensure(5, mesh, info)
    cache = FeatureCache(blocker / "features", "enc-a", fake_encoder(), N, 0, fallback_dir=tmp_path / "cache")
    entry, tag = cache.ensure(5, mesh, info)
    assert tag.startswith("rebuilt:")  # "corrupt": the unreadable path
    assert cache.rebuilt[5] == feature_path(tmp_path / "cache", 5) and cache.rebuilt[5].is_file()
    assert read_features(cache.rebuilt[5]).mesh_sha256 == mesh_sha256(mesh) == entry.mesh_sha256
    # the next process checks the export's own entry again (still missing): rebuilt again, not trusted
    again = FeatureCache(blocker / "features", "enc-a", fake_encoder(), N, 0, fallback_dir=tmp_path / "cache")
    assert again.status(5, mesh) != "ok"
    assert again.ensure(5, mesh, info)[1] == tag
