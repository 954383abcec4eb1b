"""Gamma-distribution terms of the variational lower bounds, in log space.

The published implementation evaluated gamma() itself, which overflows once a node has a few
hundred samples (shape N/2); everything here uses gammaln/digamma instead.
"""

from __future__ import annotations

import math

from scipy.special import digamma, gammaln


def expected_log(shape: float, rate: float) -> float:
    """E[ln x] for x ~ Gamma(shape, rate)."""
    return float(digamma(shape) - math.log(rate))


def expected_log_prior(shape0: float, rate0: float, e_x: float, e_log_x: float) -> float:
    """E_q[ln Gamma(x | shape0, rate0)] given E[x] and E[ln x] under q."""
    return float(shape0 * math.log(rate0) - gammaln(shape0) + (shape0 - 1.0) * e_log_x - rate0 * e_x)


def entropy(shape: float, rate: float) -> float:
    """Entropy of Gamma(shape, rate)."""
    return float(shape - math.log(rate) + gammaln(shape) + (1.0 - shape) * digamma(shape))
