"""Lidar sensor models: per-laser angles from factory tables plus the optics and the detector.

The per-laser elevation and azimuth offset come from the packaged JSON tables
(``simulation/sensors/*.json``, factory calibrations of the Velodyne VLS-128 and VLP-32C). Every
other parameter is listed below with its source, or marked as an assumption with its plausible
range; each can be overridden from a preset's ``[sensor]`` table.

Beams of one frame are ordered firing-major: beam ``b`` is firing ``b // L`` of laser ``b % L``
(L lasers), so a frame has ``B = azimuth_steps * L`` beams (230,400 for the VLS-128).

Link budget (relative power units, see ``rain.py`` for drops). An extended diffuse target of
reflectivity ``rho`` at range ``r`` returns ``P = rho cos(incidence) T(r) W G(r) / r^2`` (two-way
rain transmission ``T``, wet exit window ``W``, receiver form factor ``G``); a return is
registered when ``P`` exceeds ``threshold = 0.1 / range_10pct_m^2``, the power of a 10 % target
at the range where the sensor still detects it.

Near field. A receiver whose optics image the far field (focused at infinity, biaxial or with a
central obstruction) collects only part of the light of a close target: the geometric form
factor grows as ``r^2`` up to a full-overlap range and is 1 beyond it (Harms, Appl. Opt. 18,
1979; Halldorsson & Langerholc, Appl. Opt. 17, 1978), so inside that range the received power of
a target no longer grows as it comes closer ("geometric compression"). The sensor reports
calibrated reflectivity, i.e. it divides by its own range and form factor, so in the near field
its detection limit is a constant reflectivity: ``G(r) = min(1, (r / r_full)^2)`` with
``r_full = range_10pct_m * sqrt(near_floor / 0.1)``, and a close target is detected when its
calibrated reflectivity exceeds ``near_floor``. The manuals say the smallest reflectivity value
(0) is "one step above noise", and the authors' real rain echoes have integer intensity with
median 1 on the 0-100 scale: ``near_floor`` is one reflectivity step (VLS-128 0-110 for 0-100 %,
so 1/110; VLP-32C 1/100). Assumption, plausible 0.5-2 %: no manual gives the form factor's
scale; a receiver seeing every drop down to the 10 %-target threshold at 1-3 m would report a
drop echo in nearly every beam in 15 mm/h rain (10^5 points a frame, intensity 0), which real
sensors do not.

Sources (VLS-128 User Manual 63-9483 Rev A; VLP-32C User Manual 63-9325; VLP-16 User Manual
63-9243 Rev D):

* divergence 3.0 mrad horizontal, 1.5 mrad vertical: VLS-128 manual, Table F-1 (same class for the
  VLP-32C: assumption);
* ``min_range_m`` 1 m: the VLP-16 manual gives "1 m to 100 m"; the datasheets state no minimum and
  the ROS driver drops returns closer than 0.9 m;
* ``dual_separation_m`` 1 m: "the sensor records both returns only when the separation between the
  two objects is one meter or more" (VLS-128 manual 6.2.3);
* reflectivity scale: diffuse 0-110 for 0-100 % (VLS-128, 6.1), 0-100 (VLP-32C, 6.1); distance in
  4 mm units (9.3.1.3);
* ``range_10pct_m``: assumption, 100 m (VLS-128: "up to 245 m" for bright targets; HDL-64E: 50 m
  for 10 % pavement), plausible 50-220 m; rain echoes, all in the near field, do not depend on it;
* ``aperture_m`` 1.5 cm: assumption (exit beam of this sensor class ~1-3 cm);
* ``pulse_length_m`` 0.75 m (5 ns): assumption, plausible 0.5-1.5 m;
* ``window_loss``, ``window_spread``: wet exit window, assumptions (0 and 0: no source; plausible
  0-0.3 and 0-0.5).

Ouster OS1-64 / OS1-128 (``os1-64``, ``os1-128``; OS1 datasheet; Ouster firmware user manual):
beam altitudes and azimuths from the factory intrinsics of two units published with the Ouster
SDK's test metadata (the JSON tables); all beams of a column fire at once; 1024 columns at 10 Hz
(the default lidar mode ``1024x10``); ``min_range_m`` 0.8 and ``max_range_m`` 120 (datasheet: "0.8 m
- 120 m @ 80 % reflective lambertian target"); ``range_10pct_m`` 40 ("0.8 m - 40 m @ 10 %", in
100 klx sunlight: indoors it reaches farther, which changes only far targets); ``aperture_m``
10 mm ("beam diameter exiting sensor"); divergence 0.13 deg (64 beams) and 0.18 deg (128) FWHM on
both axes; one (strongest) return; ``range_noise_m`` 1.5 cm ("range repeatability SNR > 250:
+-1.5 cm"); the range field counts millimetres; the calibrated reflectivity byte is 0-100 for
diffuse targets, so ``intensity_scale`` 100 and ``near_floor`` one step, 1/100 (the same rule as the
Velodyne sensors'); ``pulse_length_m`` and ``dual_separation_m`` as above (assumptions).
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
from rainfall_core.settings import DEFAULT_FRAME_RATE_HZ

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
        near_floor: smallest calibrated reflectivity (fraction) detected in the near field; sets
            the receiver form factor's full-overlap range (module docstring). 0 disables the form
            factor (``G = 1``).
        pulse_length_m: range cell that one laser pulse illuminates at once (``c tau / 2``, 5 ns):
            the receiver adds the echoes of all drops in it (``rain.DetectionTable``).
        range_noise_m: range noise (1 sigma) of a strong return; grows as the SNR falls.
        intensity_scale: reported reflectivity byte per unit of calibrated reflectivity (110 on the
            VLS-128, 100 on the VLP-32C); rounded to an integer and clipped to 0..255.
        return_mode: ``strongest``, ``last`` or ``dual`` (strongest and last).
        dual_separation_m: two echoes of one pulse closer than this are one return.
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
    frame_rate_hz: float = DEFAULT_FRAME_RATE_HZ
    min_range_m: float = 1.0
    max_range_m: float = 245.0
    aperture_m: float = 0.015
    divergence_h_rad: float = 3.0e-3
    divergence_v_rad: float = 1.5e-3
    range_10pct_m: float = 100.0
    near_floor: float = 1.0 / 110.0
    pulse_length_m: float = 0.75
    range_noise_m: float = 0.02
    intensity_scale: float = 110.0
    return_mode: str = "dual"
    dual_separation_m: float = 1.0
    distance_resolution_m: float = 0.004
    window_loss: float = 0.0
    window_spread: float = 0.0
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

    @property
    def full_overlap_range_m(self) -> float:
        """Range beyond which the receiver's form factor is 1 (0 without a near-field floor)."""
        return self.range_10pct_m * math.sqrt(max(self.near_floor, 0.0) / 0.1)

    def form_factor(self, range_m: np.ndarray) -> np.ndarray:
        """Receiver form factor ``G(r) = min(1, (r / r_full)^2)`` in (0, 1] at ``range_m``."""
        r = np.asarray(range_m, dtype=float)
        full = self.full_overlap_range_m
        if full <= 0:
            return np.ones_like(r)
        return np.minimum((r / full) ** 2, 1.0)

    def reflectivity_threshold(self, range_m: np.ndarray) -> np.ndarray:
        """Smallest calibrated reflectivity detected at ``range_m``: ``max(near_floor, 0.1 (r / R10)^2)``."""
        r = np.asarray(range_m, dtype=float)
        return self.threshold * r ** 2 / self.form_factor(r)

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
#: Keys of an older simulator, refused with a hint (the overlap was a shape fitted to counts).
_RETIRED_KEYS = {"overlap_range_m": "near_floor", "overlap_exponent": "near_floor", "overlap_floor": "near_floor"}


