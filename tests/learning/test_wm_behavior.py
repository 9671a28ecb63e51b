"""Lambda-returns, return normalisation and the imagination actor-critic."""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import pytest
import torch

from qwm_newton.learning.world_model import (
    ActorCritic,
    ReturnNormalizer,
    WorldModel,
    WorldModelConfig,
    lambda_returns,
    preset,
)
from qwm_newton.learning.world_model.behavior import replay_lambda_returns
from qwm_newton.learning.world_model.model import diagnostics, explained_variance


def test_lambda_returns_match_a_hand_computation():
    rewards = torch.tensor([1.0, 2.0, 3.0])
    values = torch.tensor([0.5, 1.0, 1.5])  # V(s_0), V(s_1), V(s_2)
    bootstrap = torch.tensor(2.0)  # V(s_3)
    gamma, lam = 0.9, 0.8
    # R_2 = 3 + 0.9 * 2.0                          = 4.8
    # R_1 = 2 + 0.9 * (0.2 * 1.5 + 0.8 * 4.8)      = 5.726
    # R_0 = 1 + 0.9 * (0.2 * 1.0 + 0.8 * 5.726)    = 5.30272
    returns = lambda_returns(rewards, values, torch.ones(3), bootstrap, lam, gamma)
    assert torch.allclose(returns, torch.tensor([5.30272, 5.726, 4.8]))
    # s_2 terminal (c_1 = 0): R_2 = 4.8, R_1 = 2, R_0 = 1 + 0.9 * (0.2 * 1.0 + 0.8 * 2) = 2.62
    returns = lambda_returns(rewards, values, torch.tensor([1.0, 0.0, 1.0]), bootstrap, lam, gamma)
    assert torch.allclose(returns, torch.tensor([2.62, 2.0, 4.8]))
    # lam = 1: discounted Monte-Carlo return with bootstrap; lam = 0: one-step TD targets
    mc = lambda_returns(rewards, values, torch.ones(3), bootstrap, 1.0, gamma)
    assert torch.allclose(mc, torch.tensor([1 + 0.9 * 2 + 0.81 * 3 + 0.729 * 2, 2 + 0.9 * 3 + 0.81 * 2, 3 + 0.9 * 2]))
    td = lambda_returns(rewards, values, torch.ones(3), bootstrap, 0.0, gamma)
    assert torch.allclose(td, torch.tensor([1 + 0.9 * 1.0, 2 + 0.9 * 1.5, 3 + 0.9 * 2.0]))


def test_replay_lambda_returns_match_a_hand_computation():
    """DreamerV3's replay returns: rewards on arrival, bootstrapped with boot at every step, cut at an
    episode's last step (bootstrapped there after a time-out, not after a fall)."""
    rewards = torch.tensor([[0.0, 1.0, 2.0, 3.0]])
    boot = torch.tensor([[10.0, 20.0, 30.0, 40.0]])
    none = torch.zeros(1, 4, dtype=torch.bool)
    gamma, lam = 0.9, 0.5
    # R_2 = 3 + 0.45 * 40 + 0.45 * 40 = 39; R_1 = 2 + 0.45 * 30 + 0.45 * 39 = 33.05; R_0 = 1 + 9 + 0.45 * 33.05
    returns = replay_lambda_returns(rewards, none, none, boot, lam, gamma)
    assert torch.allclose(returns, torch.tensor([[24.8725, 33.05, 39.0]]))
    at_2 = torch.tensor([[False, False, True, False]])
    fell = replay_lambda_returns(rewards, at_2, at_2, boot, lam, gamma)  # R_1 = r_2 only
    assert torch.allclose(fell, torch.tensor([[1 + 9 + 0.45 * 2.0, 2.0, 39.0]]))
    timed_out = replay_lambda_returns(rewards, at_2, none, boot, lam, gamma)  # R_1 = r_2 + 0.9 boot_2
    assert torch.allclose(timed_out, torch.tensor([[1 + 9 + 0.45 * 29.0, 29.0, 39.0]]))


