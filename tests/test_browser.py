"""The inspector page in a real browser (Debian chromium driven by Playwright for Python): the
uncertainty-filter explorer, the threshold editor with retraining, the embedded viser view, the
time cursor shared by page and view (clicks, the address), per-browser playback, the presenter,
colouring, and the start-up progress of `rainfall serve`."""

from __future__ import annotations

import contextlib
import shutil
import threading
import time
from collections.abc import Iterator

import numpy as np
import pytest
from helpers import free_port

from rainfall_core.model.tree import level_order
from rainfall_core.settings import CUTOFF

pytestmark = pytest.mark.browser

CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
CHROMIUM_ARGS = ["--no-sandbox", "--disable-gpu", "--disable-background-networking", "--disable-component-update",
                 "--disable-sync", "--no-first-run"]



@contextlib.contextmanager
def serve_inspector(state) -> Iterator[dict]:
    """uvicorn (page + API) and the viser viewer over ``state``, on free ports (also used by
    the other browser test modules)."""
    import uvicorn

    from app.server import create_app
    from app.viewer import InspectorViewer

    viewer = InspectorViewer(state, port=free_port())  # one playback per browser
    port = free_port()
    server = uvicorn.Server(uvicorn.Config(create_app(state, viser_port=viewer.port, viewer=viewer), host="127.0.0.1",
                                           port=port, log_level="warning"))
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    deadline = time.monotonic() + 20
    while not server.started and time.monotonic() < deadline:
        time.sleep(0.05)
    assert server.started
    try:
        yield {"url": f"http://127.0.0.1:{port}/", "viser_url": f"http://127.0.0.1:{viewer.port}/", "state": state,
               "viewer": viewer}
    finally:
        server.should_exit = True
        thread.join(timeout=10)
        viewer.stop()


@pytest.fixture(scope="module")
def served(trained_state):
    """uvicorn (page + API) and the viser viewer over the simulated session, on free ports."""
    with serve_inspector(trained_state) as s:
        yield s


@pytest.fixture(scope="module")
def browser():
    sync_api = pytest.importorskip("playwright.sync_api")
    if not shutil.which("chromium") and not __import__("os").path.exists(CHROMIUM):
        pytest.skip("Debian chromium is not installed")
    with sync_api.sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        yield b
        b.close()


#: What the page's 3D view frame gets where a test does not look at the view (see ``page``).
NO_VIEW_DOCUMENT = "<!doctype html><title>3D view left out by the test</title>"


@contextlib.contextmanager
def _inspector_page(browser, served, with_view: bool) -> Iterator:
    pg = browser.new_page(viewport={"width": 1400, "height": 1000})
    if not with_view:
        pg.route(served["viser_url"] + "**", lambda route: route.fulfill(status=200, content_type="text/html",
                                                                         body=NO_VIEW_DOCUMENT))
    errors: list[str] = []
    pg.on("pageerror", lambda exc: errors.append(str(exc)))
    external: list[str] = []
    local = ("http://127.0.0.1", "ws://127.0.0.1", "data:", "blob:", "about:")
    pg.on("request", lambda req: external.append(req.url) if not req.url.startswith(local) else None)
    pg.goto(served["url"])
    pg.wait_for_selector("body[data-ready='1']", timeout=30_000)
    pg.wait_for_function("document.querySelector('#kept').textContent !== '–'", timeout=30_000)
    yield pg
    # The page's cutoff slider sets the shared cutoff (the view's and the live page's): back to
    # the default for the next test.
    served["state"].set_cutoff(CUTOFF.default)
    assert errors == [], errors
    assert external == [], f"the page loaded something from outside: {external}"
    pg.close()


@pytest.fixture()
def page(browser, served):
    """The inspector page without its embedded 3D view, for the tests of the editor, the filter,
    the models and the sweep. The view's frame shares the page's renderer process (another port
    of the same host), and with the tests' software WebGL every frame of the page waits until the
    view's canvas is read back: while the view draws its first frames (shader compiles) the page
    does not run a timer or an animation frame for 8-10 s at a load of 5, longer on a busier
    machine, and a click (which waits for animation frames) timed out. Tests of the view use
    ``page_with_view``."""
    with _inspector_page(browser, served, with_view=False) as pg:
        yield pg


