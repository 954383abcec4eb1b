"""A session's playback published to Foxglove (``rainfall serve SESSION --foxglove PORT``).

The inspector's time cursor drives it: when the 3D view's primary view shows a frame (playing,
stepping, or moved by a click on the page through ``POST /api/view``) and when ``POST /api/view``
moves the cursor with no 3D view open, :class:`SessionFoxglove` publishes that moment: the
frame's noise cloud, the crop and exclusion boxes of the view's settings, the estimate topics of
the newest window complete at that time (the timeline of the active model) where the page shows a
number for it, the status topic saying whether it does and why not (a view whose settings differ
from the model's training settings gets no estimate but the page's note), the disdrometer
readings since the last moment shown (only the latest after a jump), and the Foxglove app's clock
(``broadcast_time``). Messages carry the recording's own times. The work is done on its own
thread from a one-slot mailbox, so a view never waits for Foxglove and a fast playback publishes
its newest frame, not a backlog.
"""

from __future__ import annotations

import threading
from typing import Any

import numpy as np

#: A jump larger than this (s) sends only the latest disdrometer reading, not the ones in between.
READINGS_SPAN_S = 60.0


class SessionFoxglove:
    """See the module docstring. ``start()``, ``stop()``, ``seek(recording, t_s)``."""

    def __init__(self, state, publisher, *, viewer=None, session_id: str | None = None) -> None:
        self.state = state
        self.publisher = publisher
        self.viewer = viewer
        self.session_id = session_id or state.session_ids[0]
        self._cv = threading.Condition()
        self._mail: tuple | None = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="foxglove-playback", daemon=True)
        self._frames: dict[tuple, Any] = {}
        self._last_t: float | None = None
        self._recording: str | None = None
        self._settings: Any = None
        self._boxes_key: Any = None
        #: Moments published (for tests) and the last error (the thread goes on).
        self.published = 0
        self.error: str | None = None
        if viewer is not None:
            viewer.on_view_moved.append(self._view_moved)
            viewer.foxglove = self  # with no view open, the page's cursor moves this playback itself

    def start(self) -> SessionFoxglove:
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        with self._cv:
            self._cv.notify_all()
        self._thread.join(5.0)
        if self.viewer is not None and self._view_moved in self.viewer.on_view_moved:
            self.viewer.on_view_moved.remove(self._view_moved)
            if self.viewer.foxglove is self:
                self.viewer.foxglove = None
        self.publisher.stop()

    def _post(self, item: tuple) -> None:
        with self._cv:
            self._mail = item
            self._cv.notify()

    def _view_moved(self, view) -> None:
        """The 3D view showed a frame (called under its lock: only a note is taken here)."""
        if self.viewer is not None and view is not self.viewer.primary:
            return
        if not len(view.frames) or view.index >= len(view.frames):
            return
        self._post(("view", view.recording, view.settings, view.frames, view.index, view.timeline))

    def seek(self, recording: str | None, t_s: float) -> None:
        """Publish the moment ``t_s`` of ``recording`` (default: the one shown last, else the first)."""
        self._post(("seek", recording, float(t_s)))

    def _run(self) -> None:
        while not self._stop.is_set():
            with self._cv:
                while self._mail is None and not self._stop.is_set():
                    self._cv.wait(0.5)
                item, self._mail = self._mail, None
            if item is None:
                continue
            try:
                if item[0] == "view":
                    _, recording, settings, frames, index, timeline = item
                    if timeline is None or timeline.model_id is None:
                        # the view shows its frames before its model's timeline is ready (or without
                        # a model): the estimate is the session's, as for a cursor with no view
                        timeline = self.state.timeline(settings, recording)
                    self._publish(recording, settings, frames, index, timeline)
                else:
                    self._seek(item[1], item[2])
            except Exception as exc:  # noqa: BLE001 - one moment that cannot be shown is said, the next one comes
                self.error = f"{type(exc).__name__}: {exc}"

    def _seek(self, recording: str | None, t_s: float) -> None:
        from app.viewer.frames import LazyFrames

        session = self.state.session(self.session_id)
        recording = recording or self._recording or session.recordings[0].name
        settings = self._settings or self._model_settings()
        key = (recording, settings)
        frames = self._frames.get(key)
        if frames is None:
            self._frames.clear()
            frames = self._frames[key] = LazyFrames.open(session, recording, self.state.dataset_config(settings))
        timeline = self.state.timeline(settings, recording)
        frames.set_times(timeline.frame_t_s)
        if not len(frames):
            return
        i = int(np.clip(np.searchsorted(frames.t_s, t_s), 0, len(frames) - 1))
        if i > 0 and abs(frames.t_s[i - 1] - t_s) < abs(frames.t_s[i] - t_s):
            i -= 1
        self._publish(recording, settings, frames, i, timeline)

    def _model_settings(self):
        """The dataset the active model was trained on (its windows are the ones it can score),
        else the session's defaults."""
        try:
            entry = self.state.model(None)
        except Exception:  # noqa: BLE001 - no model yet (start-up) or none at all: the session's defaults
            entry = None
        settings = getattr(entry, "settings", None)
        return settings if settings is not None else self.state.default_settings(self.session_id)

    def _publish(self, recording: str, settings, frames, index: int, timeline) -> None:
        from rainfall_core.io import estimate_topics as T

        self._recording, self._settings = recording, settings
        frame = frames[index]
        t = float(frames.t_s[index]) if len(frames.t_s) > index else float(frame.t_s)
        stamp = int(round(t * 1e9))
        pub = self.publisher
        pub.time(stamp)
        if (recording, settings) != self._boxes_key:
            cfg = self.state.dataset_config(settings)
            pub.set_boxes(T.scene_boxes(cfg.box, cfg.gate))
            self._boxes_key = (recording, settings)
        pub.boxes_due(stamp)
        pub.cloud(frame.points, stamp)
        if timeline is None or timeline.model_id is None:
            pub.status(T.status_fields(has_estimate=False, reason="no model loaded"), stamp)
        else:
            self._estimate(timeline, settings, t, stamp)
            self._readings(timeline, t)
        self._last_t = t
        self.published += 1

    def _estimate(self, timeline, settings, t: float, stamp: int) -> None:
        """The estimate topics of the newest window complete at ``t`` when the page shows a number
        for it, and the status topic saying whether it does and, if not, why (the page's note:
        :func:`app.estimate.window_estimate`)."""
        from app.estimate import window_estimate
        from rainfall_core.io import estimate_topics as T
        from rainfall_core.timeline import POSTERIOR_KEYS

        pub, model_id = self.publisher, timeline.model_id
        cutoff = float(self.state.cutoff)
        w = timeline.window_at(t)
        est = window_estimate(timeline, w, cutoff) if w is not None else None
        if est is None or not est.has_number:
            reason = ("no window is complete at this moment" if est is None
                      else est.mismatch or "the model gives no number for this window")
            pub.status(T.status_fields(has_estimate=False, model_id=model_id, reason=reason,
                                       differing=[d.what for d in timeline.mismatch]), stamp)
            return
        model = self.state.model(model_id).model
        row = {k: np.asarray(timeline.posterior[k])[w] for k in POSTERIOR_KEYS}
        fields = T.window_fields(row, thresholds_mmh=model.thresholds_, expert_ranges_mmh=model.expert_ranges_,
                                 support_mmh=tuple(model.support), window_center_s=est.window_t_s,
                                 window_duration_s=settings.duration_s, cutoff=cutoff,
                                 target_mmh=float(timeline.target_mmh[w]))
        pub.window(fields, int(round(est.window_end_s * 1e9)))
        pub.status(T.status_fields(has_estimate=True, model_id=model_id), stamp)

    def _readings(self, timeline, t: float) -> None:
        ts, raw = np.asarray(timeline.trace.t_s, float), np.asarray(timeline.trace.raw_mmh, float)
        hi = int(np.searchsorted(ts, t, side="right"))
        if hi == 0:
            return
        last = self._last_t
        lo = hi - 1 if last is None or not 0 <= t - last <= READINGS_SPAN_S else int(np.searchsorted(ts, last, "right"))
        for k in range(max(lo, 0), hi):
            if np.isfinite(raw[k]):
                self.publisher.reading(float(ts[k]), float(raw[k]))
