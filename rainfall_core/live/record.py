"""``--record DIR``: a live run written as a session directory, so a facility demo becomes data.

Layout (``rainfall features DIR`` and ``rainfall serve DIR`` read it as is)::

    DIR/
      session.toml        one recording, one segment over the whole run, [features] defaults
      disdrometer.csv     time,rain_rate_mmh of the readings received (header only without one)
      bags/live/          ROS 2 MCAP bag: /lidar/points (x y z intensity ring return_type) and, with a
                          model, the estimate topics of ``io.estimate_topics`` (/rainfall/noise: the
                          noise points the features were made of, /rainfall/estimate,
                          /rainfall/error_probability, /rainfall/gate_probabilities,
                          /rainfall/expert_weights, /rainfall/disdrometer, /rainfall/boxes), so the
                          run opens in Foxglove with the shipped layout

The cloud is written cropped to the record box (default: the estimator's crop box grown by
``margin_m`` on every side), never the full cloud: a full VLS-128 frame is ~4-5 MB, ~25 GB per
10 minutes. The bag appears on a clean close (``io.bagwriter``); the manifest and CSV are
written last, atomically, so an interrupted run leaves no session that looks complete.

A write that fails (a full disk, an I/O error) stops the recording, not the estimate: the
recorder frees the space it reserved when it started (``RESERVE_BYTES``, a hidden file beside
the bag), closes the bag at the last chunk on disk (``BagWriter(durable=True).salvage``, which
first retries the chunk that failed), writes the CSV and the manifest of what it holds, and says
so in its status (``stopped``). ``close()`` defers Ctrl-C and SIGTERM until the session is
complete, so an interrupt at any moment keeps what was written.
"""

from __future__ import annotations

import contextlib
import os
import signal
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from rainfall_core.preprocess import CropBox, crop

TOPIC = "/lidar/points"
RECORDING = "live"
#: Space set aside when a recording starts, freed to finish the session when the disk fills up:
#: the bag's summary (~100 bytes per 1 MiB chunk), the disdrometer CSV (~30 bytes per reading)
#: and the manifest of a day's recording fit in it many times over.
RESERVE_BYTES = 16 * 2**20
RESERVE_NAME = ".recording-reserve"


#: Metres the recorded cloud reaches beyond the estimator's crop box on every side.
RECORD_MARGIN_M = 1.0


def record_box(box: CropBox, margin_m: float = RECORD_MARGIN_M) -> CropBox:
    """The box a live recording keeps: the crop box grown by ``margin_m`` on every side."""
    return CropBox(size_m=box.size_m + 2 * margin_m, z_min_m=box.z_min_m - margin_m, z_max_m=box.z_max_m + margin_m)