@pytest.fixture()
def page_with_view(browser, served):
    """The inspector page with its embedded 3D view (the time cursor shared by page and view)."""
    with _inspector_page(browser, served, with_view=True) as pg:
        yield pg


def _stats(pg) -> tuple[str, str, str]:
    return pg.inner_text("#rmse"), pg.inner_text("#retention"), pg.inner_text("#kept")


def test_cutoff_slider_changes_rmse_and_retention(page, served) -> None:
    state = served["state"]
    page.select_option("#split", "all")
    page.wait_for_function("document.querySelector('#kept').textContent.includes('/ " +
                           str(len(state.evaluation_points().target_mmh)) + "')")
    page.locator("#cutoff").fill("1")
    page.wait_for_function("document.querySelector('#cutoff-value').textContent === '1.00'")
    page.wait_for_timeout(300)
    rmse_all, retention_all, _ = _stats(page)
    lowest = float(min(state.evaluation_points().error_prob))
    cut = round(min(0.99, max(0.01, lowest + 0.02)), 2)
    page.locator("#cutoff").fill(str(cut))
    page.wait_for_function(f"document.querySelector('#cutoff-value').textContent === '{cut:.2f}'")
    page.wait_for_function(f"document.querySelector('#retention').textContent !== '{retention_all}'", timeout=10_000)
    rmse_cut, retention_cut, kept = _stats(page)
    expect = state.filter_at(cut, split="all")
    assert retention_cut == f"{100 * expect.retention:.1f}"
    assert kept == f"{expect.n_kept} / {expect.n}"
    assert float(retention_cut) < float(retention_all)
    assert rmse_cut != rmse_all or expect.n_kept == 0
    # The Fig. 1 scatter is drawn: target vs prediction with the error bounds.
    assert page.locator("#scatter .scatterlayer, #scatter .gl-container").count() > 0
    assert "±max(5 %, 2.5 mm/h)" in page.inner_text("#scatter")


def test_editing_a_threshold_retrains_and_shows_the_new_metrics(page, served) -> None:
    state = served["state"]
    n_models = len(state.models())
    first = page.locator("#threshold-list input.threshold-value").first
    first.fill("12")
    first.dispatch_event("change")
    values = [float(v) for v in page.eval_on_selector_all("#threshold-list input.threshold-value",
                                                          "els => els.map(e => e.value)")]
    assert 12.0 in values and len(values) == 3
    page.click("#retrain")
    page.wait_for_function("document.querySelector('#job-status').textContent.includes('done')", timeout=60_000)
    assert len(state.models()) == n_models + 1
    new = state.models()[-1]
    assert new.thresholds == level_order(values)  # the page sent its ascending values in the core's level order
    col = page.locator(f"#compare .model-col[data-model='{new.id}']")
    col.wait_for(timeout=10_000)
    expect = state.filter_at(float(page.input_value("#cutoff")), split=page.input_value("#split"), model_id=new.id)
    assert col.locator(".retention").inner_text() == f"{100 * expect.retention:.1f} %"
    assert page.locator("#compare .model-col").count() == 2  # side by side with the previous model
    assert page.locator(f"#models-table tr[data-model='{new.id}']").count() == 1


def test_adding_a_threshold_asks_for_the_right_count(page) -> None:
    page.fill("#new-threshold", "70")
    page.click("#add-threshold")
    assert "needs 3 thresholds, 4 given" in page.inner_text("#threshold-note")
    assert page.is_disabled("#retrain")
    page.locator("#threshold-list .remove-threshold").last.click()
    assert page.inner_text("#threshold-note") == ""
    assert not page.is_disabled("#retrain")


def test_viser_view_renders_in_chromium(browser, served) -> None:
    pg = browser.new_page(viewport={"width": 1200, "height": 800})
    try:
        pg.goto(served["viser_url"])
        pg.wait_for_selector("canvas", timeout=30_000)
        pg.get_by_text("Prediction").first.wait_for(timeout=30_000)
        pg.get_by_text("Gate probabilities").first.wait_for(timeout=30_000)
        assert pg.locator("canvas").first.bounding_box()["width"] > 400
    finally:
        pg.close()


