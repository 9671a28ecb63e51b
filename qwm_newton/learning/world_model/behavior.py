"""Actor-critic learned in imagination (DreamerV3), on the paper's Gaussian actor and two-hot critic.

From every posterior state of a training batch the actor is rolled out ``horizon`` steps
through the prior. Along the imagined trajectory s_0 .. s_H (time-major):

* rewards r_t = reward_head(s_{t+1}) (or, by ``reward_source``, the tracking terms of the decoded s_{t+1} plus
  or instead of it: :func:`imagined_rewards`) and continuation flags c_t = cont_head(s_{t+1}) (mode,
  i.e. 0/1), for t = 0 .. H-1; the flag of s_0 is the real one, 1 - is_terminal; with
  ``disagreement_penalty`` lambda > 0 the rewards are r_t - lambda max(0, u_t - 1), u_t the disagreement
  ensemble's uncertainty about (s_t, a_t) in units of its replay level, and with ``disagreement_bonus``
  beta > 0 they are r_t + beta u_t, Plan2Explore's intrinsic reward (:func:`imagined_rewards`);
* values V(s_t) from the critic, and lambda-returns R_t (:func:`lambda_returns`);
* loss weights w_t = prod_{k<=t} (gamma c_k) / gamma, which discount later steps and zero
  everything after a predicted termination;
* the actor minimises -w_t [log pi(a_t | s_t) sg(A_t) + eta H[pi(. | s_t)]] with advantages
  A_t = (R_t - V(s_t)) / max(1, S), S the EMA of the 5th-95th percentile range of the
  returns (REINFORCE; DreamerV3's default for every action space since its 2024
  revision). ``actor_gradient="dynamics"`` instead backpropagates A_t itself through the
  learned dynamics, reward head and critic into the reparameterised actions (DreamerV3's
  first-version default for continuous control); the world model and critic are not
  updated by that gradient;
* the critic minimises w_t [-log p(sg(R_t) | s_t) - reg * log p(sg(V_slow(s_t)) | s_t)] with
  two-hot log-likelihoods, where V_slow is an EMA copy of the critic. The returns
  bootstrap from the fast critic, as in DreamerV3.

Actor and critic read sg(feat): no behaviour gradient reaches the model state itself.

With replayed data (:meth:`ActorCritic.loss`'s ``replay``), the critic also learns on the posterior
states of the batch (DreamerV3's 2024 ``repval`` loss): targets are lambda-returns of the real
rewards along each replayed sequence (:func:`replay_lambda_returns`), bootstrapped at every step
with the imagined return R_0 from that state, weighted by ``replay_value_scale``. The explained
variance of the critic against those targets is the ``replay_value_ev`` diagnostic, and of the
imagined returns ``value_ev``.

Command relabelling (``command_relabel`` > 0, with the command an input of the model state): a share of
the start states get the command of another start state of the batch before imagining (hindsight
relabelling), so the actor learns to reach every command from every state; the replay loss keeps the
observed commands (their real rewards), and bootstraps a relabelled state with the critic's value of it
under its observed command instead of the relabelled rollout's return.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Callable
from typing import NamedTuple

import torch
from torch import nn

from qwm_newton.learning.world_model.config import BehaviorConfig, WorldModelConfig
from qwm_newton.learning.world_model.distributions import TwoHot
from qwm_newton.learning.world_model.gait import TrotGenerator
from qwm_newton.learning.world_model.model import WorldModel, explained_variance
from qwm_newton.learning.world_model.networks import GaussianActor, scalar_head
from qwm_newton.learning.world_model.rssm import ModelState
from qwm_newton.learning.world_model.tracking import ImaginedTracking


def lambda_returns(
    rewards: torch.Tensor,
    values: torch.Tensor,
    continues: torch.Tensor,
    bootstrap: torch.Tensor,
    lam: float,
    gamma: float,
) -> torch.Tensor:
    """TD(lambda) returns R_0 .. R_{H-1}, time along dim 0.

    R_t = r_t + gamma c_t [(1 - lam) V(s_{t+1}) + lam R_{t+1}],  R_H = V(s_H).

    ``rewards`` [H, ...]: r_t, the reward of the transition s_t -> s_{t+1};
    ``values`` [H, ...]: V(s_t) for t = 0 .. H-1 (``values[0]`` does not enter the returns);
    ``continues`` [H, ...]: c_t, 0 where s_{t+1} is terminal else 1 (or a probability);
    ``bootstrap`` [...]: V(s_H).
    """
    next_values = torch.cat([values[1:], bootstrap.unsqueeze(0)], 0)
    discounts = gamma * continues
    inputs = rewards + discounts * (1.0 - lam) * next_values
    returns = []
    last = bootstrap
    for t in reversed(range(rewards.shape[0])):
        last = inputs[t] + discounts[t] * lam * last
        returns.append(last)
    return torch.stack(returns[::-1], 0)


def replay_lambda_returns(
    rewards: torch.Tensor,
    is_last: torch.Tensor,
    is_terminal: torch.Tensor,
    boot: torch.Tensor,
    lam: float,
    gamma: float,
) -> torch.Tensor:
    """Lambda-returns [B, T - 1] along replayed sequences [B, T] (DreamerV3's replay ``lambda_return``).

    ``rewards[:, t]`` is the reward on arriving at step t (the replay layout), ``boot[:, t]`` a return
    estimate from state t (the imagined R_0). From the end, R_{T-1} = boot_{T-1} and

    R_t = r_{t+1} + gamma (1 - term_{t+1}) [(1 - c) boot_{t+1} + c R_{t+1}],  c = lam (1 - last_{t+1}),

    so a sequence's chain stops at the final observation of an episode (bootstrapping there unless it
    fell). Steps t whose own observation is an episode's last carry no target: weight them out.
    """
    live = gamma * (1.0 - is_terminal.float()[:, 1:])
    cont = lam * (1.0 - is_last.float()[:, 1:])
    inputs = rewards.float()[:, 1:] + (1.0 - cont) * live * boot[:, 1:]
    last = boot[:, -1]
    returns = []
    for t in reversed(range(inputs.shape[1])):
        last = inputs[:, t] + live[:, t] * cont[:, t] * last
        returns.append(last)
    return torch.stack(returns[::-1], 1)


def replay_value_targets(
    critic: nn.Module,
    boot: torch.Tensor,
    relabelled: torch.Tensor | None,
    observed: torch.Tensor,
    replay: dict[str, torch.Tensor],
    lam: float,
    gamma: float,
) -> torch.Tensor:
    """The critic's replay-loss targets [B, T - 1] (:func:`replay_lambda_returns` of ``replay``'s ``reward``,
    ``is_last`` and ``is_terminal`` [B, T]), bootstrapped with the imagined returns ``boot`` [B * T] from the
    replayed states; a state whose rollout had its command relabelled (``relabelled`` [B * T], None: none was)
    is bootstrapped instead with the critic's value of its critic input under the observed command,
    ``observed`` [B * T, F'], as a relabelled rollout's return is not the return of the observed command."""
    if relabelled is not None:
        with torch.no_grad():
            boot = torch.where(relabelled, critic.mean(observed), boot)
    shape = replay["reward"].shape
    return replay_lambda_returns(replay["reward"], replay["is_last"], replay["is_terminal"], boot.reshape(shape), lam, gamma)


class ReturnNormalizer(nn.Module):
    """EMA of the low/high percentiles of the returns; advantages are divided by max(limit, high - low).

    Both estimates start at zero and are not debiased, as in DreamerV3, so the scale starts
    at ``limit`` and grows towards the percentile range over ~1 / (1 - decay) updates.
    """

    low: torch.Tensor
    high: torch.Tensor

    def __init__(self, decay: float = 0.99, low: float = 0.05, high: float = 0.95, limit: float = 1.0):
        super().__init__()
        self.decay = decay
        self.low_quantile = low
        self.high_quantile = high
        self.limit = limit
        self.register_buffer("low", torch.zeros(()))
        self.register_buffer("high", torch.zeros(()))

    @torch.no_grad()
    def update(self, returns: torch.Tensor) -> None:
        """Fold the percentiles of ``returns`` (any shape) into the EMAs."""
        quantiles = torch.tensor([self.low_quantile, self.high_quantile], device=returns.device)
        low, high = torch.quantile(returns.detach().float().flatten(), quantiles)
        self.low.mul_(self.decay).add_((1.0 - self.decay) * low)
        self.high.mul_(self.decay).add_((1.0 - self.decay) * high)

    def scale(self) -> torch.Tensor:
        """max(limit, high - low), a scalar tensor."""
        return torch.clamp(self.high - self.low, min=self.limit)


class Rollout(NamedTuple):
    """An imagined trajectory s_0 .. s_H, time-major (see the module docstring)."""

    feat: torch.Tensor
    """Model features of s_0 .. s_H [H + 1, N, feat_dim]."""

    inputs: torch.Tensor
    """The actor's and critic's inputs in s_0 .. s_H [H + 1, N, policy_feat_dim]: the model features, with the gait
    clock appended when the policy has a generator (:meth:`ActorCritic.policy_inputs`)."""

    actions: torch.Tensor
    """The actor's outputs a_0 .. a_{H-1} [H, N, policy_dim] (with a gait generator, its parameters too; the world
    model was stepped with the joint targets they compose)."""

    rewards: torch.Tensor
    """Predicted rewards r_0 .. r_{H-1} [H, N]."""

    values: torch.Tensor
    """Critic values V(s_0) .. V(s_H) [H + 1, N]."""

    continues: torch.Tensor
    """Predicted continuation flags c_0 .. c_{H-1} [H, N]."""

    weight: torch.Tensor
    """Loss weights w_0 .. w_{H-1} [H, N]."""

    returns: torch.Tensor
    """Lambda-returns R_0 .. R_{H-1} [H, N]."""

    relabelled: torch.Tensor
    """Which rollouts [N] (bool) start from a relabelled command (:func:`relabel_commands`)."""

    disagreement: torch.Tensor | None
    """The ensemble's disagreement u_t on (s_t, a_t) [H, N] (:func:`imagined_rewards`), None without an ensemble."""


