"""Exploration noise: the AR(1) stream's marginal, correlation and restarts; the per-env noise levels."""

import math

import pytest
import torch

from qwm_newton.learning.exploration import CorrelatedNoise, noise_levels


def _stream(rho: float, steps: int = 4000, envs: int = 64) -> torch.Tensor:
    torch.manual_seed(0)
    noise = CorrelatedNoise(envs, 3, rho)
    return torch.stack([noise.sample() for _ in range(steps)])  # [T, N, D]


@pytest.mark.parametrize("rho", [0.0, 0.5, 0.9])
def test_marginal_is_standard_normal_and_lag_one_correlation_is_rho(rho):
    eps = _stream(rho)
    assert float(eps.mean()) == pytest.approx(0.0, abs=0.03)
    assert float(eps.std()) == pytest.approx(1.0, abs=0.03)
    lag1 = float((eps[1:] * eps[:-1]).mean() / (eps * eps).mean())
    assert lag1 == pytest.approx(rho, abs=0.02)
    # an AR(1): the lag-k correlation is rho^k
    lag5 = float((eps[5:] * eps[:-5]).mean() / (eps * eps).mean())
    assert lag5 == pytest.approx(rho**5, abs=0.02)


def test_an_episode_start_restarts_only_that_envs_stream():
    torch.manual_seed(1)
    noise = CorrelatedNoise(2, 1000, 0.99)
    first = noise.sample()
    second = noise.sample(torch.tensor([True, False]))
    # env 1 carried on (correlation 0.99), env 0 drew afresh (uncorrelated with its last draw)
    carried = float(torch.corrcoef(torch.stack([first[1], second[1]]))[0, 1])
    fresh = float(torch.corrcoef(torch.stack([first[0], second[0]]))[0, 1])
    assert carried > 0.97 and abs(fresh) < 0.15
    assert float(second[0].std()) == pytest.approx(1.0, abs=0.1)


def test_correlation_outside_the_unit_interval_is_refused():
    for rho in (-0.1, 1.0, math.nan):
        with pytest.raises(ValueError, match="must lie in"):
            CorrelatedNoise(1, 1, rho)


def test_noise_levels_spread_evenly_over_the_runs_envs():
    assert noise_levels(4, 0.5, spread=False).tolist() == [0.5] * 4
    assert noise_levels(5, 1.0, spread=True).tolist() == pytest.approx([0.0, 0.25, 0.5, 0.75, 1.0])
    # a rank's share of 10 envs gets its slice of the whole run's levels
    whole = noise_levels(10, 0.9, spread=True)
    assert noise_levels(3, 0.9, spread=True, offset=4, total=10).tolist() == pytest.approx(whole[4:7].tolist())
