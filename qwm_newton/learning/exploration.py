"""Exploration noise for data collection: temporally correlated Gaussian draws, one stream per env.

An AR(1) (discretised Ornstein-Uhlenbeck) process with unit marginal variance,

    eps_t = rho * eps_{t-1} + sqrt(1 - rho^2) * xi_t,   xi_t ~ N(0, I),   eps_0 = xi_0,

restarted at every episode start. ``rho = 0`` gives the i.i.d. draws of an ordinary Gaussian policy; with
``rho > 0`` each draw keeps the same N(0, 1) marginal, so a policy's sample ``mean + std * eps_t`` keeps its
distribution at every step while the noise persists for about ``1 / (1 - rho)`` steps and moves the body
further (i.i.d. joint-target noise at 50 Hz mostly cancels out within a stride: issue 18's diagnosis; pink
noise, Eberhard et al., ICLR 2023, makes the same argument).
"""

from __future__ import annotations

import math

import torch


class CorrelatedNoise:
    """Per-env AR(1) standard-normal noise of ``shape`` [num_envs, dim] with correlation ``rho`` in [0, 1)."""

    def __init__(self, num_envs: int, dim: int, rho: float, device: torch.device | str = "cpu"):
        if not 0.0 <= rho < 1.0:  # NaN fails too
            raise ValueError(f"the noise correlation must lie in [0, 1), not {rho}")
        self.rho = rho
        self._eps = torch.zeros(num_envs, dim, device=device)
        self._started = torch.zeros(num_envs, dtype=torch.bool, device=device)

    def sample(self, is_first: torch.Tensor | None = None) -> torch.Tensor:
        """The next draw [num_envs, dim]; envs where ``is_first`` [num_envs] is true start a fresh stream."""
        xi = torch.randn_like(self._eps)
        fresh = ~self._started if is_first is None else (~self._started | is_first.to(self._eps.device).bool())
        carried = self.rho * self._eps + math.sqrt(1.0 - self.rho * self.rho) * xi
        self._eps = torch.where(fresh.unsqueeze(-1), xi, carried)
        self._started.fill_(True)
        return self._eps.clone()


def noise_levels(num_envs: int, largest: float, spread: bool, offset: int = 0, total: int | None = None) -> torch.Tensor:
    """The collection noise std of each env [num_envs]: ``largest`` for all, or with ``spread`` a population
    of levels evenly from 0 to ``largest`` over the ``total`` envs of the run (Ape-X's per-actor exploration
    levels), of which these are the envs ``offset .. offset + num_envs - 1`` (a rank's share)."""
    total = num_envs if total is None else total
    if not spread:
        return torch.full((num_envs,), float(largest))
    ids = torch.arange(offset, offset + num_envs, dtype=torch.float32)
    return largest * ids / max(total - 1, 1)
