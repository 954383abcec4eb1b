"""`rainfall demo --live`: the default model with all four paper features, and a simulated stream
whose packets carry the rain's reflectivity (integers at the low end, not rounded to 0)."""

from __future__ import annotations

import shutil
import socket
import threading
import time
from pathlib import Path

import numpy as np
from conftest import SIM_FIXTURE_PRESET

from app.cli import main


def _cached_demo(tmp_path: Path, sim_session_dir: Path) -> tuple[Path, Path]:
    """(preset, cache dir) where the fixture session is the complete cached demo session."""
    from rainfall_core.simulation import cache

    preset = tmp_path / "preset.toml"
    preset.write_text(SIM_FIXTURE_PRESET, encoding="utf-8")
    root = tmp_path / "sessions"
    target = root / cache.session_key(preset, None)
    shutil.copytree(sim_session_dir, target)
    (target / cache.COMPLETE_MARKER).write_text(cache._marker_text(preset, None), encoding="utf-8")
    return preset, root


def test_demo_live_uses_the_default_model_with_all_four_features(tmp_path, sim_session_dir, capsys) -> None:
    from rainfall_core.features.frame import FRAME_FEATURES
    from rainfall_core.features.windows import window_feature_names
    from rainfall_core.model import load_model

    preset, root = _cached_demo(tmp_path, sim_session_dir)
    assert main(["demo", "--live", "--no-serve", "--preset", str(preset), "--cache-dir", str(root)]) == 0
    out = capsys.readouterr().out
    path = Path(out.strip().split(": ")[-1])
    model = load_model(path)
    assert tuple(model.feature_names_) == window_feature_names(FRAME_FEATURES)
    assert "mean_intensity" in model.feature_names_ and model.depth == 2


def test_the_simulated_sensor_streams_the_rain_reflectivity(tmp_path) -> None:
    from app.live.demo import start_simulator
    from rainfall_core.io.packet_decoder import PacketDecoder
    from rainfall_core.io.velodyne import packet_format, sensor_calibration
    from rainfall_core.simulation import load_preset

    preset = tmp_path / "preset.toml"
    preset.write_text(SIM_FIXTURE_PRESET, encoding="utf-8")
    sensor = load_preset(preset).sensor
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    rx.settimeout(0.5)
    rx.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 8 << 20)
    port = rx.getsockname()[1]
    stop = threading.Event()
    thread = start_simulator(preset, "127.0.0.1", port, 0, stop)
    decoder = PacketDecoder(packet_format("VLS-128"), calibration=sensor_calibration(sensor))
    clouds: list[np.ndarray] = []
    # The receive time only stands in for the packet's time until a position packet gives the hour;
    # the points are what is asserted, so any increasing time does: the preset's start, 0.1 ms a
    # packet (closer than the sensor sends them, so no revolution looks too long).
    t0, received = load_preset(preset).start_time_s, 0
    deadline = time.monotonic() + 60.0
    try:
        while len(clouds) < 3 and time.monotonic() < deadline:
            try:
                data = rx.recv(2048)
            except TimeoutError:
                continue
            rev = decoder.feed(t0 + 1e-4 * received, data)
            received += 1
            if rev is not None:
                clouds.append(rev[1])
    finally:
        stop.set()
        thread.join(timeout=10.0)
        rx.close()
    assert len(clouds) >= 2, "the simulated sensor sent no whole revolution"
    cloud = clouds[-1]
    r = np.sqrt(cloud["x"] ** 2 + cloud["y"] ** 2 + cloud["z"] ** 2)
    near = cloud[(r > 1.0) & (r < 3.0) & (cloud["z"] > -0.5)]  # rain near the sensor, above the car
    assert len(near) > 0
    # Integer reflectivity survives the packets: the rain's small values (1, 2, ...) arrive as they left.
    assert np.all(near["intensity"] == np.round(near["intensity"])) and np.median(near["intensity"]) >= 1
