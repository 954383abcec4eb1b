"""``LiveService``: what ``rainfall serve --live`` runs.

The dataset settings of the stream (crop box, window duration and step, noise mode, frame
features) come from the model's file (``extra["dataset"]``, what ``rainfall serve`` and
``rainfall train`` store) and fall back to their defaults in ``rainfall_core.settings``; ``noise``
can be overridden (a packet stream carries no labels: ``label`` only works on bags that have them,
``background`` is the default for packet sources).
"""

from __future__ import annotations

import sys
from pathlib import Path

from rainfall_core import settings as S
from rainfall_core.errors import ConfigError
from rainfall_core.live.runner import DEFAULT_RING_S
from rainfall_core.model_match import mismatch_note

PACKET_SOURCES = ("velodyne", "ouster", "pcap")


def _log(message: str) -> None:
    print(f"rainfall: {message}", file=sys.stderr, flush=True)


def settings_for_model(model, extra: dict | None, *, noise: str | None,
                       packet_source: bool) -> tuple[S.DatasetSettings, tuple[str, ...]]:
    """The stream's dataset settings (what the model's file states,
    :func:`rainfall_core.dataset.settings_of_model_extra`, the defaults of
    :mod:`rainfall_core.settings` for the rest; the stream's noise extraction, see the module
    docstring) and its per-frame features (those of the model's window features)."""
    from rainfall_core.dataset import frame_features_of, settings_of_model_extra

    settings = settings_of_model_extra(extra, S.DatasetSettings())
    frame_names = frame_features_of(getattr(model, "feature_names_", None) or ()) or S.FRAME_FEATURES
    if noise is None:
        trained = settings.noise or S.NOISE.default
        noise = "background" if packet_source else "label" if trained in ("label", "background", "map") else trained
    return settings.with_overrides(noise=S.NOISE.check(noise, "--noise")), frame_names


def live_mismatch(model, extra: dict | None, settings: S.DatasetSettings, frame_features: tuple[str, ...],
                  box) -> tuple:
    """How the model's dataset record (its file's ``extra["dataset"]``, the defaults of
    ``rainfall_core.settings`` for what it does not state) differs from the stream's features."""
    from rainfall_core.features.windows import window_feature_names
    from rainfall_core.model_match import default_record, differences, record_of_model_extra

    stream = {**default_record(), "crop_size_m": box.size_m, "z_min_m": box.z_min_m, "z_max_m": box.z_max_m,
              "duration_s": settings.duration_s, "step_s": settings.step_s, "noise": settings.noise,
              "features": list(window_feature_names(frame_features))}
    return differences(record_of_model_extra(extra, default_record(), getattr(model, "feature_names_", None)), stream)


