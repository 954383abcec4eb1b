"""What the inspector page and the 3D view say about an estimate, in a real browser (Debian
chromium): never a number the model would not stand behind, and work shown as it happens.

On a small simulated session with one set-point change (5 -> 30 mm/h) and the default model:

- a crop change in the view with the 10 m model gives the mismatch note, not a number; training
  a model with the view's settings (one click on the page) gives a number again, and so does
  switching back to it (*Use model ...*) after another model was activated;
- the crop change shows the feature build's progress (frames done, above 0 %) before it ends;
- at the set-point change the headline says *uncertain* and the view's trace has no dip to 0;
- the embedded view has drawn points without scrolling (it sits at the top of the page).
"""

from __future__ import annotations

import re
import time

import numpy as np
import pytest
from conftest import SIM_FIXTURE_PRESET
from test_browser import CHROMIUM_ARGS, _wait, browser, serve_inspector  # noqa: F401  (fixtures)

pytestmark = pytest.mark.browser

#: The tests' session with one large set-point change and room for windows across it: the
#: disdrometer every second, so the ground truth's 10-reading trim leaves 20 s around the change.
TRANSITION_PRESET = (SIM_FIXTURE_PRESET.replace('name = "sim-fixture"', 'name = "sim-transition"')
                     .replace("interval_s = 0.5", "interval_s = 1.0")
                     .replace("rates_mmh = [5.0, 15.0, 30.0, 50.0]", "rates_mmh = [5.0, 30.0]")
                     .replace("segment_duration_s = 50.0", "segment_duration_s = 60.0"))


@pytest.fixture(scope="module")
def served(tmp_path_factory):
    from app.state import InspectorState
    from rainfall_core.io.session import load_session
    from rainfall_core.model import ModelConfig
    from rainfall_core.simulation import load_preset, simulate_session

    root = tmp_path_factory.mktemp("transition")
    (root / "preset.toml").write_text(TRANSITION_PRESET, encoding="utf-8")
    simulate_session(load_preset(root / "preset.toml"), root / "session", progress=False)
    state = InspectorState([load_session(root / "session")])
    state.train(ModelConfig(), state.default_settings(), name="default", activate=True)
    with serve_inspector(state) as s:
        yield s
    state.close()


@pytest.fixture(scope="module")
def page(browser, served):  # noqa: F811
    """One page for the module's tests (a page with its software-rendered 3D view takes a while to open)."""
    pg = browser.new_page(viewport={"width": 1400, "height": 1000})
    errors: list[str] = []
    pg.on("pageerror", lambda exc: errors.append(str(exc)))
    pg.goto(served["url"])
    pg.wait_for_selector("body[data-ready='1']", timeout=30_000)
    yield pg
    assert errors == [], errors
    pg.close()


def _view_of_page(served):
    viewer = served["viewer"]
    assert _wait(lambda: len(viewer.views) > 0, 30), "the embedded view never connected"
    view = viewer.primary
    assert view.wait_ready(60)
    view.set_playing(False)
    return view


