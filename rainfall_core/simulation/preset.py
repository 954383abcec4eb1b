"""Simulator presets: TOML files parsed into frozen, validated dataclasses.

Layout (every table but ``[simulation]`` and ``[[recordings]]`` is optional)::

    [simulation]
    name = "sim-primary"
    sensor = "vls128"            # vls128 | vlp32c
    scene = "hall"               # hall | road
    seed = 20260304
    start_time_s = 1772582400.0  # session clock origin (unix seconds)
    format = "mcap"              # mcap | sqlite3 | ros1
    transition_s = 60.0          # ramp between set points
    gap_s = 300.0                # pause between recordings (not recorded)

    [sensor]                     # overrides of the sensor preset (see sensors.SensorModel)
    return_mode = "dual"

    [rain]                       # see frame.RainOptions and schedule.RateSchedule
    dsd = "marshall-palmer"      # marshall-palmer | gamma | facility (nozzle rain:
    # facility_d0_mm = [[15.0, 1.0], [80.0, 1.4]]  # median volume diameter per rate, gamma shape gamma_mu)
    fluctuation_rel = 0.04       # shared by the whole rain area (the lidar sees it)
    fluctuation_time_s = 30.0
    local_fluctuation_rel = 0.0  # only at the disdrometer's post
    local_fluctuation_time_s = 15.0

    [disdrometer]
    interval_s = 10.0
    accuracy_rel = 0.05
    sampling_area_cm2 = 54.0     # drops counted through the beam (OTT Parsivel: 54 cm^2)
    counting_noise = true        # Poisson drop counts and DSD diameters per reading
    stamp = "end"                # the logger stamps each reading at the end of its interval
    overestimate = [[0.0, 0.0], [300.0, 0.33]]   # (rate mm/h, relative bias), piecewise linear

    [output]
    raw_cloud = "none"           # none | cropped | decimated | full
    raw_crop_size_m = 25.0       # side (m) of the raw cloud's box (default: RawCloudOptions)
    raw_decimation = 1
    noise_topic = true           # the rain-only cloud (needed when raw_cloud = "none")
    validation_s = 20.0          # validation range cut from the middle of each segment

    [[recordings]]
    name = "stationary"
    platform = "stationary"      # stationary | moving
    rates_mmh = [15.0, 30.0, 50.0]
    segment_duration_s = 600.0
    settle_s = 0.0               # unrecorded time before each segment
    # or explicit segments instead of rates_mmh / segment_duration_s:
    # [[recordings.segments]]
    # rate_mmh = 15.0
    # duration_s = 420.0
    # start_offset_s = 0.0       # optional: seconds after the recording's start

    [[recordings]]
    name = "moving"
    platform = "moving"
    rates_mmh = [15.0, 30.0, 50.0]
    segment_duration_s = 300.0
    settle_s = 180.0
    speed_mps = 3.0              # figure-of-eight settings (moving only)
    half_length_m = 15.0
    half_width_m = 8.0
"""

from __future__ import annotations

import dataclasses
import math
import os
from dataclasses import dataclass
from pathlib import Path

from rainfall_core.config import Section, load_toml
from rainfall_core.dsd import DSD_KINDS
from rainfall_core.errors import ConfigError
from rainfall_core.settings import DEFAULT_DISDROMETER_STAMP, DISDROMETER_STAMPS
from rainfall_core.simulation.disdrometer import DisdrometerModel
from rainfall_core.simulation.frame import RAW_MODES, RainOptions, RawCloudOptions
from rainfall_core.simulation.scene import SCENE_NAMES
from rainfall_core.simulation.schedule import (
    FLUCTUATION_REL,
    FLUCTUATION_TIME_S,
    LOCAL_FLUCTUATION_REL,
    LOCAL_FLUCTUATION_TIME_S,
)
from rainfall_core.simulation.sensors import SENSOR_NAMES, SensorModel, load_sensor

FORMATS = ("mcap", "sqlite3", "ros1")
PLATFORMS = ("stationary", "moving")

