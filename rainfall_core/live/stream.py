"""The streaming core: frames in, a posterior at every window step out.

frames -> crop -> online noise extraction -> frame features -> rolling window -> posterior.
The functions are the batch pipeline's own (``CropBox.mask``, ``preprocess.extract_label``,
``features.frame_features``, the window mean/std of ``features.windows``), so on the same frames
the window features equal those of ``pipeline.frame_table`` + ``features.compute_windows``
(``tests/test_live_stream.py``).

Noise modes online:

* ``none``: every cropped point is rain noise (a rain-only cloud);
* ``label``: the points whose label field is a rain label (recorded bags);
* ``background``: a voxel occupancy model learned over the first ``learn_s`` seconds (frames of
  that time give no features yet: ``StepResult.learning``), then updated at every frame with an
  exponential forgetting of time constant ``update_s``, so a car parked later becomes background
  and a door opened stops being one. The batch mode learns once from the whole recording, so its
  numbers differ from the online ones by design.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field

import numpy as np

from rainfall_core.errors import ConfigError
from rainfall_core.features import MstNormalizer, frame_features
from rainfall_core.model import support_of
from rainfall_core.preprocess import BackgroundModel, CropBox, crop, extract_label
from rainfall_core.settings import NOISE_MODES

#: The noise modes that work on a stream: all but ``map`` (it needs the vehicle's poses).
ONLINE_NOISE_MODES = tuple(m for m in NOISE_MODES if m != "map")
#: Seconds the online background model learns before the first features.
DEFAULT_LEARN_S = 5.0
#: Time constant (s) of the online background model's forgetting.
DEFAULT_UPDATE_S = 60.0
#: Occupancy above which a voxel is background on a live stream. Lower than the batch default
#: (``settings.STATIC_FRACTION``, 0.5): on a full packet stream weak surfaces at the edge
#: of detection (the car's roof just outside the blind zone) show in 10-50 % of the frames and
#: would pass as rain at 0.5, pulling the mean range down; rain fills a 0.1 m voxel in ~1e-4 of
#: the frames even at 100 mm/h, so 0.1 keeps it all.
LIVE_STATIC_FRACTION = 0.1


class OnlineBackground:
    """Voxel occupancy of a stationary scene, learned online (see the module docstring)."""

    def __init__(self, box: CropBox, voxel_m: float, static_fraction: float, *, learn_frames: int,
                 update_frames: float) -> None:
        self._model = BackgroundModel(box, voxel_m, static_fraction)
        self.learn_frames = max(int(learn_frames), 1)
        self.alpha = 1.0 / max(float(update_frames), 1.0)
        self.static_fraction = float(static_fraction)
        self.occupancy: np.ndarray | None = None

    @property
    def learned(self) -> bool:
        return self.occupancy is not None

    @property
    def frames(self) -> int:
        return self._model.frames

    def push(self, points: np.ndarray) -> np.ndarray | None:
        """The rain-noise points of a cropped frame (None while learning)."""
        grid = self._model.grid
        if self.occupancy is None:
            self._model.add(points)
            if self._model.frames >= self.learn_frames:
                self.occupancy = self._model.counts / float(self._model.frames)
            return None
        idx = grid.index(points)
        static = self.occupancy > self.static_fraction
        noise = points[~static[idx]]
        hit = np.zeros(grid.size, dtype=bool)
        hit[idx] = True
        self.occupancy *= 1.0 - self.alpha
        self.occupancy[hit] += self.alpha
        return noise


@dataclass
class StepResult:
    """What one frame gives: its time, noise point count, frame features (None while learning),
    and when the frame completes a window step its features (2K,) and the posterior (dict of
    scalars and lists, None without a model)."""

    t_s: float
    n_points: int
    n_noise: int
    values: np.ndarray | None
    learning: bool = False
    window_t_s: float | None = None
    window: np.ndarray | None = None
    posterior: dict | None = None
    noise_points: np.ndarray | None = field(default=None, repr=False)


class StreamingEstimator:
    """Per-frame streaming of the feature pipeline and the model.

    Args:
        box: crop box; noise: ``preprocess.NoiseSettings`` (mode none | label | background).
        frame_features: per-frame feature names; frames_per_window (J), step_frames (S).
        frame_rate_hz: nominal rate (frames further apart than 1.5 periods break a window run,
            like the batch windows' ``max_gap_s``).
        model: a fitted ``MixtureOfExperts`` (None: features only).
        learn_s, update_s: the online background model's learning time and forgetting constant.
        grid_points: points of the mixture pdf in each posterior.
    """

    def __init__(self, *, box: CropBox, noise, frame_features_names, frames_per_window: int, step_frames: int,
                 frame_rate_hz: float, model=None, learn_s: float = DEFAULT_LEARN_S,
                 update_s: float = DEFAULT_UPDATE_S, grid_points: int = 120) -> None:
        if noise.mode not in ONLINE_NOISE_MODES:
            raise ConfigError(f"noise mode '{noise.mode}' does not work on a live stream "
                              f"(online modes: {', '.join(ONLINE_NOISE_MODES)})")
        self.box = box
        self.noise = noise
        self.names = tuple(frame_features_names)
        self.J, self.S = int(frames_per_window), int(step_frames)
        self.frame_rate_hz = float(frame_rate_hz)
        self.max_gap_s = 1.5 / self.frame_rate_hz
        self.model = model
        if model is not None and getattr(model, "feature_names_", None) is not None:
            from rainfall_core.features import window_feature_names
            expected = tuple(window_feature_names(self.names))
            if tuple(model.feature_names_) != expected:
                raise ConfigError(f"the model was trained on features {', '.join(model.feature_names_)}; the stream "
                                  f"computes {', '.join(expected)}")
        self.normalizer = MstNormalizer.for_box(box)
        self.background = (OnlineBackground(box, noise.voxel_m, noise.static_fraction,
                                            learn_frames=round(learn_s * frame_rate_hz),
                                            update_frames=update_s * frame_rate_hz)
                           if noise.mode == "background" else None)
        self._t: deque[float] = deque(maxlen=self.J)
        self._v: deque[np.ndarray] = deque(maxlen=self.J)
        self._run = 0          # frames in the current gap-free run
        self._last_t: float | None = None
        self.grid = None
        if model is not None:
            lo, hi = support_of(model)
            self.grid = np.linspace(lo, hi, int(grid_points))

    @classmethod
    def from_config(cls, cfg, frame_rate_hz: float, model=None, **kw) -> StreamingEstimator:
        """From a ``dataset.DatasetConfig`` (crop box, noise, features, window settings)."""
        return cls(box=cfg.box, noise=cfg.noise, frame_features_names=cfg.frame_features,
                   frames_per_window=cfg.frames_per_window, step_frames=cfg.step_frames,
                   frame_rate_hz=frame_rate_hz, model=model, **kw)

    def reset_run(self) -> None:
        """Forget the window in progress (after a gap or a seek)."""
        self._t.clear()
        self._v.clear()
        self._run = 0

    def _extract(self, points: np.ndarray) -> np.ndarray | None:
        mode = self.noise.mode
        if mode == "none":
            return points
        if mode == "label":
            return extract_label(points, self.noise.rain_labels, where="live stream")
        assert self.background is not None  # mode "background"
        return self.background.push(points)

    def push(self, t_s: float, points: np.ndarray, *, cropped: bool = False) -> StepResult:
        """One frame (sensor-frame points with x y z intensity [label]) -> its step result."""
        inside = points if cropped else crop(points, self.box)
        noise = self._extract(inside)
        if noise is None:
            return StepResult(t_s=t_s, n_points=len(points), n_noise=0, values=None, learning=True)
        values = frame_features(noise, self.box, self.normalizer, self.names)
        res = StepResult(t_s=t_s, n_points=len(points), n_noise=len(noise), values=values, noise_points=noise)
        if not np.all(np.isfinite(values)) or (self._last_t is not None and not t_s > self._last_t):
            self.reset_run()  # an unusable or out-of-order frame breaks the run, like a gap in batch
            self._last_t = t_s
            return res
        if self._last_t is not None and t_s - self._last_t > self.max_gap_s:
            self.reset_run()
        self._last_t = t_s
        self._t.append(t_s)
        self._v.append(values)
        self._run += 1
        if self._run >= self.J and (self._run - self.J) % self.S == 0:
            win = np.asarray(self._v)  # (J, K)
            X = np.empty(2 * len(self.names))
            X[0::2] = win.mean(axis=0)
            X[1::2] = win.std(axis=0)
            res.window = X
            res.window_t_s = 0.5 * (self._t[0] + self._t[-1])
            if self.model is not None:
                res.posterior = posterior_dict(self.model, X[None, :], self.grid)
        return res


def posterior_dict(model, X: np.ndarray, grid: np.ndarray | None) -> dict:
    """JSON-able posterior of one window: prediction, error probability, the mixture's 5-95 %
    range (``band_lo_mmh``, ``band_hi_mmh``), gates, experts, pdf."""
    from rainfall_core.timeline import BAND_QUANTILES, mixture_quantiles

    post = model.posterior(X)
    out: dict = {k: v[0].tolist() if v.ndim > 1 else float(v[0]) for k, v in post.record().items()}
    band_lo, band_hi = mixture_quantiles(post, BAND_QUANTILES, support_mmh=post.support)
    out["band_lo_mmh"], out["band_hi_mmh"] = float(band_lo[0]), float(band_hi[0])
    if grid is not None:
        out["grid_mmh"] = grid.tolist()
        out["pdf"] = post.pdf(grid)[0].tolist()
    return out
