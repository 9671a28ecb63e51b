"""Distributions of the world model: symlog transforms, two-hot bins, latent categoricals, actor Gaussian."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn
from torch.distributions import Independent, Normal


def symlog(x: torch.Tensor) -> torch.Tensor:
    """sign(x) * log(1 + |x|): compresses large magnitudes, identity-like near zero."""
    return torch.sign(x) * torch.log1p(torch.abs(x))


def symexp(x: torch.Tensor) -> torch.Tensor:
    """Inverse of :func:`symlog`: sign(x) * (exp(|x|) - 1)."""
    return torch.sign(x) * torch.expm1(torch.abs(x))


class TwoHot(nn.Module):
    """Discrete regression of a scalar on bins spaced uniformly in symlog space (DreamerV3).

    A target y is encoded as symlog(y) spread over its two neighbouring bins, with weights
    that interpolate linearly, so the expectation of the encoding is exactly symlog(y).
    A network predicts logits over the bins; its prediction is symexp of the expected bin.
    Values beyond the outer bins are clamped to them.
    """

    bins: torch.Tensor

    def __init__(self, num_bins: int = 255, low: float = -20.0, high: float = 20.0):
        super().__init__()
        if num_bins < 2 or low >= high:
            raise ValueError("TwoHot needs at least two bins and low < high")
        self.num_bins = num_bins
        self.low = low
        self.high = high
        self.register_buffer("bins", torch.linspace(low, high, num_bins), persistent=False)

    def encode(self, value: torch.Tensor) -> torch.Tensor:
        """Two-hot weights [..., num_bins] of scalars ``value`` [...]; rows sum to one."""
        x = symlog(value.float()).clamp(self.low, self.high)
        step = (self.high - self.low) / (self.num_bins - 1)
        below = torch.floor((x - self.low) / step).long().clamp(0, self.num_bins - 2)
        weight_above = ((x - self.bins[below]) / step).clamp(0.0, 1.0)
        weights = torch.zeros(*x.shape, self.num_bins, device=x.device, dtype=torch.float32)
        weights.scatter_(-1, below.unsqueeze(-1), (1.0 - weight_above).unsqueeze(-1))
        weights.scatter_add_(-1, (below + 1).unsqueeze(-1), weight_above.unsqueeze(-1))
        return weights

    def decode(self, logits: torch.Tensor) -> torch.Tensor:
        """Predicted scalar [...] of ``logits`` [..., num_bins]: symexp of the expected bin."""
        probs = torch.softmax(logits.float(), dim=-1)
        return symexp((probs * self.bins).sum(-1))

    def log_prob(self, logits: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        """Log-likelihood [...] of the two-hot encoding of ``target`` under ``logits``."""
        return (self.encode(target) * torch.log_softmax(logits.float(), dim=-1)).sum(-1)

    def loss(self, logits: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        """Cross-entropy [...] between the two-hot encoding of ``target`` and ``logits``."""
        return -self.log_prob(logits, target)


def _one_hot_like(probs: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """One-hot of ``index`` [...] in the shape and dtype of ``probs`` [..., classes]. ``F.one_hot``
    checks the index range on the host (a device sync on CUDA); a scatter does not need to."""
    return torch.zeros_like(probs).scatter_(-1, index.unsqueeze(-1), 1.0)


class UnimixCategorical:
    """Independent one-hot categoricals mixed with 1% uniform, sampled with straight-through gradients.

    ``logits`` has shape [..., stoch, classes]. The mixture keeps every class probability at
    least unimix / classes, which bounds the KL terms and stops latents from collapsing.
    """

    def __init__(self, logits: torch.Tensor, unimix: float = 0.01):
        probs = torch.softmax(logits.float(), dim=-1)
        if unimix > 0.0:
            probs = (1.0 - unimix) * probs + unimix / probs.shape[-1]
        self.probs = probs
        self._log_probs: torch.Tensor | None = None

    @property
    def log_probs(self) -> torch.Tensor:
        """log(probs), computed on first use (sampling alone does not need it)."""
        if self._log_probs is None:
            self._log_probs = torch.log(self.probs)
        return self._log_probs

    def sample(self) -> torch.Tensor:
        """One-hot sample [..., stoch, classes] whose gradient is that of the probabilities.

        The class is ``argmax(p / E)`` with ``E ~ Exp(1)`` per class (the exponential race, i.e. the
        Gumbel-max trick ``argmax(log p + Gumbel)``; JAX's ``random.categorical``, which DreamerV3
        uses, samples the same way). ``torch.multinomial`` draws from the same law but checks its
        input on the host, a device sync per call on CUDA (pytorch/pytorch#108968): 80 per update
        of the paper preset, and one that no CUDA graph can hold.
        """
        probs = self.probs.detach()
        return _one_hot_like(probs, (probs / torch.empty_like(probs).exponential_()).argmax(-1)) + (self.probs - probs)

    def mode(self) -> torch.Tensor:
        """One-hot argmax [..., stoch, classes] with straight-through gradients."""
        probs = self.probs.detach()
        return _one_hot_like(probs, probs.argmax(-1)) + (self.probs - probs)

    def entropy(self) -> torch.Tensor:
        """Entropy [...] summed over the latent variables."""
        return -(self.probs * self.log_probs).sum((-2, -1))

    def kl(self, other: UnimixCategorical) -> torch.Tensor:
        """KL[self || other] [...] summed over the latent variables."""
        return (self.probs * (self.log_probs - other.log_probs)).sum((-2, -1))

    def detach(self) -> UnimixCategorical:
        """The same distribution with no gradient (for KL balancing)."""
        copy = object.__new__(UnimixCategorical)
        copy.probs = self.probs.detach()
        copy._log_probs = self.log_probs.detach()
        return copy


def bounded_gaussian(
    mean: torch.Tensor, raw_std: torch.Tensor, min_std: float = 0.1, max_std: float = 2.0
) -> Independent:
    """Diagonal Gaussian over the last dimension with std = clamp(softplus(raw) + min_std, min_std, max_std).

    This is the paper's actor output. ``log_prob`` and ``entropy`` sum over the action
    dimensions; ``rsample`` is reparameterised; ``mean`` is the deterministic action.
    """
    std = (F.softplus(raw_std.float()) + min_std).clamp(min_std, max_std)
    return Independent(Normal(mean.float(), std, validate_args=False), 1, validate_args=False)
