"""QWM training: collect in the heterogeneous env, train the world model and the policy in imagination.

The runner/algorithm split of rsl_rl: :class:`QWMTrainer` owns the environment, the replay and the
:class:`~qwm_newton.learning.world_model.agent.QWMAgent` (the algorithm), and alternates

* :meth:`QWMTrainer.collect` — one env step for all envs with the current policy (posterior
  state carried per env, reset on ``is_first``), stored in the sequence replay with robot index
  and mu; finished episodes store their final observation marked ``is_last`` (and
  ``is_terminal`` for falls, not time-outs);
* :meth:`QWMTrainer.update` — gradient steps on replayed sequences, as many as the train ratio
  asks: ``train_ratio`` replayed steps per env step, so one collect step of ``N`` envs earns
  ``N * train_ratio / (batch_size * seq_len)`` updates (DreamerV3's definition).

Checkpoints (:mod:`qwm_newton.learning.checkpoint`) hold the agent (networks, optimisers, ARN), the full
replay, the counters, the sampling generator and torch's RNG, and the mu normaliser; ``resume``
continues the same run (from an agent copy without the replay, with the replay prefilled again). The
simulator state itself is not saved: after a resume every environment starts a fresh episode (documented; the next *update* is identical to an
uninterrupted run's, which the tests check).

Several processes (``dist=`` a :class:`~qwm_newton.learning.distributed.DistributedContext`; rules shared
with the baselines in :mod:`qwm_newton.learning.distributed`): ``cfg.num_envs`` and ``cfg.steps`` are
totals over the ranks; rank r simulates its :func:`~qwm_newton.learning.distributed.shard_envs` share
(global env ids :func:`~qwm_newton.learning.distributed.shard_range`) and keeps a replay of its own envs;
every update samples ``batch_size`` sequences on each rank (the effective batch is
``world_size * batch_size``) and the agent averages the gradients and pools the ARN batch over the
ranks. The train ratio is kept: one collect step of ``num_envs`` envs in total earns
``num_envs * train_ratio / (world_size * batch_size * seq_len)`` updates, the same on every rank.
Rank 0 writes TensorBoard (means over the ranks of the losses and episode statistics) and the
checkpoints. A checkpoint holds one replay whose env rows are the global env ids (rank 0's rows,
then rank 1's, ...): the ranks send their rows to rank 0, which writes the one file. On resume,
with any number of processes, each env takes a saved row of its own robot (the row of its global
env id when the layout is the same; another world size lays the robots out differently, and
:func:`~qwm_newton.learning.replay.rows_for_robots` pairs each robot's saved rows with its envs now), so a
run with the same total ``num_envs`` resumes with its full replay on 1, 2 or 8 processes; with a
different total (or a replay saved before mu was kept per env) the replay starts empty and is
prefilled again (one sequence length per env) before updates resume.
Networks, optimisers, ARN and counters always restore; the replay-sampling generator and torch's
RNG are saved for every rank and restored for the ranks that existed (a new rank keeps its fresh
``seed + rank`` streams).
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import torch

from qwm_newton.config_io import to_dict
from qwm_newton.errors import QwmInputError
from qwm_newton.learning.checkpoint import (
    Checkpoint,
    check_same_run,
    rotate_checkpoints,
    save_checkpoint,
)
from qwm_newton.learning.distributed import DistributedContext, global_assignment, shard_range
from qwm_newton.learning.exploration import CorrelatedNoise, TrotNoise, noise_levels, share_per_robot
from qwm_newton.learning.run_folder import open_run_folder
from qwm_newton.learning.signals import sigterm_as_interrupt

if TYPE_CHECKING:
    from qwm_newton.sim.reward_config import RewardOverride

DEFAULT_REWARD_SOURCE = "decoded_tracking"
"""The reward source of a run with the command as an input, unless plain DreamerV3 (:attr:`QWMTrainConfig.reward_source`)."""


@dataclass(frozen=True)
class QWMTrainConfig:
    """Run settings of a QWM training run (the model itself is a world-model preset)."""

    preset: str = "smoke"
    """World-model preset: ``paper``, ``smoke``, ``trot`` or ``debug`` (:data:`~qwm_newton.learning.world_model.config.PRESETS`;
    ``qwm train``'s default is ``trot``)."""
    ablation: str = "full"
    """Ablation variant (``full``, ``wo_pme``, ``wo_arn``, ``dreamerv3``, ...)."""
    num_envs: int = 16
    """Parallel environments (the ``smoke`` run's; :meth:`from_preset` gives each preset's)."""
    steps: int = 4000
    """Total env steps to collect (summed over envs)."""
    seed: int = 0
    """Seed of the env, the networks and replay sampling."""
    device: str = "cpu"
    """Torch/Warp device."""
    train_ratio: float = 64.0
    """Replayed steps per env step (DreamerV3's train ratio)."""
    batch_size: int | None = None
    """Sequences per update, in all; None: the preset's (``replay.batch_size``, or ``replay.sequences_per_robot`` x the
    training robots where the preset sets that). With many envs the update is
    dispatch-bound, so a larger batch at the same train ratio means fewer, hardly slower updates."""
    compile: str | None = None
    """``torch.compile`` mode of the update (:meth:`QWMAgent.compile`: the world-model loss and the
    actor-critic's imagination and losses, one graph each): one of :data:`COMPILE_MODES`; None: eager. ``qwm train``
    without ``--compile`` sets it by :func:`resolve_compile_mode` (CUDA graphs on one CUDA device).
    Not part of the model: a run may resume with another mode."""
    entropy_coef: float | None = None
    """The actor's entropy bonus; None: the preset's (``BehaviorConfig.entropy_coef``, 3e-5; DreamerV3's is 3e-4).
    Part of the model config, so a resumed run must pass the same value."""
    command_input: bool = True
    """Give the world model the velocity command as an input of its state instead of a channel it predicts
    (:attr:`~qwm_newton.learning.world_model.config.WorldModelConfig.command_channels`: the observation's ``command`` group),
    as the paper treats it: imagination then holds the command fixed and every head reads it exactly. With it the
    critic fits its targets (value EV 0.96 against 0.04 without) and the model rates the actor's behaviour as
    the simulator does (docs/notes.md, 2026-12-15). Part of the model config: runs from before it (False) resume
    with ``--no-command-input``."""
    reward_source: str | None = None
    """Where the actor-critic's imagined rewards come from (``qwm train --reward-source``;
    :attr:`~qwm_newton.learning.world_model.config.BehaviorConfig.reward_source`): ``decoded_tracking``, ``head`` or
    ``decoded_tracking_only``. None: ``decoded_tracking`` with :attr:`command_input` (the tracking terms computed from
    the decoded states, the reward head fitted to the rest: docs/notes.md, 2026-12-18), ``head`` for the ``dreamerv3``
    ablation (plain DreamerV3's learner, :attr:`~qwm_newton.learning.world_model.config.AblationConfig.dreamerv3_learner`)
    and without the command input (which the decoded terms need). Part of the model
    config: runs from before 2026-12-18 resume with ``--reward-source head``."""
    collect_with: str | None = None
    """A checkpoint (any algorithm) whose deterministic policy collects the data instead of the QWM actor
    (``qwm train --collect-with CKPT``). The world model then learns from another policy's
    experience and the actor only in imagination: the controlled experiment that tells a broken model or
    actor-critic (an actor that fails on a walker's data) from missing exploration (docs/training.md)."""
    collect_noise: float = 0.5
    """Std of the Gaussian noise added to the actions of :attr:`collect_with`'s policy: a deterministic walker
    shows the world model no action but its own, so it cannot learn what other actions do (the Go1 PPO
    walker's own exploration std was 0.67 at the end of its training). Unused without ``collect_with``."""
    collect_with_share: float = 1.0
    """Share of the envs (the lowest global env ids) that :attr:`collect_with`'s policy drives; the others
    collect with the QWM actor, so the replay holds both the walker's experience and the learner's own (the
    states a standing actor reaches, which a walker never shows: docs/notes.md, 2026-12-15). 1: all of them."""
    collect_switch_steps: float = 0.0
    """Mean length, in control steps, of the stretches during which one policy drives an env: every step each
    env re-draws its driver with probability 1 / collect_switch_steps, :attr:`collect_with`'s policy with
    probability :attr:`collect_with_share`, else the QWM actor (stretches of geometric length). The replay then
    holds hand-overs inside episodes: a gait stopped by another policy's actions and a gait started from
    wherever the other policy left the robot, which envs with one driver for the whole run never show
    (docs/notes.md, 2026-12-18). 0: each env keeps its driver (the lowest env ids :attr:`collect_with`'s).
    Unused without ``collect_with``."""
    collect_noise_spread: bool = False
    """Give the envs a population of :attr:`collect_noise` levels, evenly from 0 (the walker itself) to
    :attr:`collect_noise` (Ape-X's per-actor exploration levels), instead of one level for all: the data then
    holds both the walker's good tracking and the poor tracking of the noisiest envs, which the reward head
    needs to learn what tracking is worth (docs/notes.md, 2026-12-15). Unused without ``collect_with``."""
    noise_correlation: float = 0.0
    """Correlation rho in [0, 1) from one control step to the next of the collection's exploration noise
    (the QWM actor's samples, or :attr:`collect_with`'s added noise): an AR(1) process with the same N(0, 1)
    marginal (:class:`~qwm_newton.learning.exploration.CorrelatedNoise`), persisting for ~1 / (1 - rho) steps;
    0: independent draws every step (DreamerV3's). Imagination always samples independently."""
    collect_trot: float = 0.0
    """Amplitude, in action units, of trot-phase oscillations added to every collected action
    (:class:`~qwm_newton.learning.exploration.TrotNoise`; ``qwm train --collect-trot A``), whoever drives the env: the
    diagonal leg pairs swing half a cycle apart, forward or backward and turning, at a cadence each env draws from
    :attr:`collect_trot_hz` at every episode start. The envs' amplitudes are spread evenly from 0 (the actor alone, as
    it is deployed) to A over the run's envs, so the replay holds both. An exploration prior for runs from scratch,
    where the actor's own independent draws never make the legs step and the model therefore never sees a gait
    (docs/notes.md, 2026-12-21/22). 0: off."""
    collect_trot_hz: tuple[float, float] = (1.5, 4.5)
    """Range of the cadences (Hz) of :attr:`collect_trot`'s oscillations (Go1's walker steps at ~5 Hz: bench/gait_statistics.py)."""
    collect_gait_share: float = 0.0
    """With the policy's trot generator (``gait.kind=trot``): share of each robot's envs, spread evenly over them
    (:func:`~qwm_newton.learning.exploration.share_per_robot`), whose collected actions keep the generator's own
    amplitudes: the actor's three gait modulations are set to 0 there, its residual joint targets are sampled as
    usual (``qwm train --collect-gait-share S``). An actor that switches the trot off early leaves a replay without
    trots, on which the world model misjudges the trot it could return to (docs/notes.md, 2026-12-24); these envs
    keep showing it. The actor itself still learns only in imagination. 0: off."""
    overrides: tuple[str, ...] = ()
    """World-model config settings ``section.field=value`` applied last, after the preset and the run's
    own settings (:func:`~qwm_newton.learning.world_model.config.apply_overrides`; ``qwm train --set``). Part of
    the model config, so a resumed run must pass the same ones."""
    reward_overrides: tuple[str, ...] = ()
    """Reward term weights ``SET.TERM=WEIGHT`` replaced in the robots' weight sets, in the env and the world model's
    tracking terms (:class:`~qwm_newton.sim.reward_config.RewardOverride`; ``qwm train --reward-weight``); empty: the
    paper's tables. Kept in the checkpoint, so a resumed run must pass the same ones."""
    prefill_steps: int = 0
    """Env steps (summed over envs) collected before the first update; 0 = one sequence length per env."""
    checkpoint_every: int = 0
    """Env steps (summed over envs) between checkpoints; 0: by :attr:`checkpoint_minutes` alone. A run
    killed outright (SIGKILL, the out-of-memory killer, a machine taken back) loses at most one interval."""
    checkpoint_minutes: float = 15.0
    """Wall-clock minutes between checkpoints; 0: by :attr:`checkpoint_every` alone (both 0: only at the end,
    on Ctrl-C and on SIGTERM). 15 minutes: DreamerV3's ``run.save_every`` of 900 s."""
    random_initial_episode_length: bool = True
    """Start every env at a random point of its first episode (rsl_rl's ``init_at_random_ep_len``,
    which the PPO baselines use too), so time-outs, resets and the episode statistics in the logs
    spread over time instead of arriving for every env at once, every ``max_episode_length`` steps."""
    keep_last: int = 3
    """Checkpoints kept in the output folder."""
    log_every: int = 10
    """Collect steps between TensorBoard writes."""

    def __post_init__(self) -> None:
        if not self.collect_noise >= 0.0:  # NaN fails too
            raise QwmInputError(f"collect_noise (--collect-noise) must be a non-negative number, not {self.collect_noise}")
        if not 0.0 < self.collect_with_share <= 1.0:
            raise QwmInputError(f"collect_with_share (--collect-with-share) must lie in (0, 1], not {self.collect_with_share}")
        if not (self.collect_switch_steps == 0.0 or self.collect_switch_steps >= 1.0):  # NaN fails too
            raise QwmInputError(
                f"collect_switch_steps (--collect-switch-steps) must be 0 (off) or at least 1, not {self.collect_switch_steps}"
            )
        if self.reward_source is not None:
            from qwm_newton.learning.world_model.config import REWARD_SOURCES

            if self.reward_source not in REWARD_SOURCES:
                raise QwmInputError(
                    f"reward_source (--reward-source) must be one of {', '.join(REWARD_SOURCES)}, not {self.reward_source!r}"
                )
        if not 0.0 <= self.noise_correlation < 1.0:
            raise QwmInputError(f"noise_correlation (--noise-correlation) must lie in [0, 1), not {self.noise_correlation}")
        if not self.collect_trot >= 0.0:
            raise QwmInputError(f"collect_trot (--collect-trot) must be a non-negative number, not {self.collect_trot}")
        if not 0.0 <= self.collect_gait_share <= 1.0:
            raise QwmInputError(f"collect_gait_share (--collect-gait-share) must lie in [0, 1], not {self.collect_gait_share}")
        low, high = self.collect_trot_hz
        if not 0.0 < low <= high:
            raise QwmInputError(f"collect_trot_hz must be (low, high) with 0 < low <= high, not {self.collect_trot_hz}")
        self.parsed_reward_overrides()  # a malformed one fails before anything is built

    def parsed_reward_overrides(self) -> tuple[RewardOverride, ...]:
        """:attr:`reward_overrides` as :class:`~qwm_newton.sim.reward_config.RewardOverride` s (the env's and the run
        folder's form)."""
        from qwm_newton.sim.reward_config import parse_reward_overrides

        return parse_reward_overrides(self.reward_overrides)

    @classmethod
    def from_preset(cls, preset: str, robots: int = 1, **settings) -> QWMTrainConfig:
        """The run of world-model preset ``preset`` for ``robots`` training robots (:data:`RUN_PRESETS`: its envs, env
        steps and train ratio), with any other field in ``settings``; what ``qwm train --preset NAME`` runs.

        A run preset's ``collect_gait_share`` applies where the model's policy has the gait generator: under the
        ``dreamerv3`` ablation (``settings["ablation"]``) or an override that removes it (``--set gait.kind=none``), the
        run collects with the actor alone."""
        from qwm_newton.learning.world_model.config import PRESETS, apply_overrides
        from qwm_newton.learning.world_model.config import preset as model_preset

        if preset not in PRESETS:
            raise QwmInputError(f"unknown world-model preset '{preset}' (known: {', '.join(PRESETS)})")
        if robots < 1:
            raise QwmInputError(f"a run needs at least one training robot, not {robots}")
        run = {}
        for key, value in RUN_PRESETS.get(preset, {}).items():
            if key in PER_ROBOT_SIZES:
                run[PER_ROBOT_SIZES[key]] = int(value * robots)
            else:
                run[key] = value
        if "collect_gait_share" in run:
            model = apply_overrides(model_preset(preset, settings.get("ablation", "full")), settings.get("overrides", ()))
            if not model.gait.enabled:
                del run["collect_gait_share"]
        return cls(preset=preset, **{**run, **settings})


RUN_PRESETS: dict[str, dict[str, float]] = {
    "paper": {"num_envs": 4096, "steps": 50_000_000, "train_ratio": 0.5},
    "smoke": {"num_envs": 16, "steps": 4000, "train_ratio": 64.0},
    "trot": {"envs_per_robot": 256, "steps_per_robot": 117_000, "train_ratio": 64.0, "collect_gait_share": 0.25},
    "debug": {"num_envs": 8, "steps": 400, "train_ratio": 32.0},
}
"""Run sizes per world-model preset, as DreamerV3's ``configs.yaml`` keeps ``run.steps`` and
``run.train_ratio`` beside the model sizes: the paper's 4096 envs and 50 M env steps; with thousands of
envs DreamerV3's train ratio of 64 would ask for hundreds of updates per env step, so the paper run
replays 0.5 steps per env step (one update of 16 x 64 per 2048 env steps). ``trot`` gives its sizes per training
robot (:data:`PER_ROBOT_SIZES`), with its batch per robot (``replay.sequences_per_robot``): the cohort minus ANYmal-D
is 1,792 envs and 819,000 env steps (~13,600 updates after the 57,344-step prefill), Go1 alone 256 envs and 117,000
env steps, 32 updates per collect step of all envs in both; a quarter of each robot's envs collect at the
generator's own trot (:attr:`QWMTrainConfig.collect_gait_share`). The length is the measured need of the cohort's
slowest learners: at 8,000 updates the ANYmals tracked 31-34 % of the linear term per step, at 11,526 updates
(818,944 env steps, c8 resumed as c11 and c12c) 61-66 %, every training robot above 60 % (docs/notes.md, 2026-12-24,
session 33). Go1 alone needs fewer: 64,000 env steps (7,008 updates) deploy at 0.622 of the term on the CPU
(``--steps 64000``, 130 minutes on two cores)."""

PER_ROBOT_SIZES: dict[str, str] = {"envs_per_robot": "num_envs", "steps_per_robot": "steps"}
"""Keys of :data:`RUN_PRESETS` given per training robot: the :class:`QWMTrainConfig` field each sets, times the
run's training robots."""


PER_ROBOT_METRICS: dict[str, str] = {
    "arn/scale_": "arn/sigma_R",
    "behavior/advantage_std_": "behavior/advantage_std",
    "behavior/imag_return_": "behavior/imag_return",
}
"""Agent metrics given per robot index (``<key><r>``) and the TensorBoard tag each is logged under (``<tag>/<robot>``)."""


COMPILE_MODES = ("default", "reduce-overhead", "max-autotune", "max-autotune-no-cudagraphs")
"""``torch.compile`` modes :attr:`QWMTrainConfig.compile` accepts ("reduce-overhead": CUDA graphs)."""


EAGER = "none"
"""``qwm train --compile none``: the eager update, also where the default would compile."""

CUDA_DEFAULT_COMPILE = "reduce-overhead"
"""The update's ``torch.compile`` mode when ``qwm train --compile`` is not given and the run is one process on a CUDA
device (:func:`resolve_compile_mode`): CUDA graphs. The cohort's trot update makes 12.7 updates/s against 7.8 eager
on an H200 (``bench/results/wm_update_trot_h200.json``), and the cohort run c12c trained at 15.3 updates/s of wall time,
collection included, on an H100 after ~100 s of warm-up (docs/notes.md, 2026-12-24, session 33)."""


def check_compile_mode(mode: str | None) -> None:
    """Refuse a ``--compile`` value that is neither None, :data:`EAGER` nor one of :data:`COMPILE_MODES`."""
    if mode is not None and mode != EAGER and mode not in COMPILE_MODES:
        raise QwmInputError(f"unknown --compile mode '{mode}' (known: {', '.join((*COMPILE_MODES, EAGER))})")


def resolve_compile_mode(mode: str | None, device: str, world_size: int = 1) -> str | None:
    """The :attr:`QWMTrainConfig.compile` of ``qwm train --compile MODE`` on ``device``: a given mode as it is
    (:data:`EAGER`: None, the eager update); none given, :data:`CUDA_DEFAULT_COMPILE` for one process on a CUDA device,
    else eager: on the CPU the plain mode gave 1.7x at smoke width after a 228-s compile, which short CPU runs do not
    earn back, and CUDA graphs under DDP (``world_size`` > 1) have not been measured."""
    check_compile_mode(mode)
    if mode == EAGER:
        return None
    if mode is None and device.startswith("cuda") and world_size == 1:
        return CUDA_DEFAULT_COMPILE
    return mode

ACTION_CLIP = 10.0
"""Actions are clipped to [-ACTION_CLIP, ACTION_CLIP] before the env (rsl_rl's ``clip_actions`` role);
the world model sees the same clip in imagination (``rssm.action_clip``)."""


def world_model_config(cfg: QWMTrainConfig, num_robots: int, reward_dt: float):
    """The preset with the run's robot count, batch size, action clip, reward scale, entropy bonus, command
    input, reward source and overrides; a collection setting that contradicts the policy's gait generator raises
    :class:`QwmInputError`.

    The env's reward terms are multiplied by the control dt (``reward_dt``, 0.02 s, as Isaac Lab's
    RewardManager does), which puts them at 0.01-0.05 per step; the world model sees them times
    1 / ``reward_dt`` (rewards per second, of order one per step as DreamerV3 is designed for), for every
    ablation. (Before, the return normaliser's floor was scaled by dt instead, which left the reward head
    and critic with targets too small to resolve: docs/notes.md, 2026-12-15.)
    """
    from qwm_newton.learning.world_model.config import apply_overrides, preset
    from qwm_newton.sim.observation import obs_channels

    wm = preset(cfg.preset, cfg.ablation)
    replay = wm.replay  # --batch-size is the whole batch, whatever the preset's sequences per robot
    if cfg.batch_size is not None:
        replay = dataclasses.replace(replay, batch_size=cfg.batch_size, sequences_per_robot=0)
    behavior = wm.behavior
    if cfg.entropy_coef is not None:
        behavior = dataclasses.replace(behavior, entropy_coef=cfg.entropy_coef)
    source = cfg.reward_source
    if source is None:
        source = DEFAULT_REWARD_SOURCE if cfg.command_input and not wm.ablation.dreamerv3_learner else "head"
    behavior = dataclasses.replace(behavior, reward_source=source)
    wm = dataclasses.replace(
        wm,
        num_robots=num_robots,
        replay=replay,
        behavior=behavior,
        rssm=dataclasses.replace(wm.rssm, action_clip=ACTION_CLIP),
        reward_scale=1.0 / reward_dt,
        command_channels=obs_channels("command") if cfg.command_input else None,
    )
    wm = apply_overrides(wm, cfg.overrides)
    if wm.replay.sequences_per_robot > 0:  # the batch scales with the training robots (ReplayConfig.sequences_per_robot)
        if any(item.partition("=")[0].strip() == "replay.batch_size" for item in cfg.overrides):
            raise QwmInputError(
                f"this preset's batch is replay.sequences_per_robot ({wm.replay.sequences_per_robot}) x the training robots; "
                "give the whole batch with --batch-size, or with --set replay.sequences_per_robot=0 before replay.batch_size"
            )
        wm = dataclasses.replace(wm, replay=dataclasses.replace(wm.replay, batch_size=wm.replay.sequences_per_robot * num_robots))
    if wm.gait.enabled and (cfg.collect_with is not None or cfg.collect_trot > 0.0):
        raise QwmInputError("gait.kind=trot makes the trot part of the policy: drop --collect-with and --collect-trot")
    if cfg.collect_gait_share > 0.0 and not wm.gait.enabled:
        raise QwmInputError(
            "--collect-gait-share keeps the policy's trot generator at its amplitudes: it needs a policy with the generator "
            "(--preset trot without --ablation dreamerv3, or --set gait.kind=trot)"
        )
    if wm.gait.enabled:  # the generator's phase advances by the env's control period
        wm = dataclasses.replace(wm, gait=dataclasses.replace(wm.gait, control_dt=reward_dt))
    return wm


class QWMTrainer:
    """Runner of a QWM training run (env + replay + agent + logging + checkpoints)."""

    def __init__(
        self,
        cohort: tuple[str, ...],
        holdout: tuple[str, ...],
        cfg: QWMTrainConfig,
        out: Path,
        mu_normalizer=None,
        dist: DistributedContext | None = None,
    ):
        from qwm_newton.learning.distributed import rank_env_config
        from qwm_newton.learning.replay import SequenceReplay
        from qwm_newton.learning.world_model.agent import QWMAgent
        from qwm_newton.sim.env import HeteroLocomotionEnv

        check_compile_mode(cfg.compile)
        self.dist = dist if dist is not None else DistributedContext.single(cfg.device)
        rank = self.dist.rank
        torch.manual_seed(cfg.seed + rank)
        self.collect_policy = None
        """The external data policy of ``cfg.collect_with`` (``policy(obs, is_first) -> actions``), or None."""
        if cfg.collect_with is not None:  # before the scene is built: a bad checkpoint fails at once
            from qwm_newton.eval.evaluate import load_policy

            with torch.random.fork_rng(devices=[]):  # the policy's construction leaves the run's seeded RNG as it was
                self.collect_policy, _ = load_policy(cfg.collect_with, device=str(self.dist.device))
        self.cfg = cfg
        self.cohort = tuple(cohort)
        self.holdout = tuple(holdout)
        self.out = Path(out)
        env_cfg = rank_env_config(self.cohort, cfg.num_envs, cfg.seed, self.dist, reward_overrides=cfg.parsed_reward_overrides())
        self.env = HeteroLocomotionEnv(env_cfg, mu_normalizer=mu_normalizer)
        self.device = self.env.device
        self.local_envs = self.env.num_envs
        """Envs of this rank (``cfg.num_envs`` is the total over the ranks)."""
        self.env_rows = shard_range(cfg.num_envs, self.dist.world_size, rank)
        """Global env ids of this rank's envs: its rows of a checkpoint's replay."""
        self.wm_config = world_model_config(cfg, len(self.cohort), self.env.control_dt)
        self.gait = self.wm_config.gait.enabled
        """Whether the policy has a gait generator (``--set gait.kind=trot``): the replay then keeps each step's gait
        phase, the start of imagination from that step."""
        from qwm_newton.learning.world_model.tracking import TrackingTerms

        tracking = TrackingTerms.of(self.env.profiles, self.env.control_dt, self.device, self.env.cfg.reward_overrides)
        self.agent = QWMAgent(self.wm_config, device=self.device, distributed=self.dist, tracking=tracking)
        if cfg.compile is not None:
            self.agent.compile(cfg.compile)
        self.agent.synchronize()
        self._gait_shapes = torch.as_tensor(self.env.gait_shape_by_robot, device=self.device)
        """[num_robots, 12] each training robot's gait shape (:mod:`qwm_newton.robots.gait_shape`), looked up by the
        replayed robot index for imagination."""
        self.replay = SequenceReplay(self.local_envs, self.wm_config.replay.capacity_per_env, device=self.device, gait_phase=self.gait)
        self.generator = torch.Generator(device="cpu").manual_seed(cfg.seed + 17 + rank)
        self.env_steps = 0
        """Env steps collected, summed over the ranks."""
        self.updates = 0
        self._update_credit = 0.0
        self._prefill_from = 0
        self.replay_restored = False
        """Whether :meth:`restore` loaded the checkpoint's replay rows (False: it restarts empty)."""
        self.checkpoint_path: Path | None = None
        """The checkpoint this trainer was resumed from (:func:`build_qwm_trainer`), None for a new run."""
        self.replay_restore_note = ""
        """Why :meth:`restore` did not load the checkpoint's replay (empty when it did, or without a restore)."""
        if cfg.random_initial_episode_length:
            offsets = torch.randint(
                0, self.env.max_episode_length, (self.local_envs,), generator=torch.Generator().manual_seed(cfg.seed + 29 + rank)
            )
            self.env.episode_length_buf.copy_(offsets.to(self.env.episode_length_buf.device))
        self._obs = self.env.get_observations()
        self._state = None
        self._noise = CorrelatedNoise(self.local_envs, self.wm_config.policy_dim, cfg.noise_correlation, self.device)
        """The collection's exploration draws (restarted at episode starts)."""
        self._trot = None
        """The collection's trot-phase oscillations (:attr:`QWMTrainConfig.collect_trot`), None when off."""
        if cfg.collect_trot > 0.0:
            amplitude = noise_levels(self.local_envs, cfg.collect_trot, True, self.env_rows.start, cfg.num_envs)
            generator = torch.Generator().manual_seed(cfg.seed + 37 + rank)
            self._trot = TrotNoise(amplitude.to(self.device), self.env.control_dt, cfg.collect_trot_hz, generator)
        self._kept_gait = share_per_robot(self.env.robot_index, cfg.collect_gait_share) if cfg.collect_gait_share > 0.0 else None
        """Envs [local_envs] whose collected actions keep the trot generator's amplitudes
        (:attr:`QWMTrainConfig.collect_gait_share`), None when off."""
        teacher_envs = max(1, round(cfg.collect_with_share * cfg.num_envs))
        global_ids = torch.arange(self.env_rows.start, self.env_rows.stop, device=self.device)
        self._taught = global_ids < teacher_envs if cfg.collect_with is not None else torch.zeros_like(global_ids, dtype=torch.bool)
        """Envs [local_envs] whose actions come from :attr:`collect_policy` (the others': the QWM actor's); re-drawn
        during collection with :attr:`QWMTrainConfig.collect_switch_steps`."""
        self._switch_generator = torch.Generator(device=self.device).manual_seed(cfg.seed + 31 + rank)
        """The draws of :meth:`_switch_drivers` (their own stream: the other draws stay as without switching)."""
        spread_over = cfg.num_envs if cfg.collect_switch_steps > 0.0 else teacher_envs  # any env may be taught
        self._noise_levels = noise_levels(
            self.local_envs, cfg.collect_noise, cfg.collect_noise_spread, self.env_rows.start, spread_over
        ).to(self.device)
        """Std of the noise on :attr:`collect_policy`'s actions, per env [local_envs] (spread over its envs)."""
        self._reward_in = torch.zeros(self.local_envs, device=self.device)
        """The reward of the last env step, stored with the next observation (the replay's layout)."""
        self._tracking_in = torch.zeros(self.local_envs, device=self.device)
        """The tracking terms' share of :attr:`_reward_in`."""
        self._step_tracking = torch.zeros(self.env.num_robots_in_env, 3, device=self.device)
        """Per robot of the env: sums of every collected step's linear and yaw tracking fractions, and the step
        count, since the last :meth:`step_tracking` (on the device: no host sync per step)."""
        self.episode_stats: dict[str, float] = {}
        self.last_metrics: dict[str, float] = {}

    # ------------------------------------------------------------------ collection

    @property
    def prefill(self) -> int:
        seq = self.wm_config.replay.seq_len
        return self.cfg.prefill_steps or seq * self.cfg.num_envs

    def collect(self) -> dict:
        """One env step for every env; returns the env's extras."""
        env = self.env
        obs = self._obs["policy"]
        is_first = env.is_first.clone()
        if self.collect_policy is not None and self.cfg.collect_switch_steps > 0.0:
            self._switch_drivers()
        draws = self._noise.sample(is_first) if self.cfg.noise_correlation > 0.0 or self.collect_policy is not None else None
        all_taught = self.collect_policy is not None and bool(self._taught.all())
        if not all_taught:
            action, self._state = self.agent.act(obs, env.mu, self._state, is_first, noise=draws if self.cfg.noise_correlation > 0.0 else None,
                                                 gait_shape=env.gait_shape, keep_gait=self._kept_gait)
        if self.collect_policy is not None:
            with torch.no_grad():
                taught = self.collect_policy(self._obs, is_first).float()
                if self.cfg.collect_noise > 0.0:
                    taught = taught + self._noise_levels.unsqueeze(-1) * draws
            action = taught if all_taught else torch.where(self._taught.unsqueeze(-1), taught, action)
        if self._trot is not None:
            action = action + self._trot.sample(is_first)
        action = action.clamp(-ACTION_CLIP, ACTION_CLIP)
        if self._state is not None and (self.collect_policy is not None or self._trot is not None):  # the actor filters with the actions taken
            self._state["action"] = action
        false = torch.zeros(env.num_envs, dtype=torch.bool, device=self.device)
        step = {
            "obs": obs,
            "action": action,
            "reward": self._reward_in * (~is_first),
            "tracking_reward": self._tracking_in * (~is_first),
            "is_first": is_first,
            "is_terminal": false,
            "is_last": false,
            "robot_index": env.robot_index,
            "mu": env.mu,
        }
        if self.gait:
            step["gait_phase"] = self._state["gait_phase"]
        self.replay.add(step)
        self._obs, reward, dones, extras = env.step(action)
        if bool(dones.any()):
            ids = dones.nonzero().flatten()
            final = {
                "obs": extras["final_observation"][ids],
                "action": torch.zeros(len(ids), env.num_actions, device=self.device),
                "reward": reward[ids],
                "tracking_reward": extras["tracking_reward"][ids],
                "is_first": false[ids],
                "is_terminal": extras["terminated"][ids],
                "is_last": ~false[ids],
                "robot_index": env.robot_index[ids],
                "mu": env.mu[ids],
            }
            if self.gait:  # the phase the next action would have been taken at
                final["gait_phase"] = self.agent.actor_critic.gait.advance(self._state["gait_phase"][ids])
            self.replay.add(final, env_ids=ids)
            self.episode_stats.update(
                {k: float(v) for k, v in extras.get("episode", {}).items() if k != "nonfinite_resets"}
            )
        self._reward_in = reward
        self._tracking_in = extras["tracking_reward"]
        fraction = extras["tracking_fraction"]
        counted = torch.cat([fraction, torch.ones_like(fraction[:, :1])], 1)
        if self._kept_gait is not None:  # those envs show the generator's trot, not the actor
            counted = counted * (~self._kept_gait).unsqueeze(-1)
        self._step_tracking.index_add_(0, env.robot_index, counted)
        self.env_steps += self.cfg.num_envs
        if self.env_steps - self._prefill_from >= self.prefill:
            self._update_credit += self.cfg.num_envs * self.cfg.train_ratio / (
                self.dist.world_size * self.wm_config.replay.batch_size * self.wm_config.replay.seq_len
            )
        return extras

    def step_tracking(self) -> dict[str, float]:
        """``tracking_step/<robot>/lin_vel`` and ``/yaw``: the mean over every step collected since the last call
        of each tracking term's kernel (1 at perfect tracking; the env's ``extras["tracking_fraction"]``),
        then restarts the sums. Unlike the episodes' ``tracking/<robot>/*``, which only finished episodes report,
        it measures what the envs did in this log interval, whoever drove them (the actor, or the
        ``collect_with`` policy on its share of the envs), except the envs held at the generator's trot
        (:attr:`QWMTrainConfig.collect_gait_share`), which show the generator rather than the actor."""
        sums = self._step_tracking.tolist()  # a copy (on the CPU .cpu() is the same tensor)
        self._step_tracking.zero_()
        out = {}
        for row, robot in enumerate(self.env.robot_ids):
            if sums[row][2] > 0:
                out[f"tracking_step/{robot}/lin_vel"] = sums[row][0] / sums[row][2]
                out[f"tracking_step/{robot}/yaw"] = sums[row][1] / sums[row][2]
        return out

    def _switch_drivers(self) -> None:
        """Re-draw the driver of each env with probability 1 / :attr:`QWMTrainConfig.collect_switch_steps`: the
        collect policy with probability :attr:`QWMTrainConfig.collect_with_share`, else the QWM actor."""
        n, gen = self.local_envs, self._switch_generator
        redraw = torch.rand(n, device=self.device, generator=gen) < 1.0 / self.cfg.collect_switch_steps
        taught = torch.rand(n, device=self.device, generator=gen) < self.cfg.collect_with_share
        self._taught = torch.where(redraw, taught, self._taught)

    def update(self) -> dict[str, float]:
        """As many gradient steps as the accumulated train-ratio credit allows (at least zero)."""
        steps = int(self._update_credit)
        self._update_credit -= steps
        return self.run_updates(steps)

    def run_updates(self, count: int) -> dict[str, float]:
        """``count`` gradient steps on replayed batches now, whatever the train-ratio credit (tests and tools that
        train on a fixed replay); the metrics of the last one ({} for none)."""
        metrics: dict[str, float] = {}
        rc = self.wm_config.replay
        for _ in range(count):
            batch = self.replay.sample(rc.batch_size, rc.seq_len, self.generator, by_robot=rc.sequences_per_robot > 0)
            if self.gait:  # each sequence's robot's gait shape (replay keeps the robot index per env)
                batch["gait_shape"] = self._gait_shapes[batch["robot_index"].long()]
            metrics = self.agent.train_step(batch)
            self.updates += 1
            bad = [k for k in ("model/loss", "behavior/actor_loss", "behavior/critic_loss") if k in metrics and not math.isfinite(metrics[k])]
            if bad:
                # stop with a clear message (and keep the last checkpoint) instead of a later device-side assert
                raise FloatingPointError(
                    f"non-finite {', '.join(bad)} at update {self.updates} (env step {self.env_steps}); "
                    "the last checkpoint in the output folder is the last good state"
                )
        if metrics:
            self.last_metrics = metrics
        return metrics

    # ------------------------------------------------------------------ checkpoints

    def checkpoint(self) -> Checkpoint | None:
        """The run's state; on rank 0 of a multi-process run the state of all ranks, None on the others.

        Collective when distributed: every rank must call it (the replay rows, the sampling
        generators and torch RNG states travel to rank 0).
        """
        dist = self.dist
        rows = [len(shard_range(self.cfg.num_envs, dist.world_size, r)) for r in range(dist.world_size)]
        replay = {key: dist.gather_rows(value, rows) for key, value in self.replay.state_dict().items()}
        generators = dist.gather_list(self.generator.get_state())
        torch_rngs = dist.gather_list(torch.get_rng_state())
        if not dist.is_main:
            return None
        state = {
            "agent": self.agent.state_dict(),
            "replay": replay,
            "generator": generators[0],
            "torch_rng": torch_rngs[0],
        }
        if dist.is_distributed:
            state["rank_generators"] = generators[1:]
            state["rank_torch_rngs"] = torch_rngs[1:]
        return Checkpoint(
            algo="qwm",
            cohort=list(self.cohort),
            holdout=list(self.holdout),
            mu_normalizer=self.env.mu_normalizer.to_dict(),
            config={
                "train": to_dict(self.cfg),
                "world_model": self.wm_config.to_dict(),
                "distributed": {"world_size": dist.world_size, "backend": dist.backend if dist.is_distributed else None},
                "reward_overrides": [str(o) for o in self.env.cfg.reward_overrides],
            },
            counters={
                "env_steps": self.env_steps,
                "updates": self.updates,
                "update_credit": self._update_credit,
                "prefill_from": self._prefill_from,
            },
            state=state,
        )

    def save(self) -> Path:
        """Write ``out/ckpt_<env_steps>.safetensors`` (rank 0 only; collective when distributed)."""
        path = self.out / f"ckpt_{self.env_steps}.safetensors"
        ckpt = self.checkpoint()
        if ckpt is not None:
            save_checkpoint(path, ckpt)
            rotate_checkpoints(self.out, self.cfg.keep_last)
        self.dist.barrier()
        return path

    def restore(self, ckpt: Checkpoint) -> None:
        """Load a checkpoint of the same run (algorithm, cohort and model config must match).

        The checkpoint may come from any number of processes (see the module docstring for the replay). An agent
        copy (``bench/agent_checkpoint.py``: the agent and the counters, no replay and no RNG states) continues the run
        with an empty replay, prefilled again, and this run's seeded RNGs.
        """
        check_same_run(ckpt, "qwm", self.cohort, reward_overrides=self.env.cfg.reward_overrides)
        if "agent" not in ckpt.state:
            raise QwmInputError("QWM checkpoint holds no agent state")
        from qwm_newton.learning.world_model.config import WorldModelConfig

        # through from_dict: a checkpoint written before a config field existed holds that field's default
        if WorldModelConfig.from_dict(ckpt.config.get("world_model", {})) != self.wm_config:
            raise QwmInputError(
                "checkpoint world-model config differs from the requested preset/ablation/batch size/entropy coefficient/"
                "--command-input/--reward-source/--set (a run from before 2026-12-18 read its imagined rewards off the reward "
                "head: resume it with --reward-source head; one from before 2026-12-15 also predicted the command: add "
                "--no-command-input)"
            )
        self.agent.load_state_dict(ckpt.state["agent"])
        self.env_steps = int(ckpt.counters["env_steps"])
        self.updates = int(ckpt.counters["updates"])
        self._update_credit = float(ckpt.counters["update_credit"])
        self._prefill_from = int(ckpt.counters.get("prefill_from", 0))
        from qwm_newton.learning.replay import rows_for_robots

        replay = ckpt.state.get("replay")
        rows = None
        saved_envs = int(replay["count"].shape[0]) if replay is not None else 0
        if replay is None:
            self.replay_restore_note = "the checkpoint holds no replay (an agent copy, bench/agent_checkpoint.py)"
        elif saved_envs != self.cfg.num_envs:
            self.replay_restore_note = f"the checkpoint's replay holds {saved_envs} envs, this run {self.cfg.num_envs}"
        elif "env.robot_index" not in replay:
            self.replay_restore_note = "the checkpoint's replay stores mu per step (a layout before per-env mu)"
        else:
            layout = global_assignment(self.cfg.num_envs, len(self.cohort), self.cfg.seed, self.dist.world_size)
            rows = rows_for_robots(replay["env.robot_index"].cpu().numpy(), layout)
            if rows is None:
                self.replay_restore_note = "the checkpoint's replay holds other robot counts than this run's envs"
        if rows is not None:
            rows = torch.as_tensor(rows[self.env_rows.start : self.env_rows.stop])
            try:
                self.replay.load_state_dict({key: value[rows] for key, value in replay.items()})
            except (KeyError, ValueError) as exc:  # e.g. a replay saved with another layout
                raise QwmInputError(f"checkpoint replay does not fit this run's replay: {exc}") from None
            self.replay_restored = True
        else:  # another total number of envs, or a replay of another layout: start empty, prefill again
            self._prefill_from = self.env_steps
            self.replay_restored = False
        rank = self.dist.rank
        # an agent copy holds no RNG states: the run's own seeded ones go on
        generators = [ckpt.state["generator"], *ckpt.state.get("rank_generators", [])] if "generator" in ckpt.state else []
        torch_rngs = [ckpt.state["torch_rng"], *ckpt.state.get("rank_torch_rngs", [])] if "torch_rng" in ckpt.state else []
        if rank < len(generators):
            self.generator.set_state(generators[rank])
        if rank < len(torch_rngs):
            torch.set_rng_state(torch_rngs[rank])


def train_qwm(
    cohort: tuple[str, ...],
    holdout: tuple[str, ...],
    cfg: QWMTrainConfig,
    out: Path,
    resume: bool = False,
    progress: bool = True,
    dist: DistributedContext | None = None,
) -> Path:
    """Train QWM for ``cfg.steps`` env steps; writes TensorBoard scalars and checkpoints to ``out``.

    ``dist``: the process's place in a data-parallel run (None: one process on ``cfg.device``);
    every rank calls this with the same arguments, rank 0 writes ``out``. Returns the final
    checkpoint's path. Same as :func:`run_qwm` on :func:`build_qwm_trainer`.
    """
    return run_qwm(build_qwm_trainer(cohort, holdout, cfg, out, resume=resume, dist=dist), progress=progress)


def build_qwm_trainer(
    cohort: tuple[str, ...],
    holdout: tuple[str, ...],
    cfg: QWMTrainConfig,
    out: Path,
    resume: bool = False,
    dist: DistributedContext | None = None,
) -> QWMTrainer:
    """The trainer of :func:`train_qwm`, restored from ``out``'s latest checkpoint when ``resume``."""
    from rich.console import Console

    from qwm_newton.morphology import MorphologyNormalizer

    dist = dist if dist is not None else DistributedContext.single(cfg.device)
    if dist.is_distributed:
        cfg = dataclasses.replace(cfg, device=dist.device)
    out = Path(out)
    found = open_run_folder(out, "qwm", tuple(cohort), resume, cfg.parsed_reward_overrides())
    ckpt = found[1] if found else None
    dist.barrier()  # every rank has read the checkpoint before rank 0 writes a new one
    normalizer = MorphologyNormalizer.from_dict(ckpt.mu_normalizer) if ckpt else None
    trainer = QWMTrainer(cohort, holdout, cfg, out, mu_normalizer=normalizer, dist=dist)
    if ckpt is not None:
        trainer.restore(ckpt)
        trainer.checkpoint_path = found[0]
        if not trainer.replay_restored and dist.is_main:
            Console(stderr=True).print(f"note: {trainer.replay_restore_note}: the replay starts empty and is prefilled again")
    return trainer


def run_qwm(trainer: QWMTrainer, progress: bool = True) -> Path:
    """Train until ``trainer.cfg.steps`` env steps (TensorBoard and checkpoints on rank 0); returns the final checkpoint."""
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    cfg, dist, out = trainer.cfg, trainer.dist, trainer.out
    writer = None
    if dist.is_main:
        from torch.utils.tensorboard import SummaryWriter

        writer = SummaryWriter(log_dir=str(out / "tb"), flush_secs=10)
    next_ckpt = trainer.env_steps + (cfg.checkpoint_every or math.inf)
    saved_at = time.monotonic()
    start_steps, start_updates, t0 = trainer.env_steps, trainer.updates, time.perf_counter()
    label = "qwm" if not dist.is_distributed else f"qwm x{dist.world_size}"
    columns = (
        TextColumn(f"[bold]{label}[/bold]"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("{task.fields[rate]} steps/s"),
        TextColumn("{task.fields[losses]}"),
        TimeElapsedColumn(),
    )
    with sigterm_as_interrupt(), Progress(*columns, disable=not (progress and dist.is_main), transient=False) as bar:
        task = bar.add_task("train", total=cfg.steps, completed=trainer.env_steps, rate="-", losses="")
        try:
            iteration = 0
            while trainer.env_steps < cfg.steps:
                trainer.collect()
                trainer.update()
                iteration += 1
                rate = (trainer.env_steps - start_steps) / max(time.perf_counter() - t0, 1e-9)
                if iteration % cfg.log_every == 0 or trainer.env_steps >= cfg.steps:
                    # collective when distributed: every rank reaches this at the same iteration
                    metrics = dist.mean_dict(trainer.last_metrics)
                    episode = dist.mean_dict({**trainer.episode_stats, **trainer.step_tracking()})
                    if writer is not None:
                        for key, value in metrics.items():
                            if not math.isfinite(value):  # a diagnostic with nothing to measure in this batch
                                continue
                            for indexed, named in PER_ROBOT_METRICS.items():  # "<indexed><r>" -> "<named>/<robot>"
                                if key.startswith(indexed):
                                    key = f"{named}/{trainer.env.robot_ids[int(key[len(indexed):])]}"
                            writer.add_scalar(key, value, trainer.env_steps)
                        for key, value in episode.items():
                            writer.add_scalar(key, value, trainer.env_steps)
                        writer.add_scalar("perf/env_steps_per_s", rate, trainer.env_steps)
                        writer.add_scalar("perf/updates", trainer.updates, trainer.env_steps)
                        update_rate = (trainer.updates - start_updates) / max(time.perf_counter() - t0, 1e-9)
                        writer.add_scalar("perf/updates_per_s", update_rate, trainer.env_steps)
                losses = " ".join(
                    f"{k.split('/')[-1]} {trainer.last_metrics[k]:.3g}"
                    for k in ("model/loss", "model/reward", "behavior/actor_loss")
                    if k in trainer.last_metrics
                )
                bar.update(task, completed=min(trainer.env_steps, cfg.steps), rate=f"{rate:,.0f}", losses=losses)
                due = trainer.env_steps >= next_ckpt
                if cfg.checkpoint_minutes > 0 and (not dist.is_distributed or iteration % cfg.log_every == 0):
                    # rank 0's clock decides, as the save is collective
                    due = dist.broadcast_bool(due or time.monotonic() - saved_at >= 60.0 * cfg.checkpoint_minutes)
                if due and trainer.env_steps < cfg.steps:  # the final step is saved below
                    trainer.save()
                    next_ckpt = trainer.env_steps + (cfg.checkpoint_every or math.inf)
                    saved_at = time.monotonic()
        except KeyboardInterrupt:
            # keep what was learnt: a checkpoint of the last completed step (one process only:
            # a distributed save is collective and the other ranks may already be gone)
            if writer is not None:
                writer.flush()
            if not dist.is_distributed:
                trainer.save()
            raise
    if writer is not None:
        writer.flush()
        writer.close()
    if start_steps >= cfg.steps and trainer.checkpoint_path is not None:
        trainer.env.close()
        return trainer.checkpoint_path  # a resumed run that was already done: nothing new to save
    path = trainer.save()
    trainer.env.close()
    return path
