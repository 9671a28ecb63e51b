"""The baselines' training: :func:`train_ppo` (the entry point), :class:`PPOTrainer` (one rsl_rl
``OnPolicyRunner`` on a built env, with our checkpoints, counters and progress bar) and the runner
subclass it drives (:func:`_make_runner_class`). torch and rsl_rl are imported on use.

Checkpoints use the project's one format (:mod:`qwm_newton.learning.checkpoint`); rsl_rl's own ``model_*.pt``
pickles are not written. TensorBoard scalars go to ``out`` through rsl_rl's logger (losses, learning
rate, action std, fps, ``Train/mean_reward``, ``Train/mean_episode_length`` and the env's per-robot
``episode_return/<robot>``, ``episode_length/<robot>``, ``reward_terms/<robot>/<term>``, all against
the iteration), plus ``by_env_steps/...`` copies of the per-robot return and length, the mean
reward/length and the wall time against the env-step count.

Several processes (``dist=`` a :class:`~qwm_newton.learning.distributed.DistributedContext`; the shared rules on
envs, seeds and counters are in :mod:`qwm_newton.learning.distributed`) use rsl_rl's own multi-GPU path: the
runner broadcasts rank 0's parameters at the start of ``learn``, PPO averages the gradients over the
ranks after every backward pass (``PPO.reduce_parameters``), averages the KL of the adaptive schedule
and broadcasts rank 0's learning rate. rsl_rl's ``OnPolicyRunner._configure_multi_gpu`` reads
``WORLD_SIZE``/``RANK``/``LOCAL_RANK`` itself and hard-codes NCCL on ``cuda:<local_rank>``;
:func:`_make_runner_class` overrides it to take the ranks from the context, whose process group
(NCCL on CUDA, gloo on the CPU) is created before the runner, so the same code runs the CPU test on
gloo. rsl_rl's logger writes only on rank 0; the other ranks get a writer that drops everything, so
their episode buffers still fill and the ``by_env_steps/...`` scalars are means over the ranks
(rsl_rl's own per-iteration scalars stay rank 0's, as in rsl_rl). ``env_steps`` and the checkpoint's
``num_envs`` count all ranks; only rank 0 writes checkpoints; a resume restores networks, optimiser,
learning rate and counters on any number of processes, torch's RNG on rank 0 only (the other ranks
keep their ``seed + rank`` streams).
"""

from __future__ import annotations

import contextlib
import functools
import math
import os
import random
import statistics
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from qwm_newton.errors import QwmInputError
from qwm_newton.learning.checkpoint import Checkpoint, latest_checkpoint, rotate_checkpoints, save_checkpoint
from qwm_newton.learning.distributed import DistributedContext
from qwm_newton.learning.ppo.config import PPOConfig, check_algo, rsl_rl_train_cfg
from qwm_newton.learning.run_folder import open_run_folder
from qwm_newton.learning.signals import sigterm_as_interrupt

# ----------------------------------------------------------------------------- the runner


@contextlib.contextmanager
def _quiet(enabled: bool):
    """Send stdout (rsl_rl's prints) to /dev/null while ``enabled``."""
    if not enabled:
        yield
        return
    with open(os.devnull, "w") as sink, contextlib.redirect_stdout(sink):
        yield


def _make_runner_class(dist: DistributedContext | None = None):
    from rsl_rl.runners import OnPolicyRunner

    ctx = dist if dist is not None else DistributedContext.single()

    class QwmOnPolicyRunner(OnPolicyRunner):
        """``OnPolicyRunner`` whose ``save`` writes nothing (checkpoints are the trainer's, our format) and whose
        ranks come from a :class:`DistributedContext` instead of the environment (see the module docstring)."""

        def save(self, path: str, infos: dict | None = None) -> None:  # noqa: ARG002 - rsl_rl's signature
            return None

        def _configure_multi_gpu(self) -> None:
            # rsl_rl 5.5.1's version, with the ranks and the (already created) process group of ``ctx``
            self.gpu_world_size = ctx.world_size
            self.is_distributed = ctx.is_distributed
            self.gpu_local_rank = ctx.local_rank
            self.gpu_global_rank = ctx.rank
            if not self.is_distributed:
                self.cfg["multi_gpu"] = None
                return
            self.cfg["multi_gpu"] = {"global_rank": ctx.rank, "local_rank": ctx.local_rank, "world_size": ctx.world_size}
            if str(self.device) != ctx.device:
                raise ValueError(f"device '{self.device}' does not match rank {ctx.rank}'s device '{ctx.device}'")
            ctx.init()

    return QwmOnPolicyRunner


