"""Simulate a whole facility session and write it as a session directory.

Layout written (``out_dir`` must not exist or be empty; everything is written into a hidden
temporary folder beside it and renamed at the end, so a failure leaves nothing)::

    out_dir/
      session.toml          manifest (rainfall_core.io.session)
      disdrometer.csv       time,rain_rate_mmh at 0.1 Hz over the whole session, each reading
                            stamped as the preset's logger does (the end of its interval)
      truth.csv             the true rain rate per frame, in the lidar's volume and at the
                            disdrometer (rainfall_core.io.truth; the manifest's [truth])
      bags/<recording>      one bag per recording (ROS 2 folder, or <recording>.bag for ROS 1)

Topics per bag: ``/lidar/rain_noise`` (rain points only), ``/lidar/points`` (raw cloud with the
label field, only when ``[output] raw_cloud`` is not ``none``), ``/ego/odom``
(nav_msgs/Odometry), ``/tf`` (map -> base_link -> lidar), ``/disdrometer/rain_rate``
(std_msgs/Float64, mm/h, the readings that fall inside the recording).

Frames are generated and written one at a time, so memory stays bounded. Randomness comes from
one ``numpy.random.SeedSequence(seed)``: the rate fluctuation (shared, then local), the
disdrometer (drop counting and accuracy) and each recording have their own child stream, so a seed
reproduces the session bit for bit.
"""

from __future__ import annotations

import math
import os
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from rainfall_core.errors import ConfigError
from rainfall_core.fileio import atomic_directory, check_output_dir
from rainfall_core.io.session import (
    DisdrometerSource,
    Recording,
    Segment,
    Session,
    Topics,
    Vehicle,
    load_session,
    write_session_manifest,
)
from rainfall_core.simulation.disdrometer import RATE_COLUMN, TIME_COLUMN, disdrometer_log, write_disdrometer_csv
from rainfall_core.simulation.frame import POINT_DTYPE, FrameSimulator
from rainfall_core.simulation.preset import RecordingSpec, SimPreset
from rainfall_core.simulation.scene import make_scene, vehicle_box_in_sensor_frame
from rainfall_core.simulation.schedule import RateSchedule, TimedSegment
from rainfall_core.simulation.trajectory import FigureOfEight, Stationary

if TYPE_CHECKING:
    from rainfall_core.io.bagwriter import BagWriter

TOPIC_RAW = "/lidar/points"
TOPIC_NOISE = "/lidar/rain_noise"
TOPIC_ODOM = "/ego/odom"
TOPIC_TF = "/tf"
TOPIC_DISDROMETER = "/disdrometer/rain_rate"
FRAME_LIDAR = "lidar"
FRAME_BASE = "base_link"
FRAME_MAP = "map"
MESSAGE_OVERHEAD_BYTES = 400  # header, field table, bag record
TRUTH_NAME = "truth.csv"


@dataclass(frozen=True)
class RecordingPlan:
    """A recording on the session clock: its segments (unix seconds) and frame count."""

    spec: RecordingSpec
    segments: tuple[TimedSegment, ...]

    @property
    def drive_start_s(self) -> float:
        return self.segments[0].settle_start_s


def plan_session(preset: SimPreset) -> list[RecordingPlan]:
    """Lay the recordings and their segments out on the session clock."""
    plans = []
    cursor = preset.start_time_s
    for rec in preset.recordings:
        rec_start = cursor
        prev_end = rec_start
        segs = []
        for i, s in enumerate(rec.segments):
            start = prev_end + rec.settle_s if s.start_offset_s is None else rec_start + s.start_offset_s
            settle_start = max(start - rec.settle_s, prev_end)
            end = start + s.duration_s
            rate_txt = f"{s.rate_mmh:g}"
            segs.append(TimedSegment(recording=rec.name, name=f"{rec.name}-{rate_txt}" if _unique_rate(rec, i) else
                                     f"{rec.name}-{i + 1}-{rate_txt}", rate_mmh=s.rate_mmh,
                                     settle_start_s=settle_start, start_s=start, end_s=end))
            prev_end = end
        plans.append(RecordingPlan(spec=rec, segments=tuple(segs)))
        cursor = prev_end + preset.gap_s
    return plans


