"""Network building blocks: the Linear->LayerNorm->SiLU MLP, the dual-tower encoder and the heads.

Every head reads the model state feature feat_t = [h_t, flatten(z_t)].
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn
from torch.distributions import Independent

from qwm_newton.learning.world_model.config import BehaviorConfig, EncoderConfig
from qwm_newton.learning.world_model.distributions import TwoHot, bounded_gaussian, symexp, symlog


def mlp(in_dim: int, units: int, layers: int) -> nn.Sequential:
    """``layers`` blocks of Linear -> LayerNorm -> SiLU, the paper's dense layer; output width ``units``."""
    blocks: list[nn.Module] = []
    width = in_dim
    for _ in range(layers):
        blocks += [nn.Linear(width, units), nn.LayerNorm(units), nn.SiLU()]
        width = units
    return nn.Sequential(*blocks)


def _scaled_output(in_dim: int, out_dim: int, scale: float) -> nn.Linear:
    """An output layer whose initial weights are scaled by ``scale`` and biases zeroed (0 gives zero output)."""
    layer = nn.Linear(in_dim, out_dim)
    with torch.no_grad():
        layer.weight.mul_(scale)
        layer.bias.zero_()
    return layer


class DualTowerEncoder(nn.Module):
    """e_t = fusion([proprio_tower(o_t), morph_tower(mu)]) (paper appendix, "Dual-Pathway Encoder").

    With ``use_mu=False`` (ablations "w/o encoder conditioning" and "w/o PME") the morphology
    tower is absent, mu is ignored and the fusion layer reads the proprio tower alone, so
    the embedding keeps its width and depth.
    """

    def __init__(self, config: EncoderConfig, obs_dim: int, mu_dim: int, use_mu: bool):
        super().__init__()
        self.symlog_obs = config.symlog_obs
        self.use_mu = use_mu
        self.proprio_tower = mlp(obs_dim, config.proprio_units, config.proprio_layers)
        self.morph_tower = mlp(mu_dim, config.morph_units, config.morph_layers) if use_mu else None
        fused_in = config.proprio_units + (config.morph_units if use_mu else 0)
        self.fusion = mlp(fused_in, config.fusion_units, 1)
        self.out_dim = config.fusion_units

    def forward(self, obs: torch.Tensor, mu: torch.Tensor | None) -> torch.Tensor:
        """Embedding [..., fusion_units] of ``obs`` [..., obs_dim] and ``mu`` [..., mu_dim]."""
        x_dyn = self.proprio_tower(symlog(obs) if self.symlog_obs else obs)
        if self.morph_tower is None:
            return self.fusion(x_dyn)
        if mu is None:
            raise ValueError("this encoder is conditioned on mu; pass the morphology vector")
        x_stat = self.morph_tower(mu.expand(*x_dyn.shape[:-1], mu.shape[-1]))
        return self.fusion(torch.cat([x_dyn, x_stat], dim=-1))


class ObservationDecoder(nn.Module):
    """Predicts symlog(o_t) from feat_t; trained with the symlog MSE summed over observation dims."""

    def __init__(self, feat_dim: int, obs_dim: int, units: int, layers: int):
        super().__init__()
        self.body = mlp(feat_dim, units, layers)
        self.out = nn.Linear(units, obs_dim)

    def forward(self, feat: torch.Tensor) -> torch.Tensor:
        """Prediction of symlog(obs), [..., obs_dim]."""
        return self.out(self.body(feat))

    def predict(self, feat: torch.Tensor) -> torch.Tensor:
        """Predicted observation in its original units, [..., obs_dim]."""
        return symexp(self(feat).float())

    def loss(self, feat: torch.Tensor, obs: torch.Tensor) -> torch.Tensor:
        """Symlog squared error [...] summed over observation dims."""
        return (self(feat).float() - symlog(obs.float())).pow(2).sum(-1)


