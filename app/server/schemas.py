"""Pydantic request and response models of the inspector API (they are its OpenAPI schema).

Units are in the field names (``_mmh`` rain rate in mm/h, ``_s`` seconds, ``_m`` metres).
Arrays are JSON lists; per-sample arrays of many samples are returned column-wise (one list per
quantity, one entry per sample) so that 1000 predictions stay one compact response.
"""

from __future__ import annotations

from typing import Annotated, Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, StrictFloat, ValidationInfo, field_validator, model_validator

from app.jobs import JobStatus
from app.server.limits import MAX_PDF_GRID_POINTS, MAX_PDF_VALUES, MAX_PREDICT_ROWS
from app.server.params import param_field
from rainfall_core import settings as S
from rainfall_core.errors import ConfigError
from rainfall_core.model.tree import validate_thresholds

Split = Literal["train", "val", "all"]
#: What a frame request shows: the frame's noise points or the raw cloud logged with it.
FrameKind = Literal["noise", "raw"]
#: The noise modes of rainfall_core.settings (one home), as a pydantic type.
NoiseMode = Literal[S.NOISE_MODES]  # type: ignore[valid-type]  # a Literal built from the settings' tuple


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


# ---- the point gate of a dataset (bounds and rules: rainfall_core.settings) -----------------

#: One exclusion box: 6 numbers within EXCLUDE_BOX_M's bounds (each minimum below its maximum is
#: checked by rainfall_core.settings.check_exclude_boxes in GateFields).
ExcludeBox = Annotated[list[Annotated[float, param_field(S.EXCLUDE_BOX_M, describe=False)]],
                       Field(min_length=6, max_length=6)]


class GateFields(BaseModel):
    """Exclusion boxes and intensity range of a request's dataset (None: the manifest's)."""

    exclude_boxes: list[ExcludeBox] | None = Field(
        None, max_length=S.MAX_EXCLUDE_BOXES,
        description=f"{S.EXCLUDE_BOX_M.help}; [] removes none; null: the session's [features] boxes")
    intensity_min: float | None = param_field(S.INTENSITY_MIN, None)
    intensity_max: float | None = param_field(S.INTENSITY_MAX, None)

    @model_validator(mode="after")
    def _gate_rules(self):
        try:  # the settings home's rules (min < max per axis, intensity_min <= intensity_max)
            if self.exclude_boxes is not None:
                S.check_exclude_boxes(self.exclude_boxes)
            S.check_intensity_range(self.intensity_min, self.intensity_max)
        except ConfigError as exc:
            raise ValueError(str(exc)) from None
        return self

    def gate(self) -> dict[str, Any]:
        """The gate fields as DatasetSettings keywords (None: not given)."""
        return {k: getattr(self, k) for k in S.GATE_KEYS}


class DatasetFields(GateFields):
    """The dataset fields of a request (None: the setting in force, :meth:`app.datasets.Datasets.request_settings`):
    the one declaration read by the dataset query of every window and frame route
    (:func:`app.server.deps.requested_dataset`) and by the training, retraining and tuning bodies."""

    crop_size_m: float | None = param_field(S.CROP_SIZE_M, None)
    duration_s: float | None = param_field(S.DURATION_S, None)
    noise: NoiseMode | None = Field(None, description=S.NOISE.help)

    def overrides(self) -> dict[str, Any]:
        """Every field, as keywords of :meth:`rainfall_core.settings.DatasetSettings.with_overrides`."""
        return {"crop_size_m": self.crop_size_m, "duration_s": self.duration_s, "noise": self.noise, **self.gate()}


# ---- sessions, frames, features ------------------------------------------------------------

class RecordingInfo(BaseModel):
    name: str
    platform: str
    start_s: float | None = Field(None, description="first segment start, s (unix time)")
    end_s: float | None = Field(None, description="last segment end, s (unix time)")


class SegmentInfo(BaseModel):
    recording: str
    name: str
    start_s: float
    end_s: float
    nominal_rate_mmh: float | None = None


