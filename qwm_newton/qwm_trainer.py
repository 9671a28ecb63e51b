"""QWM training: collect in the heterogeneous env, train the world model and the policy in imagination.

The runner/algorithm split of rsl_rl: :class:`QWMTrainer` owns the environment, the replay and the
:class:`~qwm_newton.world_model.agent.QWMAgent` (the algorithm), and alternates

* :meth:`QWMTrainer.collect` — one env step for all envs with the current policy (posterior
  state carried per env, reset on ``is_first``), stored in the sequence replay with robot index
  and mu; finished episodes store their final observation marked ``is_last`` (and
  ``is_terminal`` for falls, not time-outs);
* :meth:`QWMTrainer.update` — gradient steps on replayed sequences, as many as the train ratio
  asks: ``train_ratio`` replayed steps per env step, so one collect step of ``N`` envs earns
  ``N * train_ratio / (batch_size * seq_len)`` updates (DreamerV3's definition).

Checkpoints (:mod:`qwm_newton.checkpoint`) hold the agent (networks, optimisers, ARN), the full
replay, the counters, the sampling generator and torch's RNG, and the mu normaliser; ``resume``
continues the same run. The simulator state itself is not saved: after a resume every
environment starts a fresh episode (documented; the next *update* is identical to an
uninterrupted run's, which the tests check).
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass
from pathlib import Path

import torch

from qwm_newton.checkpoint import Checkpoint, latest_checkpoint, load_checkpoint, rotate_checkpoints, save_checkpoint
from qwm_newton.errors import QwmInputError


@dataclass(frozen=True)
class QWMTrainConfig:
    """Run settings of a QWM training run (the model itself is a world-model preset)."""

    preset: str = "smoke"
    """World-model preset: ``paper``, ``smoke`` or ``debug`` (:mod:`qwm_newton.world_model.config`)."""
    ablation: str = "full"
    """Ablation variant (``full``, ``wo_pme``, ``wo_arn``, ``dreamerv3``, ...)."""
    num_envs: int = 16
    """Parallel environments."""
    steps: int = 2000
    """Total env steps to collect (summed over envs)."""
    seed: int = 0
    """Seed of the env, the networks and replay sampling."""
    device: str = "cpu"
    """Torch/Warp device."""
    train_ratio: float = 64.0
    """Replayed steps per env step (DreamerV3's train ratio)."""
    prefill_steps: int = 0
    """Env steps (summed over envs) collected before the first update; 0 = one sequence length per env."""
    checkpoint_every: int = 0
    """Env steps between checkpoints; 0 = only at the end."""
    keep_last: int = 3
    """Checkpoints kept in the output folder."""
    log_every: int = 10
    """Collect steps between TensorBoard writes."""


ACTION_CLIP = 10.0
"""Actions are clipped to [-ACTION_CLIP, ACTION_CLIP] before the env (rsl_rl's ``clip_actions`` role);
the world model sees the same clip in imagination (``rssm.action_clip``)."""


def _world_model_config(cfg: QWMTrainConfig, num_robots: int):
    from qwm_newton.world_model.config import preset

    wm = preset(cfg.preset, cfg.ablation)
    return dataclasses.replace(wm, num_robots=num_robots, rssm=dataclasses.replace(wm.rssm, action_clip=ACTION_CLIP))


class QWMTrainer:
    """Runner of a QWM training run (env + replay + agent + logging + checkpoints)."""

    def __init__(self, cohort: tuple[str, ...], holdout: tuple[str, ...], cfg: QWMTrainConfig, out: Path, mu_normalizer=None):
        from qwm_newton.env import EnvConfig, HeteroLocomotionEnv
        from qwm_newton.replay import SequenceReplay
        from qwm_newton.world_model.agent import QWMAgent

        torch.manual_seed(cfg.seed)
        self.cfg = cfg
        self.cohort = tuple(cohort)
        self.holdout = tuple(holdout)
        self.out = Path(out)
        self.env = HeteroLocomotionEnv(
            EnvConfig(robots=self.cohort, num_envs=cfg.num_envs, seed=cfg.seed, device=cfg.device), mu_normalizer=mu_normalizer
        )
        self.device = self.env.device
        self.wm_config = _world_model_config(cfg, len(self.cohort))
        self.agent = QWMAgent(self.wm_config, device=self.device)
        self.replay = SequenceReplay(cfg.num_envs, self.wm_config.replay.capacity_per_env, device=self.device)
        self.generator = torch.Generator(device="cpu").manual_seed(cfg.seed + 17)
        self.env_steps = 0
        self.updates = 0
        self._update_credit = 0.0
        self._obs = self.env.get_observations()
        self._state = None
        self._reward_in = torch.zeros(cfg.num_envs, device=self.device)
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
        action, self._state = self.agent.act(obs, env.mu, self._state, is_first)
        action = action.clamp(-ACTION_CLIP, ACTION_CLIP)
        false = torch.zeros(env.num_envs, dtype=torch.bool, device=self.device)
        self.replay.add(
            {
                "obs": obs,
                "action": action,
                "reward": self._reward_in * (~is_first),
                "is_first": is_first,
                "is_terminal": false,
                "is_last": false,
                "robot_index": env.robot_index,
                "mu": env.mu,
            }
        )
        self._obs, reward, dones, extras = env.step(action)
        if bool(dones.any()):
            ids = dones.nonzero().flatten()
            self.replay.add(
                {
                    "obs": extras["final_observation"][ids],
                    "action": torch.zeros(len(ids), env.num_actions, device=self.device),
                    "reward": reward[ids],
                    "is_first": false[ids],
                    "is_terminal": extras["terminated"][ids],
                    "is_last": ~false[ids],
                    "robot_index": env.robot_index[ids],
                    "mu": env.mu[ids],
                },
                env_ids=ids,
            )
            self.episode_stats.update(
                {k: float(v) for k, v in extras.get("episode", {}).items() if k != "nonfinite_resets"}
            )
        self._reward_in = reward
        self.env_steps += env.num_envs
        if self.env_steps >= self.prefill:
            self._update_credit += env.num_envs * self.cfg.train_ratio / (
                self.wm_config.replay.batch_size * self.wm_config.replay.seq_len
            )
        return extras

    def update(self) -> dict[str, float]:
        """As many gradient steps as the accumulated train-ratio credit allows (at least zero)."""
        metrics: dict[str, float] = {}
        rc = self.wm_config.replay
        while self._update_credit >= 1.0:
            batch = self.replay.sample(rc.batch_size, rc.seq_len, self.generator)
            metrics = self.agent.train_step(batch)
            self.updates += 1
            self._update_credit -= 1.0
        if metrics:
            self.last_metrics = metrics
        return metrics

    # ------------------------------------------------------------------ checkpoints

    def checkpoint(self) -> Checkpoint:
        return Checkpoint(
            algo="qwm",
            cohort=list(self.cohort),
            holdout=list(self.holdout),
            mu_normalizer=self.env.mu_normalizer.to_dict(),
            config={"train": dataclasses.asdict(self.cfg), "world_model": self.wm_config.to_dict()},
            counters={"env_steps": self.env_steps, "updates": self.updates, "update_credit": self._update_credit},
            state={
                "agent": self.agent.state_dict(),
                "replay": self.replay.state_dict(),
                "generator": self.generator.get_state(),
                "torch_rng": torch.get_rng_state(),
            },
        )

    def save(self) -> Path:
        path = save_checkpoint(self.out / f"ckpt_{self.env_steps}.safetensors", self.checkpoint())
        rotate_checkpoints(self.out, self.cfg.keep_last)
        return path

    def restore(self, ckpt: Checkpoint) -> None:
        """Load a checkpoint of the same run (algorithm, cohort and model config must match)."""
        if ckpt.algo != "qwm":
            raise QwmInputError(f"cannot resume a '{ckpt.algo}' checkpoint with --algo qwm")
        if list(ckpt.cohort) != list(self.cohort):
            raise QwmInputError(f"checkpoint cohort {ckpt.cohort} differs from --cohort {list(self.cohort)}")
        if ckpt.config.get("world_model") != self.wm_config.to_dict():
            raise QwmInputError("checkpoint world-model config differs from the requested preset/ablation")
        self.agent.load_state_dict(ckpt.state["agent"])
        self.replay.load_state_dict(ckpt.state["replay"])
        self.generator.set_state(ckpt.state["generator"])
        torch.set_rng_state(ckpt.state["torch_rng"])
        self.env_steps = int(ckpt.counters["env_steps"])
        self.updates = int(ckpt.counters["updates"])
        self._update_credit = float(ckpt.counters["update_credit"])


def train_qwm(
    cohort: tuple[str, ...],
    holdout: tuple[str, ...],
    cfg: QWMTrainConfig,
    out: Path,
    resume: bool = False,
    progress: bool = True,
) -> Path:
    """Train QWM for ``cfg.steps`` env steps; writes TensorBoard scalars and checkpoints to ``out``."""
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
    from torch.utils.tensorboard import SummaryWriter

    from qwm_newton.morphology import MorphologyNormalizer

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    ckpt = None
    if resume:
        path = latest_checkpoint(out)
        if path is None:
            raise QwmInputError("--resume given but the output folder holds no checkpoint", path=str(out))
        ckpt = load_checkpoint(path)
    normalizer = MorphologyNormalizer.from_dict(ckpt.mu_normalizer) if ckpt else None
    trainer = QWMTrainer(cohort, holdout, cfg, out, mu_normalizer=normalizer)
    if ckpt is not None:
        trainer.restore(ckpt)
    writer = SummaryWriter(log_dir=str(out / "tb"), flush_secs=10)
    next_ckpt = trainer.env_steps + (cfg.checkpoint_every or math.inf)
    start_steps, t0 = trainer.env_steps, time.perf_counter()
    columns = (
        TextColumn("[bold]qwm[/bold]"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("{task.fields[rate]} steps/s"),
        TextColumn("{task.fields[losses]}"),
        TimeElapsedColumn(),
    )
    with Progress(*columns, disable=not progress, transient=False) as bar:
        task = bar.add_task("train", total=cfg.steps, completed=trainer.env_steps, rate="-", losses="")
        try:
            _run(trainer, cfg, writer, bar, task, start_steps, t0, next_ckpt)
        except KeyboardInterrupt:
            # keep what was learnt: a checkpoint of the last completed step, then stop
            writer.flush()
            trainer.save()
            raise
    writer.flush()
    writer.close()
    return trainer.save()


def _run(trainer: QWMTrainer, cfg: QWMTrainConfig, writer, bar, task, start_steps: int, t0: float, next_ckpt) -> None:
    """The collect/update loop of :func:`train_qwm`, with logging, progress and periodic checkpoints."""
    iteration = 0
    while trainer.env_steps < cfg.steps:
        trainer.collect()
        trainer.update()
        iteration += 1
        rate = (trainer.env_steps - start_steps) / max(time.perf_counter() - t0, 1e-9)
        if iteration % cfg.log_every == 0 or trainer.env_steps >= cfg.steps:
            for key, value in trainer.last_metrics.items():
                if key.startswith("arn/scale_"):
                    robot = trainer.cohort[int(key.rsplit("_", 1)[1])]
                    key = f"arn/sigma_R/{robot}"
                writer.add_scalar(key, value, trainer.env_steps)
            for key, value in trainer.episode_stats.items():
                writer.add_scalar(key, value, trainer.env_steps)
            writer.add_scalar("perf/env_steps_per_s", rate, trainer.env_steps)
            writer.add_scalar("perf/updates", trainer.updates, trainer.env_steps)
        losses = " ".join(
            f"{k.split('/')[-1]} {trainer.last_metrics[k]:.3g}"
            for k in ("model/loss", "model/reward", "behavior/actor_loss")
            if k in trainer.last_metrics
        )
        bar.update(task, completed=min(trainer.env_steps, cfg.steps), rate=f"{rate:,.0f}", losses=losses)
        if trainer.env_steps >= next_ckpt:
            trainer.save()
            next_ckpt = trainer.env_steps + cfg.checkpoint_every
