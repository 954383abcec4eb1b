"""Safe file output: checked destinations, atomic writes, no overwrite without asking.

The rules every command that writes follows (README "What is guaranteed"):

* the destination is checked before any work (:func:`check_output_file`,
  :func:`check_output_dir`): a folder where a file is wanted, a missing or read-only parent
  folder, a symbolic link, or an existing output without ``force`` is a one-line error;
* an output is never one of the command's own inputs, even with ``force``;
* writes are atomic (:func:`atomic_open`, :func:`atomic_directory`): a temporary file or folder
  beside the target, renamed into place at the end, so a reader never sees half an output and a
  failure or an interrupt leaves nothing behind. Temporaries carry the writer's process id, so
  the leftovers of a killed writer are removed by the next write to the same target.
"""

from __future__ import annotations

import contextlib
import errno
import os
import shutil
import tempfile
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import IO

from rainfall_core.errors import ConfigError, OutputError, OutputExistsError

#: Suffixes of the temporaries of :func:`atomic_open` and :func:`atomic_directory`.
TMP_SUFFIX, PARTIAL_SUFFIX = ".tmp", ".partial"
#: OSError numbers of a write that the machine refused (full, over quota, too large, failing
#: device): an :class:`OutputError` naming the output, not a traceback.
WRITE_ERRNOS = frozenset(getattr(errno, name) for name in ("ENOSPC", "EDQUOT", "EFBIG", "EIO") if hasattr(errno, name))


def output_error(target: Path, exc: OSError) -> OutputError:
    """The one-line error of a failed write of ``target`` (the temporary is removed by the caller)."""
    return OutputError(f"{target}: cannot be written: {exc.strerror or exc}; nothing was written")


@contextlib.contextmanager
def atomic_open(path: str | os.PathLike[str], mode: str = "wb", **kwargs) -> Iterator[IO]:
    """Open a temporary file beside ``path``; on success rename it over ``path``.

    Args:
        path: final destination. Its parent folder must exist (it is created if missing).
        mode: ``"wb"`` or ``"w"`` (text, utf-8 unless ``encoding`` is given).
    Yields:
        The open temporary file. If the block raises, the temporary file is removed.
    """
    if mode not in ("wb", "w"):
        raise ValueError("atomic_open supports modes 'wb' and 'w'")
    target = Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    remove_stale_temporaries(target)
    fd, tmp_name = tempfile.mkstemp(prefix=_tmp_prefix(target), suffix=TMP_SUFFIX, dir=target.parent)
    try:
        if mode == "w":
            kwargs.setdefault("encoding", "utf-8")
            kwargs.setdefault("newline", "")
        # mkstemp creates the file 0600; the result should have the mode any file the user
        # writes gets (0666 less the umask), so outputs can be shared and served.
        os.fchmod(fd, 0o666 & ~_current_umask())
        with os.fdopen(fd, mode, **kwargs) as handle:
            yield handle
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(tmp_name, target)
    except BaseException as exc:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp_name)
        if isinstance(exc, OSError) and exc.errno in WRITE_ERRNOS:
            raise output_error(target, exc) from None
        raise


