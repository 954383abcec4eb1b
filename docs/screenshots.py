"""Regenerate the README screenshots (docs/img/) from a running inspector.

Usage::

    rainfall demo --port 8000 --viser-port 8080 &      # or: rainfall serve SESSION ...
    python3 docs/screenshots.py [--url http://127.0.0.1:8000/] [--viser-url http://127.0.0.1:8080/]
        [--time-s 640] [--change-s 104] [--sweep 6,8,10,15] [--out docs/img] [--no-suggest]
        [--only page|view]

Drives Debian's chromium (headless, software WebGL) with Playwright for Python and writes

- ``inspector-page.png``: the whole page after *Suggest a tree* and a crop sweep, two models
  ticked for comparison, the 3D view at ``--time-s``;
- ``viewer.png``: the 3D view at ``--time-s`` (s from the recording start);
- ``viewer-uncertain.png``: the 3D view at ``--change-s``, a window across a set-point change
  (the panel says *uncertain*, the trace shades the change);
- ``viewer-compare.png``: the compare layout, the first and the last segment side by side;
- ``inspector-mismatch.png``: the top of the page after the view's crop box went to 15 m with
  the 10 m model active (the note and its fixes instead of a number); the view goes back to
  its crop box afterwards.
"""

from __future__ import annotations

import argparse
import shutil
import sys
from pathlib import Path

CHROMIUM_ARGS = ["--no-sandbox", "--disable-gpu", "--disable-background-networking", "--disable-component-update",
                 "--disable-sync", "--no-first-run"]


def _dismiss_notifications(frame) -> None:
    """Close viser's "software WebGL" toast: headless chromium has no GPU, users' browsers do."""
    buttons = frame.locator(".mantine-Notification-root button")
    for i in range(buttons.count()):
        buttons.nth(i).click()
    frame.wait_for_timeout(500)


def _input_after(frame, label: str):
    """The input of a viser GUI row labelled ``label`` (its number field for a slider)."""
    return frame.get_by_text(label, exact=True).locator("xpath=ancestor::div[1]/following-sibling::*//input").last


def _set(frame, label: str, value: str) -> None:
    box = _input_after(frame, label)
    box.fill(value, timeout=120_000)  # a busy machine's software-rendered view answers slowly
    box.press("Enter", timeout=120_000)


def _collapse(frame, *folders: str) -> None:
    """Fold GUI folders so that the Model panels below them are on screen."""
    for name in folders:
        frame.get_by_text(name, exact=True).first.click()
        frame.wait_for_timeout(300)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--url", default="http://127.0.0.1:8000/")
    ap.add_argument("--viser-url", default="http://127.0.0.1:8080/")
    ap.add_argument("--time-s", type=float, default=640.0, help="playback time of the 3D view shots")
    ap.add_argument("--change-s", type=float, default=104.0, help="a time just after a set-point change")
    ap.add_argument("--sweep", default="6,8,10,15", help="crop-box sizes of the sweep before the page shot")
    ap.add_argument("--out", type=Path, default=Path(__file__).parent / "img")
    ap.add_argument("--no-suggest", dest="suggest", action="store_false",
                    help="do not run 'Suggest a tree' before the page shot")
    ap.add_argument("--only", choices=("page", "view"), default=None,
                    help="only the page's shots (inspector-*.png) or only the 3D view's (viewer*.png)")
    args = ap.parse_args(argv)
    chromium = shutil.which("chromium") or "/usr/bin/chromium"
    from playwright.sync_api import sync_playwright

    args.out.mkdir(parents=True, exist_ok=True)
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=chromium, args=CHROMIUM_ARGS)
        if args.only != "view":
            _shoot_page(browser, args)
        if args.only != "page":
            _shoot_view(browser, args)
        browser.close()
    print(f"wrote the {args.only or 'page and view'} screenshots in {args.out}")
    return 0


