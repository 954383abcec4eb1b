"""What the inspector says about one window of a timeline: a number only where the model stands
behind it.

:func:`window_estimate` reads one window of an :class:`rainfall_core.timeline.RecordingTimeline` and returns an
:class:`Estimate`; :meth:`Estimate.headline` is the line the 3D view's panel and the API show:

- the model was trained on other features (``RecordingTimeline.mismatch``): no number, the difference;
- the error probability is at or above the shared cutoff (``state.cutoff``, the rule of
  :func:`rainfall_core.evaluation.kept_by_cutoff`): ``uncertain (error probability 74 %)`` with
  the mixture's 5-95 % range, not the prediction;
- else the prediction with its +-max(5 %, 5 mm/h) window and error probability.

Windows that span a set-point change or lie in the ground truth's trimmed part are said so
(``kind``), whatever the model says.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from rainfall_core.evaluation import kept_by_cutoff
from rainfall_core.model_match import mismatch_note
from rainfall_core.timeline import RecordingTimeline

#: What each non-kept window kind is called on screen.
KIND_NOTES = {"transition": "the window spans a set-point change",
              "trimmed": "the window lies in the ground truth's trimmed part"}


def _num(v: Any) -> float | None:
    v = float(v)
    return v if math.isfinite(v) else None


@dataclass(frozen=True)
class Estimate:
    """One window's estimate (mm/h); None where there is no number (no model, mismatch)."""

    index: int
    window_t_s: float
    window_end_s: float
    kind: str
    cutoff: float
    model_id: str | None
    mismatch: str
    prediction_mmh: float | None
    error_prob: float | None
    window_lo_mmh: float | None
    window_hi_mmh: float | None
    band_lo_mmh: float | None
    band_hi_mmh: float | None
    target_mmh: float | None

    @property
    def has_number(self) -> bool:
        return not self.mismatch and self.prediction_mmh is not None

    @property
    def uncertain(self) -> bool:
        """At or above the cutoff: shown as uncertain, not as a number."""
        return self.has_number and not bool(kept_by_cutoff(self.error_prob, self.cutoff))

    def headline(self) -> str:
        """The estimate in one line (plain text)."""
        if self.mismatch:
            return f"no estimate: {self.mismatch}"
        if not self.has_number:
            return "no model loaded"
        assert self.error_prob is not None and self.prediction_mmh is not None
        if self.uncertain:
            band = (f" · 5–95 %: {self.band_lo_mmh:.1f}–{self.band_hi_mmh:.1f} mm/h"
                    if self.band_lo_mmh is not None and self.band_hi_mmh is not None else "")
            return f"uncertain (error probability {self.error_prob:.0%}){band}"
        return (f"{self.prediction_mmh:.1f} mm/h (window {self.window_lo_mmh:.1f}–{self.window_hi_mmh:.1f}) · "
                f"error probability {self.error_prob:.0%}")

    def as_dict(self) -> dict[str, Any]:
        return {**asdict(self), "uncertain": self.uncertain, "headline": self.headline(),
                "kind_note": KIND_NOTES.get(self.kind, "")}


def window_estimate(tl: RecordingTimeline, index: int, cutoff: float) -> Estimate:
    """The :class:`Estimate` of window ``index`` of timeline ``tl`` at ``cutoff``."""
    kind = str(tl.kind[index]) if len(tl.kind) > index else "kept"
    note = mismatch_note(tl.model_id or "?", tl.mismatch) if tl.mismatch else ""
    numbers = {k: _num(tl.posterior[k][index]) for k in ("prediction_mmh", "error_prob", "window_lo_mmh",
                                                         "window_hi_mmh", "band_lo_mmh", "band_hi_mmh")}
    return Estimate(index=int(index), window_t_s=float(tl.window_t_s[index]),
                    window_end_s=float(tl.window_end_s[index]), kind=kind, cutoff=float(cutoff),
                    model_id=tl.model_id, mismatch=note, target_mmh=_num(tl.target_mmh[index]), **numbers)


def certain_mask(tl: RecordingTimeline, cutoff: float) -> np.ndarray:
    """(N,) bool: the windows of ``tl`` with a prediction the model stands behind at ``cutoff``."""
    return np.isfinite(tl.posterior["prediction_mmh"]) & kept_by_cutoff(tl.posterior["error_prob"], cutoff)