@contextlib.contextmanager
def atomic_directory(path: str | os.PathLike[str], *, replace: bool = False) -> Iterator[Path]:
    """Build a folder beside ``path``; on success put it in place of ``path``.

    Yields an empty temporary folder in ``path``'s parent. When the block ends normally the
    temporary folder is renamed to ``path``; when it raises (or is interrupted), the temporary
    folder is removed and ``path`` is left as it was. An interrupted build therefore never looks
    like a finished one (the rename is the commit point).

    Args:
        path: the folder to create.
        replace: an existing ``path`` is replaced (moved aside, then removed once the new one is
            in place). Without it, ``path`` may only be missing or an empty folder; if files
            appeared in it while the block ran they are kept and :class:`OutputExistsError` is
            raised: a run writes only its own output folder.
    """
    target = Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    if target.is_symlink():
        raise ConfigError(f"{target}: is a symbolic link; give the real folder's path")
    tmp = partial_directory(target)
    try:
        os.chmod(tmp, 0o777 & ~_current_umask())  # mkdtemp's 0700 would hide the result from others
        yield tmp
        if target.is_symlink():
            raise ConfigError(f"{target}: became a symbolic link while writing; not replacing it")
        old = None
        if replace and target.exists():
            old = Path(tempfile.mkdtemp(prefix=_tmp_prefix(target), suffix=PARTIAL_SUFFIX, dir=target.parent))
            os.replace(target, old)  # a folder onto an empty folder: atomic
        try:
            # rename(2) puts a folder in place of a missing or empty one, and refuses a non-empty one.
            os.rename(tmp, target)
        except OSError as exc:
            if old is not None:
                os.replace(old, target)
            if target.exists():
                raise OutputExistsError(f"{target}: files appeared in the output folder while this run wrote "
                                        "it; they are kept and nothing was written (choose a new folder)") from None
            raise ConfigError(f"{target}: cannot create the folder ({exc.strerror})") from None
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
    except BaseException as exc:
        shutil.rmtree(tmp, ignore_errors=True)
        if isinstance(exc, OSError) and exc.errno in WRITE_ERRNOS:
            raise output_error(target, exc) from None
        raise


def partial_directory(target: str | os.PathLike[str]) -> Path:
    """A new empty hidden folder ``.<name>.<pid>.<random>.partial`` beside ``target`` (mode 0700).

    A dead writer's temporaries of ``target`` are removed first (:func:`remove_stale_temporaries`),
    and this one is named so that the next writer removes it if this process is killed. The caller
    moves its result out and removes the folder (:func:`atomic_directory` does both).
    """
    target = Path(target)
    target.parent.mkdir(parents=True, exist_ok=True)
    remove_stale_temporaries(target)
    return Path(tempfile.mkdtemp(prefix=_tmp_prefix(target), suffix=PARTIAL_SUFFIX, dir=target.parent))


def _tmp_prefix(target: Path) -> str:
    """``.<name>.<pid>.``: hidden, and names the process that writes it (see :func:`remove_stale_temporaries`)."""
    return f".{target.name}.{os.getpid()}."


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except (PermissionError, OSError):
        return True  # exists (another user's), or cannot tell: keep its files
    return True


def remove_stale_temporaries(target: str | os.PathLike[str]) -> list[Path]:
    """Remove the temporaries of ``target`` left by writers that no longer run (killed, power loss).

    Only ``.<name>.<pid>.*.tmp`` / ``.partial`` entries beside ``target`` whose process id is
    not alive are removed; a running writer's temporaries are left alone. Returns what was removed.
    """
    target = Path(target)
    removed: list[Path] = []
    prefix = f".{target.name}."
    try:
        entries = list(target.parent.iterdir())
    except OSError:
        return removed
    for entry in entries:
        name = entry.name
        if not name.startswith(prefix):
            continue
        # Exactly "<pid>.<random>.tmp|partial" after the prefix (mkstemp's random part has no
        # dot), so that the temporaries of another target such as "NAME.2" are never taken.
        parts = name[len(prefix):].split(".")
        if len(parts) != 3 or not parts[0].isdigit() or "." + parts[2] not in (TMP_SUFFIX, PARTIAL_SUFFIX):
            continue
        pid = int(parts[0])
        if pid == os.getpid() or _pid_alive(pid):
            continue
        with contextlib.suppress(OSError):
            if entry.is_dir() and not entry.is_symlink():
                shutil.rmtree(entry)
            else:
                entry.unlink()
            removed.append(entry)
    return removed


def _current_umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def atomic_write_bytes(path: str | os.PathLike[str], data: bytes) -> None:
    """Write ``data`` to ``path`` atomically."""
    with atomic_open(path, "wb") as handle:
        handle.write(data)


def atomic_write_text(path: str | os.PathLike[str], text: str) -> None:
    """Write ``text`` (utf-8) to ``path`` atomically."""
    with atomic_open(path, "w") as handle:
        handle.write(text)


# ------------------------------------------------------------------------ destination checks