def imagined_rewards(
    world_model: WorldModel,
    feat: torch.Tensor,
    actions: torch.Tensor,
    penalty: float,
    tracking: ImaginedTracking | None = None,
    bonus: float = 0.0,
) -> tuple[torch.Tensor, torch.Tensor | None]:
    """Rewards r_t [H, N] of an imagined trajectory with features s_0 .. s_H [H + 1, N, F] and actions a_0 ..
    a_{H-1}, and the disagreement ensemble's u_t [H, N] on (s_t, a_t) (None when the world model has no ensemble;
    the penalty and the bonus must then be 0: the config checks it).

    r_t is read off s_{t+1} as the world model's ``behavior.reward_source`` says (:class:`BehaviorConfig`): the
    reward head's prediction (``head``); the tracking terms of the decoded observation of s_{t+1} against the
    state's command (``tracking``, the rollouts' :class:`~qwm_newton.learning.world_model.tracking.ImaginedTracking`)
    plus the head's prediction of the other terms (``decoded_tracking``); or the tracking terms alone
    (``decoded_tracking_only``). Minus ``penalty`` times max(0, u_t - 1), the excess of u_t over the ensemble's
    level on the replay (:mod:`~qwm_newton.learning.world_model.ensemble`): charging only the excess leaves the
    rewards of transitions like the replayed ones nearly as they are, where a penalty on u_t itself would lower every
    reward by ~lambda and so make an early predicted termination look better than going on. Plus ``bonus`` times
    u_t itself (:func:`charge_disagreement`)."""
    source = world_model.config.behavior.reward_source
    if (source == "head") != (tracking is None):
        raise ValueError(f"behavior.reward_source={source} takes {'no' if source == 'head' else 'the'} imagined tracking")
    after = feat[1:]
    if tracking is None:
        rewards = world_model.reward_head.mean(after)
    else:
        rewards = tracking.rewards(world_model.decoder.predict(after), world_model.rssm.feature_command(after))
        if source == "decoded_tracking":
            rewards = rewards + world_model.reward_head.mean(after)
    return charge_disagreement(world_model, rewards, feat, actions, penalty, bonus)


