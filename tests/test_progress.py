"""Progress that moves: the pipeline's frame counter, the board of running builds, a build in the
low-priority worker process reporting across the process boundary, and jobs' texts."""

from __future__ import annotations

import threading
import time
from dataclasses import replace

from app.progress import ProgressBoard, WorkProgress, duration_text, following, time_left_text
from rainfall_core.progress import FrameCounter, counter_of


def test_a_frame_counter_sums_passes_and_reports_at_most_every_interval() -> None:
    calls: list[tuple[int, int, str]] = []
    c = FrameCounter(lambda d, t, s: calls.append((d, t, s)), total=10)
    assert list(c.wrap(range(4), "background")) == [0, 1, 2, 3]
    assert list(c.wrap(range(6), "features")) == list(range(6))
    assert calls[-1] == (10, 10, "features")  # the end is always reported
    assert len(calls) <= 6  # not once per frame
    assert counter_of(c) is c and counter_of(True) is None and counter_of(False) is None
    fresh = counter_of(lambda *a: None)
    assert isinstance(fresh, FrameCounter) and fresh.total == 0


def test_work_progress_says_queued_done_of_total_and_time_left() -> None:
    w = WorkProgress(what="features of run1 (10 m box)")
    assert w.queued and "queued, waiting for the worker" in w.text()
    w.update(0, 3800, "run1: features")
    assert not w.queued and w.eta_s is None and w.fraction == 0.0
    w.started_s = time.monotonic() - 10.0  # 10 s for the first 1,000 frames
    w.update(1000, 3800, "run1: features")
    assert abs(w.eta_s - 28.0) < 1.0
    assert w.text() == "features of run1 (10 m box) · 1,000 / 3,800 frames, ~28 s left"
    w.update(1000, 3800, "run1: background")
    assert w.text().startswith("features of run1 (10 m box) · background · 1,000 / 3,800 frames")
    snap = w.snapshot()
    assert snap["done"] == 1000 and snap["total"] == 3800 and snap["queued"] is False
    assert duration_text(100) == "~2 min" and duration_text(4) == "~4 s"
    assert time_left_text(time.monotonic() - 20.0, 0.5) == ", ~20 s left"
    assert time_left_text(time.monotonic(), 0.5) == ""


def test_following_reports_a_builds_progress_while_the_block_runs() -> None:
    board = ProgressBoard()
    entry = board.open(("problem", 1), "features")
    seen: list[str] = []
    with following(lambda: board.get(("problem", 1)), lambda p: seen.append(p.text()), interval_s=0.02):
        for done in (10, 20, 30):
            board.update(("problem", 1), done, 100, "features")
            time.sleep(0.06)
    board.close(("problem", 1))
    assert board.get(("problem", 1)) is None and entry.done == 30
    assert any("20 / 100 frames" in t for t in seen)


def test_an_isolated_build_reports_its_frames_across_the_process_and_waits_queued(sim_session_dir, tmp_path,
                                                                                  monkeypatch) -> None:
    """Builds in the state's worker process (rainfall serve): their frames read reach the board
    while they run, and a second build waits *queued* for the one worker."""
    monkeypatch.setenv("LIDAR_RAINFALL_CACHE", str(tmp_path / "cache"))  # nothing cached: real builds
    from app.state import InspectorState
    from rainfall_core.io.session import load_session

    state = InspectorState([load_session(sim_session_dir)])
    state.isolate_builds()
    base = state.default_settings()
    a, b = replace(base, crop_size_m=7.0), replace(base, crop_size_m=9.0)
    seen: dict[str, list] = {"a": [], "b": []}
    done = threading.Event()

    def watch() -> None:
        while not done.is_set():
            for name, s in (("a", a), ("b", b)):
                p = state.build_progress(s, "stationary")
                if p is not None:
                    seen[name].append((p.queued, p.done, p.total))
            time.sleep(0.05)

    watcher = threading.Thread(target=watch, daemon=True)
    watcher.start()
    try:
        tb = threading.Thread(target=state.frame_table, args=(b, "stationary"), daemon=True)
        ta = threading.Thread(target=state.frame_table, args=(a, "stationary"), daemon=True)
        ta.start()
        time.sleep(0.3)
        tb.start()
        ta.join(300)
        tb.join(300)
    finally:
        done.set()
        watcher.join(5)
        state.close()
    assert any(q for q, _, _ in seen["b"]), "the second build never said it was queued"
    for name in ("a", "b"):
        moving = [(d, t) for q, d, t in seen[name] if not q and t > 0]
        assert moving and any(0 < d < t for d, t in moving), f"build {name} showed no frames in progress: {seen[name]}"
    assert state.build_progress(a) is None  # the board forgets finished builds


def test_a_training_job_reports_frames_then_nodes_and_a_queued_job_says_behind_what(sim_session_dir, tmp_path,
                                                                                    monkeypatch) -> None:
    monkeypatch.setenv("LIDAR_RAINFALL_CACHE", str(tmp_path / "cache"))
    from app.state import InspectorState
    from rainfall_core.io.session import load_session
    from rainfall_core.model import ModelConfig

    state = InspectorState([load_session(sim_session_dir)])
    stages: list[tuple[float, str]] = []
    try:
        first = state.submit_training(ModelConfig(), replace(state.default_settings(), crop_size_m=11.0))
        second = state.submit_training(ModelConfig(depth=1), state.default_settings())
        assert second.stage == f"queued behind {first.id}"
        while first.status in ("queued", "running"):
            stages.append((first.progress, first.stage))
            time.sleep(0.02)
        assert second.future is not None
        second.future.result(timeout=300)
    finally:
        state.close()
    assert first.status == "done", first.error
    building = [(f, s) for f, s in stages if s.startswith("building features")]
    assert any(" frames" in s and 0 < f < 0.8 for f, s in building), building[-5:]
    assert any(s.startswith("training") and " nodes" in s for _, s in stages)
