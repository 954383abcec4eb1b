"""Each concrete malformed-file case of issue 15: a project error naming the file, never a
library exception, a huge allocation or a wrong result."""

from __future__ import annotations

import io
import struct
import zipfile
from pathlib import Path

import numpy as np
import pytest

from rainfall_core.arrayfile import MAX_ARRAY_BYTES
from rainfall_core.config import MAX_TOML_DEPTH, load_toml
from rainfall_core.errors import ConfigError, DataError, ModelFileError, RainfallError
from rainfall_core.io.disdrometer import read_disdrometer_csv
from rainfall_core.io.session import load_session
from rainfall_core.model import MixtureOfExperts, load_model, save_model
from rainfall_core.preprocess.noise import load_map_cloud
from rainfall_core.problem import load_problem, make_problem, save_problem

NAMES = ("mean_count", "std_count")


def _arrays(**override):
    arrays = {"X_train": np.arange(8.0).reshape(4, 2), "y_train": np.array([1.0, 2.0, 3.0, 4.0]),
              "X_val": np.zeros((1, 2)), "y_val": np.array([5.0]), "feature_names": np.array(NAMES)}
    arrays.update(override)
    return arrays


def _npz(path: Path, **override) -> Path:
    np.savez(path, **_arrays(**override))
    return path


def _npy_bytes(header: dict, data: bytes = b"") -> bytes:
    """A .npy entry: magic, the given header (shape, dtype) and ``data``, which may not match it."""
    buf = io.BytesIO()
    np.lib.format.write_array_header_1_0(buf, header)
    return buf.getvalue() + data


def _bomb(path: Path, shape=(10**6, 10**6), dtype="<f8") -> Path:
    """An npz whose X_train header declares 10^12 float64 (8 TB) over a few bytes of data."""
    header = {"descr": dtype, "fortran_order": False, "shape": shape}
    with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED) as zf:
        for name, arr in _arrays().items():
            if name == "X_train":
                zf.writestr("X_train.npy", _npy_bytes(header, b"\0" * 64))
            else:
                b = io.BytesIO()
                np.save(b, arr)
                zf.writestr(f"{name}.npy", b.getvalue())
    return path


# ------------------------------------------------------------------------------- problem files


def test_valid_npz_loads_and_metadata_round_trips(tmp_path):
    p = make_problem(np.arange(8.0).reshape(4, 2), [1, 2, 3, 4], np.zeros((0, 2)), [], NAMES,
                     metadata={"partial": {"lost_messages": 3}})
    save_problem(p, tmp_path / "p.npz")
    q = load_problem(tmp_path / "p.npz")
    assert np.array_equal(q.X_train, p.X_train) and np.array_equal(q.y_train, p.y_train)
    assert q.feature_names == NAMES and q.metadata == {"partial": {"lost_messages": 3}}


def test_decompression_bomb_header_is_rejected_before_allocating(tmp_path):
    path = _bomb(tmp_path / "bomb.npz")
    with pytest.raises(DataError, match=r"X_train.*declares shape \(1000000, 1000000\).*8000000000000 bytes"):
        load_problem(path)
    # a header within the bound but larger than the data: rejected the same way
    with pytest.raises(DataError, match="declares shape"):
        load_problem(_bomb(tmp_path / "b2.npz", shape=(1000, 2)))


def test_forged_zip_sizes_are_rejected(tmp_path):
    path = _npz(tmp_path / "p.npz")
    data = bytearray(path.read_bytes())
    # the central directory entry of the first member: its uncompressed size (offset 24) set to 2^32-2
    cd = data.find(b"PK\x01\x02")
    data[cd + 24:cd + 28] = struct.pack("<I", 2**32 - 2)
    path.write_bytes(bytes(data))
    with pytest.raises(DataError, match="more than compression allows|bytes from"):
        load_problem(path)
    assert MAX_ARRAY_BYTES < 2**32 - 2


def test_bare_npy_renamed_npz(tmp_path):
    path = tmp_path / "p.npz"
    with path.open("wb") as fh:
        np.save(fh, np.zeros((3, 2)))
    with pytest.raises(DataError, match="single .npy array, not an .npz archive"):
        load_problem(path)


def test_corrupt_deflate_stream(tmp_path):
    path = tmp_path / "p.npz"
    save_problem(make_problem(np.random.default_rng(0).random((200, 2)), np.ones(200), np.zeros((0, 2)), [],
                              NAMES), path)
    data = bytearray(path.read_bytes())
    start = data.find(b"X_train.npy") + len("X_train.npy") + 20  # inside the member's compressed data
    for k in range(8):
        data[start + k] ^= 0x55
    path.write_bytes(bytes(data))
    with pytest.raises(DataError, match="corrupt"):
        load_problem(path)


