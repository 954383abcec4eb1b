"""The rain-facility simulator as a sensor (Velodyne or Ouster): its frames as UDP packets or pcap files.

``sensor_frames(preset)`` walks the preset's recordings on the session clock like
``simulation.simulate_session`` does (same schedule, same seeds, same disdrometer log) and yields
every frame's full raw cloud (every beam: the sensor sends everything) with the disdrometer
readings that fall before it. ``stream_udp`` sends them as data packets (and a position packet a
second) to ``HOST:PORT``, paced in real time or as fast as the machine goes; ``write_pcap_session``
writes them as a session directory with one pcap recording per preset recording, a
``disdrometer.csv`` and a ``session.toml`` that ``rainfall features`` reads.

A simulated Ouster sensor (``os1-64``, ``os1-128``) sends lidar packets in the
``RNG19_RFL8_SIG16_NIR16`` profile (``_DUAL`` for dual return) on port 7502, frames counted by
frame id, no position packets; its metadata JSON (``sensor_metadata``) goes beside each pcap
recording (``<recording>.json``) and is what ``ouster://...&metadata=`` needs. Its captures are
written with IPv4 fragments at a 1500-byte MTU, as a capture on the sensor's Ethernet holds them.
"""

from __future__ import annotations

import dataclasses
import math
import socket
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from rainfall_core.errors import ConfigError
from rainfall_core.io.velodyne import (
    DATA_PORT,
    PACKET_BYTES,
    POSITION_PORT,
    beams_to_grid,
    encode_grid,
    format_for_sensor,
    frame_to_grid,
    position_packet,
)


@dataclass
class SensorFrame:
    """One simulated revolution: start time (unix s), set rate, raw cloud, disdrometer readings
    (``(t_s, rate_mmh)`` arrays of the readings since the previous frame), recording name."""

    t_s: float
    rate_mmh: float
    points: np.ndarray
    readings: tuple[np.ndarray, np.ndarray]
    recording: str
    #: (P,) each point's beam and reported range (the simulator knows them; None for other clouds)
    beam: np.ndarray | None = None
    range_m: np.ndarray | None = None


def _full_raw(preset):
    return dataclasses.replace(preset.raw, mode="full", decimation=1) if preset.raw.mode != "full" else preset.raw


def sensor_frames(preset, *, seed: int | None = None, start_time_s: float | None = None,
                  max_frames: int | None = None) -> Iterator[SensorFrame]:
    """Every frame of ``preset`` (all recordings in order), full raw cloud.

    ``start_time_s`` moves the session clock (e.g. to now, for a live demo); ``max_frames`` stops
    early.
    """
    from rainfall_core.simulation.frame import FrameSimulator
    from rainfall_core.simulation.scene import make_scene
    from rainfall_core.simulation.session import _trajectory, frame_times, plan_session, session_rain

    if seed is not None or start_time_s is not None:
        preset = dataclasses.replace(preset, seed=preset.seed if seed is None else seed,
                                     start_time_s=preset.start_time_s if start_time_s is None else start_time_s)
    plans = plan_session(preset)
    sim = FrameSimulator(preset.sensor, make_scene(preset.scene), rain=preset.rain, raw=_full_raw(preset))
    schedule, (log_t, log_rate), seq_recs = session_rain(preset, plans)
    f_hz = preset.sensor.frame_rate_hz
    k = 0
    n = 0
    for plan, seq in zip(plans, seq_recs):
        rng = np.random.default_rng(seq)
        traj = _trajectory(plan.spec)
        for seg in plan.segments:
            times = frame_times(seg, f_hz)
            for t, rate in zip(times, schedule.rate(times)):
                k0 = k
                while k < len(log_t) and log_t[k] <= t:
                    k += 1
                frame = sim.frame(rng, float(rate), traj.pose(t - plan.drive_start_s))
                assert frame.raw is not None  # the raw mode is "full"
                yield SensorFrame(float(t), float(rate), frame.raw, (log_t[k0:k], log_rate[k0:k]), plan.spec.name,
                                  beam=frame.raw_beam, range_m=frame.raw_range_m)
                n += 1
                if max_frames is not None and n >= max_frames:
                    return


