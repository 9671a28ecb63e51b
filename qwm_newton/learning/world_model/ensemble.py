"""The disagreement ensemble: K one-step observation predictors beside the world model.

Member k maps the detached model feature feat_t and the action a_t to a prediction of symlog(o_{t+1}); all
members see the same replayed transitions and differ only by their random initialisation (Plan2Explore's
disagreement heads, Sekar et al. 2020). Where the replay covers (s_t, a_t) they agree; away from it their
predictions spread. The spread

    var_t = mean over observation channels of the variance over members of the K predictions

is the model's epistemic uncertainty about that transition. It is reported in units of its running level on
the replayed transitions (an EMA, :attr:`~qwm_newton.learning.world_model.config.EnsembleConfig.level_decay`),
so u_t = var_t / level is ~1 on the data and grows off it. Imagination subtracts lambda * max(0, u_t - 1)
from the predicted reward when :attr:`~qwm_newton.learning.world_model.config.BehaviorConfig.disagreement_penalty`
is lambda > 0, as MOPO (Yu et al. 2020) and the offline Robotic World Model (RWM-O) penalise model
uncertainty, so an actor cannot earn reward where the model was never fitted.

The members are evaluated as one batched matrix product per layer ([K, N, in] @ [K, in, out]), with the
paper's Linear -> LayerNorm -> SiLU blocks (the LayerNorm without affine parameters).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from qwm_newton.learning.world_model.config import EnsembleConfig
from qwm_newton.learning.world_model.distributions import symlog


class DisagreementEnsemble(nn.Module):
    """K MLPs [feat_t, a_t] -> symlog(o_{t+1}), trained by :meth:`fit`, read by :meth:`disagreement`."""

    def __init__(self, config: EnsembleConfig, feat_dim: int, action_dim: int, obs_dim: int):
        super().__init__()
        self.size = config.size
        self.level_decay = config.level_decay
        widths = [feat_dim + action_dim] + [config.units] * config.layers + [obs_dim]
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        for fan_in, fan_out in zip(widths[:-1], widths[1:], strict=True):
            bound = 1.0 / math.sqrt(fan_in)  # nn.Linear's initialisation, drawn independently per member
            self.weights.append(nn.Parameter(torch.empty(config.size, fan_in, fan_out).uniform_(-bound, bound)))
            self.biases.append(nn.Parameter(torch.empty(config.size, 1, fan_out).uniform_(-bound, bound)))
        self.register_buffer("level", torch.ones(()))
        """EMA of :meth:`variance` on the replayed transitions (1 until the first :meth:`update_level`)."""
        self.register_buffer("level_updates", torch.zeros((), dtype=torch.long))
        """Number of :meth:`update_level` calls (the first sets the level outright)."""

    def forward(self, feat: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """Every member's prediction of symlog(o_{t+1}) [K, ..., obs_dim] from feat_t [..., F] and a_t [..., A]
        (gradients flow into the inputs: with ``actor_gradient="dynamics"`` the penalty's gradient reaches the
        actor; :meth:`fit` detaches them)."""
        x = torch.cat([feat, action], -1)
        lead = x.shape[:-1]
        x = x.reshape(1, -1, x.shape[-1]).float().expand(self.size, -1, -1)
        last = len(self.weights) - 1
        for i, (weight, bias) in enumerate(zip(self.weights, self.biases, strict=True)):
            x = torch.baddbmm(bias, x, weight)
            if i < last:
                x = F.silu(F.layer_norm(x, x.shape[-1:]))
        return x.reshape(self.size, *lead, x.shape[-1])

    def fit(
        self, feat: torch.Tensor, action: torch.Tensor, next_obs: torch.Tensor, weight: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """From one pass of the members over feat_t, a_t [..., *] (detached): their scalar symlog-MSE against
        o_{t+1} [..., obs_dim] (summed over channels, averaged over members and the transitions with ``weight``
        [...] 1), and their mean :meth:`variance` over those transitions (detached), the replay level of
        :meth:`update_level`."""
        predictions = self(feat.detach(), action.detach())
        weight = weight.float()
        count = weight.sum().clamp_min(1.0)
        error = (predictions - symlog(next_obs.float())).pow(2).sum(-1).mean(0)
        spread = self._spread(predictions.detach())
        return (error * weight).sum() / count, (spread * weight).sum() / count

    @staticmethod
    def _spread(predictions: torch.Tensor) -> torch.Tensor:
        """The variance over members [K, ...] of ``predictions`` [K, ..., obs_dim], averaged over channels."""
        return predictions.var(0, unbiased=False).mean(-1)

    def variance(self, feat: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """The spread of the members [...]: the variance over members, averaged over observation channels."""
        return self._spread(self(feat, action))

    def disagreement(self, feat: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """u_t = :meth:`variance` / :attr:`level` [...]: ~1 on the replayed data, larger off it."""
        return self.variance(feat, action) / self.level.clamp_min(1e-12)

    @torch.no_grad()
    def update_level(self, replay_variance: torch.Tensor) -> None:
        """Fold the mean :meth:`variance` of a replayed batch (a scalar tensor) into :attr:`level`."""
        value = replay_variance.detach().float().to(self.level.device)
        if not torch.isfinite(value):
            return
        first = self.level_updates == 0
        self.level.copy_(torch.where(first, value, self.level_decay * self.level + (1.0 - self.level_decay) * value))
        self.level_updates += 1
