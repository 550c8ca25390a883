"""Ranks with ties, shared by the acquisition rules (which frame first) and the error
detection measures (AUROC from ranks). Pure numpy."""

from __future__ import annotations

import numpy as np


def average_ranks(values: np.ndarray) -> np.ndarray:
    """Rank 1 for the largest value, ties sharing the mean of their ranks: ``[N]`` float64."""
    values = np.asarray(values, dtype=np.float64)
    _, inverse, counts = np.unique(-values, return_inverse=True, return_counts=True)
    last = np.cumsum(counts).astype(np.float64)  # rank of each group's last member
    return (last - (counts - 1) / 2.0)[inverse]