# Bounds of a preset, from the file or the command line. A rain-facility session lasts hours;
# far beyond these the plan alone (frame times, the disdrometer log) would not fit in memory
# (``--segment-duration 1e12`` asked for 73 TiB). Checked before anything is simulated.
#: Longest constant-rate segment (s): one day.
MAX_SEGMENT_DURATION_S = 86_400.0
#: Longest time span of one recording (s), settling and start offsets included: one week.
MAX_RECORDING_SPAN_S = 7 * 86_400.0
#: Most segments of one recording.
MAX_SEGMENTS = 10_000
#: Most disdrometer readings of a session (span / interval_s): 10 million (160 MB of log).
MAX_DISDROMETER_READINGS = 10_000_000


@dataclass(frozen=True)
class SegmentSpec:
    """One constant-rate segment of a recording. ``start_offset_s``: None = right after the
    previous segment (plus the settle time)."""

    rate_mmh: float
    duration_s: float
    start_offset_s: float | None = None


@dataclass(frozen=True)
class RecordingSpec:
    """One recording (one bag)."""

    name: str
    platform: str
    segments: tuple[SegmentSpec, ...]
    settle_s: float = 0.0
    speed_mps: float = 3.0
    half_length_m: float = 15.0
    half_width_m: float = 8.0


@dataclass(frozen=True)
class FluctuationOptions:
    """The facility's rate fluctuation around its set point, shared by the whole rain area, and
    the local one at the disdrometer's post (see ``schedule.RateSchedule`` for the calibration)."""

    fluctuation_rel: float = FLUCTUATION_REL
    fluctuation_time_s: float = FLUCTUATION_TIME_S
    local_fluctuation_rel: float = LOCAL_FLUCTUATION_REL
    local_fluctuation_time_s: float = LOCAL_FLUCTUATION_TIME_S


@dataclass(frozen=True, eq=False)
class SimPreset:
    """A validated simulator preset (see the module docstring for the TOML layout)."""

    name: str
    sensor: SensorModel
    scene: str
    seed: int
    start_time_s: float
    fmt: str
    transition_s: float
    gap_s: float
    rain: RainOptions
    fluctuation: FluctuationOptions
    disdrometer: DisdrometerModel
    raw: RawCloudOptions
    validation_s: float
    recordings: tuple[RecordingSpec, ...]
    source: str = ""

    @property
    def n_frames(self) -> int:
        """Frames the session will hold."""
        return sum(int(math.floor(s.duration_s * self.sensor.frame_rate_hz))
                   for r in self.recordings for s in r.segments)

    def with_overrides(self, *, segment_duration_s: float | None = None, rates_mmh: tuple[float, ...] | None = None,
                       seed: int | None = None, fmt: str | None = None) -> SimPreset:
        """A copy with the command-line overrides applied (validated like the file)."""
        recs = []
        for rec in self.recordings:
            segs = rec.segments
            if rates_mmh is not None:
                _check_rates(rates_mmh, "--rates")
                dur = segs[0].duration_s if segs else 60.0
                segs = tuple(SegmentSpec(rate_mmh=float(r), duration_s=dur) for r in rates_mmh)
            if segment_duration_s is not None:
                if not (math.isfinite(segment_duration_s) and segment_duration_s > 0):
                    raise ConfigError("--segment-duration must be > 0 seconds (a finite number), "
                                      f"got {segment_duration_s}")
                if segment_duration_s > MAX_SEGMENT_DURATION_S:
                    raise ConfigError(f"--segment-duration: {segment_duration_s:g} s is over the limit of "
                                      f"{MAX_SEGMENT_DURATION_S:g} s (one day) per segment")
                segs = tuple(dataclasses.replace(s, duration_s=float(segment_duration_s)) for s in segs)
            rec = dataclasses.replace(rec, segments=segs)
            _check_segments(rec, f"recording '{rec.name}'")
            recs.append(rec)
        if fmt is not None and fmt not in FORMATS:
            raise ConfigError(f"--format must be one of {', '.join(FORMATS)}, got '{fmt}'")
        if rates_mmh is not None and len(rates_mmh) > MAX_SEGMENTS:
            raise ConfigError(f"--rates: {len(rates_mmh)} rates is over the limit of {MAX_SEGMENTS} segments")
        out = dataclasses.replace(self, recordings=tuple(recs), seed=self.seed if seed is None else int(seed),
                                  fmt=self.fmt if fmt is None else fmt)
        _check_readings(out, "the command-line overrides")
        return out


