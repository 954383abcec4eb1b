"""Foxglove: the estimate topics published live over Foxglove's WebSocket (``rainfall serve
--foxglove``), for a live stream (:mod:`app.foxglove.live`) or a session's playback driven by the
inspector's time cursor (:mod:`app.foxglove.playback`), and the layout shipped for them
(:mod:`app.foxglove.layout`, ``sample_configs/foxglove-layout.json``)."""