class DatasetSettingsModel(BaseModel):
    session_id: str | None
    crop_size_m: float
    duration_s: float
    noise: str
    exclude_boxes: list[list[float]] | None = Field(None, description="exclusion boxes chosen for this dataset "
                                                                        "(null: the session's [features] ones)")
    intensity_min: float | None = Field(None, description="null: the session's [features] choice")
    intensity_max: float | None = Field(None, description="null: the session's [features] choice")


class PointGateInfo(BaseModel):
    exclude_boxes: list[list[float]] = Field(description="[x_min, y_min, z_min, x_max, y_max, z_max] per box, m")
    intensity_range: list[float] | None = Field(description="[min, max] kept (closed), or null: every intensity")


class DatasetDetails(BaseModel):
    """Everything a model's windows depend on, for comparing models."""

    crop_size_m: float
    z_min_m: float
    z_max_m: float
    duration_s: float
    step_s: float
    noise: str
    gate: PointGateInfo
    windows_train: int | None
    windows_val: int | None
    features: list[str] = Field(default_factory=list, description="window feature names")


class SessionInfo(BaseModel):
    id: str
    name: str
    sensor: str
    frame_rate_hz: float
    recordings: list[RecordingInfo]
    segments: list[SegmentInfo]
    validation: list[SegmentInfo]
    feature_defaults: DatasetSettingsModel
    model_files: list[str] = Field(description="model files inside the session folder (relative paths)")
    point_gate: PointGateInfo | None = Field(default=None, description="exclusion boxes and intensity range of the "
                                                                         "session's [features]")


class FrameList(BaseModel):
    session_id: str
    recording: str
    settings: DatasetSettingsModel
    count: int = Field(description="frames of the whole recording")
    start: int = Field(0, description="index of the first frame listed (t_s[0], n_points[0])")
    stop: int = Field(0, description="one past the index of the last frame listed")
    t_s: list[float]
    n_points: list[int] = Field(description="noise points per frame inside the crop box")


class FramePoints(BaseModel):
    session_id: str
    recording: str
    index: int
    t_s: float
    kind: FrameKind
    n_points: int = Field(description="points in the frame before decimation")
    x_m: list[float]
    y_m: list[float]
    z_m: list[float]
    intensity: list[float]


class WindowFeatures(BaseModel):
    session_id: str
    recording: str
    settings: DatasetSettingsModel
    feature_names: list[str]
    t_s: list[float] = Field(description="window centre times, s")
    X: list[list[float]]
    target_mmh: list[float | None] = Field(description="window target; null where the ground truth is trimmed")
    warnings: list[str] = Field(default=[], description="e.g. all-zero features: the stage (crop box, noise "
                                                        "extraction, exclusion boxes, intensity range) that "
                                                        "removed every point")


# ---- prediction ----------------------------------------------------------------------------

class FeatureSettings(_Strict):
    """How a client's feature vectors were made (any subset: only what is given is compared with
    the model's training features; :mod:`rainfall_core.model_match`)."""

    crop_size_m: float | None = param_field(S.CROP_SIZE_M, None)
    z_min_m: float | None = param_field(S.Z_MIN_M, None)
    z_max_m: float | None = param_field(S.Z_MAX_M, None)
    duration_s: float | None = param_field(S.DURATION_S, None)
    step_s: float | None = param_field(S.STEP_S, None)
    noise: NoiseMode | None = None
    exclude_boxes: list[ExcludeBox] | None = Field(None, max_length=S.MAX_EXCLUDE_BOXES,
                                                   description="exclusion boxes of the features ([] for none)")
    intensity_min: float | None = param_field(S.INTENSITY_MIN, None)
    intensity_max: float | None = param_field(S.INTENSITY_MAX, None)

    def record(self) -> dict:
        """The fields the client set, as a (partial) dataset record."""
        return self.model_dump(exclude_unset=True)


