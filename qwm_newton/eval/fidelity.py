"""Open-loop prediction fidelity of a QWM checkpoint (paper section "Long-Horizon Dynamics Prediction").

The paper's protocol: run the checkpoint's own deterministic policy on a robot and record the
executed actions and the proprioception; give the world model a short context (``T = 5`` steps,
filtered through the posterior), then roll its prior forward with the recorded actions alone for
the horizon (85 steps) and compare the decoded observations with the recorded ones.

The score is the normalised mean squared error per robot and horizon step over the predicted channels
(:func:`~qwm_newton.sim.observation.predicted_channels`: base velocities, projected gravity, joint positions and
velocities; the command and the previous action are inputs of the rollout, not predictions): the squared error
summed over those dimensions, averaged over trajectories, divided by that robot's
total variance of the observation over the recorded window (the sum of its dimensions'
variances: "normalised by each robot's natural motion variance"). Predicting a robot's mean
observation therefore scores 1 averaged over the window, and a model that has learnt the
dynamics scores well below it. The variance is summed before dividing, not taken per dimension:
a dimension that hardly moves (projected gravity on a standing robot varies by ~1e-3) would
otherwise turn a small absolute error into a huge score (measured: NMSE in the thousands for a
smoke-preset checkpoint). Robots are scored separately, so Spot's larger motions do not drown the
small robots'. A trajectory with an episode start inside its window (a fall and reset) is
dropped, since the prior cannot know of the reset.

This measures whether the world model is a simulator a policy can be trained in: a model whose
open-loop error reaches 1 within a few steps gives the actor nothing to learn from beyond that.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import torch

from qwm_newton.errors import QwmInputError
from qwm_newton.learning.checkpoint import Checkpoint, load_checkpoint
from qwm_newton.sim.observation import predicted_channels


def nmse_by_step(
    predicted: torch.Tensor, recorded: torch.Tensor, robot_index: torch.Tensor, num_robots: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """``(nmse [R, H], trajectories [R])`` of predictions ``[N, H, D]`` against recordings ``[N, H, D]``.

    ``nmse[r, h]`` is robot ``r``'s squared error at step ``h`` summed over dimensions and averaged
    over its trajectories, divided by its total variance over the window (each dimension's variance
    over all its trajectories and steps, summed). NaN for a robot without trajectories or whose
    recordings do not vary at all.
    """
    if predicted.shape != recorded.shape or predicted.dim() != 3:
        raise ValueError(f"predicted {tuple(predicted.shape)} and recorded {tuple(recorded.shape)} must both be [N, H, D]")
    horizon = predicted.shape[1]
    nmse = torch.full((num_robots, horizon), float("nan"))
    count = torch.zeros(num_robots, dtype=torch.long)
    for r in range(num_robots):
        rows = robot_index == r
        count[r] = int(rows.sum())
        if count[r] == 0:
            continue
        truth = recorded[rows].double()
        total_variance = truth.reshape(-1, truth.shape[-1]).var(dim=0, unbiased=False).sum()
        if total_variance <= 0:
            continue
        error = (predicted[rows].double() - truth).pow(2).sum(-1).mean(0)
        nmse[r] = (error / total_variance).float()
    return nmse, count


@dataclass
class FidelityReport:
    """Open-loop prediction error of one robot."""

    robot: str
    """Robot id."""
    trajectories: int
    """Recorded trajectories scored (those without a reset inside the window)."""
    nmse: list[float]
    """NMSE at each predicted step 1 .. horizon."""

    @property
    def mean_nmse(self) -> float:
        """NMSE averaged over the horizon."""
        return sum(self.nmse) / len(self.nmse)


@dataclass
class OpenLoopRecording:
    """The recorded windows of :func:`record_open_loop` and the world model's open-loop prediction of them."""

    robot_ids: tuple[str, ...]
    """Robot ids in robot-index order (the env's)."""
    robot_index: torch.Tensor
    """Robot index of each env [N] (long, CPU)."""
    obs: torch.Tensor
    """Recorded observations [N, context + horizon, obs_dim] (float, CPU): the context, then the predicted window."""
    action: torch.Tensor
    """Recorded actions [N, context + horizon, action_dim] (float, CPU): the action taken at each observation."""
    is_first: torch.Tensor
    """Episode starts [N, context + horizon] (bool, CPU); step 0 always starts one."""
    predicted: torch.Tensor
    """Predicted observations [N, horizon, obs_dim] (float, CPU) of steps ``context`` .. ``context + horizon - 1``."""
    context: int
    """Steps filtered through the posterior before the open-loop rollout."""

    @property
    def recorded(self) -> torch.Tensor:
        """The recorded observations the prediction is scored against, [N, horizon, obs_dim]."""
        return self.obs[:, self.context :]

    @property
    def whole(self) -> torch.Tensor:
        """Which envs [N] (bool) have no episode start after step 0 (a reset breaks the window: the prior
        cannot know of it); only these are scored."""
        return ~self.is_first[:, 1:].any(dim=1)


