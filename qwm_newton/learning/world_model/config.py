"""Typed configuration of the QWM world model, actor-critic, optimisers and ablations.

Every size, loss scale and optimiser setting of the world-model core lives here, so a run
is described by one :class:`WorldModelConfig`. Four presets are registered in
:data:`PRESETS`:

* ``paper``: the exact sizes of the paper's appendix "Network Architecture Details";
* ``smoke``: widths of 256 that train in minutes on a CPU, for end-to-end runs there;
* ``trot``: ``smoke`` with a trot generator in the policy and PPO in imagination, the preset whose Go1 actor
  learns to walk from scratch on a CPU;
* ``debug``: every width at its minimum, for unit tests.

Settings the paper does not state are DreamerV3's (Hafner et al., 2023/2025), and each
field says where its default comes from. The configs are frozen; derive variants with
:func:`dataclasses.replace`, e.g. ``replace(cfg, ablation=ABLATIONS["wo_arn"])``.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Literal, get_args

from qwm_newton.config_io import check_choices
from qwm_newton.errors import QwmInputError


@dataclass(frozen=True)
class EncoderConfig:
    """The dual-tower observation encoder (paper appendix, "Dual-Pathway Encoder")."""

    proprio_units: int = 1024
    """Width of every layer of the proprioception (dynamic) tower."""

    proprio_layers: int = 5
    """Number of Linear->LayerNorm->SiLU layers of the proprioception tower."""

    morph_units: int = 512
    """Width of every layer of the morphology (static) tower; the paper uses half the proprio width."""

    morph_layers: int = 2
    """Number of Linear->LayerNorm->SiLU layers of the morphology tower."""

    fusion_units: int = 1024
    """Width of the fusion layer Linear([x_dyn, x_stat]) -> LayerNorm -> SiLU; this is the embedding e_t."""

    symlog_obs: bool = True
    """Apply symlog to the observation before the proprio tower (DreamerV3's ``symlog_inputs``)."""


@dataclass(frozen=True)
class RSSMConfig:
    """The recurrent state-space model and its KL objective (paper appendix, "RSSM Dynamics")."""

    deter: int = 512
    """Size of the deterministic GRU state h_t."""

    hidden: int = 512
    """Width of the GRU input MLP and of the prior and posterior hidden layers."""

    stoch: int = 32
    """Number of categorical latent variables in z_t."""

    classes: int = 32
    """Number of classes of each categorical latent variable."""

    unimix: float = 0.01
    """Mixing weight of the uniform distribution into every latent categorical (DreamerV3: 1%)."""

    action_clip: float | None = None
    """Clip the action fed to the GRU input MLP to [-action_clip, action_clip]; None feeds it unchanged, as
    the paper's RSSM box does. Set it to the environment's action clip so the model sees the executed action
    both in training and in imagination, whichever of the two the replay stores. (DreamerV3 instead divides
    by max(1, |a|), which would hide from the model every action beyond +-1 of this unbounded actor.)"""

    kl_free_bits: float = 1.0
    """Free bits: the dynamics and representation KL terms are clipped below at this value (nats, DreamerV3)."""

    dyn_scale: float = 0.5
    """Scale of the dynamics loss KL[sg(posterior) || prior] (DreamerV3)."""

    rep_scale: float = 0.1
    """Scale of the representation loss KL[posterior || sg(prior)] (DreamerV3)."""


@dataclass(frozen=True)
class HeadsConfig:
    """The world-model prediction heads on feat_t = [h_t, flatten(z_t)]."""

    decoder_units: int = 1024
    """Width of the observation decoder; it mirrors the proprio tower as DreamerV3's decoder mirrors its encoder."""

    decoder_layers: int = 5
    """Number of hidden layers of the observation decoder (mirrors the proprio tower)."""

    reward_units: int = 512
    """Width of the reward head (paper appendix, "Reward Predictor")."""

    reward_layers: int = 4
    """Number of hidden layers of the reward head (paper: 4, one more than the critic)."""

    cont_units: int = 512
    """Width of the continuation head (paper appendix, "Continuation Predictor")."""

    cont_layers: int = 2
    """Number of hidden layers of the continuation head (paper: 2)."""

    reward_head: Literal["two_hot", "symlog_mse"] = "two_hot"
    """The reward head's output: ``two_hot`` (a categorical over symlog bins, DreamerV3) or ``symlog_mse``
    (one scalar regressed in symlog space, DreamerV3's ``symlog_mse`` output)."""

    num_bins: int = 255
    """Number of two-hot bins of the reward head and critic, uniform in symlog space."""

    bins_low: float = -20.0
    """Lowest bin centre, in symlog space."""

    bins_high: float = 20.0
    """Highest bin centre, in symlog space."""

    decoder_scale: float = 1.0
    """Scale of the symlog-MSE observation reconstruction loss (DreamerV3: 1)."""

    reward_scale: float = 1.0
    """Scale of the two-hot reward loss (DreamerV3: 1)."""

    cont_scale: float = 1.0
    """Scale of the Bernoulli continuation loss (DreamerV3: 1)."""

    cont_terminal_weight: float = 1.0
    """Weight of the terminal steps (falls) in the continuation loss, the live steps' being 1 (DreamerV3: 1, no
    weighting). Terminal steps are rare in a locomotion replay (a few per thousand): unweighted, the head learns
    "always continues", imagination never ends an episode and a policy that falls is rated as if it had not
    (docs/notes.md, 2026-12-18)."""


@dataclass(frozen=True)
class EnsembleConfig:
    """An ensemble of one-step observation predictors beside the model, whose disagreement measures how far an
    imagined transition lies from the replayed data (:mod:`~qwm_newton.learning.world_model.ensemble`). Off by
    default (DreamerV3 has none); :attr:`BehaviorConfig.disagreement_penalty` makes imagination pay for it."""

    size: int = 0
    """Number of members; 0: no ensemble. Each member predicts symlog(o_{t+1}) from the detached feature
    feat_t and the action a_t; members differ by their initialisation (Plan2Explore's disagreement heads)."""

    units: int = 256
    """Width of every hidden layer of a member."""

    layers: int = 2
    """Number of hidden layers of a member."""

    scale: float = 1.0
    """Scale of the members' symlog-MSE loss in the world-model loss (it trains the members only: their
    inputs are detached)."""

    level_decay: float = 0.99
    """EMA decay of the disagreement level on the replayed transitions, the unit in which imagined
    disagreement is expressed (1 = as far off the data as the replay itself)."""


RewardSource = Literal["head", "decoded_tracking", "decoded_tracking_only"]
"""Where imagination's rewards come from (:attr:`BehaviorConfig.reward_source`)."""

REWARD_SOURCES: tuple[str, ...] = get_args(RewardSource)
"""The values of :data:`RewardSource`."""


@dataclass(frozen=True)
class BehaviorConfig:
    """Actor-critic learned in imagination (paper appendix, "Policy and Critic Heads"; DreamerV3 defaults)."""

    actor_units: int = 512
    """Width of every hidden layer of the actor."""

    actor_layers: int = 3
    """Number of hidden layers of the actor."""

    critic_units: int = 512
    """Width of every hidden layer of the critic."""

    critic_layers: int = 3
    """Number of hidden layers of the critic."""

    critic_head: Literal["two_hot", "symlog_mse"] = "two_hot"
    """The critic's output, as :attr:`HeadsConfig.reward_head`: ``two_hot`` (DreamerV3) or ``symlog_mse``."""

    min_std: float = 0.1
    """Lower bound of the actor's standard deviation; std = clamp(softplus(raw) + min_std, min_std, max_std)."""

    max_std: float = 2.0
    """Upper bound of the actor's standard deviation (paper: 2.0)."""

    horizon: int = 15
    """Number of imagined steps from every posterior start state (DreamerV3: 15)."""

    discount: float = 1.0 - 1.0 / 333.0
    """Discount gamma of the lambda-returns; DreamerV3's horizon-based 1 - 1/333 ~= 0.997."""

    lam: float = 0.95
    """Lambda of the lambda-returns (DreamerV3: 0.95)."""

    entropy_coef: float = 3e-5
    """Weight of the actor entropy bonus, applied to advantages normalised by the return scale. DreamerV3's
    3e-4 made the actor's std drift up (0.87 to 1.2-1.4) and the reward fall for thousands of updates in
    every CPU experiment of this project (docs/notes.md), until the robots got noisy; 3e-5 holds the
    std and the reward. Pass 3e-4 (``qwm train --entropy-coef 3e-4``) for DreamerV3's value."""

    actor_gradient: Literal["reinforce", "dynamics"] = "reinforce"
    """Actor gradient estimator: ``reinforce`` (score function on normalised advantages, DreamerV3's default
    for every action space since its 2024 revision) or ``dynamics`` (backpropagation of the lambda-return
    through the learned dynamics, DreamerV3's first-version default for continuous actions)."""

    slow_critic_fraction: float = 0.02
    """EMA fraction of the slow target critic: slow <- (1 - f) slow + f critic (DreamerV3: 0.02)."""

    slow_critic_every: int = 1
    """The slow critic is updated every this many train steps (DreamerV3: 1)."""

    slow_critic_reg: float = 1.0
    """Weight of the critic regulariser towards the slow critic's prediction (DreamerV3: 1)."""

    replay_value_scale: float = 0.3
    """Weight of the critic's replay loss: the critic also regresses, on the replayed posterior states, the
    lambda-returns of the real (normalised) rewards bootstrapped with the imagined returns from those
    states (DreamerV3's 2024 ``repval`` loss, weight 0.3); 0 turns it off. DreamerV3's update only: PPO's
    weight is :attr:`ppo_replay_value_scale`."""

    return_norm_low: float = 0.05
    """Lower percentile of the return normaliser (DreamerV3: 5th)."""

    return_norm_high: float = 0.95
    """Upper percentile of the return normaliser (DreamerV3: 95th)."""

    return_norm_decay: float = 0.99
    """EMA decay of the return normaliser's percentile estimates (DreamerV3: 0.99)."""

    return_norm_limit: float = 1.0
    """Advantages are divided by max(limit, P95 - P05), so small returns are never scaled up (DreamerV3: 1)."""

    algorithm: Literal["dreamerv3", "ppo"] = "dreamerv3"
    """How the actor-critic learns from imagination: ``dreamerv3`` (one actor and one critic step per update on
    lambda-returns, advantages over the return range; the module docstring of
    :mod:`~qwm_newton.learning.world_model.behavior`) or ``ppo``: PPO on the imagined rollouts, as leggedrobotics'
    Robotic World Model trains ANYmal in its model (Li et al. 2025: thousands of imagined rollouts, rewards from
    the model): per update the rollouts of :attr:`horizon` steps are imagined once with the current policy, then
    :attr:`ppo_epochs` x :attr:`ppo_minibatches` clipped-surrogate steps with GAE(:attr:`ppo_discount`,
    :attr:`lam`) advantages normalised per minibatch (rsl_rl's PPO), both nets at :attr:`ppo_learning_rate`."""

    ppo_epochs: int = 5
    """PPO: passes over each update's imagined rollouts (rsl_rl / Isaac Lab: 5)."""

    ppo_minibatches: int = 4
    """PPO: minibatches per pass (rsl_rl / Isaac Lab: 4)."""

    ppo_clip: float = 0.2
    """PPO: clip range of the probability ratio (rsl_rl / Isaac Lab: 0.2)."""

    ppo_entropy_coef: float = 0.005
    """PPO: weight of the entropy bonus on unit-normalised advantages (Isaac Lab's legged configs: 0.005)."""

    ppo_learning_rate: float = 3e-4
    """PPO: Adam learning rate of the actor and the critic (replaces ``optim.actor_lr``/``critic_lr``)."""

    ppo_discount: float = 0.99
    """PPO: discount of its GAE advantages, value targets and replay targets (replaces :attr:`discount`;
    rsl_rl / Isaac Lab: 0.99). Why not DreamerV3's 0.997: at a horizon of 8 steps a 0.997 target is ~98 %
    bootstrap from a value ~333 rewards deep, and in both CPU runs with it (with and without the replay loss)
    the values climbed to 2-6x the discounted sum the imagined rewards allow, the actor's std rose from 0.35
    to 0.9-1.25 and the linear tracking fell back; at 0.99 the values match the rewards and the std holds
    (docs/notes.md, 2026-12-22, t8-t11)."""

    ppo_replay_value_scale: float = 0.0
    """PPO: weight of the critic's replay loss, as :attr:`replay_value_scale` is DreamerV3's (the lambda-returns of
    the real rewards on the replayed states, bootstrapped with the imagined returns); 0: off. Off by default
    because in the one controlled pair measured (docs/notes.md, 2026-12-22, t9 against t11, discount 0.99) the run
    with it at 0.3 deployed worse on every figure (linear 0.290 against 0.294, yaw 0.610 against 0.766, reward
    0.0134 against 0.0174, 20 % falls against none), and at 0.997 it did not stop the critic's drift (t10)."""

    disagreement_penalty: float = 0.0
    """Weight lambda of the model-uncertainty penalty on imagined rewards, r_t - lambda * max(0, u_t - 1), where
    u_t is the ensemble's disagreement on (s_t, a_t) in units of its level on the replayed data
    (:class:`EnsembleConfig`; needs ``ensemble.size`` >= 2). A policy optimised hard in a model fitted to a
    walker's data finds actions the model maps onto walking where the simulator does not (docs/notes.md,
    2026-12-15); the penalty keeps imagination where the model was fitted, as MOPO and the offline Robotic
    World Model (RWM-O) do. 0: no penalty (DreamerV3)."""

    disagreement_bonus: float = 0.0
    """Weight beta of Plan2Explore's intrinsic reward on imagined rewards, r_t + beta * u_t, u_t as for
    :attr:`disagreement_penalty` (needs ``ensemble.size`` >= 2): the actor is paid for reaching states and
    actions the replay does not cover yet, so that the data it collects from scratch goes beyond the standing it
    settles on under the task reward alone (docs/notes.md, 2026-12-21/22). Plan2Explore trains a separate
    explorer on the bonus alone; here it is added to the task actor's rewards, as curiosity-driven RL does.
    With both set, a transition pays beta * u_t - lambda * max(0, u_t - 1). 0: no bonus (DreamerV3)."""

    reward_source: RewardSource = "head"
    """Where the imagined rewards come from. ``head`` (DreamerV3): the reward head predicts each step's whole
    reward. ``decoded_tracking``: the robot's two velocity-tracking terms are computed from the decoded
    observation of every imagined state against the rollout's command, with the env's own functions
    (:class:`~qwm_newton.learning.world_model.tracking.TrackingTerms`), and the reward head predicts only the rest
    (it is fitted to the replayed reward minus its ``tracking_reward``). ``decoded_tracking_only``: the tracking
    terms alone, every other term dropped (the controlled experiment of docs/notes.md, 2026-12-18; the head is
    fitted as for ``decoded_tracking`` and unused in imagination). Why: an actor optimised against the reward
    head finds states the head rates as tracking where the decoded states (and the simulator) stand still;
    computed from the decoded states, tracking can only be earned by dynamics the model predicts, as in
    leggedrobotics' Robotic World Model, whose rewards are functions of predicted states. The decoded modes need
    :attr:`WorldModelConfig.command_channels` (the command as an input)."""

    command_relabel: float = 0.0
    """Share of the imagined rollouts whose command is replaced, at the start state, by the command of
    another start state of the batch (a random permutation: the commands' distribution is kept), as
    hindsight relabelling does for goals: the actor then practises every command from every state, e.g.
    walking off from a stand, which the replay rarely pairs. Needs :attr:`WorldModelConfig.command_channels`
    (the reward head then scores the new command); 0: imagine with the observed commands."""


@dataclass(frozen=True)
class OptimConfig:
    """Optimisers of the three parts (Adam as in DreamerV3's first version, global-norm gradient clipping)."""

    world_model_lr: float = 1e-4
    """Learning rate of the world model (DreamerV3: 1e-4)."""

    world_model_eps: float = 1e-8
    """Adam epsilon of the world model (DreamerV3: 1e-8)."""

    world_model_clip: float = 1000.0
    """Global gradient-norm clip of the world model (DreamerV3: 1000)."""

    actor_lr: float = 3e-5
    """Learning rate of the actor (DreamerV3: 3e-5)."""

    actor_eps: float = 1e-5
    """Adam epsilon of the actor (DreamerV3: 1e-5)."""

    actor_clip: float = 100.0
    """Global gradient-norm clip of the actor (DreamerV3: 100)."""

    critic_lr: float = 3e-5
    """Learning rate of the critic (DreamerV3: 3e-5)."""

    critic_eps: float = 1e-5
    """Adam epsilon of the critic (DreamerV3: 1e-5)."""

    critic_clip: float = 100.0
    """Global gradient-norm clip of the critic (DreamerV3: 100)."""

    weight_decay: float = 0.0
    """Decoupled (AdamW) weight decay of all three optimisers (DreamerV3: none)."""

    bf16_autocast: bool = False
    """Run the forward passes under bfloat16 autocast on CUDA; ignored on CPU."""


@dataclass(frozen=True)
class ARNConfig:
    """The Adaptive Reward Normaliser (paper section "Adaptive Reward Normalizer")."""

    momentum: float = 0.99
    """EMA momentum alpha of the per-robot inter-percentile range (the paper leaves it open; DreamerV3's
    return-normaliser decay)."""

    low: float = 0.05
    """Lower percentile of the returns (paper: 5th)."""

    high: float = 0.95
    """Upper percentile of the returns (paper: 95th)."""

    statistic: Literal["reward", "return"] = "reward"
    """What ARN measures the 5th-95th percentile range of, per robot: ``reward``, the batch's per-step
    rewards (episode first steps, which carry no reward, left out); ``return``, the discounted
    reward-to-go inside each sampled sequence (:func:`~qwm_newton.learning.arn.sequence_returns`). The paper says
    "returns" without defining them. A return range is ~``seq_len`` times the reward range, so with
    rewards of order one per step, dividing by it leaves the world model rewards of order 1/``seq_len``,
    which its two-hot reward head does not resolve (docs/notes.md, 2026-12-15); the per-step range keeps
    the robots' rewards on one scale of order one, which is ARN's purpose."""

    return_discount: float = 1.0 - 1.0 / 333.0
    """Discount of the reward-to-go of ``statistic="return"``."""


@dataclass(frozen=True)
class ReplayConfig:
    """Sizes of the sequence replay and of the training batches (DreamerV3: 16 x 64)."""

    capacity_per_env: int = 4096
    """Steps kept per environment in its ring buffer."""

    batch_size: int = 16
    """Sequences per world-model train step (DreamerV3: 16)."""

    seq_len: int = 64
    """Steps per sampled sequence (DreamerV3: 64)."""

    sequences_per_robot: int = 0
    """Sequences per update for each training robot; 0: :attr:`batch_size` is the whole batch. When positive, a run's
    batch is this many sequences times its training robots (:func:`~qwm_newton.learning.qwm_trainer.world_model_config`
    sets :attr:`batch_size`; the trainer samples each robot's share from its own windows,
    :meth:`~qwm_newton.learning.replay.SequenceReplay.sample` ``by_robot``), and the
    actor of a cohort starts as often from each robot's states per update as a one-robot run's does. Chosen on the
    cohort (docs/notes.md, 2026-12-23): with 16 sequences in all over seven robots the trot actor stood on every robot
    (c3, 4,768 updates), with 16 per robot it walked the four Unitrees (c4, 0.41-0.45 of the linear term's maximum
    deployed) and Spot forward."""


@dataclass(frozen=True)
class AblationConfig:
    """Which QWM components are on (paper appendix "Ablation Study").

    ``use_pme=False`` and ``use_arn=False`` with ``dreamerv3_learner=True`` give plain DreamerV3 (``ABLATIONS["dreamerv3"]``).
    """

    use_pme: bool = True
    """Use the morphology vector mu at all; False removes it everywhere (encoder tower and RSSM input)."""

    use_arn: bool = True
    """Normalise rewards per robot with the Adaptive Reward Normaliser before the world model sees them."""

    mu_in_rssm: bool = True
    """Feed mu into the GRU input MLP at every step (only when ``use_pme``)."""

    mu_in_encoder: bool = True
    """Use the morphology (static) tower of the encoder (only when ``use_pme``)."""

    dreamerv3_learner: bool = False
    """Learn the policy as plain DreamerV3 does, whatever the preset's learner: no gait generator in the policy
    (``gait.kind="none"``), DreamerV3's own actor-critic with its defaults (``behavior.algorithm="dreamerv3"``, the
    15-step horizon, the discount 0.997), and the reward head's rewards (``behavior.reward_source="head"``); the
    preset's widths and heads stay (:func:`preset`). The paper's DreamerV3 baseline (``--ablation dreamerv3``)."""

    @property
    def encoder_uses_mu(self) -> bool:
        """Whether the encoder has a morphology tower."""
        return self.use_pme and self.mu_in_encoder

    @property
    def rssm_uses_mu(self) -> bool:
        """Whether mu enters the GRU input MLP."""
        return self.use_pme and self.mu_in_rssm


@dataclass(frozen=True)
class GaitConfig:
    """A trot generator inside the policy (PMTG, Iscen et al. 2018; CPG-RL, Bellegarda & Ijspeert 2022): the joint
    targets are a trot oscillation the actor modulates plus the actor's residual, so that a policy learnt from
    scratch starts from a moving robot rather than from standing. Off by default: the actor then outputs the joint
    targets itself, as DreamerV3's does.

    With ``kind="trot"`` the actor outputs ``action_dim + 3`` numbers (r, u_h, u_k, u_t) and reads the gait clock
    (cos phi, sin phi) beside the model feature; the joint targets are
    ``r + (1 + u_t side) ((hip_amplitude + u_h) H(phi) + (knee_amplitude + u_k) K(phi) + abduction_amplitude A(phi))``
    with the hip-flexion pattern ``H_j = sin(phi + leg_j)``, the knee pattern ``K_j = cos(phi + leg_j)`` (the knee a
    quarter cycle ahead: a forward trot; a knee amplitude below 0 reverses it), the abduction pattern
    ``A_j = -side_j cos(phi + leg_j)`` (a quarter cycle behind the hip, outwards on the left when inwards on the
    right), ``side`` +1 on the left legs and -1 on the right, the legs' phases those of
    :class:`~qwm_newton.learning.exploration.TrotNoise`
    (:mod:`~qwm_newton.learning.world_model.gait`). phi starts at 0 with every episode and advances by 2 pi ``hz``
    ``control_dt`` per step. The world model sees only the joint targets, so its action space is unchanged.

    The defaults are the open-loop trot that earns Go1 the most reward at a held 0.5 m/s forward command in a grid
    of cadences and amplitudes, and more than standing earns (docs/notes.md, 2026-12-22, session 19): a trot whose
    reward is below standing's gives the actor no reason to keep it (TrotNoise's, hip and knee at 2.5 and 3 Hz,
    rocks the base in yaw at the stride frequency and loses to standing on yaw tracking). The abduction pattern
    takes most of that rocking out (session 23: the yaw rate's swing 0.49 -> 0.11 rad/s at 0.5 m/s), and with it the
    trot beats standing at a held 1 m/s too."""

    kind: Literal["none", "trot"] = "none"
    """``none``: no generator (the actor's output is the joint targets); ``trot``: the generator above."""

    hz: float = 4.0
    """Cadence of the trot (strides per second)."""

    hip_amplitude: float = 1.0
    """Hip-flexion amplitude (action units) of the trot at zero actor output."""

    knee_amplitude: float = 2.5
    """Knee amplitude (action units) of the trot at zero actor output; it carries most of the propulsion."""

    abduction_amplitude: float = 1.3
    """Abduction amplitude (action units) of the trot, a quarter cycle behind the hip: it cancels most of the yaw
    rocking of a trot without it (0: the abduction joints do not oscillate, the generator of sessions 19-22). The best
    of a grid 0-2.0 for Go1 at 0.5 and 1 m/s (bench/results/trot_prior_abduction_go1_cpu.json)."""

    command_speed: float = 0.0
    """A feedforward of the command, off at 0: with ``command_speed`` = V > 0 the amplitudes follow the commanded
    forward velocity vx, ``hip_amplitude |s| + u_h``, ``knee_amplitude s + u_k`` and ``abduction_amplitude max(s, 0)`` with
    s = clip(vx / V, 0, 1) (or clip(vx / V, -1, 1) with ``backward_trot``), so that at zero actor output the robot
    trots forward for a forward command and stands otherwise (needs the command as a model input,
    ``command_channels``)."""

    backward_trot: bool = False
    """With ``command_speed``: whether a backward command trots backward (s < 0 reverses the knee's lead; the abduction
    stays still: the backward trots measured with it fell) rather than standing. Open loop, every backward trot
    measured on Go1 (hip 1-2.5, knee -2.5, 3-4 Hz) rocked the base at 0.8-2 rad/s in roll and pitch and earned less
    than standing at a held -0.5 m/s (0.004-0.012 per step against 0.026,
    bench/results/trot_prior_backward_go1_cpu.json). An actor trained with it on an H100 with 256 envs (t12)
    reshaped it into a backward walk (-0.72 m/s at -0.5), one on the CPU with 16 envs (t14c) cancelled it (docs/notes.md,
    2026-12-22, session 23). With 256 envs on the CPU both actors learnt to walk backward, with it (t17c: -0.77 m/s
    at -0.5, 0.562 of the linear term deployed) and without it (t16c: -0.45, 0.502; session 24); the ``trot``
    preset turns it on."""

    robot_shape: bool = True
    """Whether the pattern (and the actor's u_h, u_k, u_t parameters with it) is mapped onto each robot by its gait
    shape (:mod:`qwm_newton.robots.gait_shape`: the same joint angles as on Go1, the knee pattern's sign following the
    knee's direction), the amplitudes above being Go1's action units; off: every robot gets the pattern in its own
    action units (sessions 19-24, where Go1's pattern moved Spot's joints 2.5 times less and drove the ANYmals' hind
    knees the wrong way). Go1's shape is all ones, so on Go1 both are the same. Open loop at a held 0.5 m/s the shaped
    trot walks Spot at +0.71 m/s (+0.08 unshaped) and ANYmal-C at +0.41 with hip 2 and knee 5 (docs/notes.md,
    2026-12-23)."""

    control_dt: float = 0.02
    """Control period (s) the phase advances by per step; the trainer sets the env's."""

    @property
    def enabled(self) -> bool:
        """Whether the policy has a generator."""
        return self.kind != "none"

    @property
    def param_dim(self) -> int:
        """Extra actor outputs of the generator (u_h, u_k, u_t), 0 when off."""
        return 3 if self.enabled else 0

    @property
    def clock_dim(self) -> int:
        """Extra actor and critic inputs of the generator (cos phi, sin phi), 0 when off."""
        return 2 if self.enabled else 0


@dataclass(frozen=True)
class WorldModelConfig:
    """Everything that defines a QWM agent."""

    obs_dim: int = 48
    """Proprioceptive observation size (paper: 48)."""

    action_dim: int = 12
    """Action size: joint position targets of 12 joints."""

    mu_dim: int = 10
    """Morphology vector size (paper: 10)."""

    command_channels: tuple[int, int] | None = None
    """Observation channels [lo, hi) of the velocity command, which the model then takes as an input instead
    of predicting it (the paper's NMSE treats "the command and previous-action channels" as "inputs rather
    than predicted quantities"): the model state carries the observed command beside h_t and z_t, imagination
    holds it fixed, and the decoder, reward, continuation, actor and critic heads all read it. None: the
    command is one more predicted channel, which imagination must carry in the latent (the layout of
    checkpoints from before 2026-12-15; the trainer sets (9, 12) for new runs, :data:`qwm_newton.sim.observation.OBS_GROUPS`)."""

    num_robots: int = 8
    """Number of robot types, i.e. the range of ``robot_index`` (the shipped cohort has 8)."""

    encoder: EncoderConfig = field(default_factory=EncoderConfig)
    """Dual-tower encoder."""

    rssm: RSSMConfig = field(default_factory=RSSMConfig)
    """Recurrent state-space model and KL objective."""

    heads: HeadsConfig = field(default_factory=HeadsConfig)
    """Decoder, reward and continuation heads."""

    behavior: BehaviorConfig = field(default_factory=BehaviorConfig)
    """Actor-critic in imagination."""

    optim: OptimConfig = field(default_factory=OptimConfig)
    """Optimisers."""

    arn: ARNConfig = field(default_factory=ARNConfig)
    """Adaptive Reward Normaliser."""

    replay: ReplayConfig = field(default_factory=ReplayConfig)
    """Replay and batch sizes."""

    ablation: AblationConfig = field(default_factory=AblationConfig)
    """Component switches."""

    ensemble: EnsembleConfig = field(default_factory=EnsembleConfig)
    """Disagreement ensemble (off unless ``ensemble.size`` >= 2)."""

    gait: GaitConfig = field(default_factory=GaitConfig)
    """The policy's gait generator (off unless ``gait.kind`` is ``trot``)."""

    reward_scale: float = 1.0
    """Factor on the environment's rewards before ARN and the world model see them. The trainer sets it
    to 1 / control dt (50): Isaac Lab's reward manager multiplies every term by dt (0.02 s), which puts
    the rewards at 0.01-0.05 per step, ~50 times below the order-one rewards DreamerV3's two-hot heads,
    return normaliser floor and entropy scale are designed for (docs/notes.md, 2026-12-15). The world
    model's reward predictions are in these scaled units."""

    def __post_init__(self) -> None:
        positive = {
            "obs_dim": self.obs_dim,
            "action_dim": self.action_dim,
            "mu_dim": self.mu_dim,
            "num_robots": self.num_robots,
            "encoder.proprio_units": self.encoder.proprio_units,
            "encoder.proprio_layers": self.encoder.proprio_layers,
            "encoder.morph_units": self.encoder.morph_units,
            "encoder.morph_layers": self.encoder.morph_layers,
            "encoder.fusion_units": self.encoder.fusion_units,
            "rssm.deter": self.rssm.deter,
            "rssm.hidden": self.rssm.hidden,
            "rssm.stoch": self.rssm.stoch,
            "rssm.classes": self.rssm.classes,
            "behavior.horizon": self.behavior.horizon,
            "behavior.slow_critic_every": self.behavior.slow_critic_every,
            "replay.capacity_per_env": self.replay.capacity_per_env,
            "replay.batch_size": self.replay.batch_size,
            "replay.seq_len": self.replay.seq_len,
        }
        if self.replay.sequences_per_robot < 0:
            raise QwmInputError("config field replay.sequences_per_robot must be 0 (off) or positive")
        for name, value in positive.items():
            if value < 1:
                raise QwmInputError(f"config field {name} must be positive")
        check_choices(self)
        if self.heads.num_bins < 2:
            raise QwmInputError("config field heads.num_bins must be at least 2")
        if self.rssm.action_clip is not None and self.rssm.action_clip <= 0.0:
            raise QwmInputError("config field rssm.action_clip must be positive or None")
        if not 0.0 <= self.rssm.unimix < 1.0:
            raise QwmInputError("config field rssm.unimix must lie in [0, 1)")
        if not self.behavior.replay_value_scale >= 0.0:
            raise QwmInputError("config field behavior.replay_value_scale must be a non-negative number")
        if not self.behavior.entropy_coef >= 0.0:  # NaN fails too
            raise QwmInputError("config field behavior.entropy_coef must be a non-negative number")
        if not 0.0 < self.behavior.min_std <= self.behavior.max_std:
            raise QwmInputError("config fields behavior.min_std/max_std need 0 < min_std <= max_std")
        for name, low, high in (
            ("behavior.return_norm", self.behavior.return_norm_low, self.behavior.return_norm_high),
            ("arn", self.arn.low, self.arn.high),
        ):
            if not 0.0 <= low < high <= 1.0:
                raise QwmInputError(f"config fields {name} low/high must satisfy 0 <= low < high <= 1")
        if not self.reward_scale > 0.0:
            raise QwmInputError("config field reward_scale must be a positive number")
        if not 0.0 < self.heads.cont_terminal_weight < float("inf"):
            raise QwmInputError("config field heads.cont_terminal_weight must be a positive number")
        if self.heads.bins_low >= self.heads.bins_high:
            raise QwmInputError("config field heads.bins_low must be below heads.bins_high")
        if self.command_channels is not None:
            lo, hi = self.command_channels
            if not 0 <= lo < hi <= self.obs_dim:
                raise QwmInputError(f"config field command_channels must be [lo, hi) with 0 <= lo < hi <= obs_dim, not {self.command_channels}")
        if min(self.behavior.ppo_epochs, self.behavior.ppo_minibatches) < 1 or not self.behavior.ppo_clip > 0.0:
            raise QwmInputError("config fields behavior.ppo_epochs/ppo_minibatches must be positive and ppo_clip above 0")
        if not self.behavior.ppo_replay_value_scale >= 0.0:
            raise QwmInputError(f"config field behavior.ppo_replay_value_scale must be >= 0, not {self.behavior.ppo_replay_value_scale}")
        if not 0.0 < self.behavior.ppo_discount <= 1.0:
            raise QwmInputError(f"config field behavior.ppo_discount must lie in (0, 1], not {self.behavior.ppo_discount}")
        if not 0.0 <= self.behavior.command_relabel <= 1.0:
            raise QwmInputError("config field behavior.command_relabel must lie in [0, 1]")
        if self.ensemble.size == 1 or self.ensemble.size < 0 or min(self.ensemble.units, self.ensemble.layers) < 1:
            raise QwmInputError("config field ensemble.size must be 0 (off) or at least 2, with positive units and layers")
        if not 0.0 <= self.ensemble.level_decay < 1.0 or not self.ensemble.scale >= 0.0:
            raise QwmInputError("config fields ensemble.level_decay must lie in [0, 1) and ensemble.scale be non-negative")
        for name in ("disagreement_penalty", "disagreement_bonus"):
            if not getattr(self.behavior, name) >= 0.0:
                raise QwmInputError(f"config field behavior.{name} must be a non-negative number")
            if getattr(self.behavior, name) > 0.0 and self.ensemble.size < 2:
                raise QwmInputError(f"config field behavior.{name} needs an ensemble (ensemble.size >= 2)")
        if self.behavior.reward_source != "head" and self.command_channels is None:
            raise QwmInputError(
                f"config field behavior.reward_source={self.behavior.reward_source} needs command_channels (the command as an input)"
            )
        if self.behavior.command_relabel > 0.0 and self.command_channels is None:
            raise QwmInputError("config field behavior.command_relabel needs command_channels (the command as an input)")
        if self.gait.enabled and not (self.gait.hz > 0.0 and self.gait.control_dt > 0.0):
            raise QwmInputError("config fields gait.hz and gait.control_dt must be positive")
        amplitudes = (self.gait.hip_amplitude, self.gait.knee_amplitude, self.gait.abduction_amplitude)
        if self.gait.enabled and not all(math.isfinite(a) for a in amplitudes):
            raise QwmInputError("config fields gait.hip_amplitude, gait.knee_amplitude and gait.abduction_amplitude must be finite numbers")
        if self.gait.enabled and not self.gait.command_speed >= 0.0:
            raise QwmInputError("config field gait.command_speed must be a non-negative number")
        if self.gait.enabled and self.gait.command_speed > 0.0 and self.command_channels is None:
            raise QwmInputError("config field gait.command_speed needs command_channels (the command as an input)")
        if self.gait.enabled and self.action_dim != 12:
            raise QwmInputError(f"config field gait.kind={self.gait.kind} needs the 12 joint targets of a quadruped (action_dim 12)")

    @property
    def command_dim(self) -> int:
        """Number of command channels the model takes as an input (0 when :attr:`command_channels` is None)."""
        return 0 if self.command_channels is None else self.command_channels[1] - self.command_channels[0]

    @property
    def feat_dim(self) -> int:
        """Size of the model state feature feat_t = [h_t, flatten(z_t), c_t] (c_t: the command, when an input)."""
        return self.rssm.deter + self.rssm.stoch * self.rssm.classes + self.command_dim

    @property
    def policy_dim(self) -> int:
        """Size of the actor's output: the joint targets, plus the gait generator's parameters when it is on."""
        return self.action_dim + self.gait.param_dim

    @property
    def policy_feat_dim(self) -> int:
        """Size of the actor's and the critic's input: the model feature, plus the gait clock when it is on."""
        return self.feat_dim + self.gait.clock_dim

    def to_dict(self) -> dict[str, Any]:
        """Nested plain-Python dict (JSON-serialisable), e.g. for checkpoint metadata."""
        from qwm_newton.config_io import to_dict

        return to_dict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> WorldModelConfig:
        """Inverse of :meth:`to_dict`; unknown keys raise :class:`QwmInputError`."""
        from qwm_newton.config_io import from_dict

        return from_dict(cls, data, "world-model config")


def paper_config() -> WorldModelConfig:
    """The paper's appendix sizes; everything unstated is DreamerV3's default."""
    return WorldModelConfig()


def smoke_config() -> WorldModelConfig:
    """Widths of 256 (deter 256, 16 x 16 latents) and symlog-MSE reward head and critic, for runs a CPU makes in minutes.

    Chosen on fixed Go1 data (``bench/reward_head_fit.py``, docs/notes.md 2026-12-15): at the former
    widths of 64 (deter 64, 8 x 8 latents) the reward head's explained variance was 0.45 after 1,500
    updates with a symlog-MSE head and 0.00 after 600 with the two-hot head; 16 x 16 latents alone changed
    nothing (0.45); widths of 256 reached 0.66 after 500 updates and 0.91 after 1,500. End to end from
    scratch on Go1 (with a symlog-MSE critic) the reward head passed 0.5 by ~800 updates and the critic's
    explained variance of its imagined returns 0.7 (docs/notes.md).
    """
    return WorldModelConfig(
        encoder=EncoderConfig(proprio_units=256, proprio_layers=2, morph_units=64, morph_layers=1, fusion_units=256),
        rssm=RSSMConfig(deter=256, hidden=256, stoch=16, classes=16),
        heads=HeadsConfig(
            decoder_units=256, decoder_layers=2, reward_units=256, reward_layers=2, cont_units=256, cont_layers=1,
            reward_head="symlog_mse",
        ),
        behavior=BehaviorConfig(actor_units=256, actor_layers=2, critic_units=256, critic_layers=2, critic_head="symlog_mse"),
        optim=OptimConfig(world_model_lr=3e-4, actor_lr=1e-4, critic_lr=1e-4),
        replay=ReplayConfig(capacity_per_env=1024, batch_size=16, seq_len=32),
    )


def trot_config() -> WorldModelConfig:
    """``smoke``'s widths, a trot generator in the policy and PPO in imagination: Go1 learns to walk from scratch.

    The gait (:class:`GaitConfig`): the trot with its command feedforward at 0.5 m/s (``command_speed``), backward
    commands trotting backward (``backward_trot``). The actor-critic (:class:`BehaviorConfig`): PPO on imagined
    rollouts of 8 steps (``horizon``), 2 epochs x 2 minibatches, at rsl_rl's discount 0.99. Chosen from the runs of
    docs/notes.md, 2026-12-22 (sessions 19-24): DreamerV3's own actor-critic and actors without the generator stood
    still in every run; with it and PPO, at 256 envs (:data:`~qwm_newton.learning.qwm_trainer.RUN_PRESETS`), the
    actor stands for linear commands for its first ~3,000 updates and then walks (t14 on an H100: +0.76 m/s for a held
    +0.5 and -0.64 for -0.5 at 5,038 updates; t17c on the CPU: +0.50 for +0.5 at ~5,100 updates, and at 7,833
    updates 0.562 of the linear term's maximum deployed, walking both ways). With 16 envs the CPU actors cancelled
    the trot for good (t9, t13c, t14c: 5,300-5,600 updates). The generator's cadence is Go1's on every robot, its
    joint angles mapped onto each by its gait shape (``gait.robot_shape``). The run sizes are per robot: 16
    sequences per update for each training robot (``replay.sequences_per_robot``) and, in the run preset, 256 envs and
    117,000 env steps per robot (:data:`~qwm_newton.learning.qwm_trainer.RUN_PRESETS`), so a cohort run makes as many
    updates per collected step as Go1's alone and its actor
    sees each robot as often (docs/notes.md, 2026-12-23: c4 walked the Unitrees and Spot, c3 with 16 sequences in
    all stood). The continuation head weighs the falls 10 times (``heads.cont_terminal_weight``), and the run preset
    keeps a quarter of each robot's envs at the generator's own trot (``collect_gait_share``): the settings of the
    best cohort run measured, c8 (docs/notes.md, 2026-12-24, session 29: A1, Go1, Go2 and Spot at 0.62-0.69 of the
    linear term's maximum deployed; c5, with the weight alone, 0.28-0.61 at 4,770 updates against c8's 5,900, so
    what each of the two adds is not yet separated). The feedforward
    reads the command, so the preset has the observation's command channels as a model input (``qwm train``'s
    default; with ``--no-command-input`` the config check refuses it). ``qwm train``'s default preset."""
    from qwm_newton.sim.observation import obs_channels

    base = smoke_config()
    return dataclasses.replace(
        base,
        command_channels=obs_channels("command"),
        gait=dataclasses.replace(base.gait, kind="trot", command_speed=0.5, backward_trot=True),
        heads=dataclasses.replace(base.heads, cont_terminal_weight=10.0),
        behavior=dataclasses.replace(base.behavior, algorithm="ppo", horizon=8, ppo_epochs=2, ppo_minibatches=2),
        replay=dataclasses.replace(base.replay, sequences_per_robot=base.replay.batch_size),
    )


def debug_config() -> WorldModelConfig:
    """Every width at its minimum (one layer, 16 units, 4 x 4 latents, horizon 3), for unit tests."""
    return WorldModelConfig(
        encoder=EncoderConfig(proprio_units=16, proprio_layers=1, morph_units=8, morph_layers=1, fusion_units=16),
        rssm=RSSMConfig(deter=16, hidden=16, stoch=4, classes=4),
        heads=HeadsConfig(
            decoder_units=16, decoder_layers=1, reward_units=16, reward_layers=1, cont_units=16, cont_layers=1
        ),
        behavior=BehaviorConfig(actor_units=16, actor_layers=1, critic_units=16, critic_layers=1, horizon=3),
        replay=ReplayConfig(capacity_per_env=64, batch_size=4, seq_len=8),
    )


PRESETS: dict[str, Callable[[], WorldModelConfig]] = {
    "paper": paper_config,
    "smoke": smoke_config,
    "trot": trot_config,
    "debug": debug_config,
}
"""Named presets; call the value to get a fresh config."""

DEFAULT_PRESET = "trot"
"""The preset ``qwm train`` runs without ``--preset`` on every device: the one whose runs walk (:func:`trot_config`).
``paper`` is the paper's sizes with DreamerV3's learner, whose actors stood still on every robot (docs/notes.md,
2026-12-15 on)."""


ABLATIONS: dict[str, AblationConfig] = {
    "full": AblationConfig(),
    "wo_pme": AblationConfig(use_pme=False),
    "wo_arn": AblationConfig(use_arn=False),
    "wo_rssm_conditioning": AblationConfig(mu_in_rssm=False),
    "wo_encoder_conditioning": AblationConfig(mu_in_encoder=False),
    "wo_arn_rssm_conditioning": AblationConfig(use_arn=False, mu_in_rssm=False),
    "wo_arn_encoder_conditioning": AblationConfig(use_arn=False, mu_in_encoder=False),
    "dreamerv3": AblationConfig(use_pme=False, use_arn=False, dreamerv3_learner=True),
}
"""The paper's ablation variants (appendix "Ablation Study") by name."""


def ablation_from_switches(use_pme: bool = True, use_arn: bool = True, mu_in_rssm: bool = True, mu_in_encoder: bool = True) -> str:
    """The :data:`ABLATIONS` name that behaves like these switches (the CLI's ``--no-*`` flags).

    Switches are compared by effect: without PME neither mu path exists, and with both mu paths off
    the model is the no-PME one. Neither mu path and no ARN is ``dreamerv3``, DreamerV3's learner with it
    (:attr:`AblationConfig.dreamerv3_learner`).
    """
    wanted = AblationConfig(use_pme, use_arn, mu_in_rssm, mu_in_encoder)

    def effect(a: AblationConfig) -> tuple[bool, bool, bool]:
        return (a.encoder_uses_mu, a.rssm_uses_mu, a.use_arn)

    for name, candidate in ABLATIONS.items():
        if effect(candidate) == effect(wanted):
            return name
    raise QwmInputError("no ablation variant matches these switches")  # every combination is covered


def _parse_value(key: str, text: str, current: Any) -> Any:
    """``text`` as a value of the type of the field's ``current`` value (None-valued fields take a
    number, ``none`` or a string)."""
    lowered = text.strip().lower()
    try:
        if isinstance(current, bool):
            if lowered not in ("true", "false", "1", "0"):
                raise ValueError
            return lowered in ("true", "1")
        if isinstance(current, int):
            return int(text)
        if isinstance(current, float):
            return float(text)
        if current is None:
            if lowered in ("none", "null"):
                return None
            try:
                return float(text)
            except ValueError:
                return text
        return type(current)(text)
    except ValueError:
        raise QwmInputError(f"config override {key}={text}: expected a {type(current).__name__}") from None


def apply_overrides(config: WorldModelConfig, overrides: tuple[str, ...] | list[str]) -> WorldModelConfig:
    """``config`` with ``section.field=value`` (or top-level ``field=value``) settings applied in order,
    as DreamerV3's ``--agent.key value`` flags do (``qwm train --set behavior.entropy_coef=3e-4``).

    Values are parsed as the field's type; an unknown key or a malformed value raises
    :class:`QwmInputError`, and so does a result that fails the config's own checks.
    """
    sections = [f.name for f in dataclasses.fields(config) if dataclasses.is_dataclass(getattr(config, f.name))]
    for item in overrides:
        key, sep, text = item.partition("=")
        key = key.strip()
        if not sep or not key:
            raise QwmInputError(f"config override '{item}' is not of the form key=value")
        section, _, name = key.rpartition(".")
        if section:
            if section not in sections:
                raise QwmInputError(f"unknown world-model config section '{section}' (known: {', '.join(sections)})")
            part = getattr(config, section)
            if name not in {f.name for f in dataclasses.fields(part)}:
                raise QwmInputError(f"unknown world-model config key '{key}'")
            value = _parse_value(key, text, getattr(part, name))
            config = dataclasses.replace(config, **{section: dataclasses.replace(part, **{name: value})})
        else:
            if name not in {f.name for f in dataclasses.fields(config)} or name in sections:
                raise QwmInputError(f"unknown world-model config key '{key}'")
            config = dataclasses.replace(config, **{name: _parse_value(key, text, getattr(config, name))})
    return config


def preset(name: str, ablation: str = "full") -> WorldModelConfig:
    """The preset ``name`` (see :data:`PRESETS`) with the ablation ``ablation`` (see :data:`ABLATIONS`)."""
    if name not in PRESETS:
        raise QwmInputError(f"unknown world-model preset '{name}' (known: {', '.join(PRESETS)})")
    if ablation not in ABLATIONS:
        raise QwmInputError(f"unknown ablation '{ablation}' (known: {', '.join(ABLATIONS)})")
    config = dataclasses.replace(PRESETS[name](), ablation=ABLATIONS[ablation])
    if config.ablation.dreamerv3_learner:
        return dreamerv3_learner(config)
    return config


def dreamerv3_learner(config: WorldModelConfig) -> WorldModelConfig:
    """``config`` with plain DreamerV3's policy learner (:attr:`AblationConfig.dreamerv3_learner`): no gait generator,
    :class:`BehaviorConfig`'s DreamerV3 defaults with ``config``'s actor and critic widths and critic head, rewards from
    the reward head. The world model, the replay and the run sizes are ``config``'s."""
    b = config.behavior
    behavior = BehaviorConfig(
        actor_units=b.actor_units, actor_layers=b.actor_layers, critic_units=b.critic_units, critic_layers=b.critic_layers,
        critic_head=b.critic_head, reward_source="head",
    )
    return dataclasses.replace(config, gait=GaitConfig(), behavior=behavior)
