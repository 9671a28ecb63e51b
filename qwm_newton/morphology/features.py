"""``Phi``: robot stage -> raw morphology features ``mu_raw`` (:func:`compute_mu_raw`), and the features' definitions.

Feature definitions (all measured on a stage read by
:func:`~qwm_newton.robots.stage.read_robot_stage`, in the base body's frame: x forward,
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

import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from qwm_newton.errors import QwmInputError
from qwm_newton.robots import template as T
from qwm_newton.robots.stage import RobotStage, forward_kinematics, read_robot_stage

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