def _recording_span_s(rec: RecordingSpec) -> float:
    """Seconds from the recording's start to the end of its last segment (settling included)."""
    cursor = 0.0
    for s in rec.segments:
        start = cursor + rec.settle_s if s.start_offset_s is None else s.start_offset_s
        cursor = start + s.duration_s
    return cursor


def _check_readings(preset: SimPreset, where: str) -> None:
    """The disdrometer log of the whole session stays within MAX_DISDROMETER_READINGS."""
    span = sum(_recording_span_s(r) for r in preset.recordings) + preset.gap_s * len(preset.recordings)
    readings = span / preset.disdrometer.interval_s
    if readings > MAX_DISDROMETER_READINGS:
        raise ConfigError(f"{preset.source or preset.name}: [disdrometer] 'interval_s' = "
                          f"{preset.disdrometer.interval_s:g} s over {span:g} s of session makes {readings:.3g} "
                          f"readings, over the limit of {MAX_DISDROMETER_READINGS:g} ({where}); "
                          "give a longer interval or shorter segments")


def _check_rates(rates: tuple[float, ...], where: str) -> None:
    if not rates:
        raise ConfigError(f"{where}: no rain rates given (empty list)")
    for r in rates:
        if not math.isfinite(r) or r < 0:
            raise ConfigError(f"{where}: rain rates must be >= 0 mm/h, got {r}")


def _check_segments(rec: RecordingSpec, where: str) -> None:
    if not rec.segments:
        raise ConfigError(f"{where}: no segments")
    if len(rec.segments) > MAX_SEGMENTS:
        raise ConfigError(f"{where}: {len(rec.segments)} segments, over the limit of {MAX_SEGMENTS}")
    end = -math.inf
    cursor = 0.0
    for i, s in enumerate(rec.segments):
        if not s.duration_s > 0:
            raise ConfigError(f"{where}: segment #{i + 1} is empty (duration_s = {s.duration_s})")
        if s.duration_s > MAX_SEGMENT_DURATION_S:
            raise ConfigError(f"{where}: segment #{i + 1}: 'duration_s' = {s.duration_s:g} s is over the limit of "
                              f"{MAX_SEGMENT_DURATION_S:g} s (one day)")
        if s.rate_mmh < 0 or not math.isfinite(s.rate_mmh):
            raise ConfigError(f"{where}: segment #{i + 1} has a negative rain rate ({s.rate_mmh} mm/h)")
        start = cursor + rec.settle_s if s.start_offset_s is None else s.start_offset_s
        if start < end:
            raise ConfigError(f"{where}: segment #{i + 1} (starting at {start} s) overlaps the previous one "
                              f"(ending at {end} s)")
        end = start + s.duration_s
        cursor = end
    if cursor > MAX_RECORDING_SPAN_S:
        raise ConfigError(f"{where}: the recording spans {cursor:g} s (settle_s, start_offset_s and durations), "
                          f"over the limit of {MAX_RECORDING_SPAN_S:g} s (one week)")


def parse_rates(text: str) -> tuple[float, ...]:
    """``"15,30,50"`` -> (15.0, 30.0, 50.0); non-numeric or negative values raise ConfigError."""
    out = []
    for part in text.split(","):
        part = part.strip()
        try:
            value = float(part)
        except ValueError:
            raise ConfigError(f"--rates: '{part}' is not a number (give e.g. --rates 15,30,50)") from None
        out.append(value)
    _check_rates(tuple(out), "--rates")
    return tuple(out)