def _kept_window_time(view) -> float:
    """A time at which the newest complete window is a confident training window."""
    tl = view.timeline
    ok = np.flatnonzero((tl.kind == "kept") & (tl.posterior["error_prob"] < 0.1))
    return float(tl.window_end_s[ok[len(ok) // 2]]) + 0.05


def test_the_embedded_view_draws_points_without_scrolling(page, served) -> None:
    view = _view_of_page(served)  # connected: its browser client rendered without being scrolled to
    assert page.evaluate("window.scrollY") == 0
    view.seek(_kept_window_time(view) + 60.0)  # in the 30 mm/h segment: hundreds of points a frame
    assert len(view.frames[view.index].points) > 100
    box = page.locator("#viewer").bounding_box()
    assert box["y"] + box["height"] <= 1000  # wholly on screen as the page opens
    from io import BytesIO

    from PIL import Image

    def vivid_pixels() -> int:
        shot = page.screenshot(clip={"x": box["x"], "y": box["y"], "width": box["width"] * 0.6,
                                     "height": box["height"]})
        rgb = np.asarray(Image.open(BytesIO(shot)).convert("RGB")).astype(int)
        # The paper's ramp colours points from red through yellow, green and blue to purple: vivid
        # pixels; the scene around them (floor grid, crop box, vehicle) is grey, black or pale blue.
        return int(((rgb.max(axis=2) - rgb.min(axis=2)) > 120).sum())

    # Until the view has drawn the frame it was sent (software WebGL: seconds under load), not
    # for a fixed time.
    counts = [vivid_pixels()]
    deadline = time.monotonic() + 60
    while counts[-1] <= 500 and time.monotonic() < deadline:
        page.wait_for_timeout(500)
        counts.append(vivid_pixels())
    assert counts[-1] > 500, f"coloured pixels {counts[-8:]}: no points drawn in 60 s"


@pytest.fixture
def restored_view(served):
    """Afterwards the 10 m model is active and the view back at 10 m, also after a failure (the
    next test starts from there)."""
    state = served["state"]
    first = state.active_model_id
    yield
    if state.active_model_id != first:
        state.activate(first)
    view = served["viewer"].primary
    view.set_settings(crop_size_m=10.0, wait=False)
    assert view.wait_ready(120)


def test_a_crop_change_gives_the_mismatch_note_with_its_progress_then_a_matching_model_a_number(
        page, served, restored_view, monkeypatch) -> None:
    from rainfall_core.pipeline import featurize

    state, view = served["state"], _view_of_page(served)
    first = state.active_model_id
    t = _kept_window_time(view)
    view.seek(t)
    page.wait_for_function("document.querySelector('#view-estimate').textContent.includes('mm/h')", timeout=20_000)
    # A slower feature build (2 ms more a frame), so that its progress can be watched.
    real = featurize.frame_features

    def slower(*args, **kwargs):
        time.sleep(0.002)
        return real(*args, **kwargs)

    monkeypatch.setattr(featurize, "frame_features", slower)
    # The crop box typed into the 3D view's panel, as a user does.
    frame = next(f for f in page.frames if f.url.startswith(served["viser_url"]))
    crop = frame.get_by_text("Crop box (m)", exact=True).locator("xpath=ancestor::div[1]/following-sibling::*//input")
    crop.last.fill("12")
    crop.last.press("Enter")
    # Progress above 0 % on the page (bar and frames) before the build ends.
    page.wait_for_function("""() => {
        const bar = document.querySelector('#view-building-bar'), text = document.querySelector('#view-building-text');
        return !document.querySelector('#view-building').hidden && bar.value > 0
               && /\\d \\/ [\\d,]+ frames/.test(text.textContent);
    }""", timeout=30_000)
    assert not view.ready.is_set() or view.timeline is None or view.timeline.settings.crop_size_m != 12.0
    assert _wait(lambda: view.ready.is_set() and view.timeline is not None
                 and view.timeline.settings.crop_size_m == 12.0, 120)
    monkeypatch.setattr(featurize, "frame_features", real)
    view.seek(t)
    # The mismatch note, no number: on the page and in the view's panel; the API says 409.
    # The page's poll after the build: the note shown and nothing building any more (the note
    # alone is there from the crop change on, while the timeline still builds).
    page.wait_for_function("""() => !document.querySelector('#view-mismatch').hidden
                                    && document.querySelector('#view-building').hidden""", timeout=20_000)
    note = page.locator("#view-mismatch-note")
    assert "was trained with a 10 m box; the view shows 12 m" in note.inner_text()
    assert page.inner_text("#view-estimate") == "no estimate"
    assert "No estimate" in view.prediction_md.content and "mm/h**" not in view.prediction_md.content
    assert not re.search(r"\d+\.\d mm/h", view.prediction_md.content.split("disdrometer")[0])
    import urllib.error
    import urllib.request

    sid = state.session_ids[0]
    try:
        urllib.request.urlopen(f"{served['url']}api/sessions/{sid}/recordings/stationary/estimate?t_s={t}"
                               f"&crop_size_m=12")
        raise AssertionError("the API gave an estimate of the 10 m model on 12 m features")
    except urllib.error.HTTPError as exc:
        assert exc.code == 409
    # One click trains the model's tree on the view's settings; the new model serves a number.
    page.click("#view-train")
    page.wait_for_function("document.querySelector('#view-estimate').textContent.includes('mm/h')", timeout=120_000)
    trained = state.model()
    assert trained.id != first and trained.settings.crop_size_m == 12.0
    assert re.search(r"\d+\.\d mm/h|uncertain", page.inner_text("#view-estimate"))
    assert page.locator("#view-mismatch").is_hidden()
    # Back to the 10 m model: the note again, now offering the 12 m model; switching gives a number.
    state.activate(first)
    use = page.locator("#view-use")
    use.wait_for(state="visible", timeout=20_000)
    assert use.inner_text() == f"Use model {trained.id} (trained with these settings)"
    use.click()
    page.wait_for_function("document.querySelector('#view-estimate').textContent.includes('mm/h')", timeout=30_000)
    assert state.active_model_id == trained.id
    assert "Prediction" in view.prediction_md.content or "uncertain" in view.prediction_md.content


def test_at_a_set_point_change_the_headline_says_uncertain_and_the_trace_has_no_dip(page, served) -> None:
    state, view = served["state"], _view_of_page(served)
    assert view.wait_ready(60) and view.timeline.settings.crop_size_m == 10.0
    tl = view.timeline
    across = np.flatnonzero(tl.kind == "transition")
    assert len(across), "no window spans the set-point change"
    assert np.all(tl.posterior["error_prob"][across] >= state.cutoff)  # the broad mixtures of these windows
    w = int(across[len(across) // 2])
    view.seek(float(tl.window_end_s[w]) + 0.05)
    assert view.window_index == w
    page.wait_for_function("document.querySelector('#view-estimate').textContent.startsWith('uncertain')",
                           timeout=20_000)
    headline = page.inner_text("#view-estimate")
    assert re.fullmatch(r"uncertain \(error probability \d+%\) · 5–95 %: [\d.]+–[\d.]+ mm/h", headline), headline
    assert "set-point change" in page.inner_text("#view-kind")
    assert "**uncertain**" in view.prediction_md.content and "Prediction" not in view.prediction_md.content
    # The view's trace: the "predicted" line only through windows the model stands behind, so it
    # never dips to the 0 mm/h edge (nor jumps to the top of the support) at the change.
    fig = view.trace_plot.figure
    predicted = next(t for t in fig["data"] if t["name"] == "predicted")
    y = np.asarray(predicted["y"], float)
    lo = float(np.nanmin(tl.target_mmh))
    assert len(y) and y.min() > 0.5 * lo and y.max() < 2.0 * float(np.nanmax(tl.target_mmh))
    assert any("uncertain" in (t["name"] or "") for t in fig["data"])  # drawn as a grey band instead
    # The page's filter at the shared cutoff counts these windows as dropped, as the view does.
    assert page.input_value("#cutoff") == f"{state.cutoff:g}"