def test_explained_variance_and_the_models_diagnostics():
    target = torch.tensor([1.0, 2.0, 3.0, 4.0])
    assert explained_variance(target, target).item() == pytest.approx(1.0)
    assert explained_variance(torch.full((4,), 2.5), target).item() == pytest.approx(0.0)
    assert explained_variance(target + 1.0, target).item() == pytest.approx(1.0)  # variance, not MSE
    assert torch.isnan(explained_variance(target, torch.ones(4)))
    # continuation accuracy per kind of step; none of a kind in the batch is NaN
    ev, live, terminal = diagnostics(target, target, torch.tensor([3.0, -1.0, 2.0, -4.0]), torch.tensor([1.0, 1.0, 1.0, 0.0]))
    assert (ev.item(), live.item(), terminal.item()) == pytest.approx((1.0, 2 / 3, 1.0))
    _, _, terminal = diagnostics(target, target, torch.ones(4), torch.ones(4))
    assert torch.isnan(terminal)


def test_the_critics_replay_loss_joins_its_gradient_and_reports_its_fit():
    torch.manual_seed(0)
    cfg = preset("debug")
    world_model, ac = WorldModel(cfg), ActorCritic(cfg)
    B, T = 2, 5
    start = {key: value.flatten(0, 1).detach() for key, value in world_model.rssm.observe(
        world_model.encoder(torch.randn(B, T, cfg.obs_dim), torch.zeros(B, T, cfg.mu_dim)),
        torch.zeros(B, T, cfg.action_dim), torch.zeros(B, T, cfg.mu_dim), torch.zeros(B, T, dtype=torch.bool),
    )[0].items()}
    replay = {"reward": torch.randn(B, T), "is_last": torch.zeros(B, T, dtype=torch.bool),
              "is_terminal": torch.zeros(B, T, dtype=torch.bool)}
    mu = torch.zeros(B * T, cfg.mu_dim)
    plain = ac.loss(world_model, start, mu, torch.ones(B * T))
    torch.manual_seed(1)
    with_replay = ac.loss(world_model, start, mu, torch.ones(B * T), replay)
    assert "replay_value_loss" not in plain.metrics
    assert with_replay.metrics["replay_value_loss"] > 0.0 and "replay_value_ev" in with_replay.metrics
    off = ActorCritic(dataclasses.replace(cfg, behavior=dataclasses.replace(cfg.behavior, replay_value_scale=0.0)))
    assert "replay_value_loss" not in off.loss(world_model, start, mu, torch.ones(B * T), replay).metrics


def test_lambda_returns_broadcast_over_batch_dims():
    rewards = torch.randn(5, 3, 2)
    values = torch.randn(5, 3, 2)
    continues = torch.ones(5, 3, 2)
    bootstrap = torch.randn(3, 2)
    batched = lambda_returns(rewards, values, continues, bootstrap, 0.95, 0.99)
    single = lambda_returns(rewards[:, 1, 0], values[:, 1, 0], continues[:, 1, 0], bootstrap[1, 0], 0.95, 0.99)
    assert batched.shape == (5, 3, 2)
    assert torch.allclose(batched[:, 1, 0], single)


def test_return_normalizer_ema_of_percentiles():
    normalizer = ReturnNormalizer(decay=0.99, low=0.05, high=0.95, limit=1.0)
    returns = torch.arange(101, dtype=torch.float32)  # P05 = 5, P95 = 95
    normalizer.update(returns)
    assert normalizer.low.item() == pytest.approx(0.05)
    assert normalizer.high.item() == pytest.approx(0.95)
    assert normalizer.scale().item() == pytest.approx(1.0)  # max(1, 0.9)
    for _ in range(999):
        normalizer.update(returns)
    assert normalizer.scale().item() == pytest.approx(90.0, rel=1e-3)
    restored = ReturnNormalizer()
    restored.load_state_dict(normalizer.state_dict())
    assert restored.scale().item() == normalizer.scale().item()


class Setup(NamedTuple):
    config: WorldModelConfig
    model: WorldModel
    behavior: ActorCritic
    start: dict[str, torch.Tensor]
    mu: torch.Tensor


def _actor_critic(actor_gradient: str = "reinforce") -> Setup:
    config = preset("debug")
    config = dataclasses.replace(config, behavior=dataclasses.replace(config.behavior, actor_gradient=actor_gradient))
    torch.manual_seed(0)
    model = WorldModel(config)
    behavior = ActorCritic(config)
    n = 6
    start = model.rssm.initial(n)
    start["deter"] = torch.randn(n, config.rssm.deter)
    mu = torch.rand(n, config.mu_dim) * 2 - 1
    return Setup(config, model, behavior, start, mu)


