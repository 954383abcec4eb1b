"""``--record DIR``: a live run written as a session directory, so a facility demo becomes data.

Layout (``rainfall features DIR`` and ``rainfall serve DIR`` read it as is)::

    DIR/
      session.toml        one recording, one segment over the whole run, [features] defaults
      disdrometer.csv     time,rain_rate_mmh of the readings received (header only without one)
      bags/live/          ROS 2 MCAP bag, topic /lidar/points (x y z intensity ring return_type)

The cloud is written cropped to the record box (default: the estimator's crop box grown by
``margin_m`` on every side), never the full cloud: a full VLS-128 frame is ~4-5 MB, ~25 GB per
10 minutes. The bag appears on a clean close (``io.bagwriter``); the manifest and CSV are
written last, atomically, so an interrupted run leaves no session that looks complete.
"""

from __future__ import annotations

import threading
from pathlib import Path

import numpy as np

from rainfall_core.preprocess import CropBox, crop

TOPIC = "/lidar/points"
RECORDING = "live"


class SessionRecorder:
    """Writes frames and disdrometer readings (thread-safe) and the manifest on ``close``."""

    def __init__(self, out_dir: str | Path, *, box: CropBox, sensor: str, frame_rate_hz: float,
                 noise: str = "background", margin_m: float = 1.0, name: str = "live-recording") -> None:
        from rainfall_core.fileio import check_output_dir
        from rainfall_core.io.bagwriter import BagWriter
        self.root = Path(out_dir).absolute()
        check_output_dir(self.root, option="--record", force_option=None)
        self.root.mkdir(parents=True, exist_ok=True)
        self.box = CropBox(size_m=box.size_m + 2 * margin_m, z_min_m=box.z_min_m - margin_m,
                           z_max_m=box.z_max_m + margin_m)
        self.sensor, self.frame_rate_hz, self.noise, self.name = sensor, frame_rate_hz, noise, name
        self.bag_path = self.root / "bags" / RECORDING
        self.bag_path.parent.mkdir(parents=True, exist_ok=True)
        self._bag = BagWriter(self.bag_path, fmt="mcap")
        self._bag.__enter__()
        self._lock = threading.Lock()
        self.frames = 0
        self.bytes = 0
        self.first_s: float | None = None
        self.last_s: float | None = None
        self.readings: list[tuple[float, float]] = []
        self.closed = False

    def frame(self, t_s: float, points: np.ndarray) -> None:
        inside = crop(points, self.box)
        names = inside.dtype.names or ()
        cols = {k: inside[k] for k in ("x", "y", "z", "intensity", "ring", "return_type") if k in names}
        arr = np.empty(len(inside), dtype=[(k, inside.dtype[k]) for k in cols])
        for k, v in cols.items():
            arr[k] = v
        with self._lock:
            if self.closed or (self.last_s is not None and t_s <= self.last_s):
                return
            self._bag.write_cloud(TOPIC, arr, stamp_ns=int(round(t_s * 1e9)), frame_id="lidar")
            self.frames += 1
            self.bytes += arr.nbytes
            self.first_s = t_s if self.first_s is None else self.first_s
            self.last_s = t_s

    def reading(self, t_s: float, rate_mmh: float) -> None:
        with self._lock:
            if not self.readings or t_s > self.readings[-1][0]:
                self.readings.append((float(t_s), float(rate_mmh)))

    def stats(self) -> dict:
        """Frames and point bytes written so far, and the rate (MB per minute of stream)."""
        with self._lock:
            span = (self.last_s - self.first_s) if self.first_s is not None and self.last_s is not None else 0.0
            rate = self.bytes / 2**20 / (span / 60.0) if span > 0 else None
            return {"dir": str(self.root), "frames": self.frames, "mb": round(self.bytes / 2**20, 1),
                    "mb_per_min": None if rate is None else round(rate, 1)}

    def close(self) -> Path | None:
        """Finish the bag and write the CSV and manifest (None when no frame was recorded)."""
        from rainfall_core.io.session import (
            DisdrometerSource,
            Recording,
            Segment,
            Session,
            Topics,
            write_session_manifest,
        )
        from rainfall_core.simulation.disdrometer import write_disdrometer_csv
        with self._lock:
            if self.closed:
                return self.root
            self.closed = True
            if self.frames == 0 or self.first_s is None or self.last_s is None:
                self._bag.__exit__(RuntimeError, RuntimeError("no frames"), None)  # nothing appears
                return None
            self._bag.__exit__(None, None, None)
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