class LiveService:
    """A running live pipeline (source -> estimator -> ring buffer) and what it was built from."""

    def __init__(self, source_spec: str, model, model_extra: dict | None, *, model_name: str = "model",
                 noise: str | None = None, disdrometer: str | None = None, record_dir: str | None = None,
                 ring_s: float = DEFAULT_RING_S, learn_s: float | None = None,
                 frame_rate_hz: float = S.DEFAULT_FRAME_RATE_HZ, vehicle=None) -> None:
        from rainfall_core.live.disdrometer import open_disdrometer
        from rainfall_core.live.record import SessionRecorder
        from rainfall_core.live.runner import LiveRunner
        from rainfall_core.live.sources import parse_source
        from rainfall_core.live.stream import DEFAULT_LEARN_S, LIVE_STATIC_FRACTION, StreamingEstimator
        from rainfall_core.preprocess import CropBox, NoiseSettings

        self.source_spec = source_spec
        self.model_name = model_name
        self.vehicle = vehicle  # io.session.Vehicle the 3D view draws, or None (not declared)
        kind = source_spec.split(":", 1)[0]
        packet = kind in PACKET_SOURCES
        if packet and noise == "label":
            raise ConfigError("--noise label: sensor packets carry no labels; use background (default) or none")
        self.source = parse_source(source_spec)
        if noise is None and getattr(self.source, "rain_only", False):
            noise = "none"  # a session's rain-only topic
        #: The stream's dataset settings (the one dataset-settings type; no session: session_id None).
        self.settings, self.frame_features = settings_for_model(model, model_extra, noise=noise,
                                                                packet_source=packet)
        self.box = CropBox(size_m=self.settings.crop_size_m)
        # The one rule (rainfall_core.model_match): a model trained on features made otherwise
        # (e.g. another noise extraction than the stream's) gives no estimate, only the difference.
        self.mismatch = live_mismatch(model, model_extra, self.settings, self.frame_features, self.box)
        if self.mismatch:
            _log(f"live: no estimates: {mismatch_note(model_name, self.mismatch, shown='the stream makes')}")
        if hasattr(self.source, "limit_range"):  # points beyond the record box are never used
            from rainfall_core.live.record import record_box
            grown = record_box(self.box)
            reach = (2 * (grown.size_m / 2) ** 2 + max(abs(grown.z_min_m), abs(grown.z_max_m)) ** 2) ** 0.5
            self.source.limit_range(reach + 0.5)
        try:
            # whole frames at the stream's rate, by the rule of every dataset (a window of at least two)
            where = f"model '{model_name}' at {frame_rate_hz:g} Hz"
            j = S.window_frames(self.settings.duration_s, frame_rate_hz, where)
            s = S.step_frames(self.settings.step_s, frame_rate_hz, where)
            self.estimator = StreamingEstimator(
                box=self.box, noise=NoiseSettings(mode=str(self.settings.noise), static_fraction=LIVE_STATIC_FRACTION),
                frame_features_names=self.frame_features,
                frames_per_window=j, step_frames=s, frame_rate_hz=frame_rate_hz,
                model=None if self.mismatch else model,
                learn_s=DEFAULT_LEARN_S if learn_s is None else learn_s)
            # A spec string, or a reader object (poll(), stats, close()) such as the demo's.
            self.disdrometer = open_disdrometer(disdrometer) if isinstance(disdrometer, str) else disdrometer
            sensor = getattr(self.source, "fmt", None)
            self.recorder = (SessionRecorder(record_dir, box=self.box, sensor=sensor.sensor if sensor else "unknown",
                                             frame_rate_hz=frame_rate_hz,
                                             noise="background" if packet else str(self.settings.noise),
                                             model=model, window_s=self.settings.duration_s)
                             if record_dir else None)
        except BaseException:
            self.source.close()
            raise
        self.runner = LiveRunner(self.source, self.estimator, ring_s=ring_s, frame_rate_hz=frame_rate_hz,
                                 disdrometer=self.disdrometer, recorder=self.recorder)
        self.model = model
        self.frame_rate_hz = frame_rate_hz

    def start(self) -> LiveService:
        self.runner.start()
        _log(f"live: {self.source.stats.description}; crop box {self.box.size_m:g} m, {self.settings.duration_s:g} s "
             f"windows every {self.settings.step_s:g} s, noise '{self.settings.noise}'")
        return self

    def stop(self) -> None:
        self.runner.stop()
        if self.disdrometer is not None:
            self.disdrometer.close()
        if self.recorder is not None:
            out = self.recorder.root if self.recorder.frames else None
            if out is not None:
                _log(f"recorded {self.recorder.frames} frames as the session {out} (rainfall features {out})")

    def describe_settings(self) -> dict:
        """The stream's crop size, window duration and step, noise mode and per-frame features."""
        s = self.settings
        return {"crop_size_m": s.crop_size_m, "duration_s": s.duration_s, "step_s": s.step_s, "noise": s.noise,
                "frame_features": list(self.frame_features)}

    def describe(self) -> dict:
        m = self.model
        match = {"ok": not self.mismatch, "differences": [d.as_dict() for d in self.mismatch],
                 "note": mismatch_note(self.model_name, self.mismatch, shown="the stream makes")}
        return {"source": self.source_spec, "model": self.model_name, "settings": self.describe_settings(),
                "match": match,
                "thresholds_mmh": [float(h) for h in getattr(m, "thresholds_", ())], "depth": int(m.depth),
                "record_dir": str(self.recorder.root) if self.recorder else None,
                "ring_s": (self.runner.steps.maxlen or 0) / self.frame_rate_hz}  # the ring is always bounded


def load_live_model(model_path: str | None, session_dir: str | None):
    """``(model, extra, name)``: ``--model`` if given, else the session's stored ``model.rfm``."""
    from rainfall_core.model import load_model, read_model_metadata
    if model_path is None and session_dir is not None:
        from app.state import SESSION_MODEL_NAME
        p = Path(session_dir) / SESSION_MODEL_NAME
        if p.is_file():
            model_path = str(p)
    if model_path is None:
        raise ConfigError("--live needs a model: give --model MODEL.rfm or a SESSION that has one")
    p = Path(model_path)
    if not p.is_file():
        raise ConfigError(f"{p}: model file not found")
    return load_model(p), read_model_metadata(p).get("extra", {}), p.name
