"""Reward configuration: per-family term weights and constants, and the per-robot weight table.

The paper takes Isaac Lab's default reward terms and weights for each robot (appendix tables
``tab:reward_weights`` and ``tab:spot_weights``). Two reward *families* exist:

* the standard family (:data:`FAMILY_STANDARD`): ANYmal-B/C/D and Unitree A1/Go1/Go2/B2, Isaac Lab's
  ``LocomotionVelocityRoughEnvCfg`` terms with each robot's flat-terrain overrides;
* the Spot family (:data:`FAMILY_SPOT`): Isaac Lab's ``SpotFlatEnvCfg`` terms.

Per family there is one frozen dataclass of term *weights* (:class:`StandardRewardWeights`,
:class:`SpotRewardWeights`; the named sets in :data:`WEIGHT_SETS`, one per robot profile) and one of term
*constants* (:class:`StandardRewardParams`, :class:`SpotRewardParams`), which Isaac Lab shares by all
robots of a family. Weight field names are the term names of :data:`TERM_NAMES` (config keys and log
keys alike).

The tables import no Warp (the term names and family ids live here, the kernels read them), so torch code such as
:class:`~qwm_newton.learning.world_model.tracking.TrackingTerms` reads them on a machine with only PyTorch.

Conventions: weights are per second, as in Isaac Lab, whose ``RewardManager`` multiplies every
``weight * term`` by the environment step ``dt`` (0.02 s); the kernels in
:mod:`qwm_newton.sim.kernels.rewards` do the same. A weight of 0 disables a term.

Sources (isaac-sim/IsaacLab, ``source/isaaclab_tasks/isaaclab_tasks/manager_based/locomotion/velocity/``):

* ``velocity_env_cfg.py`` ``RewardsCfg``: track std = sqrt(0.25), ``feet_air_time`` threshold 0.5 s,
  ``undesired_contacts`` threshold 1.0 N, base weights;
* ``mdp/rewards.py`` ``feet_air_time``: command gate ``||c_xy|| > 0.1``;
* ``config/{anymal_b,anymal_c,anymal_d}/flat_env_cfg.py``: flat_orientation_l2 -5.0, dof_torques_l2
  -2.5e-5, feet_air_time 0.5;
* ``config/{a1,go1,go2}/rough_env_cfg.py`` + ``flat_env_cfg.py``: lin 1.5, ang 0.75, dof_torques_l2 -2e-4,
  undesired_contacts off, flat_orientation_l2 -2.5, feet_air_time 0.25;
* Unitree B2 has no Isaac Lab config; its column is taken from the paper's table;
* ``config/spot/flat_env_cfg.py`` ``SpotRewardsCfg`` and ``config/spot/mdp/rewards.py``: all Spot
  weights and constants. Isaac Lab has no ``undesired_contacts`` term for Spot (it terminates on
  body/leg contact); the paper's Spot table adds it with weight -1.0, and so does this table.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from qwm_newton.errors import QwmInputError
from qwm_newton.robots.profiles import RobotProfile, robot_profile

if TYPE_CHECKING:  # the kernels' struct: this module imports no Warp, so torch code can read the tables
    from qwm_newton.sim.kernels.rewards import RewardParams

__all__ = [
    "ANYMAL_FLAT",
    "B2_FLAT",
    "CONTACT_FORCE_THRESHOLD",
    "FAMILY_SPOT",
    "FAMILY_STANDARD",
    "SPOT_FLAT",
    "TERM_NAMES",
    "UNITREE_SMALL_FLAT",
    "WEIGHT_SETS",
    "RewardOverride",
    "SpotRewardParams",
    "SpotRewardWeights",
    "StandardRewardParams",
    "StandardRewardWeights",
    "parse_reward_overrides",
    "reward_families",
    "reward_family",
    "reward_params",
    "reward_weight_matrix",
    "reward_weights",
    "tracking_terms",
]

TERM_NAMES: tuple[str, ...] = (
    # standard family: LocomotionVelocityRoughEnvCfg.rewards + per-robot flat overrides
    "track_lin_vel_xy_exp",
    "track_ang_vel_z_exp",
    "feet_air_time",
    "lin_vel_z_l2",
    "ang_vel_xy_l2",
    "flat_orientation_l2",
    "dof_torques_l2",
    "dof_acc_l2",
    "action_rate_l2",
    # both families
    "undesired_contacts",
    # Spot family: SpotRewardsCfg
    "gait",
    "base_linear_velocity",
    "base_angular_velocity",
    "air_time",
    "foot_clearance",
    "base_motion",
    "base_orientation",
    "action_smoothness",
    "air_time_variance",
    "foot_slip",
    "joint_pos",
    "joint_vel",
    "joint_acc",
    "joint_torques",
)
"""Column order of every ``[num_envs, num_terms]`` / ``[num_robots, num_terms]`` reward array."""

FAMILY_STANDARD = 0
"""Reward family id of the ANYmal and Unitree robots (the kernels' ``robot_family`` input)."""

FAMILY_SPOT = 1
"""Reward family id of Boston Dynamics Spot."""

CONTACT_FORCE_THRESHOLD = 1.0
"""N. A body is "in contact" when its net contact force exceeds this: Isaac Lab's
``ContactSensorCfg.force_threshold`` (foot air/contact timers), the ``undesired_contacts`` threshold
and Spot's ``foot_slip`` threshold are all 1.0 N. Applied by the scene when it fills ``foot_contact``
and ``undesired_contact_count``."""


@dataclass(frozen=True)
class StandardRewardWeights:
    """Term weights (per second) of the standard family. Defaults: ANYmal flat (ANYmal-B/C/D)."""

    track_lin_vel_xy_exp: float = 1.0
    track_ang_vel_z_exp: float = 0.5
    feet_air_time: float = 0.5
    lin_vel_z_l2: float = -2.0
    ang_vel_xy_l2: float = -0.05
    flat_orientation_l2: float = -5.0
    dof_torques_l2: float = -2.5e-5
    dof_acc_l2: float = -2.5e-7
    action_rate_l2: float = -0.01
    undesired_contacts: float = -1.0
    """Enabled for the ANYmal series only (0 disables)."""


@dataclass(frozen=True)
class SpotRewardWeights:
    """Term weights (per second) of the Spot family (Isaac Lab ``SpotRewardsCfg`` + paper's contacts)."""

    gait: float = 10.0
    base_linear_velocity: float = 5.0
    base_angular_velocity: float = 5.0
    air_time: float = 5.0
    foot_clearance: float = 0.5
    base_motion: float = -2.0
    base_orientation: float = -3.0
    action_smoothness: float = -1.0
    air_time_variance: float = -1.0
    foot_slip: float = -0.5
    joint_pos: float = -0.7
    joint_vel: float = -1.0e-2
    joint_acc: float = -1.0e-4
    joint_torques: float = -5.0e-4
    undesired_contacts: float = -1.0


@dataclass(frozen=True)
class StandardRewardParams:
    """Term constants of the standard family."""

    lin_vel_std: float = math.sqrt(0.25)
    """m/s. ``track_lin_vel_xy_exp`` kernel width: exp(-err^2 / std^2)."""
    ang_vel_std: float = math.sqrt(0.25)
    """rad/s. ``track_ang_vel_z_exp`` kernel width."""
    air_time_threshold: float = 0.5
    """s. ``feet_air_time`` rewards ``last_air_time - threshold`` at each touchdown."""
    air_time_command_threshold: float = 0.1
    """m/s. ``feet_air_time`` is 0 unless ``||command_xy||`` exceeds this."""


@dataclass(frozen=True)
class SpotRewardParams:
    """Term constants of the Spot family (Isaac Lab ``SpotRewardsCfg`` params and literals)."""

    base_lin_vel_std: float = 1.0
    """m/s. ``base_linear_velocity``: exp(-||err|| / std)."""
    base_lin_vel_ramp_at_vel: float = 1.0
    """m/s. Above this commanded speed the linear-velocity reward is scaled up ..."""
    base_lin_vel_ramp_rate: float = 0.5
    """... by ``1 + ramp_rate * (||c_xy|| - ramp_at_vel)``."""
    base_ang_vel_std: float = 2.0
    """rad/s. ``base_angular_velocity``: exp(-|err| / std)."""
    command_threshold: float = 0.0
    """Spot's "moving" gate (gait, air_time, joint_pos): ``||command|| > command_threshold`` (all 3 components) ..."""
    velocity_threshold: float = 0.5
    """m/s. ... or ``||v_xy|| > velocity_threshold``."""
    mode_time: float = 0.3
    """s. ``air_time``: target air/contact mode duration."""
    gait_std: float = 0.1
    """s^2. ``gait``: exp(-(se_air + se_contact) / std) (not squared)."""
    gait_max_err: float = 0.2
    """s. ``gait``: squared timing errors are clipped at ``max_err^2``."""
    foot_clearance_target_height: float = 0.1
    """m. ``foot_clearance`` target swing-foot height."""
    foot_clearance_std: float = 0.05
    """m^2. ``foot_clearance``: exp(-sum / std)."""
    foot_clearance_tanh_mult: float = 2.0
    """s/m. ``foot_clearance``: each foot's error is weighted by tanh(mult * ||v_xy||)."""
    air_time_variance_clip: float = 0.5
    """s. ``air_time_variance`` clips last air/contact times at this before the variance."""
    stand_still_scale: float = 5.0
    """``joint_pos`` is multiplied by this when not moving."""


ANYMAL_FLAT = StandardRewardWeights()
UNITREE_SMALL_FLAT = StandardRewardWeights(
    track_lin_vel_xy_exp=1.5,
    track_ang_vel_z_exp=0.75,
    feet_air_time=0.25,
    flat_orientation_l2=-2.5,
    dof_torques_l2=-2.0e-4,
    undesired_contacts=0.0,
)
B2_FLAT = StandardRewardWeights(
    track_ang_vel_z_exp=0.75,
    dof_torques_l2=-2.0e-5,
    undesired_contacts=0.0,
)
SPOT_FLAT = SpotRewardWeights()

WEIGHT_SETS: dict[str, StandardRewardWeights | SpotRewardWeights] = {
    "anymal_flat": ANYMAL_FLAT,
    "unitree_small_flat": UNITREE_SMALL_FLAT,
    "b2_flat": B2_FLAT,
    "spot_flat": SPOT_FLAT,
}
"""The weight sets by name: the paper's ``tab:reward_weights`` and ``tab:spot_weights``. Which robot uses
which is its :attr:`~qwm_newton.robots.profiles.RobotProfile.reward_weights` (a robot outside the registry:
the small-robot set below 20 kg, else ANYmal's)."""

Robot = str | RobotProfile
"""A robot as the functions below take it: a registry id, or a profile (a robot outside the registry)."""


@dataclass(frozen=True)
class RewardOverride:
    """One term weight of one weight set replaced for a run (``qwm train --reward-weight SET.TERM=WEIGHT``).

    It changes the weight for every robot whose profile uses the set (``anymal_flat``: ANYmal-B/C/D), in the env's
    reward kernel and in the world model's tracking terms alike; the tables of :data:`WEIGHT_SETS` stay the paper's.
    """

    weight_set: str
    """Name of the weight set (a key of :data:`WEIGHT_SETS`)."""
    term: str
    """Term of that set (a field of its weights dataclass, also the term's config and log key)."""
    weight: float
    """The weight per second it takes instead (0 disables the term)."""

    def __post_init__(self) -> None:
        if self.weight_set not in WEIGHT_SETS:
            raise QwmInputError(f"unknown reward weight set '{self.weight_set}' (known: {', '.join(WEIGHT_SETS)})")
        terms = [f.name for f in dataclasses.fields(WEIGHT_SETS[self.weight_set])]
        if self.term not in terms:
            raise QwmInputError(f"weight set {self.weight_set} has no term '{self.term}' (its terms: {', '.join(terms)})")
        if not math.isfinite(self.weight):
            raise QwmInputError(f"reward weight {self.weight_set}.{self.term} must be a finite number, not {self.weight}")

    @classmethod
    def parse(cls, text: str) -> RewardOverride:
        """``SET.TERM=WEIGHT``, e.g. ``anymal_flat.feet_air_time=0``; a malformed text raises :class:`QwmInputError`."""
        key, sep, value = text.partition("=")
        weight_set, dot, term = key.strip().partition(".")
        if not sep or not dot:
            raise QwmInputError(f"a reward weight is SET.TERM=WEIGHT (e.g. anymal_flat.feet_air_time=0), not '{text}'")
        try:
            weight = float(value)
        except ValueError:
            raise QwmInputError(f"reward weight {key.strip()} must be a number, not '{value.strip()}'") from None
        return cls(weight_set, term.strip(), weight)

    def __str__(self) -> str:
        """The ``SET.TERM=WEIGHT`` text, the weight exact (``repr``), so it parses back to the same override."""
        return f"{self.weight_set}.{self.term}={self.weight!r}"


def parse_reward_overrides(texts: Sequence[str]) -> tuple[RewardOverride, ...]:
    """:meth:`RewardOverride.parse` of each text; a term given twice raises :class:`QwmInputError`."""
    overrides = tuple(RewardOverride.parse(text) for text in texts)
    keys = [(o.weight_set, o.term) for o in overrides]
    for key in keys:
        if keys.count(key) > 1:
            raise QwmInputError(f"reward weight {key[0]}.{key[1]} is given more than once")
    return overrides


def reward_weights(robot: Robot, overrides: Sequence[RewardOverride] = ()) -> StandardRewardWeights | SpotRewardWeights:
    """The weights of ``robot``: its profile's weight set, with the ``overrides`` of that set applied."""
    profile = robot if isinstance(robot, RobotProfile) else robot_profile(robot)
    changed = {o.term: o.weight for o in overrides if o.weight_set == profile.reward_weights}
    return dataclasses.replace(WEIGHT_SETS[profile.reward_weights], **changed)


def reward_family(robot: Robot) -> int:
    """:data:`FAMILY_SPOT` for Spot's weight set, :data:`FAMILY_STANDARD` for every other."""
    return FAMILY_SPOT if isinstance(reward_weights(robot), SpotRewardWeights) else FAMILY_STANDARD


def reward_families(robots: Sequence[Robot]) -> np.ndarray:
    """int32 ``[num_robots]`` family of each robot: the kernels' ``robot_family`` input."""
    return np.array([reward_family(r) for r in robots], dtype=np.int32)


TRACKING_TERMS: dict[int, tuple[str, str]] = {
    FAMILY_STANDARD: ("track_lin_vel_xy_exp", "track_ang_vel_z_exp"),
    FAMILY_SPOT: ("base_linear_velocity", "base_angular_velocity"),
}
"""Per family, the (linear-velocity, yaw-rate) tracking terms. Their kernels are 1 at perfect tracking
(Spot's linear term is ramped up above 1 m/s commands, so its fraction can pass 1 there), so a term's
episode sum over ``weight * dt * length`` is the share of its maximum an episode earned: the env logs it
as ``tracking/<robot>/lin_vel`` and ``tracking/<robot>/yaw``."""


def tracking_terms(robot: Robot) -> tuple[str, str]:
    """The (linear-velocity, yaw-rate) tracking term names of ``robot``'s family."""
    return TRACKING_TERMS[reward_family(robot)]


def reward_weight_matrix(robots: Sequence[Robot], overrides: Sequence[RewardOverride] = ()) -> np.ndarray:
    """float32 ``[num_robots, num_terms]`` weights, columns in :data:`TERM_NAMES` order.

    Row ``i`` holds the weights of ``robots[i]`` (with ``overrides``); columns of terms outside its family are 0.
    """
    matrix = np.zeros((len(robots), len(TERM_NAMES)), dtype=np.float32)
    for row, robot in enumerate(robots):
        for name, weight in dataclasses.asdict(reward_weights(robot, overrides)).items():
            matrix[row, TERM_NAMES.index(name)] = weight
    return matrix


def reward_params(
    standard: StandardRewardParams = StandardRewardParams(),
    spot: SpotRewardParams = SpotRewardParams(),
) -> RewardParams:
    """The :class:`~qwm_newton.sim.kernels.rewards.RewardParams` struct the reward kernel takes (imports Warp)."""
    from qwm_newton.sim.kernels.rewards import RewardParams

    params = RewardParams()
    for cfg in (standard, spot):
        for name, value in dataclasses.asdict(cfg).items():
            setattr(params, name, float(value))
    return params