def test_actor_critic_losses_and_gradients():
    _, model, behavior, start, mu = _actor_critic()
    out = behavior.loss(model, start, mu, torch.ones(start["deter"].shape[0]))
    assert out.actor_loss.dim() == 0 and out.critic_loss.dim() == 0
    assert set(out.metrics) >= {"actor_loss", "critic_loss", "actor_entropy", "imag_return", "return_scale"}
    # fresh critic and reward head predict ~0, so the critic starts at log(255) per step (plus the slow regulariser)
    assert out.metrics["imag_value"] == pytest.approx(0.0, abs=1e-6)
    actor_grads = torch.autograd.grad(out.actor_loss, list(behavior.actor.parameters()), retain_graph=True)
    assert sum(g.abs().sum() for g in actor_grads) > 0
    critic_grads = torch.autograd.grad(out.critic_loss, list(behavior.critic.parameters()), retain_graph=True)
    assert sum(g.abs().sum() for g in critic_grads) > 0
    # REINFORCE: neither loss has the world model in its graph
    for loss in (out.actor_loss, out.critic_loss):
        grads = torch.autograd.grad(loss, list(model.parameters()), allow_unused=True, retain_graph=True)
        assert all(g is None for g in grads)


def test_terminal_start_states_contribute_nothing():
    _, model, behavior, start, mu = _actor_critic()
    out = behavior.loss(model, start, mu, torch.zeros(start["deter"].shape[0]))
    assert out.actor_loss.item() == 0.0 and out.critic_loss.item() == 0.0


def test_dynamics_gradient_flows_through_the_model_into_the_actor():
    _, model, behavior, start, mu = _actor_critic("dynamics")
    with torch.no_grad():  # make the reward depend on the imagined state
        model.reward_head.out.weight.normal_(0.0, 0.1)
    out = behavior.loss(model, start, mu, torch.ones(start["deter"].shape[0]))
    grads = torch.autograd.grad(out.actor_loss, list(behavior.actor.mean.parameters()), retain_graph=True)
    assert sum(g.abs().sum() for g in grads) > 0
    model_grads = torch.autograd.grad(out.actor_loss, list(model.reward_head.parameters()), allow_unused=True)
    assert any(g is not None and g.abs().sum() > 0 for g in model_grads)


@pytest.mark.parametrize("actor_gradient", ["reinforce", "dynamics"])
def test_actor_and_critic_losses_touch_disjoint_parameters(actor_gradient):
    """What lets train_step take one backward pass of their sum: the actor loss has no path into
    the critic's parameters (its bootstrap values use detached ones), the critic loss none into the actor's."""
    _, model, behavior, start, mu = _actor_critic(actor_gradient)
    with torch.no_grad():  # a critic that predicts something, so its values matter to the returns
        behavior.critic.out.weight.normal_(0.0, 0.1)
        model.reward_head.out.weight.normal_(0.0, 0.1)
    out = behavior.loss(model, start, mu, torch.ones(start["deter"].shape[0]))
    critic_params = list(behavior.critic.parameters())
    actor_params = list(behavior.actor.parameters())
    from_actor = torch.autograd.grad(out.actor_loss, critic_params, allow_unused=True, retain_graph=True)
    assert all(g is None for g in from_actor)
    from_critic = torch.autograd.grad(out.critic_loss, actor_params, allow_unused=True, retain_graph=True)
    assert all(g is None for g in from_critic)


@pytest.mark.parametrize("actor_gradient", ["reinforce", "dynamics"])
def test_compiled_behavior_traces_whole_and_gives_the_same_update(actor_gradient):
    """compile_behavior: imagination and losses as one graph each (no breaks), same numbers (eager backend)."""
    import torch._dynamo as dynamo
    from test_wm_model import synthetic_batch

    from qwm_newton.learning.world_model.agent import QWMAgent

    config, model, behavior, start, mu = _actor_critic(actor_gradient)
    cont = torch.ones(start["deter"].shape[0])
    assert dynamo.explain(behavior.imagine)(model, start, mu, cont).graph_break_count == 0
    rollout = behavior.imagine(model, start, mu, cont)
    assert dynamo.explain(behavior.losses)(rollout, torch.tensor(1.0)).graph_break_count == 0
    batch = synthetic_batch(config)
    torch.manual_seed(0)
    plain = QWMAgent(config)
    compiled = QWMAgent(config)
    compiled.load_state_dict(plain.state_dict())
    compiled.compile(backend="eager")
    for _ in range(2):
        torch.manual_seed(3)
        a = plain.train_step(batch)
        torch.manual_seed(3)
        b = compiled.train_step(batch)
        assert a == pytest.approx(b, rel=1e-5, abs=1e-6)
    for p, q in zip(plain.actor_critic.parameters(), compiled.actor_critic.parameters(), strict=True):
        torch.testing.assert_close(p, q, rtol=1e-5, atol=1e-6)


