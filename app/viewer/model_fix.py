"""The 3D view's answer when the active model was trained on other features than the ones on
screen (:mod:`app.model_match`): no estimate, the difference in words, and what fixes it.

:class:`ModelFixPanel` sits in a view's *Model* folder. When the view's timeline carries a
mismatch it shows the note and up to three buttons:

- **Use model m3**: a model of this run trained with exactly the view's settings (the crop sweep
  makes such models) becomes the active one;
- **Back to the model's settings**: the view returns to the crop box and noise extraction the
  model was trained with (when only those differ);
- **Train one with these settings**: the active model's tree, degree and prior trained on the
  view's features (a background job; its progress shows below, and the new model becomes active).
"""

from __future__ import annotations

import threading
from typing import Any

from app.model_match import MatchReport, check, train_matching
from rainfall_core.errors import RainfallError

#: Differences the view can undo itself (its own widgets: crop box and noise extraction).
VIEW_SETTINGS = ("crop_size_m", "noise")
#: Seconds between looks at a training job started from the panel.
POLL_S = 0.3


class ModelFixPanel:
    """The mismatch note and its fixes in one view's GUI (call :meth:`update` under the view's lock)."""

    def __init__(self, view: Any, gui: Any) -> None:
        self.view = view
        self.report: MatchReport | None = None
        self.job: Any = None
        self.note_md = gui.add_markdown("", visible=False)
        self.use_button = gui.add_button("Use a matching model", visible=False,
                                         hint="a model of this run trained with exactly these settings")
        self.back_button = gui.add_button("Back to the model's settings", visible=False,
                                          hint="the crop box and noise extraction the active model was trained with")
        self.train_button = gui.add_button("Train one with these settings", visible=False,
                                           hint="the active model's tree trained on the features on screen")
        self.job_md = gui.add_markdown("", visible=False)
        self.job_bar = gui.add_progress_bar(0.0, visible=False)

        @self.use_button.on_click
        def _(_: Any) -> None:
            report = self.report
            if report is not None and report.matching:
                self.view.state.activate(report.matching[0])

        @self.back_button.on_click
        def _(_: Any) -> None:
            report = self.report
            if report is None:
                return
            wanted = {k: report.model_record[k] for k in VIEW_SETTINGS if k in report.model_record}
            try:
                self.view.set_settings(crop_size_m=wanted.get("crop_size_m"), noise=wanted.get("noise"), wait=False)
            except RainfallError:
                pass  # the view says why in its status line

        @self.train_button.on_click
        def _(_: Any) -> None:
            self.train()

    def train(self) -> Any:
        """Start training the active model's tree on the view's settings; returns the job."""
        if self.job is not None and self.job.status in ("queued", "running"):
            return self.job
        job = self.job = train_matching(self.view.state, self.view.settings, activate=True)
        self.train_button.visible = False
        threading.Thread(target=self._follow_job, args=(job,), name="rainfall-view-train", daemon=True).start()
        return job

    def _follow_job(self, job: Any) -> None:
        """Show the job's progress until it ends (its model becomes active: the view reloads)."""
        import time

        while not self.view.stopped:
            self.job_md.visible = self.job_bar.visible = True
            self.job_md.content = f"training {job.id}: {job.stage}"
            self.job_bar.value = 100.0 * float(job.progress)
            if job.status not in ("queued", "running"):
                break
            time.sleep(POLL_S)
        self.job_bar.visible = False
        self.job_md.content = (f"trained model {job.model_id}: now active" if job.status == "done"
                               else f"training failed: {job.error}")
        self.train_button.visible = self.report is not None and not self.report.ok

    def update(self, timeline: Any) -> None:
        """Show or hide the note and the fixes for the timeline on screen."""
        state, view = self.view.state, self.view
        if timeline is None or not timeline.mismatch or state.active_model_id is None:
            self.report = None
            for handle in (self.note_md, self.use_button, self.back_button, self.train_button):
                handle.visible = False
            return
        report = self.report = check(state, view.settings)
        self.note_md.content = f"**No estimate.** {report.note[:1].upper()}{report.note[1:]}."
        self.note_md.visible = True
        others = [m for m in report.matching if m != state.active_model_id]
        self.use_button.visible = bool(others)
        if others:
            self.use_button.label = f"Use model {others[0]} (trained with these settings)"
        undoable = bool(report.differences) and all(d.key in VIEW_SETTINGS for d in report.differences)
        self.back_button.visible = undoable
        if undoable:
            crop, noise = report.model_record.get("crop_size_m"), report.model_record.get("noise")
            self.back_button.label = f"Back to the model's settings ({crop:g} m, noise {noise})"
        running = self.job is not None and self.job.status in ("queued", "running")
        self.train_button.visible = not running
