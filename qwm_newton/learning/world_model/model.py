"""The QWM world model: dual-tower encoder + RSSM + decoder, reward and continuation heads.

Batch layout (DreamerV3's, [B, T] sequences from :class:`~qwm_newton.learning.replay.SequenceReplay`):

* ``obs`` [B, T, obs_dim] float: observation o_t;
* ``action`` [B, T, action_dim] float: the action taken *at* o_t (so a_{t-1} drives h_t);
* ``reward`` [B, T] float: the reward received on arriving at o_t (0 on first steps);
* ``tracking_reward`` [B, T] float: its velocity-tracking share, needed when the reward head predicts only the
  rest (``behavior.reward_source`` other than ``head``: :meth:`WorldModel.reward_target`);
* ``is_first`` [B, T] bool: o_t starts an episode (the latent and previous action reset);
* ``is_terminal`` [B, T] bool: o_t is a terminal state (not a time-out); cont target 1 - is_terminal;
* ``mu`` [B, T, mu_dim] or [B, mu_dim] float: morphology vector (unused when the model ignores mu).

Step 0 of every sequence is treated as an episode start, since sampled sequences may begin
mid-episode and no earlier latent is carried between batches.
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import nn

from qwm_newton.learning.world_model.config import WorldModelConfig
from qwm_newton.learning.world_model.distributions import TwoHot
from qwm_newton.learning.world_model.ensemble import DisagreementEnsemble
from qwm_newton.learning.world_model.networks import ContinuationHead, DualTowerEncoder, ObservationDecoder, scalar_head
from qwm_newton.learning.world_model.rssm import RSSM, ModelState


class WorldModelOutput(NamedTuple):
    """Result of :meth:`WorldModel.loss`."""

    loss: torch.Tensor
    """Scalar total loss to backpropagate."""

    metrics: dict[str, float]
    """``loss``, ``decoder``, ``reward``, ``cont``, ``dyn``, ``rep`` (after free bits, before scales), ``kl``
    (raw KL[posterior || prior]), ``post_entropy``, ``prior_entropy``; all batch means."""

    posterior: ModelState
    """Posterior states [B, T, ...], detached: the start states of imagination."""


def explained_variance(prediction: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """1 - Var(target - prediction) / Var(target) over all elements (a scalar tensor; NaN for a constant target).

    1 is a perfect prediction, 0 is no better than predicting the mean, negative is worse."""
    target = target.float().flatten()
    residual = target - prediction.float().flatten()
    variance = target.var()
    return torch.where(variance > 0.0, 1.0 - residual.var() / variance.clamp_min(1e-12), torch.nan)


def diagnostics(
    reward_pred: torch.Tensor, reward: torch.Tensor, cont_logit: torch.Tensor, cont_target: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The reward head's explained variance and the continuation head's accuracy on live and terminal
    steps (NaN where there are none), as tensors (no host read: they stay inside a compiled graph)."""
    correct = ((cont_logit > 0.0).float() == cont_target).float()
    live = cont_target > 0.5
    n_live, n_terminal = live.sum(), (~live).sum()
    acc_live = torch.where(n_live > 0, (correct * live).sum() / n_live.clamp_min(1), torch.nan)
    acc_terminal = torch.where(n_terminal > 0, (correct * ~live).sum() / n_terminal.clamp_min(1), torch.nan)
    return explained_variance(reward_pred, reward), acc_live, acc_terminal


