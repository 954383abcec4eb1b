"""The live stream of ``rainfall serve --live SOURCE --foxglove PORT`` published to Foxglove.

:class:`LiveFoxglove` follows the live runner on its own thread (``runner.trace`` long polls, so
it never holds up a frame): every window step's estimate topics (or, for a step without one, the
status topic saying why: a model trained with other settings than the stream's), the newest noise cloud with each
new frame (a client that cannot keep up gets the newest cloud, never a backlog), the disdrometer
readings as they come, the crop box, and the operator's problems as Foxglove status messages.
"""

from __future__ import annotations

import threading
import time

from rainfall_core.errors import RainfallError


class LiveFoxglove:
    """Publishes a :class:`app.live.service.LiveService`'s stream on a :class:`FoxglovePublisher`."""

    def __init__(self, service, publisher) -> None:
        from rainfall_core.io import estimate_topics as T

        self.service = service
        self.publisher = publisher
        self.model = service.model
        self.support = tuple(float(v) for v in self.model.support)
        publisher.set_boxes(T.scene_boxes(service.box))
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="live-foxglove", daemon=True)
        self.error: str | None = None

    def start(self) -> LiveFoxglove:
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(5.0)

    def _run(self) -> None:
        seq, last_reading, last_problems = -1, -1e18, 0.0
        runner = self.service.runner
        while not self._stop.is_set():
            try:
                tr = runner.trace(seq, wait_s=0.5)
                steps = tr["steps"]
                for step in steps:
                    self._window(step)
                if steps:
                    seq = steps[-1]["seq"]
                    stamp = int(round(steps[-1]["t_s"] * 1e9))
                    noise = runner.latest_noise()
                    if noise is not None:
                        self.publisher.cloud(noise, stamp)
                    self.publisher.boxes_due(stamp)
                for t, r in tr["readings"]:
                    if t > last_reading:
                        self.publisher.reading(t, r)
                        last_reading = t
                now = time.monotonic()
                if now - last_problems > 1.0:
                    last_problems = now
                    self.publisher.problems(runner.status()["problems"])
            except (RainfallError, ValueError, RuntimeError) as exc:  # one bad step: said, and the next one comes
                self.error = f"{type(exc).__name__}: {exc}"
                runner.faults.note("foxglove", exc)

    def _window(self, step: dict) -> None:
        from rainfall_core import settings as S
        from rainfall_core.io import estimate_topics as T
        from rainfall_core.model_match import mismatch_note

        post = step.get("posterior")
        stamp = int(round(step["t_s"] * 1e9))
        name, mismatch = self.service.model_name, self.service.mismatch
        if post is None or "expert_means_mmh" not in post:
            reason = (mismatch_note(name, mismatch, shown="the stream makes") if mismatch
                      else "no estimate for this step")
            self.publisher.status(T.status_fields(has_estimate=False, model_id=name, reason=reason,
                                                  differing=[d.what for d in mismatch]), stamp)
            return
        fields = T.window_fields(T.live_row(post, self.support), thresholds_mmh=self.model.thresholds_,
                                 expert_ranges_mmh=self.model.expert_ranges_, support_mmh=self.support,
                                 window_center_s=float(step.get("window_t_s") or step["t_s"]),
                                 window_duration_s=self.service.settings.duration_s, cutoff=S.CUTOFF.default)
        self.publisher.window(fields, stamp)
        self.publisher.status(T.status_fields(has_estimate=True, model_id=name), stamp)
