"""Relocalization: find the robot in the whole map when the filter has no usable prior (an unknown
start, or a kidnapping it has noticed), and keep several hypotheses where the map is ambiguous.

Each call takes one scan and the odometry since the last call. Without hypotheses (and when a
search is allowed) the global search proposes some; every hypothesis then moves with the odometry
and is checked by registering the scan from it. A hypothesis whose registrations fail is dropped;
evidence (the registrations' inlier shares) accumulates on the others. One is adopted when it is
alone and fits well, or when its evidence leads the runner-up by a clear margin, so that a
symmetric room is resolved by driving, never by a confident guess.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from duckiesim import se2
from duckiesim.localization.settings import RecoveryConfig


@dataclass
class _Hypothesis:
    map_T_base: np.ndarray
    evidence: float = 0.0
    checks: int = 0
    failures: int = 0
    covariance_laser: np.ndarray | None = None
    information_laser: np.ndarray | None = None
    inlier_share: float = 0.0  # of its last registration


@dataclass(frozen=True)
class Relocalization:
    map_T_base: np.ndarray
    map_T_laser: np.ndarray
    covariance_laser: np.ndarray
    information_laser: np.ndarray
    candidates: int
    checks: int = 1  # scans the adopted hypothesis explained before adoption
    inlier_share: float = 0.0  # of its last registration


def cap_variance(covariance: np.ndarray, max_variance: float) -> np.ndarray:
    """The covariance with no direction's variance above ``max_variance``: its eigenvalues are
    clipped, its eigenvectors kept. (Clipping element by element instead can leave a matrix that is
    singular or indefinite: the cut variances no longer carry the correlations left beside them.)
    The result is symmetric positive definite: eigenvalues that rounding left at or below zero are
    raised to a tiny fraction of the cap."""
    covariance = np.asarray(covariance, dtype=float)
    values, vectors = np.linalg.eigh(0.5 * (covariance + covariance.T))
    values = np.clip(values, max_variance * 1e-12, max_variance)
    capped = (vectors * values) @ vectors.T
    return 0.5 * (capped + capped.T)


class Relocalizer:
    def __init__(self, search, registration, base_T_laser: np.ndarray, config: RecoveryConfig):
        self.search = search
        self.registration = registration
        self.base_T_laser = np.asarray(base_T_laser, dtype=float)
        self.config = config
        self.hypotheses: list[_Hypothesis] = []
        self.searches = 0
        self.candidates: list[_Hypothesis] = []  # equally good, confirmed hypotheses (a symmetric map)

    def reset(self) -> None:
        self.hypotheses = []
        self.candidates = []

    def seed(self, map_T_base: np.ndarray, evidence: float) -> None:
        """Start from a pose already believed (the dead-reckoned pose of a filter that just lost
        track), with a head start in evidence: a pose elsewhere must fit clearly better to win."""
        self.hypotheses = [_Hypothesis(np.asarray(map_T_base, dtype=float).copy(), evidence=evidence)]

    @property
    def best_pose(self) -> np.ndarray | None:
        if not self.hypotheses:
            return None
        return max(self.hypotheses, key=lambda h: h.evidence).map_T_base

    def step(self, points_laser: np.ndarray, base_motion: np.ndarray, search_allowed: bool,
             min_checks: int = 1) -> Relocalization | None:
        """One scan. A hypothesis is adopted only once it has explained ``min_checks`` scans."""
        config = self.config
        # 1. hypotheses move with the odometry
        for hypothesis in self.hypotheses:
            hypothesis.map_T_base = se2.compose(hypothesis.map_T_base, base_motion)
        # 2. a new search when there is nothing left to check but a seeded pose
        if all(h.checks == 0 and h.evidence > 0 for h in self.hypotheses) and search_allowed \
                and len(self.hypotheses) <= 1:
            self.searches += 1
            found = self.search.search(points_laser, max_hypotheses=config.max_hypotheses)
            self.hypotheses += [_Hypothesis(se2.compose(h.map_T_laser, se2.inverse(self.base_T_laser)))
                                for h in found if h.score >= config.min_search_score]
        if not self.hypotheses:
            return None
        # 3. check every hypothesis by registering the scan from it
        for hypothesis in self.hypotheses:
            guess = se2.compose(hypothesis.map_T_base, self.base_T_laser)
            result = self.registration.register(points_laser, guess, None if hypothesis.checks == 0 else
                                                hypothesis.covariance_laser)
            hypothesis.checks += 1
            if result.success and result.inlier_share >= config.min_inlier_share:
                hypothesis.map_T_base = se2.compose(result.map_T_laser, se2.inverse(self.base_T_laser))
                hypothesis.evidence += result.inlier_share
                hypothesis.covariance_laser = cap_variance(result.covariance, config.max_reset_variance) \
                    if result.num_unconstrained else result.covariance
                hypothesis.information_laser = result.information
                hypothesis.inlier_share = float(result.inlier_share)
            else:
                hypothesis.failures += 1
                hypothesis.evidence -= 1.0
        self.hypotheses = [h for h in self.hypotheses if h.failures <= config.max_failures]
        self._merge_duplicates()
        if not self.hypotheses:
            return None
        # 4. adopt one when it stands out
        ranked = sorted(self.hypotheses, key=lambda h: h.evidence, reverse=True)
        best = ranked[0]
        if best.information_laser is None or best.checks - best.failures < min_checks:
            return None
        alone = len(ranked) == 1 and best.failures == 0
        leading = len(ranked) > 1 and best.evidence - ranked[1].evidence >= config.evidence_margin
        if not (alone or leading):
            self.candidates = [h for h in ranked if h.failures == 0 and h.checks >= config.symmetric_min_checks
                               and best.evidence - h.evidence < config.evidence_margin]
            return None
        self.candidates = []
        candidates = len(ranked)
        self.reset()
        return Relocalization(best.map_T_base, se2.compose(best.map_T_base, self.base_T_laser),
                              best.covariance_laser, best.information_laser, candidates,
                              best.checks - best.failures, best.inlier_share)

    def _merge_duplicates(self) -> None:
        kept: list[_Hypothesis] = []
        for hypothesis in sorted(self.hypotheses, key=lambda h: h.evidence, reverse=True):
            if not any(np.hypot(*(hypothesis.map_T_base[:2] - other.map_T_base[:2])) < self.config.merge_distance_m
                       and abs(se2.wrap_angle(hypothesis.map_T_base[2] - other.map_T_base[2]))
                       < np.radians(self.config.merge_yaw_deg) for other in kept):
                kept.append(hypothesis)
        self.hypotheses = kept
