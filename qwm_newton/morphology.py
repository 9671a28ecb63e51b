"""Physical Morphology Encoder (PME): robot stage -> raw morphology features -> normalised mu.

The paper's map ``Phi`` (description -> ``mu_raw``) is :func:`compute_mu_raw`; its min-max
normalisation ``Psi`` (``mu_raw`` -> ``mu`` in [-1, 1]) is :class:`MorphologyNormalizer`;
the per-feature leave-one-out z-scores of the "Morphological Diversity Analysis" are
:func:`leave_one_out_zscores`.

Feature definitions (all measured on a stage read by
:func:`~qwm_newton.robot_stage.read_robot_stage`, in the base body's frame: x forward,
y left, z up; "zero pose" = all joint angles 0, "default pose" = ``qwm:defaultJointPosition``):

Kinematics (front-left leg)
  ``hip_offset`` [m]
      distance between the FL hip-abduction and FL hip-flexion joint origins.
  ``thigh_length`` [m]
      effective thigh lever: the distance from the FL knee joint origin to the FL
      hip-flexion joint *axis* (the component of hip-flexion -> knee perpendicular to
      that axis), at zero pose. It does not depend on where along their (parallel) axes
      the description happens to put the joint origins; for the eight shipped robots
      (flexion axes = base +y at zero pose) it is the sagittal (x-z) length.
  ``calf_length`` [m]
      the same for the calf: distance from the FL foot point (foot sphere centre) to the
      FL knee axis, at zero pose.
  ``knee_config`` [flag]
      1.0 for inward "X" knees, 0.0 for all-backward "dog-like" knees, from forward
      kinematics at the default pose (see :func:`knee_directions`).
Geometry (hip-abduction joint origins, zero pose)
  ``hip_longitudinal`` [m]
      front-to-rear distance along x: mean of (FL.x - RL.x) and (FR.x - RR.x).
  ``hip_lateral`` [m]
      left-to-right distance along y: mean of (FL.y - FR.y) and (RL.y - RR.y).
  ``aspect_ratio`` [-]
      ``hip_longitudinal / hip_lateral`` (Spot: 0.5957 / 0.11 = 5.42).
Dynamics
  ``log_total_mass`` [ln kg]
      natural log of the sum of the 13 body masses in kg.
  ``trunk_mass_fraction`` [-]
      mass of the ``base`` body (the trunk with everything rigidly fixed to it) / total.
Actuation
  ``torque_to_weight`` [m]
      mean of the 12 joint effort limits (``qwm:effortLimit``, N*m) divided by the
      robot's weight (total mass * 9.81 m/s^2, N): the lever arm, in metres, at which the
      average joint could hold the whole robot's weight.
"""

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

from qwm_newton import template as T
from qwm_newton.errors import QwmInputError
from qwm_newton.robot_stage import RobotStage, forward_kinematics, read_robot_stage

GRAVITY = 9.81
"""Standard gravity used to turn mass into weight, m/s^2."""

KNEE_TOLERANCE_M = 1e-3
"""A knee closer than this (m, along x) to its hip->foot line has no direction (straight leg)."""

CONSTANT_TOLERANCE = 1e-12
"""Relative spread below which a feature counts as constant over a cohort."""


@dataclass(frozen=True)
class FeatureSpec:
    """One entry of the morphology vector."""

    name: str
    """Feature name (a field of :class:`MorphologyFeatures`)."""
    group: str
    """``"kinematics"``, ``"geometry"``, ``"dynamics"`` or ``"actuation"``."""
    unit: str
    """Unit of the raw value."""
    description: str
    """One-line definition."""
    continuous: bool = True
    """False for the discrete knee flag (left out of the LOO z-scores)."""


FEATURES: tuple[FeatureSpec, ...] = (
    FeatureSpec("hip_offset", "kinematics", "m", "FL hip-abduction -> hip-flexion joint distance"),
    FeatureSpec("thigh_length", "kinematics", "m", "FL knee joint to hip-flexion axis distance"),
    FeatureSpec("calf_length", "kinematics", "m", "FL foot point to knee axis distance"),
    FeatureSpec("knee_config", "kinematics", "flag", "1 = inward X knees, 0 = dog-like (all backward)", False),
    FeatureSpec("hip_longitudinal", "geometry", "m", "front-rear hip-abduction joint distance (x)"),
    FeatureSpec("hip_lateral", "geometry", "m", "left-right hip-abduction joint distance (y)"),
    FeatureSpec("aspect_ratio", "geometry", "-", "hip_longitudinal / hip_lateral"),
    FeatureSpec("log_total_mass", "dynamics", "ln kg", "ln(total mass / 1 kg)"),
    FeatureSpec("trunk_mass_fraction", "dynamics", "-", "base body mass / total mass"),
    FeatureSpec("torque_to_weight", "actuation", "m", "mean joint effort limit / (total mass * 9.81)"),
)
"""The ten features in the order of the vector, grouped kinematics, geometry, dynamics, actuation."""