class PredictRequest(_Strict):
    # Strict floats: numbers only (ints are taken as floats); booleans and strings are refused.
    features: list[list[StrictFloat]] = Field(
        ..., min_length=1, max_length=MAX_PREDICT_ROWS,
        description=f"feature vectors, one per row, in the model's feature order (at most {MAX_PREDICT_ROWS})")
    model_id: str | None = Field(None, description="model to use; the active model if omitted")
    grid_points: int = Field(0, ge=0, le=MAX_PDF_GRID_POINTS, strict=True,
                             description="if > 0: also return the pdf on this many grid points; "
                                         f"rows x grid_points at most {MAX_PDF_VALUES}")
    dataset: FeatureSettings | None = Field(
        None, description="how the features were made (crop box, z range, sampling, noise, gate); if given and "
                          "the model was trained on features made otherwise, the answer is 409 with both settings, "
                          "not a number")

    @field_validator("features")
    @classmethod
    def _finite(cls, rows: list[list[float]]) -> list[list[float]]:
        widths = {len(r) for r in rows}
        if len(widths) != 1:
            raise ValueError(f"every feature vector must have the same length, got lengths {sorted(widths)}")
        finite = np.isfinite(np.asarray(rows, dtype=float)).all(axis=1)
        if not finite.all():
            raise ValueError(f"row {int(np.argmin(finite))} has a non-finite value")
        return rows

    @model_validator(mode="after")
    def _bounded_pdf(self) -> PredictRequest:
        n = len(self.features) * self.grid_points
        if n > MAX_PDF_VALUES:
            raise ValueError(f"rows x grid_points = {len(self.features)} x {self.grid_points} = {n} pdf values, "
                             f"more than the limit of {MAX_PDF_VALUES} (max_pdf_values): "
                             "ask for fewer rows or grid points")
        return self


class PredictResponse(BaseModel):
    model_id: str
    feature_names: list[str]
    thresholds_mmh: list[float] = Field(description="gate thresholds, level order")
    prediction_mmh: list[float]
    error_prob: list[float]
    window_lo_mmh: list[float] = Field(description="lower end of the +-max(5 %, 5 mm/h) window")
    window_hi_mmh: list[float]
    mean_mmh: list[float]
    std_mmh: list[float]
    gate_probs: list[list[float]] = Field(description="(N, K): p(y >= h_k) per gate, level order")
    expert_weights: list[list[float]] = Field(description="(N, M), rows sum to 1")
    expert_means_mmh: list[list[float]]
    expert_stds_mmh: list[list[float]]
    grid_mmh: list[float] | None = None
    pdf: list[list[float]] | None = Field(None, description="(N, G) mixture pdf on grid_mmh, 1/(mm/h)")


class EstimateResponse(BaseModel):
    """The estimate of one window of a recording, as the 3D view shows it."""

    model_id: str
    session_id: str
    recording: str
    settings: DatasetSettingsModel
    t_s: float = Field(description="the time asked for (unix s)")
    window_t_s: float = Field(description="centre of the newest window complete at t_s")
    window_end_s: float
    kind: Literal["kept", "trimmed", "transition"] = Field(
        description="kept: a row of the problem file; trimmed: in a segment's trimmed ground truth; transition: "
                    "the window spans a set-point change")
    cutoff: float = Field(description="the shared error-probability cutoff (/api/cutoff)")
    uncertain: bool = Field(description="error probability at or above the cutoff: shown as uncertain")
    headline: str = Field(description="the estimate in words, as the 3D view's panel says it")
    prediction_mmh: float | None
    error_prob: float | None
    window_lo_mmh: float | None
    window_hi_mmh: float | None
    band_lo_mmh: float | None = Field(description="5 % quantile of the mixture")
    band_hi_mmh: float | None = Field(description="95 % quantile of the mixture")
    target_mmh: float | None = Field(description="the window's ground truth (null outside the kept pieces)")


class CutoffRequest(_Strict):
    cutoff: float = param_field(S.CUTOFF, ...)