class _NullWriter:
    """The TensorBoard writer of ranks other than 0: drops everything (rsl_rl's logger fills its buffers only with a writer)."""

    def add_scalar(self, *args, **kwargs) -> None:
        return None

    def flush(self) -> None:
        return None

    def close(self) -> None:
        return None


class PPOTrainer:
    """One rsl_rl ``OnPolicyRunner`` on a built env, with our checkpoints, progress bar and step counters.

    :func:`train_ppo` is the entry point; the class is public for tests and tools that bring their own env.
    """

    def __init__(
        self,
        algo: str,
        env,
        config: PPOConfig,
        out: str | Path,
        *,
        cohort: tuple[str, ...],
        holdout: tuple[str, ...] = (),
        robot: str | None = None,
        seed: int = 0,
        dist: DistributedContext | None = None,
    ):
        import torch

        check_algo(algo)
        self.dist = dist if dist is not None else DistributedContext.single(str(env.device))
        """This process's place in a data-parallel run (one process by default)."""
        self.algo = algo
        self.env = env
        self.config = config
        self.out = Path(out)
        self.cohort = tuple(cohort)
        self.holdout = tuple(holdout)
        self.robot = robot
        self.seed = seed
        self.iterations = 0
        """Completed PPO iterations (over all resumed runs)."""
        self.env_steps = 0
        """Env steps collected (over all resumed runs): iterations x num_envs x num_steps_per_env."""
        self.wall_time_s = 0.0
        """Training wall time (over all resumed runs), env construction excluded."""
        self._saved_at = -1
        self._progress: Callable[[dict], None] | None = None
        self._target_env_steps = 0
        self._t0 = time.monotonic()
        self._wall0 = 0.0

        _seed_everything(seed + self.dist.rank)
        self.total_envs = self.dist.sum_int(int(env.num_envs))
        """Envs over all ranks (``env.num_envs`` on one process)."""
        if self.dist.is_main:
            self.out.mkdir(parents=True, exist_ok=True)
        self.train_cfg = rsl_rl_train_cfg(algo, config)
        with _quiet(not (config.rsl_rl_console_log and self.dist.is_main)):
            self.runner = _make_runner_class(self.dist)(env, self.train_cfg, log_dir=str(self.out), device=str(env.device))
        import qwm_newton

        # record the git state of this repository (not of the pip-installed rsl_rl) beside the event files
        self.runner.logger.git_status_repos = [qwm_newton.__file__]
        self._wrap_logger()
        obs = env.get_observations()
        self.obs_dims = {k: int(v.shape[-1]) for k, v in obs.items()}
        self.torch = torch

    # ------------------------------------------------------------------ state

    @property
    def alg(self):
        """rsl_rl's PPO algorithm object (``actor``, ``critic``, ``optimizer``, ``learning_rate``)."""
        return self.runner.alg

    def run_config(self) -> dict:
        """The checkpoint's ``config``: the PPO config plus what is needed to rebuild the actor."""
        import rsl_rl

        return {
            "ppo": self.config.to_dict(),
            "obs_groups": {k: list(v) for k, v in self.train_cfg["obs_groups"].items()},
            "obs_dims": dict(self.obs_dims),
            "num_actions": int(self.env.num_actions),
            "num_envs": int(self.total_envs),
            "world_size": int(self.dist.world_size),
            "seed": int(self.seed),
            "robot": self.robot,
            "device": str(self.env.device),
            "reward_overrides": [str(o) for o in self.env.cfg.reward_overrides],
            "rsl_rl_version": getattr(rsl_rl, "__version__", None) or _dist_version("rsl-rl-lib"),
        }

    def counters(self) -> dict:
        """Step counters stored in the checkpoint."""
        return {"iterations": self.iterations, "env_steps": self.env_steps, "wall_time_s": round(self.wall_time_s, 3)}

    def state_dict(self) -> dict:
        """Actor, critic and optimiser state_dicts, the adaptive learning rate and the torch RNG states."""
        torch = self.torch
        saved = self.alg.save()
        rng = {"torch": torch.get_rng_state()}
        if torch.cuda.is_available() and str(self.env.device).startswith("cuda"):
            rng["cuda"] = torch.cuda.get_rng_state(torch.device(self.env.device))
        return {
            "actor": saved["actor_state_dict"],
            "critic": saved["critic_state_dict"],
            "optimizer": saved["optimizer_state_dict"],
            "learning_rate": float(self.alg.learning_rate),
            "rng": rng,
        }

    def load_state(self, ckpt: Checkpoint) -> None:
        """Restore networks, optimiser, learning rate, RNG and counters from ``ckpt``."""
        torch = self.torch
        st = ckpt.state
        try:
            self.alg.load(
                {"actor_state_dict": st["actor"], "critic_state_dict": st["critic"], "optimizer_state_dict": st["optimizer"]},
                {"actor": True, "critic": True, "optimizer": True, "iteration": False},
                strict=True,
            )
        except (KeyError, RuntimeError, ValueError) as exc:
            raise QwmInputError(f"checkpoint does not fit this PPO model ({type(exc).__name__}: {str(exc).splitlines()[0]})") from exc
        self.alg.learning_rate = float(st.get("learning_rate", self.alg.learning_rate))
        for group in self.alg.optimizer.param_groups:
            group["lr"] = self.alg.learning_rate
        rng = st.get("rng", {})
        if "torch" in rng and self.dist.is_main:
            torch.set_rng_state(rng["torch"].to(torch.uint8).cpu())
        if "cuda" in rng and self.dist.is_main and torch.cuda.is_available() and str(self.env.device).startswith("cuda"):
            torch.cuda.set_rng_state(rng["cuda"].to(torch.uint8).cpu(), torch.device(self.env.device))
        self.iterations = int(ckpt.counters.get("iterations", 0))
        self.env_steps = int(ckpt.counters.get("env_steps", 0))
        self.wall_time_s = float(ckpt.counters.get("wall_time_s", 0.0))
        self.runner.current_learning_iteration = self.iterations
        self._saved_at = self.iterations

    def checkpoint(self) -> Checkpoint:
        """The current state as a :class:`Checkpoint`."""
        return Checkpoint(
            algo=self.algo,
            cohort=list(self.cohort),
            holdout=list(self.holdout),
            mu_normalizer=self.env.mu_normalizer.to_dict(),
            config=self.run_config(),
            counters=self.counters(),
            state=self.state_dict(),
        )

    def save(self, sync: bool = True) -> Path:
        """Write ``out/ckpt_<env_steps>.safetensors`` and drop all but the newest ``keep_last`` (rank 0 only).

        Every rank calls it; with ``sync`` the ranks wait for rank 0's write (no collective with ``sync=False``,
        for the Ctrl-C path, where the other ranks may be gone). The state is identical on every rank, so
        rank 0's is the run's.
        """
        path = self.out / f"ckpt_{self.env_steps}.safetensors"
        if self.dist.is_main:
            save_checkpoint(path, self.checkpoint())
            if self.config.keep_last > 0:
                rotate_checkpoints(self.out, self.config.keep_last)
        self._saved_at = self.iterations
        if sync:
            self.dist.barrier()
        return path

    # ------------------------------------------------------------------ training

    @property
    def steps_per_iteration(self) -> int:
        """Env steps per PPO iteration over all ranks: total num_envs x num_steps_per_env."""
        return int(self.total_envs) * self.config.num_steps_per_env

    def iterations_for(self, steps: int) -> int:
        """Iterations still needed to reach ``steps`` env steps in total."""
        return math.ceil(max(0, int(steps) - self.env_steps) / self.steps_per_iteration)

    def train(self, steps: int, progress: Callable[[dict], None] | None = None) -> Path:
        """Run PPO iterations until ``steps`` env steps in total (counting resumed ones); returns the last checkpoint.

        ``progress`` is called after every iteration with a dict: ``env_steps``, ``target_env_steps``,
        ``steps_per_s``, ``mean_reward``, ``mean_episode_length`` (None before the first finished episode)
        and ``extras`` (this iteration's per-robot ``episode_return/<robot>``, ``episode_length/<robot>``).
        Ctrl-C (and SIGTERM, :mod:`qwm_newton.learning.signals`) saves the last completed iteration before re-raising.
        """
        iterations = self.iterations_for(steps)
        self._target_env_steps = self.env_steps + iterations * self.steps_per_iteration
        self._progress = progress
        if iterations > 0:
            self._t0 = time.monotonic()
            self._wall0 = self.wall_time_s
            random_len = self.config.init_at_random_ep_len
            try:
                with sigterm_as_interrupt(), _quiet(not (self.config.rsl_rl_console_log and self.dist.is_main)):
                    self.runner.learn(num_learning_iterations=iterations, init_at_random_ep_len=random_len)
            except KeyboardInterrupt:
                if self._saved_at != self.iterations:
                    self.save(sync=False)  # keep the last completed iteration; --resume continues from it
                raise
            finally:
                writer = self.runner.logger.writer
                if writer is not None and hasattr(writer, "close"):
                    writer.close()  # rsl_rl stops only its own LogWriter subclasses, never a SummaryWriter
        # decided on rank 0 (the only one writing) so that every rank takes the same branch
        if self.dist.broadcast_bool(self._saved_at != self.iterations or latest_checkpoint(self.out) is None):
            return self.save()
        return self.out / f"ckpt_{self.env_steps}.safetensors"

    def _wrap_logger(self) -> None:
        """Replace the runner's rsl_rl logger by a ``RunLogger`` (:func:`_run_logger_class`) with the same state, which
        calls :meth:`_after_iteration` once per iteration."""
        self.runner.logger = _run_logger_class().replacing(self.runner.logger, self.dist.is_main, self._after_iteration)

    def _after_iteration(self, logger, it: int, collect_time: float, learn_time: float, extras: dict[str, float]) -> None:
        """Counters, the by-env-steps TensorBoard scalars (means over the ranks), the save schedule and the progress bar,
        after rsl_rl has logged iteration ``it`` (``extras``: the iteration's per-episode means, taken before rsl_rl
        cleared them)."""
        dist = self.dist
        self.iterations = it + 1
        self.env_steps += self.steps_per_iteration
        self.wall_time_s = self._wall0 + (time.monotonic() - self._t0)
        if logger.rewbuffer:
            extras["mean_reward"] = statistics.mean(logger.rewbuffer)
            extras["mean_episode_length"] = statistics.mean(logger.lenbuffer)
        extras = dist.mean_dict(extras)  # means over the ranks (collective: every rank logs every iteration)
        mean_reward = extras.pop("mean_reward", None)
        mean_length = extras.pop("mean_episode_length", None)
        writer = logger.writer if dist.is_main else None
        if writer is not None:
            for key, value in extras.items():
                writer.add_scalar(f"by_env_steps/{key}", value, self.env_steps)
            if mean_reward is not None:
                writer.add_scalar("by_env_steps/mean_reward", mean_reward, self.env_steps)
                writer.add_scalar("by_env_steps/mean_episode_length", mean_length, self.env_steps)
            writer.add_scalar("by_env_steps/wall_time_s", self.wall_time_s, self.env_steps)
            writer.add_scalar("by_env_steps/iteration", self.iterations, self.env_steps)
        if self.iterations % self.config.save_interval == 0 or self.env_steps >= self._target_env_steps:
            self.save()
        if self._progress is not None:
            self._progress(
                {
                    "env_steps": self.env_steps,
                    "target_env_steps": self._target_env_steps,
                    "steps_per_s": self.steps_per_iteration / max(collect_time + learn_time, 1e-9),
                    "mean_reward": mean_reward,
                    "mean_episode_length": mean_length,
                    "extras": extras,
                }
            )


