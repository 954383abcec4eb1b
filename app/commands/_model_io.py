"""Helpers shared by the train / evaluate / predict commands (argument parsing, progress bars)."""

from __future__ import annotations

import sys
from collections.abc import Callable

from rainfall_core.errors import ConfigError


def parse_thresholds(text: str) -> tuple[float, ...]:
    """``"20,10,40"`` -> (20.0, 10.0, 40.0); an empty string is depth 0. ConfigError otherwise."""
    text = text.strip()
    if not text:
        return ()
    values = []
    for i, part in enumerate(text.split(",")):
        try:
            values.append(float(part))
        except ValueError:
            raise ConfigError(f"--thresholds: value {i + 1} ('{part.strip()}') is not a number; "
                              "give comma-separated mm/h values in level order, e.g. 20,10,40") from None
    return tuple(values)


def tqdm_progress(desc: str, *, enabled: bool = True, unit: str = "node"
                  ) -> tuple[Callable[[int, int, str], None] | None, Callable[[], None]]:
    """A ``progress(done, total, message)`` callback drawing a tqdm bar on stderr, and its closer."""
    if not enabled:
        return None, lambda: None
    from tqdm import tqdm

    bar = tqdm(desc=desc, unit=unit, file=sys.stderr, leave=False)

    def cb(done: int, total: int, message: str) -> None:
        if bar.total != total:
            bar.total = total
        bar.n = done
        bar.set_postfix_str(message, refresh=False)
        bar.refresh()

    return cb, bar.close
