"""QWMAgent: world model + actor-critic + ARN + optimisers, for training and data collection.

One :meth:`QWMAgent.train_step` on a replay batch (layout in :mod:`qwm_newton.learning.world_model.model`,
plus ``robot_index`` [B, T] when ARN is on):

1. rewards (and their tracking parts, ``tracking_reward``) times ``config.reward_scale``; then ARN (if on):
   measure the per-robot percentile range of the batch's rewards (or returns, ``config.arn.statistic``),
   update sigma_R, and divide both by max(1, sigma_R[robot]);
2. one world-model update on the (normalised) batch;
3. one actor and one critic update on imagined rollouts from every posterior state (with
   ``behavior.reward_source`` other than ``head``, the rollouts' tracking rewards come from the decoded states:
   the agent then needs the cohort's :class:`~qwm_newton.learning.world_model.tracking.TrackingTerms`);
4. the slow critic's EMA step.

Optimisers are Adam(W) with DreamerV3's first-version settings and global-norm clipping
(:class:`~qwm_newton.learning.world_model.config.OptimConfig`); torch has no LaProp and Adam is
what DreamerV3 shipped with until 2024.

Data parallel (``distributed=`` a :class:`~qwm_newton.learning.distributed.DistributedContext` with several
ranks; each rank trains on a batch of its own replay):

* ARN sees the global batch: the return samples and robot indices of every rank are all-gathered
  before the percentile range is measured, so sigma_R is the statistic a single process would
  compute on the concatenated batch, and it is identical on every rank;
* every gradient (world model, actor, critic) is averaged over the ranks after its backward pass
  and before clipping and the optimiser step (:meth:`DistributedContext.average_gradients`), so
  every rank clips the same gradient and steps identical optimisers: parameters stay identical.

Why not ``torch.nn.parallel.DistributedDataParallel``: DDP arms its gradient reducer in
``forward()``, but the agent's losses are other methods (``WorldModel.loss``,
``ActorCritic.loss``), the actor's loss is backpropagated through the world model with
``backward(inputs=actor_params)`` and the three optimisers take three backward passes; wrapping
those in DDP needs forward shims and ``find_unused_parameters``. Averaging the gradients
explicitly (bucketed flat all-reduces, as rsl_rl's PPO does) has DDP's semantics (the mean of
the per-rank gradients reaches the optimiser) without that machinery; what it gives up is DDP's
overlap of communication with the backward pass.
"""

from __future__ import annotations

import contextlib

import torch
from torch import nn

from qwm_newton.errors import QwmInputError
from qwm_newton.learning.arn import AdaptiveRewardNormalizer, sequence_returns
from qwm_newton.learning.world_model.behavior import ActorCritic
from qwm_newton.learning.world_model.config import WorldModelConfig
from qwm_newton.learning.world_model.model import WorldModel
from qwm_newton.learning.world_model.tracking import ImaginedTracking, TrackingTerms

AgentState = dict[str, torch.Tensor]
"""Per-env collection state: the posterior ``deter``, ``stoch``, ``logits`` (and ``command``, when the command
is an input of the model), the last ``action`` (the joint targets taken) and, when the policy has a gait generator,
the ``gait_phase`` [N] it was taken at."""