@contextlib.contextmanager
def deferred_interrupts() -> Iterator[None]:
    """Hold Ctrl-C and SIGTERM until the block is done (then they act as usual); only in the
    main thread, where Python runs its signal handlers."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    caught: list[signal.Signals] = []
    previous = {sig: signal.signal(sig, lambda signum, _frame: caught.append(signal.Signals(signum)))
                for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        if caught:
            handler = previous[caught[0]]
            if callable(handler):
                handler(caught[0], None)
            elif caught[0] == signal.SIGINT:
                raise KeyboardInterrupt


class SessionRecorder:
    """Writes frames and disdrometer readings (thread-safe) and the manifest on ``close``."""

    def __init__(self, out_dir: str | Path, *, box: CropBox, sensor: str, frame_rate_hz: float,
                 noise: str = "background", margin_m: float = RECORD_MARGIN_M, name: str = "live-recording",
                 reserve_bytes: int = RESERVE_BYTES, model=None, window_s: float = 0.0) -> None:
        from rainfall_core.fileio import check_output_dir
        from rainfall_core.io.bagwriter import BagWriter
        self.root = Path(out_dir).absolute()
        #: The model whose estimates are recorded beside the clouds (None: clouds and readings only).
        self.model, self.window_s, self.crop = model, float(window_s), box
        check_output_dir(self.root, option="--record", force_option=None)
        self.root.mkdir(parents=True, exist_ok=True)
        self.box = record_box(box, margin_m)
        self.sensor, self.frame_rate_hz, self.noise, self.name = sensor, frame_rate_hz, noise, name
        self.bag_path = self.root / "bags" / RECORDING
        self.bag_path.parent.mkdir(parents=True, exist_ok=True)
        self._reserve = self.root / RESERVE_NAME
        self._reserve_space(reserve_bytes)
        self._bag = BagWriter(self.bag_path, fmt="mcap", durable=True)
        self._bag.open()
        self._lock = threading.Lock()
        self.frames = 0
        self.bytes = 0
        self.first_s: float | None = None
        self.last_s: float | None = None
        self.readings: list[tuple[float, float]] = []
        self.closed = False
        self._boxes_written = False
        #: Why the recording stopped before the end (a write error), in words; None while recording.
        self.stopped: str | None = None
        self.result: Path | None = None

    def _reserve_space(self, n_bytes: int) -> None:
        from rainfall_core.errors import ConfigError
        if n_bytes <= 0:
            return
        try:
            fd = os.open(self._reserve, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
            try:
                os.posix_fallocate(fd, 0, n_bytes)
            finally:
                os.close(fd)
        except OSError as exc:
            self._reserve.unlink(missing_ok=True)
            raise ConfigError(f"--record {self.root}: cannot set aside {n_bytes / 2**20:.0f} MiB to finish the "
                              f"session if the disk fills up ({exc.strerror}): free some space") from None

    def _free_reserve(self) -> None:
        self._reserve.unlink(missing_ok=True)

    def frame(self, t_s: float, points: np.ndarray) -> None:
        inside = crop(points, self.box)
        names = inside.dtype.names or ()
        cols = {k: inside[k] for k in ("x", "y", "z", "intensity", "ring", "return_type") if k in names}
        arr = np.empty(len(inside), dtype=[(k, inside.dtype[k]) for k in cols])
        for k, v in cols.items():
            arr[k] = v
        from rainfall_core.io.bagwriter import BagWriteError
        with self._lock:
            if self.closed or (self.last_s is not None and t_s <= self.last_s):
                return
            try:
                self._bag.write_cloud(TOPIC, arr, stamp_ns=int(round(t_s * 1e9)), frame_id="lidar")
            except BagWriteError as exc:
                self.frames += 1  # in the chunk that failed: salvage retries it
                self.last_s = t_s
                self.first_s = t_s if self.first_s is None else self.first_s
                self._stop_on_error(exc)
                return
            self.frames += 1
            self.bytes += arr.nbytes
            self.first_s = t_s if self.first_s is None else self.first_s
            self.last_s = t_s

    def estimate(self, t_s: float, noise_points: np.ndarray | None, posterior: dict | None,
                 window_t_s: float | None) -> None:
        """Record one processed frame's estimate topics: the noise points, and the window's
        estimate when the frame completed one (``io.estimate_topics``)."""
        if self.model is None:
            return
        from rainfall_core import settings as S
        from rainfall_core.io import estimate_topics as T
        from rainfall_core.io.bagwriter import BagWriteError
        stamp = int(round(t_s * 1e9))
        support = tuple(float(v) for v in self.model.support)
        msgs: list[tuple[str, str, Any]] = []
        if noise_points is not None:
            names = noise_points.dtype.names or ()
            cols = [k for k in ("x", "y", "z", "intensity") if k in names]
            msgs.append(("cloud", T.NOISE_TOPIC, {k: np.asarray(noise_points[k], np.float32) for k in cols}))
        if posterior is not None:
            fields = T.window_fields(T.live_row(posterior, support), thresholds_mmh=self.model.thresholds_,
                                     expert_ranges_mmh=self.model.expert_ranges_, support_mmh=support,
                                     window_center_s=float(window_t_s if window_t_s is not None else t_s),
                                     window_duration_s=self.window_s, cutoff=S.CUTOFF.default)
            msgs += [("estimate", topic, fields[topic]) for topic in T.WINDOW_TOPICS]
        with self._lock:
            if self.closed:
                return
            try:
                if not self._boxes_written:
                    self._boxes_written = True
                    ts = T.register_types(self._bag.typestore)
                    self._bag.write_message(T.BOXES_TOPIC, T.MSG_MARKER_ARRAY,
                                            T.marker_array(ts, T.scene_boxes(self.crop), stamp), stamp)
                for kind, topic, value in msgs:
                    if kind == "cloud":
                        self._bag.write_cloud(topic, value, stamp_ns=stamp, frame_id=T.FRAME_ID)
                    else:
                        self._write_estimate(topic, value, stamp)
            except BagWriteError as exc:
                self._stop_on_error(exc)

    def _write_estimate(self, topic: str, fields: dict, stamp_ns: int) -> None:
        from rainfall_core.io import estimate_topics as T
        ts = T.register_types(self._bag.typestore)
        self._bag.write_message(topic, T.msgtype(topic), T.ros_message(ts, topic, fields, stamp_ns), stamp_ns)

    def _stop_on_error(self, exc: BaseException) -> None:
        """A write failed: finish the session with what is on disk (lock held)."""
        cause = exc.__cause__ if isinstance(exc.__cause__, OSError) else exc
        why = getattr(cause, "strerror", None) or str(cause)
        self._free_reserve()
        try:
            kept = self._bag.salvage()
        except Exception as err:  # noqa: BLE001 - nothing could be kept: say so
            self.closed = True
            self.frames = 0
            self.stopped = (f"recording stopped: {why} on {self.root}; the bag could not be finished ({err}), "
                            f"nothing was kept")
            return
        if kept < self.frames:
            self.frames = kept
        try:
            self.result = self._finish()
            self.stopped = (f"recording stopped: {why} on {self.root} after {self.frames} frames; the session there "
                            f"holds them (rainfall features {self.root}); the estimate goes on")
        except OSError as err:
            self.stopped = (f"recording stopped: {why} on {self.root} after {self.frames} frames; the bag is complete "
                            f"but the manifest could not be written ({err.strerror or err})")
        self.closed = True

    def reading(self, t_s: float, rate_mmh: float) -> None:
        from rainfall_core.io import estimate_topics as T
        from rainfall_core.io.bagwriter import BagWriteError
        with self._lock:
            if self.closed:
                return
            if not self.readings or t_s > self.readings[-1][0]:
                self.readings.append((float(t_s), float(rate_mmh)))
                if self.model is not None:
                    try:
                        self._write_estimate(T.DISDROMETER_TOPIC, {"rate_mmh": float(rate_mmh)}, int(round(t_s * 1e9)))
                    except BagWriteError as exc:
                        self._stop_on_error(exc)

    def stats(self) -> dict:
        """Frames and point bytes written so far, the rate (MB per minute of stream), and why the
        recording stopped early (``stopped``, None while it records)."""
        with self._lock:
            span = (self.last_s - self.first_s) if self.first_s is not None and self.last_s is not None else 0.0
            rate = self.bytes / 2**20 / (span / 60.0) if span > 0 else None
            return {"dir": str(self.root), "frames": self.frames, "mb": round(self.bytes / 2**20, 1),
                    "mb_per_min": None if rate is None else round(rate, 1), "stopped": self.stopped}

    def close(self) -> Path | None:
        """Finish the bag and write the CSV and manifest (None when no frame was recorded).

        Ctrl-C and SIGTERM wait until this is done (:func:`deferred_interrupts`)."""
        with deferred_interrupts(), self._lock:
            if self.closed:
                return self.result
            self.closed = True
            try:
                if self.frames == 0 or self.first_s is None or self.last_s is None:
                    self._bag.abort()  # nothing appears
                    return None
                try:
                    self._bag.close()
                except OSError as exc:  # the summary did not fit: free the reserve, keep what is on disk
                    self._free_reserve()
                    self._bag.failed = exc.strerror or str(exc)
                    self.frames = min(self.frames, self._bag.salvage())
                self.result = self._finish()
                return self.result
            finally:
                self._free_reserve()

    def _finish(self) -> Path:
        """The disdrometer CSV and the manifest of the closed bag (lock held)."""
        from rainfall_core.io.session import (
            DisdrometerSource,
            Recording,
            Segment,
            Session,
            Topics,
            write_session_manifest,
        )
        from rainfall_core.simulation.disdrometer import write_disdrometer_csv
        assert self.first_s is not None and self.last_s is not None
        t = np.array([r[0] for r in self.readings], dtype=np.float64)
        r = np.array([r[1] for r in self.readings], dtype=np.float64)
        write_disdrometer_csv(self.root / "disdrometer.csv", t, r)
        end = self.last_s + 1.0 / self.frame_rate_hz
        session = Session(root=self.root, name=self.name, sensor=self.sensor, frame_rate_hz=self.frame_rate_hz,
                          topics=Topics(cloud=TOPIC),
                          disdrometer=DisdrometerSource(csv=self.root / "disdrometer.csv"),
                          recordings=(Recording(name=RECORDING, bag=self.bag_path, platform="stationary"),),
                          segments=(Segment(recording=RECORDING, start_s=self.first_s, end_s=end,
                                            name=f"{RECORDING}-1"),),
                          validation=(), feature_defaults={"noise": self.noise, "crop_size_m": self.box.size_m})
        write_session_manifest(session)
        return self.root
