"""Zero-shot evaluation, the same for every algorithm's checkpoint (frozen-policy export: :mod:`qwm_newton.eval.export`).

:func:`load_policy` rebuilds the deterministic policy of a checkpoint (QWM: encoder + RSSM filter +
actor mean, the posterior carried per env; PPO variants: the rsl_rl actor's mean). :func:`evaluate`
runs it in a fresh heterogeneous env on any robots (a held-out robot is normalised by the training
cohort's mu normaliser stored in the checkpoint) and reports per robot. :func:`export_policy` (in
:mod:`qwm_newton.eval.export`, importable from here too) writes a TorchScript or ONNX file that needs neither this
package nor the simulator.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path

import torch

from qwm_newton.errors import QwmInputError
from qwm_newton.eval.export import export_policy as export_policy  # re-exported: the export lives in qwm_newton.eval.export
from qwm_newton.learning.checkpoint import Checkpoint, load_checkpoint


class QWMPolicy:
    """Deterministic QWM policy over a vectorised env (posterior state per env)."""

    def __init__(self, agent):
        self.agent = agent
        self.state = None

    def __call__(self, obs, is_first: torch.Tensor) -> torch.Tensor:
        mu = obs["morphology"] if self.agent.world_model.uses_mu else None
        shape = obs["gait_shape"] if "gait_shape" in obs.keys() else None  # read by a generator shaped to each robot
        action, self.state = self.agent.act(obs["policy"], mu, self.state, is_first, deterministic=True, gait_shape=shape)
        return action

    def reset(self) -> None:
        """Forget the posterior state: the next call starts on a new batch of envs (of any size)."""
        self.state = None


class PPOVecPolicy:
    """Deterministic rsl_rl actor over a vectorised env (no recurrent state)."""

    def __init__(self, policy):
        self.policy = policy

    def __call__(self, obs, is_first: torch.Tensor) -> torch.Tensor:
        return self.policy(obs)


def _qwm_agent(ckpt: Checkpoint, device: str):
    from qwm_newton.learning.world_model.agent import QWMAgent
    from qwm_newton.learning.world_model.config import WorldModelConfig

    try:
        config = WorldModelConfig.from_dict(ckpt.config["world_model"])
    except (KeyError, TypeError) as exc:
        raise QwmInputError(f"QWM checkpoint has no usable world-model config ({exc})") from exc
    agent = QWMAgent(config, device=device)
    agent.load_state_dict(ckpt.state["agent"])
    return agent


def load_policy(checkpoint: str | Path | Checkpoint, device: str = "cpu"):
    """``(policy, ckpt)``: ``policy(obs TensorDict, is_first) -> actions`` for any algorithm."""
    ckpt = checkpoint if isinstance(checkpoint, Checkpoint) else load_checkpoint(checkpoint, device="cpu")
    if ckpt.algo == "qwm":
        return QWMPolicy(_qwm_agent(ckpt, device)), ckpt
    from qwm_newton.learning.ppo import load_ppo_policy

    policy, ckpt = load_ppo_policy(ckpt, device=device)
    return PPOVecPolicy(policy), ckpt


def evaluation_env(ckpt: Checkpoint, robots: tuple[str, ...] | None, num_envs: int, seed: int, device: str, randomize: bool):
    """``(env, robots)``: the env a checkpoint is evaluated in. ``robots`` defaults to its holdout, else its
    cohort; every robot's mu is normalised by the training cohort's normaliser stored in the checkpoint
    (a held-out robot may fall outside its range); no observation noise; domain randomisation if ``randomize``."""
    from qwm_newton.morphology import MorphologyNormalizer
    from qwm_newton.sim.env import EnvConfig, HeteroLocomotionEnv

    robots = tuple(robots or ckpt.holdout or ckpt.cohort)
    env = HeteroLocomotionEnv(
        EnvConfig(robots=robots, num_envs=num_envs, seed=seed, device=device, observation_noise=False, randomize=randomize),
        mu_normalizer=MorphologyNormalizer.from_dict(ckpt.mu_normalizer),
    )
    return env, robots


@dataclass
class RobotReport:
    """Evaluation of one robot."""

    robot: str
    """Robot id."""
    envs: int
    """Environments that ran this robot."""
    episodes: int
    """Episodes finished within the evaluation (falls and time-outs)."""
    mean_episode_length: float
    """Mean length (steps) over finished episodes plus the still-running ones at their current length (an episode
    the last step restarted, at length 0, is not counted)."""
    fall_rate: float
    """Terminated (not timed-out) episodes / episodes started."""
    mean_step_reward: float
    """Mean reward per step (dt-scaled, unnormalised)."""
    velocity_error: float
    """Mean ||v_xy - cmd_xy|| (m/s) over all steps, noiseless base velocity."""
    tracking_lin_vel: float
    """Share of its maximum the linear-velocity tracking term earned over all steps (the training logs'
    ``tracking/<robot>/lin_vel``; standing still earns ~0.2 of it, a walking PPO policy 0.9)."""
    tracking_yaw: float
    """The same for the yaw-rate tracking term."""
    mu_out_of_range: list[str]
    """Features of this robot's mu outside the training cohort's range."""


@dataclass
class EnvTotals:
    """What one evaluation run accumulated per env ([num_envs] tensors), before any grouping."""

    steps: int
    """Control steps run."""
    finished_length: torch.Tensor
    """Summed lengths of the episodes that finished (fell or timed out)."""
    episodes: torch.Tensor
    """Episodes that finished."""
    falls: torch.Tensor
    """Episodes that ended by a fall (terminated, not timed out)."""
    running_length: torch.Tensor
    """Length of the episode still running at the end (0: restarted by the last step)."""
    reward: torch.Tensor
    """Summed reward (dt-scaled, unnormalised)."""
    velocity_error: torch.Tensor
    """Summed ||v_xy - cmd_xy|| (m/s), noiseless base velocity."""
    yaw_error: torch.Tensor
    """Summed |w_z - cmd_yaw| (rad/s), noiseless base yaw rate."""
    tracking: torch.Tensor
    """[num_envs, 2] summed linear and yaw tracking terms, each over its maximum per step (weight x dt)."""

    def reduce(self, index: torch.Tensor, groups: int) -> dict[str, torch.Tensor]:
        """Per group ``g`` of the envs whose ``index`` [num_envs] is ``g`` (``groups`` of them), the report's
        statistics: ``envs``, ``episodes``, ``mean_episode_length``, ``fall_rate``, ``mean_step_reward``,
        ``velocity_error``, ``yaw_error`` (per step, like the reward), ``tracking_lin_vel``, ``tracking_yaw``
        ([groups] tensors)."""

        def total(x: torch.Tensor) -> torch.Tensor:
            return torch.zeros(groups, *x.shape[1:], device=x.device).index_add_(0, index, x.float())

        envs = total(torch.ones_like(self.reward))
        episodes = total(self.episodes)
        # an episode restarted by the last step has length 0: it is not counted as started (it would halve the
        # mean length of an evaluation as long as the episodes, where every env times out at its last step)
        started = episodes + total((self.running_length > 0).float())
        tracking = total(self.tracking) / (envs * self.steps).unsqueeze(-1)
        return {
            "envs": envs,
            "episodes": episodes,
            "mean_episode_length": (total(self.finished_length) + total(self.running_length)) / started,
            "fall_rate": total(self.falls) / started,
            "mean_step_reward": total(self.reward) / (envs * self.steps),
            "velocity_error": total(self.velocity_error) / (envs * self.steps),
            "yaw_error": total(self.yaw_error) / (envs * self.steps),
            "tracking_lin_vel": tracking[:, 0],
            "tracking_yaw": tracking[:, 1],
        }


def run_episodes(policy, env, steps: int, progress: bool = True, label: str = "eval") -> EnvTotals:
    """Run ``policy(obs, is_first)`` in ``env`` for ``steps`` control steps from its current state and return
    the per-env totals (:class:`EnvTotals`)."""
    from rich.progress import Progress

    n = env.num_envs
    zeros = torch.zeros(n, device=env.device)
    finished, episodes, falls, reward_sum, vel_err, yaw_err = (zeros.clone() for _ in range(6))
    tracking = torch.zeros(n, 2, device=env.device)
    obs = env.get_observations()
    with torch.inference_mode(), Progress(transient=True, disable=not progress) as bar:
        task = bar.add_task(label, total=steps)
        for _ in range(steps):
            bar.advance(task)
            action = policy(obs, env.is_first.clone())
            clean = obs["critic"]  # noiseless observation: base lin vel at [0:3], ang vel at [3:6], command at [9:12]
            vel_err += (clean[:, 0:2] - clean[:, 9:11]).norm(dim=1)
            yaw_err += (clean[:, 5] - clean[:, 11]).abs()
            length_before = env.episode_length_buf.clone().float() + 1
            obs, reward, dones, extras = env.step(action)
            reward_sum += reward
            tracking += extras["tracking_fraction"]
            d = dones.float()
            episodes += d
            falls += extras["terminated"].float()
            finished += d * length_before
    return EnvTotals(steps, finished, episodes, falls, env.episode_length_buf.float().clone(), reward_sum, vel_err, yaw_err, tracking)


def evaluate(
    checkpoint: str | Path,
    robots: tuple[str, ...] | None = None,
    num_envs: int = 16,
    steps: int = 1000,
    seed: int = 0,
    device: str = "cpu",
    effort_scale: float = 1.0,
    payload: float = 0.0,
    randomize: bool = True,
    progress: bool = True,
) -> tuple[list[RobotReport], Checkpoint]:
    """Run the checkpoint's deterministic policy for ``steps`` control steps on ``robots``.

    ``robots`` defaults to the checkpoint's holdout, else its cohort. Observation noise is off;
    domain randomisation is on unless ``randomize=False``. ``effort_scale`` multiplies every
    torque; ``payload`` adds that fraction of each robot's mass to its trunk.
    """
    from qwm_newton.morphology import FEATURE_NAMES

    policy, ckpt = load_policy(checkpoint, device=device)
    env, robots = evaluation_env(ckpt, robots, num_envs, seed, device, randomize)
    if not 0.0 <= effort_scale:
        raise QwmInputError("--effort-scale must be non-negative")
    env.effort_scale[:] = effort_scale
    if payload:
        env.set_payload(payload)
    totals = run_episodes(policy, env, steps, progress, f"eval {', '.join(robots)}")
    stats = totals.reduce(env.robot_index, len(env.robot_ids))
    reports = []
    fields = set(RobotReport.__dataclass_fields__) - {"robot", "mu_out_of_range"}  # yaw_error is not reported here
    for k, rid in enumerate(env.robot_ids):
        reports.append(
            RobotReport(
                robot=rid,
                mu_out_of_range=[FEATURE_NAMES[i] for i in range(len(FEATURE_NAMES)) if env.mu_out_of_range[k][i]],
                **{key: (int(value[k]) if key in ("envs", "episodes") else float(value[k])) for key, value in stats.items() if key in fields},
            )
        )
    return reports, ckpt


def reports_to_json(reports: list[RobotReport], ckpt: Checkpoint, **run) -> str:
    """JSON text of an evaluation."""
    return json.dumps(
        {"algo": ckpt.algo, "cohort": ckpt.cohort, "holdout": ckpt.holdout, "run": run, "robots": [asdict(r) for r in reports]},
        indent=2,
    )