def charge_disagreement(
    world_model: WorldModel,
    rewards: torch.Tensor,
    feat: torch.Tensor,
    actions: torch.Tensor,
    penalty: float,
    bonus: float = 0.0,
) -> tuple[torch.Tensor, torch.Tensor | None]:
    """``rewards`` [H, N] of the imagined trajectory ``feat``, ``actions`` minus ``penalty`` x max(0, u_t - 1) plus
    ``bonus`` x u_t, and the ensemble's u_t [H, N] (None without an ensemble): :func:`imagined_rewards`' charge, for
    any rewards. The bonus is on u_t itself, not on its excess over the replay level: in imagination u_t runs at
    0.2-0.3 of that level (docs/notes.md, 2026-12-21), so an excess would almost never pay."""
    if world_model.ensemble is None:
        return rewards, None
    disagreement = world_model.ensemble.disagreement(feat[:-1], actions)
    if penalty > 0.0:
        rewards = rewards - penalty * (disagreement - 1.0).clamp_min(0.0)
    if bonus > 0.0:
        rewards = rewards + bonus * disagreement
    return rewards, disagreement


def relabel_commands(start: ModelState, share: float) -> tuple[ModelState, torch.Tensor]:
    """``start`` [N, ...] with a random ``share`` of its states given the command of another state of the
    batch (one random permutation, so the commands' distribution is kept), and the mask [N] of those states."""
    command = start["command"]
    n = command.shape[0]
    chosen = torch.rand(n, device=command.device) < share
    other = command[torch.randperm(n, device=command.device)]
    return {**start, "command": torch.where(chosen.unsqueeze(-1), other, command)}, chosen


class BehaviorOutput(NamedTuple):
    """Result of :meth:`ActorCritic.loss`."""

    actor_loss: torch.Tensor
    """Scalar actor loss (backpropagate into the actor only)."""

    critic_loss: torch.Tensor
    """Scalar critic loss (backpropagate into the critic only)."""

    metrics: dict[str, float]
    """``actor_loss``, ``critic_loss``, ``actor_entropy``, ``actor_std``, ``imag_reward``,
    ``imag_return``, ``imag_value``, ``imag_cont``, ``return_scale``, ``value_ev`` (the critic's explained
    variance of the imagined lambda-returns) and, with replayed data, ``replay_value_loss`` and
    ``replay_value_ev``."""