def record_open_loop(
    checkpoint: str | Path | Checkpoint,
    robots: tuple[str, ...] | None = None,
    num_envs: int = 32,
    context: int = 5,
    horizon: int = 85,
    seed: int = 0,
    device: str = "cpu",
    randomize: bool = True,
    progress: bool = True,
) -> tuple[OpenLoopRecording, Checkpoint]:
    """Record ``context + horizon`` steps of the checkpoint's deterministic policy in ``num_envs`` envs (spread
    over ``robots``: default the checkpoint's holdout, else its cohort) and predict them open loop (module
    docstring). ``checkpoint``: a path or a loaded checkpoint. Returns the recording with its prediction, and
    the checkpoint."""
    from rich.progress import Progress

    from qwm_newton.eval.evaluate import evaluation_env, load_policy

    if context < 1 or horizon < 1 or num_envs < 1:
        raise QwmInputError("--context, --horizon and --num-envs must be positive")
    ckpt = checkpoint if isinstance(checkpoint, Checkpoint) else load_checkpoint(checkpoint, device="cpu")
    if ckpt.algo != "qwm":
        raise QwmInputError(f"open-loop prediction needs a QWM checkpoint (a world model), this one is '{ckpt.algo}'")
    policy, _ = load_policy(ckpt, device=device)
    env, robots = evaluation_env(ckpt, robots, num_envs, seed, device, randomize)
    steps = context + horizon
    obs_seq, action_seq, first_seq = [], [], []
    obs = env.get_observations()
    mu = obs["morphology"].clone()
    with torch.inference_mode(), Progress(transient=True, disable=not progress) as bar:
        task = bar.add_task(f"record {', '.join(robots)}", total=steps)
        for _ in range(steps):
            is_first = env.is_first.clone()
            action = policy(obs, is_first)
            obs_seq.append(obs["policy"].clone())
            action_seq.append(action.clone())
            first_seq.append(is_first)
            obs, _, _, _ = env.step(action)
            bar.advance(task)
    env.close()
    batch = {
        "obs": torch.stack(obs_seq, 1),
        "action": torch.stack(action_seq, 1),
        "is_first": torch.stack(first_seq, 1),
        "mu": mu,
    }
    world_model = policy.agent.world_model
    with torch.inference_mode():
        predicted = world_model.open_loop(batch, context=context)["obs"]
    recording = OpenLoopRecording(
        robot_ids=tuple(env.robot_ids),
        robot_index=env.robot_index.cpu(),
        obs=batch["obs"].float().cpu(),
        action=batch["action"].float().cpu(),
        is_first=batch["is_first"].bool().cpu(),
        predicted=predicted.float().cpu(),
        context=context,
    )
    return recording, ckpt


def open_loop_fidelity(
    checkpoint: str | Path,
    robots: tuple[str, ...] | None = None,
    num_envs: int = 32,
    context: int = 5,
    horizon: int = 85,
    seed: int = 0,
    device: str = "cpu",
    randomize: bool = True,
    progress: bool = True,
) -> tuple[list[FidelityReport], Checkpoint]:
    """Record ``context + horizon`` steps of the checkpoint's policy per env and score the world model's
    open-loop prediction of them (see the module docstring). ``robots`` defaults to the checkpoint's
    holdout, else its cohort. Returns the reports and the checkpoint."""
    recording, ckpt = record_open_loop(checkpoint, robots, num_envs, context, horizon, seed, device, randomize, progress)
    whole = recording.whole
    index = recording.robot_index
    scored = predicted_channels()
    nmse, count = nmse_by_step(recording.predicted[whole][..., scored], recording.recorded[whole][..., scored], index[whole],
                               len(recording.robot_ids))
    reports = [
        FidelityReport(robot=rid, trajectories=int(count[k]), nmse=[round(float(v), 5) for v in nmse[k]])
        for k, rid in enumerate(recording.robot_ids)
    ]
    return reports, ckpt
