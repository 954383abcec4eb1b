"""Reading ``.npz`` files that users exchange (problem files, model files): bounded and typed.

``np.load`` trusts the file: an entry's ``.npy`` header may declare 10^12 elements and numpy
allocates them before it notices the data is not there; a bare ``.npy`` renamed ``.npz`` comes
back as an array instead of an archive; a corrupt deflate stream, an unsupported zip version or
compression method, a structured or string dtype each surface as a different library exception.
:func:`read_npz` reads the archive itself and checks, for every entry and before allocating
anything, the zip's declared sizes against the archive's size and :data:`MAX_ARRAY_BYTES`, and
the ``.npy`` header's shape x item size against the bytes the entry really holds. Every failure
is one project error (the caller's :class:`~rainfall_core.errors.RainfallError` subclass) naming
the file and the entry. No pickle, ever.
"""

from __future__ import annotations

import math
import zipfile
import zlib
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from rainfall_core.errors import DataError, RainfallError

#: Largest array (uncompressed bytes) any exchanged file may hold: 2 GiB, far above a real
#: problem (10^6 windows x 16 features = 128 MB) or model file (kilobytes).
MAX_ARRAY_BYTES = 2 * 1024**3
#: Largest sum over the entries of one file (uncompressed).
MAX_TOTAL_BYTES = 4 * 1024**3
#: Most entries one file may hold.
MAX_ENTRIES = 4096
#: Deflate cannot expand data more than ~1032:1; an entry that claims more is forged.
MAX_DEFLATE_RATIO = 1100
#: Bound on the ``.npy`` header (numpy's own default limit).
MAX_HEADER_BYTES = 10_000
#: dtype kinds accepted at all: bool, integers, floats, unicode strings. Callers narrow per array.
ALLOWED_KINDS = "biufU"

_NPY_MAGIC = b"\x93NUMPY"
_ZIP_MAGICS = (b"PK\x03\x04", b"PK\x05\x06")


def read_npz(path: str | Path, *, fail: str, error: type[RainfallError] = DataError,
             max_total_bytes: int = MAX_TOTAL_BYTES) -> dict[str, np.ndarray]:
    """All arrays of the ``.npz`` archive ``path`` (entry name without ``.npy`` -> array).

    Args:
        path: the archive.
        fail: the start of every message, e.g. ``"not a readable .npz problem file"``.
        error: the exception raised (a :class:`RainfallError` subclass).
        max_total_bytes: bound on the sum of the arrays' sizes.

    Raises:
        ``error`` naming the file (and entry) for anything but a well-formed archive of plain
        numeric or string arrays within the bounds.
    """
    path = Path(path)

    def bad(reason: str) -> RainfallError:
        return error(f"{path}: {fail}: {reason}")

    try:
        file_size = path.stat().st_size
        with path.open("rb") as fh:
            magic = fh.read(6)
    except OSError as exc:
        raise bad(f"cannot read it ({exc.strerror or exc})") from None
    if magic.startswith(_NPY_MAGIC):
        raise bad("it is a single .npy array, not an .npz archive (renamed?)")
    if not magic.startswith(_ZIP_MAGICS):
        raise bad("not a zip archive")
    try:
        with zipfile.ZipFile(path) as zf:
            infos = zf.infolist()
            if len(infos) > MAX_ENTRIES:
                raise bad(f"{len(infos)} entries (at most {MAX_ENTRIES})")
            _check_sizes(infos, file_size, max_total_bytes, bad)
            out: dict[str, np.ndarray] = {}
            for info in infos:
                name = info.filename[:-4]
                if name in out:
                    raise bad(f"entry '{info.filename}' appears twice")
                out[name] = _read_entry(zf, info, bad)
            return out
    except RainfallError:
        raise
    except zipfile.BadZipFile as exc:
        text = str(exc)
        if "CRC" in text:
            raise bad(f"corrupted (zip CRC check failed: {text})") from None
        raise bad(f"truncated or corrupt zip archive ({text})") from None
    except NotImplementedError as exc:  # zip version, compression method, encryption
        raise bad(f"unsupported zip feature ({exc})") from None
    except (zlib.error, EOFError) as exc:
        raise bad(f"corrupted compressed data ({exc or type(exc).__name__})") from None
    except (OSError, ValueError, RuntimeError, OverflowError) as exc:
        raise bad(f"{type(exc).__name__}: {exc}") from None


