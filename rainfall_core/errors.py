"""One exception family for problems caused by user input (files, configs, requests).

The CLI turns any :class:`RainfallError` into a one-line message and a non-zero exit; the API
turns it into a 4xx response. Anything else is a bug and keeps its traceback.
Messages name the file, line, topic or field at fault.
"""

from __future__ import annotations


class RainfallError(Exception):
    """Base class of every user-facing error."""


class ConfigError(RainfallError):
    """A TOML config or command-line option is invalid (message names the key)."""


class DataError(RainfallError):
    """Input data (arrays, problem files, disdrometer logs) is malformed or inconsistent."""


class BagError(RainfallError):
    """A bag cannot be read, a topic is missing or of the wrong type."""


class ModelFileError(RainfallError):
    """A model file is truncated, tampered with, or of an unsupported version."""


class OutputExistsError(RainfallError):
    """An output location exists and must not be overwritten."""


class OutputError(RainfallError):
    """An output cannot be written: the disk is full, over quota, or failing (message names the file)."""
