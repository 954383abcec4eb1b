"""The inspector's side of :mod:`rainfall_core.model_match`: is the model an estimate would come
from trained on features made like the ones on screen, and if not, what fixes it.

:func:`check` compares a model's dataset record (:attr:`app.state.ModelEntry.record`) with the
record of a dataset setting and returns a :class:`MatchReport`: the differences in words, the note
the page, the 3D view and the API show instead of a number, and the models of this run that were
trained with these settings (switching to one of them fixes it; the crop sweep makes such
models). :func:`train_matching` trains one: the same tree, degree and prior on these settings.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from rainfall_core.errors import RainfallError
from rainfall_core.model_match import Difference, differences, mismatch_note


@dataclass(frozen=True)
class MatchReport:
    """Whether model ``model_id`` may be applied to the features of ``features_record``.

    ``ok``: no difference; ``note``: the differences in words (empty when ok);
    ``matching``: ids of the models trained with exactly these settings (the active one first)."""

    model_id: str
    model_name: str
    ok: bool
    differences: tuple[Difference, ...]
    note: str
    model_record: dict[str, Any]
    features_record: dict[str, Any]
    matching: tuple[str, ...]

    def as_dict(self) -> dict[str, Any]:
        """JSON form (the API's 409 body and ``/api/view``'s ``match``)."""
        return {"model_id": self.model_id, "model_name": self.model_name, "ok": self.ok,
                "differences": [d.as_dict() for d in self.differences], "note": self.note,
                "model_settings": self.model_record, "features_settings": self.features_record,
                "matching_models": list(self.matching)}


def check(state: Any, settings: Any, model_id: str | None = None, *, shown: str = "the view shows",
          features: dict[str, Any] | None = None) -> MatchReport:
    """Compare model ``model_id`` (default the active one) with the features of ``settings``
    (:class:`app.state.DatasetSettings`), or with the record ``features`` when given (what an
    API client says its features were made with). ``shown`` starts the second half of the note."""
    entry = state.model(model_id)
    if features is None:
        features = state.features_record(settings)
    diffs = differences(entry.record, features) if entry.record and features else ()
    matching = tuple(e.id for e in sorted(state.models(), key=lambda e: e.id != state.active_model_id)
                     if e.record and features and not differences(e.record, features))
    name = entry.id if entry.name == entry.id else f"{entry.id} ({entry.name})"
    return MatchReport(model_id=entry.id, model_name=name, ok=not diffs, differences=diffs,
                       note=mismatch_note(name, diffs, shown=shown), model_record=dict(entry.record),
                       features_record=features, matching=matching)


def train_matching(state: Any, settings: Any, model_id: str | None = None, *, activate: bool = True,
                   name: str = "") -> Any:
    """Queue training of model ``model_id``'s tree (depth, thresholds, degree, prior; default the
    active model's) on the features of ``settings``; returns the :class:`app.state.TrainingJob`."""
    from rainfall_core.model import ModelConfig

    entry = state.model(model_id)
    config = ModelConfig.like(entry.model, source=f"model {entry.id} on new settings")
    name = name or (f"{entry.name} @ {settings.crop_size_m:g} m" if entry.settings.crop_size_m != settings.crop_size_m
                    else f"{entry.name} (retrained)")
    return state.submit_training(config, settings, name=name, activate=activate)


class ModelMismatchError(RainfallError):
    """An estimate was asked of a model on features made another way than its training features
    (the API answers 409 with :attr:`report`: the note and both settings)."""

    def __init__(self, report: MatchReport) -> None:
        super().__init__(report.note)
        self.report = report


def require_match(state: Any, settings: Any, model_id: str | None = None, *, shown: str = "the request asks for",
                  features: dict[str, Any] | None = None) -> MatchReport:
    """:func:`check`, raising :class:`ModelMismatchError` on any difference."""
    report = check(state, settings, model_id, shown=shown, features=features)
    if not report.ok:
        raise ModelMismatchError(report)
    return report
