"""``rainfall demo --live``: the simulator streams Velodyne packets over loopback and the
inspector follows them, in one process (the simulator on its own thread).

The model: the default depth-2 tree on the paper's four per-frame features (count, intensity,
range, MST), trained on the demo session and stored beside it as ``model-live.rfm``. The
simulator reports reflectivity as the sensor does, an integer 0-255, quantized at its source, so
the packets carry exactly the intensity the bags hold and the live path keeps the intensity
feature.
"""

from __future__ import annotations

import sys
import threading
import time
from pathlib import Path

LIVE_MODEL_NAME = "model-live.rfm"


def _log(message: str) -> None:
    print(f"rainfall: {message}", file=sys.stderr, flush=True)


def ensure_live_model(session_dir: Path) -> Path:
    """The demo session's live model, trained now (default depth-2 tree) if missing."""
    from rainfall_core.dataset import resolver_for
    from rainfall_core.io.session import load_session
    from rainfall_core.model import default_thresholds, save_model
    from rainfall_core.model.moe import MixtureOfExperts
    from rainfall_core.pipeline import build_problem

    path = session_dir / LIVE_MODEL_NAME
    if path.is_file():
        return path
    session = load_session(session_dir)
    cfg = resolver_for(session).defaults  # the manifest's [features]: the default four per-frame features
    _log(f"training the live demo model (features {', '.join(cfg.feature_names)})")
    problem = build_problem(cfg, progress=True)
    model = MixtureOfExperts(depth=2, thresholds=tuple(default_thresholds(2))).fit(
        problem.X_train, problem.y_train, feature_names=list(problem.feature_names))
    extra = {"dataset": {"crop_size_m": cfg.box.size_m, "duration_s": cfg.duration_s, "step_s": cfg.step_s,
                         "noise": "background"}, "source": "rainfall demo --live"}
    save_model(model, path, extra=extra)
    return path


class SimulatedParsivel:
    """The simulated disdrometer's readings as Parsivel2 telegrams, parsed like a real port's
    (``live.disdrometer.TelegramReader`` over an in-process byte pipe)."""

    def __init__(self) -> None:
        import serial

        from rainfall_core.live.disdrometer import TelegramReader
        self._port = serial.serial_for_url("loop://", timeout=0)
        self.reader = TelegramReader(self._port, "simulated Parsivel2")
        self.stats = self.reader.stats
        self._lock = threading.Lock()

    def send(self, t_s, rates) -> None:
        from rainfall_core.io.parsivel import format_telegram
        with self._lock:
            if not self._port.is_open:  # closed at shutdown while the sensor thread still streams
                return
            for t, r in zip(t_s, rates):
                self._port.write(format_telegram(float(t), float(r)).encode("ascii"))

    def poll(self):
        with self._lock:
            return self.reader.poll()

    def close(self) -> None:
        with self._lock:  # not while the sensor thread writes a telegram
            self._port.close()


def start_simulator(preset_path: Path, host: str, port: int, position_port: int, stop: threading.Event,
                    disdrometer: SimulatedParsivel | None = None) -> threading.Thread:
    """The simulator streaming the preset in real time to ``host:port`` (loops until ``stop``)."""
    from rainfall_core.live.simsensor import sensor_frames, stream_udp
    from rainfall_core.simulation import load_preset

    preset = load_preset(preset_path)

    def on_frame(frame) -> None:
        if disdrometer is not None and len(frame.readings[0]):
            disdrometer.send(*frame.readings)

    def run() -> None:
        while not stop.is_set():
            frames = sensor_frames(preset, start_time_s=time.time())
            stream_udp(frames, preset.sensor, host, port, realtime=True, position_port=position_port,
                       stop=stop.is_set, on_frame=on_frame)

    t = threading.Thread(target=run, name="rainfall-simulated-sensor", daemon=True)
    t.start()
    return t
