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

No bad input stops the estimate: an exception in a frame step (the estimator), a recording step
(the recorder) or a disdrometer poll is caught, counted per step in :class:`FaultLog` with its
cause, and the loop goes on. If a thread does die (a bug, memory), ``status()`` says so:
``healthy`` false, ``error`` naming the thread and the exception, and ``problems`` (the
operator's list of what is wrong, in words: also a silent sensor, packets of another model, a
disdrometer that sends nothing or garbage, a recording that stopped) which the page shows and
``/api/health`` answers 503 with.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from dataclasses import dataclass

import numpy as np

from rainfall_core.live.faults import FaultLog, describe_exception
from rainfall_core.settings import DEFAULT_FRAME_RATE_HZ

DEFAULT_RING_S = 300.0
#: Seconds without a disdrometer reading after which the status says the disdrometer is silent
#: (a Parsivel2 sends one telegram per interval: 10-60 s at rain facilities).
DISDROMETER_SILENT_S = 120.0
#: Seconds between two polls of the disdrometer reader (on its own thread).
DISDROMETER_POLL_S = 0.1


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

    def __init__(self, source, estimator, *, ring_s: float = DEFAULT_RING_S,
                 frame_rate_hz: float = DEFAULT_FRAME_RATE_HZ, disdrometer=None, recorder=None) -> None:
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
        self.windows_done = 0  # frames that completed a window step (a posterior with a model)
        self.seq = 0
        self.error: str | None = None
        self.faults = FaultLog()
        #: Why a thread ended, by thread name ("ended": its source ran out, else the error).
        self.thread_end: dict[str, str] = {}
        self._latest_noise: np.ndarray | None = None
        self._fps_times: deque[float] = deque(maxlen=50)
        self._latency: deque[float] = deque(maxlen=200)
        self._cpu: deque[float] = deque(maxlen=200)
        self.started_mono = time.monotonic()

    # -- threads
    def start(self) -> LiveRunner:
        jobs = [(self._receive, "receive"), (self._work, "work")]
        if self.disdrometer is not None:
            # Its own thread: a slow serial port or a TCP connect never holds up a frame.
            jobs.append((self._follow_disdrometer, "disdrometer"))
        for target, name in jobs:
            t = threading.Thread(target=target, name=f"live-{name}", daemon=True)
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
            self.thread_end["receive"] = "ended"
        except BaseException as exc:  # noqa: BLE001 - a dead receiver is shown, never a silent page
            self.thread_end["receive"] = describe_exception(exc)
            self.error = f"the receiver thread stopped: {describe_exception(exc)}"
        finally:
            with self._mail_cv:
                self._mail_cv.notify_all()

    def _take(self):
        with self._mail_cv:
            while self._mail is None and not self._stop.is_set():
                if not self._threads[0].is_alive():
                    return None
                self._mail_cv.wait(0.2)
            frame, self._mail = self._mail, None
            self._mail_cv.notify_all()  # a lossless receiver waits for the slot
            return frame

    def _poll_disdrometer(self) -> None:
        if self.disdrometer is None:
            return
        try:
            readings = self.disdrometer.poll()
        except Exception as exc:  # noqa: BLE001 - any failure of a poll is counted, the loop goes on
            self.faults.note("disdrometer", exc)
            self.disdrometer.stats.last_error = f"disdrometer poll failed: {describe_exception(exc)}"
            return
        for t, r in readings:
            with self._lock:
                self.readings.append((t, r))
            if self.recorder is not None:
                try:
                    self.recorder.reading(t, r)
                except Exception as exc:  # noqa: BLE001
                    self.faults.note("recording", exc)

    def _follow_disdrometer(self) -> None:
        try:
            while not self._stop.wait(DISDROMETER_POLL_S):
                self._poll_disdrometer()
            self.thread_end["disdrometer"] = "ended"
        except BaseException as exc:  # noqa: BLE001
            self.thread_end["disdrometer"] = describe_exception(exc)
            self.error = f"the disdrometer thread stopped: {describe_exception(exc)}"

    def _work(self) -> None:
        try:
            self._work_loop()
            self.thread_end["work"] = "ended"
        except BaseException as exc:  # noqa: BLE001 - a dead worker is shown, never a silent page
            self.thread_end["work"] = describe_exception(exc)
            self.error = f"the frame worker thread stopped: {describe_exception(exc)}"

    def _work_loop(self) -> None:
        while not self._stop.is_set():
            frame = self._take()
            if frame is None:
                if not self._threads[0].is_alive():
                    return
                continue
            c0 = time.process_time()
            if self.recorder is not None:
                try:
                    self.recorder.frame(frame.t_s, frame.points)
                except Exception as exc:  # noqa: BLE001 - the recorder reports its own write errors
                    self.faults.note("recording", exc)
            try:
                res = self.estimator.push(frame.t_s, frame.points)
            except Exception as exc:  # noqa: BLE001 - one bad frame is counted, the next one comes
                self.faults.note("frame", exc)
                self.estimator.reset_run()
                continue
            if self.recorder is not None and hasattr(self.recorder, "estimate"):
                try:
                    self.recorder.estimate(frame.t_s, res.noise_points, res.posterior, res.window_t_s)
                except Exception as exc:  # noqa: BLE001 - the recorder reports its own write errors
                    self.faults.note("recording", exc)
            now = time.monotonic()
            step = Step(seq=self.seq, t_s=frame.t_s, n_points=res.n_points, n_noise=res.n_noise,
                        learning=res.learning, latency_s=now - frame.received_s, window_t_s=res.window_t_s,
                        posterior=res.posterior, received_s=frame.received_s)
            with self._lock:
                self.seq += 1
                self.frames_done += 1
                self.windows_done += res.posterior is not None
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
            out = {"frames": self.frames_done, "windows": self.windows_done, "frames_dropped": self.frames_dropped,
                   "frame_rate_hz": round(fps, 2),
                   "latency_ms": round(1000 * lat[len(lat) // 2], 1) if lat else None,
                   "latency_p95_ms": round(1000 * p95, 1) if p95 is not None else None,
                   "cpu_ms_per_frame": round(1000 * float(np.mean(self._cpu)), 1) if self._cpu else None,
                   "learning_background": learning, "ring_frames": len(self.steps), "ring_capacity": self.steps.maxlen,
                   "error": self.error, "source": self.source.stats.as_dict(), "faults": self.faults.as_dict(),
                   "threads": self._thread_states()}
        out["running"] = not self._stop.is_set() and all(v in ("running", "ended") for v in out["threads"].values())
        if self.disdrometer is not None:
            out["disdrometer"] = self.disdrometer.stats.as_dict()
        if self.recorder is not None:
            out["recording"] = self.recorder.stats()
        out["problems"] = self._problems(out)
        out["notes"] = [] if self.disdrometer is not None else [
            "no disdrometer: the trace shows no ground truth (give --disdrometer)"]
        out["healthy"] = not any(v not in ("running", "ended") for v in out["threads"].values())
        return out

    def _thread_states(self) -> dict[str, str]:
        """``running``, ``ended`` (its input ran out, or stopped on request) or ``failed: CAUSE``."""
        states = {}
        for t in self._threads:
            name = t.name.removeprefix("live-")
            end = self.thread_end.get(name)
            if t.is_alive():
                states[name] = "running"
            elif end == "ended" or (end is None and self._stop.is_set()):
                states[name] = "ended"
            else:
                states[name] = f"failed: {end or 'ended without a word'}"
        return states

    def _problems(self, st: dict) -> list[str]:
        """What an operator should know is wrong, one sentence each (see the module docstring)."""
        out = []
        for name, state in st["threads"].items():
            if state.startswith("failed"):
                what = {"receive": "receiving the stream", "work": "processing frames"}.get(name, f"reading the {name}")
                out.append(f"the thread {what} stopped ({state[len('failed: '):]}): restart the service")
        src = st["source"]
        if src.get("silent") and src.get("message"):
            out.append(src["message"])
        if src.get("problem"):
            out.append(src["problem"])
        for step, f in st["faults"].items():
            out.append(f"{f['count']} {step} step(s) failed, last: {f['last']}")
        dis = st.get("disdrometer")
        if dis is not None:
            if not dis.get("connected"):
                out.append(f"disdrometer not connected: {dis.get('last_error') or dis.get('description')}")
            age = None if dis.get("last_reading_wall_s") is None else time.time() - dis["last_reading_wall_s"]
            if dis.get("connected") and (age is None and time.monotonic() - self.started_mono > DISDROMETER_SILENT_S
                                         or age is not None and age > DISDROMETER_SILENT_S):
                out.append(f"no readings from the disdrometer ({dis.get('description')}) for "
                           f"{DISDROMETER_SILENT_S:.0f} s and more")
            if dis.get("rejected"):
                out.append(f"disdrometer: {dis['rejected']} telegram(s) refused, last: {dis.get('last_refused')}")
        rec = st.get("recording")
        if rec is not None and rec.get("stopped"):
            out.append(rec["stopped"])
        return out

    def health(self) -> tuple[bool, list[str]]:
        """``(healthy, problems)``: unhealthy when a thread died (``/api/health`` then answers 503)."""
        st = self.status()
        return bool(st["healthy"]), list(st["problems"])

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
