"""A robot's gait shape: how the policy's trot generator (:class:`~qwm_newton.learning.world_model.gait.TrotGenerator`)
is mapped onto that robot's joints, by a rule on facts of its stage and profile, so that one generator serves the
whole cohort and a robot never seen in training.

The generator's pattern is written in the action units of the reference robot, Go1, whose pattern the defaults of
:class:`~qwm_newton.learning.world_model.config.GaitConfig` were searched on. A robot's shape is one gain per joint
(canonical order) that the pattern is multiplied by before it becomes that robot's action:

* ``REFERENCE_RAD_PER_ACTION / rad_per_action``: the same joint angles (rad) on every robot. The scene's joint targets
  are ``default + rad_per_action * action`` with ``rad_per_action`` the profile's action scale over its stance-gain
  factor: 0.0625 rad for Go1, A1, Go2, B2, ANYmal-C/D, 0.125 for ANYmal-B, 0.025 for Spot, so Go1's pattern in Spot's
  own units moved Spot's joints 2.5 times less (docs/notes.md, 2026-12-23);
* on each knee, the sign that makes a positive knee pattern bend the knee the way Go1's does: -sign(default knee
  angle), +1 on Go1's backward-pointing knees (default -1.5 rad), -1 on the forward-pointing hind knees of the
  ANYmals' "X" legs (+0.8 rad), whose knees bend the other way; hip flexion and abduction turn about the same axes on
  every stage of the template and keep +1.

* on each hip-flexion joint, times the PD servo's lag made up to Go1's: a joint held by ``tau = K (q* - q) - D qd``
  follows its target, to first order, through a low-pass of time constant D / K, whose gain at the generator's cadence
  (``REFERENCE_CADENCE_HZ``, omega = 2 pi f) is ``1 / sqrt(1 + (omega D / K)^2)``; the hip's pattern is multiplied by
  ``sqrt(1 + (omega D / K)^2)`` over Go1's ``sqrt(1 + (omega D_go1 / K_go1)^2)`` (:func:`pd_lag_factor`). The ANYmals'
  stage gains are far more damped (D / K 0.044-0.063 s in the scene against Go1's 0.0125): at 4 Hz, open loop,
  ANYmal-C's hips swung 0.50 of their targets' amplitude (Go1's 1.33), and the ANYmals' trots earned less than
  standing. With the factor on the hips (1.43 on ANYmal-C/D, 1.78 on ANYmal-B, 0.98-1.03 on the others) the
  trot beats standing at 0.5 m/s on all eight robots; on every joint it sank ANYmal-B's to 0.0124 per step against standing's
  0.0168, its feet in the air for more of the cycle (docs/notes.md, 2026-12-23, session 26).

Go1's shape is all ones, so the generator on Go1 is exactly the one of sessions 19-24. A robot outside the table gets
its shape from its own stage and :func:`~qwm_newton.robots.profiles.derived_profile`, the same rule.

Light module: numpy only.
"""

from __future__ import annotations

import numpy as np

from qwm_newton.robots.template import JOINT_KINDS, NUM_JOINTS

REFERENCE_RAD_PER_ACTION = 0.0625
"""rad per action unit of the reference robot, Go1, in the scene (its action scale 0.25 over its stance-gain factor
4): the unit of the generator's amplitudes."""

REFERENCE_PD_LAG = 0.0125
"""Go1's PD time constant in the scene, damping over stiffness (s): 1 / 80 (its stage's 0.5 / 20, stiffness x 4 and
damping x 2 by its stance gains)."""

REFERENCE_CADENCE_HZ = 4.0
"""The cadence (Hz) the lag is made up at: the generator's default (``GaitConfig.hz``)."""

_KNEE = JOINT_KINDS.index("knee")
_HIP = JOINT_KINDS.index("hip_flexion")


def pd_lag_factor(stiffness: np.ndarray, damping: np.ndarray) -> np.ndarray:
    """[12] ``sqrt(1 + (omega D / K)^2) / sqrt(1 + (omega D_go1 / K_go1)^2)`` at the reference cadence (module
    docstring): how much more (or less) pattern a joint of stiffness ``stiffness`` and damping ``damping`` [12] needs
    to swing as far as Go1's."""
    stiffness, damping = (np.asarray(a, dtype=np.float64).reshape(NUM_JOINTS) for a in (stiffness, damping))
    if not (np.all(stiffness > 0.0) and np.all(damping >= 0.0)):
        raise ValueError("the PD stiffness must be positive and the damping non-negative on every joint")
    omega = 2.0 * np.pi * REFERENCE_CADENCE_HZ
    return np.sqrt(1.0 + (omega * damping / stiffness) ** 2) / np.sqrt(1.0 + (omega * REFERENCE_PD_LAG) ** 2)


def gait_shape(default_joint_pos: np.ndarray, rad_per_action: float, stiffness: np.ndarray, damping: np.ndarray) -> np.ndarray:
    """The shape [12] of a robot whose default joint positions are ``default_joint_pos`` [12] (rad, canonical order),
    whose scene maps one action unit to ``rad_per_action`` rad and holds its joints with PD gains ``stiffness`` and
    ``damping`` [12] (module docstring)."""
    default = np.asarray(default_joint_pos, dtype=np.float64).reshape(NUM_JOINTS)
    if not rad_per_action > 0.0:
        raise ValueError(f"rad_per_action must be positive, not {rad_per_action}")
    shape = np.full(NUM_JOINTS, REFERENCE_RAD_PER_ACTION / float(rad_per_action))
    hips = slice(_HIP, None, len(JOINT_KINDS))
    shape[hips] *= pd_lag_factor(stiffness, damping)[hips]
    knees = default[_KNEE :: len(JOINT_KINDS)]
    shape[_KNEE :: len(JOINT_KINDS)] *= np.where(knees > 0.0, -1.0, 1.0)  # a straight knee (0) bends as Go1's
    return shape.astype(np.float32)