def test_threshold_editor_shows_where_the_training_targets_lie(page, served) -> None:
    page.wait_for_selector("#threshold-bar rect.target-bin", timeout=30_000)
    problem = served["state"].problem(served["state"].default_settings())
    n_segments = len(set(problem.group_train))
    assert page.locator("#threshold-bar line.set-point").count() == n_segments
    assert "training windows per expert range" in page.inner_text("#targets-note")


def test_suggest_a_tree_shows_a_leaderboard_and_trains_a_row(page, served) -> None:
    state = served["state"]
    state.tune_workers = 1  # fold fits in the server process: no worker start-up in the test
    n_models = len(state.models())
    page.fill("#tune-budget", "30")
    page.click("#tune-start")
    page.wait_for_selector("#tune-table tbody tr", timeout=90_000)
    rows = page.locator("#tune-table tbody tr")
    assert rows.count() >= 3
    job = state.tune_jobs()[-1]
    best = job.result["leaderboard"][0]
    assert rows.first.locator("td").nth(1).inner_text() == str(best["depth"])
    assert "folds of whole segments" in page.inner_text("#tune-status")
    rows.first.locator("button.train-row").click()
    page.wait_for_function("document.querySelector('#tune-status').textContent.includes('trained: model')",
                           timeout=60_000)
    assert len(state.models()) == n_models + 1
    new = state.models()[-1]
    assert (new.depth, new.model.degree) == (best["depth"], best["degree"])
    assert state.active_model_id == new.id  # "make a trained row active" is ticked by default
    page.locator(f"#models-table tr[data-model='{new.id}']").wait_for(timeout=10_000)


# ---- the 3D view: per-browser playback, presenter, colouring -----------------------------------

def _open_view(browser, served):
    """A browser tab on the viser view and the PlaybackView the server made for it."""
    viewer = served["viewer"]
    before = set(viewer.views)
    pg = browser.new_page(viewport={"width": 1200, "height": 900})
    pg.goto(served["viser_url"])
    pg.get_by_text("Gate probabilities").first.wait_for(timeout=30_000)
    deadline = time.monotonic() + 20
    while time.monotonic() < deadline and not set(viewer.views) - before:
        time.sleep(0.05)
    (cid,) = set(viewer.views) - before
    view = viewer.view_of(cid)
    assert view.wait_ready(60)
    return pg, view


def _wait(predicate, timeout_s: float = 15.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.05)
    return False


def test_two_viewers_play_independently_one_presents_and_each_colours(browser, served) -> None:
    """Browser a is driven by clicks; viewer b is a second client (the headless probe, which
    costs no second software-WebGL page) whose view must not move with a's, then follow it."""
    from viser_probe import ViserTestClient

    viewer = served["viewer"]
    a, va = _open_view(browser, served)
    before = set(viewer.views)
    probe = ViserTestClient(viewer.port)
    try:
        probe.send_camera()
        assert _wait(lambda: set(viewer.views) - before)
        (cid,) = set(viewer.views) - before
        vb = viewer.view_of(cid)
        assert vb.wait_ready(60)
        va.set_playing(False)
        vb.set_playing(False)
        held = vb.index
        start = va.index
        for _ in range(3):
            a.get_by_role("button", name="frame ▶").click()
        assert _wait(lambda: va.index == start + 3)
        assert vb.index == held  # the other viewer's playback did not move
        # Tick "Presenter" in browser a: b follows a.
        presenter_box = "xpath=ancestor::div[1]/following-sibling::*//input"
        a.get_by_text("Presenter", exact=True).locator(presenter_box).first.check()
        assert _wait(lambda: viewer.presenter_id == va.client_id)
        a.get_by_role("button", name="frame ▶").click()
        assert _wait(lambda: vb.index == va.index and vb.following == va.client_id
                     and "following the presenter" in vb.status_md.content)
        a.get_by_text("Presenter", exact=True).locator(presenter_box).first.uncheck()
        assert _wait(lambda: vb.following is None and viewer.presenter_id is None)
        # Colour by another field in browser a: its colour bar says so, b keeps the paper's default.
        box = a.get_by_text("Colour by", exact=True).locator("xpath=ancestor::div[1]/following-sibling::*").first
        box.locator("input, select, button").first.click()
        a.get_by_role("option", name="range").click()
        assert _wait(lambda: va.colouring.field == "range")
        a.get_by_text("range (m) · per scan").first.wait_for(timeout=10_000)
        assert vb.colouring.field == "intensity"
    finally:
        probe.close()
        a.close()


