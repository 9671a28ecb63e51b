"""PPO on imagined rollouts (``behavior.algorithm=ppo``), debug preset on the CPU."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from qwm_newton.errors import QwmInputError
from qwm_newton.learning.world_model import ActorCritic, QWMAgent, WorldModel, WorldModelConfig, preset
from qwm_newton.learning.world_model.behavior import PPORollout, gae_advantages, ppo_rollout, ppo_update


def ppo_config(**behavior) -> WorldModelConfig:
    config = preset("debug")
    return dataclasses.replace(config, behavior=dataclasses.replace(config.behavior, algorithm="ppo", **behavior))


def toy_batch(B: int = 2, T: int = 5) -> dict[str, torch.Tensor]:
    """A replay batch [B, T] of the debug preset's shapes (Go1's 48-dim observation, 12 joints, 10-dim mu)."""
    return {"obs": torch.randn(B, T, 48), "action": torch.randn(B, T, 12), "reward": torch.randn(B, T),
            "is_first": torch.zeros(B, T, dtype=torch.bool), "is_terminal": torch.zeros(B, T, dtype=torch.bool),
            "is_last": torch.zeros(B, T, dtype=torch.bool), "mu": torch.rand(B, 10), "robot_index": torch.zeros(B, T, dtype=torch.long)}


def test_gae_matches_a_hand_computation():
    rewards = torch.tensor([1.0, 2.0, 3.0])
    values = torch.tensor([0.5, 1.0, 1.5, 2.0])
    gamma, lam = 0.9, 0.8
    d2 = 3 + 0.9 * 2.0 - 1.5
    d1 = 2 + 0.9 * 1.5 - 1.0
    d0 = 1 + 0.9 * 1.0 - 0.5
    a2, a1 = d2, d1 + 0.72 * d2
    a0 = d0 + 0.72 * a1
    assert torch.allclose(gae_advantages(rewards, values, torch.ones(3), gamma, lam), torch.tensor([a0, a1, a2]))
    # lam = 1: discounted return minus V(s_0); a termination on arriving at s_2 cuts everything after it
    mc = gae_advantages(rewards, values, torch.ones(3), gamma, 1.0)
    assert torch.allclose(mc[0] + values[0], torch.tensor(1 + 0.9 * 2 + 0.81 * 3 + 0.729 * 2.0))
    cut = gae_advantages(rewards, values, torch.tensor([1.0, 0.0, 1.0]), gamma, 1.0)
    assert torch.allclose(cut[0] + values[0], torch.tensor(1 + 0.9 * 2.0))


def test_a_ppo_step_makes_good_actions_likelier_and_bad_ones_rarer():
    torch.manual_seed(0)
    config = ppo_config(ppo_epochs=3, ppo_minibatches=1, ppo_entropy_coef=0.0)
    ac = ActorCritic(config)
    n = 256
    feat = torch.randn(n, config.feat_dim)
    with torch.no_grad():
        dist = ac.actor(feat)
        actions = dist.sample()
        log_prob = dist.log_prob(actions)
    advantages = torch.where(torch.arange(n) % 2 == 0, 1.0, -1.0)
    rollout = PPORollout(feat, actions, log_prob, advantages, torch.zeros(n), torch.ones(n), torch.zeros(1, n), torch.zeros(2, n))
    actor_opt = torch.optim.Adam(ac.actor.parameters(), lr=1e-3)
    critic_opt = torch.optim.Adam(ac.critic.parameters(), lr=1e-3)
    metrics = ppo_update(ac, rollout, actor_opt, critic_opt, 100.0, 100.0, torch.Generator().manual_seed(0))
    with torch.no_grad():
        change = ac.actor(feat).log_prob(actions) - log_prob
    assert change[0::2].mean() > 0.01 > -0.01 > change[1::2].mean()
    assert 0.0 <= metrics["clip_fraction"] <= 1.0 and metrics["approx_kl"] >= 0.0
    # dead samples (after a predicted termination) teach nothing
    dead = rollout._replace(alive=torch.zeros(n))
    before = [p.detach().clone() for p in ac.actor.parameters()]
    fresh = [torch.optim.Adam(net.parameters(), lr=1e-3) for net in (ac.actor, ac.critic)]  # no momentum left over
    ppo_update(ac, dead, *fresh, 100.0, 100.0)
    assert all(torch.allclose(a, b, atol=1e-6) for a, b in zip(before, ac.actor.parameters(), strict=True))


def test_the_rollout_follows_the_policy_and_holds_the_horizon():
    torch.manual_seed(0)
    config = ppo_config(horizon=6)
    model, ac = WorldModel(config), ActorCritic(config)
    n = 5
    start = model.rssm.initial(n)
    start["deter"] = torch.randn(n, config.rssm.deter)
    rollout = ppo_rollout(ac, model, start, torch.zeros(n, config.mu_dim), torch.tensor([1.0, 1.0, 0.0, 1.0, 1.0]))
    assert rollout.inputs.shape == (6 * n, config.feat_dim) and rollout.actions.shape == (6 * n, config.action_dim)
    assert torch.allclose(rollout.log_prob, ac.actor(rollout.inputs).log_prob(rollout.actions), atol=1e-5)
    assert torch.equal(rollout.alive.view(6, n)[:, 2], torch.zeros(6))  # a terminal start is dead throughout
    assert torch.allclose(rollout.returns, rollout.advantages + rollout.values[:-1].flatten())


def test_an_agent_with_ppo_trains_its_actor_at_the_ppo_learning_rate():
    torch.manual_seed(0)
    config = ppo_config(horizon=4, ppo_learning_rate=1e-3)
    agent = QWMAgent(config)
    assert agent.actor_optimizer.param_groups[0]["lr"] == 1e-3 == agent.critic_optimizer.param_groups[0]["lr"]
    batch = toy_batch()
    before = [p.detach().clone() for p in agent.actor_critic.actor.parameters()]
    metrics = agent.train_step(batch)
    assert {"behavior/clip_fraction", "behavior/approx_kl", "behavior/value_ev"} <= set(metrics)
    assert any(not torch.equal(a, p) for a, p in zip(before, agent.actor_critic.actor.parameters(), strict=True))


@pytest.mark.parametrize("changes, message", [
    ({"algorithm": "sac"}, "behavior.algorithm must be"),
    ({"ppo_epochs": 0}, "ppo_epochs/ppo_minibatches must be positive"),
    ({"ppo_clip": 0.0}, "ppo_clip above 0"),
    ({"ppo_discount": 1.5}, "ppo_discount must lie in"),
    ({"ppo_replay_value_scale": -0.1}, "ppo_replay_value_scale must be"),
])
def test_bad_ppo_settings_are_input_errors(changes, message):
    with pytest.raises(QwmInputError, match=message):
        WorldModelConfig.from_dict({"behavior": changes})


def test_the_replay_targets_are_the_real_rewards_lambda_returns_bootstrapped_with_the_imagined_ones():
    torch.manual_seed(0)
    config = ppo_config(horizon=4, ppo_replay_value_scale=0.3)
    model, ac = WorldModel(config), ActorCritic(config)
    B, T = 2, 6
    start = model.rssm.initial(B * T)
    start["deter"] = torch.randn(B * T, config.rssm.deter)
    is_last = torch.zeros(B, T, dtype=torch.bool)
    is_last[1, 2] = True  # an episode ends inside the second sequence: that step carries no target
    replay = {"reward": torch.randn(B, T), "is_last": is_last, "is_terminal": torch.zeros(B, T, dtype=torch.bool)}
    rollout = ppo_rollout(ac, model, start, torch.zeros(B * T, config.mu_dim), torch.ones(B * T), replay=replay)
    assert rollout.replay_targets.shape == (B * (T - 1) - 1,)
    boot = rollout.returns[: B * T].view(B, T)  # the imagined returns from the start states
    g, lam = config.behavior.ppo_discount, config.behavior.lam
    r = replay["reward"]
    # the first sequence's last two targets by hand: R_4 = r_5 + g boot_5, R_3 = r_4 + g ((1 - lam) boot_4 + lam R_4)
    r4 = r[0, 5] + g * boot[0, 5]
    r3 = r[0, 4] + g * ((1 - lam) * boot[0, 4] + lam * r4)
    assert torch.allclose(rollout.replay_targets[3:5], torch.stack([r3, r4]), atol=1e-5)
    assert torch.allclose(rollout.replay_inputs[:5], rollout.inputs[: B * T].view(B, T, -1)[0, :-1])
    off = ppo_rollout(ac, model, start, torch.zeros(B * T, config.mu_dim), torch.ones(B * T), replay=None)
    assert off.replay_targets is None
    unscaled = dataclasses.replace(ac.config, ppo_replay_value_scale=0.0)
    ac.config = unscaled
    assert ppo_rollout(ac, model, start, torch.zeros(B * T, config.mu_dim), torch.ones(B * T), replay=replay).replay_targets is None


def test_the_replay_loss_pulls_the_critic_towards_what_was_really_earned():
    """Imagined returns say 0, the replayed states' real returns say 4: with the replay loss the critic's values
    of the replayed states end between the two, without it at the imagined 0."""
    def fitted(scale: float) -> float:
        torch.manual_seed(0)
        config = ppo_config(ppo_epochs=4, ppo_minibatches=2, ppo_replay_value_scale=scale)
        ac = ActorCritic(config)
        n, m = 128, 64
        feat = torch.randn(n, config.feat_dim)
        replay_feat = torch.randn(m, config.feat_dim)
        with torch.no_grad():
            dist = ac.actor(feat)
            actions = dist.sample()
            log_prob = dist.log_prob(actions)
        rollout = PPORollout(feat, actions, log_prob, torch.zeros(n), torch.zeros(n), torch.ones(n), torch.zeros(1, n),
                             torch.zeros(2, n), None, replay_feat, torch.full((m,), 4.0))
        actor_opt = torch.optim.Adam(ac.actor.parameters(), lr=1e-3)
        critic_opt = torch.optim.Adam(ac.critic.parameters(), lr=3e-3)
        for _ in range(60):
            metrics = ppo_update(ac, rollout, actor_opt, critic_opt, 100.0, 100.0, torch.Generator().manual_seed(0))
        if scale > 0.0:
            assert metrics["replay_value_loss"] > 0.0 and "replay_value_ev" in metrics
        else:
            assert "replay_value_loss" not in metrics
        with torch.no_grad():
            return float(ac.critic.mean(replay_feat).mean())

    anchored, free = fitted(1.0), fitted(0.0)
    assert 1.0 < anchored < 4.0 and abs(free) < 0.5


def test_ppo_discounts_with_its_own_discount_not_dreamerv3s():
    torch.manual_seed(0)
    model = WorldModel(ppo_config(horizon=3))  # the discount is the behaviour's, not the model's
    returns = {}
    for gamma in (0.5, 0.99):
        config = ppo_config(horizon=3, ppo_discount=gamma, lam=1.0)
        ac = ActorCritic(config)
        torch.manual_seed(1)
        start = model.rssm.initial(4)
        start["deter"] = torch.randn(4, config.rssm.deter)
        rollout = ppo_rollout(ac, model, start, torch.zeros(4, config.mu_dim), torch.ones(4))
        # lam = 1 and no termination: R_0 = r_0 + g r_1 + g^2 r_2 + g^3 V(s_3) under the rollout's own rewards
        r, v = rollout.rewards, rollout.values
        by_hand = r[0] + gamma * r[1] + gamma**2 * r[2] + gamma**3 * v[3]
        assert torch.allclose(rollout.returns[:4], by_hand, atol=1e-4)
        returns[gamma] = rollout.returns[:4]
    assert not torch.allclose(returns[0.5], returns[0.99])


def test_an_agent_with_the_ppo_replay_loss_reports_it_and_one_without_does_not():
    batch = toy_batch()
    for scale in (0.0, 0.3):
        torch.manual_seed(0)
        metrics = QWMAgent(ppo_config(horizon=4, ppo_replay_value_scale=scale)).train_step(batch)
        assert ("behavior/replay_value_ev" in metrics) == (scale > 0.0)
        assert ("behavior/replay_value_loss" in metrics) == (scale > 0.0)


def test_each_robot_s_advantage_std_is_measured_before_the_normalisation():
    """Two robots whose good and bad actions differ by advantages of 1 and 0.01: the metrics give each robot's
    spread, and normalised together per minibatch the second one's good actions hardly become likelier."""
    torch.manual_seed(0)
    config = ppo_config(ppo_epochs=3, ppo_minibatches=1, ppo_entropy_coef=0.0)
    ac = ActorCritic(config)
    n = 512
    feat = torch.randn(n, config.feat_dim)
    robots = (torch.arange(n) // 2) % 2
    with torch.no_grad():
        dist = ac.actor(feat)
        actions = dist.sample()
        log_prob = dist.log_prob(actions)
    good = torch.arange(n) % 2 == 0
    advantages = torch.where(good, 1.0, -1.0) * torch.where(robots == 0, 1.0, 0.01)
    alive = torch.ones(n)
    alive[robots == 1] = torch.where(good[robots == 1], 1.0, 0.0)  # robot 1's bad actions dead: its live spread is 0
    returns = torch.where(robots == 0, 2.0, -3.0) + torch.where(good, 1.0, 0.0)  # robot 0: 2 and 3, robot 1: -3 and -2
    rollout = PPORollout(feat, actions, log_prob, advantages, returns, torch.ones(n), torch.zeros(1, n),
                         torch.zeros(2, n), robots=robots)
    optimizers = [torch.optim.Adam(net.parameters(), lr=1e-3) for net in (ac.actor, ac.critic)]
    metrics = ppo_update(ac, rollout, *optimizers, 100.0, 100.0, torch.Generator().manual_seed(0))
    assert metrics["advantage_std_0"] == pytest.approx(1.0) and metrics["advantage_std_1"] == pytest.approx(0.01)
    assert metrics["imag_return_0"] == pytest.approx(2.5) and metrics["imag_return_1"] == pytest.approx(-2.5)
    with_dead = ppo_update(ac, rollout._replace(alive=alive), *optimizers, 100.0, 100.0)
    assert with_dead["advantage_std_1"] == pytest.approx(0.0, abs=1e-6) and with_dead["imag_return_1"] == pytest.approx(-2.0)
    assert not any(key.endswith("_0") for key in ppo_update(ac, rollout._replace(robots=None), *optimizers, 100.0, 100.0))
    ac = ActorCritic(config)
    optimizers = [torch.optim.Adam(net.parameters(), lr=1e-3) for net in (ac.actor, ac.critic)]
    with torch.no_grad():
        log_prob = ac.actor(feat).log_prob(actions)
    ppo_update(ac, rollout._replace(log_prob=log_prob), *optimizers, 100.0, 100.0, torch.Generator().manual_seed(0))
    with torch.no_grad():
        change = ac.actor(feat).log_prob(actions) - log_prob
    gain = [float(change[good & (robots == r)].mean() - change[~good & (robots == r)].mean()) for r in (0, 1)]
    assert gain[0] > 0.02 and abs(gain[1]) < 0.2 * gain[0]


def test_an_agent_reports_each_robot_s_advantage_std_and_the_run_logs_it_by_name():
    from qwm_newton.learning.qwm_trainer import PER_ROBOT_METRICS

    torch.manual_seed(0)
    agent = QWMAgent(ppo_config(horizon=4))
    batch = toy_batch(B=4)
    batch["robot_index"] = torch.tensor([0, 1, 1, 3]).unsqueeze(1).expand(4, 5).contiguous()
    metrics = agent.train_step(batch)
    stds = {key: value for key, value in metrics.items() if key.startswith("behavior/advantage_std_")}
    assert sorted(stds) == ["behavior/advantage_std_0", "behavior/advantage_std_1", "behavior/advantage_std_3"]
    assert all(value > 0.0 for value in stds.values())
    assert PER_ROBOT_METRICS["behavior/advantage_std_"] == "behavior/advantage_std"
    returns = sorted(key for key in metrics if key.startswith("behavior/imag_return_"))
    assert returns == ["behavior/imag_return_0", "behavior/imag_return_1", "behavior/imag_return_3"]
    assert PER_ROBOT_METRICS["behavior/imag_return_"] == "behavior/imag_return"
