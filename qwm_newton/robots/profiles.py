"""The robot registry: one typed profile per robot id, and the rule for a robot outside the table.

Every per-robot fact the simulator, the reward configuration and the baselines need and that a stage
does not carry lives here (MuJoCo Playground keeps them in one folder per robot; here one profile per
robot): the randomisation size class, the source config's action scale, the stance-gain factor, the
reset rule, the reward weight set and the PPO overrides. Stage facts (masses, gains, limits, the
standing pose) stay in the stages.

A robot not in :data:`PROFILES` (a user's own stage, authored with ``qwm author-usd``) gets
:func:`derived_profile`: its size class from its total mass (small below
:data:`SMALL_MASS_LIMIT`, the A1/Go1/Go2 side of the cohort's gap between 15 and 30 kg), then the
class's reset rule, reward weights and PPO entropy (the Unitree small-robot set, or ANYmal's), the
default action scale 0.25 and the stage's own PD gains (no stance-gain factor: the stage's gains are
the user's).

Light module: no torch, Warp or pxr.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

SMALL_MASS_LIMIT = 20.0
"""kg. A robot outside the table lighter than this is "small" (A1 12.5, Go1 12.8, Go2 15.0 kg; the
lightest large robot, ANYmal-B, is 30 kg)."""

DEFAULT_ACTION_SCALE = 0.25
"""rad per unit action of a robot outside the table (Isaac Lab's Unitree and robot_lab's B2 value)."""


@dataclass(frozen=True)
class ResetRule:
    """How an episode start perturbs the robot (Isaac Lab's ``reset_joints_by_scale`` / ``_by_offset``
    and ``reset_root_state_uniform`` per source config)."""

    joint_scale: tuple[float, float] = (1.0, 1.0)
    """The default joint positions are multiplied by a factor drawn uniformly from this range."""

    joint_offset: float = 0.0
    """... and offset by a value drawn uniformly from [-offset, offset] (rad)."""

    base_velocity: bool = True
    """The base starts with a random velocity (``EnvConfig.reset_base_velocity``), or at rest."""


SMALL_RESET = ResetRule(base_velocity=False)
"""Isaac Lab's A1/Go1/Go2 flat configs: the default pose, at rest."""

SCALED_RESET = ResetRule(joint_scale=(0.8, 1.2))
"""Isaac Lab's ANYmal configs (and robot_lab's B2): joints scaled by 0.8-1.2, a random base velocity."""

OFFSET_RESET = ResetRule(joint_offset=0.05)
"""Isaac Lab's Spot config: joints offset by up to 0.05 rad, a random base velocity."""


@dataclass(frozen=True)
class PPOOverrides:
    """A robot's departures from the baselines' default PPO config (Isaac Lab's per-robot runner configs)."""

    entropy_coef: float = 0.005
    """Entropy bonus (``Anymal*FlatPPORunnerCfg``: 0.005; the Unitree configs: 0.01; Spot: 0.0025)."""

    hidden_dims: tuple[int, ...] | None = None
    """Actor and critic hidden layers; None keeps the default ([128, 128, 128])."""

    value_loss_coef: float | None = None
    """Value-loss coefficient; None keeps the default (1.0)."""


@dataclass(frozen=True)
class RobotProfile:
    """Everything the project knows about one robot beyond its stage."""

    robot_id: str
    """The robot's id (a stage's ``qwm:robotId``)."""

    size_class: Literal["small", "large"]
    """The paper's randomisation group: "small" robots get ``EnvConfig.added_mass_small``, the others
    ``added_mass_large``."""

    action_scale: float
    """rad per unit action of the source config (Isaac Lab's flat configs: ANYmal 0.5, Unitree 0.25,
    Spot 0.2; robot_lab's B2 0.25). With stance gains the scene simulates this divided by
    :attr:`stance_gain_scale`."""

    stance_gain_scale: float
    """Factor k on the stage's PD gains (stiffness x k, damping x sqrt(k)): the smallest power of two with
    which the robot holds its default stance with zero actions (docs/environment.md, "Stance gains";
    tests/sim/test_stance.py); 1 keeps the stage's gains."""

    reset: ResetRule
    """What an episode start perturbs."""

    reward_weights: Literal["anymal_flat", "unitree_small_flat", "b2_flat", "spot_flat"]
    """The reward weight set (:data:`qwm_newton.sim.reward_config.WEIGHT_SETS`): the paper's ``tab:reward_weights``
    and ``tab:spot_weights``."""

    ppo: PPOOverrides = field(default_factory=PPOOverrides)
    """The baselines' per-robot PPO settings."""

    @property
    def small(self) -> bool:
        """Whether the robot is in the "small" randomisation group."""
        return self.size_class == "small"


_SMALL_PPO = PPOOverrides(entropy_coef=0.01)
_ANYMAL_PPO = PPOOverrides(entropy_coef=0.005)


def _unitree_small(robot_id: str) -> RobotProfile:
    return RobotProfile(robot_id, "small", 0.25, 4.0, SMALL_RESET, "unitree_small_flat", _SMALL_PPO)


PROFILES: dict[str, RobotProfile] = {
    "anymal_b": RobotProfile("anymal_b", "large", 0.5, 4.0, SCALED_RESET, "anymal_flat", _ANYMAL_PPO),
    "anymal_c": RobotProfile("anymal_c", "large", 0.5, 8.0, SCALED_RESET, "anymal_flat", _ANYMAL_PPO),
    "anymal_d": RobotProfile("anymal_d", "large", 0.5, 8.0, SCALED_RESET, "anymal_flat", _ANYMAL_PPO),
    "a1": _unitree_small("a1"),
    "go1": _unitree_small("go1"),
    "go2": _unitree_small("go2"),
    # B2 has no Isaac Lab config: robot_lab's action scale and the Unitree PPO values
    "b2": RobotProfile("b2", "large", 0.25, 4.0, SCALED_RESET, "b2_flat", _SMALL_PPO),
    "spot": RobotProfile(
        "spot", "large", 0.2, 8.0, OFFSET_RESET, "spot_flat",
        PPOOverrides(entropy_coef=0.0025, hidden_dims=(512, 256, 128), value_loss_coef=0.5),
    ),
}
"""The shipped cohort's profiles, in the canonical robot-index order (:data:`qwm_newton.robots.cohort.ROBOT_IDS`).
ANYmal-B's stance factor stays at 4 (at 8 its calves chattered before the armature floor)."""


def derived_profile(robot_id: str, total_mass: float) -> RobotProfile:
    """The profile of a robot outside :data:`PROFILES`, from its total mass (kg; module docstring)."""
    if total_mass < SMALL_MASS_LIMIT:
        return RobotProfile(robot_id, "small", DEFAULT_ACTION_SCALE, 1.0, SMALL_RESET, "unitree_small_flat", _SMALL_PPO)
    return RobotProfile(robot_id, "large", DEFAULT_ACTION_SCALE, 1.0, SCALED_RESET, "anymal_flat", _ANYMAL_PPO)


def robot_profile(robot_id: str, total_mass: float | None = None) -> RobotProfile:
    """The table's profile of ``robot_id``, else :func:`derived_profile` from ``total_mass``.

    A robot outside the table without a mass is a :class:`~qwm_newton.errors.QwmInputError`: its class
    cannot be told.
    """
    if robot_id in PROFILES:
        return PROFILES[robot_id]
    if total_mass is None:
        from qwm_newton.errors import QwmInputError

        raise QwmInputError(f"robot '{robot_id}' is not in the registry; its profile needs its total mass (load its stage)")
    return derived_profile(robot_id, total_mass)