def _shoot_page(browser, args) -> None:
    """inspector-page.png and inspector-mismatch.png."""
    page = browser.new_page(viewport={"width": 1500, "height": 1900})
    page.goto(args.url)
    page.wait_for_selector("body[data-ready='1']", timeout=120_000)
    page.wait_for_function("document.querySelector('#kept').textContent !== '–'", timeout=120_000)
    frame = next(f for f in page.frames if f.url.startswith(args.viser_url.rstrip("/")))
    frame.get_by_text("Gate probabilities").first.wait_for(timeout=120_000)
    _set(frame, "Time (s)", f"{args.time_s:g}")
    if args.suggest:  # run "Suggest a tree" so the shot shows its leaderboard
        page.click("#tune-start")
        page.wait_for_selector("#tune-table tbody tr", timeout=300_000)
    if args.sweep:
        page.fill("#sweep-sizes", args.sweep.replace(",", ", "))
        page.click("#sweep-start")
        page.wait_for_function("document.querySelector('#sweep-status').textContent.startsWith('done')",
                               timeout=900_000)
    page.wait_for_timeout(3000)  # the models table is redrawn with the sweep's models
    boxes = page.locator("#models-table .compare-box")
    if boxes.count() > 1:  # the active model and the last one beside it
        boxes.last.check()
        page.wait_for_function("document.querySelectorAll('#compare .model-col').length >= 2", timeout=60_000)
    page.wait_for_timeout(5000)  # the compare charts and the embedded 3D view draw
    for f in page.frames:
        _dismiss_notifications(f)
    page.screenshot(path=str(args.out / "inspector-page.png"), full_page=True)

    # The crop box of the view at 15 m with the 10 m model: the note instead of a number.
    _set(frame, "Crop box (m)", "15")
    page.locator("#view-mismatch-note").wait_for(state="visible", timeout=300_000)
    page.wait_for_timeout(3000)
    page.screenshot(path=str(args.out / "inspector-mismatch.png"), clip={"x": 0, "y": 0, "width": 1500,
                                                                          "height": 820})
    _set(frame, "Crop box (m)", "10")
    page.locator("#view-mismatch").wait_for(state="hidden", timeout=300_000)
    page.close()


def _shoot_view(browser, args) -> None:
    """viewer.png, viewer-uncertain.png and viewer-compare.png."""
    view = browser.new_page(viewport={"width": 1500, "height": 1480})
    view.goto(args.viser_url)
    view.wait_for_selector("canvas", timeout=60_000)
    view.get_by_text("Gate probabilities").first.wait_for(timeout=60_000)
    _set(view, "Time (s)", f"{args.time_s:g}")
    view.wait_for_timeout(4000)
    _dismiss_notifications(view)
    view.screenshot(path=str(args.out / "viewer.png"))
    _set(view, "Time (s)", f"{args.change_s:g}")
    _collapse(view, "Playback", "View", "Colour")
    view.get_by_text("uncertain").first.wait_for(timeout=30_000)
    view.wait_for_timeout(3000)
    view.screenshot(path=str(args.out / "viewer-uncertain.png"))
    _collapse(view, "Playback", "View", "Colour", "Compare")  # unfold them again, open Compare
    box = _input_after(view, "Side by side")
    box.check()  # first: a slot changed while the box is unticked resets the layout
    view.wait_for_timeout(1000)
    for label, pick in (("Slot 1", 0), ("Slot 2", -1)):  # the first and the last segment side by side
        slot = view.get_by_text(label, exact=True).locator(
            "xpath=ancestor::div[1]/following-sibling::*").locator("input:not([type='hidden'])").first
        slot.click()
        options = view.get_by_role("option")
        names = [options.nth(i).inner_text() for i in range(options.count())]
        segment = [n for n in names if n not in ("none", "current time")][pick]
        view.get_by_role("option", name=segment, exact=True).click()
        view.wait_for_timeout(1500)
    view.mouse.move(10, 10)  # no tooltip in the shot
    view.wait_for_timeout(6000)
    _dismiss_notifications(view)
    view.screenshot(path=str(args.out / "viewer-compare.png"))
    box.uncheck()
    view.close()


if __name__ == "__main__":
    sys.exit(main())
