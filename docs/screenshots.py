"""Regenerate the README screenshots (docs/img/) from a running inspector.

Usage::

    rainfall demo --port 8000 --viser-port 8080 &      # or: rainfall serve SESSION ...
    python3 docs/screenshots.py [--url http://127.0.0.1:8000/] [--viser-url http://127.0.0.1:8080/]
        [--time-s 160] [--out docs/img] [--no-suggest]

Drives Debian's chromium (headless, software WebGL) with Playwright for Python. ``--time-s``
moves the 3D view's playback to that time (s from the recording start) before the shot.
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


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--url", default="http://127.0.0.1:8000/")
    ap.add_argument("--viser-url", default="http://127.0.0.1:8080/")
    ap.add_argument("--time-s", type=float, default=None, help="playback time of the 3D view shot")
    ap.add_argument("--out", type=Path, default=Path(__file__).parent / "img")
    ap.add_argument("--no-suggest", dest="suggest", action="store_false",
                    help="do not run 'Suggest a tree' before the page shot")
    args = ap.parse_args(argv)
    chromium = shutil.which("chromium") or "/usr/bin/chromium"
    from playwright.sync_api import sync_playwright

    args.out.mkdir(parents=True, exist_ok=True)
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=chromium, args=CHROMIUM_ARGS)
        page = browser.new_page(viewport={"width": 1500, "height": 1900})
        page.goto(args.url)
        page.wait_for_selector("body[data-ready='1']", timeout=60_000)
        page.wait_for_function("document.querySelector('#kept').textContent !== '–'", timeout=60_000)
        if args.suggest:  # run "Suggest a tree" so the shot shows its leaderboard
            page.click("#tune-start")
            page.wait_for_selector("#tune-table tbody tr", timeout=180_000)
        page.wait_for_timeout(4000)  # let the embedded 3D view draw its first frame
        for frame in page.frames:
            _dismiss_notifications(frame)
        page.screenshot(path=str(args.out / "inspector-page.png"), full_page=True)
        page.close()

        view = browser.new_page(viewport={"width": 1500, "height": 1480})
        view.goto(args.viser_url)
        view.wait_for_selector("canvas", timeout=60_000)
        view.get_by_text("Gate probabilities").first.wait_for(timeout=60_000)
        if args.time_s is not None:
            box = view.locator("input[type='text']").first  # the playback time field (first number input)
            box.fill(f"{args.time_s:g}")
            box.press("Enter")
        view.wait_for_timeout(4000)
        _dismiss_notifications(view)
        view.screenshot(path=str(args.out / "viewer.png"))
        view.close()
        browser.close()
    print(f"wrote {args.out / 'inspector-page.png'} and {args.out / 'viewer.png'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
