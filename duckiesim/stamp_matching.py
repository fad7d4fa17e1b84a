"""Matching instants to a trajectory's stamps (numpy only): the nearest stamp of each, and how far."""

from __future__ import annotations

import numpy as np


def nearest(sorted_stamps: np.ndarray, query) -> tuple[np.ndarray, np.ndarray]:
    """(index, gap): for each query instant, the index of the nearest of ``sorted_stamps`` (the
    earlier one on a tie) and its distance in time. ``sorted_stamps`` must be non-empty and sorted."""
    query = np.asarray(query, dtype=float)
    right = np.clip(np.searchsorted(sorted_stamps, query), 0, len(sorted_stamps) - 1)
    left = np.clip(right - 1, 0, len(sorted_stamps) - 1)
    index = np.where(np.abs(sorted_stamps[left] - query) <= np.abs(sorted_stamps[right] - query), left, right)
    return index, np.abs(sorted_stamps[index] - query)
