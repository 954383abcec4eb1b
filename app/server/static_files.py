"""Where the web page (``static/``) and plotly.js are found.

``static/`` sits at the repository root (the design card's layout). It is looked up in order:

1. the ``RAINFALL_STATIC_DIR`` environment variable (a folder holding ``index.html``),
2. the source tree this package is imported from (editable install, checkout),
3. ``<prefix>/share/lidar-rainfall/static`` (a regular ``pip install``: pyproject's data-files).

plotly.js comes from the installed ``plotly`` package (``plotly/package_data/plotly.min.js``):
the page loads nothing from the internet.
"""

from __future__ import annotations

import os
import sys
import sysconfig
from pathlib import Path

from rainfall_core.errors import ConfigError


def static_dir() -> Path:
    """The folder holding ``index.html``, ``app.js`` and ``style.css``."""
    candidates: list[Path] = []
    env = os.environ.get("RAINFALL_STATIC_DIR")
    if env:
        candidates.append(Path(env))
    candidates.append(Path(__file__).resolve().parents[2] / "static")
    for prefix in {sys.prefix, sysconfig.get_paths().get("data", sys.prefix)}:
        candidates.append(Path(prefix) / "share" / "lidar-rainfall" / "static")
    for c in candidates:
        if (c / "index.html").is_file():
            return c
    raise ConfigError("the web page (static/index.html) was not found; looked in: "
                      + ", ".join(str(c) for c in candidates) + " (set RAINFALL_STATIC_DIR)")


def plotly_js_path() -> Path:
    """``plotly.min.js`` of the installed plotly package."""
    import plotly

    path = Path(plotly.__file__).parent / "package_data" / "plotly.min.js"
    if not path.is_file():
        raise ConfigError(f"plotly.min.js not found at {path}: reinstall the plotly package")
    return path