@functools.cache
def _run_logger_class():
    """``RunLogger``, defined on first use (rsl_rl, and torch with it, load only when a PPO run starts)."""
    from rsl_rl.utils.logger import Logger

    class RunLogger(Logger):
        """rsl_rl's logger, which after each iteration's own logging hands the iteration to a callback (the
        trainer's counters, by-env-steps scalars, saving and progress), and which on ranks other than 0 fills its
        episode buffers without writing anything (a :class:`_NullWriter`)."""

        is_main: bool
        after_iteration: Callable

        @classmethod
        def replacing(cls, logger, is_main: bool, after_iteration: Callable):
            """This class over ``logger``'s state (the runner built ``logger``; its buffers and settings carry over)."""
            new = cls.__new__(cls)
            new.__dict__.update(logger.__dict__)
            new.is_main, new.after_iteration = is_main, after_iteration
            return new

        def init_logging_writer(self) -> None:
            super().init_logging_writer()
            if self.writer is None and not self.is_main:
                self.writer = _NullWriter()  # fill the episode buffers here too (reduced below), write nothing

        def log(self, *, it: int, collect_time: float, learn_time: float, **kwargs: Any) -> None:
            # rsl_rl calls this once per iteration, after the update and before its own save check
            extras = _mean_extras(self.ep_extras, ("episode_return/", "episode_length/"))
            super().log(it=it, collect_time=collect_time, learn_time=learn_time, **kwargs)
            self.after_iteration(self, it, collect_time, learn_time, extras)

    return RunLogger


