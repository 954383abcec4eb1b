"""One lidar frame in rain: solid returns of the scene plus the detected drop echoes.

Per frame (``FrameSimulator.frame``):

1. the rain table of the current rate draws the detectable drops of all beams as if nothing
   blocked them (``rain.DetectionTable.sample``: a few thousand, not tens of millions);
2. the scene is cast only for the beams that hold a drop (and, when a raw cloud is written, for
   the raw beam set, cast once for a parked vehicle); drops behind the first surface are
   dropped, since no light reaches them;
3. solid echoes get the rain's two-way attenuation, the wetted-surface reflectivity, the
   detection threshold and SNR-dependent range noise;
4. the return logic (``returns.select_returns``) picks the reported echoes per beam.

Points are in the sensor frame. Fields: x y z (float32, m), intensity (float32 holding the integer
reflectivity byte 0-255 the sensor reports, :func:`reported_reflectivity`), ring
(uint16), return_type (uint8, see ``returns``), label (uint8: 0 static, 1 rain, 2 ego vehicle).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from rainfall_core.simulation.rain import BACKSCATTER_EFFICIENCY, TableCache, wet_reflectivity
from rainfall_core.simulation.returns import merge_close_echoes, select_returns, single_echo_type
from rainfall_core.simulation.scene import LABEL_RAIN, Hit, Scene, cast, distance_to
from rainfall_core.simulation.sensors import SensorModel
from rainfall_core.simulation.trajectory import Pose

POINT_DTYPE = np.dtype([("x", np.float32), ("y", np.float32), ("z", np.float32), ("intensity", np.float32),
                        ("ring", np.uint16), ("return_type", np.uint8), ("label", np.uint8)])
RAW_MODES = ("none", "cropped", "decimated", "full")


@dataclass(frozen=True)
class RainOptions:
    """Rain physics settings (see ``rain.py``). ``facility_d0_mm``: ((rate_mmh, median volume
    diameter mm), ...) of a ``facility`` drop size distribution (shape ``gamma_mu``)."""

    dsd: str = "marshall-palmer"
    gamma_mu: float = 2.0
    max_diameter_mm: float = 6.0
    backscatter_efficiency: float = BACKSCATTER_EFFICIENCY
    facility_d0_mm: tuple[tuple[float, float], ...] = ()
    wet_loss: float = 0.3
    wet_gloss: float = 1.0
    wet_saturation_mmh: float = 10.0


@dataclass(frozen=True)
class RawCloudOptions:
    """Which solid returns go into the raw cloud (rain points are always all in it).

    ``mode``: ``none`` (no raw cloud), ``cropped`` (solids inside the box ``crop_size_m`` wide
    and ``z_min_m..z_max_m`` high around the sensor), ``decimated`` (every ``decimation``-th
    firing of every laser), ``full``. ``decimation`` also thins ``cropped``. ``noise_topic``:
    also write the rain-only cloud (required when there is no raw cloud).
    """

    mode: str = "none"
    crop_size_m: float = 20.0
    z_min_m: float = -2.5
    z_max_m: float = 4.0
    decimation: int = 1
    noise_topic: bool = True

def reported_reflectivity(sensor: SensorModel, power: np.ndarray, range_m: np.ndarray) -> np.ndarray:
    """The reflectivity byte the sensor reports for echoes of ``power`` at ``range_m`` (N,), as
    float32 holding integers 0..255.

    The sensor calibrates range and its own form factor away, not the rain's attenuation, and
    reports an integer: calibrated reflectivity times ``intensity_scale`` (110 = 100 % on the
    VLS-128), rounded. Quantized here, at the source, so bags, pcap files and UDP packets carry
    the same integers.
    """
    r = np.where(np.isfinite(range_m), range_m, 0.0)  # beams without a hit report nothing
    comp = power * r ** 2 / np.maximum(sensor.form_factor(r), 1e-12)
    return np.clip(np.rint(sensor.intensity_scale * comp), 0.0, 255.0).astype(np.float32)


@dataclass
class FrameOutput:
    """One simulated frame: ``noise`` (rain points only) and ``raw`` (None without a raw cloud).

    ``raw_beam`` / ``raw_range_m``: (P,) the beam (``sensors``' firing-major index) and the reported
    range of each raw point, so a packet encoder can place the points on the firing grid without
    inverting their coordinates.
    """

    rate_mmh: float
    noise: np.ndarray
    raw: np.ndarray | None
    raw_beam: np.ndarray | None = None
    raw_range_m: np.ndarray | None = None


class FrameSimulator:
    """Simulates frames of one sensor in one scene.

    Args:
        sensor, scene: what and where.
        rain: physics options.
        raw: raw-cloud options.
        rain_range_m: farthest range at which drops are tabulated (and scene culling radius).
    """

    def __init__(self, sensor: SensorModel, scene: Scene, *, rain: RainOptions = RainOptions(),
                 raw: RawCloudOptions = RawCloudOptions(), rain_range_m: float = 25.0) -> None:
        self.sensor = sensor
        self.scene = scene
        self.rain = rain
        self.raw = raw
        self.rain_range_m = rain_range_m
        self.dirs = sensor.beam_directions()
        self.rings = sensor.beam_rings()
        self.tables = TableCache(sensor, dsd_kind=rain.dsd, mu=rain.gamma_mu, d_max_mm=rain.max_diameter_mm,
                                 backscatter_efficiency=rain.backscatter_efficiency, d0_table=rain.facility_d0_mm)
        self.prims = scene.primitives
        self._refl = np.array([p.reflectivity for p in self.prims])
        self._label = np.array([p.label for p in self.prims], dtype=np.uint8)
        self._wet = np.array([p.wettable for p in self.prims])
        self._nworld = len(scene.world)
        mount = np.asarray(scene.sensor_mount_m, dtype=float)
        # The vehicle moves with the sensor: cast it once for every beam, in the vehicle frame.
        self._ego = cast(scene.vehicle, mount, self.dirs, index_offset=self._nworld)
        self._mount = mount
        self._raw_beams: np.ndarray | None = None  # mode "none": no raw cloud
        if raw.mode != "none":
            k = 1 if raw.mode == "full" else max(int(raw.decimation), 1)
            steps = np.arange(sensor.azimuth_steps)[::k]
            self._raw_beams = (steps[:, None] * sensor.n_lasers + np.arange(sensor.n_lasers)[None, :]).reshape(-1)
        self._raw_cache: tuple[tuple[float, float, float], tuple[np.ndarray, Hit]] | None = None
        self._all_cache: tuple[tuple[float, float, float], Hit] | None = None
        self._solid_cache: tuple[tuple, tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]] | None = None

    def raw_solid_points(self, pose: Pose, rate_mmh: float) -> int:
        """Solid points of the raw cloud at ``pose`` and ``rate_mmh`` (for size estimates)."""
        if self._raw_beams is None:
            return 0
        table = self.tables.get(rate_mmh)
        alpha = table.alpha_per_m if table is not None else 0.0
        beams, hit = self._raw_hits(pose)
        p = self._solid_power(hit, alpha, rate_mmh)
        s = self.sensor
        det = (p > s.threshold) & (hit.range_m >= s.min_range_m) & (hit.range_m <= s.max_range_m)
        return int(det.sum())

    # -- scene -----------------------------------------------------------------------------------
    def _cast(self, beams: np.ndarray, pose: Pose, radius_m: float | None) -> Hit:
        """World + ego hits of ``beams`` at ``pose``; world primitives farther than ``radius_m``
        from the sensor are skipped (exact for anything closer than the radius)."""
        rot = pose.rotation()
        origin = pose.position_m + rot @ self._mount
        dirs_w = self.dirs[beams] @ rot.T
        world = self.scene.world
        if radius_m is not None:
            keep = [i for i, p in enumerate(world) if distance_to(p, origin) <= radius_m]
        else:
            keep = list(range(len(world)))
        hit = cast(tuple(world[i] for i in keep), origin, dirs_w)
        idx = np.where(hit.index >= 0, np.asarray(keep + [0], dtype=np.int32)[hit.index], -1)
        ego = Hit(self._ego.range_m[beams], self._ego.index[beams], self._ego.cos_inc[beams])
        closer = ego.range_m < hit.range_m
        return Hit(np.where(closer, ego.range_m, hit.range_m), np.where(closer, ego.index, idx),
                   np.where(closer, ego.cos_inc, hit.cos_inc))

    def _drop_beam_hits(self, beams: np.ndarray, pose: Pose) -> Hit:
        """Hits of the beams holding drops. A parked vehicle casts every beam once and indexes the
        result; a moving one casts just these beams (a few thousand) at this pose."""
        if pose.velocity_mps.any() or pose.yaw_rate_rps:
            return self._cast(beams, pose, self.rain_range_m + 1.0)
        key = (float(pose.position_m[0]), float(pose.position_m[1]), float(pose.yaw_rad))
        if self._all_cache is None or self._all_cache[0] != key:
            everything = np.arange(self.sensor.n_beams)
            self._all_cache = (key, self._cast(everything, pose, self.rain_range_m + 1.0))
        h = self._all_cache[1]
        return Hit(h.range_m[beams], h.index[beams], h.cos_inc[beams])

    def _raw_hits(self, pose: Pose) -> tuple[np.ndarray, Hit]:
        """The raw beam set and its hits at ``pose`` (cached while the vehicle is parked)."""
        key = (float(pose.position_m[0]), float(pose.position_m[1]), float(pose.yaw_rad))
        if self._raw_cache is not None and self._raw_cache[0] == key:
            return self._raw_cache[1]
        beams = self._raw_beams
        assert beams is not None  # called only when a raw cloud is written
        radius = None
        if self.raw.mode == "cropped":
            radius = float(np.hypot(self.raw.crop_size_m / 2 * np.sqrt(2),
                                    max(abs(self.raw.z_min_m), self.raw.z_max_m)))
        hit = self._cast(beams, pose, radius)
        if self.raw.mode == "cropped":
            # Keep only beams whose surface lies in the box (with a margin for range noise).
            xyz = self.dirs[beams] * np.where(np.isfinite(hit.range_m), hit.range_m, 1e9)[:, None]
            half = self.raw.crop_size_m / 2.0 + 0.1
            inside = ((np.abs(xyz[:, 0]) <= half) & (np.abs(xyz[:, 1]) <= half)
                      & (xyz[:, 2] >= self.raw.z_min_m - 0.1) & (xyz[:, 2] <= self.raw.z_max_m + 0.1))
            beams = beams[inside]
            hit = Hit(hit.range_m[inside], hit.index[inside], hit.cos_inc[inside])
        if not (pose.velocity_mps.any() or pose.yaw_rate_rps):
            self._raw_cache = (key, (beams, hit))  # a moving platform never repeats a pose
        return beams, hit

    def _raw_solids(self, pose: Pose, hit: Hit, alpha: float, rate_mmh: float
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Power, detection, range-noise sigma and reported intensity of the raw beam set's solid
        echoes (each (B_raw,)). A parked vehicle sees the same surfaces every frame: these are kept
        per rain-table rate (1 % steps, as the drop tables), so a frame recomputes only its noise."""
        s = self.sensor
        parked = not (pose.velocity_mps.any() or pose.yaw_rate_rps)
        key = (float(pose.position_m[0]), float(pose.position_m[1]), float(pose.yaw_rad),
               self.tables.key(rate_mmh) if rate_mmh > 1e-3 else None)
        if parked and self._solid_cache is not None and self._solid_cache[0] == key:
            return self._solid_cache[1]
        rate = math.exp(key[3] * math.log1p(self.tables.step_rel)) if parked and key[3] is not None else rate_mmh
        p = self._solid_power(hit, alpha, rate if rate_mmh > 1e-3 else rate_mmh)
        det = (p > s.threshold) & (hit.range_m >= s.min_range_m) & (hit.range_m <= s.max_range_m)
        snr = p / s.threshold
        sigma = s.range_noise_m * np.sqrt(1.0 + 10.0 / np.maximum(snr, 1e-9))
        out = (p, det, sigma, self._intensity(p, hit.range_m))
        if parked:
            self._solid_cache = (key, out)
        return out

    # -- physics ---------------------------------------------------------------------------------
    def _solid_power(self, hit: Hit, alpha: float, rate_mmh: float) -> np.ndarray:
        r = hit.range_m
        idx = np.maximum(hit.index, 0)
        rho = self._refl[idx]
        wet = wet_reflectivity(rho, hit.cos_inc, rate_mmh, wet_loss=self.rain.wet_loss,
                               wet_gloss=self.rain.wet_gloss, saturation_mmh=self.rain.wet_saturation_mmh)
        dry = rho * np.clip(hit.cos_inc, 0.0, 1.0)
        eff = np.where(self._wet[idx], wet, dry)
        with np.errstate(divide="ignore", invalid="ignore"):
            p = (eff * np.exp(-2.0 * alpha * r) * self.sensor.form_factor(r) * self.sensor.window_transmission(rate_mmh)
                 / r ** 2)
        return np.where((hit.index >= 0) & np.isfinite(r), p, 0.0)

    def _noisy_range(self, rng: np.random.Generator, r: np.ndarray, power: np.ndarray) -> np.ndarray:
        # Range noise grows as the SNR falls; reported ranges are quantized.
        snr = power / self.sensor.threshold
        sigma = self.sensor.range_noise_m * np.sqrt(1.0 + 10.0 / np.maximum(snr, 1e-9))
        noisy = r + sigma * rng.standard_normal(len(r))
        q = self.sensor.distance_resolution_m
        return np.round(noisy / q) * q

    def _points(self, beams: np.ndarray, r: np.ndarray, intensity: np.ndarray, rtype: np.ndarray,
                label: np.ndarray) -> np.ndarray:
        out = np.empty(len(beams), dtype=POINT_DTYPE)
        xyz = self.dirs[beams] * r[:, None]
        out["x"], out["y"], out["z"] = xyz[:, 0], xyz[:, 1], xyz[:, 2]
        out["intensity"] = intensity
        out["ring"] = self.rings[beams]
        out["return_type"] = rtype
        out["label"] = label
        return out

    def _intensity(self, power: np.ndarray, r: np.ndarray) -> np.ndarray:
        return reported_reflectivity(self.sensor, power, r)

    def frame(self, rng: np.random.Generator, rate_mmh: float, pose: Pose) -> FrameOutput:
        """Simulate one frame at experienced rate ``rate_mmh`` and vehicle ``pose``."""
        s = self.sensor
        th = s.threshold
        mode = s.return_mode
        table = self.tables.get(rate_mmh)
        alpha = table.alpha_per_m if table is not None else 0.0
        if table is not None:
            d_beam, d_r, _d_mm, d_p = table.sample(rng, s.n_beams)
        else:
            d_beam = np.zeros(0, dtype=np.int64)
            d_r = d_p = np.zeros(0)
        ub, inv = np.unique(d_beam, return_inverse=True)
        hit = self._drop_beam_hits(ub, pose)
        # A drop exists only in front of the first surface (and inside the reported range).
        visible = (d_r < hit.range_m[inv]) & (d_r <= s.max_range_m)
        d_beam, d_r, d_p, inv = d_beam[visible], d_r[visible], d_p[visible], inv[visible]
        s_p = self._solid_power(hit, alpha, rate_mmh)
        s_det = (s_p > th) & (hit.range_m >= s.min_range_m) & (hit.range_m <= s.max_range_m)
        # Candidate echoes of the beams holding drops: the drops, then the detected solids.
        n_d = len(d_beam)
        sol = np.flatnonzero(s_det)
        e_beam = np.concatenate([d_beam, ub[sol]])
        e_r = np.concatenate([d_r, hit.range_m[sol]])
        e_p = np.concatenate([d_p, s_p[sol]])
        apart = np.flatnonzero(merge_close_echoes(e_beam, e_r, e_p, s.dual_separation_m))
        keep, rtype = select_returns(e_beam[apart], e_r[apart], e_p[apart], mode)
        keep = apart[keep]
        kd = keep < n_d
        drop_idx, drop_rt = keep[kd], rtype[kd]
        r_noisy = self._noisy_range(rng, d_r[drop_idx], d_p[drop_idx])
        # The sensor drops echoes whose measured range falls into its blind zone.
        inside = r_noisy >= s.min_range_m
        drop_idx, drop_rt, r_noisy = drop_idx[inside], drop_rt[inside], r_noisy[inside]
        noise = self._points(d_beam[drop_idx], r_noisy, self._intensity(d_p[drop_idx], d_r[drop_idx]), drop_rt,
                             np.full(len(drop_idx), LABEL_RAIN, dtype=np.uint8))
        if self._raw_beams is None:
            return FrameOutput(rate_mmh=float(rate_mmh), noise=noise, raw=None)
        raw, raw_beam, raw_range = self._raw_cloud(rng, pose, alpha, rate_mmh, ub, sol, keep[~kd] - n_d, rtype[~kd],
                                                   noise, d_beam[drop_idx], r_noisy)
        return FrameOutput(rate_mmh=float(rate_mmh), noise=noise, raw=raw, raw_beam=raw_beam, raw_range_m=raw_range)

    def _raw_cloud(self, rng: np.random.Generator, pose: Pose, alpha: float, rate_mmh: float, ub: np.ndarray,
                   sol: np.ndarray, kept_sol: np.ndarray, kept_sol_rt: np.ndarray, noise: np.ndarray,
                   noise_beam: np.ndarray, noise_range: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The raw cloud (solids, then the rain points), with each point's beam and range."""
        s = self.sensor
        beams, hit = self._raw_hits(pose)
        p, det, sigma, inten = self._raw_solids(pose, hit, alpha, rate_mmh)
        det = det.copy()
        rtype = np.full(len(beams), single_echo_type(s.return_mode), dtype=np.uint8)
        # Beams that also hold drops: their solid echo follows the return logic of the frame.
        pos = np.searchsorted(beams, ub)
        in_raw = (pos < len(beams)) & (beams[np.minimum(pos, len(beams) - 1)] == ub)
        if in_raw.any():
            det[pos[in_raw]] = False
            reported = ub[sol[kept_sol]]
            rpos = np.searchsorted(beams, reported)
            ok = (rpos < len(beams)) & (beams[np.minimum(rpos, len(beams) - 1)] == reported)
            det[rpos[ok]] = True
            rtype[rpos[ok]] = kept_sol_rt[ok]
        sel = np.flatnonzero(det)
        q = s.distance_resolution_m
        r = np.round((hit.range_m[sel] + sigma[sel] * rng.standard_normal(len(sel))) / q) * q  # _noisy_range
        idx = hit.index[sel]
        solids = self._points(beams[sel], r, inten[sel], rtype[sel], self._label[idx])
        solid_beam = beams[sel]
        if self.raw.mode == "cropped":
            half = self.raw.crop_size_m / 2.0
            inside = ((np.abs(solids["x"]) <= half) & (np.abs(solids["y"]) <= half)
                      & (solids["z"] >= self.raw.z_min_m) & (solids["z"] <= self.raw.z_max_m))
            solids, solid_beam, r = solids[inside], solid_beam[inside], r[inside]
        return (np.concatenate([solids, noise]), np.concatenate([solid_beam, noise_beam]).astype(np.int64),
                np.concatenate([r, noise_range]))

