"""What one 3D view shows, as one observable state: :class:`ViewState`.

The view's GUI, its playback clock and its scene drawing do not keep copies of the recording,
time, speed or settings: they read this one object and subscribe to its changes (the pattern of
napari's ``EventedModel``: a small typed state whose field assignments emit events). Assigning a
field the value it has already emits nothing, so a widget callback that sets the state, and the
GUI that puts the widget back to the state, do not loop.

Subscribers run synchronously in the thread that assigned the field (the view's, under its lock).
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from dataclasses import dataclass, field, fields
from typing import Any

from app.viewer.colouring import Colouring


@dataclass(frozen=True)
class Change:
    """One field of a :class:`ViewState` changed from ``old`` to ``new``."""

    name: str
    old: Any
    new: Any


@dataclass(eq=False)
class ViewState:
    """The state of one view: recording, settings (``app.state.DatasetSettings``), frame index,
    playback (playing, speed, follow live), what is drawn (static points, colouring, compare slots,
    point size in m) and which presenter it follows (a client id, or None)."""

    recording: str
    settings: Any
    index: int = 0
    playing: bool = False
    speed: float = 1.0
    follow_live: bool = False
    show_static: bool = False
    colouring: Colouring = field(default_factory=Colouring)
    compare_slots: tuple[str, ...] = ()
    point_size_m: float = 0.07
    following: int | None = None
    _subscribers: list[tuple[frozenset[str], Callable[[Change], None]]] = field(
        default_factory=list, init=False, repr=False)
    _subscribers_lock: threading.Lock = field(default_factory=threading.Lock, init=False, repr=False)

    def connect(self, callback: Callable[[Change], None], *names: str) -> Callable[[Change], None]:
        """Call ``callback(change)`` after each change of the fields ``names`` (all fields when
        none are named); returns ``callback`` (usable as a decorator)."""
        unknown = set(names) - {f.name for f in fields(self) if f.init}
        if unknown:
            raise AttributeError(f"ViewState has no field(s) {', '.join(sorted(unknown))}")
        with self._subscribers_lock:
            self._subscribers.append((frozenset(names), callback))
        return callback

    def update(self, **changes: Any) -> None:
        """Assign several fields; the subscribers see each change in the order given."""
        for name, value in changes.items():
            setattr(self, name, value)

    def __setattr__(self, name: str, value: Any) -> None:
        old = self.__dict__.get(name, _UNSET)
        if old is not _UNSET and _same(old, value):
            return
        object.__setattr__(self, name, value)
        if old is _UNSET:  # set by __init__: nobody subscribed yet
            return
        change = Change(name, old, value)
        with self._subscribers_lock:
            subscribers = [cb for names, cb in self._subscribers if not names or name in names]
        for callback in subscribers:
            callback(change)


_UNSET = object()


def _same(a: Any, b: Any) -> bool:
    try:
        return bool(a == b) and type(a) is type(b)
    except (TypeError, ValueError):
        return a is b