#: The Ouster OS1-64 / OS1-128 (sources in the module docstring).
OUSTER_OS1 = {
    name: {"azimuth_steps": 1024, "min_range_m": 0.8, "max_range_m": 120.0, "range_10pct_m": 40.0,
           "aperture_m": 0.010, "divergence_h_rad": math.radians(div), "divergence_v_rad": math.radians(div),
           "return_mode": "strongest", "intensity_scale": 100.0, "near_floor": 1.0 / 100.0,
           "range_noise_m": 0.015, "distance_resolution_m": 0.001}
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
    # Manual differences: the VLP-32C reaches a little less far and its diffuse scale is 0-100.
    defaults: dict = {"distance_resolution_m": float(tab.get("distance_resolution_m", 0.004))}
    if name == "vlp32c":
        defaults.update(max_range_m=200.0, intensity_scale=100.0, near_floor=1.0 / 100.0, range_10pct_m=80.0)
    if name in OUSTER_OS1:
        defaults.update(OUSTER_OS1[name])
    model = SensorModel(name=name, elevation_rad=el, azimuth_offset_rad=az, **defaults)
    if section is None:
        return model
    changes: dict = {}
    for key in _FLOAT_KEYS:
        if section.has(key):
            changes[key] = section.float(key, positive=True)
    for old, new in _RETIRED_KEYS.items():
        if section.has(old):
            raise ConfigError(f"{section.where}: '{old}' is gone (the receiver overlap was a shape fitted to point "
                              f"counts); the near field is set by '{new}' (smallest reflectivity detected close by)")
    if section.has("near_floor"):
        changes["near_floor"] = section.float("near_floor", minimum=0.0, maximum=1.0)
    for key in ("window_spread", "pulse_length_m", "dual_separation_m"):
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
