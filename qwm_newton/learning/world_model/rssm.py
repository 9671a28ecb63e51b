"""The morphology-conditioned recurrent state-space model (paper appendix, "RSSM Dynamics").

A model state is a dict of tensors:

* ``deter`` [..., deter]: the GRU state h_t;
* ``stoch`` [..., stoch, classes]: the one-hot categorical sample z_t;
* ``logits`` [..., stoch, classes]: the raw logits z_t was drawn from (before unimix);
* ``command`` [..., command_dim], only when the command is an input (``command_dim`` > 0): the velocity
  command c_t observed with the posterior, which a prior step carries over unchanged (the command is
  exogenous: the robot's dynamics do not depend on it, and imagination holds it fixed).

Recurrent step:  x = MLP([flatten(z_{t-1}), a_{t-1}, mu]);  h_t = GRUCell(x, h_{t-1}).
Prior:           logits = Linear(MLP(h_t)).
Posterior:       logits = Linear(MLP([h_t, e_t])).

mu enters the GRU input MLP at every step when the RSSM is conditioned on it. Actions enter
unchanged, or clipped to +-``RSSMConfig.action_clip`` when that is set. The feature every head reads is
[h_t, flatten(z_t)], with c_t appended when the command is an input.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import nn

from qwm_newton.learning.world_model.config import RSSMConfig
from qwm_newton.learning.world_model.distributions import UnimixCategorical
from qwm_newton.learning.world_model.networks import mlp

ModelState = dict[str, torch.Tensor]
"""A model state: ``deter``, ``stoch`` and ``logits`` tensors sharing their leading dims."""


def stack_states(states: list[ModelState], dim: int) -> ModelState:
    """Stack per-step states along a new time dimension ``dim``."""
    return {key: torch.stack([state[key] for state in states], dim) for key in states[0]}


class RSSM(nn.Module):
    """Recurrent state-space model with discrete latents and optional mu re-injection."""

    def __init__(
        self, config: RSSMConfig, embed_dim: int, action_dim: int, mu_dim: int, use_mu: bool, command_dim: int = 0
    ):
        super().__init__()
        self.command_dim = command_dim
        self.deter = config.deter
        self.stoch = config.stoch
        self.classes = config.classes
        self.unimix = config.unimix
        self.action_clip = config.action_clip
        self.action_dim = action_dim
        self.use_mu = use_mu
        stoch_flat = config.stoch * config.classes
        self.img_in = mlp(stoch_flat + action_dim + (mu_dim if use_mu else 0), config.hidden, 1)
        self.gru = nn.GRUCell(config.hidden, config.deter)
        self.prior_net = nn.Sequential(mlp(config.deter, config.hidden, 1), nn.Linear(config.hidden, stoch_flat))
        self.post_net = nn.Sequential(
            mlp(config.deter + embed_dim, config.hidden, 1), nn.Linear(config.hidden, stoch_flat)
        )

    @property
    def feat_dim(self) -> int:
        """Size of :meth:`feature`."""
        return self.deter + self.stoch * self.classes + self.command_dim

    def initial(self, batch_size: int) -> ModelState:
        """All-zero state for ``batch_size`` sequences (the state every episode starts from)."""
        device = self.gru.weight_hh.device
        state = {
            "deter": torch.zeros(batch_size, self.deter, device=device),
            "stoch": torch.zeros(batch_size, self.stoch, self.classes, device=device),
            "logits": torch.zeros(batch_size, self.stoch, self.classes, device=device),
        }
        if self.command_dim:
            state["command"] = torch.zeros(batch_size, self.command_dim, device=device)
        return state

    def feature(self, state: ModelState) -> torch.Tensor:
        """feat = [h, flatten(z)] (and c when the command is an input), [..., :attr:`feat_dim`]."""
        stoch = state["stoch"]
        parts = [state["deter"], stoch.reshape(*stoch.shape[:-2], -1).to(state["deter"].dtype)]
        if self.command_dim:
            parts.append(state["command"].to(state["deter"].dtype))
        return torch.cat(parts, -1)

    def feature_command(self, feat: torch.Tensor) -> torch.Tensor | None:
        """The command c_t [..., command_dim] a :meth:`feature` ends with, None when the command is not an input."""
        return feat[..., -self.command_dim :] if self.command_dim else None

    def distribution(self, logits: torch.Tensor) -> UnimixCategorical:
        """The latent distribution of ``logits`` [..., stoch, classes], with unimix."""
        return UnimixCategorical(logits, self.unimix)

    def _latent(self, logits_flat: torch.Tensor, sample: bool) -> tuple[torch.Tensor, torch.Tensor]:
        logits = logits_flat.reshape(*logits_flat.shape[:-1], self.stoch, self.classes)
        dist = self.distribution(logits)
        return (dist.sample() if sample else dist.mode()), logits

    def _recur(self, state: ModelState, action: torch.Tensor, mu: torch.Tensor | None) -> torch.Tensor:
        """h_t = GRU(MLP([z_{t-1}, a_{t-1}, mu]), h_{t-1})."""
        stoch = state["stoch"]
        if self.action_clip is not None:
            action = action.clamp(-self.action_clip, self.action_clip)
        parts = [stoch.reshape(*stoch.shape[:-2], -1), action]
        if self.use_mu:
            if mu is None:
                raise ValueError("this RSSM is conditioned on mu; pass the morphology vector")
            parts.append(mu)
        x = self.img_in(torch.cat([p.to(action.dtype) for p in parts], -1))
        return self.gru(x, state["deter"].to(x.dtype))

    def _prior(self, deter: torch.Tensor, sample: bool) -> ModelState:
        stoch, logits = self._latent(self.prior_net(deter), sample)
        return {"deter": deter, "stoch": stoch, "logits": logits}

    def _posterior(self, deter: torch.Tensor, embed: torch.Tensor, sample: bool, command: torch.Tensor | None) -> ModelState:
        post_logits = self.post_net(torch.cat([deter, embed.to(deter.dtype)], -1))
        stoch, logits = self._latent(post_logits, sample)
        return self._with_command({"deter": deter, "stoch": stoch, "logits": logits}, command)

    def _with_command(self, state: ModelState, command: torch.Tensor | None) -> ModelState:
        """``state`` with its ``command`` key when the command is an input (which then must be given)."""
        if self.command_dim:
            if command is None:
                raise ValueError("this RSSM takes the velocity command as an input; pass it")
            state["command"] = command.float()
        return state

    @staticmethod
    def _reset(state: ModelState, prev_action: torch.Tensor, is_first: torch.Tensor) -> tuple[ModelState, torch.Tensor]:
        """Zero the state and previous action where ``is_first`` (the episode starts from :meth:`initial`).

        Only ``deter`` and ``stoch`` carry over into the next step; ``logits`` are dropped."""
        keep = (~is_first.bool()).to(prev_action.dtype)
        state = {"deter": state["deter"] * keep.unsqueeze(-1), "stoch": state["stoch"] * keep.view(-1, 1, 1)}
        return state, prev_action * keep.unsqueeze(-1)

    def img_step(
        self, state: ModelState, action: torch.Tensor, mu: torch.Tensor | None, sample: bool = True
    ) -> ModelState:
        """Prior state after taking ``action`` [N, action_dim] in ``state``; ``mu`` [N, mu_dim]. The command
        (when an input) is carried over from ``state``."""
        return self._with_command(self._prior(self._recur(state, action, mu), sample), state.get("command"))

    def obs_step(
        self,
        state: ModelState,
        prev_action: torch.Tensor,
        embed: torch.Tensor,
        mu: torch.Tensor | None,
        is_first: torch.Tensor,
        sample: bool = True,
        command: torch.Tensor | None = None,
    ) -> tuple[ModelState, ModelState]:
        """One filtering step; returns (posterior, prior) at time t.

        ``state`` is the posterior at t-1 and ``prev_action`` [N, action_dim] the action taken
        there; where ``is_first`` [N] is true both are reset to zero first, so the episode
        starts from :meth:`initial`. ``command`` [N, command_dim]: the command observed at t (needed
        when the command is an input; both states carry it).
        """
        post = self.post_step(state, prev_action, embed, mu, is_first, sample, command)
        return post, self._with_command(self._prior(post["deter"], sample), command)

    def post_step(
        self,
        state: ModelState,
        prev_action: torch.Tensor,
        embed: torch.Tensor,
        mu: torch.Tensor | None,
        is_first: torch.Tensor,
        sample: bool = True,
        command: torch.Tensor | None = None,
    ) -> ModelState:
        """The posterior of :meth:`obs_step` alone: the recurrent part of filtering (the body of the
        :meth:`observe` loop)."""
        state, prev_action = self._reset(state, prev_action, is_first)
        return self._posterior(self._recur(state, prev_action, mu), embed, sample, command)

    def observe(
        self,
        embed: torch.Tensor,
        prev_action: torch.Tensor,
        mu: torch.Tensor | None,
        is_first: torch.Tensor,
        state: ModelState | None = None,
        sample: bool = True,
        command: torch.Tensor | None = None,
    ) -> tuple[ModelState, ModelState]:
        """Filter a [B, T] sequence; returns (posterior, prior) states with [B, T, ...] tensors.

        ``embed`` [B, T, E]; ``prev_action`` [B, T, A] where ``prev_action[:, t]`` is the action
        taken before observation t; ``mu`` [B, T, M] or [B, M] (or None when unconditioned);
        ``is_first`` [B, T] resets the state; ``state`` is the posterior before step 0
        (default :meth:`initial`); ``command`` [B, T, command_dim] when the command is an input. Only the posterior is recurrent, so the loop runs the GRU and
        the posterior and the prior is computed once for all steps afterwards: the same states as
        :meth:`obs_step` step by step (the prior latents are sampled from the same logits).
        """
        batch, steps = embed.shape[:2]
        if state is None:
            state = self.initial(batch)
        posts: list[ModelState] = []
        for t in range(steps):
            mu_t = None if mu is None else (mu[:, t] if mu.dim() == 3 else mu)
            command_t = None if command is None else command[:, t]
            state = self.post_step(state, prev_action[:, t], embed[:, t], mu_t, is_first[:, t], sample, command_t)
            posts.append(state)
        post = stack_states(posts, 1)
        return post, self._with_command(self._prior(post["deter"], sample), post.get("command"))

    def imagine(
        self,
        policy_fn: Callable[[torch.Tensor], torch.Tensor],
        start_state: ModelState,
        mu: torch.Tensor | None,
        horizon: int,
    ) -> tuple[ModelState, torch.Tensor]:
        """Roll the prior forward ``horizon`` steps from ``start_state`` [N, ...].

        ``policy_fn`` maps a feature [N, F] to an action [N, A]. Returns the states
        s_0 .. s_H (time-major, [H + 1, N, ...], s_0 = ``start_state``) and the actions
        a_0 .. a_{H-1} ([H, N, A], a_t taken in s_t).
        """
        states = [start_state]
        actions = []
        state = start_state
        for _ in range(horizon):
            action = policy_fn(self.feature(state))
            state = self.img_step(state, action, mu)
            actions.append(action)
            states.append(state)
        return stack_states(states, 0), torch.stack(actions, 0)