def _where(option: str, path: Path) -> str:
    return f"{option} {path}" if option else str(path)


def _same_file(a: Path, b: Path) -> bool:
    try:
        return a.exists() and b.exists() and os.path.samefile(a, b)
    except OSError:
        return False


def _check_parent(path: Path, option: str) -> None:
    """The folder that will hold ``path`` exists and this process can create files in it."""
    parent = path.absolute().parent
    if not parent.exists():
        raise ConfigError(f"{_where(option, path)}: folder {parent} does not exist")
    if not parent.is_dir():
        raise ConfigError(f"{_where(option, path)}: {parent} is not a folder")
    try:  # a real probe: permissions, read-only file systems, ACLs and root all answer the same way
        fd, probe = tempfile.mkstemp(prefix=_tmp_prefix(path), suffix=TMP_SUFFIX, dir=parent)
    except OSError as exc:
        raise ConfigError(f"{_where(option, path)}: cannot write in folder {parent} ({exc.strerror})") from None
    os.close(fd)
    os.unlink(probe)


def _check_space(path: Path, option: str, expected_bytes: int | None) -> None:
    if not expected_bytes:
        return
    free = shutil.disk_usage(path.absolute().parent).free
    if free < expected_bytes:
        raise ConfigError(f"{_where(option, path)}: about {expected_bytes / 2**20:.0f} MB needed, only "
                          f"{free / 2**20:.0f} MB free on that file system")


def check_output_file(path: str | os.PathLike[str], *, force: bool = False,
                      inputs: Iterable[str | os.PathLike[str] | None] = (), option: str = "--out",
                      expected_bytes: int | None = None) -> Path:
    """Check a file destination before any work; return it as a Path.

    Refused (:class:`ConfigError`, or :class:`OutputExistsError` for an existing file): a folder
    or a link to one, anything that is not a regular file, a missing or unwritable parent folder,
    less free space than ``expected_bytes``, an existing file without ``force``, and any of
    ``inputs`` (the command's input files), even with ``force``.
    """
    out = Path(path)
    if out.is_dir():
        raise ConfigError(f"{_where(option, out)}: is a folder; give a file name")
    for src in inputs:
        if src is not None and _same_file(out, Path(src)):
            raise OutputExistsError(f"{_where(option, out)}: is also an input of this command; "
                                    "write the result to another file")
    if out.exists() or out.is_symlink():
        if not out.is_file():
            raise ConfigError(f"{_where(option, out)}: exists and is not a regular file")
        if not force:
            raise OutputExistsError(f"{_where(option, out)}: exists (use --force to overwrite)")
    _check_parent(out, option)
    _check_space(out, option, expected_bytes)
    return out


def check_output_dir(path: str | os.PathLike[str], *, force: bool = False,
                     inputs: Iterable[str | os.PathLike[str] | None] = (), option: str = "--out",
                     expected_bytes: int | None = None, force_option: str | None = "--force") -> Path:
    """Check a folder destination before any work; return it as a Path.

    Refused: a symbolic link (to anything), an existing file, a non-empty folder without
    ``force``, a folder holding one of ``inputs`` (even with ``force``), a missing or unwritable
    parent folder, less free space than ``expected_bytes``.
    """
    out = Path(path)
    if out.is_symlink():
        raise ConfigError(f"{_where(option, out)}: is a symbolic link; give the real folder's path")
    if out.exists():
        if not out.is_dir():
            raise OutputExistsError(f"{_where(option, out)}: exists and is not a folder")
        root = out.resolve()
        for src in inputs:
            if src is not None and Path(src).exists() and Path(src).resolve().is_relative_to(root):
                raise OutputExistsError(f"{_where(option, out)}: holds {src}, an input of this command; "
                                        "choose another output folder")
        if any(out.iterdir()) and not force:
            hint = f" (or use {force_option} to replace it)" if force_option else ""
            raise OutputExistsError(f"{_where(option, out)}: folder exists and is not empty; "
                                    f"choose a new folder{hint}")
    _check_parent(out, option)
    _check_space(out, option, expected_bytes)
    return out
