"""The disagreement ensemble and the model-uncertainty penalty on imagined rewards (debug preset, CPU)."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from qwm_newton.errors import QwmInputError
from qwm_newton.learning.world_model import QWMAgent, WorldModel, preset
from qwm_newton.learning.world_model.behavior import imagined_rewards
from qwm_newton.learning.world_model.config import EnsembleConfig, apply_overrides
from qwm_newton.learning.world_model.distributions import symlog
from qwm_newton.learning.world_model.ensemble import DisagreementEnsemble


def ensemble_config(penalty: float = 0.0, algorithm: str = "dreamerv3", size: int = 4):
    return apply_overrides(
        preset("debug"),
        [f"ensemble.size={size}", f"behavior.disagreement_penalty={penalty}", f"behavior.algorithm={algorithm}"],
    )


def batch(config, seed: int = 0, b: int = 4, t: int = 8) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    obs = torch.sin(torch.arange(t).view(1, t, 1) * 0.5 + torch.rand(b, 1, config.obs_dim, generator=g) * 6.0)
    is_first = torch.zeros(b, t, dtype=torch.bool)
    is_first[:, 0] = True
    return {
        "obs": obs,
        "action": torch.rand(b, t, config.action_dim, generator=g) * 2 - 1,
        "reward": obs[..., 0],
        "is_first": is_first,
        "is_terminal": torch.zeros(b, t, dtype=torch.bool),
        "is_last": torch.zeros(b, t, dtype=torch.bool),
        "robot_index": torch.zeros(b, t, dtype=torch.long),
        "mu": torch.zeros(b, t, config.mu_dim),
    }


def test_the_config_rejects_a_penalty_without_an_ensemble_and_a_one_member_ensemble():
    with pytest.raises(QwmInputError, match="needs an ensemble"):
        apply_overrides(preset("debug"), ["behavior.disagreement_penalty=1.0"])
    with pytest.raises(QwmInputError, match="ensemble.size"):
        apply_overrides(preset("debug"), ["ensemble.size=1"])
    with pytest.raises(QwmInputError, match="non-negative"):
        ensemble_config(penalty=-1.0)
    assert WorldModel(preset("debug")).ensemble is None  # off by default: DreamerV3 has none


def test_members_agree_on_the_data_they_were_fitted_to_and_disagree_off_it():
    """A linear system x' = A x + B a, fitted on |x|, |a| <= 1: the spread there is far below the spread at
    inputs five times outside that range, and in units of the replay level it is ~1 on the data."""
    torch.manual_seed(0)
    feat_dim, action_dim, obs_dim = 6, 2, 4
    net = DisagreementEnsemble(EnsembleConfig(size=5, units=32, layers=2), feat_dim, action_dim, obs_dim)
    a_mat = torch.randn(feat_dim, obs_dim) * 0.3
    b_mat = torch.randn(action_dim, obs_dim) * 0.3
    optimizer = torch.optim.Adam(net.parameters(), lr=3e-3)
    for _ in range(400):
        feat = torch.rand(256, feat_dim) * 2 - 1
        action = torch.rand(256, action_dim) * 2 - 1
        target = torch.sinh(feat @ a_mat + action @ b_mat)
        loss, _ = net.fit(feat, action, target, torch.ones(256))
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    feat = torch.rand(512, feat_dim) * 2 - 1
    action = torch.rand(512, action_dim) * 2 - 1
    with torch.no_grad():
        on_data = net.variance(feat, action).mean()
        off_data = net.variance(feat * 5.0, action * 5.0).mean()
        assert off_data > 20.0 * on_data
        net.update_level(on_data)
        assert torch.isclose(net.level, on_data)  # the first update sets the level outright
        assert net.disagreement(feat, action).mean() == pytest.approx(1.0, rel=1e-4)
        assert net.disagreement(feat * 5.0, action * 5.0).mean() > 20.0
        net.update_level(torch.tensor(float("nan")))  # a NaN batch leaves the level alone
        net.update_level(3.0 * on_data)
        assert torch.isclose(net.level, on_data * (0.99 + 0.01 * 3.0))  # then an EMA with decay 0.99


def test_the_loss_skips_transitions_into_a_new_episode():
    torch.manual_seed(1)
    net = DisagreementEnsemble(EnsembleConfig(size=3, units=8, layers=1), 4, 2, 3)
    feat, action = torch.randn(2, 5, 4), torch.randn(2, 5, 2)
    target = torch.sinh(net(feat, action).mean(0)).detach()
    weight = torch.ones(2, 5)
    clean, _ = net.fit(feat, action, target, weight)
    target[1, 2] += 1e3  # a transition across an episode start, masked out
    weight[1, 2] = 0.0
    masked, spread = net.fit(feat, action, target, weight)
    assert torch.isclose(spread, (net.variance(feat, action) * weight).sum() / 9.0, rtol=1e-5)  # the masked level
    expected = (net(feat, action) - symlog(target)).pow(2).sum(-1).mean(0)
    assert torch.isclose(masked, (expected * weight).sum() / 9.0, rtol=1e-5)
    assert masked < 10.0 * clean + 1.0  # the 1e3 outlier did not enter


def test_the_ensemble_trains_with_the_model_but_sends_no_gradient_into_it():
    config = ensemble_config()
    model = WorldModel(config)
    total, values, _ = model.loss_terms(batch(config))
    names = model.loss_metrics
    assert names[-2:] == ("ensemble", "ensemble_variance") and len(values) == len(names)
    ensemble_loss = values[names.index("ensemble")]
    assert ensemble_loss > 0.0
    model.zero_grad()
    model.ensemble.fit(*_transitions(model, config))[0].backward()
    assert all(p.grad is None for p in model.rssm.parameters())
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in model.ensemble.parameters())
    out = model.loss(batch(config))  # the wrapper folds the batch's spread into the level
    assert out.metrics["ensemble_variance"] > 0.0
    assert model.ensemble.level.item() == pytest.approx(out.metrics["ensemble_variance"], rel=1e-5)


def _transitions(model: WorldModel, config):
    data = batch(config)
    post, _ = model.observe(data)
    feat = model.rssm.feature(post)
    return feat[:, :-1], data["action"][:, :-1], data["obs"][:, 1:], ~data["is_first"][:, 1:]


def test_the_penalty_subtracts_lambda_times_the_disagreement_from_the_reward_head():
    torch.manual_seed(2)
    config = ensemble_config(penalty=0.5)
    model = WorldModel(config)
    feat = torch.randn(6, 5, config.feat_dim)
    actions = torch.randn(5, 5, config.action_dim)
    level = model.ensemble.variance(feat[:-1], actions).median()
    model.ensemble.update_level(level)
    rewards, u = imagined_rewards(model, feat, actions, 0.5)
    head = model.reward_head.mean(feat[1:])
    assert torch.allclose(u, model.ensemble.variance(feat[:-1], actions) / level)
    assert (u > 0).all() and (u < 1).any() and (u > 1).any()
    assert torch.allclose(rewards, head - 0.5 * (u - 1.0).clamp_min(0.0))  # only the excess over the replay level
    unpenalised, u0 = imagined_rewards(model, feat, actions, 0.0)
    assert torch.allclose(unpenalised, head) and torch.allclose(u0, u)  # measured, not charged
    plain = WorldModel(preset("debug"))
    assert imagined_rewards(plain, feat, actions, 0.0)[1] is None


@pytest.mark.parametrize("algorithm", ["dreamerv3", "ppo"])
def test_an_agent_with_the_ensemble_trains_reports_disagreement_and_round_trips(algorithm):
    torch.manual_seed(3)
    config = ensemble_config(penalty=1.0, algorithm=algorithm)
    config = dataclasses.replace(config, behavior=dataclasses.replace(config.behavior, ppo_epochs=1, ppo_minibatches=1))
    agent = QWMAgent(config)
    metrics = {}
    for step in range(3):
        metrics = agent.train_step(batch(config, seed=step))
    assert metrics["behavior/imag_disagreement"] > 0.0
    assert metrics["model/ensemble"] > 0.0
    state = agent.state_dict()
    assert any(key.startswith("world_model.ensemble.") for key in state)
    clone = QWMAgent(config)
    clone.load_state_dict(state)
    assert torch.equal(clone.world_model.ensemble.level, agent.world_model.ensemble.level)
    with pytest.raises(QwmInputError, match="world_model"):  # a checkpoint without the ensemble does not fit
        QWMAgent(preset("debug")).load_state_dict(state)


def test_the_bonus_adds_beta_times_the_disagreement_itself():
    """Plan2Explore's intrinsic reward: + beta u_t on every step, below the replay level too, on top of the
    penalty's charge of the excess when both are set; the config refuses a negative bonus or one without an
    ensemble."""
    torch.manual_seed(4)
    config = apply_overrides(ensemble_config(), ["behavior.disagreement_bonus=0.25"])
    model = WorldModel(config)
    feat = torch.randn(6, 5, config.feat_dim)
    actions = torch.randn(5, 5, config.action_dim)
    model.ensemble.update_level(model.ensemble.variance(feat[:-1], actions).median())
    head = model.reward_head.mean(feat[1:])
    rewards, u = imagined_rewards(model, feat, actions, 0.0, None, 0.25)
    assert (u < 1).any()  # paid below the replay level as well
    assert torch.allclose(rewards, head + 0.25 * u)
    both, _ = imagined_rewards(model, feat, actions, 0.5, None, 0.25)
    assert torch.allclose(both, head + 0.25 * u - 0.5 * (u - 1.0).clamp_min(0.0))
    with pytest.raises(QwmInputError, match="disagreement_bonus needs an ensemble"):
        apply_overrides(preset("debug"), ["behavior.disagreement_bonus=0.1"])
    with pytest.raises(QwmInputError, match="disagreement_bonus must be a non-negative"):
        apply_overrides(ensemble_config(), ["behavior.disagreement_bonus=-0.1"])
