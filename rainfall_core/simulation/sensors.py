"""Lidar sensor models: per-laser angles from factory tables plus the optics and detector.

The per-laser elevation and azimuth offset come from the packaged JSON tables
(``simulation/sensors/*.json``, factory calibrations of the Velodyne VLS-128 and VLP-32C). The
rest are datasheet-class values of this sensor class; every one can be overridden from a
preset's ``[sensor]`` table.

Beams of one frame are ordered firing-major: beam ``b`` is firing ``b // L`` of laser ``b % L``
(L lasers), so a frame has ``B = azimuth_steps * L`` beams (230,400 for the VLS-128).

Received power model (relative units, see ``rain.py``): an extended diffuse target of
reflectivity ``rho`` at range ``r`` returns ``rho * cos(incidence) * T(r) * O(r) / r**2`` with
two-way rain transmission ``T``, the wet exit window's transmission and the receiver's near-field
overlap ``O``; a return is registered when that exceeds ``threshold``. Water on the window also
spreads the beam, so in heavier rain drops far from the sensor are harder to see while the count
near it still grows: the rain cloud's mean range and spread do not simply grow with the rate. The
threshold is set from the range at which a 10 % target
is still detected: ``threshold = 0.1 / range_10pct_m**2``.
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass
from functools import cached_property
from importlib import resources

import numpy as np

from rainfall_core.config import Section
from rainfall_core.errors import ConfigError

SENSOR_NAMES = ("vls128", "vlp32c", "os1-64", "os1-128")
RETURN_MODES = ("strongest", "last", "dual")


@dataclass(frozen=True, eq=False)
class SensorModel:
    """A spinning multi-beam lidar.

    Attributes:
        name: preset name (``vls128`` or ``vlp32c``).
        elevation_rad: (L,) vertical angle of each laser.
        azimuth_offset_rad: (L,) horizontal firing offset of each laser.
        azimuth_steps: firings per laser per revolution (1800 = 0.2 deg at 10 Hz).
        frame_rate_hz: revolutions per second.
        min_range_m: blind zone; echoes closer than this are not reported.
        max_range_m: echoes beyond this are not reported.
        aperture_m: beam diameter at the exit window.
        divergence_h_rad, divergence_v_rad: full beam divergence (horizontal, vertical).
        range_10pct_m: range at which a 10 % diffuse target is at the detection threshold.
        overlap_range_m, overlap_exponent: the receiver's geometric overlap
            ``O(r) = 1 - exp(-(r / r_o)^k)``: transmitter and receiver sit side by side (biaxial
            optics), so close to the window the receiver's narrow field of view sees little of the
            beam, and the overlap rises steeply once the beam enters it; ``r_o = 0`` disables it.
            ``overlap_floor`` is the defocused and stray light that reaches the detector from a
            target before the beam enters the field of view (``O = max(O, floor)``): solid surfaces
            at 1-2 m (the car body) are still seen, their echo being 10^3-10^4 times the
            threshold; single rain drops close to the sensor mostly are not.
        pulse_length_m: range cell that one laser pulse illuminates at once (``c tau / 2``, 5 ns):
            the receiver adds the echoes of all drops in it (``rain.DetectionTable``).
        range_noise_m: range noise (1 sigma) of a strong return; grows as the SNR falls.
        intensity_scale: reported intensity per unit of range-compensated reflectivity
            (100 = Velodyne's 0-100 diffuse scale); clipped to 0..255.
        return_mode: ``strongest``, ``last`` or ``dual`` (strongest and last).
        distance_resolution_m: range quantization of reported points.
        window_loss: two-way transmission lost through a fully wet exit window.
        window_spread: relative growth of the beam divergence through a fully wet window (the
            drops on the cover act as small lenses).
        window_saturation_mmh: rain rate scale of the window's wetness ``1 - exp(-R / scale)``.
    """

    name: str
    elevation_rad: np.ndarray
    azimuth_offset_rad: np.ndarray
    azimuth_steps: int = 1800
    frame_rate_hz: float = 10.0
    min_range_m: float = 1.0
    max_range_m: float = 245.0
    aperture_m: float = 0.015
    divergence_h_rad: float = 3.0e-3
    divergence_v_rad: float = 1.5e-3
    range_10pct_m: float = 80.5
    overlap_range_m: float = 5.0
    overlap_exponent: float = 5.0
    overlap_floor: float = 1e-2
    pulse_length_m: float = 0.75
    range_noise_m: float = 0.02
    intensity_scale: float = 100.0
    return_mode: str = "dual"
    distance_resolution_m: float = 0.004
    window_loss: float = 0.0
    window_spread: float = 0.5
    window_saturation_mmh: float = 30.0

    @property
    def n_lasers(self) -> int:
        return int(self.elevation_rad.shape[0])

    @property
    def n_beams(self) -> int:
        return self.n_lasers * self.azimuth_steps

    @property
    def threshold(self) -> float:
        """Detector threshold (clear air) in the relative power units of the module docstring."""
        return 0.1 / self.range_10pct_m ** 2

    def window_wetness(self, rate_mmh: float) -> float:
        """Wetness of the exit window in [0, 1): saturates with the rain rate."""
        return -math.expm1(-max(rate_mmh, 0.0) / self.window_saturation_mmh)

    def beam_widths_m(self, range_m: np.ndarray, rate_mmh: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
        """Horizontal and vertical beam diameter (m) at ``range_m`` (any shape).

        Water on the exit window acts as small lenses that spread the beam: the divergence grows
        by ``1 + window_spread * wetness``.
        """
        k = 1.0 + self.window_spread * self.window_wetness(rate_mmh)
        return (self.aperture_m + k * self.divergence_h_rad * range_m,
                self.aperture_m + k * self.divergence_v_rad * range_m)

    def window_transmission(self, rate_mmh: float) -> float:
        """Two-way transmission of the wet exit window at ``rate_mmh`` (1 when dry)."""
        return 1.0 - self.window_loss * self.window_wetness(rate_mmh)

    def overlap(self, range_m: np.ndarray) -> np.ndarray:
        """Near-field overlap factor in [0, 1] at ``range_m``."""
        if self.overlap_range_m <= 0:
            return np.ones_like(np.asarray(range_m, dtype=float))
        geometric = -np.expm1(-(np.asarray(range_m, dtype=float) / self.overlap_range_m) ** self.overlap_exponent)
        return np.maximum(geometric, self.overlap_floor)

    @cached_property
    def _beam_table(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        steps = np.arange(self.azimuth_steps)
        base = 2.0 * np.pi * steps / self.azimuth_steps
        az = (base[:, None] + self.azimuth_offset_rad[None, :]).reshape(-1)
        el = np.broadcast_to(self.elevation_rad[None, :], (self.azimuth_steps, self.n_lasers)).reshape(-1)
        ce = np.cos(el)
        dirs = np.stack([ce * np.cos(az), ce * np.sin(az), np.sin(el)], axis=1)
        ring = np.broadcast_to(np.argsort(np.argsort(self.elevation_rad)).astype(np.uint16)[None, :],
                               (self.azimuth_steps, self.n_lasers)).reshape(-1).copy()
        return dirs, ring, np.mod(az, 2.0 * np.pi)

    def beam_directions(self) -> np.ndarray:
        """(B, 3) unit vectors of every beam in the sensor frame (x forward, y left, z up)."""
        return self._beam_table[0]

    def beam_rings(self) -> np.ndarray:
        """(B,) uint16 ring number (0 = lowest laser), as Velodyne drivers publish it."""
        return self._beam_table[1]

    def beam_azimuths(self) -> np.ndarray:
        """(B,) azimuth of each beam in [0, 2 pi)."""
        return self._beam_table[2]


_FLOAT_KEYS = ("frame_rate_hz", "min_range_m", "max_range_m", "aperture_m", "divergence_h_rad",
               "divergence_v_rad", "range_10pct_m", "range_noise_m", "intensity_scale",
               "distance_resolution_m", "window_saturation_mmh")


#: Ouster OS1 datasheet values (OS1 datasheet: range 0.8-120 m at 80 %, 0.8-40 m at 10 % reflectivity,
#: 10 mm exit beam, divergence 0.13 deg FWHM for 64 beams and 0.18 deg for 128, one (strongest)
#: return; 1024 columns at 10 Hz is the default lidar mode; the range field counts millimetres; the
#: calibrated reflectivity byte is 0-100 for diffuse targets).
OUSTER_OS1 = {
    name: {"azimuth_steps": 1024, "min_range_m": 0.8, "max_range_m": 120.0, "range_10pct_m": 40.0,
           "aperture_m": 0.010, "divergence_h_rad": math.radians(div), "divergence_v_rad": math.radians(div),
           "return_mode": "strongest", "intensity_scale": 100.0, "distance_resolution_m": 0.001}
    for name, div in (("os1-64", 0.13), ("os1-128", 0.18))}


def _table(name: str) -> dict:
    text = resources.files("rainfall_core.simulation").joinpath("sensors").joinpath(f"{name}.json").read_text("utf-8")
    return json.loads(text)


def load_sensor(name: str, section: Section | None = None) -> SensorModel:
    """The sensor preset ``name`` with the overrides of a preset's ``[sensor]`` table.

    Raises :class:`ConfigError` for an unknown sensor or an invalid override.
    """
    if name not in SENSOR_NAMES:
        raise ConfigError(f"unknown sensor '{name}' (known: {', '.join(SENSOR_NAMES)})")
    tab = _table(name)
    el = np.asarray(tab["elevation_rad"], dtype=float)
    az = np.asarray(tab["azimuth_offset_rad"], dtype=float)
    # Datasheet differences: the VLP-32C reaches a little less far.
    defaults: dict = {"distance_resolution_m": float(tab.get("distance_resolution_m", 0.004))}
    if name == "vlp32c":
        defaults.update(max_range_m=200.0)
    if name.startswith("os1"):
        defaults.update(OUSTER_OS1[name])
    model = SensorModel(name=name, elevation_rad=el, azimuth_offset_rad=az, **defaults)
    if section is None:
        return model
    changes: dict = {}
    for key in _FLOAT_KEYS:
        if section.has(key):
            changes[key] = section.float(key, positive=True)
    if section.has("overlap_floor"):
        changes["overlap_floor"] = section.float("overlap_floor", minimum=0.0, maximum=1.0)
    if section.has("overlap_exponent"):
        changes["overlap_exponent"] = section.float("overlap_exponent", minimum=1.0, maximum=12.0)
    for key in ("overlap_range_m", "window_spread", "pulse_length_m"):
        if section.has(key):
            changes[key] = section.float(key, minimum=0.0)
    if section.has("window_loss"):
        changes["window_loss"] = section.float("window_loss", minimum=0.0, maximum=0.95)
    if section.has("azimuth_steps"):
        changes["azimuth_steps"] = section.int("azimuth_steps", minimum=36, maximum=7200)
    if section.has("return_mode"):
        changes["return_mode"] = section.str("return_mode", choices=RETURN_MODES)
    section.reject_unknown()
    model = dataclasses.replace(model, **changes)
    if not model.max_range_m > model.min_range_m:
        raise ConfigError(f"{section.where}: max_range_m must exceed min_range_m")
    return model
