"""TOML config loading with messages that name the file and the key at fault.

Each subsystem parses its own section into a frozen dataclass with :class:`Section`, e.g.::

    raw = load_toml(path)
    model = Section(raw.get("model", {}), f"{path} [model]")
    depth = model.int("depth", default=2, minimum=0, maximum=6)
    model.reject_unknown()          # a misspelt key is an error, not a silent default
"""

from __future__ import annotations

import builtins
import math
import os
import tomllib
from pathlib import Path
from typing import Any

from rainfall_core.errors import ConfigError

_MISSING = object()
#: Deepest nesting of tables and arrays a config may have: real configs use 3 or 4 levels;
#: a deeper one is a mistake (and very deep nesting exhausts the parser's recursion).
MAX_TOML_DEPTH = 32
#: Largest config file read (bytes): a session manifest of thousands of segments is ~1 MB.
MAX_TOML_BYTES = 16 * 1024 * 1024


def load_toml(path: str | os.PathLike[str]) -> dict[str, Any]:
    """Read a TOML file; a missing file, a syntax error or nesting deeper than
    :data:`MAX_TOML_DEPTH` raises :class:`ConfigError`."""
    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"{p}: config file not found")
    try:
        size = p.stat().st_size
        if size > MAX_TOML_BYTES:
            raise ConfigError(f"{p}: config file of {size} bytes is too large (at most {MAX_TOML_BYTES})")
        with p.open("rb") as handle:
            data = tomllib.load(handle)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{p}: invalid TOML: {exc}") from None
    except UnicodeDecodeError:
        raise ConfigError(f"{p}: not a UTF-8 text file") from None
    except RecursionError:
        raise ConfigError(f"{p}: invalid TOML: arrays or tables nested too deeply "
                          f"(at most {MAX_TOML_DEPTH} levels)") from None
    except OSError as exc:
        raise ConfigError(f"{p}: cannot read config file ({exc.strerror or exc})") from None
    _check_depth(p, data)
    return data


def _check_depth(path: Path, data: dict[str, Any]) -> None:
    """Raise :class:`ConfigError` naming the key where nesting exceeds :data:`MAX_TOML_DEPTH`."""
    stack: list[tuple[Any, str, int]] = [(data, "", 0)]
    while stack:  # iterative: the check itself must not recurse
        value, key, depth = stack.pop()
        if depth > MAX_TOML_DEPTH:
            raise ConfigError(f"{path}: key '{key}' is nested {depth} levels deep (at most {MAX_TOML_DEPTH})")
        if isinstance(value, dict):
            stack.extend((v, f"{key}.{k}" if key else str(k), depth + 1) for k, v in value.items())
        elif isinstance(value, list):
            stack.extend((v, f"{key}[{i}]", depth + 1) for i, v in enumerate(value))


