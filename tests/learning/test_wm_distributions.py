"""Symlog, two-hot bins, unimix categoricals and the actor's bounded Gaussian."""

from __future__ import annotations

import math

import pytest
import torch

from qwm_newton.learning.world_model.distributions import TwoHot, UnimixCategorical, bounded_gaussian, symexp, symlog


def test_symlog_values_and_inverse():
    x = torch.tensor([-150.0, -3.7, -1.0, 0.0, 1.0, math.e - 1.0, 1e4])
    y = symlog(x)
    assert y[3] == 0.0
    assert y[5] == pytest.approx(1.0)
    assert torch.allclose(symlog(-x), -y)
    assert torch.allclose(symexp(y), x, rtol=1e-6)


def test_two_hot_bins_are_uniform_in_symlog_space():
    two_hot = TwoHot()
    assert two_hot.bins.shape == (255,)
    assert two_hot.bins[0] == -20.0 and two_hot.bins[-1] == 20.0
    assert torch.allclose(two_hot.bins.diff(), torch.full((254,), 40.0 / 254), atol=1e-5)
    assert two_hot.bins[127].abs() < 1e-6


@pytest.mark.parametrize("value", [0.0, 1.0, -3.7, 150.0])
def test_two_hot_round_trip(value: float):
    two_hot = TwoHot()
    target = torch.tensor([value])
    weights = two_hot.encode(target)
    assert weights.shape == (1, 255) and weights.dtype == torch.float32
    assert weights.sum().item() == pytest.approx(1.0)
    nonzero = weights[0].nonzero().flatten()
    assert 1 <= nonzero.numel() <= 2
    if nonzero.numel() == 2:
        assert nonzero[1] - nonzero[0] == 1
    assert (weights[0] * two_hot.bins).sum().item() == pytest.approx(symlog(target).item(), abs=1e-6)
    decoded = two_hot.decode(torch.log(weights))
    assert decoded.item() == pytest.approx(value, rel=1e-5, abs=1e-6)


def test_two_hot_clamps_beyond_outer_bins():
    two_hot = TwoHot()
    decoded = two_hot.decode(torch.log(two_hot.encode(torch.tensor([1e12, -1e12]))))
    assert torch.allclose(decoded, symexp(torch.tensor([20.0, -20.0])), rtol=1e-5)


def test_two_hot_loss_is_cross_entropy_and_minimal_at_target():
    two_hot = TwoHot()
    target = torch.tensor([2.5, -40.0])
    weights = two_hot.encode(target)
    own = two_hot.loss(torch.log(weights.clamp_min(1e-30)), target)
    entropy = -(weights * torch.log(weights.clamp_min(1e-30))).sum(-1)
    assert torch.allclose(own, entropy, atol=1e-5)
    zero_logits = torch.zeros(2, 255)
    assert torch.allclose(two_hot.loss(zero_logits, target), torch.full((2,), math.log(255)), atol=1e-5)
    assert (two_hot.loss(zero_logits, target) > own).all()
    assert torch.allclose(two_hot.log_prob(zero_logits, target), -two_hot.loss(zero_logits, target))


def test_two_hot_regression_converges():
    torch.manual_seed(0)
    two_hot = TwoHot()
    logits = torch.zeros(3, 255, requires_grad=True)
    target = torch.tensor([0.3, -12.0, 500.0])
    optimizer = torch.optim.Adam([logits], lr=0.5)
    for _ in range(200):
        optimizer.zero_grad()
        two_hot.loss(logits, target).sum().backward()
        optimizer.step()
    assert torch.allclose(two_hot.decode(logits), target, rtol=0.05)


def test_unimix_categorical_probabilities_sampling_and_kl():
    torch.manual_seed(0)
    logits = torch.randn(5, 4, 8) * 10
    dist = UnimixCategorical(logits, unimix=0.01)
    assert dist.probs.min() >= 0.01 / 8 - 1e-7
    assert torch.allclose(dist.probs.sum(-1), torch.ones(5, 4))
    sample = dist.sample()
    assert sample.shape == (5, 4, 8)
    assert torch.equal(sample.detach().sum(-1), torch.ones(5, 4))
    assert set(sample.detach().unique().tolist()) <= {0.0, 1.0}
    assert torch.equal(dist.mode().detach().argmax(-1), dist.probs.argmax(-1))
    assert torch.allclose(dist.kl(dist), torch.zeros(5), atol=1e-6)
    other = UnimixCategorical(torch.randn(5, 4, 8))
    assert (dist.kl(other) > 0).all()
    uniform = UnimixCategorical(torch.zeros(2, 4, 8))
    assert torch.allclose(uniform.entropy(), torch.full((2,), 4 * math.log(8)))


def test_unimix_sample_frequencies_match_the_probabilities():
    """200,000 draws of one variable of 4 classes (probabilities 0.55/0.3/0.1/0.05 after unimix):
    each class's frequency within 4 standard errors of its probability."""
    torch.manual_seed(0)
    target = torch.tensor([0.55, 0.3, 0.1, 0.05])
    unimix = 0.01
    logits = torch.log((target - unimix / 4) / (1 - unimix))  # the unimix mixture gives back `target`
    dist = UnimixCategorical(logits.expand(200_000, 1, 4), unimix=unimix)
    assert torch.allclose(dist.probs[0, 0], target, atol=1e-6)
    freq = dist.sample().detach().mean((0, 1))
    stderr = (target * (1 - target) / 200_000).sqrt()
    assert ((freq - target).abs() < 4 * stderr).all(), (freq, target)


def test_unimix_sample_has_straight_through_gradient():
    torch.manual_seed(0)
    logits = torch.randn(3, 4, 6, requires_grad=True)
    coefficients = torch.randn(3, 4, 6)
    (grad_sample,) = torch.autograd.grad((UnimixCategorical(logits).sample() * coefficients).sum(), logits)
    (grad_probs,) = torch.autograd.grad((UnimixCategorical(logits).probs * coefficients).sum(), logits)
    assert torch.allclose(grad_sample, grad_probs)
    assert grad_sample.abs().sum() > 0


def test_bounded_gaussian_std_bounds_and_log_prob():
    mean = torch.zeros(4, 12)
    raw = torch.tensor([-100.0, 0.0, 1.0, 100.0]).unsqueeze(1).expand(4, 12)
    dist = bounded_gaussian(mean, raw, 0.1, 2.0)
    std = dist.base_dist.scale[:, 0]
    assert std[0].item() == pytest.approx(0.1)
    assert std[1].item() == pytest.approx(math.log(2.0) + 0.1)
    assert std[2].item() == pytest.approx(math.log1p(math.e) + 0.1)
    assert std[3].item() == pytest.approx(2.0)
    action = torch.full((4, 12), 0.5)
    expected = torch.distributions.Normal(mean, std.unsqueeze(1).expand(4, 12)).log_prob(action).sum(-1)
    assert dist.log_prob(action).shape == (4,)
    assert torch.allclose(dist.log_prob(action), expected)
    assert torch.equal(dist.mean, mean)
    assert dist.rsample().shape == (4, 12)