# ---- one time cursor: page <-> view, state in the address --------------------------------------

def _page_view(page, served):
    """The view of the page's embedded 3D view (at the top of the page: its browser client connects
    at once, no scrolling)."""
    viewer = served["viewer"]
    assert _wait(lambda: len(viewer.views) > 0, 30)
    view = viewer.primary
    assert view.wait_ready(60)
    return view


def test_clicks_on_the_trace_and_the_filter_curve_move_the_view_and_the_page_shows_its_time(page_with_view,
                                                                                            served) -> None:
    page = page_with_view
    view = _page_view(page, served)
    view.set_playing(False)
    page.wait_for_selector("#trace .scatterlayer .point", timeout=30_000)
    points = page.locator("#trace .scatterlayer .trace").nth(1).locator(".point")  # validation windows
    target = points.nth(points.count() // 2)
    target.scroll_into_view_if_needed()
    box = target.bounding_box()
    # Plotly takes clicks on its drag layer and picks the nearest point: click where the point is drawn.
    page.mouse.move(box["x"] + box["width"] / 2, box["y"] + box["height"] / 2)
    page.mouse.click(box["x"] + box["width"] / 2, box["y"] + box["height"] / 2)
    # The view went to a validation window's time, and the page's header and address say where it is.
    p = served["state"].evaluation_points()
    val_t = set(np.round(p.t_s[p.split == "val"], 3))
    assert _wait(lambda: view.current_time_s() is not None
                 and any(abs(view.current_time_s() - t) < 0.15 for t in val_t))
    t_rel = view.current_time_s() - view._t0
    page.wait_for_function(f"document.querySelector('#view-time').textContent.includes('t = {t_rel:.1f} s')",
                           timeout=10_000)
    page.wait_for_function(f"location.search.includes('t={t_rel:.1f}')", timeout=10_000)
    assert "cutoff=" in page.evaluate("location.search") and "colour=intensity" in page.evaluate("location.search")
    # and back: the view moves on its own, the page follows
    view.step(25)
    t2 = view.current_time_s() - view._t0
    page.wait_for_function(f"document.querySelector('#view-time').textContent.includes('t = {t2:.1f} s')",
                           timeout=10_000)
    # The scatter's ring marks the window nearest the view's time, one trace moved in place.
    split = page.evaluate("document.querySelector('#split').value")
    shown = np.flatnonzero((p.split == split) | (split == "all"))
    near = shown[np.argmin(np.abs(p.t_s[shown] - view.current_time_s()))]
    ring = ("() => { const t = document.getElementById('scatter').data.filter(d => d.name === \"3D view's window\");"
            " return t.length === 1 && t[0].x.length === 1 ? [t[0].x[0], t[0].y[0]] : null; }")
    page.wait_for_function(f"(() => {{ const r = ({ring})(); return r && Math.abs(r[0] - {p.target_mmh[near]}) < 1e-9"
                           f" && Math.abs(r[1] - {p.prediction_mmh[near]}) < 1e-9; }})()", timeout=10_000)
    # A point of the filter curve: that cutoff, and the view goes to the window it lets in last.
    # Attached, not "visible": when every window has the same error probability the RMSE line is
    # flat, and a path of zero height counts as invisible.
    page.wait_for_selector("#curve .scatterlayer path.js-line", state="attached", timeout=30_000)
    page.locator("#curve").scroll_into_view_if_needed()
    # Where a point of the RMSE line is drawn (plotly picks the data point nearest the click).
    x, y, cut = page.evaluate("""() => {
        const gd = document.getElementById('curve'), L = gd._fullLayout, tr = gd.data[0];
        const k = Math.floor(tr.x.length / 2), r = gd.getBoundingClientRect();
        return [r.left + L._size.l + L.xaxis.l2p(tr.x[k]), r.top + L._size.t + L.yaxis.l2p(tr.y[k]), tr.x[k]];
    }""")
    before = view.current_time_s()
    page.mouse.move(x, y)
    page.mouse.click(x, y)
    page.wait_for_function(f"Math.abs(Number(document.querySelector('#cutoff').value) - {cut}) < 0.006", timeout=10_000)
    page.wait_for_function(f"location.search.includes('cutoff={float(page.input_value('#cutoff')):g}')", timeout=10_000)
    clicked = cut  # the page picks the window by the clicked cutoff itself, not by its 2-digit display
    cut = float(page.input_value("#cutoff"))
    p = served["state"].evaluation_points()
    err = p.error_prob[p.split == "val"]
    if np.any(err < clicked):  # the view went to the window the cutoff lets in last
        # (windows with the same error probability tie: any of them is the one let in last)
        top = np.max(err[err < clicked])
        last = p.t_s[p.split == "val"][err == top]
        assert _wait(lambda: np.min(np.abs(view.current_time_s() - last)) < 0.15)
    else:
        assert view.current_time_s() == before


def test_an_address_with_state_opens_there(browser, served) -> None:
    pg = browser.new_page(viewport={"width": 1400, "height": 1000})
    try:
        pg.goto(served["url"] + "?split=all&cutoff=0.40&t=31.5&colour=height&cmap=viridis")
        assert _wait(lambda: served["state"].cutoff == 0.4, 30)  # the address's cutoff is the shared one
        pg.wait_for_selector("body[data-ready='1']", timeout=30_000)
        view = _page_view(pg, served)
        view.set_playing(False)
        assert pg.input_value("#split") == "all" and pg.input_value("#cutoff") == "0.4"
        assert _wait(lambda: view.colouring.field == "height" and view.colouring.colour_map == "viridis", 30)
        assert _wait(lambda: abs(view.current_time_s() - view._t0 - 31.5) < 0.11, 30)
    finally:
        served["state"].set_cutoff(CUTOFF.default)
        pg.close()


# ---- rainfall serve's background start ----------------------------------------------------------

def test_the_page_shows_the_start_up_progress_then_the_model(browser, sim_session_dir, monkeypatch) -> None:
    import uvicorn

    from app.server import create_app
    from app.startup import start_in_background
    from app.state import SESSION_MODEL_NAME, InspectorState

    release = threading.Event()
    original = InspectorState.train

    def held(self, *args, **kwargs):
        kwargs["progress"](0.05, "building features")
        assert release.wait(120)
        return original(self, *args, **kwargs)

    monkeypatch.setattr(InspectorState, "train", held)
    state, startup = start_in_background(sim_session_dir, log=False)
    port = free_port()
    server = uvicorn.Server(uvicorn.Config(create_app(state, startup=startup), host="127.0.0.1", port=port,
                                           log_level="warning"))
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    pg = browser.new_page(viewport={"width": 1400, "height": 900})
    try:
        assert _wait(lambda: server.started, 20)
        pg.goto(f"http://127.0.0.1:{port}/")
        pg.wait_for_selector("body[data-ready='1']", timeout=30_000)
        banner = pg.locator("#startup")
        banner.wait_for(state="visible", timeout=10_000)
        assert "preparing the model: building features" in banner.inner_text()
        assert pg.locator("#models-table tbody tr").count() == 0
        release.set()
        banner.wait_for(state="hidden", timeout=120_000)
        pg.locator("#models-table tbody tr").first.wait_for(timeout=30_000)
        assert "default" in pg.inner_text("#models-table")
    finally:
        release.set()
        pg.close()
        startup.wait(120)
        server.should_exit = True
        thread.join(timeout=10)
        state.close()
        (sim_session_dir / SESSION_MODEL_NAME).unlink(missing_ok=True)


def test_crop_sweep_and_the_models_table_show_what_each_model_was_trained_on(page, served) -> None:
    state = served["state"]
    n_models = len(state.models())
    page.fill("#sweep-sizes", "8")
    page.click("#sweep-start")
    page.wait_for_function("document.querySelector('#sweep-status').textContent.startsWith('done')", timeout=120_000)
    row = page.locator("#sweep-table tbody tr[data-size='8']")
    assert row.count() == 1
    new = state.models()[-1]
    assert len(state.models()) == n_models + 1 and new.settings.crop_size_m == 8.0
    assert row.locator(".rmse-val").inner_text() == f"{new.metrics['val']['metrics']['rmse']:.2f}"
    assert page.locator("#sweep-plot .scatterlayer .trace").count() == 2
    cells = page.locator(f"#models-table tr[data-model='{new.id}'] td.detail")
    cells.first.wait_for(timeout=10_000)
    texts = [cells.nth(k).inner_text() for k in range(cells.count())]
    problem = state.problem(new.settings)
    assert texts[0] == "8 · z -1..4" and texts[1] == "10 / 1" and texts[3] == "none"
    assert texts[4] == f"{len(problem.y_train)} / {len(problem.y_val)}"


def test_an_exclusion_box_set_in_the_page_trains_a_model_that_records_it(page, served) -> None:
    state = served["state"]
    n_models = len(state.models())
    assert page.input_value("#exclude-boxes") == "" and page.input_value("#intensity-max") == ""  # the manifest's
    page.fill("#exclude-boxes", "1 2 3")  # flagged at the input as it is typed; nothing can be sent
    page.wait_for_selector("#exclude-boxes.invalid", timeout=5_000)
    assert "exclusion box 1: give 6 numbers" in page.inner_text("#input-note")
    assert page.is_disabled("#retrain") and page.is_disabled("#tune-start")
    assert len(state.models()) == n_models
    page.fill("#exclude-boxes", "-5 0 -1 5 5 4")
    page.fill("#intensity-max", "200")
    page.click("#retrain")
    page.wait_for_function("document.querySelector('#job-status').textContent.includes('done')", timeout=60_000)
    new = state.models()[-1]
    assert len(state.models()) == n_models + 1
    assert new.settings.exclude_boxes == ((-5.0, 0.0, -1.0, 5.0, 5.0, 4.0),)
    assert (new.settings.intensity_min, new.settings.intensity_max) == (0.0, 200.0)  # empty min: the sensor's 0
    cell = page.locator(f"#models-table tr[data-model='{new.id}'] td.detail").nth(3)
    cell.wait_for(timeout=10_000)
    assert cell.inner_text() == "1 excl. box, int. 0–200"
    assert cell.get_attribute("title") == "[-5, 0, -1, 5, 5, 4]"
    # an open end of the range reads as a one-sided bound (the one gate text of the table and the compare view)
    assert page.evaluate("gateText({exclude_boxes: [], intensity_range: [null, 250]})") == "int. ≤ 250"
    assert page.evaluate("gateText({exclude_boxes: [[0, 0, 0, 1, 1, 1]], intensity_range: [10, null]})") \
        == "1 excl. box, int. ≥ 10"
    assert page.evaluate("gateText({exclude_boxes: [], intensity_range: null})") == "none"


def test_invalid_inputs_are_flagged_at_once_with_the_rule_of_the_config(page, served) -> None:
    """A 150 m crop box is marked at the input with the rule /api/config serves, the histogram of
    the last valid dataset stays, and the crop sweep's sizes are checked against its bounds."""
    bins = page.locator("#threshold-bar rect.target-bin")
    bins.first.wait_for(timeout=30_000)
    n_bins = bins.count()
    page.fill("#crop", "150")
    page.wait_for_selector("#crop.invalid", timeout=5_000)
    assert "crop box must be > 0 and <= 100 m, got 150" in page.inner_text("#input-note")
    assert page.is_disabled("#retrain")
    page.wait_for_timeout(800)  # the targets are not asked for an invalid dataset
    assert page.locator("#threshold-bar rect.target-bin").count() == n_bins
    page.fill("#crop", "10")
    page.wait_for_function("!document.querySelector('#crop').classList.contains('invalid')", timeout=5_000)
    assert page.inner_text("#input-note") == "" and not page.is_disabled("#retrain")
    page.fill("#sweep-sizes", "6, 150")
    page.wait_for_selector("#sweep-sizes.invalid", timeout=5_000)
    assert "sizes must be > 0 and <= 100 m, got 150" in page.inner_text("#sweep-note")
    assert page.is_disabled("#sweep-start")
    page.fill("#sweep-sizes", "6, 8")
    page.wait_for_function("!document.querySelector('#sweep-start').disabled", timeout=5_000)