class _ScalarHead(nn.Module):
    """A head predicting one scalar per state through a raw output (two-hot logits or a symlog value);
    subclasses define ``forward`` (feat -> raw), ``decode(raw)`` (the prediction) and
    ``raw_loss(raw, target)`` (the per-element loss)."""

    def mean(self, feat: torch.Tensor) -> torch.Tensor:
        """Predicted scalar [...]."""
        return self.decode(self(feat))

    def loss(self, feat: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        """Loss [...] towards ``target`` [...]."""
        return self.raw_loss(self(feat), target)

    def fit(self, feat: torch.Tensor, target: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The loss [...] towards ``target`` and the detached prediction [...] from one forward pass."""
        raw = self(feat)
        return self.raw_loss(raw, target), self.decode(raw.detach())


class TwoHotHead(_ScalarHead):
    """MLP -> logits over symlog two-hot bins: the reward head and the critic (DreamerV3).

    The output layer starts at zero, so the initial prediction is exactly 0 (DreamerV3).
    """

    def __init__(self, feat_dim: int, units: int, layers: int, two_hot: TwoHot):
        super().__init__()
        self.body = mlp(feat_dim, units, layers)
        self.out = _scaled_output(units, two_hot.num_bins, 0.0)
        self.two_hot = two_hot

    def forward(self, feat: torch.Tensor) -> torch.Tensor:
        """Logits [..., num_bins]."""
        return self.out(self.body(feat))

    def decode(self, raw: torch.Tensor) -> torch.Tensor:
        """The expected value [...] of logits ``raw`` [..., num_bins]."""
        return self.two_hot.decode(raw)

    def raw_loss(self, raw: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        """Two-hot cross-entropy [...] between logits ``raw`` and ``target``."""
        return self.two_hot.loss(raw, target)


class SymlogMSEHead(_ScalarHead):
    """MLP -> one scalar in symlog space, trained with the squared error to symlog(target) (DreamerV3's
    ``symlog_mse`` output, the regression head of its first version); the same interface as
    :class:`TwoHotHead`. The output layer starts at zero."""

    def __init__(self, feat_dim: int, units: int, layers: int):
        super().__init__()
        self.body = mlp(feat_dim, units, layers)
        self.out = _scaled_output(units, 1, 0.0)

    def forward(self, feat: torch.Tensor) -> torch.Tensor:
        """Prediction of symlog(target) [...]."""
        return self.out(self.body(feat)).squeeze(-1)

    def decode(self, raw: torch.Tensor) -> torch.Tensor:
        """symexp of the symlog prediction ``raw`` [...]."""
        return symexp(raw.float())

    def raw_loss(self, raw: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        """Squared error [...] in symlog space."""
        return (raw.float() - symlog(target.float())).pow(2)


def scalar_head(kind: str, feat_dim: int, units: int, layers: int, two_hot: TwoHot) -> TwoHotHead | SymlogMSEHead:
    """A ``two_hot`` or ``symlog_mse`` head (the reward head's and the critic's choice)."""
    if kind == "two_hot":
        return TwoHotHead(feat_dim, units, layers, two_hot)
    return SymlogMSEHead(feat_dim, units, layers)


class ContinuationHead(nn.Module):
    """MLP -> one logit of the Bernoulli probability that the episode continues after this state."""

    def __init__(self, feat_dim: int, units: int, layers: int):
        super().__init__()
        self.body = mlp(feat_dim, units, layers)
        self.out = nn.Linear(units, 1)

    def forward(self, feat: torch.Tensor) -> torch.Tensor:
        """Logit [...] of p(continue)."""
        return self.out(self.body(feat)).squeeze(-1)

    def prob(self, feat: torch.Tensor) -> torch.Tensor:
        """p(continue) [...]."""
        return torch.sigmoid(self(feat).float())

    def mode(self, feat: torch.Tensor) -> torch.Tensor:
        """1.0 where p(continue) > 0.5 else 0.0, [...] (used in imagination, as in DreamerV3)."""
        return (self(feat).float() > 0.0).float()

    def fit(self, feat: torch.Tensor, cont: torch.Tensor, terminal_weight: float = 1.0) -> tuple[torch.Tensor, torch.Tensor]:
        """Bernoulli negative log-likelihood [...] of the 0/1 targets ``cont``, times ``terminal_weight`` where the
        target is 0 (a terminal step), and the detached logits [...] from one forward pass."""
        logit = self(feat).float()
        nll = F.binary_cross_entropy_with_logits(logit, cont.float(), reduction="none")
        if terminal_weight != 1.0:
            nll = nll * torch.where(cont > 0.5, 1.0, terminal_weight)
        return nll, logit.detach()


class GaussianActor(nn.Module):
    """pi(a | feat): MLP -> mean and raw std -> bounded Gaussian (paper appendix, "Actor & Critic").

    The two output layers start at 1% of their default scale, so the initial policy has a
    near-zero mean and std = softplus(0) + min_std for every action.
    """

    def __init__(self, feat_dim: int, action_dim: int, config: BehaviorConfig):
        super().__init__()
        self.min_std = config.min_std
        self.max_std = config.max_std
        self.body = mlp(feat_dim, config.actor_units, config.actor_layers)
        self.mean = _scaled_output(config.actor_units, action_dim, 0.01)
        self.raw_std = _scaled_output(config.actor_units, action_dim, 0.01)

    def forward(self, feat: torch.Tensor) -> Independent:
        """Action distribution over [..., action_dim]."""
        x = self.body(feat)
        return bounded_gaussian(self.mean(x), self.raw_std(x), self.min_std, self.max_std)
