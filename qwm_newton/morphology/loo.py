"""Per-feature leave-one-out z-scores of a cohort: the paper's "Morphological Diversity Analysis"."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from qwm_newton.morphology.features import CONSTANT_TOLERANCE, CONTINUOUS_FEATURES, FEATURE_NAMES, MorphologyFeatures


@dataclass(frozen=True)
class LooSummary:
    """One robot's row of the leave-one-out summary."""

    robot_id: str
    """The held-out robot."""
    mean_abs_z: float
    """Mean of |z| over the continuous features."""
    max_abs_z: float
    """Largest |z|."""
    worst_feature: str
    """Feature with the largest |z| (first in vector order on ties)."""
    n_above: int
    """Number of features with |z| above the threshold."""


@dataclass(frozen=True)
class LooResult:
    """Per-feature leave-one-out z-scores of a cohort."""

    robots: tuple[str, ...]
    """Robot ids, rows of the arrays."""
    features: tuple[str, ...]
    """Feature names, columns of the arrays (the continuous features)."""
    values: np.ndarray
    """Raw values, shape (robots, features)."""
    reference_mean: np.ndarray
    """Mean of each feature over the *other* robots, shape (robots, features)."""
    reference_std: np.ndarray
    """Sample standard deviation (ddof=1) over the other robots, shape (robots, features)."""
    z: np.ndarray
    """``(value - reference_mean) / reference_std``, shape (robots, features)."""
    threshold: float
    """|z| above which a feature counts in :attr:`LooSummary.n_above`."""
    summaries: tuple[LooSummary, ...]
    """One summary per robot, in :attr:`robots` order."""

    def z_of(self, robot_id: str) -> dict[str, float]:
        """Feature -> z of one robot."""
        i = self.robots.index(robot_id)
        return {f: float(self.z[i, j]) for j, f in enumerate(self.features)}

    def summary_of(self, robot_id: str) -> LooSummary:
        """The summary row of one robot."""
        return self.summaries[self.robots.index(robot_id)]


def leave_one_out_zscores(
    features: Mapping[str, MorphologyFeatures], *, threshold: float = 1.5
) -> LooResult:
    """Per-robot, per-feature LOO z-scores over the continuous features (paper eq. loo_zscore).

    For robot r and feature f: ``z = (f_r - mean_{-r}) / std_{-r}``, with the mean and the
    *sample* standard deviation (``ddof=1``) over all other robots of ``features`` (the
    knee flag is excluded). Zero-std guard: where the other robots all share one value
    (std <= 1e-12 * max(1, |mean|)), ``z`` is 0 if robot r has that value too and
    ``+/-inf`` otherwise (an unbounded deviation; it counts towards ``n_above``). Needs at
    least three robots, so each reference set has two.
    """
    robots = tuple(features)
    if len(robots) < 3:
        raise ValueError("leave-one-out z-scores need at least three robots")
    cols = [FEATURE_NAMES.index(f) for f in CONTINUOUS_FEATURES]
    values = np.stack([features[r].as_array()[cols] for r in robots])
    n = len(robots)
    means = np.empty_like(values)
    stds = np.empty_like(values)
    z = np.empty_like(values)
    for i in range(n):
        others = np.delete(values, i, axis=0)
        m = others.mean(axis=0)
        s = others.std(axis=0, ddof=1)
        dev = values[i] - m
        tiny = s <= CONSTANT_TOLERANCE * np.maximum(1.0, np.abs(m))
        with np.errstate(divide="ignore", invalid="ignore"):
            zi = np.where(tiny, 0.0, dev / np.where(tiny, 1.0, s))
        differs = tiny & (np.abs(dev) > CONSTANT_TOLERANCE * np.maximum(1.0, np.abs(m)))
        zi = np.where(differs, np.copysign(np.inf, dev), zi)
        means[i], stds[i], z[i] = m, s, zi

    summaries = []
    for i, r in enumerate(robots):
        a = np.abs(z[i])
        j = int(np.argmax(a))
        summaries.append(
            LooSummary(
                robot_id=r,
                mean_abs_z=float(a.mean()),
                max_abs_z=float(a[j]),
                worst_feature=CONTINUOUS_FEATURES[j],
                n_above=int(np.sum(a > threshold)),
            )
        )
    for a in (values, means, stds, z):
        a.setflags(write=False)
    return LooResult(
        robots=robots,
        features=CONTINUOUS_FEATURES,
        values=values,
        reference_mean=means,
        reference_std=stds,
        z=z,
        threshold=float(threshold),
        summaries=tuple(summaries),
    )
