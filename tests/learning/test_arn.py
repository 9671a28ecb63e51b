"""Adaptive Reward Normaliser."""

from __future__ import annotations

import pytest
import torch

from qwm_newton.learning.arn import AdaptiveRewardNormalizer, sequence_returns


def test_sequence_returns_match_a_hand_computation():
    rewards = torch.tensor([[1.0, 2.0, 3.0, 4.0]])
    is_first = torch.tensor([[True, False, True, False]])
    returns = sequence_returns(rewards, is_first, discount=0.5)
    # episode 1: G_1 = 2, G_0 = 1 + 0.5 * 2; episode 2: G_3 = 4, G_2 = 3 + 0.5 * 4
    assert torch.allclose(returns, torch.tensor([[2.0, 2.0, 5.0, 4.0]]))


def test_first_update_sets_the_range_then_ema():
    arn = AdaptiveRewardNormalizer(num_robots=3, momentum=0.9)
    returns = torch.arange(101, dtype=torch.float32)
    arn.update(returns, torch.zeros(101, dtype=torch.long))
    assert arn.scale.tolist() == pytest.approx([90.0, 0.0, 0.0])
    arn.update(returns * 2, torch.zeros(101, dtype=torch.long))
    assert arn.scale[0].item() == pytest.approx(0.9 * 90.0 + 0.1 * 180.0)
    assert arn.count.tolist() == [2, 0, 0]
    rewards = torch.tensor([9.9, 9.9, 0.5])
    normalized = arn.normalize(rewards, torch.tensor([0, 1, 2]))
    # robots 1 and 2 have sigma_R = 0 < 1, so max(1, sigma_R) leaves their rewards unchanged
    assert normalized.tolist() == pytest.approx([9.9 / 99.0, 9.9, 0.5])


def test_two_robot_stream_with_rewards_100x_apart_gets_comparable_scales():
    generator = torch.Generator().manual_seed(0)
    arn = AdaptiveRewardNormalizer(num_robots=2, momentum=0.99)
    batch, steps = 16, 32
    robot_index = (torch.arange(batch) % 2).view(batch, 1).expand(batch, steps)
    factor = torch.where(robot_index == 0, 1.0, 100.0)
    raw_std, normalized_std = [], []
    for _ in range(50):
        rewards = (torch.randn(batch, steps, generator=generator) * 0.5 + 1.0) * factor
        is_first = torch.rand(batch, steps, generator=generator) < 0.05
        arn.update(sequence_returns(rewards, is_first, 0.997), robot_index)
        normalized = arn.normalize(rewards, robot_index)
        raw_std.append([rewards[robot_index == r].std().item() for r in (0, 1)])
        normalized_std.append([normalized[robot_index == r].std().item() for r in (0, 1)])
    raw_ratio = raw_std[-1][1] / raw_std[-1][0]
    normalized_ratio = normalized_std[-1][1] / normalized_std[-1][0]
    assert raw_ratio == pytest.approx(100.0, rel=0.2)
    assert 0.67 < normalized_ratio < 1.5
    assert 50.0 < arn.scale[1] / arn.scale[0] < 200.0


def test_state_dict_round_trip(tmp_path):
    arn = AdaptiveRewardNormalizer(num_robots=4)
    arn.update(torch.randn(40) * 30, torch.randint(0, 4, (40,), generator=torch.Generator().manual_seed(1)))
    torch.save(arn.state_dict(), tmp_path / "arn.pt")
    restored = AdaptiveRewardNormalizer(num_robots=4)
    restored.load_state_dict(torch.load(tmp_path / "arn.pt", weights_only=True))
    assert torch.equal(restored.scale, arn.scale) and torch.equal(restored.count, arn.count)
    rewards = torch.randn(10)
    index = torch.arange(10) % 4
    assert torch.equal(restored.normalize(rewards, index), arn.normalize(rewards, index))


def test_rejects_out_of_range_robot_index():
    arn = AdaptiveRewardNormalizer(num_robots=2)
    with pytest.raises(ValueError):
        arn.update(torch.ones(3), torch.tensor([0, 1, 2]))