def test_unsupported_zip_version_and_method(tmp_path):
    path = _npz(tmp_path / "p.npz")
    data = bytearray(path.read_bytes())
    cd = data.find(b"PK\x01\x02")
    data[cd + 6:cd + 8] = struct.pack("<H", 99)  # "version needed to extract" 9.9
    path.write_bytes(bytes(data))
    with pytest.raises(DataError, match="unsupported zip feature|zip file version"):
        load_problem(path)
    path2 = _npz(tmp_path / "q.npz")
    data = bytearray(path2.read_bytes())
    cd = data.find(b"PK\x01\x02")
    data[cd + 10:cd + 12] = struct.pack("<H", 14)  # LZMA, which numpy never writes
    path2.write_bytes(bytes(data))
    with pytest.raises(DataError, match="compression method 14"):
        load_problem(path2)


@pytest.mark.parametrize("override,message", [
    ({"t_train": np.array(5.0)}, r"t_train has 0 dimension"),
    ({"t_train": np.array(["a", "b", "c", "d"])}, r"t_train has dtype <U1, expected numbers"),
    ({"X_train": np.zeros(4, dtype=[("a", "f8"), ("b", "f8")])}, "structured dtype"),
    ({"y_train": np.array(["1", "2", "3", "4"])}, "y_train has dtype <U1, expected numbers"),
    ({"feature_names": np.array([1.0, 2.0])}, "feature_names has dtype float64, expected strings"),
    ({"X_train": np.array([1 + 2j] * 8).reshape(4, 2)}, "dtype complex128"),
    ({"X_train": np.array(["2000-01-01"] * 8, dtype="M8[D]").reshape(4, 2)}, "dtype datetime64"),
    ({"source_train": np.array(5)}, "source_train has dtype"),
])
def test_wrong_dtypes_and_dimensions_are_named(tmp_path, override, message):
    with pytest.raises(DataError, match=message):
        load_problem(_npz(tmp_path / "p.npz", **override))


def test_object_arrays_are_refused_without_unpickling(tmp_path):
    path = tmp_path / "p.npz"
    np.savez(path, **_arrays(X_train=np.array([[{"a": 1}, None]] * 4, dtype=object)))
    with pytest.raises(DataError, match="Python objects.*no pickle"):
        load_problem(path)


def test_entries_that_are_not_arrays(tmp_path):
    path = _npz(tmp_path / "p.npz")
    with zipfile.ZipFile(path, "a") as zf:
        zf.writestr("readme.txt", "hello")
    with pytest.raises(DataError, match="readme.txt' is not a numpy array"):
        load_problem(path)


# ------------------------------------------------------------------------------- model files


@pytest.fixture(scope="module")
def model_path(tmp_path_factory):
    rng = np.random.default_rng(1)
    y = rng.gamma(1.5, 15.0, 200)
    X = np.column_stack([np.log1p(y) + rng.normal(0, 0.1, 200), rng.normal(size=200)])
    path = tmp_path_factory.mktemp("model") / "m.npz"
    save_model(MixtureOfExperts(1, degree=1, seed=0).fit(X, y, feature_names=["a", "b"]), path)
    return path


def test_model_loader_rejects_bare_npy_and_bombs(model_path, tmp_path):
    npy = tmp_path / "m.npz"
    with npy.open("wb") as fh:
        np.save(fh, np.zeros(10, dtype=np.uint8))
    with pytest.raises(ModelFileError, match="single .npy array"):
        load_model(npy)
    bomb = tmp_path / "bomb.npz"
    with zipfile.ZipFile(model_path) as src, zipfile.ZipFile(bomb, "w", zipfile.ZIP_DEFLATED) as dst:
        for info in src.infolist():
            dst.writestr(info.filename, src.read(info))
        dst.writestr("gate9.model.cov.npy", _npy_bytes({"descr": "<f8", "fortran_order": False,
                                                         "shape": (10**12,)}, b"\0" * 8))
    with pytest.raises(ModelFileError, match="declares shape"):
        load_model(bomb)
    assert load_model(model_path).depth == 1  # the intact file still loads


def test_model_entries_must_be_numbers(model_path, tmp_path):
    bad = tmp_path / "s.npz"
    with zipfile.ZipFile(model_path) as src, zipfile.ZipFile(bad, "w") as dst:
        for info in src.infolist():
            dst.writestr(info.filename, src.read(info))
        b = io.BytesIO()
        np.save(b, np.array(["x", "y"]))
        dst.writestr("extra.npy", b.getvalue())
    with pytest.raises(ModelFileError, match="entry 'extra' is <U1, expected numbers"):
        load_model(bad)


