"""The inspector page in a real browser (Debian chromium driven by Playwright for Python): the
uncertainty-filter explorer, the threshold editor with retraining, the embedded viser view."""

from __future__ import annotations

import shutil
import threading
import time

import pytest

from netutil import free_port

pytestmark = pytest.mark.browser

CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
CHROMIUM_ARGS = ["--no-sandbox", "--disable-gpu", "--disable-background-networking", "--disable-component-update",
                 "--disable-sync", "--no-first-run"]



@pytest.fixture(scope="module")
def served(sim_session_dir):
    """uvicorn (page + API) and the viser viewer over the simulated session, on free ports."""
    import uvicorn

    from app.server import create_app
    from app.state import InspectorState, TrainSpec
    from app.viewer import InspectorViewer
    from rainfall_core.io.session import load_session
    from rainfall_core.model import default_thresholds

    state = InspectorState([load_session(sim_session_dir)])
    state.train(TrainSpec(depth=2, thresholds=tuple(default_thresholds(2)), settings=state.default_settings(),
                          name="default"), activate=True)
    viewer = InspectorViewer(state, port=free_port())  # one playback per browser
    port = free_port()
    server = uvicorn.Server(uvicorn.Config(create_app(state, viser_port=viewer.port), host="127.0.0.1", port=port,
                                           log_level="warning"))
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    deadline = time.monotonic() + 20
    while not server.started and time.monotonic() < deadline:
        time.sleep(0.05)
    assert server.started
    yield {"url": f"http://127.0.0.1:{port}/", "viser_url": f"http://127.0.0.1:{viewer.port}/", "state": state,
           "viewer": viewer}
    server.should_exit = True
    thread.join(timeout=10)
    viewer.stop()
    state.close()


@pytest.fixture(scope="module")
def browser():
    sync_api = pytest.importorskip("playwright.sync_api")
    if not shutil.which("chromium") and not __import__("os").path.exists(CHROMIUM):
        pytest.skip("Debian chromium is not installed")
    with sync_api.sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        yield b
        b.close()


@pytest.fixture()
def page(browser, served):
    pg = browser.new_page(viewport={"width": 1400, "height": 1000})
    errors: list[str] = []
    pg.on("pageerror", lambda exc: errors.append(str(exc)))
    external: list[str] = []
    pg.on("request", lambda req: external.append(req.url) if not req.url.startswith(("http://127.0.0.1", "ws://127.0.0.1",
                                                                                      "data:", "blob:", "about:")) else None)
    pg.goto(served["url"])
    pg.wait_for_selector("body[data-ready='1']", timeout=30_000)
    pg.wait_for_function("document.querySelector('#kept').textContent !== '–'", timeout=30_000)
    yield pg
    assert errors == [], errors
    assert external == [], f"the page loaded something from outside: {external}"
    pg.close()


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
    assert sorted(new.thresholds) == sorted(values)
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