def _mean_extras(ep_extras: list[dict], prefixes: tuple[str, ...]) -> dict[str, float]:
    """Mean of the per-step values of each key starting with one of ``prefixes`` (as rsl_rl's logger averages)."""
    sums: dict[str, list[float]] = {}
    for info in ep_extras:
        for key, value in info.items():
            if key.lstrip("/").startswith(prefixes):
                v = float(value.float().mean()) if hasattr(value, "float") else float(value)
                sums.setdefault(key.lstrip("/"), []).append(v)
    return {k: sum(v) / len(v) for k, v in sums.items()}


def _seed_everything(seed: int) -> None:
    import numpy as np
    import torch

    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


def _dist_version(name: str) -> str | None:
    try:
        from importlib.metadata import version

        return version(name)
    except Exception:
        return None


# ----------------------------------------------------------------------------- entry points


def train_ppo(
    algo: str,
    cohort: tuple[str, ...],
    holdout: tuple[str, ...],
    num_envs: int,
    steps: int,
    seed: int,
    device: str,
    out: Path,
    resume: bool,
    robot: str | None,
    config: PPOConfig,
    dist: DistributedContext | None = None,
    reward_overrides: tuple[str, ...] = (),
) -> Path:
    """Train ``algo`` (``ppo``, ``pme-ppo``, ``specialist`` or ``bot-ppo``) for ``steps`` env steps; returns the final checkpoint.

    * ``cohort``: robot ids of the training scene (already without ``holdout``); ``specialist`` trains
      on ``(robot,)`` alone and records that as its cohort.
    * ``num_envs``, ``steps``: totals over all envs (of all ranks) and over resumed runs; ``steps`` is
      rounded up to whole iterations of ``num_envs * config.num_steps_per_env``.
    * ``out``: checkpoints ``ckpt_<env_steps>.safetensors`` (the newest ``config.keep_last`` kept),
      TensorBoard event files and rsl_rl's ``git/`` code-state diff.
    * ``resume``: continue from :func:`~qwm_newton.learning.checkpoint.latest_checkpoint` of ``out`` (its
      algorithm and cohort must match; its PPO config and mu normaliser are reused, the ``config``
      argument is ignored). Without ``resume``, an ``out`` that already holds checkpoints is refused.
      The env is rebuilt from reset (env state is not checkpointed); networks, optimiser, adaptive
      learning rate, torch RNG and counters are restored.
    * ``dist``: this process's place in a data-parallel run (None: one process on ``device``); every
      rank calls this with the same arguments and simulates its share of the envs.
    * ``reward_overrides``: term weights ``SET.TERM=WEIGHT`` replaced in the robots' weight sets
      (:class:`~qwm_newton.sim.reward_config.RewardOverride`; ``--reward-weight``), kept in the checkpoint: a resumed
      run must pass the same ones.
    """
    return train_ppo_trainer(
        algo, cohort, holdout, num_envs=num_envs, steps=steps, seed=seed, device=device, out=out, resume=resume,
        robot=robot, config=config, dist=dist, reward_overrides=reward_overrides,
    )[1]


