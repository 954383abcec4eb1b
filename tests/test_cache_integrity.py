"""Cache entries are verified by checksum: a truncated, bit-flipped or foreign entry is removed and
rebuilt, and the result equals the one computed from scratch."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from app.cli import main
from rainfall_core.cachefile import load_arrays, store_arrays
from rainfall_core.problem import load_problem


def _flip(path: Path, at: float) -> None:
    data = bytearray(path.read_bytes())
    data[int(len(data) * at)] ^= 0x10
    path.write_bytes(bytes(data))


DAMAGE = {
    "truncated": lambda p: p.write_bytes(p.read_bytes()[: len(p.read_bytes()) // 2]),
    "bit flip in the data": lambda p: _flip(p, 0.6),
    "bit flip in an array header": lambda p: _flip(p, 0.01),
    "empty": lambda p: p.write_bytes(b""),
    "not a zip": lambda p: p.write_bytes(b"\x93NUMPY" + bytes(200)),
}


@pytest.mark.parametrize("damage", list(DAMAGE))
def test_a_damaged_array_entry_is_removed_and_reported_missing(tmp_path, damage):
    path = tmp_path / "entry.npz"
    arrays = {"t_s": np.linspace(0, 1, 500), "values": np.arange(1000.0).reshape(500, 2)}
    assert store_arrays(path, arrays)
    got = load_arrays(path, ("t_s", "values"))
    assert got is not None and all(np.array_equal(got[k], arrays[k]) for k in arrays)
    DAMAGE[damage](path)
    assert load_arrays(path, ("t_s", "values")) is None
    assert not path.exists()


def test_an_entry_without_a_checksum_is_not_trusted(tmp_path):
    path = tmp_path / "old.npz"
    np.savez(path, t_s=np.zeros(3))
    assert load_arrays(path, ("t_s",)) is None and not path.exists()


def test_features_rebuild_damaged_frame_cache_entries(sim_session_dir, tmp_path, monkeypatch, capsys):
    cache = tmp_path / "cache"
    monkeypatch.setenv("LIDAR_RAINFALL_CACHE", str(cache))
    args = ["features", str(sim_session_dir), "--quiet", "--workers", "1"]
    assert main([*args, "--out", str(tmp_path / "first.npz")]) == 0
    entries = sorted((cache / "frames").glob("*.npz"))
    assert entries
    reference = load_problem(tmp_path / "first.npz")
    for i, damage in enumerate(["truncated", "bit flip in the data"]):
        for entry in entries:
            DAMAGE[damage](entry)
        out = tmp_path / f"again{i}.npz"
        code = main([*args, "--out", str(out)])
        err = capsys.readouterr().err
        assert code == 0, err
        again = load_problem(out)
        assert np.array_equal(again.X_train, reference.X_train) and np.array_equal(again.y_val, reference.y_val)
        for entry in entries:  # rebuilt, and intact again
            assert load_arrays(entry, ("t_s", "values", "n_points")) is not None


def test_a_damaged_mst_table_is_computed_again(tmp_path):
    from rainfall_core.features.normalizer import MstNormalizer, _memory
    from rainfall_core.preprocess.crop import CropBox

    box = CropBox(size_m=7.0)
    first = MstNormalizer.for_box(box, cache_dir=tmp_path)
    (path,) = (tmp_path / "mst-normalizer").glob("*.json")
    text = path.read_text()
    i = text.index('"mean_m": [') + len('"mean_m": [') + 2
    digit = text[i]
    assert digit.isdigit()
    path.write_text(text[:i] + str((int(digit) + 1) % 10) + text[i + 1:])  # still valid JSON, wrong value
    _memory.clear()
    again = MstNormalizer.for_box(box, cache_dir=tmp_path)
    assert np.array_equal(again.mean_m, first.mean_m)