class CutoffResponse(BaseModel):
    cutoff: float = Field(description="the error-probability cutoff the page, the 3D view and the live page share")


# ---- models and jobs -----------------------------------------------------------------------

class TrainRequest(DatasetFields, _Strict):
    depth: int = param_field(S.DEPTH, S.DEPTH.default)
    thresholds: list[float] | None = Field(
        None, max_length=S.MAX_THRESHOLDS,
        description="2**depth - 1 thresholds in mm/h in level order (root first, breadth first: each left "
                    "subtree below its ancestors, each right subtree above; /api/config's "
                    "threshold_level_order arranges sorted values); default: primary preset")
    session_id: str | None = None
    name: str = Field("", max_length=80)
    activate: bool = Field(False, description="make the trained model active when done")

    @field_validator("thresholds")
    @classmethod
    def _level_order(cls, values: list[float] | None, info: ValidationInfo) -> list[float] | None:
        """The core's rule (rainfall_core.model.tree.validate_thresholds) and its message."""
        depth = info.data.get("depth")
        if values is None or depth is None:  # no valid depth: its own error is already reported
            return values
        try:
            return list(validate_thresholds(values, depth))
        except ConfigError as exc:
            raise ValueError(str(exc)) from None


class RetrainRequest(DatasetFields, _Strict):
    """Train a model's tree (depth, thresholds, degree, prior) on other features."""

    session_id: str | None = None
    name: str = Field("", max_length=80)
    activate: bool = Field(True, description="make the trained model active when done")


class ImportModelRequest(_Strict):
    session_id: str
    path: str = Field(..., min_length=1, max_length=400, description="model file, relative to the session folder")
    activate: bool = False


class ModelInfo(BaseModel):
    id: str
    name: str
    active: bool
    source: str
    depth: int
    thresholds_mmh: list[float]
    degree: int = Field(description="polynomial basis degree of every node")
    feature_names: list[str]
    dataset: DatasetSettingsModel
    created_s: float
    train_time_s: float | None
    metrics: dict = Field(description="per split (train, val) the metrics block of the one evaluation schema "
                                      "(rainfall_core.evaluation.split_metrics: n, rmse, mae, lpd, mean_error_prob, "
                                      "cutoffs); the whole schema is GET /api/models/{id}/metrics")
    truth: dict = Field(default={}, description="per split, the same block scored against the true rain rate "
                                                "(simulated sessions record it; empty otherwise)")
    reference: dict = Field(default={}, description="per split, the target's own error: floor_rmse (RMS(target - "
                                                    "truth), or the disdrometer's counting noise for real data), "
                                                    "excess_rmse, source")
    warnings: list[str] = []
    details: DatasetDetails | None = Field(default=None, description="crop box, z range, sampling, step, noise mode, "
                                                                      "exclusions and windows of the model's dataset")


class JobInfo(BaseModel):
    id: str
    status: JobStatus
    progress: float
    stage: str
    error: str | None
    model_id: str | None
    depth: int
    thresholds_mmh: list[float]
    dataset: DatasetSettingsModel
    created_s: float
    finished_s: float | None


# ---- model selection (tune) and training targets ------------------------------------------

class TuneRequest(DatasetFields, _Strict):
    session_id: str | None = None
    depths: list[Annotated[int, param_field(S.DEPTH, describe=False)]] | None = Field(
        None, min_length=1, max_length=int(S.DEPTH.maximum or 0) + 1,
        description="tree depths to try (default 0, 1, 2, 3)")
    degrees: list[Annotated[int, param_field(S.DEGREE, describe=False)]] | None = Field(
        None, min_length=1, max_length=int(S.DEGREE.maximum or 0) + 1,
        description="basis degrees to try (default 1, 2)")
    metric: Literal["rmse", "lpd", "rmse25", "elbo"] | None = Field(None, description="ranking metric (default rmse)")
    budget_s: float | None = Field(None, gt=0, le=3600, description="wall-clock budget, s (default: none)")


