"""What a fitted tree says about N samples: gate and expert outputs, the mixture, the prediction."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from rainfall_core.model import mixture

#: The named arrays of a posterior, one spelling everywhere (API, live stream, timeline, page),
#: units in the names: (N,) each, except gate_probs (N, K) and expert_* (N, M).
RECORD_KEYS = ("prediction_mmh", "error_prob", "window_lo_mmh", "window_hi_mmh", "mean_mmh", "std_mmh",
               "gate_probs", "expert_weights", "expert_means_mmh", "expert_stds_mmh")
#: The record's (N, K) and (N, M) arrays.
RECORD_MATRICES = ("gate_probs", "expert_weights", "expert_means_mmh", "expert_stds_mmh")


@dataclass(frozen=True)
class MixturePosterior:
    """Posterior rain-rate distributions of N samples (K gates, M experts, C candidate modes).

    Attributes:
        gate_probs: (N, K) p(y >= h_k) as routed, level order. A gate with one dead subtree
            routes everything to the living side (0 or 1); a gate with nothing alive below it
            reports 0.5 (every expert under it has weight 0, so the value does not matter).
        expert_weights: (N, M) P_m, rows sum to 1; dead experts have weight 0.
        expert_means, expert_stds: (N, M) N(mu_m, sigma_m^2) of each expert, mm/h, before the
            renormalization on the support (dead experts: 0 and 1, with weight 0).
        prediction: (N,) mm/h.  error_prob: (N,) in [0, 1].
        window_lo, window_hi: (N,) the +-max(rel*y, floor) window of the prediction, mm/h.
        mean, std: (N,) moments of the mixture renormalized on the support, mm/h.
        candidates, candidate_mass, candidate_valid: (N, C) local maxima of the pdf (sorted),
            their windowed masses, and which entries are distinct maxima.
        support: (lo, hi) mm/h.
    """

    gate_probs: np.ndarray
    expert_weights: np.ndarray
    expert_means: np.ndarray
    expert_stds: np.ndarray
    prediction: np.ndarray
    error_prob: np.ndarray
    window_lo: np.ndarray
    window_hi: np.ndarray
    mean: np.ndarray
    std: np.ndarray
    candidates: np.ndarray
    candidate_mass: np.ndarray
    candidate_valid: np.ndarray
    support: tuple[float, float]

    def __len__(self) -> int:
        return int(self.prediction.shape[0])

    def record(self) -> dict[str, np.ndarray]:
        """The :data:`RECORD_KEYS` arrays (float64): the posterior as the API, the live stream and
        the timeline publish it."""
        arrays = (self.prediction, self.error_prob, self.window_lo, self.window_hi, self.mean, self.std,
                  self.gate_probs, self.expert_weights, self.expert_means, self.expert_stds)
        return {k: np.asarray(v, dtype=np.float64) for k, v in zip(RECORD_KEYS, arrays)}

    def component_pdfs(self, grid: np.ndarray) -> np.ndarray:
        """Weighted, support-renormalized expert densities on ``grid`` (G,): (N, M, G), 1/(mm/h)."""
        return mixture.component_pdfs(grid, self.expert_weights, self.expert_means, self.expert_stds, self.support)

    def pdf(self, grid: np.ndarray) -> np.ndarray:
        """Mixture density on ``grid`` (G,) mm/h: (N, G), zero outside the support."""
        return self.component_pdfs(grid).sum(axis=1)

    def log_pdf(self, y: np.ndarray) -> np.ndarray:
        """log p(y_n | x_n) of each sample at its own rain rate y (N,) mm/h: (N,) (the predictive
        log density that model selection scores; y clipped onto the support)."""
        return mixture.log_pdf_at(y, self.expert_weights, self.expert_means, self.expert_stds, self.support)

    def modes(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        """Distinct local maxima of sample ``i`` and their windowed masses (sorted by position)."""
        keep = self.candidate_valid[i]
        return self.candidates[i, keep].copy(), self.candidate_mass[i, keep].copy()

    @staticmethod
    def concatenate(parts: list[MixturePosterior]) -> MixturePosterior:
        """Join posteriors computed on consecutive chunks of samples."""
        if len(parts) == 1:
            return parts[0]
        fields = {name: np.concatenate([getattr(p, name) for p in parts], axis=0)
                  for name in MixturePosterior.__dataclass_fields__ if name != "support"}
        return MixturePosterior(support=parts[0].support, **fields)
