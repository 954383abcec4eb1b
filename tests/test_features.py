"""Per-frame features and the MST normalizer (uniform ~1, clustered < 1, pushed to the faces > 1)."""

from __future__ import annotations

import json

import numpy as np
import pytest

import rainfall_core.features.normalizer as normalizer_mod
from rainfall_core.errors import ConfigError
from rainfall_core.features import FRAME_FEATURES, MstNormalizer, check_feature_names, emst_length, frame_features
from rainfall_core.preprocess import CropBox

BOX = CropBox(10.0)


def cloud(xyz: np.ndarray, intensity: np.ndarray | None = None) -> np.ndarray:
    out = np.zeros(len(xyz), dtype=[("x", "f8"), ("y", "f8"), ("z", "f8"), ("intensity", "f4")])
    out["x"], out["y"], out["z"] = np.asarray(xyz).T
    out["intensity"] = 0 if intensity is None else intensity
    return out


def uniform(rng, n, box=BOX):
    return rng.uniform(box.lower, box.upper, (n, 3))


def test_paper_features_by_hand(rng):
    xyz = uniform(rng, 300)
    inten = rng.uniform(0, 50, 300).astype(np.float32)
    norm = MstNormalizer.for_box(BOX)
    f = frame_features(cloud(xyz, inten), BOX, norm, FRAME_FEATURES)
    assert f[0] == 300
    assert f[1] == pytest.approx(float(np.mean(inten.astype(np.float64))))
    assert f[2] == pytest.approx(float(np.mean(np.linalg.norm(xyz, axis=1))))
    assert f[3] == pytest.approx(emst_length(xyz) / norm.expected_length_m(300))


def test_extra_features_by_name(rng):
    xyz = uniform(rng, 50)
    inten = rng.uniform(0, 50, 50).astype(np.float32)
    f = frame_features(cloud(xyz, inten), BOX, None, ("median_intensity", "mst_mean_edge", "mst_length", "height"))
    assert f[0] == pytest.approx(float(np.median(inten)))
    assert f[1] == pytest.approx(emst_length(xyz) / 49)
    assert f[2] == pytest.approx(emst_length(xyz))
    assert f[3] == pytest.approx(xyz[:, 2].mean())
    with pytest.raises(ConfigError, match=r"unknown per-frame feature\(s\) brightness \(known: count"):
        check_feature_names(["count", "brightness"])
    with pytest.raises(ConfigError, match="listed twice"):
        check_feature_names(["count", "count"])


def test_frames_with_fewer_than_two_points_get_the_documented_values():
    names = FRAME_FEATURES + ("median_intensity", "std_intensity", "mst_mean_edge")
    empty = frame_features(cloud(np.zeros((0, 3))), BOX, None, names)
    np.testing.assert_array_equal(empty, np.zeros(len(names)))
    one = frame_features(cloud(np.array([[3.0, 4.0, 0.0]]), np.array([7.0])), BOX, None, names)
    np.testing.assert_array_equal(one, [1, 7, 5, 0, 7, 0, 0])


def test_normalized_length_is_about_one_for_uniform_clouds(rng):
    norm = MstNormalizer.for_box(BOX)
    for n in (30, 200, 524, 2093):
        vals = [norm.normalize(emst_length(uniform(rng, n)), n) for _ in range(3)]
        assert np.mean(vals) == pytest.approx(1.0, abs=0.05 if n < 100 else 0.02)


def test_clustered_below_one_and_pushed_to_the_box_edges_above_one(rng):
    norm = MstNormalizer.for_box(BOX)
    n = 500
    centres = uniform(rng, 5)
    clustered = np.clip(centres[rng.integers(0, 5, n)] + rng.normal(0, 0.3, (n, 3)), BOX.lower, BOX.upper)
    assert norm.normalize(emst_length(clustered), n) < 0.5
    # The 8 corners of the box: as far apart as 8 points in the box can be.
    lo, hi = BOX.lower, BOX.upper
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
    assert norm.normalize(emst_length(corners), 8) > 2.0
    # A sparse frame (tens of points, as at low rain rates) whose points sit on the box's faces.
    vals = []
    for _ in range(10):
        m = 30
        faces = uniform(rng, m)
        axis, side = rng.integers(0, 3, m), rng.integers(0, 2, m)
        faces[np.arange(m), axis] = np.where(side == 1, hi[axis], lo[axis])
        vals.append(norm.normalize(emst_length(faces), m))
    assert np.mean(vals) > 1.08


def test_interpolation_and_extrapolation_follow_the_power_law():
    norm = MstNormalizer.for_box(BOX)
    c, m = norm.counts, norm.mean_m
    assert np.all(np.diff(c) > 0) and c[0] == 2 and c[-1] == normalizer_mod.MAX_COUNT
    assert np.allclose(np.diff(np.log(c)).std() / np.diff(np.log(c)).mean(), 0, atol=0.15)  # log-spaced
    assert norm.expected_length_m(int(c[5])) == pytest.approx(m[5])
    mid = np.sqrt(c[10] * c[11])
    assert norm.expected_length_m(mid) == pytest.approx(np.sqrt(m[10] * m[11]), rel=1e-9)
    big = 4 * c[-1]
    slope = np.log(m[-1] / m[-2]) / np.log(c[-1] / c[-2])
    assert norm.expected_length_m(big) == pytest.approx(m[-1] * 4 ** slope, rel=1e-9)
    assert 0.6 < slope < 0.72  # EMST of uniform 3-D points grows like n^(2/3)
    assert norm.expected_length_m(1) == 0 and norm.expected_length_m(0) == 0


def test_table_is_cached_on_disk_and_not_recomputed(monkeypatch, tmp_path):
    box = CropBox(3.0, z_min_m=0.0, z_max_m=1.0)
    calls = []
    real = normalizer_mod.compute_table

    def small_table(b, **kw):
        calls.append(b)
        return real(b, counts=np.array([2, 4, 8, 16, 32]))

    monkeypatch.setattr(normalizer_mod, "compute_table", small_table)
    first = MstNormalizer.for_box(box, cache_dir=tmp_path)
    path = tmp_path / "mst-normalizer" / f"v{normalizer_mod.TABLE_VERSION}_{box.key}.json"
    data = json.loads(path.read_text())
    assert data["counts"] == [2, 4, 8, 16, 32] and data["size_m"] == 3.0
    normalizer_mod._memory.clear()  # a new process: reads the file, does not recompute
    second = MstNormalizer.for_box(box, cache_dir=tmp_path)
    assert len(calls) == 1
    np.testing.assert_array_equal(first.mean_m, second.mean_m)
    # Same seed, same table: a recomputation reproduces it exactly.
    again = real(box, counts=np.array([2, 4, 8, 16, 32]))
    np.testing.assert_array_equal(again.mean_m, first.mean_m)
    # A corrupt cache file is recomputed, not trusted.
    path.write_text("{not json")
    normalizer_mod._memory.clear()
    MstNormalizer.for_box(box, cache_dir=tmp_path)
    assert len(calls) == 2