def is_ouster(sensor) -> bool:
    """Whether the simulator's ``sensor`` is an Ouster model (its packets are Ouster's)."""
    return str(sensor.name).lower().startswith("os")


def sensor_metadata(sensor):
    """The metadata JSON (``io.ouster.OusterMetadata``) of a simulated Ouster sensor."""
    from rainfall_core.io.ouster import simulated_metadata

    profile = "RNG19_RFL8_SIG16_NIR16_DUAL" if sensor.return_mode == "dual" else "RNG19_RFL8_SIG16_NIR16"
    return simulated_metadata(sensor, profile=profile, frame_rate_hz=sensor.frame_rate_hz)


def sensor_model_name(sensor) -> str:
    """The packet format's model name (``VLS-128``, ``OS-1-64``)."""
    return sensor_metadata(sensor).model if is_ouster(sensor) else format_for_sensor(sensor).model


def frame_packets(frame: SensorFrame, sensor, frame_id: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """The data packets of one frame, ``(P, packet bytes)`` uint8, and their send times (unix s).
    ``frame_id``: the frame's count (Ouster packets carry it)."""
    if is_ouster(sensor):
        from rainfall_core.io import ouster
        meta = sensor_metadata(sensor)
        if frame.beam is not None and frame.range_m is not None:  # the simulator's frame: its beams
            og = ouster.beams_to_grid(frame.beam, frame.range_m, frame.points["intensity"], sensor, meta)
        else:
            og = ouster.frame_to_grid(frame.points, sensor, meta)
        return ouster.encode_frame(og, meta, frame_id=frame_id, frame_start_s=frame.t_s)
    fmt = format_for_sensor(sensor)
    if frame.beam is not None and frame.range_m is not None:  # the simulator's frame: no coordinate inversion
        grid = beams_to_grid(frame.beam, frame.range_m, frame.points["intensity"], frame.points["return_type"],
                             sensor, fmt, sensor.return_mode)
    else:
        grid = frame_to_grid(frame.points, sensor, fmt, sensor.return_mode)
    packets, times = encode_grid(grid, fmt, sensor.return_mode, frame_start_s=frame.t_s,
                                 frame_rate_hz=sensor.frame_rate_hz)
    return np.frombuffer(packets.tobytes(), np.uint8).reshape(len(packets), PACKET_BYTES), times


def parse_udp_target(text: str) -> tuple[str, int, int | None, str | None]:
    """``udp://HOST:PORT[?position_port=P][&metadata=FILE]`` -> (host, port, position port or None
    for 0, metadata file or None).

    The position packets (Velodyne) go to ``POSITION_PORT`` (8308) unless ``position_port`` says
    otherwise; ``metadata``: where a simulated Ouster sensor writes its metadata JSON (what the
    receiving ``ouster://...&metadata=`` reads).
    """
    from urllib.parse import parse_qs

    if not text.startswith("udp://"):
        raise ConfigError(f"--stream: '{text}' is not udp://HOST:PORT")
    rest, _, query = text[len("udp://"):].partition("?")
    host, _, port = rest.rpartition(":")
    if not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise ConfigError(f"--stream: '{text}' is not udp://HOST:PORT with a port in 1..65535")
    pos: int | None = POSITION_PORT
    params = {k: v[-1] for k, v in parse_qs(query, keep_blank_values=True).items()}
    extra = sorted(set(params) - {"position_port", "metadata"})
    if extra:
        raise ConfigError(f"--stream: '{text}': unknown option(s) {', '.join(extra)} (known: position_port=PORT, "
                          "metadata=FILE)")
    if "position_port" in params:
        value = params["position_port"]
        if not value.isdigit() or int(value) > 65535:
            raise ConfigError(f"--stream: '{text}': position_port must be a port number (0: none)")
        pos = int(value) or None
    return host.strip("[]"), int(port), pos, params.get("metadata") or None


@dataclass
class StreamStats:
    frames: int = 0
    packets: int = 0
    bytes: int = 0
    late_s: float = 0.0  # how far behind real time the sender fell at worst


def stream_udp(frames: Iterator[SensorFrame], sensor, host: str, port: int = DATA_PORT, *, realtime: bool = True,
               position_port: int | None = POSITION_PORT, on_frame: Callable[[SensorFrame], None] | None = None,
               stop: Callable[[], bool] | None = None) -> StreamStats:
    """Send every frame's packets to ``host:port`` (a Velodyne sensor: a position packet each
    second to ``position_port``). ``realtime``: each packet leaves at its firing time relative to the
    first (the stream's clock starts now); else as fast as possible. ``on_frame`` sees each frame
    before it is sent (e.g. to pass the disdrometer readings on)."""
    stats = StreamStats()
    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_DGRAM)
    except socket.gaierror as exc:
        raise ConfigError(f"--stream: cannot resolve '{host}': {exc}") from None
    family, _, _, _, addr = infos[0]
    sock = socket.socket(family, socket.SOCK_DGRAM)
    pos_addr = (addr[0], position_port) if position_port and not is_ouster(sensor) else None
    wall0 = t0 = next_position = 0.0
    started = False
    try:
        for frame in frames:
            if stop is not None and stop():
                break
            if on_frame is not None:
                on_frame(frame)
            packets, times = frame_packets(frame, sensor, frame_id=stats.frames)
            if not started:
                wall0, t0 = time.monotonic(), float(times[0])
                next_position = float(math.floor(t0))
                started = True
            for i in range(len(packets)):
                if realtime:
                    due = wall0 + (times[i] - t0)
                    lag = time.monotonic() - due
                    if lag < 0:
                        if lag < -0.002:  # sleep in ~ms steps; the socket buffer evens out the rest
                            time.sleep(-lag)
                    else:
                        stats.late_s = max(stats.late_s, lag)
                if pos_addr is not None and times[i] >= next_position:
                    sock.sendto(position_packet(float(times[i])), pos_addr)
                    next_position += 1.0
                try:
                    sock.sendto(packets[i], addr)
                except OSError as exc:  # nobody listening (ICMP port unreachable on loopback): keep going
                    if exc.errno not in (111, 113):
                        raise
                stats.packets += 1
                stats.bytes += packets.shape[1]
            stats.frames += 1
    finally:
        sock.close()
    return stats


