"""The viser 3D view of a session: rain noise points, crop box, vehicle, playback, live panels.

Public entry point: :class:`InspectorViewer`. Figures of the panels are built in
:mod:`app.viewer.panels`, colours and geometry in :mod:`app.viewer.scene`.
"""

from app.viewer.viewer import InspectorViewer

__all__ = ["InspectorViewer"]