class Section:
    """Typed, validated access to one TOML table; remembers which keys were read.

    Args:
        table: the parsed table (a dict).
        where: how to name the table in messages, e.g. ``"preset.toml [rain]"``.
    """

    def __init__(self, table: Any, where: str) -> None:
        if not isinstance(table, dict):
            raise ConfigError(f"{where}: expected a table, got {type(table).__name__}")
        self.table = table
        self.where = where
        self._seen: set[str] = set()

    def has(self, key: str) -> bool:
        return key in self.table

    def _get(self, key: str, default: Any) -> Any:
        self._seen.add(key)
        if key in self.table:
            return self.table[key]
        if default is _MISSING:
            raise ConfigError(f"{self.where}: missing key '{key}'")
        return default

    def sub(self, key: str, *, required: bool = False) -> Section:
        """A nested table as a Section (an empty one if absent and not required)."""
        value = self._get(key, _MISSING if required else {})
        return Section(value, f"{self.where}.{key}" if "[" in self.where else f"{self.where} [{key}]")

    def subs(self, key: str, *, required: bool = False) -> list[Section]:
        """An array of tables (``[[key]]``) as Sections."""
        value = self._get(key, _MISSING if required else [])
        if not isinstance(value, list):
            raise ConfigError(f"{self.where}: '{key}' must be an array of tables ([[{key}]])")
        return [Section(v, f"{self.where} [[{key}]] #{i + 1}") for i, v in enumerate(value)]

    def str(self, key: str, default: Any = _MISSING, *, choices: tuple[str, ...] | None = None) -> str:
        value = self._get(key, default)
        if value is None and default is None:
            return None  # type: ignore[return-value]
        if not isinstance(value, str):
            raise ConfigError(f"{self.where}: '{key}' must be a string, got {value!r}")
        if choices is not None and value not in choices:
            raise ConfigError(f"{self.where}: '{key}' must be one of {', '.join(choices)}; got '{value}'")
        return value

    def bool(self, key: builtins.str, default: Any = _MISSING) -> builtins.bool:
        value = self._get(key, default)
        if not isinstance(value, bool):
            raise ConfigError(f"{self.where}: '{key}' must be true or false, got {value!r}")
        return value

    def int(self, key: builtins.str, default: Any = _MISSING, *, minimum: builtins.int | None = None,
            maximum: builtins.int | None = None) -> builtins.int:
        value = self._get(key, default)
        if value is None and default is None:
            return None  # type: ignore[return-value]
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{self.where}: '{key}' must be an integer, got {value!r}")
        _check_range(self.where, key, value, minimum, maximum)
        return value

    def float(self, key: builtins.str, default: Any = _MISSING, *, minimum: builtins.float | None = None,
              maximum: builtins.float | None = None, positive: builtins.bool = False) -> builtins.float:
        value = self._get(key, default)
        if value is None and default is None:
            return None  # type: ignore[return-value]
        value = _as_float(self.where, key, value)
        if positive and not value > 0:
            raise ConfigError(f"{self.where}: '{key}' must be > 0, got {value}")
        _check_range(self.where, key, value, minimum, maximum)
        return value

    def floats(self, key: builtins.str, default: Any = _MISSING, *,
               positive: builtins.bool = False) -> tuple[builtins.float, ...]:
        value = self._get(key, default)
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{self.where}: '{key}' must be an array of numbers, got {value!r}")
        out = tuple(_as_float(self.where, f"{key}[{i}]", v) for i, v in enumerate(value))
        if positive and any(not v > 0 for v in out):
            raise ConfigError(f"{self.where}: every value of '{key}' must be > 0, got {list(out)}")
        return out

    def strs(self, key: builtins.str, default: Any = _MISSING) -> tuple[builtins.str, ...]:
        value = self._get(key, default)
        if not isinstance(value, (list, tuple)) or not all(isinstance(v, str) for v in value):
            raise ConfigError(f"{self.where}: '{key}' must be an array of strings, got {value!r}")
        return tuple(value)

    def reject_unknown(self) -> None:
        """Raise if the table holds keys that were never read (typos, unsupported options)."""
        unknown = sorted(set(self.table) - self._seen)
        if unknown:
            known = ", ".join(sorted(self._seen)) or "none"
            raise ConfigError(f"{self.where}: unknown key(s) {', '.join(unknown)} (known: {known})")


def _as_float(where: str, key: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ConfigError(f"{where}: '{key}' must be a number, got {value!r}")
    value = float(value)
    if not math.isfinite(value):
        raise ConfigError(f"{where}: '{key}' must be finite, got {value}")
    return value


def _check_range(where: str, key: str, value: float, minimum: float | None, maximum: float | None) -> None:
    if minimum is not None and value < minimum:
        raise ConfigError(f"{where}: '{key}' must be >= {minimum}, got {value}")
    if maximum is not None and value > maximum:
        raise ConfigError(f"{where}: '{key}' must be <= {maximum}, got {value}")