class LeaderboardRow(BaseModel):
    rank: int
    depth: int
    thresholds_mmh: list[float] = Field(description="level order")
    degree: int
    prior: list[float] = Field(description="a0, b0, c0, d0")
    prior_name: str
    origin: str = Field(description="where the thresholds came from (paper preset, quantiles, set-point gaps, refined)")
    rmse_mmh: float | None = Field(description="cross-validated RMSE of the held-out segments")
    mae_mmh: float | None
    lpd: float | None = Field(description="mean log predictive density of the held-out targets")
    rmse_25_mmh: float | None = Field(description="RMSE of held-out windows with error probability < 0.25")
    retention_25: float | None
    elbo: float | None = Field(description="variational lower bound of the fitted nodes per training window")
    fit_s: float | None
    error: str | None


class TuneJobInfo(BaseModel):
    id: str
    status: JobStatus
    progress: float
    stage: str
    error: str | None
    dataset: DatasetSettingsModel
    created_s: float
    finished_s: float | None
    metric: str
    folds: dict | None = Field(description="n_folds, kind (segments / recordings / time blocks), n_groups")
    elapsed_s: float | None
    budget_hit: bool | None
    leaderboard: list[LeaderboardRow] = Field(description="best first; empty until done")


class TrainRowRequest(_Strict):
    name: str = Field("", max_length=80)
    activate: bool = Field(False, description="make the trained model active when done")


class TargetsResponse(BaseModel):
    dataset: DatasetSettingsModel
    train_mmh: list[float] = Field(description="training targets, sorted")
    val_mmh: list[float] = Field(description="validation targets, sorted")
    set_points_mmh: list[float] = Field(description="median target of each training segment")


# ---- uncertainty filter and evaluation points ----------------------------------------------

class FilterResponse(BaseModel):
    model_id: str
    split: Split
    cutoff: float
    rmse_mmh: float | None = Field(description="RMSE of the kept predictions; null if none is kept")
    rmse_all_mmh: float = Field(description="RMSE of every prediction of the split (no filter)")
    retention: float
    n_kept: int
    n: int


class CurveResponse(BaseModel):
    model_id: str
    split: Split
    cutoffs: list[float]
    rmse_mmh: list[float | None]
    retention: list[float]


class PointsResponse(BaseModel):
    model_id: str
    target_mmh: list[float]
    prediction_mmh: list[float]
    error_prob: list[float]
    split: list[Literal["train", "val"]]
    t_s: list[float] | None
    recording: list[str] | None = Field(default=None, description="recording of each window (session datasets)")


class StartupInfo(BaseModel):
    status: str = Field(description="running | done | failed")
    stage: str
    progress: float = Field(description="0..1")
    error: str | None = None
    model_ready: bool = Field(description="a model is active (predictions can be served)")
    elapsed_s: float


class ConfigResponse(BaseModel):
    viser_port: int | None
    active_model_id: str | None
    session_ids: list[str]
    default_thresholds_mmh: dict[str, list[float]] = Field(description="primary preset per depth")
    threshold_level_order: dict[str, list[int]] = Field(
        description="per depth, the index into the ascending thresholds of each gate in level order "
                    "(rainfall_core.model.tree.level_order_positions): sorted[i] for i in the list is the "
                    "level order the API takes")
    limits: dict[str, int] = Field(description="bounds of the API: body bytes, predict rows, pdf grid points "
                                               "and values, frame points, curve points")
    settings: dict = Field(description="every setting's default and rule (rainfall_core.settings.describe()): "
                                       "the page builds its inputs from it")
    startup: StartupInfo | None = Field(default=None, description="the background start's progress")
    cutoff: float = Field(S.CUTOFF.default, description="the error-probability cutoff the page, the 3D view and the "
                                                        "live page share now (PUT /api/cutoff sets it)")
    crop_sweep: dict[str, float] = Field(default_factory=dict,
                                         description="bounds of a crop sweep: max_sizes (each size obeys the "
                                                     "crop box's rule, settings.params.crop_size_m)")
