"""Binomial confidence bounds (one-sided Clopper-Pearson) for preservation estimates."""

from __future__ import annotations

import numpy as np
from scipy.stats import beta


def lower_bound(preserved: int, n: int, confidence: float = 0.95) -> float:
    """One-sided Clopper-Pearson lower confidence bound of a binomial proportion."""
    if preserved <= 0:
        return 0.0
    return float(beta.ppf(1.0 - confidence, preserved, n - preserved + 1))


def trials_to_certify(level: float, confidence: float = 0.95) -> int:
    """Smallest n whose zero-failure lower bound reaches `level`: (1-c)^(1/n) >= p -> n >= ln(1-c)/ln p."""
    return int(np.ceil(np.log(1.0 - confidence) / np.log(level)))
