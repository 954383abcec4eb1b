"""Model file: exact round trip; truncated, tampered and wrong-version files fail clearly."""

from __future__ import annotations

import json
import zipfile

import numpy as np
import pytest

from rainfall_core.errors import ModelFileError
from rainfall_core.model import MixtureOfExperts, load_model, read_model_metadata, save_model

FIELDS = ("gate_probs", "expert_weights", "expert_means", "expert_stds", "prediction", "error_prob", "mean", "std",
          "window_lo", "window_hi", "candidates", "candidate_mass", "candidate_valid")


def _data(rng, n=300):
    y = rng.gamma(1.5, 15.0, n)
    X = np.column_stack([np.log1p(y) + rng.normal(0, 0.1, n), rng.normal(size=n), y ** 0.5 + rng.normal(0, 0.3, n)])
    return X, y


@pytest.fixture(scope="module")
def fitted():
    X, y = _data(np.random.default_rng(7))
    return MixtureOfExperts(2, degree=2, seed=5).fit(X, y, feature_names=["count", "intensity", "mst"]), X


def test_round_trip_is_exact(fitted, tmp_path):
    model, X = fitted
    path = tmp_path / "model.npz"
    save_model(model, path, extra={"problem": "p.npz"})
    loaded = load_model(path)
    a, b = model.posterior(X), loaded.posterior(X)
    for f in FIELDS:
        assert np.array_equal(getattr(a, f), getattr(b, f)), f
    assert loaded.settings() == model.settings()
    assert loaded.feature_names_ == ("count", "intensity", "mst")
    assert loaded.thresholds_ == (20.0, 10.0, 40.0)
    for ga, gb in zip(model.gates_, loaded.gates_):
        assert np.array_equal(ga.basis.x_mean, gb.basis.x_mean) and np.array_equal(ga.model.cov, gb.model.cov)
    meta = read_model_metadata(path)
    assert meta["extra"] == {"problem": "p.npz"}
    assert meta["training_metrics"]["n_train"] == 300
    assert meta["version"] == 1 and meta["settings"]["depth"] == 2


def test_round_trip_with_dead_nodes(rng, tmp_path):
    y = rng.uniform(0.5, 15, 100)
    X = np.column_stack([y + rng.normal(0, 0.3, 100), rng.normal(size=100)])
    model = MixtureOfExperts(2).fit(X, y)
    save_model(model, tmp_path / "m.npz")
    loaded = load_model(tmp_path / "m.npz")
    assert loaded.expert_alive_.tolist() == [True, True, False, False]
    assert np.array_equal(model.posterior(X).prediction, loaded.posterior(X).prediction)
    assert np.isinf(loaded.gates_[2].range[1])


def test_file_is_loadable_without_pickle(fitted, tmp_path):
    save_model(fitted[0], tmp_path / "m.npz")
    with np.load(tmp_path / "m.npz", allow_pickle=False) as data:
        header = json.loads(bytes(data["header"]).decode())
    assert header["format"] == "lidar-rainfall-model" and header["checksum"].startswith("sha256:")


def test_truncated_file(fitted, tmp_path):
    path = tmp_path / "m.npz"
    save_model(fitted[0], path)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(ModelFileError, match="truncated"):
        load_model(path)


def test_flipped_byte_is_detected(fitted, tmp_path):
    path = tmp_path / "m.npz"
    save_model(fitted[0], path)
    data = bytearray(path.read_bytes())
    i = data.find(b"gate0.model.mean") + 400  # inside that member's data
    data[i] ^= 0xFF
    path.write_bytes(bytes(data))
    with pytest.raises(ModelFileError, match="corrupted|checksum|truncated"):
        load_model(path)


def _rewrite(src, dst, *, header_edit=None, array_edit=None):
    with np.load(src, allow_pickle=False) as data:
        arrays = {k: data[k] for k in data.files}
    header = json.loads(bytes(arrays.pop("header")).decode())
    if header_edit:
        header_edit(header)
    if array_edit:
        array_edit(arrays)
    blob = np.frombuffer(json.dumps(header).encode(), dtype=np.uint8)
    with open(dst, "wb") as fh:
        np.savez(fh, header=blob, **arrays)


def test_tampered_array_fails_the_checksum(fitted, tmp_path):
    save_model(fitted[0], tmp_path / "m.npz")

    def edit(arrays):
        arrays["expert1.model.mean"] = arrays["expert1.model.mean"] + 1e-9

    _rewrite(tmp_path / "m.npz", tmp_path / "t.npz", array_edit=edit)
    with pytest.raises(ModelFileError, match="checksum mismatch"):
        load_model(tmp_path / "t.npz")


def test_tampered_header_fails_the_checksum(fitted, tmp_path):
    save_model(fitted[0], tmp_path / "m.npz")
    _rewrite(tmp_path / "m.npz", tmp_path / "t.npz",
             header_edit=lambda h: h["settings"].update(thresholds=[25.0, 10.0, 40.0]))
    with pytest.raises(ModelFileError, match="checksum mismatch"):
        load_model(tmp_path / "t.npz")


def test_wrong_version(fitted, tmp_path):
    save_model(fitted[0], tmp_path / "m.npz")
    _rewrite(tmp_path / "m.npz", tmp_path / "v.npz", header_edit=lambda h: h.update(version=99))
    with pytest.raises(ModelFileError, match="unsupported model file version 99"):
        load_model(tmp_path / "v.npz")


def test_other_files_are_not_model_files(tmp_path):
    (tmp_path / "text.npz").write_text("hello")
    with pytest.raises(ModelFileError, match="not a model file"):
        load_model(tmp_path / "text.npz")
    np.savez(tmp_path / "plain.npz", a=np.zeros(3))
    with pytest.raises(ModelFileError, match="no 'header'"):
        load_model(tmp_path / "plain.npz")
    np.savez(tmp_path / "pickled.npz", header=np.array([{"a": 1}], dtype=object))
    with pytest.raises(ModelFileError):
        load_model(tmp_path / "pickled.npz")
    with pytest.raises(ModelFileError, match="not found"):
        load_model(tmp_path / "missing.npz")
    with zipfile.ZipFile(tmp_path / "json.npz", "w") as zf:
        zf.writestr("header.npy", b"not an npy")
    with pytest.raises(ModelFileError):
        load_model(tmp_path / "json.npz")


def test_untrained_model_is_not_saved(tmp_path):
    with pytest.raises(ModelFileError, match="untrained"):
        save_model(MixtureOfExperts(1), tmp_path / "m.npz")
    assert not (tmp_path / "m.npz").exists()