FEATURE_NAMES: tuple[str, ...] = tuple(f.name for f in FEATURES)
"""Names of the ten features in vector order."""

FEATURE_UNITS: dict[str, str] = {f.name: f.unit for f in FEATURES}
"""Unit of each feature by name."""

CONTINUOUS_FEATURES: tuple[str, ...] = tuple(f.name for f in FEATURES if f.continuous)
"""The nine continuous features (all but ``knee_config``) used for LOO z-scores."""

NUM_FEATURES = len(FEATURES)


@dataclass(frozen=True)
class MorphologyFeatures:
    """Raw morphology vector ``mu_raw`` of one robot (units in :data:`FEATURES`)."""

    robot_id: str
    """Robot the features were computed for."""
    hip_offset: float
    """FL hip-abduction -> hip-flexion joint origin distance, m."""
    thigh_length: float
    """FL knee joint origin to hip-flexion axis distance at zero pose, m."""
    calf_length: float
    """FL foot point to knee axis distance at zero pose, m."""
    knee_config: float
    """1.0 = inward X knees, 0.0 = all-backward dog-like knees."""
    hip_longitudinal: float
    """Front-rear distance of the hip-abduction joints along x, m."""
    hip_lateral: float
    """Left-right distance of the hip-abduction joints along y, m."""
    aspect_ratio: float
    """hip_longitudinal / hip_lateral, dimensionless."""
    log_total_mass: float
    """ln(total mass in kg)."""
    trunk_mass_fraction: float
    """Base body mass / total mass, dimensionless."""
    torque_to_weight: float
    """Mean joint effort limit / (total mass * 9.81), m."""

    def as_array(self) -> np.ndarray:
        """The ten values in :data:`FEATURE_NAMES` order."""
        return np.array([getattr(self, n) for n in FEATURE_NAMES], dtype=np.float64)

    def as_dict(self) -> dict[str, float]:
        """Feature name -> raw value."""
        return {n: float(getattr(self, n)) for n in FEATURE_NAMES}

    @classmethod
    def from_array(cls, robot_id: str, values: Sequence[float] | np.ndarray) -> MorphologyFeatures:
        """Build from ten values in :data:`FEATURE_NAMES` order."""
        v = np.asarray(values, dtype=np.float64).reshape(-1)
        if v.shape != (NUM_FEATURES,):
            raise ValueError(f"expected {NUM_FEATURES} feature values, got {v.size}")
        return cls(robot_id, *(float(x) for x in v))


# --------------------------------------------------------------------------- Phi


def _distance_to_axis(point: np.ndarray, origin: np.ndarray, axis: np.ndarray) -> float:
    d = np.asarray(point) - np.asarray(origin)
    a = np.asarray(axis) / np.linalg.norm(axis)
    return float(np.linalg.norm(d - np.dot(d, a) * a))


def knee_directions(stage: RobotStage) -> dict[str, float]:
    """Per leg, the signed x-offset (m) of the knee from its hip->foot line at the default pose.

    Forward kinematics at ``qwm:defaultJointPosition``, in the base frame: take the line
    from the hip-flexion joint origin to the foot point in the x-z plane and evaluate it at
    the knee joint's height; the result is ``knee.x - line.x``. Positive = the knee points
    forward (+x) of the line, negative = backward.
    """
    fk = forward_kinematics(stage, stage.default_joint_positions()).in_base_frame()
    out: dict[str, float] = {}
    for leg in T.LEG_NAMES:
        _, flexion, knee = T.leg_joint_names(leg)
        hip = fk.joint_origin(flexion)
        kn = fk.joint_origin(knee)
        foot = fk.foot_point(leg)
        dz = foot[2] - hip[2]
        if abs(dz) < KNEE_TOLERANCE_M:
            raise QwmInputError(
                f"leg {leg}: foot is level with the hip at the default pose; knee direction undefined",
                path=stage.path,
                prim=stage.joints[knee].prim_path,
            )
        line_x = hip[0] + (foot[0] - hip[0]) * (kn[2] - hip[2]) / dz
        out[leg] = float(kn[0] - line_x)
    return out