def _check_sizes(infos: list[zipfile.ZipInfo], file_size: int, max_total: int, bad) -> None:
    """Declared sizes, before reading anything: each entry a ``.npy``, stored or deflated, no
    larger than the bounds allow and no more compressed than deflate can be."""
    total = 0
    for info in infos:
        if not info.filename.endswith(".npy"):
            raise bad(f"entry '{info.filename}' is not a numpy array (.npy)")
        if info.flag_bits & 0x1:
            raise bad(f"entry '{info.filename}' is encrypted")
        if info.compress_type not in (zipfile.ZIP_STORED, zipfile.ZIP_DEFLATED):
            raise bad(f"entry '{info.filename}' uses unsupported compression method {info.compress_type}")
        if info.compress_size > file_size:
            raise bad(f"entry '{info.filename}' claims {info.compress_size} compressed bytes, the file has "
                      f"{file_size} (truncated or forged)")
        limit = info.compress_size if info.compress_type == zipfile.ZIP_STORED else \
            MAX_DEFLATE_RATIO * max(info.compress_size, 1)
        if info.file_size > limit:
            raise bad(f"entry '{info.filename}' claims {info.file_size} bytes from {info.compress_size} "
                      "compressed (more than compression allows: forged sizes or a decompression bomb)")
        if info.file_size > MAX_ARRAY_BYTES:
            raise bad(f"entry '{info.filename}' is {info.file_size} bytes (at most {MAX_ARRAY_BYTES})")
        total += info.file_size
        if total > max_total:
            raise bad(f"the arrays add up to more than {max_total} bytes")


def read_npy(path: str | Path, *, fail: str, error: type[RainfallError] = DataError,
             allow_structured: bool = False) -> np.ndarray:
    """The array of a ``.npy`` file, with the checks of :func:`read_npz` (header shape x item
    size must equal the bytes the file holds, at most :data:`MAX_ARRAY_BYTES`, no objects).
    ``allow_structured``: accept a structured dtype of plain numeric fields (e.g. x/y/z)."""
    path = Path(path)

    def bad(reason: str) -> RainfallError:
        return error(f"{path}: {fail}: {reason}")

    try:
        size = path.stat().st_size
        if size > MAX_ARRAY_BYTES + MAX_HEADER_BYTES:
            raise bad(f"{size} bytes (at most {MAX_ARRAY_BYTES})")
        with path.open("rb") as fp:
            return _read_array(fp, size, path.name, bad, allow_structured)
    except RainfallError:
        raise
    except (OSError, ValueError, EOFError) as exc:
        raise bad(f"{type(exc).__name__}: {exc}") from None


def _read_entry(zf: zipfile.ZipFile, info: zipfile.ZipInfo, bad) -> np.ndarray:
    """One entry's array: the header checked against the entry's size before allocating."""
    with zf.open(info) as fp:
        return _read_array(fp, info.file_size, info.filename, bad, False)


def _read_array(fp, size: int, name: str, bad, allow_structured: bool) -> np.ndarray:
    """The array of the ``.npy`` stream ``fp`` of ``size`` bytes in all (header included)."""
    try:
        version = np.lib.format.read_magic(fp)
        if version == (1, 0):
            shape, fortran, dtype = np.lib.format.read_array_header_1_0(fp, max_header_size=MAX_HEADER_BYTES)
        elif version in ((2, 0), (3, 0)):
            shape, fortran, dtype = np.lib.format.read_array_header_2_0(fp, max_header_size=MAX_HEADER_BYTES)
        else:
            raise ValueError(f"unsupported .npy version {version}")
    except (ValueError, SyntaxError, TypeError) as exc:
        raise bad(f"entry '{name}' has a malformed .npy header ({exc})") from None
    header_bytes = fp.tell()
    if dtype.hasobject:
        raise bad(f"entry '{name}' holds Python objects (dtype {dtype}); refused (no pickle)")
    fields: Mapping[str, Any] = dtype.fields or {}
    if dtype.subdtype is not None or (dtype.names is not None and not (
            allow_structured and all(fields[f][0].kind in "iuf" and fields[f][0].subdtype is None
                                     for f in dtype.names))):
        raise bad(f"entry '{name}' has a structured dtype {dtype}; plain numbers or strings expected")
    if (dtype.kind not in ALLOWED_KINDS and dtype.names is None) or dtype.itemsize == 0:
        raise bad(f"entry '{name}' has dtype {dtype}; plain numbers or strings expected")
    if any(not isinstance(n, int) or n < 0 for n in shape):
        raise bad(f"entry '{name}' declares shape {shape}")
    nbytes = math.prod(shape) * dtype.itemsize  # Python ints: no overflow
    held = size - header_bytes
    if nbytes != held:
        raise bad(f"entry '{name}' declares shape {shape} of {dtype} ({nbytes} bytes) but holds {held} bytes")
    buf = bytearray(nbytes)
    got = fp.readinto(buf) if nbytes else 0
    if got != nbytes:
        raise bad(f"entry '{name}' is truncated ({got} of {nbytes} bytes)")
    if fp.read(1):  # also reaches the end of the stream, where zipfile checks the CRC
        raise bad(f"entry '{name}' holds more bytes than its sizes declare")
    arr = np.frombuffer(buf, dtype=dtype)
    return arr.reshape(shape, order="F" if fortran else "C")
