"""Live path benchmark: a full VLS-128 stream through decode, crop, features and posterior.

Part 1, CPU per frame (no network): simulated full-resolution VLS-128 revolutions (the hall at
the given rate, every beam: ~170k returns single, ~230k points dual with the rain) are encoded
into the sensor's packets once; then each revolution's packets go through
``io.velodyne.PacketDecoder`` (velodyne-decoder), the crop box, online background
extraction, frame features, the rolling window and the posterior (``live.stream``). Reported:
CPU ms per frame (``time.process_time``) per stage, single and dual return, and as a baseline
measured in the same run the batch pipeline's own per-frame feature cost on the same frames.

Part 2, frame-to-panel latency and memory over a run (loopback): a child process sends a full
dual-return VLS-128 stream in real time (18,000 packets/s: ``--sender replay`` pre-encodes 20
simulated revolutions and sends them round and round with fresh timestamps, so the sender costs
only its ``sendto`` calls; ``--sender simulate`` runs ``rainfall simulate --stream`` instead,
which on this machine cannot simulate 10 full frames a second) to an in-process
``LiveService`` served by uvicorn; a client long-polls ``/api/live/trace`` like the page and
records, for each frame, the time from its last packet's arrival to the client having it (same
clock). RSS of this process is sampled every 10 s; the slope over the second half is reported.

    PYTHONPATH=$PWD python3 benchmarks/bench_live.py --frames 40 --run-s 180 --model MODEL.rfm
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import socket
import subprocess
import sys
import threading
import time
import urllib.request
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from helpers import free_port  # noqa: E402  (the tests' loopback helpers)


def rss_mb() -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    return float("nan")


def raw_cloud(frame) -> np.ndarray:
    """The raw cloud of a simulated frame (``FrameOutput.raw``): the simulators here are made with
    ``RawCloudOptions(mode="full")``, so it is always there."""
    if frame.raw is None:
        raise RuntimeError("the simulator made no raw cloud: give it RawCloudOptions(mode='full')")
    return frame.raw


def cpu_part(n_frames: int, model, rate_mmh: float) -> dict:
    from bench_decoder import feed_revolution, revolutions  # benchmarks/bench_decoder.py: the same revolutions

    from rainfall_core.features import MstNormalizer, frame_features
    from rainfall_core.io.packet_decoder import PacketDecoder
    from rainfall_core.io.velodyne import sensor_calibration
    from rainfall_core.live.stream import LIVE_STATIC_FRACTION, StreamingEstimator
    from rainfall_core.preprocess import CropBox, NoiseSettings, crop

    out = {}
    names = tuple(n[len("mean_"):] for n in model.feature_names_[0::2])
    for mode in ("strongest", "dual"):
        fmt, sensor, frames = revolutions(mode, n_frames, rate_mmh)
        box = CropBox(size_m=10.0)
        est = StreamingEstimator(box=box, noise=NoiseSettings(mode="background", static_fraction=LIVE_STATIC_FRACTION),
                                 frame_features_names=names, frames_per_window=10, step_frames=1, frame_rate_hz=10.0,
                                 model=model, learn_s=1.0)
        dec = PacketDecoder(fmt, calibration=sensor_calibration(sensor))
        norm = MstNormalizer.for_box(box)
        t_dec, t_est, t_base, n_pts = [], [], [], []
        for raws, ts in frames:
            c0 = time.process_time()
            rev = feed_revolution(dec, raws, ts)
            c1 = time.process_time()
            if rev is None:
                continue
            res = est.push(rev[0], rev[1])
            c2 = time.process_time()
            t_dec.append(c1 - c0)
            t_est.append(c2 - c1)
            n_pts.append(len(rev[1]))
            if res.noise_points is not None:
                b0 = time.process_time()
                frame_features(crop(rev[1], box)[: len(res.noise_points)], box, norm, names)
                t_base.append(time.process_time() - b0)
        skip = 12  # the background's learning second and the first window
        d, e = np.array(t_dec[skip:]) * 1e3, np.array(t_est[skip:]) * 1e3
        out[mode] = {"frames": len(d), "points_per_frame": int(np.mean(n_pts[skip:])),
                     "packets_per_frame": len(frames[0][0]),
                     "decode_ms_mean": round(float(d.mean()), 1),
                     "decode_ms_p95": round(float(np.percentile(d, 95)), 1),
                     "crop_noise_features_posterior_ms_mean": round(float(e.mean()), 1),
                     "total_ms_mean": round(float((d + e).mean()), 1),
                     "total_ms_p95": round(float(np.percentile(d + e, 95)), 1),
                     "baseline_batch_frame_features_ms_mean":
                         round(1e3 * float(np.mean(t_base[skip:])), 2) if t_base else None}
    return out


def serve_live(svc, http: int):
    """Serve ``svc``'s live API (``/api/live/...``) on 127.0.0.1:``http`` from this process
    (uvicorn on a thread), then start the service; returns the uvicorn server (``should_exit``)."""
    import uvicorn

    from app.server import create_app
    from app.server.routers import live as live_router
    from app.state import InspectorState

    app = create_app(InspectorState(()))
    app.state.live = svc
    app.include_router(live_router.router)
    server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=http, log_level="warning"))
    threading.Thread(target=server.run, daemon=True).start()
    while not server.started:
        time.sleep(0.05)
    svc.start()
    return server


def replay_sender(port: int, position_port: int, run_s: float) -> None:
    """Child process: a full VLS-128 dual-return stream in real time (see the module docstring)."""
    from rainfall_core.io.velodyne import PACKET_BYTES, encode_grid, format_for_sensor, frame_to_grid, position_packet
    from rainfall_core.simulation import load_sensor
    from rainfall_core.simulation.frame import FrameSimulator, RawCloudOptions
    from rainfall_core.simulation.scene import make_scene
    from rainfall_core.simulation.trajectory import Stationary

    sensor = dataclasses.replace(load_sensor("vls128"), return_mode="dual")
    fmt = format_for_sensor(sensor)
    sim = FrameSimulator(sensor, make_scene("hall"), raw=RawCloudOptions(mode="full"))
    rng = np.random.default_rng(2)
    rates = np.linspace(5.0, 50.0, 20)
    grids = [frame_to_grid(raw_cloud(sim.frame(rng, float(r), Stationary().pose(0.0))), sensor, fmt, "dual")
             for r in rates]
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    t_wall0, t_sensor0 = time.monotonic(), time.time()
    k, next_pos = 0, 0.0
    while time.monotonic() - t_wall0 < run_s:
        t_frame = t_sensor0 + 0.1 * k
        pk, ts = encode_grid(grids[k % len(grids)], fmt, "dual", frame_start_s=t_frame, frame_rate_hz=10.0)
        raw = pk.tobytes()
        for i in range(len(pk)):
            wait = t_wall0 + (ts[i] - t_sensor0) - time.monotonic()
            if wait > 0.002:  # one reading: a second one could be negative under load (ValueError)
                time.sleep(wait)
            if ts[i] >= next_pos:
                sock.sendto(position_packet(float(ts[i])), ("127.0.0.1", position_port))
                next_pos = float(np.floor(ts[i])) + 1.0
            try:
                sock.sendto(raw[i * PACKET_BYTES:(i + 1) * PACKET_BYTES], ("127.0.0.1", port))
            except OSError:
                pass
        k += 1


def run_part(run_s: float, model_path: str, preset: str, sender: str = "replay") -> dict:
    from app.live.service import LiveService, load_live_model

    udp, pos, http = free_port(socket.SOCK_DGRAM), free_port(socket.SOCK_DGRAM), free_port()
    model, extra, name = load_live_model(model_path, None)
    svc = LiveService(f"velodyne://127.0.0.1:{udp}?model=VLS-128&calibration=simulator&position_port={pos}", model,
                      extra, model_name=name)
    server = serve_live(svc, http)
    if sender == "simulate":
        cmd = [sys.executable, "-m", "app.cli", "simulate", preset, "--stream",
               f"udp://127.0.0.1:{udp}?position_port={pos}", "--realtime", "--quiet"]
    else:
        cmd = [sys.executable, __file__, "--child-sender", str(udp), str(pos), str(run_s + 30)]
    sender_log = open(Path(os.environ.get("TMPDIR", "/tmp")) / f"bench_live_sender_{os.getpid()}.log", "w+")
    sim = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=sender_log, env=os.environ.copy())
    lat: list[float] = []  # frame-to-panel latency (s)
    rss, since = [], -1
    t_end = time.monotonic() + run_s
    next_rss = time.monotonic()
    runner = svc.runner
    try:
        while time.monotonic() < t_end:
            url = f"http://127.0.0.1:{http}/api/live/trace?since={since}&wait_s=2"
            with urllib.request.urlopen(url, timeout=10) as r:
                body = json.loads(r.read())
            got = time.monotonic()
            for s in body["steps"]:
                since = s["seq"]
            # Frame-to-panel: from the arrival of a frame's last packet (the runner keeps it per
            # step, monotonic clock of this process) to the client holding the step.
            seqs = {s["seq"] for s in body["steps"]}
            with runner._lock:
                arrived = [x.received_s for x in runner.steps if x.seq in seqs]
            lat.extend(got - a for a in arrived)
            if time.monotonic() >= next_rss:
                rss.append((time.monotonic(), rss_mb()))
                next_rss += 10.0
            if sim.poll() is not None:  # a sender that died would make the run look idle, not slow
                sender_log.seek(0)
                raise SystemExit(f"bench_live: the sender exited early (code {sim.returncode}):\n"
                                 f"{sender_log.read()[-2000:]}")
    finally:
        sim.terminate()
        sim.wait(10)
        sender_log.close()
        status = runner.status()
        server.should_exit = True
        svc.stop()
        server.config.app.state.live = None
    return {"status": status, "rss": rss, "lat": lat}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=40, help="revolutions per return mode in part 1")
    ap.add_argument("--rate", type=float, default=30.0, help="rain rate of part 1 (mm/h)")
    ap.add_argument("--run-s", type=float, default=180.0, help="seconds of the loopback run (0: skip part 2)")
    ap.add_argument("--model", help="a model file (e.g. the live demo's model-live.rfm)")
    ap.add_argument("--preset", default="sample_configs/sim_demo.toml")
    ap.add_argument("--sender", choices=("replay", "simulate"), default="replay")
    ap.add_argument("--child-sender", nargs=3, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.frames < 14 and not args.child_sender:
        ap.error("--frames must be 14 or more: a revolution is complete only when the next begins, "
                 "and the first 12 (background learning, first window) are not timed")
    if args.child_sender:
        replay_sender(int(args.child_sender[0]), int(args.child_sender[1]), float(args.child_sender[2]))
        return 0
    if not args.model:
        ap.error("--model is required")
    from rainfall_core.model import load_model
    model = load_model(args.model)
    print(f"machine: {os.cpu_count()} CPUs; load average {os.getloadavg()}", flush=True)
    cpu = cpu_part(args.frames, model, args.rate) if args.frames > 0 else {}
    for mode, r in cpu.items():
        print(f"[cpu] VLS-128 {mode}: {r}", flush=True)
    if args.run_s > 0:
        run = run_part(args.run_s, args.model, args.preset, args.sender)
        lat = np.array(run["lat"]) * 1e3
        st = run["status"]
        print(f"[run] sender {args.sender}, {args.run_s:.0f} s loopback, frames {st['frames']}, "
              f"dropped {st['frames_dropped']}, "
              f"lost packets {st['source']['lost_packets']}, reordered {st['source']['reordered_packets']}, "
              f"fps {st['frame_rate_hz']}, service CPU {st['cpu_ms_per_frame']} ms/frame")
        print(f"[run] status at the end: {json.dumps(st)}")
        if len(lat):
            print(f"[run] frame-to-panel latency: median {np.median(lat):.0f} ms, p95 {np.percentile(lat, 95):.0f} ms, "
                  f"max {lat.max():.0f} ms over {len(lat)} frames")
        rss = np.array(run["rss"])
        if len(rss) >= 4:
            half = rss[len(rss) // 2:]
            slope = np.polyfit((half[:, 0] - half[0, 0]) / 60.0, half[:, 1], 1)[0]
            print(f"[run] RSS MB: start {rss[0, 1]:.0f}, end {rss[-1, 1]:.0f}, max {rss[:, 1].max():.0f}; "
                  f"slope over the second half {slope:+.2f} MB/min")
    return 0


if __name__ == "__main__":
    sys.exit(main())