def knee_config_flag(stage: RobotStage) -> float:
    """1.0 for inward "X" knees, 0.0 for "dog-like" knees, from :func:`knee_directions`.

    X: front knees (FL, FR) point backward and rear knees (RL, RR) forward, i.e. all point
    toward the body centre (ANYmal). Dog-like: all four point backward (Unitree, Spot).
    Any other arrangement, or a straight leg (|offset| < :data:`KNEE_TOLERANCE_M`), is
    outside the template family and raises :class:`~qwm_newton.errors.QwmInputError`.
    """
    offsets = knee_directions(stage)
    for leg, off in offsets.items():
        if abs(off) < KNEE_TOLERANCE_M:
            raise QwmInputError(
                f"leg {leg}: straight leg at the default pose ({off * 1000:.2f} mm off the hip-foot line); "
                "knee direction undefined",
                path=stage.path,
                prim=stage.joints[f"{leg}_knee"].prim_path,
            )
    backward = {leg: off < 0.0 for leg, off in offsets.items()}
    if all(backward.values()):
        return 0.0
    if backward["FL"] and backward["FR"] and not backward["RL"] and not backward["RR"]:
        return 1.0
    desc = ", ".join(f"{leg} {'backward' if b else 'forward'}" for leg, b in backward.items())
    raise QwmInputError(
        f"knee configuration is neither X nor dog-like ({desc})", path=stage.path, prim=stage.root_prim
    )


def compute_mu_raw(stage: RobotStage | str | Path) -> MorphologyFeatures:
    """The raw morphology vector of a template stage (a :class:`RobotStage` or a path).

    See the module docstring for the exact definitions and units.
    """
    if not isinstance(stage, RobotStage):
        stage = read_robot_stage(stage)
    fk = forward_kinematics(stage, np.zeros(T.NUM_JOINTS)).in_base_frame()

    abd, flex, knee = T.leg_joint_names("FL")
    hip_offset = float(np.linalg.norm(fk.joint_origin(flex) - fk.joint_origin(abd)))
    thigh = _distance_to_axis(fk.joint_origin(knee), fk.joint_origin(flex), fk.joint_axis(flex))
    calf = _distance_to_axis(fk.foot_point("FL"), fk.joint_origin(knee), fk.joint_axis(knee))

    haa = {leg: fk.joint_origin(f"{leg}_hip_abduction") for leg in T.LEG_NAMES}
    longitudinal = 0.5 * ((haa["FL"][0] - haa["RL"][0]) + (haa["FR"][0] - haa["RR"][0]))
    lateral = 0.5 * ((haa["FL"][1] - haa["FR"][1]) + (haa["RL"][1] - haa["RR"][1]))
    if longitudinal <= 0.0 or lateral <= 0.0:
        raise QwmInputError(
            f"hip-abduction joints are not arranged front/rear, left/right "
            f"(longitudinal {longitudinal:.4g} m, lateral {lateral:.4g} m)",
            path=stage.path,
            prim=stage.root_prim,
        )

    total = stage.total_mass
    efforts = [stage.joints[n].effort_limit for n in T.JOINT_NAMES]
    return MorphologyFeatures(
        robot_id=stage.robot_id,
        hip_offset=hip_offset,
        thigh_length=thigh,
        calf_length=calf,
        knee_config=knee_config_flag(stage),
        hip_longitudinal=float(longitudinal),
        hip_lateral=float(lateral),
        aspect_ratio=float(longitudinal / lateral),
        log_total_mass=math.log(total),
        trunk_mass_fraction=stage.bodies[T.BASE_NAME].mass / total,
        torque_to_weight=float(np.mean(efforts)) / (total * GRAVITY),
    )


# --------------------------------------------------------------------------- Psi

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
    from qwm_newton.cohort import ROBOT_IDS

    ids = ROBOT_IDS if robot_ids is None else tuple(robot_ids)
    return {r: _shipped_features(r) for r in ids}


@lru_cache(maxsize=None)
def _shipped_features(robot_id: str) -> MorphologyFeatures:
    from qwm_newton.cohort import stage_path

    return compute_mu_raw(read_robot_stage(stage_path(robot_id)))


def default_cohort_normalizer() -> MorphologyNormalizer:
    """The normalizer fitted over the eight shipped stages."""
    return MorphologyNormalizer.fit(list(cohort_features().values()))


# --------------------------------------------------------------------------- LOO z-scores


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


__all__ = [
    "CONTINUOUS_FEATURES",
    "FEATURES",
    "FEATURE_NAMES",
    "FEATURE_UNITS",
    "FeatureSpec",
    "LooResult",
    "LooSummary",
    "MorphologyFeatures",
    "MorphologyNormalizer",
    "cohort_features",
    "compute_mu_raw",
    "default_cohort_normalizer",
    "knee_config_flag",
    "knee_directions",
    "leave_one_out_zscores",
]