def test_the_graph_compiled_parts_of_the_update_never_read_a_device_value_on_the_host():
    """The world-model loss, the imagined rollout and the actor-critic losses (forward and backward),
    the three parts ``QWMAgent.compile`` turns into graphs, contain no host read of a tensor value
    (``aten._local_scalar_dense``: ``.item()``, ``F.one_hot``'s or ``torch.multinomial``'s input
    checks). On CUDA each such read is a device sync, and a CUDA graph cannot hold one."""
    from test_wm_model import synthetic_batch
    from torch.utils._python_dispatch import TorchDispatchMode

    class HostReads(TorchDispatchMode):
        def __init__(self):
            super().__init__()
            self.count = 0

        def __torch_dispatch__(self, func, types, args=(), kwargs=None):
            self.count += func.overloadpacket is torch.ops.aten._local_scalar_dense
            return func(*args, **(kwargs or {}))

    config, model, behavior, start, mu = _actor_critic()
    cont = torch.ones(start["deter"].shape[0])
    reads = HostReads()
    with reads:
        total, values, post = model.loss_terms(synthetic_batch(config))
        total.backward()
        rollout = behavior.imagine(model, start, mu, cont)
        actor_loss, critic_loss, stats = behavior.losses(rollout, torch.tensor(1.0))
        (actor_loss + critic_loss).backward()
    assert reads.count == 0
    with reads:  # the probe counts such reads: one per value read with .item()
        [value.item() for value in values]
    assert reads.count == values.numel()


def test_uncompile_restores_every_method_and_the_cuda_graph_step_marking():
    from qwm_newton.learning.world_model.agent import QWMAgent

    agent = QWMAgent(preset("debug"))
    modules = (agent.world_model.rssm, agent.world_model, agent.actor_critic)
    agent.compile("reduce-overhead")  # torch.compile is lazy: nothing is compiled until called
    agent.compile_rssm()
    assert agent._cudagraphs
    assert all(name in m.__dict__ for m, name in zip(modules, ("img_step", "loss_terms", "imagine"), strict=True))
    agent.uncompile()
    assert not agent._cudagraphs
    for module in modules:
        assert not {"img_step", "post_step", "loss_terms", "imagine", "losses"} & set(module.__dict__)
    agent.compile_world_model()  # plain mode: no step marking
    assert not agent._cudagraphs


def test_slow_critic_is_an_ema_of_the_critic():
    behavior = _actor_critic().behavior
    with torch.no_grad():
        for p in behavior.critic.parameters():
            p.add_(1.0)
    slow_before = [p.clone() for p in behavior.slow_critic.parameters()]
    behavior.update_slow_critic()
    for before, slow, fast in zip(
        slow_before, behavior.slow_critic.parameters(), behavior.critic.parameters(), strict=True
    ):
        assert torch.allclose(slow, 0.98 * before + 0.02 * fast)
    behavior.update_slow_critic(1.0)
    for slow, fast in zip(behavior.slow_critic.parameters(), behavior.critic.parameters(), strict=True):
        assert torch.equal(slow, fast)
    assert not any(p.requires_grad for p in behavior.slow_critic.parameters())


def test_actor_std_is_bounded_and_starts_near_softplus_zero():
    config, model, behavior, start, _ = _actor_critic()
    feat = model.rssm.feature(start)
    std = behavior.policy(feat).base_dist.scale
    assert std.shape == (6, config.action_dim)
    assert torch.allclose(std, torch.full_like(std, 0.7931), atol=0.02)
    with torch.no_grad():
        behavior.actor.raw_std.bias.fill_(50.0)
    assert torch.allclose(behavior.policy(feat).base_dist.scale, torch.full_like(std, 2.0))
    with torch.no_grad():
        behavior.actor.raw_std.bias.fill_(-50.0)
    assert torch.allclose(behavior.policy(feat).base_dist.scale, torch.full_like(std, 0.1))