def pcap_bytes_per_frame(sensor) -> int:
    """Bytes one revolution takes in a pcap file (data packets with their frame headers)."""
    if is_ouster(sensor):
        from rainfall_core.io.ouster_pcap import CAPTURE_MTU
        meta = sensor_metadata(sensor)
        fragments = math.ceil((meta.packet_bytes + 8) / ((CAPTURE_MTU - 20) // 8 * 8))
        return meta.packets_per_frame * (meta.packet_bytes + 8 + fragments * (14 + 20 + 16))
    fmt = format_for_sensor(sensor)
    n = sensor.azimuth_steps // fmt.columns_per_packet(sensor.return_mode)
    return n * (PACKET_BYTES + 42 + 16)


def write_pcap_session(preset, out_dir: str | Path, *, seed: int | None = None, progress: bool = True):
    """Write ``preset`` as a session of pcap recordings (``DIR/<recording>.pcap``, with
    ``<recording>.json`` beside each for an Ouster sensor), the disdrometer CSV and
    ``session.toml``; returns the loaded session.

    The packets carry no labels: the manifest's ``[features] noise`` is ``background``.
    """
    from rainfall_core.fileio import atomic_directory, check_output_dir
    from rainfall_core.io.pcap import PCAP_TOPIC, PcapWriter
    from rainfall_core.io.session import (
        Recording,
        Session,
        Topics,
        load_session,
        write_session_manifest,
    )
    from rainfall_core.simulation.disdrometer import write_disdrometer_csv
    from rainfall_core.simulation.session import (
        TRUTH_NAME,
        disdrometer_source,
        frame_times,
        manifest_segments,
        plan_session,
        session_rain,
        write_truth,
    )

    out = Path(out_dir).absolute()
    check_output_dir(out, option="", force_option=None)
    sensor = preset.sensor
    plans = plan_session(preset)
    n_frames = sum(len(frame_times(s, sensor.frame_rate_hz)) for p in plans for s in p.segments)
    expected = n_frames * pcap_bytes_per_frame(sensor)
    check_output_dir(out, option="", force_option=None, expected_bytes=expected)
    if progress:
        print(f"rainfall simulate: {n_frames} frames as {sensor_model_name(sensor)} packets "
              f"({sensor.return_mode} return); expected size about {expected / 2**20:.0f} MB", file=sys.stderr,
              flush=True)
    bar = None
    if progress:
        from tqdm import tqdm
        bar = tqdm(total=n_frames, unit="frame", desc="simulate", file=sys.stderr, dynamic_ncols=True)
    log_t: list[np.ndarray] = []
    log_r: list[np.ndarray] = []
    try:
        with atomic_directory(out) as tmp:
            writers: dict[str, PcapWriter] = {}
            ouster = is_ouster(sensor)
            if ouster:
                from rainfall_core.io.ouster import LIDAR_PORT
                from rainfall_core.io.ouster_pcap import CAPTURE_MTU, write_metadata_file
                meta = sensor_metadata(sensor)
            try:
                next_position: dict[str, float] = {}
                for k, frame in enumerate(sensor_frames(preset, seed=seed)):
                    w = writers.get(frame.recording)
                    if w is None:
                        w = writers[frame.recording] = PcapWriter(tmp / f"{frame.recording}.pcap",
                                                                  mtu=CAPTURE_MTU if ouster else None)
                        next_position[frame.recording] = math.floor(frame.t_s)
                        if ouster:
                            write_metadata_file(tmp / f"{frame.recording}.json", meta)
                    log_t.append(frame.readings[0])
                    log_r.append(frame.readings[1])
                    packets, times = frame_packets(frame, sensor, frame_id=k)
                    for i, t in enumerate(times):
                        if ouster:
                            w.write(float(t), packets[i].tobytes(), LIDAR_PORT)
                            continue
                        if t >= next_position[frame.recording]:
                            w.write(float(t), position_packet(float(t)), POSITION_PORT)
                            next_position[frame.recording] += 1.0
                        w.write(float(t), packets[i].tobytes())
                    if bar is not None:
                        bar.update(1)
            except BaseException:
                for w in writers.values():
                    w.abort()
                raise
            for w in writers.values():
                w.close()
            t_all = np.concatenate(log_t) if log_t else np.zeros(0)
            r_all = np.concatenate(log_r) if log_r else np.zeros(0)
            write_disdrometer_csv(tmp / "disdrometer.csv", t_all, r_all)
            run = dataclasses.replace(preset, seed=preset.seed if seed is None else seed)
            truth = write_truth(run, plans, session_rain(run, plans)[0], tmp / TRUTH_NAME)
            segments, validation = manifest_segments(preset, [s for p in plans for s in p.segments])
            session = Session(root=tmp, name=preset.name, sensor=sensor.name, frame_rate_hz=sensor.frame_rate_hz,
                              topics=Topics(cloud=PCAP_TOPIC),
                              disdrometer=disdrometer_source(preset, tmp / "disdrometer.csv"), truth_csv=truth,
                              recordings=tuple(Recording(name=p.spec.name, bag=tmp / f"{p.spec.name}.pcap",
                                                         platform=p.spec.platform) for p in plans),
                              segments=tuple(segments), validation=tuple(validation),
                              feature_defaults={"noise": "background"})
            write_session_manifest(session)
    finally:
        if bar is not None:
            bar.close()
    return load_session(out)