def _recording(sec: Section) -> RecordingSpec:
    name = sec.str("name")
    if not name or "/" in name or name.startswith("."):
        raise ConfigError(f"{sec.where}: 'name' must be a plain folder name, got '{name}'")
    platform = sec.str("platform", "stationary", choices=PLATFORMS)
    settle = sec.float("settle_s", 0.0, minimum=0.0, maximum=MAX_RECORDING_SPAN_S)
    segs: list[SegmentSpec] = []
    if sec.has("segments"):
        if sec.has("rates_mmh"):
            raise ConfigError(f"{sec.where}: give either 'rates_mmh' or [[recordings.segments]], not both")
        for s in sec.subs("segments"):
            segs.append(SegmentSpec(rate_mmh=s.float("rate_mmh", minimum=0.0),
                                    duration_s=s.float("duration_s", maximum=MAX_SEGMENT_DURATION_S),
                                    start_offset_s=s.float("start_offset_s", None, minimum=0.0,
                                                           maximum=MAX_RECORDING_SPAN_S)))
            s.reject_unknown()
    else:
        rates = sec.floats("rates_mmh")
        _check_rates(rates, f"{sec.where} 'rates_mmh'")
        dur = sec.float("segment_duration_s", maximum=MAX_SEGMENT_DURATION_S)
        segs = [SegmentSpec(rate_mmh=r, duration_s=dur) for r in rates]
    kw = {}
    for key in ("speed_mps", "half_length_m", "half_width_m"):
        if sec.has(key):
            if platform != "moving":
                raise ConfigError(f"{sec.where}: '{key}' applies to moving recordings only")
            kw[key] = sec.float(key, positive=True)
    sec.reject_unknown()
    rec = RecordingSpec(name=name, platform=platform, segments=tuple(segs), settle_s=settle, **kw)
    _check_segments(rec, sec.where)
    return rec


def _pairs(sec: Section, key: str, shape: str) -> tuple[tuple[float, float], ...]:
    """A key holding [[x, y], ...] pairs with increasing x (empty when absent)."""
    value = sec.table.get(key, [])
    sec._seen.add(key)
    if not isinstance(value, list):
        raise ConfigError(f"{sec.where}: '{key}' must be an array of {shape} pairs")
    out: list[tuple[float, float]] = []
    for i, pair in enumerate(value):
        if (not isinstance(pair, list) or len(pair) != 2
                or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in pair)):
            raise ConfigError(f"{sec.where}: {key}[{i}] must be {shape}, got {pair!r}")
        out.append((float(pair[0]), float(pair[1])))
    if any(b[0] <= a[0] for a, b in zip(out, out[1:])):
        raise ConfigError(f"{sec.where}: '{key}' rates must increase")
    return tuple(out)


