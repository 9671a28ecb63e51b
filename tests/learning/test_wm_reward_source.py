"""Imagined rewards by ``behavior.reward_source``: the tracking terms computed from decoded states, the reward head
fitted to the rest of the reward (debug preset, CPU)."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from qwm_newton.errors import QwmInputError
from qwm_newton.learning.world_model import QWMAgent, WorldModel, WorldModelConfig, preset
from qwm_newton.learning.world_model.behavior import imagined_rewards
from qwm_newton.learning.world_model.tracking import ImaginedTracking, TrackingTerms

B, T = 3, 6
ROBOTS = ("go1", "spot")


def source_config(source: str, **behavior) -> WorldModelConfig:
    config = preset("debug")
    return dataclasses.replace(
        config, num_robots=len(ROBOTS), command_channels=(9, 12), reward_scale=50.0,
        behavior=dataclasses.replace(config.behavior, reward_source=source, **behavior),
    )


def replay_batch(seed: int = 0) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    tracking = torch.rand(B, T, generator=g) * 0.045
    return {
        "obs": torch.randn(B, T, 48, generator=g),
        "action": torch.randn(B, T, 12, generator=g),
        "reward": tracking - 0.01 * torch.rand(B, T, generator=g),
        "tracking_reward": tracking,
        "is_first": torch.zeros(B, T, dtype=torch.bool),
        "is_terminal": torch.zeros(B, T, dtype=torch.bool),
        "is_last": torch.zeros(B, T, dtype=torch.bool),
        "mu": torch.rand(B, 10, generator=g),
        "robot_index": torch.tensor([0, 1, 0]).unsqueeze(1).expand(B, T),
    }


def test_the_reward_head_is_fitted_to_the_reward_without_its_tracking_terms_unless_it_predicts_them():
    batch = replay_batch()
    head = WorldModel(source_config("head"))
    decoded = WorldModel(source_config("decoded_tracking"))
    assert head.head_predicts_tracking and not decoded.head_predicts_tracking
    assert torch.equal(head.reward_target(batch), batch["reward"])
    assert torch.allclose(decoded.reward_target(batch), batch["reward"] - batch["tracking_reward"])
    assert float(decoded.reward_target(batch).max()) <= 0.0  # here the rest is penalties only
    with pytest.raises(KeyError, match="tracking_reward"):
        decoded.reward_target({k: v for k, v in batch.items() if k != "tracking_reward"})


@pytest.mark.parametrize("source", ["decoded_tracking", "decoded_tracking_only"])
def test_imagined_rewards_are_the_tracking_terms_of_the_decoded_states_plus_the_head_or_alone(source):
    torch.manual_seed(0)
    model = WorldModel(source_config(source))
    n, horizon = 4, 5
    feat = torch.randn(horizon + 1, n, model.rssm.feat_dim)
    feat[..., -3:] = torch.tensor([0.8, -0.2, 0.4])  # the command closes the feature
    actions = torch.randn(horizon, n, 12)
    terms = TrackingTerms.of(ROBOTS, 0.02)
    robot_index, scale = torch.tensor([0, 1, 1, 0]), torch.tensor([50.0, 50.0, 25.0, 10.0])
    rewards, _ = imagined_rewards(model, feat, actions, 0.0, ImaginedTracking(terms, robot_index, scale))
    with torch.no_grad():
        decoded = model.decoder.predict(feat[1:])
        tracking = terms.reward(decoded, robot_index, feat[1:, :, -3:]) * scale
        head = model.reward_head.mean(feat[1:])
    expected = tracking + (head if source == "decoded_tracking" else 0.0)
    assert torch.allclose(rewards, expected, atol=1e-6)
    # in the model's units: Go1 at scale 50 earns at most its weights' sum 1.5 + 0.75 per step
    assert 0.0 < float(tracking[:, 0].min()) and float(tracking[:, 0].max()) <= 2.25 + 1e-5
    with pytest.raises(ValueError, match="takes the imagined tracking"):
        imagined_rewards(model, feat, actions, 0.0)
    with pytest.raises(ValueError, match="takes no imagined tracking"):
        imagined_rewards(WorldModel(source_config("head")), feat, actions, 0.0, ImaginedTracking(terms, robot_index, scale))


@pytest.mark.parametrize("algorithm", ["dreamerv3", "ppo"])
def test_the_agent_scales_the_imagined_tracking_as_the_replayed_rewards_and_trains(algorithm):
    """ARN divides a robot's replayed reward and its tracking part by the same sigma_R, and the imagined tracking
    rewards of that robot's start states by the same divisor: imagination and replay stay in one unit."""
    torch.manual_seed(0)
    config = source_config("decoded_tracking", algorithm=algorithm, horizon=4)
    agent = QWMAgent(config, tracking=TrackingTerms.of(ROBOTS, 0.02))
    batch = replay_batch()
    agent.reward_normalizer.scale.copy_(torch.tensor([4.0, 2.0]))  # sigma_R of Go1 and Spot
    prepared, _ = agent.prepare_batch(batch, update_statistics=False)
    divisor = agent.reward_normalizer.divisor(batch["robot_index"])
    assert divisor[:, 0].tolist() == [4.0, 2.0, 4.0]
    assert torch.allclose(prepared["tracking_reward"], batch["tracking_reward"] * 50.0 / divisor)
    assert torch.allclose(prepared["reward"], batch["reward"] * 50.0 / divisor)
    tracking = agent.imagined_tracking(prepared)
    assert torch.equal(tracking.robot_index, batch["robot_index"].flatten())
    assert torch.allclose(tracking.scale, 50.0 / divisor.flatten())
    metrics = agent.train_step(batch)
    assert all(torch.isfinite(torch.tensor(v)) for k, v in metrics.items() if k.startswith("behavior/"))
    # the imagined tracking rewards of a start lie in [0, its robot's weights / divisor] (Go1 1.5 + 0.75, Spot 5 + 5)
    assert -1.0 < metrics["behavior/imag_reward"] < 10.0


def test_an_agent_without_the_terms_acts_but_cannot_imagine_decoded_tracking():
    agent = QWMAgent(source_config("decoded_tracking_only"))
    action, _ = agent.act(torch.zeros(2, 48), torch.zeros(2, 10), None, torch.ones(2, dtype=torch.bool))
    assert action.shape == (2, 12)
    with pytest.raises(ValueError, match="TrackingTerms"):
        agent.imagined_tracking(replay_batch())


def test_a_decoded_reward_source_needs_the_command_as_an_input():
    with pytest.raises(QwmInputError, match="reward_source=decoded_tracking needs command_channels"):
        WorldModelConfig.from_dict({"behavior": {"reward_source": "decoded_tracking"}})
    with pytest.raises(QwmInputError, match="behavior.reward_source must be"):
        WorldModelConfig.from_dict({"behavior": {"reward_source": "simulator"}})
