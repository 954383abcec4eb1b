"""``rainfall serve``'s 3D views in their own, lower-priority process (:mod:`app.view_process`):
they show what the API process's state says (models, the active one, the cutoff), ``/api/view``
reads and moves them across the process boundary, their buttons act in the API process, and the
page goes on (503 for ``/api/view``) when their process is gone."""

from __future__ import annotations

import multiprocessing as mp
import os
import signal

import pytest
from fastapi.testclient import TestClient
from helpers import free_port, wait_until
from viser_probe import ViserTestClient

from app.server import create_app
from app.state import UnknownIdError
from app.view_process import ViewHostState, ViewProcess, _Link
from app.viewer.page_link import ViewUnavailableError
from rainfall_core.model import ModelConfig
from rainfall_core.workers import BACKGROUND_NICE


@pytest.fixture(scope="module")
def views(trained_state):
    vp = ViewProcess(trained_state, host="127.0.0.1", port=free_port())
    yield vp
    vp.stop()


def _primary(vp: ViewProcess):
    return vp.views_state()["primary"]


def test_the_views_run_in_their_own_lower_priority_process_in_step_with_the_api(views, trained_state) -> None:
    state = trained_state
    assert views.process.pid != os.getpid() and views.alive
    assert os.getpriority(os.PRIO_PROCESS, views.process.pid) == min(19, os.getpriority(os.PRIO_PROCESS, 0)
                                                                     + BACKGROUND_NICE)
    client = ViserTestClient(views.port)  # a browser: its view is made in the view process
    try:
        client.send_camera()
        client.wait_for(lambda m: m.get("type") == "PointCloudMessage", timeout_s=120)
        def described() -> dict | None:
            p = _primary(views)
            return p if p is not None and p["match"] is not None else None

        first = wait_until(described, 120, "the view's description")
        assert first["recording"] == "stationary"
        assert first["match"]["ok"] and first["match"]["model_id"] == state.active_model_id

        # The page's cursor moves the view (in the other process) to a window's end: its estimate.
        tl = state.timeline(state.default_settings(), "stationary")
        t = float(tl.window_end_s[len(tl.window_end_s) // 2])
        moved = views.move(t_s=t)
        assert moved["primary"]["t_s"] == pytest.approx(t, abs=0.2)
        assert wait_until(lambda: (_primary(views)["estimate"] or {}).get("cutoff") == pytest.approx(state.cutoff),
                          60, "the estimate at the moved time")

        # The shared cutoff set in the API process reaches the view's estimate.
        state.set_cutoff(0.3)
        wait_until(lambda: (_primary(views)["estimate"] or {}).get("cutoff") == pytest.approx(0.3), 60,
                   "the new cutoff in the view process")

        # A model trained and activated in the API process becomes the view's model.
        entry = state.train(ModelConfig(depth=1), state.default_settings(), name="shallow", activate=True)
        wait_until(lambda: _primary(views)["match"]["model_id"] == entry.id, 60, "the new active model in the view")
    finally:
        client.close()


def test_the_page_goes_on_when_the_view_process_is_gone(trained_state) -> None:
    vp = ViewProcess(trained_state, host="127.0.0.1", port=free_port())
    try:
        api = TestClient(create_app(trained_state, viser_port=vp.port, viewer=vp))
        assert api.get("/api/view").status_code == 200
        assert vp.process.pid is not None
        os.kill(vp.process.pid, signal.SIGKILL)
        vp.process.join(30)
        r = wait_until(lambda: (r := api.get("/api/view")).status_code == 503 and r, 30, "503 from /api/view")
        assert "3D view process has stopped" in r.json()["detail"]
        assert api.post("/api/view", json={"t_s": 1.0}).status_code == 503
        assert api.get("/api/health").status_code == 200 and api.get("/api/models").status_code == 200
        with pytest.raises(ViewUnavailableError):
            vp.views_state()
    finally:
        vp.stop()
    assert not vp.process.is_alive()


def test_a_views_buttons_act_in_the_api_process(trained_state, sim_session_dir) -> None:
    """The view process's state sends what its views change (settings, activation, training) to
    the API process's handlers over the link; their answers and errors come back as such."""
    from rainfall_core.io.session import load_session

    api_end, views_end = mp.Pipe(duplex=True)
    seen: dict[str, list] = {"view_settings": [], "submit_training": []}
    job = {"status": "running", "progress": 0.5, "stage": "fitting", "error": None, "model_id": None}

    def activate(model_id: str) -> None:
        raise UnknownIdError(f"unknown model '{model_id}' (known: m1)")

    def submit_training(**kw):
        seen["submit_training"].append(kw)
        return "t7"

    api = _Link(api_end, {"activate": activate, "submit_training": submit_training, "job": lambda job_id: dict(job),
                          "view_settings": lambda settings: seen["view_settings"].append(settings)}, name="API")
    host = ViewHostState([load_session(sim_session_dir)])
    host.link = _Link(views_end, {}, name="3D view")
    try:
        settings = host.default_settings().with_overrides(crop_size_m=8.0)
        host.set_view_settings(settings)
        assert wait_until(lambda: seen["view_settings"], 10, "the view's settings in the API process") == [settings]
        assert host.default_settings() == settings  # and its own default too

        with pytest.raises(UnknownIdError, match="unknown model 'm9'"):
            host.activate("m9")

        remote = host.submit_training(ModelConfig(depth=1), settings, name="from the view", activate=True)
        assert remote.id == "t7" and seen["submit_training"][0]["name"] == "from the view"
        assert (remote.status, remote.progress, remote.stage) == ("running", 0.5, "fitting")
        job.update(status="done", progress=1.0, stage="done", model_id="m4")
        wait_until(lambda: remote.status == "done", 10, "the job's end, read through the link")
        assert remote.model_id == "m4"
    finally:
        api.close()
        host.link.close()
        host.close()