def test_map_cloud_npy_is_checked_before_allocating(tmp_path):
    bomb = tmp_path / "map.npy"
    bomb.write_bytes(_npy_bytes({"descr": "<f8", "fortran_order": False, "shape": (10**12, 3)}, b"\0" * 48))
    with pytest.raises(DataError, match=r"map.npy: not a readable map cloud: .*declares shape \(1000000000000, 3\)"):
        load_map_cloud(bomb)
    np.save(tmp_path / "s.npy", np.array([["a", "b", "c"]]))
    with pytest.raises(DataError, match="dtype <U1, expected numbers"):
        load_map_cloud(tmp_path / "s.npy")
    xyz = np.zeros(2, dtype=[("x", "f4"), ("y", "f4"), ("z", "f4"), ("i", "u1")])
    xyz["z"] = [1.0, 2.0]
    np.save(tmp_path / "ok.npy", xyz)
    assert load_map_cloud(tmp_path / "ok.npy").tolist() == [[0.0, 0.0, 1.0], [0.0, 0.0, 2.0]]


# --------------------------------------------------------------------------- disdrometer CSV


@pytest.mark.parametrize("body,line,message", [
    ("time,rain_rate_mmh,quality\n1,2,ok\n2,3\n", 3, r"2 field\(s\), the header has 3"),
    ("time,rain_rate_mmh\n1,2\n2,3,4\n", 3, r"3 field\(s\), the header has 2"),
    # a short row used to shift the next value into the rate column
    ("quality,time,rain_rate_mmh\nok,1,2\n2,3\n", 3, r"2 field\(s\)"),
    ("time,rain_rate_mmh\n1,2\n\"2,3\n", 3, "malformed CSV line"),
    ("time,rain_rate_mmh\n1,\"2\"x\n", 2, "malformed CSV line"),
    ("time,rain_rate_mmh\n1,2\n2," + "9" * (130 * 1024) + "\n", 3, "(malformed CSV line|field of)"),
], ids=["short-row", "long-row", "short-row-shifts", "unterminated-quote", "bad-quote", "huge-field"])
def test_disdrometer_rows_of_the_wrong_width_and_malformed_lines(tmp_path, body, line, message):
    path = tmp_path / "d.csv"
    path.write_text(body)
    with pytest.raises(DataError, match=rf"d.csv:{line}: {message}"):
        read_disdrometer_csv(path)


def test_disdrometer_quoted_delimiter_is_still_fine(tmp_path):
    path = tmp_path / "d.csv"
    path.write_text('time,rain_rate_mmh,note\n1,2,"a, b"\n2,3,c\n')
    t, r = read_disdrometer_csv(path)
    assert t.tolist() == [1.0, 2.0] and r.tolist() == [2.0, 3.0]


# ---------------------------------------------------------------------------------- TOML, session


def test_deeply_nested_toml_is_a_config_error(tmp_path):
    deep = tmp_path / "deep.toml"
    deep.write_text("a = " + "[" * 50_000 + "]" * 50_000 + "\n")
    with pytest.raises(ConfigError, match="nested too deeply"):
        load_toml(deep)
    mid = tmp_path / "mid.toml"
    mid.write_text("a = " + "[" * (MAX_TOML_DEPTH + 1) + "1" + "]" * (MAX_TOML_DEPTH + 1) + "\n")
    with pytest.raises(ConfigError, match=r"key 'a\[0\].*' is nested 33 levels deep"):
        load_toml(mid)
    big = tmp_path / "big.toml"
    big.write_text("# " + "x" * (17 * 1024 * 1024) + "\n")
    with pytest.raises(ConfigError, match="too large"):
        load_toml(big)
    ok = tmp_path / "ok.toml"
    ok.write_text("[a.b.c]\nd = [[1, 2], [3]]\n")
    assert load_toml(ok) == {"a": {"b": {"c": {"d": [[1, 2], [3]]}}}}


MANIFEST = """format = "lidar-rainfall-session"
version = 1
frame_rate_hz = 10.0
[topics]
cloud = "/points"
[disdrometer]
csv = {csv}
[[recordings]]
name = "r"
bag = {bag}
[[segments]]
recording = "r"
start_s = 0.0
end_s = 10.0
"""


@pytest.mark.parametrize("csv,bag,message", [
    ('"d\\u0000.csv"', '"bag"', "csv"),
    ('"d.csv"', '"' + "b" * 5000 + '"', "bag"),
    ('"d.csv"', '"ba\\u0000g"', "bag"),
], ids=["nul-in-csv", "long-bag-name", "nul-in-bag"])
def test_session_manifest_with_impossible_paths(tmp_path, csv, bag, message):
    (tmp_path / "d.csv").write_text("time,rain_rate_mmh\n1,2\n")
    (tmp_path / "bag").mkdir()
    (tmp_path / "session.toml").write_text(MANIFEST.format(csv=csv, bag=bag))
    with pytest.raises(ConfigError, match=message):
        load_session(tmp_path)


def test_every_error_above_is_a_rainfall_error():
    assert issubclass(DataError, RainfallError) and issubclass(ModelFileError, RainfallError)
    assert issubclass(ConfigError, RainfallError)
