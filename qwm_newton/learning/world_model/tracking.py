"""The env's two velocity-tracking reward terms as torch functions of an observation, per robot: what imagination
needs to compute them from decoded states instead of reading them off the reward head (docs/notes.md, 2026-12-18:
an actor trained on the reward head's ratings exploits it, one trained on these terms of the decoded states walks;
:attr:`~qwm_newton.learning.world_model.config.BehaviorConfig.reward_source`).

They mirror the Warp kernels of :mod:`qwm_newton.sim.kernels.rewards` (``track_lin_vel_xy_exp`` and
``track_ang_vel_z_exp`` of the standard family, ``base_linear_velocity`` and ``base_angular_velocity`` of Spot's)
with the constants of :mod:`qwm_newton.sim.reward_config`; the tests hold them to the env's own term values.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, NamedTuple

import torch

from qwm_newton.sim.observation import obs_channels

if TYPE_CHECKING:  # the reward tables (no Warp, but the robot registry): read when the terms are built
    from qwm_newton.sim.reward_config import RewardOverride, Robot


@dataclass(frozen=True)
class TrackingTerms:
    """The constants of each robot's two tracking terms, as tensors [num_robots] indexed by robot index."""

    spot: torch.Tensor
    """bool: the robot uses Spot's terms (exp(-|err| / std), the linear one ramped above ``ramp_at_vel``), else the
    standard ones (exp(-err^2 / std^2))."""
    lin_weight: torch.Tensor
    """Weight of the linear-velocity term."""
    yaw_weight: torch.Tensor
    """Weight of the yaw-rate term."""
    lin_std: torch.Tensor
    """Kernel width of the linear-velocity term (m/s)."""
    yaw_std: torch.Tensor
    """Kernel width of the yaw-rate term (rad/s)."""
    ramp_at_vel: torch.Tensor
    """Spot: commanded planar speed (m/s) above which the linear term is scaled up; unused by the standard family."""
    ramp_rate: torch.Tensor
    """Spot: the scale-up, 1 + ramp_rate (||c_xy|| - ramp_at_vel), at least 1; unused by the standard family."""
    dt: float
    """The control step (s) the env multiplies every weighted term by (Isaac Lab's reward manager)."""

    @classmethod
    def of(
        cls, robots: Sequence[Robot], dt: float, device: str | torch.device = "cpu", overrides: Sequence[RewardOverride] = ()
    ) -> TrackingTerms:
        """The terms of ``robots``, in their order (robot index i: ``robots[i]``), in an env of control step ``dt`` whose
        weight sets have ``overrides`` (the env's ``cfg.reward_overrides``)."""
        from qwm_newton.sim.reward_config import SpotRewardParams, SpotRewardWeights, StandardRewardParams, reward_weights

        standard, spot = StandardRewardParams(), SpotRewardParams()
        rows = []
        for robot in robots:
            weights = reward_weights(robot, overrides)
            if isinstance(weights, SpotRewardWeights):
                rows.append((1.0, weights.base_linear_velocity, weights.base_angular_velocity, spot.base_lin_vel_std,
                             spot.base_ang_vel_std, spot.base_lin_vel_ramp_at_vel, spot.base_lin_vel_ramp_rate))
            else:
                rows.append((0.0, weights.track_lin_vel_xy_exp, weights.track_ang_vel_z_exp, standard.lin_vel_std,
                             standard.ang_vel_std, 0.0, 0.0))
        table = torch.tensor(rows, dtype=torch.float32, device=device).T
        return cls(table[0] > 0.5, *table[1:], dt=float(dt))

    def to(self, device: str | torch.device) -> TrackingTerms:
        """The same terms with their tables on ``device``."""
        tables = {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if f.name != "dt"}
        return dataclasses.replace(self, **{name: table.to(device) for name, table in tables.items()})

    def kernels(
        self, obs: torch.Tensor, robot_index: torch.Tensor, command: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """The two unweighted terms (linear, yaw) [..., N] of observations ``obs`` [..., N, obs_dim] of robots
        ``robot_index`` [N], against ``command`` [..., N, 3] (vx, vy, wz; default: the observations' own command
        channels). Each is 1 at perfect tracking (Spot's linear term more above its ramp speed)."""
        lin, ang = obs_channels("lin_vel")[0], obs_channels("ang_vel")[0]
        if command is None:
            lo = obs_channels("command")[0]
            command = obs[..., lo : lo + 3]
        index = robot_index.long()
        spot = self.spot[index]
        lin_err = (command[..., :2] - obs[..., lin : lin + 2]).pow(2).sum(-1)
        yaw_err = command[..., 2] - obs[..., ang + 2]
        lin_std, yaw_std = self.lin_std[index], self.yaw_std[index]
        ramp = (1.0 + self.ramp_rate[index] * (command[..., :2].norm(dim=-1) - self.ramp_at_vel[index])).clamp_min(1.0)
        linear = torch.where(spot, torch.exp(-lin_err.sqrt() / lin_std) * ramp, torch.exp(-lin_err / lin_std**2))
        yaw = torch.where(spot, torch.exp(-yaw_err.abs() / yaw_std), torch.exp(-yaw_err.pow(2) / yaw_std**2))
        return linear, yaw

    def weighted(
        self, obs: torch.Tensor, robot_index: torch.Tensor, command: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Each term's share (linear, yaw) [..., N] of the env's per-step reward: weight x term times the control step
        :attr:`dt`, as the env's reward kernel scales every term (arguments as :meth:`kernels`)."""
        linear, yaw = self.kernels(obs, robot_index, command)
        index = robot_index.long()
        return self.lin_weight[index] * linear * self.dt, self.yaw_weight[index] * yaw * self.dt

    def reward(self, obs: torch.Tensor, robot_index: torch.Tensor, command: torch.Tensor | None = None) -> torch.Tensor:
        """The two terms' share of the env's per-step reward [..., N] (its ``extras["tracking_reward"]``): the sum of
        :meth:`weighted`."""
        linear, yaw = self.weighted(obs, robot_index, command)
        return linear + yaw


class ImaginedTracking(NamedTuple):
    """The tracking rewards of imagined rollouts from N start states, in the world model's reward units."""

    terms: TrackingTerms
    """The cohort's terms."""
    robot_index: torch.Tensor
    """Robot index of each start state [N] (a rollout keeps its start's robot)."""
    scale: torch.Tensor
    """Factor [N] from the env's reward to the world model's units: the agent's ``reward_scale`` over the start
    robot's ARN divisor (1 without ARN), as :meth:`~qwm_newton.learning.world_model.agent.QWMAgent.prepare_batch`
    scales the replayed rewards."""

    def rewards(self, decoded: torch.Tensor, command: torch.Tensor) -> torch.Tensor:
        """The tracking rewards [..., N] of decoded observations ``decoded`` [..., N, obs_dim] against the rollouts'
        commands ``command`` [..., N, 3]."""
        return self.terms.reward(decoded, self.robot_index, command) * self.scale
