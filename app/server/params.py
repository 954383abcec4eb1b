"""A setting of :mod:`rainfall_core.settings` as a pydantic ``Field`` or a FastAPI ``Query``.

The settings home holds each rule once (:class:`rainfall_core.settings.Param`: bounds, open or
closed); these helpers hand its bounds to pydantic as explicit ``gt``/``ge``/``lt``/``le``
keywords (None: no such bound) and its help line as the description, so that the API's schema
and 422 answers follow the same rule as the TOML readers and the CLI.
"""

from __future__ import annotations

from typing import Any, NamedTuple

from fastapi import Query
from pydantic import Field
from pydantic_core import PydanticUndefined

from rainfall_core.settings import Param


class Bounds(NamedTuple):
    """The rule of a :class:`Param` as pydantic's bound keywords (None: unbounded on that side)."""

    gt: float | None
    ge: float | None
    lt: float | None
    le: float | None


def bounds(param: Param) -> Bounds:
    """``param``'s minimum/maximum as ``gt``/``ge`` and ``lt``/``le`` (open bounds are strict)."""
    lo, hi = param.minimum, param.maximum
    return Bounds(gt=lo if param.minimum_open else None, ge=None if param.minimum_open else lo,
                  lt=hi if param.maximum_open else None, le=None if param.maximum_open else hi)


def param_field(param: Param, default: Any = PydanticUndefined, *, describe: bool = True) -> Any:
    """A pydantic ``Field`` obeying ``param``'s bounds, described by its help line.

    ``default``: the field's default (unset: required, or an ``Annotated`` element constraint);
    ``describe=False`` leaves the description out (constraints on the items of a list field,
    whose description belongs to the list). Strict, as :meth:`Param.ok` is: a number field takes
    JSON numbers only (``true`` is not 1.0, ``"5"`` not 5), an integer field whole numbers."""
    b = bounds(param)
    return Field(default, description=param.help if describe else None, gt=b.gt, ge=b.ge, lt=b.lt, le=b.le,
                 strict=True)


def param_query(param: Param, default: Any = None) -> Any:
    """A FastAPI ``Query`` parameter obeying ``param``'s bounds, described by its help line."""
    b = bounds(param)
    return Query(default, description=param.help, gt=b.gt, ge=b.ge, lt=b.lt, le=b.le)