def _unique_rate(rec: RecordingSpec, i: int) -> bool:
    return sum(1 for s in rec.segments if s.rate_mmh == rec.segments[i].rate_mmh) == 1


def frame_times(seg: TimedSegment, frame_rate_hz: float) -> np.ndarray:
    """Frame stamps (unix s) of a segment: ``start + k / f`` for every full frame period."""
    n = int(math.floor((seg.end_s - seg.start_s) * frame_rate_hz + 1e-9))
    return seg.start_s + np.arange(n) / frame_rate_hz


def estimate_bytes(preset: SimPreset, sim: FrameSimulator | None = None) -> dict[str, int]:
    """Expected size of the session's bags, per part (rain-noise cloud, raw cloud, other).

    Rain points come from the detection tables (expected detectable drops in front of the first
    surface of every beam, at the start pose of each recording); solid raw points from one cast of
    the raw beam set at that pose.
    """
    if sim is None:
        sim = FrameSimulator(preset.sensor, make_scene(preset.scene), rain=preset.rain, raw=preset.raw)
    item = POINT_DTYPE.itemsize
    noise = raw = other = 0
    f = preset.sensor.frame_rate_hz
    every_beam = np.arange(preset.sensor.n_beams)
    for rec in preset.recordings:
        pose = _trajectory(rec).pose(0.0)
        caps = sim._drop_beam_hits(every_beam, pose).range_m
        for s in rec.segments:
            n = int(math.floor(s.duration_s * f))
            t = sim.tables.get(s.rate_mmh)
            pts = 0.0 if t is None else float(np.interp(caps, t.range_m, t.cum_per_beam).sum())
            if preset.raw.noise_topic:
                noise += int(n * (pts * item + MESSAGE_OVERHEAD_BYTES))
            if preset.raw.mode != "none":
                solids = sim.raw_solid_points(pose, s.rate_mmh)
                raw += int(n * ((solids + pts) * item + MESSAGE_OVERHEAD_BYTES))
            other += n * 1000
    return {"noise": noise, "raw": raw, "other": other, "total": noise + raw + other}


def _trajectory(spec: RecordingSpec) -> FigureOfEight | Stationary:
    if spec.platform == "moving":
        return FigureOfEight(half_length_m=spec.half_length_m, half_width_m=spec.half_width_m, speed_mps=spec.speed_mps)
    return Stationary()


def session_rain(preset: SimPreset, plans: list[RecordingPlan]
                 ) -> tuple[RateSchedule, tuple[np.ndarray, np.ndarray], list[np.random.SeedSequence]]:
    """The rain a session of ``preset`` sees: its rate schedule, the disdrometer's log
    ``(times (M,) s, rates (M,) mm/h)`` and one seed per recording of ``plans``.

    One place for both writers of a preset (the bag session here and the packet stream of
    :mod:`rainfall_core.live.simsensor`), so a stream and a session of one preset and seed see
    the same rain and the same ground truth.
    """
    all_segs = [s for p in plans for s in p.segments]
    seq_sched, seq_disdro, *seq_recs = np.random.SeedSequence(preset.seed).spawn(2 + len(plans))
    fl = preset.fluctuation
    schedule = RateSchedule(all_segs, np.random.default_rng(seq_sched), transition_s=preset.transition_s,
                            fluctuation_rel=fl.fluctuation_rel, fluctuation_time_s=fl.fluctuation_time_s,
                            local_fluctuation_rel=fl.local_fluctuation_rel,
                            local_fluctuation_time_s=fl.local_fluctuation_time_s)
    log = disdrometer_log(preset.disdrometer, schedule, all_segs[0].settle_start_s, all_segs[-1].end_s,
                          np.random.default_rng(seq_disdro))
    return schedule, log, seq_recs