class ActorCritic(nn.Module):
    """Gaussian actor, critic (two-hot or symlog MSE), its slow EMA copy and the return normaliser."""

    def __init__(self, config: WorldModelConfig):
        super().__init__()
        self.config: BehaviorConfig = config.behavior
        b = config.behavior
        self.actor = GaussianActor(config.policy_feat_dim, config.policy_dim, b)
        heads = config.heads
        self.critic = scalar_head(
            b.critic_head, config.policy_feat_dim, b.critic_units, b.critic_layers, TwoHot(heads.num_bins, heads.bins_low, heads.bins_high)
        )
        self.gait = TrotGenerator(config.gait) if config.gait.enabled else None
        """The policy's gait generator (:class:`~qwm_newton.learning.world_model.config.GaitConfig`), None when off."""
        self.slow_critic = copy.deepcopy(self.critic)
        self.slow_critic.requires_grad_(False)
        self.return_normalizer = ReturnNormalizer(
            b.return_norm_decay, b.return_norm_low, b.return_norm_high, b.return_norm_limit
        )

    def policy(self, feat: torch.Tensor) -> torch.distributions.Independent:
        """Action distribution pi(. | inputs) over [..., policy_dim] (``feat``: :meth:`policy_inputs`)."""
        return self.actor(feat)

    def policy_inputs(self, feat: torch.Tensor, phase: torch.Tensor | None) -> torch.Tensor:
        """The actor's and critic's input [..., policy_feat_dim]: the model feature ``feat`` [..., feat_dim], with
        the clock of the gait phase ``phase`` [...] appended when the policy has a generator (else ``phase`` is
        unused)."""
        if self.gait is None:
            return feat
        if phase is None:
            raise ValueError("this policy has a gait generator; pass the gait phase")
        return torch.cat([feat, self.gait.clock(phase).to(feat.dtype)], -1)

    def joint_targets(self, action: torch.Tensor, phase: torch.Tensor | None, command: torch.Tensor | None = None,
                      shape: torch.Tensor | None = None) -> torch.Tensor:
        """The joint targets [..., action_dim] the actor's output ``action`` [..., policy_dim] commands at gait
        phase ``phase`` [...], velocity command ``command`` [..., 3] (read only by a generator that follows the
        command) and gait shape ``shape`` [..., 12] of the robots (read only by a shaped generator,
        :class:`~qwm_newton.learning.world_model.gait.TrotGenerator`): the output itself without a generator."""
        return action if self.gait is None else self.gait.joint_targets(action, phase, command, shape)

    def imagine_policy(
        self,
        world_model: WorldModel,
        start: ModelState,
        mu: torch.Tensor | None,
        start_phase: torch.Tensor | None,
        sample: Callable[[torch.Tensor], torch.Tensor],
        start_shape: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """Roll the world model ``horizon`` steps from ``start`` [N, ...] under the actor: ``sample`` maps the
        actor's inputs [N, policy_feat_dim] to its outputs, and the model is stepped with the joint targets they
        compose at each step's gait phase (from ``start_phase`` [N], advancing one step each; None without a
        generator) and for each start state's robot (its gait shape ``start_shape`` [N, 12], for a shaped generator).
        Returns the model features [H + 1, N, F], the actor's inputs [H + 1, N, F'], its outputs
        [H, N, policy_dim] and the joint targets [H, N, action_dim]."""
        horizon = self.config.horizon
        phases = None
        if self.gait is not None:
            if start_phase is None:
                raise ValueError("this policy has a gait generator; pass the start states' gait phases")
            steps = torch.arange(horizon + 1, device=start_phase.device, dtype=torch.float32).unsqueeze(-1)
            phases = torch.remainder(start_phase.float().unsqueeze(0) + self.gait.rate * steps, 2.0 * math.pi)
        outputs: list[torch.Tensor] = []

        def policy_fn(feat: torch.Tensor) -> torch.Tensor:
            phase = None if phases is None else phases[len(outputs)]
            action = sample(self.policy_inputs(feat, phase))
            outputs.append(action)
            return self.joint_targets(action, phase, world_model.rssm.feature_command(feat), start_shape)

        states, joint = world_model.rssm.imagine(policy_fn, start, mu, horizon)
        feat = world_model.rssm.feature(states)
        return feat, self.policy_inputs(feat, phases), torch.stack(outputs, 0), joint

    @torch.no_grad()
    def update_slow_critic(self, fraction: float | None = None) -> None:
        """slow <- (1 - f) slow + f critic, f = ``fraction`` or the configured one."""
        f = self.config.slow_critic_fraction if fraction is None else fraction
        for slow, fast in zip(self.slow_critic.parameters(), self.critic.parameters(), strict=True):
            slow.lerp_(fast, f)

    STATS = (
        "actor_loss",
        "critic_loss",
        "actor_entropy",
        "actor_std",
        "imag_reward",
        "imag_return",
        "imag_value",
        "imag_cont",
        "return_scale",
        "value_ev",
    )
    """Names of the metrics :meth:`loss` reports, in the order of :meth:`losses`' statistics; a world model with
    a disagreement ensemble adds ``imag_disagreement`` (the mean u_t of the rollout, :func:`imagined_rewards`)."""

    def loss(
        self,
        world_model: WorldModel,
        start: ModelState,
        mu: torch.Tensor | None,
        start_cont: torch.Tensor,
        replay: dict[str, torch.Tensor] | None = None,
        tracking: ImaginedTracking | None = None,
        start_phase: torch.Tensor | None = None,
        start_shape: torch.Tensor | None = None,
    ) -> BehaviorOutput:
        """Imagine from ``start`` [N, ...] (conditioned on ``mu`` [N, mu_dim]) and return both losses.

        ``start_cont`` [N] is 1 - is_terminal of the start states; they should be detached
        posterior states. Updates the return normaliser. The two losses touch disjoint
        parameters (the actor's, the critic's), so one backward pass of their sum restricted to
        those parameters gives each its own gradient. ``replay`` (``reward``, ``is_last``,
        ``is_terminal``, each [B, T] with B * T = N, the start states being the batch's posterior in
        [B, T] order) adds the critic's replay loss (module docstring). ``tracking``: the rollouts' tracking
        rewards when the world model computes them from decoded states (:func:`imagined_rewards`). ``start_phase``
        [N] and ``start_shape`` [N, 12]: the start states' gait phases and their robots' gait shapes, with a gait
        generator only (:meth:`imagine_policy`).
        """
        rollout = self.imagine(world_model, start, mu, start_cont, tracking, start_phase, start_shape)
        self.return_normalizer.update(rollout.returns)
        actor_loss, critic_loss, stats = self.losses(rollout, self.return_normalizer.scale())
        names = self.STATS + (("imag_disagreement",) if world_model.ensemble is not None else ())
        metrics = dict(zip(names, stats.float().cpu().tolist(), strict=True))
        if replay is not None and self.config.replay_value_scale > 0.0:
            observed = self.policy_inputs(world_model.rssm.feature(start), start_phase)  # before any relabelling
            replay_loss, replay_ev = self.replay_value_loss(rollout, replay, observed)
            critic_loss = critic_loss + self.config.replay_value_scale * replay_loss
            metrics["replay_value_loss"], metrics["replay_value_ev"] = (
                torch.stack([replay_loss, replay_ev]).detach().float().cpu().tolist()
            )
        return BehaviorOutput(actor_loss, critic_loss, metrics)

    def replay_value_loss(
        self, rollout: Rollout, replay: dict[str, torch.Tensor], observed: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """The critic's loss on the replayed posterior states (the start states of ``rollout``, whose critic inputs
        with their observed commands are ``observed`` [N, policy_feat_dim]) and its explained variance of the
        targets, both scalars (module docstring)."""
        b = self.config
        shape = replay["reward"].shape
        observed = observed.detach()
        relabelled = rollout.relabelled if b.command_relabel > 0.0 else None
        target = replay_value_targets(self.critic, rollout.returns[0].detach(), relabelled, observed, replay, b.lam, b.discount)
        feat = observed.reshape(*shape, -1)
        feat_in = feat[:, :-1]
        raw = self.critic(feat_in)
        with torch.no_grad():
            slow_target = self.slow_critic.mean(feat_in)
        per_step = self.critic.raw_loss(raw, target) + b.slow_critic_reg * self.critic.raw_loss(raw, slow_target)
        weight = 1.0 - replay["is_last"].float()[:, :-1]
        loss = (weight * per_step).mean()
        with torch.no_grad():
            kept = weight > 0.0
            ev = explained_variance(self.critic.decode(raw.detach())[kept], target[kept])
        return loss, ev

    def imagine(
        self,
        world_model: WorldModel,
        start: ModelState,
        mu: torch.Tensor | None,
        start_cont: torch.Tensor,
        tracking: ImaginedTracking | None = None,
        start_phase: torch.Tensor | None = None,
        start_shape: torch.Tensor | None = None,
    ) -> Rollout:
        """The imagined trajectory and its lambda-returns (tensors only: one ``torch.compile`` graph);
        ``start_phase`` [N] and ``start_shape`` [N, 12]: the start states' gait phases and gait shapes (with a gait
        generator only).

        The bootstrap values come from the critic with its parameters detached: with
        ``actor_gradient="dynamics"`` the actor's gradient flows through them into the states,
        never into the critic.
        """
        b = self.config
        dynamics = b.actor_gradient == "dynamics"
        start = {key: value.detach() for key, value in start.items()}
        relabelled = torch.zeros(start_cont.shape[0], dtype=torch.bool, device=start_cont.device)
        if b.command_relabel > 0.0:
            start, relabelled = relabel_commands(start, b.command_relabel)

        def sample(inputs: torch.Tensor) -> torch.Tensor:
            dist = self.actor(inputs.detach())
            return dist.rsample() if dynamics else dist.sample()

        critic_params = {name: param.detach() for name, param in self.critic.named_parameters()}
        with torch.set_grad_enabled(dynamics and torch.is_grad_enabled()):
            feat, inputs, actions, joint = self.imagine_policy(world_model, start, mu, start_phase, sample, start_shape)
            rewards, disagreement = imagined_rewards(world_model, feat, joint, b.disagreement_penalty, tracking, b.disagreement_bonus)
            values = self.critic.decode(torch.func.functional_call(self.critic, critic_params, (inputs,)))
        with torch.no_grad():
            continues = world_model.cont_head.mode(feat[1:])
            flags = torch.cat([start_cont.float().unsqueeze(0), continues], 0)
            weight = (torch.cumprod(b.discount * flags, 0) / b.discount)[:-1]
        returns = lambda_returns(rewards, values[:-1], continues, values[-1], b.lam, b.discount)
        return Rollout(feat, inputs, actions, rewards, values, continues, weight, returns, relabelled, disagreement)

    def losses(self, rollout: Rollout, scale: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Actor loss, critic loss and the detached :data:`STATS` values of a rollout, advantages
        divided by ``scale`` (tensors only: one ``torch.compile`` graph)."""
        b = self.config
        dynamics = b.actor_gradient == "dynamics"
        returns, values, weight = rollout.returns, rollout.values, rollout.weight
        advantage = (returns - values[:-1].detach()) / scale

        feat_in = rollout.inputs[:-1].detach()
        dist = self.actor(feat_in)
        entropy = dist.entropy()
        # dynamics: the advantage itself carries the gradient; reinforce: score function times sg(advantage)
        objective = advantage if dynamics else dist.log_prob(rollout.actions.detach()) * advantage.detach()
        actor_loss = -(weight * (objective + b.entropy_coef * entropy)).mean()

        target = returns.detach()
        critic_raw = self.critic(feat_in)
        with torch.no_grad():
            slow_target = self.slow_critic.mean(feat_in)
        critic = self.critic
        critic_per_step = critic.raw_loss(critic_raw, target) + b.slow_critic_reg * critic.raw_loss(critic_raw, slow_target)
        critic_loss = (weight * critic_per_step).mean()
        stats = torch.stack(
            [
                actor_loss,
                critic_loss,
                entropy.mean(),
                dist.base_dist.scale.mean(),
                rollout.rewards.mean(),
                returns.mean(),
                values.mean(),
                rollout.continues.mean(),
                scale,
                explained_variance(values[:-1], returns),
                *([] if rollout.disagreement is None else [rollout.disagreement.mean()]),
            ]
        ).detach()
        return actor_loss, critic_loss, stats


class PPORollout(NamedTuple):
    """Imagined rollouts for :func:`ppo_update`, flattened over time and starts ([H * N, ...])."""

    inputs: torch.Tensor
    """The actor's and critic's inputs in s_0 .. s_{H-1} (:meth:`ActorCritic.policy_inputs`)."""
    actions: torch.Tensor
    """The actor's outputs a_t sampled in s_t."""
    log_prob: torch.Tensor
    """log pi_old(a_t | s_t)."""
    advantages: torch.Tensor
    """GAE advantages."""
    returns: torch.Tensor
    """Value targets (advantages + values)."""
    alive: torch.Tensor
    """1 until the continuation head predicts a termination (and for a non-terminal start), else 0."""
    rewards: torch.Tensor
    """Predicted rewards r_t [H, N] (for the metrics)."""
    values: torch.Tensor
    """Critic values V(s_t) [H + 1, N] (for the metrics)."""
    disagreement: torch.Tensor | None = None
    """The ensemble's disagreement u_t [H, N] (for the metrics; :func:`imagined_rewards`), None without one."""
    replay_inputs: torch.Tensor | None = None
    """The critic's inputs in the replayed posterior states that carry a target [M, F'] (the start states with
    their observed commands, an episode's last step left out), None without the replay loss."""
    replay_targets: torch.Tensor | None = None
    """Their lambda-returns of the real rewards bootstrapped with the imagined returns [M]
    (:func:`replay_lambda_returns`), None without the replay loss."""
    robots: torch.Tensor | None = None
    """Robot index of each sample [H * N] (its start state's), None when the batch gives none."""


def gae_advantages(rewards: torch.Tensor, values: torch.Tensor, continues: torch.Tensor, discount: float, lam: float) -> torch.Tensor:
    """Generalised advantage estimates A_0 .. A_{H-1} [H, ...] of rewards r_t [H, ...] (on arriving at s_{t+1}),
    values V(s_0) .. V(s_H) [H + 1, ...] and continuation flags c_t of s_{t+1} [H, ...]:
    A_t = delta_t + gamma lam c_t A_{t+1}, delta_t = r_t + gamma c_t V(s_{t+1}) - V(s_t)."""
    advantages = torch.zeros_like(rewards)
    last = torch.zeros_like(rewards[0])
    for t in reversed(range(rewards.shape[0])):
        delta = rewards[t] + discount * continues[t] * values[t + 1] - values[t]
        last = delta + discount * lam * continues[t] * last
        advantages[t] = last
    return advantages


@torch.no_grad()
def ppo_rollout(ac: ActorCritic, world_model: WorldModel, start: ModelState, mu: torch.Tensor | None,
                start_cont: torch.Tensor, tracking: ImaginedTracking | None = None,
                start_phase: torch.Tensor | None = None,
                replay: dict[str, torch.Tensor] | None = None, start_shape: torch.Tensor | None = None,
                start_robot: torch.Tensor | None = None) -> PPORollout:
    """Imagine ``horizon`` steps from ``start`` [N, ...] with the current (sampling) policy, and the GAE advantages
    of the imagined rewards (:func:`imagined_rewards`, ``tracking`` as there) under the critic (the behaviour
    config's ``ppo_discount`` and ``lam``); ``start_phase`` [N] and ``start_shape`` [N, 12]: the start states' gait
    phases and gait shapes (with a generator only).

    ``replay`` (``reward``, ``is_last``, ``is_terminal``, each [B, T] with B * T = N, ``start`` being the batch's
    posterior in [B, T] order), with ``ppo_replay_value_scale`` > 0, adds the critic's replay targets: the
    lambda-returns of the real rewards along each sequence bootstrapped with the imagined return from every
    state (a relabelled state with the critic's value under its observed command), as DreamerV3's replay loss
    (:meth:`ActorCritic.replay_value_loss`): they tie the critic to what the robot really earned.
    ``start_robot`` [N]: the start states' robot indices (each robot's advantage std in the metrics)."""
    b = ac.config
    state = {key: value.detach() for key, value in start.items()}
    relabelled = None
    if b.command_relabel > 0.0:
        state, relabelled = relabel_commands(state, b.command_relabel)
    feat, inputs, actions, joint = ac.imagine_policy(world_model, state, mu, start_phase, lambda x: ac.actor(x).sample(), start_shape)
    log_prob = ac.actor(inputs[:-1]).log_prob(actions)
    rewards, disagreement = imagined_rewards(world_model, feat, joint, b.disagreement_penalty, tracking, b.disagreement_bonus)
    continues = world_model.cont_head.mode(feat[1:]).float()
    values = ac.critic.mean(inputs)
    advantages = gae_advantages(rewards, values, continues, b.ppo_discount, b.lam)
    alive = torch.cumprod(torch.cat([start_cont.float().unsqueeze(0), continues[:-1]], 0), 0)
    replay_inputs = replay_targets = None
    if replay is not None and b.ppo_replay_value_scale > 0.0:
        observed = ac.policy_inputs(world_model.rssm.feature(start), start_phase).detach()  # the observed commands
        target = replay_value_targets(ac.critic, advantages[0] + values[0], relabelled, observed, replay, b.lam, b.ppo_discount)
        shape = replay["reward"].shape
        kept = ~replay["is_last"].bool()[:, :-1]
        replay_inputs, replay_targets = observed.reshape(*shape, -1)[:, :-1][kept], target[kept]
    flat = lambda x: x.flatten(0, 1)  # noqa: E731
    robots = None if start_robot is None else start_robot.long().repeat(advantages.shape[0])  # flat's [H * N] order
    return PPORollout(flat(inputs[:-1]), flat(actions), flat(log_prob), flat(advantages),
                      flat(advantages + values[:-1]), flat(alive), rewards, values, disagreement,
                      replay_inputs, replay_targets, robots)


def metrics_by_robot(rollout: PPORollout) -> dict[str, float]:
    """Per robot r of ``rollout``, over its live samples:

    * ``advantage_std_<r>``: the std of its advantages before their normalisation. Every robot's advantages in a
      minibatch share one std, so a robot whose advantages are a fraction of the others' gets that fraction of the
      actor's gradient, and one whose advantages run away takes the others' (bench/advantage_scales.py measures a
      checkpoint's);
    * ``imag_return_<r>``: the mean of its value targets, ``imag_return`` per robot: the robot whose imagined return
      runs away is the one the actor exploits the model on (docs/notes.md, 2026-12-24: c7's ANYmals)."""
    if rollout.robots is None:
        return {}
    robots, groups = torch.unique(rollout.robots, return_inverse=True)
    n = len(robots)
    alive = rollout.alive
    mass = torch.zeros(n, device=alive.device).index_add_(0, groups, alive).clamp_min(1e-12)
    mean = torch.zeros(n, device=alive.device).index_add_(0, groups, rollout.advantages * alive) / mass
    var = torch.zeros(n, device=alive.device).index_add_(0, groups, (rollout.advantages - mean[groups]).pow(2) * alive) / mass
    returns = torch.zeros(n, device=alive.device).index_add_(0, groups, rollout.returns * alive) / mass
    table = torch.stack([var.sqrt(), returns]).cpu().tolist()  # one host read
    ids = robots.tolist()
    return {
        **{f"advantage_std_{int(r)}": float(v) for r, v in zip(ids, table[0], strict=True)},
        **{f"imag_return_{int(r)}": float(v) for r, v in zip(ids, table[1], strict=True)},
    }


def ppo_update(ac: ActorCritic, rollout: PPORollout, actor_optimizer, critic_optimizer, actor_clip: float,
               critic_clip: float, generator: torch.Generator | None = None) -> dict[str, float]:
    """``ppo_epochs`` x ``ppo_minibatches`` clipped-surrogate steps of the actor and value-regression steps of the
    critic on ``rollout`` (advantages normalised per minibatch over its live samples, as rsl_rl does); with the
    rollout's replay targets (:func:`ppo_rollout`), each step's critic loss adds ``ppo_replay_value_scale`` times the
    mean loss on one minibatch of them. Returns the means of the ``behavior/*`` metrics over the steps, and with
    replay targets ``replay_value_loss`` and ``replay_value_ev`` (the critic's explained variance of them after
    the update)."""
    b = ac.config
    n = rollout.inputs.shape[0]
    anchored = b.ppo_replay_value_scale > 0.0 and rollout.replay_targets is not None and rollout.replay_targets.numel() > 0
    names = ("actor_loss", "critic_loss", "actor_entropy", "clip_fraction", "approx_kl") + (("replay_value_loss",) if anchored else ())
    sums = torch.zeros(len(names), device=rollout.inputs.device)  # read on the host once, after the last step
    steps = 0
    for _ in range(b.ppo_epochs):
        order = torch.randperm(n, generator=generator).to(rollout.inputs.device)
        replay_chunks: tuple[torch.Tensor, ...] = ()
        if anchored:
            m = rollout.replay_targets.shape[0]
            replay_chunks = torch.randperm(m, generator=generator).to(rollout.inputs.device).chunk(b.ppo_minibatches)
        for index, chunk in enumerate(order.chunk(b.ppo_minibatches)):
            alive = rollout.alive[chunk]
            weight = alive / alive.sum().clamp_min(1.0)
            adv = rollout.advantages[chunk]
            mean = (adv * weight).sum()
            std = ((adv - mean).pow(2) * weight).sum().sqrt().clamp_min(1e-8)
            adv = (adv - mean) / std
            dist = ac.actor(rollout.inputs[chunk])
            log_ratio = dist.log_prob(rollout.actions[chunk]) - rollout.log_prob[chunk]
            ratio = log_ratio.exp()
            surrogate = torch.min(ratio * adv, ratio.clamp(1.0 - b.ppo_clip, 1.0 + b.ppo_clip) * adv)
            entropy = dist.entropy()
            actor_loss = -((surrogate + b.ppo_entropy_coef * entropy) * weight).sum()
            critic_loss = (ac.critic.loss(rollout.inputs[chunk], rollout.returns[chunk]) * weight).sum()
            replay_loss = None
            if anchored:
                rows = replay_chunks[index % len(replay_chunks)]
                replay_loss = ac.critic.loss(rollout.replay_inputs[rows], rollout.replay_targets[rows]).mean()
                critic_loss = critic_loss + b.ppo_replay_value_scale * replay_loss
            actor_optimizer.zero_grad(set_to_none=True)
            critic_optimizer.zero_grad(set_to_none=True)
            (actor_loss + critic_loss).backward()
            nn.utils.clip_grad_norm_(ac.actor.parameters(), actor_clip)
            nn.utils.clip_grad_norm_(ac.critic.parameters(), critic_clip)
            actor_optimizer.step()
            critic_optimizer.step()
            with torch.no_grad():
                sums += torch.stack([
                    actor_loss,
                    critic_loss,
                    (entropy * weight).sum(),
                    (((ratio - 1.0).abs() > b.ppo_clip).float() * weight).sum(),
                    (((ratio - 1.0) - log_ratio) * weight).sum(),
                    *([] if replay_loss is None else [replay_loss]),
                ])
            steps += 1
    metrics = dict(zip(names, (sums / steps).cpu().tolist(), strict=True))
    with torch.no_grad():
        std = ac.actor(rollout.inputs[: min(n, 4096)]).base_dist.scale.mean()
    metrics.update({
        "actor_std": float(std),
        "imag_reward": float(rollout.rewards.mean()),
        "imag_return": float(rollout.returns.mean()),
        "imag_value": float(rollout.values.mean()),
        "value_ev": float(explained_variance(rollout.values[:-1].flatten(), rollout.returns)),
        **metrics_by_robot(rollout),
    })
    if rollout.disagreement is not None:
        metrics["imag_disagreement"] = float(rollout.disagreement.mean())
    if anchored:
        with torch.no_grad():
            rows = slice(0, min(rollout.replay_targets.shape[0], 4096))
            fitted = ac.critic.mean(rollout.replay_inputs[rows])
        metrics["replay_value_ev"] = float(explained_variance(fitted, rollout.replay_targets[rows]))
    return metrics
