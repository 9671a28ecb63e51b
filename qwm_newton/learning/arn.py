"""Adaptive Reward Normaliser (paper section "Adaptive Reward Normalizer").

Robots of the cohort earn rewards on very different scales (Spot ~350 per episode,
ANYmal-D ~25), and the world model's reward loss would be dominated by the large ones.
Per robot type r the normaliser keeps

    sigma_R[r] <- alpha sigma_R[r] + (1 - alpha) (P95 - P05)

over "returns" of that robot and rescales its rewards as r / max(1, sigma_R[r]).

What counts as a return: the paper does not say. :func:`sequence_returns` measures the
discounted reward-to-go inside every sampled replay sequence, cut at episode starts,
G_t = sum_{k >= t} gamma^{k-t} r_k, one sample per step. It needs nothing beyond the
training batch and is proportional to the robot's reward scale, which is what the
equaliser needs; being truncated at the sequence end it measures the range of sums of up
to ``seq_len`` rewards, not of full episodes. Any other return samples can be passed to
:meth:`AdaptiveRewardNormalizer.update` instead.

Data-parallel training (:mod:`qwm_newton.learning.distributed`): the agent all-gathers the return samples and
robot indices of every rank's batch before :meth:`AdaptiveRewardNormalizer.update`, so the
percentile range is that of the global batch and sigma_R is identical on every rank.

Initialisation: a robot's first update sets sigma_R to its measured range instead of
blending it into zero, so there is no ~1/(1 - alpha)-update warm-up during which the
large-reward robots dominate. Robots absent from an update keep their sigma_R.
"""

from __future__ import annotations

import torch
from torch import nn


def sequence_returns(rewards: torch.Tensor, is_first: torch.Tensor, discount: float) -> torch.Tensor:
    """Discounted reward-to-go [B, T] within each [B, T] sequence, restarting at every ``is_first``.

    G_t = r_t + discount * G_{t+1}, with G_{t+1} dropped where step t+1 starts a new episode
    and at the end of the sequence. ``rewards[:, t]`` is the reward received on arriving at
    step t (the replay layout), so an episode's rewards run from its first step to its last.
    """
    rewards = rewards.float()
    carry = ~is_first.bool()
    returns = torch.empty_like(rewards)
    running = torch.zeros_like(rewards[:, -1])
    for t in reversed(range(rewards.shape[1])):
        running = rewards[:, t] + discount * running
        returns[:, t] = running
        running = running * carry[:, t].to(rewards.dtype)
    return returns


class AdaptiveRewardNormalizer(nn.Module):
    """Per-robot EMA of the 5th-95th percentile range of returns; rewards are divided by max(1, range).

    State (buffers, in :meth:`state_dict`): ``scale`` [num_robots] (sigma_R) and ``count``
    [num_robots] (updates seen per robot).
    """

    scale: torch.Tensor
    count: torch.Tensor

    def __init__(self, num_robots: int, momentum: float = 0.99, low: float = 0.05, high: float = 0.95):
        super().__init__()
        if num_robots < 1 or not 0.0 <= momentum < 1.0 or not 0.0 <= low < high <= 1.0:
            raise ValueError("AdaptiveRewardNormalizer needs num_robots >= 1, 0 <= momentum < 1, 0 <= low < high <= 1")
        self.num_robots = num_robots
        self.momentum = momentum
        self.low = low
        self.high = high
        self.register_buffer("scale", torch.zeros(num_robots))
        self.register_buffer("count", torch.zeros(num_robots, dtype=torch.long))

    @torch.no_grad()
    def update(self, returns: torch.Tensor, robot_index: torch.Tensor) -> None:
        """Fold the percentile range of each robot's ``returns`` into its sigma_R.

        ``returns`` and ``robot_index`` (integer, in [0, num_robots)) have the same shape,
        one robot index per return sample.
        """
        returns = returns.detach().float().flatten()
        robot_index = robot_index.to(returns.device).long().flatten()
        if returns.shape != robot_index.shape:
            raise ValueError("returns and robot_index must have the same number of elements")
        if robot_index.numel() and (robot_index.min() < 0 or robot_index.max() >= self.num_robots):
            raise ValueError(f"robot_index must lie in [0, {self.num_robots})")
        quantiles = torch.tensor([self.low, self.high], device=returns.device)
        for robot in torch.unique(robot_index).tolist():
            low, high = torch.quantile(returns[robot_index == robot], quantiles)
            spread = (high - low).to(self.scale.device)
            if self.count[robot] == 0:
                self.scale[robot] = spread
            else:
                self.scale[robot] = self.momentum * self.scale[robot] + (1.0 - self.momentum) * spread
            self.count[robot] += 1

    def divisor(self, robot_index: torch.Tensor) -> torch.Tensor:
        """max(1, sigma_R[robot_index]), shaped like ``robot_index``."""
        return torch.clamp(self.scale[robot_index.long().to(self.scale.device)], min=1.0)

    def normalize(self, rewards: torch.Tensor, robot_index: torch.Tensor) -> torch.Tensor:
        """r / max(1, sigma_R[robot]); ``robot_index`` has the shape of ``rewards``."""
        return rewards / self.divisor(robot_index).to(rewards.device, rewards.dtype)