def train_ppo_trainer(
    algo: str,
    cohort: tuple[str, ...],
    holdout: tuple[str, ...] = (),
    *,
    num_envs: int,
    steps: int,
    seed: int = 0,
    device: str = "cpu",
    out: Path,
    resume: bool = False,
    robot: str | None = None,
    config: PPOConfig | None = None,
    dist: DistributedContext | None = None,
    progress: bool = True,
    reward_overrides: tuple[str, ...] = (),
) -> tuple[PPOTrainer | None, Path]:
    """:func:`train_ppo`, returning ``(trainer, final checkpoint)`` (trainer None when the resumed run was done)."""
    from qwm_newton.learning.algorithms import training_robots

    check_algo(algo)
    config = config or PPOConfig()
    dist = dist if dist is not None else DistributedContext.single(device)
    out = Path(out)
    cohort, robot = training_robots(algo, tuple(cohort), tuple(holdout), robot)
    mu_normalizer = None
    ckpt = None
    from qwm_newton.sim.reward_config import parse_reward_overrides

    overrides = parse_reward_overrides(reward_overrides)
    found = open_run_folder(out, algo, cohort, resume, overrides)
    if found is not None:
        path, ckpt = found
        config = PPOConfig.from_dict(ckpt.config.get("ppo", {}))
        if int(ckpt.counters.get("env_steps", 0)) >= steps:
            return None, path
        from qwm_newton.morphology import MorphologyNormalizer

        mu_normalizer = MorphologyNormalizer.from_dict(ckpt.mu_normalizer, path=str(path))
    dist.barrier()  # every rank has checked --out before rank 0 writes to it

    from qwm_newton.learning.distributed import rank_env_config
    from qwm_newton.sim.env import HeteroLocomotionEnv

    env = HeteroLocomotionEnv(rank_env_config(cohort, num_envs, seed, dist, reward_overrides=overrides), mu_normalizer=mu_normalizer)
    trainer = PPOTrainer(algo, env, config, out, cohort=cohort, holdout=tuple(holdout), robot=robot, seed=seed, dist=dist)
    if ckpt is not None:
        trainer.load_state(ckpt)
    label = f"{algo} {'+'.join(cohort) if len(cohort) <= 3 else f'{len(cohort)} robots'}"
    if dist.is_distributed:
        label += f" x{dist.world_size}"
    target = trainer.env_steps + trainer.iterations_for(steps) * trainer.steps_per_iteration
    bar = _progress_bar(label, start=trainer.env_steps, total=target) if progress and dist.is_main else contextlib.nullcontext()
    with bar as update:
        final = trainer.train(steps, progress=update)
    env.close()
    return trainer, final


@contextlib.contextmanager
def _progress_bar(description: str, start: int, total: int):
    """A Rich progress bar on stderr: env steps, steps/s, mean reward and episode length."""
    from rich.console import Console
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

    progress = Progress(
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        TextColumn("{task.completed:,.0f}/{task.total:,.0f} env steps"),
        TextColumn("{task.fields[sps]} steps/s"),
        TextColumn("reward {task.fields[reward]}"),
        TextColumn("ep len {task.fields[length]}"),
        TimeElapsedColumn(),
        TimeRemainingColumn(),
        console=Console(stderr=True),
    )
    task = progress.add_task(description, total=total, completed=start, sps="-", reward="-", length="-")

    def update(info: dict) -> None:
        fields = {}
        if info.get("steps_per_s") is not None:
            fields["sps"] = f"{info['steps_per_s']:,.0f}"
        if info.get("mean_reward") is not None:
            fields["reward"] = f"{info['mean_reward']:.2f}"
            fields["length"] = f"{info['mean_episode_length']:.0f}"
        progress.update(task, completed=info["env_steps"], total=info["target_env_steps"], **fields)

    with progress:
        yield update