class WorldModel(nn.Module):
    """Encoder, RSSM and prediction heads, trained by :meth:`loss`."""

    def __init__(self, config: WorldModelConfig):
        super().__init__()
        self.config = config
        ablation = config.ablation
        self.encoder = DualTowerEncoder(config.encoder, config.obs_dim, config.mu_dim, ablation.encoder_uses_mu)
        self.rssm = RSSM(
            config.rssm, self.encoder.out_dim, config.action_dim, config.mu_dim, ablation.rssm_uses_mu, config.command_dim
        )
        heads = config.heads
        feat_dim = self.rssm.feat_dim
        self.decoder = ObservationDecoder(feat_dim, config.obs_dim, heads.decoder_units, heads.decoder_layers)
        two_hot = TwoHot(heads.num_bins, heads.bins_low, heads.bins_high)
        self.reward_head = scalar_head(heads.reward_head, feat_dim, heads.reward_units, heads.reward_layers, two_hot)
        self.cont_head = ContinuationHead(feat_dim, heads.cont_units, heads.cont_layers)
        self.ensemble = (
            DisagreementEnsemble(config.ensemble, feat_dim, config.action_dim, config.obs_dim)
            if config.ensemble.size >= 2
            else None
        )
        """The disagreement ensemble (:mod:`~qwm_newton.learning.world_model.ensemble`), or None when off."""

    @property
    def uses_mu(self) -> bool:
        """Whether any part of the model reads mu."""
        return self.config.ablation.encoder_uses_mu or self.config.ablation.rssm_uses_mu

    def _mu(self, batch: dict[str, torch.Tensor]) -> torch.Tensor | None:
        if not self.uses_mu:
            return None
        if "mu" not in batch:
            raise KeyError("the batch has no 'mu' but the world model is conditioned on it")
        return batch["mu"].float()

    def command(self, obs: torch.Tensor) -> torch.Tensor | None:
        """The command channels of observations ``obs`` [..., obs_dim] when the command is an input, else None."""
        channels = self.config.command_channels
        return None if channels is None else obs[..., channels[0] : channels[1]].float()

    def observe(self, batch: dict[str, torch.Tensor], sample: bool = True) -> tuple[ModelState, ModelState]:
        """Posterior and prior states [B, T, ...] of a batch, starting every sequence from the initial state.

        Latents are sampled, or the distribution modes when ``sample`` is False.
        """
        obs = batch["obs"].float()
        action = batch["action"].float()
        is_first = batch["is_first"].bool().clone()
        is_first[:, 0] = True
        mu = self._mu(batch)
        if mu is not None and mu.dim() == 2:
            mu = mu.unsqueeze(1).expand(*obs.shape[:2], mu.shape[-1])
        prev_action = torch.cat([torch.zeros_like(action[:, :1]), action[:, :-1]], 1)
        embed = self.encoder(obs, mu if self.encoder.use_mu else None)
        return self.rssm.observe(
            embed, prev_action, mu if self.rssm.use_mu else None, is_first, None, sample, self.command(obs)
        )

    LOSS_METRICS = (
        "loss",
        "decoder",
        "reward",
        "cont",
        "dyn",
        "rep",
        "kl",
        "post_entropy",
        "prior_entropy",
        "reward_ev",
        "cont_acc_live",
        "cont_acc_terminal",
    )
    """Names of the metrics :meth:`loss` reports, in the order of :meth:`loss_terms`' values.

    Diagnostics on the batch (posterior states): ``reward_ev`` is the explained variance
    1 - Var(r - r_hat) / Var(r) of the reward head's mean prediction of its target (:meth:`reward_target`); ``cont_acc_live`` and
    ``cont_acc_terminal`` are the continuation head's accuracy (p > 0.5 read as "continues") on
    non-terminal and on terminal steps, NaN when the batch has none of that kind. With the disagreement
    ensemble on, :attr:`loss_metrics` adds ``ensemble`` (its loss) and ``ensemble_variance`` (its spread on the
    batch's transitions, the level imagined disagreement is measured in)."""

    ENSEMBLE_METRICS = ("ensemble", "ensemble_variance")
    """The metrics the disagreement ensemble adds to :data:`LOSS_METRICS`."""

    @property
    def loss_metrics(self) -> tuple[str, ...]:
        """Names of this model's :meth:`loss` metrics, in the order of :meth:`loss_terms`' values."""
        return self.LOSS_METRICS + (self.ENSEMBLE_METRICS if self.ensemble is not None else ())

    def loss(self, batch: dict[str, torch.Tensor]) -> WorldModelOutput:
        """DreamerV3 world-model loss with KL balancing and free bits (see the module docstring for keys)."""
        total, values, post = self.loss_terms(batch)
        names = self.loss_metrics
        metrics = dict(zip(names, values.float().cpu().tolist(), strict=True))
        if self.ensemble is not None:
            self.ensemble.update_level(values[names.index("ensemble_variance")])
        posterior = {key: value.detach() for key, value in post.items()}
        return WorldModelOutput(total, metrics, posterior)

    @property
    def head_predicts_tracking(self) -> bool:
        """Whether the reward head predicts the whole reward (``behavior.reward_source="head"``), or the reward
        without its tracking terms, which imagination computes from the decoded states."""
        return self.config.behavior.reward_source == "head"

    def reward_target(self, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        """What the reward head is fitted to [B, T]: the batch's ``reward``, less its ``tracking_reward`` unless
        :attr:`head_predicts_tracking`."""
        reward = batch["reward"].float()
        if self.head_predicts_tracking:
            return reward
        if "tracking_reward" not in batch:
            raise KeyError(f"the batch has no 'tracking_reward' but behavior.reward_source is {self.config.behavior.reward_source}")
        return reward - batch["tracking_reward"].float()

    def loss_terms(self, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor, ModelState]:
        """Tensors only (one ``torch.compile`` graph): the loss, the detached metric values, the posterior."""
        cfg = self.config
        post, prior = self.observe(batch)
        feat = self.rssm.feature(post)
        decoder_loss = self.decoder.loss(feat, batch["obs"])
        reward = self.reward_target(batch)
        reward_loss, reward_pred = self.reward_head.fit(feat, reward)
        cont_target = 1.0 - batch["is_terminal"].float()
        cont_loss, cont_logit = self.cont_head.fit(feat, cont_target, cfg.heads.cont_terminal_weight)
        post_dist = self.rssm.distribution(post["logits"])
        prior_dist = self.rssm.distribution(prior["logits"])
        dyn_kl = post_dist.detach().kl(prior_dist)
        rep_kl = post_dist.kl(prior_dist.detach())
        free_bits = cfg.rssm.kl_free_bits
        dyn_loss = torch.clamp(dyn_kl, min=free_bits)
        rep_loss = torch.clamp(rep_kl, min=free_bits)
        per_step = (
            cfg.heads.decoder_scale * decoder_loss
            + cfg.heads.reward_scale * reward_loss
            + cfg.heads.cont_scale * cont_loss
            + cfg.rssm.dyn_scale * dyn_loss
            + cfg.rssm.rep_scale * rep_loss
        )
        total = per_step.mean()
        extra = []
        if self.ensemble is not None:  # transitions t -> t + 1 inside an episode, inputs detached
            action = batch["action"].float()[:, :-1]
            inside = ~batch["is_first"].bool()[:, 1:]
            ensemble_loss, spread = self.ensemble.fit(feat[:, :-1], action, batch["obs"][:, 1:], inside)
            total = total + cfg.ensemble.scale * ensemble_loss
            extra = [ensemble_loss, spread]
        values = torch.stack(
            [
                total,
                decoder_loss.mean(),
                reward_loss.mean(),
                cont_loss.mean(),
                dyn_loss.mean(),
                rep_loss.mean(),
                rep_kl.mean(),
                post_dist.entropy().mean(),
                prior_dist.entropy().mean(),
                *diagnostics(reward_pred, reward, cont_logit, cont_target),
                *extra,
            ]
        ).detach()
        return total, values, post

    @torch.no_grad()
    def open_loop(self, batch: dict[str, torch.Tensor], context: int, sample: bool = False) -> dict[str, torch.Tensor]:
        """Open-loop prediction: filter the first ``context`` steps, then roll the prior with the recorded actions.

        Returns ``obs`` [B, T - context, obs_dim], ``reward`` and ``cont`` [B, T - context]
        predicted for steps context .. T-1 (episode starts inside that window are ignored); ``reward`` is the reward
        head's prediction, so without the tracking terms unless :attr:`head_predicts_tracking`.
        ``mu`` may be per step [B, T, mu_dim] or per sequence [B, mu_dim].
        Latents are the distribution modes unless ``sample``.
        """
        steps = batch["obs"].shape[1]
        if not 0 < context < steps:
            raise ValueError(f"context must lie in [1, {steps - 1}]")
        # every key is per step [B, T, ...] except a per-sequence mu [B, mu_dim]
        head = {key: value if key == "mu" and value.dim() == 2 else value[:, :context] for key, value in batch.items()}
        post, _ = self.observe(head, sample=sample)
        state = {key: value[:, -1] for key, value in post.items()}
        mu = self._mu(batch)
        action = batch["action"].float()
        predicted = []
        for t in range(context, steps):
            mu_t = None if mu is None else (mu[:, t] if mu.dim() == 3 else mu)
            state = self.rssm.img_step(state, action[:, t - 1], mu_t, sample)
            predicted.append(self.rssm.feature(state))
        feat = torch.stack(predicted, 1)
        return {
            "obs": self.decoder.predict(feat),
            "reward": self.reward_head.mean(feat),
            "cont": self.cont_head.prob(feat),
        }