def load_preset(path: str | os.PathLike[str]) -> SimPreset:
    """Parse and validate a simulator preset TOML file.

    Raises :class:`ConfigError` naming the file and key at fault (unknown sensor, negative or
    non-numeric rates, overlapping or empty segments, unknown keys, ...).
    """
    p = Path(path)
    raw = Section(load_toml(p), str(p))
    sim = raw.sub("simulation", required=True)
    sensor_name = sim.str("sensor")
    if sensor_name not in SENSOR_NAMES:
        raise ConfigError(f"{sim.where}: unknown sensor '{sensor_name}' (known: {', '.join(SENSOR_NAMES)})")
    sensor = load_sensor(sensor_name, raw.sub("sensor"))
    name = sim.str("name", p.stem)
    scene = sim.str("scene", "hall", choices=SCENE_NAMES)
    seed = sim.int("seed", 0, minimum=0)
    start = sim.float("start_time_s", 1772582400.0, positive=True)
    fmt = sim.str("format", "mcap", choices=FORMATS)
    transition = sim.float("transition_s", 60.0, minimum=0.0, maximum=MAX_SEGMENT_DURATION_S)
    gap = sim.float("gap_s", 300.0, minimum=0.0, maximum=MAX_RECORDING_SPAN_S)
    sim.reject_unknown()

    r = raw.sub("rain")
    d0_table = _pairs(r, "facility_d0_mm", "[rate_mmh, median_volume_diameter_mm]")
    rain = RainOptions(dsd=r.str("dsd", "marshall-palmer", choices=DSD_KINDS),
                       facility_d0_mm=d0_table,
                       gamma_mu=r.float("gamma_mu", 2.0, minimum=-1.0, maximum=10.0),
                       max_diameter_mm=r.float("max_diameter_mm", 6.0, minimum=1.0, maximum=8.0),
                       backscatter_efficiency=r.float("backscatter_efficiency", RainOptions.backscatter_efficiency,
                                                      positive=True),
                       wet_loss=r.float("wet_loss", 0.3, minimum=0.0, maximum=0.95),
                       wet_gloss=r.float("wet_gloss", 1.0, minimum=0.0),
                       wet_saturation_mmh=r.float("wet_saturation_mmh", 10.0, positive=True))
    if rain.dsd == "facility" and not d0_table:
        raise ConfigError(f"{r.where}: dsd = \"facility\" needs 'facility_d0_mm' = [[rate_mmh, d0_mm], ...] "
                          "(the facility's median volume drop diameter per rate)")
    if any(d0 <= 0 or d0 > rain.max_diameter_mm for _, d0 in d0_table):
        raise ConfigError(f"{r.where}: 'facility_d0_mm' diameters must lie in (0, max_diameter_mm]")
    fluct = FluctuationOptions(
        fluctuation_rel=r.float("fluctuation_rel", FLUCTUATION_REL, minimum=0.0, maximum=0.8),
        fluctuation_time_s=r.float("fluctuation_time_s", FLUCTUATION_TIME_S, positive=True),
        local_fluctuation_rel=r.float("local_fluctuation_rel", LOCAL_FLUCTUATION_REL, minimum=0.0, maximum=0.5),
        local_fluctuation_time_s=r.float("local_fluctuation_time_s", LOCAL_FLUCTUATION_TIME_S, positive=True))
    r.reject_unknown()

    d = raw.sub("disdrometer")
    table = _pairs(d, "overestimate", "[rate_mmh, relative_bias]")
    disdro = DisdrometerModel(interval_s=d.float("interval_s", 10.0, positive=True),
                              accuracy_rel=d.float("accuracy_rel", 0.05, minimum=0.0, maximum=0.5),
                              overestimate=tuple(table),
                              sampling_area_cm2=d.float("sampling_area_cm2", 54.0, positive=True),
                              counting_noise=d.bool("counting_noise", True),
                              dsd=rain.dsd, gamma_mu=rain.gamma_mu, max_diameter_mm=rain.max_diameter_mm,
                              facility_d0_mm=rain.facility_d0_mm,
                              stamp=d.str("stamp", DEFAULT_DISDROMETER_STAMP, choices=DISDROMETER_STAMPS))
    d.reject_unknown()

    o = raw.sub("output")
    base = RawCloudOptions()  # its field defaults are the preset's
    rawopt = RawCloudOptions(mode=o.str("raw_cloud", base.mode, choices=RAW_MODES),
                             crop_size_m=o.float("raw_crop_size_m", base.crop_size_m, positive=True),
                             z_min_m=o.float("raw_z_min_m", base.z_min_m), z_max_m=o.float("raw_z_max_m", base.z_max_m),
                             decimation=o.int("raw_decimation", base.decimation, minimum=1, maximum=360),
                             noise_topic=o.bool("noise_topic", base.noise_topic))
    if rawopt.mode == "none" and not rawopt.noise_topic:
        raise ConfigError(f"{o.where}: with raw_cloud = \"none\" the rain-noise topic is the only cloud; "
                          "noise_topic cannot be false")
    validation = o.float("validation_s", 20.0, positive=True)
    o.reject_unknown()

    recs = tuple(_recording(s) for s in raw.subs("recordings", required=True))
    if not recs:
        raise ConfigError(f"{p}: no [[recordings]]")
    names = [rec.name for rec in recs]
    if len(set(names)) != len(names):
        raise ConfigError(f"{p}: duplicate recording names {names}")
    raw.reject_unknown()
    preset = SimPreset(name=name, sensor=sensor, scene=scene, seed=seed, start_time_s=start, fmt=fmt,
                       transition_s=transition, gap_s=gap, rain=rain, fluctuation=fluct, disdrometer=disdro,
                       raw=rawopt, validation_s=validation, recordings=recs, source=str(p))
    _check_readings(preset, "the preset")
    return preset
