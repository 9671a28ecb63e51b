"""The torch tracking terms of imagination equal the env's own (its Warp reward kernels), robot by robot."""

from __future__ import annotations

import pytest
import torch

from qwm_newton.learning.world_model.tracking import TrackingTerms


@pytest.mark.parametrize("reweighted", [(), ("unitree_small_flat.track_lin_vel_xy_exp=3", "spot_flat.base_angular_velocity=1")])
def test_tracking_terms_equal_the_envs_reward_terms_for_both_families(reweighted):
    """Go1 and A1 (standard family) and Spot (its own kernels, the ramped linear term) in one env, random actions, no
    observation noise: the terms computed from each step's observation equal the env's weighted tracking columns, with
    the paper's weights and with tracking weights replaced (``--reward-weight``) in the env and the terms alike."""
    from qwm_newton.sim.env import EnvConfig, HeteroLocomotionEnv
    from qwm_newton.sim.reward_config import TERM_NAMES, parse_reward_overrides, tracking_terms

    robots = ("go1", "spot", "a1")
    overrides = parse_reward_overrides(reweighted)
    env = HeteroLocomotionEnv(
        EnvConfig(robots=robots, num_envs=6, seed=4, observation_noise=False, randomize=False, reward_overrides=overrides)
    )
    # commands above Spot's 1 m/s ramp speed in some envs, so the ramp is exercised
    env.set_commands([[1.6, 0.4, 0.5], [1.5, -0.6, -0.8], [0.3, 0.2, 0.1], [-0.5, 0.0, 1.0], [0.9, 0.9, 0.0], [0.0, -1.0, -0.3]])
    terms = TrackingTerms.of(env.robot_ids, env.control_dt, overrides=overrides)
    assert float(terms.lin_weight[env.robot_ids.index("go1")]) == (3.0 if reweighted else 1.5)
    generator = torch.Generator().manual_seed(0)
    checked = 0
    for _ in range(12):
        obs, reward, dones, extras = env.step(0.5 * torch.randn(env.num_envs, env.num_actions, generator=generator))
        alive = ~dones.bool()
        expected = torch.zeros(env.num_envs)
        for e in range(env.num_envs):
            lin_name, yaw_name = tracking_terms(env.robot_ids[int(env.robot_index[e])])
            expected[e] = env.terms_t[e, TERM_NAMES.index(lin_name)] + env.terms_t[e, TERM_NAMES.index(yaw_name)]
        mine = terms.reward(obs["policy"], env.robot_index)
        assert torch.allclose(mine[alive], expected[alive], rtol=1e-4, atol=1e-6)
        # the env reports the same share of its reward, for every env (the replay stores it)
        assert torch.allclose(extras["tracking_reward"], expected, atol=1e-7)
        assert bool((extras["tracking_reward"] > 0.0).all()) and not torch.allclose(extras["tracking_reward"], reward)
        # and each term over its weight x dt: the unweighted kernel, 1 at perfect tracking (the per-step log)
        kernels = torch.stack(terms.kernels(obs["policy"], env.robot_index), -1)
        assert torch.allclose(extras["tracking_fraction"][alive], kernels[alive], rtol=1e-4, atol=1e-6)
        standard = ~terms.spot[env.robot_index]
        assert bool((extras["tracking_fraction"][standard] > 0.0).all() & (extras["tracking_fraction"][standard] <= 1.0).all())
        checked += int(alive.sum())
    assert checked > 50
    spot = [e for e in range(env.num_envs) if env.robot_ids[int(env.robot_index[e])] == "spot"]
    assert spot and bool(terms.spot[env.robot_index[spot[0]]])


def test_tracking_kernels_are_one_at_perfect_tracking_and_fall_with_the_error():
    terms = TrackingTerms.of(("go1", "spot"), 0.02)
    obs = torch.zeros(2, 48)
    command = torch.tensor([[0.5, 0.0, 0.2], [0.5, 0.0, 0.2]])
    obs[:, 0:2], obs[:, 5] = command[:, :2], command[:, 2]
    linear, yaw = terms.kernels(obs, torch.tensor([0, 1]), command)
    assert torch.allclose(linear, torch.ones(2)) and torch.allclose(yaw, torch.ones(2))
    obs[:, 0] += 0.5  # 0.5 m/s off: standard exp(-0.25 / 0.25), Spot exp(-0.5 / 1)
    linear, _ = terms.kernels(obs, torch.tensor([0, 1]), command)
    assert linear.tolist() == pytest.approx([torch.e**-1.0, torch.e**-0.5], rel=1e-6)
    # Go1's weights 1.5 and 0.75, times dt
    assert float(terms.reward(obs, torch.tensor([0, 1]), command)[0]) == pytest.approx((1.5 * torch.e**-1.0 + 0.75) * 0.02, rel=1e-6)
