"""The live loop: a source's frames through the streaming core into a ring buffer.

``LiveRunner(source, estimator)`` runs two threads: the receiver (``source.frames``), which
hands each revolution over through a one-slot mailbox (a newer frame replaces one not yet taken:
counted in ``frames_dropped``, so a slow machine falls behind by at most one frame and memory
stays bounded; a source replayed as fast as possible, ``source.lossless``, waits for the
worker instead, so every frame of a recording is processed), and the worker, which pushes
frames through the estimator and appends a :class:`Step` per frame to the ring buffer (the last
``ring_s`` seconds). Readers take snapshots
(``status()``, ``trace(since)``, ``latest_noise()``); nothing a reader does blocks the loop.

Disdrometer readings (``disdrometer``: an object with ``poll() -> list[(t_s, rate_mmh)]`` and
``stats``) are kept in their own ring buffer and drawn on the same trace. ``recorder`` (an
object with ``frame(t_s, points)``, ``reading(t_s, rate)``, ``close()``) sees every frame and
reading.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from dataclasses import dataclass

import numpy as np

from rainfall_core.errors import RainfallError

DEFAULT_RING_S = 300.0


@dataclass
class Step:
    """One processed frame (JSON-able through ``as_dict``)."""

    seq: int
    t_s: float
    n_points: int
    n_noise: int
    learning: bool
    latency_s: float
    window_t_s: float | None = None
    posterior: dict | None = None
    received_s: float = 0.0  # monotonic time the frame's last packet arrived (this process)

    def as_dict(self, *, pdf: bool = False) -> dict:
        d: dict = {"seq": self.seq, "t_s": self.t_s, "n_points": self.n_points, "n_noise": self.n_noise,
             "learning": self.learning, "latency_ms": round(1000 * self.latency_s, 1), "window_t_s": self.window_t_s}
        if self.posterior is not None:
            p = self.posterior if pdf else {k: v for k, v in self.posterior.items() if k not in ("pdf", "grid_mmh")}
            d["posterior"] = p
        return d


class LiveRunner:
    """See the module docstring. ``start()``, ``stop()``; thread-safe readers."""

    def __init__(self, source, estimator, *, ring_s: float = DEFAULT_RING_S, frame_rate_hz: float = 10.0,
                 disdrometer=None, recorder=None) -> None:
        self.source = source
        self.estimator = estimator
        self.disdrometer = disdrometer
        self.recorder = recorder
        n = max(int(ring_s * frame_rate_hz), 10)
        self.steps: deque[Step] = deque(maxlen=n)
        self.readings: deque[tuple[float, float]] = deque(maxlen=max(int(ring_s * 10), 100))
        self._lock = threading.Lock()
        self._new_step = threading.Condition(self._lock)
        self._mail: object = None
        self._mail_cv = threading.Condition()
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self.frames_dropped = 0
        self.frames_done = 0
        self.seq = 0
        self.error: str | None = None
        self._latest_noise: np.ndarray | None = None
        self._fps_times: deque[float] = deque(maxlen=50)
        self._latency: deque[float] = deque(maxlen=200)
        self._cpu: deque[float] = deque(maxlen=200)
        self.started_mono = time.monotonic()

    # -- threads
    def start(self) -> LiveRunner:
        for target, name in ((self._receive, "live-receive"), (self._work, "live-work")):
            t = threading.Thread(target=target, name=name, daemon=True)
            t.start()
            self._threads.append(t)
        return self

    def stop(self, timeout: float = 5.0) -> None:
        self._stop.set()
        with self._mail_cv:
            self._mail_cv.notify_all()
        for t in self._threads:
            t.join(timeout)
        try:
            self.source.close()
        finally:
            if self.recorder is not None:
                self.recorder.close()

    def _receive(self) -> None:
        try:
            lossless = bool(getattr(self.source, "lossless", False))
            for frame in self.source.frames(self._stop):
                with self._mail_cv:
                    while lossless and self._mail is not None and not self._stop.is_set():
                        self._mail_cv.wait(0.2)
                    if self._mail is not None:
                        self.frames_dropped += 1
                    self._mail = frame
                    self._mail_cv.notify()
        except Exception as exc:  # noqa: BLE001 - shown in the status line, never a dead page
            self.error = f"source failed: {exc}"
        finally:
            with self._mail_cv:
                self._mail_cv.notify_all()

    def _take(self):
        with self._mail_cv:
            while self._mail is None and not self._stop.is_set():
                if not self._threads[0].is_alive():
                    return None
                self._mail_cv.wait(0.2)
                self._poll_disdrometer()
            frame, self._mail = self._mail, None
            self._mail_cv.notify_all()  # a lossless receiver waits for the slot
            return frame

    def _poll_disdrometer(self) -> None:
        if self.disdrometer is None:
            return
        try:
            for t, r in self.disdrometer.poll():
                with self._lock:
                    self.readings.append((t, r))
                if self.recorder is not None:
                    self.recorder.reading(t, r)
        except RainfallError as exc:
            self.disdrometer.stats.last_error = str(exc)

    def _work(self) -> None:
        while not self._stop.is_set():
            frame = self._take()
            if frame is None:
                if not self._threads[0].is_alive():
                    return
                continue
            c0 = time.process_time()
            try:
                if self.recorder is not None:
                    self.recorder.frame(frame.t_s, frame.points)
                res = self.estimator.push(frame.t_s, frame.points)
            except RainfallError as exc:
                self.error = str(exc)
                continue
            self._poll_disdrometer()
            now = time.monotonic()
            step = Step(seq=self.seq, t_s=frame.t_s, n_points=res.n_points, n_noise=res.n_noise,
                        learning=res.learning, latency_s=now - frame.received_s, window_t_s=res.window_t_s,
                        posterior=res.posterior, received_s=frame.received_s)
            with self._lock:
                self.seq += 1
                self.frames_done += 1
                self.steps.append(step)
                if res.noise_points is not None:
                    self._latest_noise = res.noise_points
                self._fps_times.append(now)
                self._latency.append(step.latency_s)
                self._cpu.append(time.process_time() - c0)
                self._new_step.notify_all()

    # -- readers
    def status(self) -> dict:
        with self._lock:
            fps = 0.0
            if len(self._fps_times) >= 2:
                span = self._fps_times[-1] - self._fps_times[0]
                fps = (len(self._fps_times) - 1) / span if span > 0 else 0.0
            lat = sorted(self._latency)
            p95 = lat[int(0.95 * (len(lat) - 1))] if lat else None
            learning = bool(self.steps and self.steps[-1].learning)
            out = {"frames": self.frames_done, "frames_dropped": self.frames_dropped, "frame_rate_hz": round(fps, 2),
                   "latency_ms": round(1000 * lat[len(lat) // 2], 1) if lat else None,
                   "latency_p95_ms": round(1000 * p95, 1) if p95 is not None else None,
                   "cpu_ms_per_frame": round(1000 * float(np.mean(self._cpu)), 1) if self._cpu else None,
                   "learning_background": learning, "ring_frames": len(self.steps), "ring_capacity": self.steps.maxlen,
                   "error": self.error, "source": self.source.stats.as_dict(), "running": not self._stop.is_set()}
        if self.disdrometer is not None:
            out["disdrometer"] = self.disdrometer.stats.as_dict()
        if self.recorder is not None:
            out["recording"] = self.recorder.stats()
        return out

    def trace(self, since_seq: int = -1, *, limit: int = 5000, wait_s: float = 0.0) -> dict:
        """Steps with ``seq > since_seq`` (oldest first, at most ``limit``) and the readings.

        ``wait_s`` > 0: wait up to that long for a first new step (a long poll: the page sees a
        frame as soon as it is processed, not at its next poll)."""
        with self._lock:
            if wait_s > 0 and not (self.steps and self.steps[-1].seq > since_seq):
                self._new_step.wait_for(lambda: bool(self.steps) and self.steps[-1].seq > since_seq or
                                        self._stop.is_set(), timeout=wait_s)
            steps = [s for s in self.steps if s.seq > since_seq][-limit:]
            readings = list(self.readings)
        return {"steps": [s.as_dict() for s in steps], "readings": readings}

    def step(self, seq: int | None = None) -> dict | None:
        """One step with its mixture pdf (the latest window step when ``seq`` is None)."""
        with self._lock:
            if seq is None:
                for s in reversed(self.steps):
                    if s.posterior is not None:
                        return s.as_dict(pdf=True)
                return None
            for s in self.steps:
                if s.seq == seq:
                    return s.as_dict(pdf=True)
        return None

    def latest_noise(self) -> np.ndarray | None:
        with self._lock:
            return self._latest_noise
