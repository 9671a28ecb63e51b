"""Open-loop prediction figures (the paper's "Long-Horizon Dynamics Prediction": predicted vs true trajectories and
NMSE against horizon per robot).

Protocol: :func:`qwm_newton.eval.fidelity.record_open_loop`, the one behind ``qwm open-loop``. The checkpoint's own
deterministic policy runs ``num_envs`` envs per robot (one heterogeneous evaluation env, every robot of the
checkpoint's cohort plus its holdout by default; no observation noise; the env's commands) for ``context + horizon``
control steps from the envs' first reset. The world model filters the first ``context`` observations through its
posterior (latent modes), then rolls its prior forward under the recorded actions alone for ``horizon`` steps and
decodes each state; predicted step h (1 .. horizon) is the observation at recorded step ``context + h - 1``. An env
whose episode restarts inside the window (a fall) is dropped, as the prior cannot know of the reset.

The score (:func:`robot_nmse`, i.e. :func:`qwm_newton.eval.fidelity.nmse_by_step` of one robot): per step, the squared
error summed over the predicted channels (:func:`qwm_newton.sim.observation.predicted_channels`: not the command and the
previous action, which are inputs of the rollout) and averaged over the robot's sequences, divided by the robot's total
variance of those channels over the recorded window (every channel's variance over its sequences and steps, summed);
predicting the robot's mean observation scores 1 on average over the window. The NMSE of each channel group of
:data:`qwm_newton.sim.observation.OBS_GROUPS` is the same over that group's channels alone (its own variance), the
input groups included. ``qwm open-loop`` scores the same channels.

The trajectories of a few channels (:data:`CHANNEL_NAMES`, observation units: m/s, rad/s, rad; gravity and the action are
unitless) and every array the numbers come from are saved to ``open_loop.npz``; the figures are
drawn from that file alone (:func:`plot_trajectories`, :func:`plot_nmse`).
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from qwm_newton.errors import QwmInputError
from qwm_newton.robots.template import JOINT_NAMES
from qwm_newton.sim.observation import OBS_GROUPS, obs_channels, predicted_channels


def _channel_table() -> tuple[tuple[str, str, str], ...]:
    """(name, group, unit) of each of the 48 observation channels, in observation order."""
    vector = {"lin_vel": ("x", "y", "z"), "ang_vel": ("x", "y", "z"), "gravity": ("x", "y", "z"), "command": ("vx", "vy", "wz")}
    units = {"lin_vel": "m/s", "ang_vel": "rad/s", "gravity": "1", "command": None, "joint_pos": "rad", "joint_vel": "rad/s",
             "action": "1"}
    table = []
    for group, size in OBS_GROUPS:
        suffixes = vector.get(group, JOINT_NAMES)
        if len(suffixes) != size:
            raise AssertionError(f"observation group {group} has {size} channels, not {len(suffixes)}")
        for suffix in suffixes:
            unit = units[group] or ("rad/s" if suffix == "wz" else "m/s")
            table.append((f"{group}_{suffix}", group, unit))
    return tuple(table)


CHANNELS = _channel_table()
CHANNEL_NAMES: tuple[str, ...] = tuple(name for name, _, _ in CHANNELS)
"""Readable names of the 48 observation channels, in order: ``lin_vel_x|y|z`` and ``ang_vel_x|y|z`` (base, body frame),
``gravity_x|y|z`` (the unit gravity direction in the body frame), ``command_vx|vy|wz``, then per joint of
:data:`qwm_newton.robots.template.JOINT_NAMES` ``joint_pos_<joint>`` (relative to the default pose), ``joint_vel_<joint>``
and ``action_<joint>`` (the previous action), e.g. ``joint_pos_FL_knee``."""

DEFAULT_CHANNELS: tuple[str, ...] = ("lin_vel_x", "lin_vel_y", "ang_vel_z", "joint_pos_FL_knee")
"""Base forward and lateral velocity, base yaw rate and the front-left knee angle."""

REPORTED_HORIZONS: tuple[int, ...] = (1, 5, 15, 45, 85)
"""Steps whose NMSE the JSON and the table report (those within the horizon, and the horizon itself)."""

MAX_TRAJECTORY_ROWS = 4
"""Most robots (rows) of the trajectory figure: the held-out robots first, then the cohort, in order."""


def _known_channels() -> str:
    joints = ", ".join(JOINT_NAMES)
    return ("lin_vel_x|y|z, ang_vel_x|y|z, gravity_x|y|z, command_vx|vy|wz, joint_pos_<joint>, joint_vel_<joint>, "
            f"action_<joint> with <joint> one of {joints}")


def episode_steps() -> int:
    """Control steps of one evaluation episode (the env's time-out: 1000)."""
    from qwm_newton.sim.env import EnvConfig
    from qwm_newton.sim.scene import SceneConfig

    return int(round(EnvConfig().episode_length_s / SceneConfig().control_dt))


@dataclass(frozen=True)
class OpenLoopConfig:
    """What :func:`open_loop` runs."""

    context: int = 5
    """Steps filtered through the posterior before the open-loop rollout (paper: 5)."""
    horizon: int = 85
    """Steps predicted open loop from the recorded actions alone (paper: 85)."""
    num_envs: int = 16
    """Recorded sequences (envs) per robot; those with a reset inside the window are dropped."""
    channels: tuple[str, ...] = DEFAULT_CHANNELS
    """Channels (:data:`CHANNEL_NAMES`) whose trajectories are saved and drawn (the NMSE is over all 48)."""
    seed: int = 0
    """Seed of the env (robot assignment, domain randomisation, commands, pushes, reset states)."""
    randomize: bool = True
    """Domain randomisation as in ``qwm eval``."""

    def __post_init__(self) -> None:
        if min(self.context, self.horizon, self.num_envs) < 1:
            raise QwmInputError("--context, --horizon and --num-envs must be positive")
        longest = episode_steps()
        if self.context + self.horizon > longest:
            raise QwmInputError(f"--context + --horizon ({self.context + self.horizon} steps) must fit in one episode "
                                f"({longest} steps): the time-out would reset every sequence inside the window")
        if not self.channels:
            raise QwmInputError("--channels: give at least one channel")
        unknown = [c for c in self.channels if c not in CHANNEL_NAMES]
        if unknown:
            raise QwmInputError(f"unknown channel '{unknown[0]}' in --channels (known: {_known_channels()})")
        if len(set(self.channels)) != len(self.channels):
            raise QwmInputError(f"--channels names a channel twice ({', '.join(self.channels)})")


def robot_nmse(predicted, recorded) -> np.ndarray:
    """NMSE [horizon] of one robot's predictions ``predicted`` [S, horizon, D] of ``recorded`` [S, horizon, D]
    (:func:`qwm_newton.eval.fidelity.nmse_by_step` with every sequence of one robot): the squared error summed over
    the D channels and averaged over the sequences, over the total variance of ``recorded``."""
    import torch

    from qwm_newton.eval.fidelity import nmse_by_step

    predicted = torch.from_numpy(np.array(predicted))  # a copy: a read-only or broadcast view cannot back a tensor
    recorded = torch.from_numpy(np.array(recorded))
    nmse, _ = nmse_by_step(predicted, recorded, torch.zeros(recorded.shape[0], dtype=torch.long), 1)
    return nmse[0].numpy()


def _reported(horizon: int) -> list[int]:
    return sorted({h for h in REPORTED_HORIZONS if h <= horizon} | {horizon})


def _num(value) -> float | None:
    value = float(value)
    return value if np.isfinite(value) else None


def open_loop(checkpoint, robots: tuple[str, ...] | None, config: OpenLoopConfig, device: str = "cpu",
              progress: bool = True) -> tuple[dict, dict[str, np.ndarray]]:
    """Run the study (module docstring): ``(results, arrays)``, the JSON-able results and the arrays of
    ``open_loop.npz``. ``robots`` defaults to the checkpoint's cohort plus its holdout."""
    from qwm_newton.eval.fidelity import record_open_loop
    from qwm_newton.learning.checkpoint import load_checkpoint
    from qwm_newton.robots.cohort import check_robot

    if robots:
        robots = tuple(dict.fromkeys(check_robot(r, "--robots") for r in robots))
    ckpt = load_checkpoint(checkpoint, device="cpu")
    if ckpt.algo != "qwm":
        raise QwmInputError(f"the open-loop study needs a QWM checkpoint (a world model); this one is '{ckpt.algo}', "
                            "which has none", path=str(checkpoint))
    chosen = tuple(robots or dict.fromkeys([*ckpt.cohort, *ckpt.holdout]))
    recording, ckpt = record_open_loop(ckpt, chosen, len(chosen) * config.num_envs, config.context, config.horizon,
                                       config.seed, device, config.randomize, progress)
    whole = recording.whole.numpy()
    index = recording.robot_index.numpy()
    obs = recording.obs.numpy()
    predicted = recording.predicted.numpy()
    context, horizon = config.context, config.horizon
    empty = [rid for k, rid in enumerate(recording.robot_ids) if not (whole & (index == k)).any()]
    if empty:
        raise QwmInputError(f"every recorded sequence of {', '.join(empty)} restarts (a fall) inside the "
                            f"{context + horizon}-step window, so there is nothing to score: try a shorter --horizon "
                            "or more --num-envs")
    columns = np.array([CHANNEL_NAMES.index(c) for c in config.channels])
    groups = [name for name, _ in OBS_GROUPS]
    scored = predicted_channels()
    arrays: dict[str, np.ndarray] = {
        "robots": np.array(recording.robot_ids),
        "held_out": np.array([rid in ckpt.holdout for rid in recording.robot_ids]),
        "horizon_steps": np.arange(1, horizon + 1),
        "context": np.array(context),
        "channels": np.array(config.channels),
        "channel_index": columns,
        "channel_units": np.array([CHANNELS[c][2] for c in columns]),
        "groups": np.array(groups),
    }
    reported = _reported(horizon)
    results: dict = {
        "study": "open_loop",
        "checkpoint": str(checkpoint),
        "algo": ckpt.algo,
        "cohort": ckpt.cohort,
        "holdout": ckpt.holdout,
        "config": asdict(config),
        "device": device,
        "seeds": {"env": config.seed},
        "horizons": reported,
        "robots": {},
    }
    for k, rid in enumerate(recording.robot_ids):
        envs = np.flatnonzero(whole & (index == k))
        true_obs = obs[envs, context:]
        pred_obs = predicted[envs]
        nmse = robot_nmse(pred_obs[..., scored], true_obs[..., scored])
        by_group = []
        for group in groups:
            lo, hi = obs_channels(group)
            by_group.append(robot_nmse(pred_obs[..., lo:hi], true_obs[..., lo:hi]))
        by_group = np.stack(by_group)
        arrays |= {
            f"env_{rid}": envs,
            f"context_{rid}": obs[envs, :context][..., columns],
            f"true_{rid}": true_obs[..., columns],
            f"predicted_{rid}": pred_obs[..., columns],
            f"obs_true_{rid}": true_obs,
            f"obs_predicted_{rid}": pred_obs,
            f"nmse_{rid}": nmse,
            f"nmse_groups_{rid}": by_group,
        }
        results["robots"][rid] = {
            "held_out": rid in ckpt.holdout,
            "recorded": int((index == k).sum()),
            "sequences": int(len(envs)),
            "nmse": {str(h): _num(nmse[h - 1]) for h in reported},
            "mean_nmse": _num(nmse.mean()),
            "nmse_by_group": {
                group: {"mean": _num(row.mean()), **{str(h): _num(row[h - 1]) for h in reported}}
                for group, row in zip(groups, by_group, strict=True)
            },
        }
    return results, arrays


def _fmt(value, digits: int = 3) -> str:
    return "n/a" if value is None else f"{value:.{digits}f}"


def write_outputs(results: dict, arrays: dict[str, np.ndarray], out: str | Path) -> list[Path]:
    """``open_loop.npz``, ``open_loop.json``, ``open_loop.md`` (the NMSE tables) and the figures
    ``open_loop_trajectories.png`` and ``open_loop_nmse.png`` (drawn from the npz) in ``out``."""
    from qwm_newton.atomic_file import atomic_output, atomic_write_text

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    files = [out / "open_loop.npz", out / "open_loop.json", out / "open_loop.md"]
    with atomic_output(files[0], "arrays", files[0].with_name(f".{files[0].name}.tmp")) as tmp, open(tmp, "wb") as fh:
        np.savez_compressed(fh, **arrays)
    atomic_write_text(files[1], json.dumps(results, indent=1) + "\n")
    cfg = results["config"]
    horizons = results["horizons"]
    held = results["holdout"]
    lines = [
        f"# Open-loop prediction: {results['algo']} ({results['checkpoint']})",
        "",
        f"Trained on {', '.join(results['cohort'])}" + (f", {', '.join(held)} held out" if held else "")
        + f"; context {cfg['context']} steps, horizon {cfg['horizon']} steps, {cfg['num_envs']} recorded sequences per "
        f"robot, seed {cfg['seed']}, device {results['device']}, domain randomisation {'on' if cfg['randomize'] else 'off'}.",
        "",
        "NMSE over the 48 observation channels (predicting the robot's mean observation scores 1):",
        "",
        "| robot | held out | sequences | " + " | ".join(f"step {h}" for h in horizons) + f" | mean 1-{cfg['horizon']} |",
        "| --- | --- | --- | " + " | ".join("---" for _ in horizons) + " | --- |",
    ]
    for rid, robot in results["robots"].items():
        lines.append(f"| {rid} | {'yes' if robot['held_out'] else 'no'} | {robot['sequences']} / {robot['recorded']} | "
                     + " | ".join(_fmt(robot["nmse"][str(h)]) for h in horizons) + f" | {_fmt(robot['mean_nmse'])} |")
    groups = list(next(iter(results["robots"].values()))["nmse_by_group"])
    lines += [
        "",
        f"NMSE of each channel group on its own (its own variance), mean over steps 1-{cfg['horizon']}:",
        "",
        "| robot | " + " | ".join(groups) + " |",
        "| --- | " + " | ".join("---" for _ in groups) + " |",
    ]
    for rid, robot in results["robots"].items():
        lines.append(f"| {rid} | " + " | ".join(_fmt(robot["nmse_by_group"][g]["mean"]) for g in groups) + " |")
    lines += [
        "",
        "How each number was produced:",
        "",
        "* Recording: the checkpoint's deterministic policy in the evaluation env (no observation noise, the env's "
        f"commands), {cfg['context'] + cfg['horizon']} control steps from the first reset; a sequence whose episode "
        "restarts inside the window (a fall) is dropped ('sequences': kept / recorded).",
        f"* Prediction: the world model filters the first {cfg['context']} observations through its posterior (modes), "
        "then rolls its prior under the recorded actions alone and decodes each state; step h is the observation "
        f"{cfg['context']} + h - 1 steps after the reset.",
        "* NMSE at step h: the squared error summed over the channels, averaged over the robot's sequences, divided by "
        "the robot's total variance over the window (each channel's variance over its sequences and steps, summed); "
        "over the predicted channels (not the command and the previous action, inputs of the rollout), as `qwm open-loop` does.",
        "* Every array (true and predicted observations, the per-step NMSE per robot and channel group) is in "
        "open_loop.npz; the figures are drawn from it.",
    ]
    atomic_write_text(files[2], "\n".join(lines) + "\n")
    return files + [plot_trajectories(files[0], out / "open_loop_trajectories.png"), plot_nmse(files[0], out / "open_loop_nmse.png")]


def _load(npz: str | Path) -> dict[str, np.ndarray]:
    with np.load(npz) as data:
        return {key: data[key] for key in data.files}


def _save(fig, path: Path) -> Path:
    import matplotlib.pyplot as plt

    from qwm_newton.atomic_file import atomic_output

    fig.tight_layout()
    with atomic_output(path, "figure", path.with_name(f".{path.name}.tmp")) as tmp:
        fig.savefig(tmp, dpi=110, format="png")
    plt.close(fig)
    return path


def plot_trajectories(npz: str | Path, path: str | Path) -> Path:
    """The trajectory grid from an ``open_loop.npz`` alone: rows robots (at most :data:`MAX_TRAJECTORY_ROWS`,
    held-out first), columns channels; the first sequence's recorded context and truth, and the prediction."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    data = _load(npz)
    robots = [str(r) for r in data["robots"]]
    held = [bool(h) for h in data["held_out"]]
    shown = ([r for r, h in zip(robots, held, strict=True) if h] + [r for r, h in zip(robots, held, strict=True) if not h])
    shown = [r for r in robots if r in shown[:MAX_TRAJECTORY_ROWS]]
    channels = [str(c) for c in data["channels"]]
    units = [str(u) for u in data["channel_units"]]
    steps = data["horizon_steps"]
    context = int(data["context"])
    before = np.arange(1 - context, 1)
    fig, axes = plt.subplots(len(shown), len(channels), figsize=(3.6 * len(channels), 2.6 * len(shown)), squeeze=False)
    for i, rid in enumerate(shown):
        seen = "held out" if held[robots.index(rid)] else "seen"
        for j, (channel, unit) in enumerate(zip(channels, units, strict=True)):
            ax = axes[i, j]
            ax.plot(before, data[f"context_{rid}"][0, :, j], color="0.6", lw=1.2, label="context (posterior)")
            ax.plot(steps, data[f"true_{rid}"][0, :, j], color="k", lw=1.2, label="true")
            ax.plot(steps, data[f"predicted_{rid}"][0, :, j], color="tab:red", lw=1.2, ls="--", label="predicted (open loop)")
            ax.axvline(0.5, color="0.8", lw=0.8)
            ax.set_title(f"{rid} ({seen}): {channel}", fontsize=9)
            ax.set_ylabel(unit, fontsize=8)
            ax.tick_params(labelsize=7)
            ax.grid(alpha=0.3)
            if i == len(shown) - 1:
                ax.set_xlabel("step after the context", fontsize=8)
    axes[0, 0].legend(fontsize=7, loc="best")
    fig.suptitle("open-loop prediction of the first recorded sequence")
    return _save(fig, Path(path))


def plot_nmse(npz: str | Path, path: str | Path) -> Path:
    """NMSE against horizon from an ``open_loop.npz`` alone: one line per robot, held-out robots dashed; the
    dotted line at 1 is the score of predicting the robot's mean."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    data = _load(npz)
    robots = [str(r) for r in data["robots"]]
    steps = data["horizon_steps"]
    fig, ax = plt.subplots(figsize=(6.4, 4.0))
    values = []
    for k, (rid, held) in enumerate(zip(robots, data["held_out"], strict=True)):
        nmse = data[f"nmse_{rid}"]
        values.append(nmse)
        ax.plot(steps, nmse, color=plt.get_cmap("tab10")(k % 10), ls="--" if held else "-",
                label=f"{rid} (held out)" if held else rid)
    ax.axhline(1.0, color="0.4", lw=0.8, ls=":", label="predicting the mean")
    finite = np.concatenate(values)
    finite = finite[np.isfinite(finite)]
    if len(finite) and (finite > 0).all():
        ax.set_yscale("log")
    ax.set_xlabel("open-loop step (horizon)")
    ax.set_ylabel("NMSE (48 channels)")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8)
    ax.set_title(f"open-loop NMSE after a {int(data['context'])}-step context")
    return _save(fig, Path(path))
