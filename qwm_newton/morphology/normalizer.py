"""``Psi``: the per-feature min-max normalisation of ``mu_raw`` onto [-1, 1] over a training cohort, its JSON
file, and the normaliser of the eight shipped stages."""

from __future__ import annotations

import json
import math
import os
import tempfile
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np

from qwm_newton.errors import QwmInputError
from qwm_newton.morphology.features import (
    CONSTANT_TOLERANCE,
    FEATURE_NAMES,
    FEATURE_UNITS,
    NUM_FEATURES,
    MorphologyFeatures,
    compute_mu_raw,
)
from qwm_newton.robots.stage import read_robot_stage

NORMALIZER_FORMAT = "qwm-morphology-normalizer"
NORMALIZER_VERSION = 1


@dataclass(frozen=True)
class MorphologyNormalizer:
    """``Psi``: per-feature min-max map of ``mu_raw`` onto [-1, 1] over a training cohort.

    ``mu = 2 (x - lo) / (hi - lo) - 1``; a feature constant over the cohort
    (``hi - lo <= 1e-12 * max(1, |hi|)``) maps to 0. Values outside the cohort's range
    are *not* clipped: they come out beyond [-1, 1] and are reported in the mask of
    :meth:`transform`.
    """

    feature_names: tuple[str, ...]
    """Feature order the bounds refer to (must equal :data:`FEATURE_NAMES`)."""
    lo: tuple[float, ...]
    """Per-feature minimum over the fitted cohort, raw units."""
    hi: tuple[float, ...]
    """Per-feature maximum over the fitted cohort, raw units."""
    robots: tuple[str, ...]
    """Robot ids of the fitted cohort (provenance)."""

    def __post_init__(self):
        if tuple(self.feature_names) != FEATURE_NAMES:
            raise ValueError(f"normalizer features {list(self.feature_names)} != {list(FEATURE_NAMES)}")
        if len(self.lo) != NUM_FEATURES or len(self.hi) != NUM_FEATURES:
            raise ValueError(f"normalizer bounds must have {NUM_FEATURES} entries")
        lo, hi = np.asarray(self.lo, dtype=np.float64), np.asarray(self.hi, dtype=np.float64)
        if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))):
            raise ValueError("normalizer bounds must be finite")
        if np.any(lo > hi):
            raise ValueError("normalizer has lo > hi")

    @classmethod
    def fit(cls, cohort: Sequence[MorphologyFeatures]) -> MorphologyNormalizer:
        """Bounds = per-feature min and max over ``cohort`` (at least one robot)."""
        if len(cohort) == 0:
            raise ValueError("cannot fit a normalizer on an empty cohort")
        values = np.stack([f.as_array() for f in cohort])
        return cls(
            feature_names=FEATURE_NAMES,
            lo=tuple(float(v) for v in values.min(axis=0)),
            hi=tuple(float(v) for v in values.max(axis=0)),
            robots=tuple(f.robot_id for f in cohort),
        )

    def _constant(self) -> np.ndarray:
        lo, hi = np.asarray(self.lo), np.asarray(self.hi)
        return (hi - lo) <= CONSTANT_TOLERANCE * np.maximum(1.0, np.abs(hi))

    def transform(self, raw: MorphologyFeatures | Sequence[float] | np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(mu, out_of_range)`` for one raw vector.

        ``mu`` has shape (10,) and is not clipped. ``out_of_range[i]`` is True where the
        raw value lies outside the fitted ``[lo, hi]`` (for a non-constant feature that is
        exactly ``|mu| > 1``; a constant feature maps to 0 yet is still flagged when the
        value differs from the constant).
        """
        x = raw.as_array() if isinstance(raw, MorphologyFeatures) else np.asarray(raw, dtype=np.float64).reshape(-1)
        if x.shape != (NUM_FEATURES,):
            raise ValueError(f"expected {NUM_FEATURES} raw values, got {x.size}")
        lo, hi = np.asarray(self.lo), np.asarray(self.hi)
        const = self._constant()
        span = np.where(const, 1.0, hi - lo)
        mu = np.where(const, 0.0, 2.0 * (x - lo) / span - 1.0)
        tol = CONSTANT_TOLERANCE * np.maximum(1.0, np.maximum(np.abs(lo), np.abs(hi)))
        out = (x < lo - tol) | (x > hi + tol)
        return mu, out

    def inverse(self, mu: Sequence[float] | np.ndarray) -> np.ndarray:
        """Raw values of ``mu`` (constant features come back as their constant)."""
        m = np.asarray(mu, dtype=np.float64).reshape(-1)
        lo, hi = np.asarray(self.lo), np.asarray(self.hi)
        return np.where(self._constant(), lo, lo + (m + 1.0) * 0.5 * (hi - lo))

    def to_dict(self) -> dict:
        """JSON-able form (see :meth:`from_dict`)."""
        return {
            "format": NORMALIZER_FORMAT,
            "version": NORMALIZER_VERSION,
            "features": list(self.feature_names),
            "units": [FEATURE_UNITS[n] for n in self.feature_names],
            "lo": list(self.lo),
            "hi": list(self.hi),
            "robots": list(self.robots),
        }

    @classmethod
    def from_dict(cls, data: Mapping, *, path: str | None = None) -> MorphologyNormalizer:
        """Inverse of :meth:`to_dict`; a malformed dict raises QwmInputError (naming ``path``)."""

        def bad(what: str) -> QwmInputError:
            return QwmInputError(f"not a morphology normalizer: {what}", path=path)

        if not isinstance(data, Mapping):
            raise bad("expected a JSON object")
        if data.get("format") != NORMALIZER_FORMAT:
            raise bad(f"format is {data.get('format')!r}, expected {NORMALIZER_FORMAT!r}")
        if data.get("version") != NORMALIZER_VERSION:
            raise bad(f"unsupported version {data.get('version')!r}")
        names = data.get("features")
        if not isinstance(names, list) or tuple(names) != FEATURE_NAMES:
            raise bad(f"feature list {names!r} does not match this version's {list(FEATURE_NAMES)}")
        bounds = []
        for key in ("lo", "hi"):
            vals = data.get(key)
            if not isinstance(vals, list) or len(vals) != NUM_FEATURES:
                raise bad(f"'{key}' must be a list of {NUM_FEATURES} numbers")
            if not all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in vals):
                raise bad(f"'{key}' must hold finite numbers")
            bounds.append(tuple(float(v) for v in vals))
        if any(lo > hi for lo, hi in zip(*bounds)):
            raise bad("'lo' exceeds 'hi'")
        robots = data.get("robots", [])
        if not isinstance(robots, list) or not all(isinstance(r, str) for r in robots):
            raise bad("'robots' must be a list of strings")
        return cls(feature_names=FEATURE_NAMES, lo=bounds[0], hi=bounds[1], robots=tuple(robots))

    def save(self, path: str | Path) -> None:
        """Write :meth:`to_dict` as JSON, atomically (temp file + rename in the same folder)."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
        try:
            with os.fdopen(fd, "w", encoding="utf-8") as fh:
                json.dump(self.to_dict(), fh, indent=2, allow_nan=False)
                fh.write("\n")
                fh.flush()
                os.fsync(fh.fileno())
            os.replace(tmp, path)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise

    @classmethod
    def load(cls, path: str | Path) -> MorphologyNormalizer:
        """Read a file written by :meth:`save`; a missing or malformed file raises QwmInputError."""
        spath = str(path)
        try:
            text = Path(path).read_text(encoding="utf-8")
        except FileNotFoundError:
            raise QwmInputError("no such file", path=spath) from None
        except (OSError, UnicodeDecodeError) as exc:
            raise QwmInputError(f"cannot read normalizer ({exc.__class__.__name__})", path=spath) from None
        try:
            data = json.loads(text)
        except json.JSONDecodeError as exc:
            raise QwmInputError(
                f"not a morphology normalizer: invalid JSON ({exc.msg}, line {exc.lineno})", path=spath
            ) from None
        return cls.from_dict(data, path=spath)


def cohort_features(robot_ids: Sequence[str] | None = None) -> dict[str, MorphologyFeatures]:
    """``mu_raw`` of shipped robots (default: all eight), by robot id in canonical order."""
    from qwm_newton.robots.cohort import ROBOT_IDS

    ids = ROBOT_IDS if robot_ids is None else tuple(robot_ids)
    return {r: _shipped_features(r) for r in ids}


@lru_cache(maxsize=None)
def _shipped_features(robot_id: str) -> MorphologyFeatures:
    from qwm_newton.robots.cohort import stage_path

    return compute_mu_raw(read_robot_stage(stage_path(robot_id)))


def default_cohort_normalizer() -> MorphologyNormalizer:
    """The normalizer fitted over the eight shipped stages."""
    return MorphologyNormalizer.fit(list(cohort_features().values()))