def truth_table(plans: list[RecordingPlan], schedule: RateSchedule, frame_rate_hz: float
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(t_s (F,), lidar rate (F,), disdrometer-post rate (F,)) at every frame of every recording,
    in time order: what the simulator knows and a facility does not (``io.truth``)."""
    times = [frame_times(s, frame_rate_hz) for p in plans for s in p.segments]
    t = np.concatenate(times) if times else np.zeros(0)
    t = np.unique(t)
    return t, schedule.rate(t), schedule.local_rate(t)


def disdrometer_source(preset: SimPreset, csv_path: Path) -> DisdrometerSource:
    """The manifest's ``[disdrometer]`` of a simulated session: its CSV, stamped as the preset's
    logger stamps, with the reading interval."""
    d = preset.disdrometer
    return DisdrometerSource(csv=csv_path, time_column=TIME_COLUMN, rate_column=RATE_COLUMN, stamp=d.stamp,
                             interval_s=d.interval_s)


def write_truth(preset: SimPreset, plans: list[RecordingPlan], schedule: RateSchedule, path: Path) -> Path:
    """Write the session's truth table to ``path`` (returned)."""
    from rainfall_core.io.truth import write_truth_csv

    write_truth_csv(path, *truth_table(plans, schedule, preset.sensor.frame_rate_hz))
    return path


def manifest_segments(preset: SimPreset, segs: list[TimedSegment]) -> tuple[list[Segment], list[Segment]]:
    """The manifest's segments of a simulated session and its validation ranges: one range from
    the middle of each constant-rate segment, ``preset.validation_s`` long (at most half of it)."""
    segments, validation = [], []
    for s in segs:
        segments.append(Segment(recording=s.recording, start_s=s.start_s, end_s=s.end_s, name=s.name,
                                nominal_rate_mmh=s.rate_mmh))
        half = min(preset.validation_s, (s.end_s - s.start_s) / 2.0) / 2.0
        mid = 0.5 * (s.start_s + s.end_s)
        validation.append(Segment(recording=s.recording, start_s=mid - half, end_s=mid + half,
                                  name=f"{s.name}-validation"))
    return segments, validation


def simulate_session(preset: SimPreset, out_dir: str | os.PathLike[str], *, seed: int | None = None,
                     fmt: str | None = None, progress: bool = True,
                     note: Callable[[str], None] | None = None) -> Session:
    """Simulate ``preset`` and write the session directory ``out_dir``.

    Args:
        preset: a loaded preset (see :func:`rainfall_core.simulation.load_preset`).
        out_dir: the session folder to create (must not exist or be empty).
        seed: overrides the preset's seed.
        fmt: ``mcap``, ``sqlite3`` or ``ros1``; overrides the preset's format.
        progress: a tqdm bar on stderr.
        note: receives one line with the frame count and the expected size, before any work.

    Returns:
        The written session, as :func:`rainfall_core.io.session.load_session` reads it back.
    """
    from rainfall_core.io.bagwriter import BagWriter

    if seed is not None or fmt is not None:
        preset = preset.with_overrides(seed=seed, fmt=fmt)
    out = Path(out_dir).absolute()
    check_output_dir(out, option="", force_option=None)  # before any work: a symlink, a file, a full folder are refused
    plans = plan_session(preset)
    all_segs = [s for p in plans for s in p.segments]
    sensor = preset.sensor
    f_hz = sensor.frame_rate_hz
    n_frames = sum(len(frame_times(s, f_hz)) for s in all_segs)
    if n_frames == 0:
        raise ConfigError(f"{preset.source or preset.name}: the segments are shorter than one frame")
    scene = make_scene(preset.scene)
    sim = FrameSimulator(sensor, scene, rain=preset.rain, raw=preset.raw)
    est = estimate_bytes(preset, sim)  # its detection tables are the simulation's own: little extra work
    # Free space for the expected size, before any work (the bags are written beside the target).
    check_output_dir(out, option="", force_option=None, expected_bytes=est["total"])
    if note is not None:
        mb = 1024 * 1024
        note(f"{n_frames} frames ({n_frames / f_hz / 60:.1f} min of data, "
             f"{len(plans)} recording(s)); expected size about {est['total'] / mb:.0f} MB "
             f"(rain-noise cloud {est['noise'] / mb:.0f} MB, raw cloud {est['raw'] / mb:.0f} MB)")

    schedule, (log_t, log_rate), seq_recs = session_rain(preset, plans)
    bar = None
    try:
        # Out is checked empty above; the session appears there whole or not at all, and files
        # that appear in it meanwhile are kept (atomic_directory refuses to replace them).
        with atomic_directory(out) as tmp:
            if progress:
                from tqdm import tqdm

                bar = tqdm(total=n_frames, unit="frame", desc="simulate", file=sys.stderr, dynamic_ncols=True)
            recordings = []
            for plan, seq in zip(plans, seq_recs):
                bag_rel = Path("bags") / (plan.spec.name + (".bag" if preset.fmt == "ros1" else ""))
                with BagWriter(tmp / bag_rel, fmt=preset.fmt) as bag:
                    _write_recording(bag, plan, sim, schedule, np.random.default_rng(seq), log_t, log_rate, f_hz,
                                     scene.sensor_mount_m, raw=preset.raw.mode != "none",
                                     noise=preset.raw.noise_topic, bar=bar)
                recordings.append(Recording(name=plan.spec.name, bag=tmp / bag_rel, platform=plan.spec.platform))
            write_disdrometer_csv(tmp / "disdrometer.csv", log_t, log_rate)
            truth = write_truth(preset, plans, schedule, tmp / TRUTH_NAME)
            segments, validation = manifest_segments(preset, all_segs)
            has_raw = preset.raw.mode != "none"
            body = vehicle_box_in_sensor_frame(scene)
            session = Session(root=tmp, name=preset.name, sensor=sensor.name, frame_rate_hz=f_hz,
                              topics=Topics(cloud=TOPIC_RAW if has_raw else TOPIC_NOISE,
                                            noise=TOPIC_NOISE if preset.raw.noise_topic else None,
                                            odometry=TOPIC_ODOM, disdrometer=TOPIC_DISDROMETER),
                              disdrometer=disdrometer_source(preset, tmp / "disdrometer.csv"),
                              recordings=tuple(recordings), truth_csv=truth,
                              segments=tuple(segments), validation=tuple(validation),
                              # The rain-only topic needs no extraction; without it the raw cloud's labels do.
                              feature_defaults={"noise": "none" if preset.raw.noise_topic else "label"},
                              vehicle=None if body is None else Vehicle(box_min_m=body[0], box_max_m=body[1]))
            write_session_manifest(session)
    finally:
        if bar is not None:
            bar.close()
    return load_session(out)


def _write_recording(bag: BagWriter, plan: RecordingPlan, sim: FrameSimulator, schedule: RateSchedule,
                     rng: np.random.Generator, log_t: np.ndarray, log_rate: np.ndarray, f_hz: float,
                     mount: tuple[float, float, float], *, raw: bool, noise: bool, bar: Any) -> None:
    """Stream one recording's frames, poses and disdrometer readings into ``bag`` in time order."""
    spec = plan.spec
    traj = _trajectory(spec)
    rec_start = plan.segments[0].start_s
    rec_end = plan.segments[-1].end_s
    in_rec = (log_t >= rec_start) & (log_t <= rec_end)
    d_t, d_rate = log_t[in_rec], log_rate[in_rec]
    k = 0
    for seg in plan.segments:
        times = frame_times(seg, f_hz)
        rates = schedule.rate(times)
        for t, rate in zip(times, rates):
            stamp = int(round(t * 1e9))
            while k < len(d_t) and d_t[k] <= t:
                bag.write_float(TOPIC_DISDROMETER, int(round(d_t[k] * 1e9)), float(d_rate[k]))
                k += 1
            pose = traj.pose(t - plan.drive_start_s)
            frame = sim.frame(rng, float(rate), pose)
            quat = pose.quaternion_xyzw()
            bag.write_odometry(TOPIC_ODOM, stamp, pose.position_m, quat, FRAME_MAP, FRAME_BASE,
                               linear_velocity=pose.body_velocity(), angular_velocity=(0.0, 0.0, pose.yaw_rate_rps))
            bag.write_transforms(TOPIC_TF, stamp, [(FRAME_MAP, FRAME_BASE, pose.position_m, quat),
                                                   (FRAME_BASE, FRAME_LIDAR, mount, (0.0, 0.0, 0.0, 1.0))])
            if noise:
                bag.write_cloud(TOPIC_NOISE, frame.noise, stamp_ns=stamp, frame_id=FRAME_LIDAR)
            if raw and frame.raw is not None:
                bag.write_cloud(TOPIC_RAW, frame.raw, stamp_ns=stamp, frame_id=FRAME_LIDAR)
            if bar is not None:
                bar.update(1)
    while k < len(d_t):
        bag.write_float(TOPIC_DISDROMETER, int(round(d_t[k] * 1e9)), float(d_rate[k]))
        k += 1