class QWMAgent:
    """Trains the QWM world model and its policy; acts in vectorised environments."""

    def __init__(
        self,
        config: WorldModelConfig,
        device: torch.device | str = "cpu",
        distributed=None,
        tracking: TrackingTerms | None = None,
    ):
        self.config = config
        self.device = torch.device(device)
        self.distributed = distributed
        """:class:`~qwm_newton.learning.distributed.DistributedContext` of a data-parallel run, or None (one process)."""
        self.tracking = None if tracking is None else tracking.to(self.device)
        """The cohort's tracking terms (robot index order), on the agent's device: what imagination needs when
        ``behavior.reward_source`` is not ``head`` (an agent that only acts, e.g. in ``qwm eval``, needs none)."""
        self.world_model = WorldModel(config).to(self.device)
        self.actor_critic = ActorCritic(config).to(self.device)
        self.reward_normalizer = (
            AdaptiveRewardNormalizer(config.num_robots, config.arn.momentum, config.arn.low, config.arn.high).to(
                self.device
            )
            if config.ablation.use_arn
            else None
        )
        o = config.optim
        ppo = config.behavior.algorithm == "ppo"
        actor_lr = config.behavior.ppo_learning_rate if ppo else o.actor_lr
        critic_lr = config.behavior.ppo_learning_rate if ppo else o.critic_lr
        self.world_model_optimizer = torch.optim.AdamW(
            self.world_model.parameters(), lr=o.world_model_lr, eps=o.world_model_eps, weight_decay=o.weight_decay
        )
        self.actor_optimizer = torch.optim.AdamW(
            self.actor_critic.actor.parameters(), lr=actor_lr, eps=o.actor_eps, weight_decay=o.weight_decay
        )
        self.critic_optimizer = torch.optim.AdamW(
            self.actor_critic.critic.parameters(), lr=critic_lr, eps=o.critic_eps, weight_decay=o.weight_decay
        )
        self.train_steps = 0
        """Completed :meth:`train_step` calls."""
        self._cudagraphs = False
        """Whether the update was compiled with CUDA graphs (see :meth:`compile`)."""

    def compile(self, mode: str = "default", backend: str = "inductor") -> None:
        """``torch.compile`` the update: the world-model loss (:meth:`compile_world_model`) and the
        actor-critic's imagination and losses (:meth:`compile_behavior`), one graph each, weights shared.
        ``mode`` as ``torch.compile``'s: "default", "reduce-overhead" (CUDA graphs), "max-autotune"."""
        torch_mode = None if mode == "default" else mode
        self.compile_world_model(backend, torch_mode)
        self.compile_behavior(backend, torch_mode)

    def uncompile(self) -> None:
        """Undo :meth:`compile`, :meth:`compile_world_model`, :meth:`compile_behavior` and
        :meth:`compile_rssm`: every replaced method is the module's own again."""
        replaced = (
            (self.world_model.rssm, ("img_step", "post_step")),
            (self.world_model, ("loss_terms",)),
            (self.actor_critic, ("imagine", "losses")),
        )
        for module, names in replaced:
            for name in names:
                module.__dict__.pop(name, None)
        self._cudagraphs = False

    def compile_world_model(self, backend: str = "inductor", mode: str | None = None) -> None:
        """Replace the world model's ``loss_terms`` with a ``torch.compile``d version (weights shared);
        ``mode`` as ``torch.compile``'s (e.g. "reduce-overhead" for CUDA graphs)."""
        self.world_model.loss_terms = torch.compile(self.world_model.loss_terms, backend=backend, mode=mode, dynamic=False)
        self._cudagraphs = self._cudagraphs or mode == "reduce-overhead"

    def compile_behavior(self, backend: str = "inductor", mode: str | None = None) -> None:
        """Replace the actor-critic's ``imagine`` (the imagined rollout and its returns) and ``losses``
        with ``torch.compile``d versions (weights shared); the return normaliser's update between
        them stays eager. ``mode`` as ``torch.compile``'s."""
        ac = self.actor_critic
        ac.imagine = torch.compile(ac.imagine, backend=backend, mode=mode, dynamic=False)
        ac.losses = torch.compile(ac.losses, backend=backend, mode=mode, dynamic=False)
        self._cudagraphs = self._cudagraphs or mode == "reduce-overhead"

    def compile_rssm(self, backend: str = "inductor") -> None:
        """Replace the RSSM's ``img_step`` and ``post_step`` (the bodies of the imagine and observe loops;
        ``obs_step`` calls both) with ``torch.compile``d versions (weights shared)."""
        rssm = self.world_model.rssm
        rssm.img_step = torch.compile(rssm.img_step, backend=backend, dynamic=False)
        rssm.post_step = torch.compile(rssm.post_step, backend=backend, dynamic=False)

    def _autocast(self) -> contextlib.AbstractContextManager:
        enabled = self.config.optim.bf16_autocast and self.device.type == "cuda"
        if not enabled:
            return contextlib.nullcontext()
        return torch.autocast(device_type=self.device.type, dtype=torch.bfloat16)

    def _modules(self) -> dict[str, nn.Module]:
        modules: dict[str, nn.Module] = {"world_model": self.world_model, "actor_critic": self.actor_critic}
        if self.reward_normalizer is not None:
            modules["reward_normalizer"] = self.reward_normalizer
        return modules

    def _optimizers(self) -> dict[str, torch.optim.Optimizer]:
        return {
            "world_model": self.world_model_optimizer,
            "actor": self.actor_optimizer,
            "critic": self.critic_optimizer,
        }

    @property
    def _dist(self):
        return self.distributed if self.distributed is not None and self.distributed.is_distributed else None

    def _average_gradients(self, params) -> None:
        if self._dist is not None:
            self._dist.average_gradients(params)

    def synchronize(self) -> None:
        """Copy rank 0's parameters and buffers (networks, ARN) to every rank; no-op with one process."""
        if self._dist is not None:
            self._dist.broadcast_modules(self._modules().values())

    def train_step(self, batch: dict[str, torch.Tensor]) -> dict[str, float]:
        """One world-model and one actor-critic update; returns float metrics.

        ``batch`` keys: ``obs``, ``action``, ``reward``, ``is_first``, ``is_terminal``, ``mu``
        (when the model uses mu), ``robot_index`` (when ARN is on or the tracking rewards are decoded) and
        ``tracking_reward`` (when ``behavior.reward_source`` is not ``head``), ``gait_phase`` (when the policy has a
        gait generator) and ``gait_shape`` (when that generator is shaped to each robot: its robot's
        :func:`~qwm_newton.robots.gait_shape.gait_shape`), each [B, T, ...];
        ``is_last`` adds the critic's replay loss; other keys are ignored. Metric names are grouped as
        ``model/*``, ``behavior/*``, ``optim/*`` and ``arn/*``. The three parts are also public:
        :meth:`prepare_batch`, :meth:`update_world_model`, :meth:`update_behavior`.
        """
        if self._cudagraphs:  # a new step: the graphs' outputs of the last one may be overwritten
            torch.compiler.cudagraph_mark_step_begin()
        batch, metrics = self.prepare_batch(batch)
        posterior, model_metrics = self.update_world_model(batch)
        metrics.update(model_metrics)
        metrics.update(self.update_behavior(batch, posterior))
        self.train_steps += 1
        if self.train_steps % self.config.behavior.slow_critic_every == 0:
            self.actor_critic.update_slow_critic()
        # the world model's gradient norm is read here, after the behaviour step is queued, not between the two
        metrics["optim/model_grad_norm"] = float(metrics["optim/model_grad_norm"])
        return metrics

    def prepare_batch(
        self, batch: dict[str, torch.Tensor], update_statistics: bool = True
    ) -> tuple[dict[str, torch.Tensor], dict[str, float]]:
        """The batch on the agent's device with its rewards times ``config.reward_scale`` and, with ARN on,
        normalised per robot (ARN's statistics updated on this batch first unless ``update_statistics`` is
        False, as for a frozen model); and the ``arn/scale_<robot>`` metrics."""
        cfg = self.config
        batch = {key: value.to(self.device) for key, value in batch.items()}
        parts = [key for key in ("reward", "tracking_reward") if key in batch]
        for key in parts:
            batch[key] = batch[key].float() * cfg.reward_scale
        metrics: dict[str, float] = {}
        if self.reward_normalizer is None:
            return batch, metrics
        if "robot_index" not in batch:
            raise KeyError("the batch has no 'robot_index' but ARN is on")
        robot_index = batch["robot_index"].long()
        if update_statistics:
            self._update_reward_statistics(batch["reward"], batch["is_first"], robot_index)
        for key in parts:
            batch[key] = self.reward_normalizer.normalize(batch[key], robot_index)
        for robot, scale in enumerate(self.reward_normalizer.scale.cpu().tolist()):
            metrics[f"arn/scale_{robot}"] = scale
        return batch, metrics

    def _update_reward_statistics(self, reward: torch.Tensor, is_first: torch.Tensor, robot_index: torch.Tensor) -> None:
        """Fold a batch's (scaled) rewards into ARN's per-robot statistics (the global batch when distributed)."""
        cfg = self.config
        if cfg.arn.statistic == "return":
            samples = sequence_returns(reward, is_first, cfg.arn.return_discount)
            counted = torch.ones_like(robot_index, dtype=torch.bool)
        else:  # per-step rewards; an episode's first step carries none
            samples, counted = reward, ~is_first.bool()
        if self._dist is not None:  # the statistic of the global batch, identical on every rank
            samples, robot_index, counted = (self._dist.all_gather_cat(x) for x in (samples, robot_index, counted))
        self.reward_normalizer.update(samples[counted], robot_index[counted])

    def update_world_model(self, batch: dict[str, torch.Tensor]) -> tuple[dict[str, torch.Tensor], dict[str, float]]:
        """One world-model step on a :meth:`prepare_batch`ed batch; returns the detached posterior [B, T, ...]
        and the ``model/*`` metrics (floats) with ``optim/model_grad_norm`` as a 0-dim tensor (reading it on
        the host would wait for the step to finish on a GPU; :meth:`train_step` reads it at its end)."""
        with self._autocast():
            model_out = self.world_model.loss(batch)
        self.world_model_optimizer.zero_grad(set_to_none=True)
        model_out.loss.backward()
        self._average_gradients(self.world_model.parameters())
        model_norm = nn.utils.clip_grad_norm_(self.world_model.parameters(), self.config.optim.world_model_clip)
        self.world_model_optimizer.step()
        metrics = {f"model/{key}": value for key, value in model_out.metrics.items()}
        metrics["optim/model_grad_norm"] = model_norm.detach()
        return model_out.posterior, metrics

    def imagined_tracking(self, batch: dict[str, torch.Tensor]) -> ImaginedTracking | None:
        """The tracking rewards of rollouts from the batch's [B, T] start states (flattened in that order), in the
        units :meth:`prepare_batch` gives the replayed rewards; None when the reward head predicts them."""
        if self.config.behavior.reward_source == "head":
            return None
        if self.tracking is None:
            raise ValueError(f"behavior.reward_source={self.config.behavior.reward_source} needs the cohort's TrackingTerms")
        if "robot_index" not in batch:
            raise KeyError(f"the batch has no 'robot_index' but behavior.reward_source is {self.config.behavior.reward_source}")
        robot_index = batch["robot_index"].long().flatten()
        scale = torch.full(robot_index.shape, self.config.reward_scale, device=self.device)
        if self.reward_normalizer is not None:
            scale = scale / self.reward_normalizer.divisor(robot_index)
        return ImaginedTracking(self.tracking, robot_index, scale)

    def update_behavior(self, batch: dict[str, torch.Tensor], posterior: dict[str, torch.Tensor]) -> dict[str, float]:
        """One actor and one critic step imagining from every ``posterior`` state [B, T, ...] of ``batch``
        (the slow critic is not stepped: :meth:`train_step` does that); returns the ``behavior/*`` and
        ``optim/actor_grad_norm``/``optim/critic_grad_norm`` metrics."""
        cfg = self.config
        post = {key: value.flatten(0, 1) for key, value in posterior.items()}
        if self._cudagraphs:  # the world-model graph's outputs, read after its backward by the behaviour graphs
            post = {key: value.clone() for key, value in post.items()}
        mu = None
        if self.world_model.rssm.use_mu:
            mu = batch["mu"].float()
            mu = mu.flatten(0, 1) if mu.dim() == 3 else mu.repeat_interleave(batch["obs"].shape[1], 0)
        start_cont = 1.0 - batch["is_terminal"].float().flatten(0, 1)
        tracking = self.imagined_tracking(batch)
        start_phase = None
        if self.actor_critic.gait is not None:
            if "gait_phase" not in batch:
                raise KeyError("the batch has no 'gait_phase' but the policy has a gait generator")
            start_phase = batch["gait_phase"].float().flatten(0, 1)
        start_shape = None
        if self.actor_critic.gait is not None and "gait_shape" in batch:  # else the reference robot's (all ones)
            start_shape = batch["gait_shape"].float().flatten(0, 1)
        replay = {key: batch[key] for key in ("reward", "is_last", "is_terminal") if key in batch}
        if cfg.behavior.reward_source == "decoded_tracking_only" and "reward" in replay:  # the imagined rewards' terms
            replay["reward"] = batch["tracking_reward"]
        replay_or_none = replay if len(replay) == 3 else None
        if cfg.behavior.algorithm == "ppo":  # PPO on imagined rollouts (BehaviorConfig.algorithm)
            from qwm_newton.learning.world_model.behavior import ppo_rollout, ppo_update

            if self._dist is not None:
                raise QwmInputError("behavior.algorithm=ppo runs in one process only (its gradients are not averaged)")
            start_robot = batch["robot_index"].long().flatten(0, 1) if "robot_index" in batch else None
            with self._autocast():
                rollout = ppo_rollout(self.actor_critic, self.world_model, post, mu, start_cont, tracking, start_phase,
                                      replay_or_none, start_shape, start_robot)
            metrics = ppo_update(self.actor_critic, rollout, self.actor_optimizer, self.critic_optimizer,
                                 cfg.optim.actor_clip, cfg.optim.critic_clip)
            return {f"behavior/{key}": value for key, value in metrics.items()}
        with self._autocast():
            behavior_out = self.actor_critic.loss(
                self.world_model, post, mu, start_cont, replay_or_none, tracking, start_phase, start_shape
            )
        actor_params = list(self.actor_critic.actor.parameters())
        critic_params = list(self.actor_critic.critic.parameters())
        self.actor_optimizer.zero_grad(set_to_none=True)
        self.critic_optimizer.zero_grad(set_to_none=True)
        # disjoint parameters (ActorCritic.loss): one backward pass gives each loss its own gradient
        (behavior_out.actor_loss + behavior_out.critic_loss).backward(inputs=actor_params + critic_params)
        self._average_gradients(actor_params + critic_params)
        actor_norm = nn.utils.clip_grad_norm_(actor_params, cfg.optim.actor_clip)
        critic_norm = nn.utils.clip_grad_norm_(critic_params, cfg.optim.critic_clip)
        self.actor_optimizer.step()
        self.critic_optimizer.step()
        metrics = {f"behavior/{key}": value for key, value in behavior_out.metrics.items()}
        norms = torch.stack([actor_norm, critic_norm]).float().cpu().tolist()
        metrics.update({"optim/actor_grad_norm": norms[0], "optim/critic_grad_norm": norms[1]})
        return metrics

    def initial_state(self, num_envs: int) -> AgentState:
        """Collection state of ``num_envs`` envs at their episode start."""
        state = self.world_model.rssm.initial(num_envs)
        state["action"] = torch.zeros(num_envs, self.config.action_dim, device=self.device)
        if self.actor_critic.gait is not None:
            state["gait_phase"] = torch.zeros(num_envs, device=self.device)
        return state

    @torch.no_grad()
    def act(
        self,
        obs: torch.Tensor,
        mu: torch.Tensor | None,
        state: AgentState | None = None,
        is_first: torch.Tensor | None = None,
        deterministic: bool = False,
        noise: torch.Tensor | None = None,
        gait_shape: torch.Tensor | None = None,
        keep_gait: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, AgentState]:
        """Actions (joint targets) [N, action_dim] for observations ``obs`` [N, obs_dim] of N envs, and the new state.

        ``mu`` [N, mu_dim] (ignored by the no-mu ablations); ``state`` from the previous call
        (None: every env starts an episode); ``is_first`` [N] bool marks envs whose episode
        starts at this observation, which resets their latent and previous action (None:
        no env resets). The posterior is filtered with the previous action of each env.
        ``deterministic`` uses latent and action modes (evaluation); otherwise both are
        sampled. ``noise`` [N, policy_dim], standard-normal draws, replaces the action sampler's own
        (action = mean + std * noise; temporally correlated draws of
        :class:`~qwm_newton.learning.exploration.CorrelatedNoise` keep the policy's distribution at every step).
        Actions are unbounded Gaussian samples: clipping and scaling to joint targets is the
        environment's job. With a gait generator (:class:`~qwm_newton.learning.world_model.config.GaitConfig`) the
        actor's sample is composed into joint targets at each env's gait phase, which starts at 0 with every episode
        and advances one step per call (``state["gait_phase"]``); a generator shaped to each robot
        (``gait.robot_shape``) also needs each env's robot's gait shape ``gait_shape`` [N, 12] (the env's
        ``gait_shape``). ``keep_gait`` [N] bool: envs whose actor's three gait modulations (u_h, u_k, u_t) are replaced by 0
        before composing, so they trot at the generator's own amplitudes with the actor's residual on top
        (``qwm train --collect-gait-share``); ignored without a generator.
        """
        num_envs = obs.shape[0]
        if state is None:
            state = self.initial_state(num_envs)
            is_first = torch.ones(num_envs, dtype=torch.bool, device=self.device)
        elif is_first is None:
            is_first = torch.zeros(num_envs, dtype=torch.bool, device=self.device)
        obs = obs.to(self.device).float()
        mu = None if mu is None else mu.to(self.device).float()
        wm = self.world_model
        if wm.uses_mu and mu is None:
            raise ValueError("this agent is conditioned on mu; pass the morphology vector")
        with self._autocast():
            embed = wm.encoder(obs, mu if wm.encoder.use_mu else None)
            latent = {key: state[key] for key in ("deter", "stoch", "logits")}
            post, _ = wm.rssm.obs_step(
                latent,
                state["action"],
                embed,
                mu if wm.rssm.use_mu else None,
                is_first.to(self.device),
                sample=not deterministic,
                command=wm.command(obs),
            )
            ac = self.actor_critic
            phase = None
            if ac.gait is not None:
                phase = ac.gait.step_phase(state["gait_phase"], is_first.to(self.device))
            dist = ac.policy(ac.policy_inputs(wm.rssm.feature(post), phase))
        if deterministic:
            action = dist.mean
        elif noise is not None:
            action = dist.mean + dist.stddev * noise.to(dist.mean.device, dist.mean.dtype)
        else:
            action = dist.sample()
        shape = None if gait_shape is None else gait_shape.to(self.device).float()
        action = action.float()
        if keep_gait is not None and ac.gait is not None:
            action = ac.gait.at_own_amplitudes(action, keep_gait.to(self.device))
        action = ac.joint_targets(action, phase, wm.command(obs), shape)
        new_state = {key: value.float() for key, value in post.items()}
        new_state["action"] = action
        if phase is not None:
            new_state["gait_phase"] = phase
        return action, new_state

    def state_dict(self) -> dict[str, torch.Tensor]:
        """Every parameter, buffer and optimiser state as a flat ``str -> Tensor`` dict.

        Keys: ``world_model.*``, ``actor_critic.*`` (actor, critic, slow critic, return
        normaliser), ``reward_normalizer.*`` (when ARN is on), ``optimizer.<name>.<i>.<key>``
        (Adam moments and step of parameter i of optimiser ``world_model``/``actor``/
        ``critic``) and ``train_steps``. Loadable with ``torch.load(weights_only=True)`` and
        savable with ``safetensors.torch.save_file``. Hyper-parameters are not included:
        they come from the config (store ``config.to_dict()`` alongside).
        """
        state: dict[str, torch.Tensor] = {}
        for prefix, module in self._modules().items():
            state.update({f"{prefix}.{key}": value.detach() for key, value in module.state_dict().items()})
        for name, optimizer in self._optimizers().items():
            for index, param_state in optimizer.state_dict()["state"].items():
                for key, value in param_state.items():
                    tensor = value if isinstance(value, torch.Tensor) else torch.tensor(value)
                    state[f"optimizer.{name}.{index}.{key}"] = tensor.detach().clone()
        state["train_steps"] = torch.tensor(self.train_steps, dtype=torch.long)
        return state

    def load_state_dict(self, state: dict[str, torch.Tensor]) -> None:
        """Restore :meth:`state_dict` into an agent built from the same config.

        Raises :class:`~qwm_newton.errors.QwmInputError` on missing, unexpected or mis-shaped keys.
        """
        remaining = dict(state)
        for prefix, module in self._modules().items():
            part = {
                key[len(prefix) + 1 :]: remaining.pop(key) for key in list(remaining) if key.startswith(prefix + ".")
            }
            try:
                module.load_state_dict(part, strict=True)
            except RuntimeError as exc:
                raise QwmInputError(f"checkpoint does not fit this agent's {prefix}: {exc}".splitlines()[0]) from exc
        for name, optimizer in self._optimizers().items():
            prefix = f"optimizer.{name}."
            per_param: dict[int, dict[str, torch.Tensor]] = {}
            for key in [k for k in remaining if k.startswith(prefix)]:
                index, field = key[len(prefix) :].split(".", 1)
                per_param.setdefault(int(index), {})[field] = remaining.pop(key)
            current = optimizer.state_dict()
            params = [p for group in optimizer.param_groups for p in group["params"]]
            for index, fields in per_param.items():
                if index >= len(params):
                    raise QwmInputError(f"checkpoint optimiser '{name}' has more parameters than this agent's")
                for field, value in fields.items():
                    if field != "step" and value.shape != params[index].shape:
                        raise QwmInputError(
                            f"checkpoint optimiser '{name}' state {index}.{field} has shape {tuple(value.shape)}, "
                            f"expected {tuple(params[index].shape)}"
                        )
            current["state"] = per_param
            try:
                optimizer.load_state_dict(current)
            except (RuntimeError, ValueError, KeyError) as exc:
                raise QwmInputError(f"checkpoint optimiser '{name}' does not fit this agent: {exc}") from exc
        if "train_steps" not in remaining:
            raise QwmInputError("checkpoint has no 'train_steps'")
        self.train_steps = int(remaining.pop("train_steps"))
        if remaining:
            raise QwmInputError(f"checkpoint has unexpected keys: {', '.join(sorted(remaining)[:5])}")
