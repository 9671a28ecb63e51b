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


def test_trot_noise_swings_the_diagonal_pairs_together_at_the_drawn_cadence():
    """FL/RR in phase, FR/RL half a cycle behind them, each knee a quarter cycle ahead of its hip (forward) or behind
    it (backward), the left legs at (1 + d) and the right at (1 - d) of the amplitude, no abduction; the cadence lies
    in the range, both directions and turns occur, and an episode start draws them anew."""
    from qwm_newton.learning.exploration import TROT_TURN, TrotNoise

    dt, steps = 0.02, 500
    amplitude = torch.tensor([0.0, 1.0, 2.5])
    trot = TrotNoise(amplitude, dt, (2.0, 3.0), torch.Generator().manual_seed(0))
    waves = torch.stack([trot.sample() for _ in range(steps)])  # [T, 3, 12]
    assert float(waves[:, 0].abs().max()) == 0.0  # amplitude 0: the actor alone
    assert float(waves[:, :, 0::3].abs().max()) == 0.0  # the abduction joints do not oscillate
    for env, a in ((1, 1.0), (2, 2.5)):
        d, s = float(trot.turn[env]), float(trot.direction[env])
        assert abs(d) <= TROT_TURN and s in (-1.0, 1.0)
        w = waves[:, env] / a
        w[:, 0:3] /= 1 + d  # FL
        w[:, 6:9] /= 1 + d  # RL
        w[:, 3:6] /= 1 - d  # FR
        w[:, 9:12] /= 1 - d  # RR
        assert float(w.abs().max()) == pytest.approx(1.0, abs=1e-3)
        fl_hip, fr_hip, rl_hip, rr_hip = w[:, 1], w[:, 4], w[:, 7], w[:, 10]
        assert torch.allclose(fl_hip, rr_hip, atol=1e-5) and torch.allclose(fr_hip, rl_hip, atol=1e-5)
        assert torch.allclose(fl_hip, -fr_hip, atol=1e-5)  # half a cycle apart
        crossings = int(((fl_hip[:-1] < 0) & (fl_hip[1:] >= 0)).sum())
        assert 2.0 - 0.25 <= crossings / (steps * dt) <= 3.0 + 0.25
        assert abs(float((w[:, 1] * w[:, 2]).mean())) < 0.05  # a quarter cycle apart: uncorrelated over cycles
        assert float((w[:, 1] * w[:, 1]).mean()) == pytest.approx(0.5, abs=0.05)  # sin^2 averages one half
        quarter = round(0.5 * math.pi / float(trot._rate[env]))
        leads = float((w[quarter:, 1] - w[:-quarter, 2]).abs().mean())  # the hip now is the knee a quarter ago
        lags = float((w[:-quarter, 1] - w[quarter:, 2]).abs().mean())
        assert (leads < 0.25 < lags) if s > 0 else (lags < 0.25 < leads)
    many = TrotNoise(torch.ones(400), dt, (2.0, 3.0), torch.Generator().manual_seed(1))
    many.sample()
    assert 0.4 < float((many.direction > 0).float().mean()) < 0.6  # forward and backward trots
    assert float(many.turn.min()) < -0.8 * TROT_TURN and float(many.turn.max()) > 0.8 * TROT_TURN
    twin = TrotNoise(amplitude, dt, (2.0, 3.0), torch.Generator().manual_seed(0))
    for _ in range(steps):
        twin.sample()
    restarted = twin.sample(torch.tensor([False, True, False]))  # env 1 starts an episode, a new cadence and phase
    ongoing = trot.sample()
    assert torch.equal(restarted[2], ongoing[2]) and not torch.allclose(restarted[1], ongoing[1])
    assert float(twin._rate[1]) != float(trot._rate[1]) and 2.0 <= float(twin._rate[1]) / (2 * math.pi * dt) <= 3.0
    with pytest.raises(ValueError, match="trot frequencies"):
        TrotNoise(amplitude, dt, (0.0, 1.0))


def test_share_per_robot_spreads_the_chosen_envs_evenly_within_every_robot():
    from qwm_newton.learning.exploration import share_per_robot

    robot_index = torch.tensor([0, 1] * 8 + [2, 2, 2])  # interleaved, as the env assigns them, and one robot of 3 envs
    chosen = share_per_robot(robot_index, 0.25)
    # a stride of 4 over all envs would choose robot 0 only; per robot, every 4th of its own envs
    assert torch.equal(chosen[robot_index == 0], torch.tensor([False, False, False, True] * 2))
    assert torch.equal(chosen[robot_index == 1], torch.tensor([False, False, False, True] * 2))
    assert not chosen[robot_index == 2].any()  # floor(3 x 0.25) = 0
    assert share_per_robot(robot_index, 1.0).all() and not share_per_robot(robot_index, 0.0).any()
    assert int(share_per_robot(torch.zeros(10, dtype=torch.long), 0.5).sum()) == 5
    for bad in (-0.1, 1.5, float("nan")):
        with pytest.raises(ValueError, match="share"):
            share_per_robot(robot_index, bad)
