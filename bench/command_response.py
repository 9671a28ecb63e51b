"""What a policy does with each velocity command: the base velocity it reaches under held commands.

    python bench/command_response.py runs/go1/ckpt_12000.safetensors --robot go1 --out response.json

For every command (vx, vy, wz) of ``--commands`` (default: standing, forward 0.5 and 1 m/s, backward 0.5 m/s, left
0.5 m/s, turning 0.5 rad/s both ways), ``--num-envs`` envs of the robot run the checkpoint's deterministic policy
(any algorithm; :func:`~qwm_newton.eval.evaluate.load_policy`) with that command held for ``--steps`` control steps in
the checkpoint's evaluation env (no observation noise, no randomisation). After the first ``--settle`` steps it
reports the mean base velocity (vx, vy in m/s, wz in rad/s, base frame), the two tracking terms as fractions of their
maximum (the env's ``extras["tracking_fraction"]``) and the falls; for a QWM policy with a gait generator
(``gait.kind=trot``) also the mean of its actor's three modulations (u_h, u_k, u_t: ``gait_modulation``; -hip and
-knee amplitude switch the trot off). A policy that stands reaches ~0 for every command;
one that tracks reaches each command's own values. ``qwm eval`` gives one number over the random command
distribution; this says which commands a policy follows.

Given several checkpoints of one run (``python bench/command_response.py runs/go1/ckpt_*.safetensors --out trace.json``),
it writes a ``command_response_trace`` report instead: the same rows per checkpoint, each with the checkpoint's env
steps and updates, ordered by env steps, which shows when in a run a policy starts (or stops) following a command,
and a PNG beside it: per held command, the velocity reached along its axis against the updates.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

DEFAULT_COMMANDS = ((0.0, 0.0, 0.0), (0.5, 0.0, 0.0), (1.0, 0.0, 0.0), (-0.5, 0.0, 0.0), (0.0, 0.5, 0.0), (0.0, 0.0, 0.5), (0.0, 0.0, -0.5))
"""Held commands (vx, vy, wz) of the default report."""


def command_response(
    checkpoint, robot: str, commands, num_envs: int, steps: int, settle: int, seed: int, device: str = "cpu"
) -> list[dict]:
    """One JSON-ready row per command (the module docstring's statistics), the env and the policy on ``device``;
    ``checkpoint`` a path or a loaded :class:`~qwm_newton.learning.checkpoint.Checkpoint`."""
    import torch

    from qwm_newton.eval.evaluate import evaluation_env, load_policy
    from qwm_newton.sim.observation import obs_channels

    policy, ckpt = load_policy(checkpoint, device)
    agent = getattr(policy, "agent", None)
    gait = agent is not None and agent.actor_critic.gait is not None
    vel, ang = obs_channels("lin_vel")[0], obs_channels("ang_vel")[0]
    rows = []
    for command in commands:
        env, _ = evaluation_env(ckpt, (robot,), num_envs, seed, device, False)
        held = np.tile(np.asarray(command, np.float32), (num_envs, 1))
        velocity, fraction, modulation, falls = [], [], [], 0
        if hasattr(policy, "reset"):
            policy.reset()
        with torch.inference_mode():
            for t in range(steps):
                env.set_commands(held)
                obs = env.get_observations()
                obs, _, _, extras = env.step(policy(obs, env.is_first.clone()))
                falls += int(extras["terminated"].sum())
                if t >= settle:
                    clean = obs["critic"]
                    velocity.append(torch.stack([clean[:, vel], clean[:, vel + 1], clean[:, ang + 2]], -1).mean(0).cpu().numpy())
                    fraction.append(extras["tracking_fraction"].mean(0).cpu().numpy())
                    if gait:  # the actor's mean output in the state it just acted from
                        ac, state = agent.actor_critic, policy.state
                        mean = ac.policy(ac.policy_inputs(agent.world_model.rssm.feature(state), state["gait_phase"])).mean
                        modulation.append(mean[:, 12:15].mean(0).cpu().numpy())
        v, f = np.mean(velocity, 0), np.mean(fraction, 0)
        rows.append({"command": [float(c) for c in command], "vx": float(v[0]), "vy": float(v[1]), "wz": float(v[2]),
                     "tracking_lin_vel": float(f[0]), "tracking_yaw": float(f[1]), "falls": falls})
        if gait:
            rows[-1]["gait_modulation"] = [float(u) for u in np.mean(modulation, 0)]
    return rows


def command_label(command) -> str:
    """A held command as the reports write it: "(0.5, 0, 0)"."""
    return "(" + ", ".join(f"{c:g}" for c in command) + ")"


def reached(row: dict) -> tuple[str, float]:
    """A held command's main axis and the velocity reached along it: ("wz", ...) for a pure turn, ("vy", ...) for a
    mostly sideways command, else ("vx", ...) (standing too)."""
    vx, vy, wz = row["command"]
    axis = "wz" if wz != 0 and vx == vy == 0 else "vy" if abs(vy) > abs(vx) else "vx"
    return axis, row[axis]


def plot_trace(report: dict, path: Path) -> None:
    """The trace as a PNG: one line per held command, the velocity reached along its axis against the updates, the
    command itself dashed in the same colour."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    probes = report["checkpoints"]
    updates = [p["updates"] for p in probes]
    fig, ax = plt.subplots(figsize=(8, 4.5), constrained_layout=True)
    for i, row in enumerate(probes[0]["rows"]):
        axis, _ = reached(row)
        target = row["command"][("vx", "vy", "wz").index(axis)]
        label = f"{command_label(row['command'])}: {axis}"
        (line,) = ax.plot(updates, [reached(p["rows"][i])[1] for p in probes], marker="o", label=label)
        ax.axhline(target, color=line.get_color(), linestyle="--", linewidth=0.8)
    ax.set_xlabel("updates")
    ax.set_ylabel("reached (m/s; rad/s for a turn)")
    ax.set_title(f"{report.get('run', 'command response')} on {report['robot']}", fontsize=9)
    ax.legend(fontsize=7, ncol=2)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("checkpoint", nargs="+", help="one checkpoint, or several of one run (a trace)")
    parser.add_argument("--robot", default="go1")
    parser.add_argument("--commands", type=float, nargs="+", help="commands as vx vy wz triples (default: the module's set)")
    parser.add_argument("--num-envs", type=int, default=8)
    parser.add_argument("--steps", type=int, default=300)
    parser.add_argument("--settle", type=int, default=100, help="first steps dropped (the start from rest)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--device", default="cpu", help="where the env and the policy run (cpu, cuda:0)")
    parser.add_argument("--commit", default="", help="commit the figures were taken at (recorded)")
    parser.add_argument("--what", default="", help="one line: which run the checkpoints are of (recorded; the trace's title)")
    parser.add_argument("--out", type=Path)
    args = parser.parse_args()
    commands = DEFAULT_COMMANDS
    if args.commands:
        if len(args.commands) % 3:
            parser.error("--commands takes vx vy wz triples")
        commands = tuple(tuple(args.commands[i : i + 3]) for i in range(0, len(args.commands), 3))
    from qwm_newton.learning.checkpoint import load_checkpoint

    probes = []
    for path in args.checkpoint:
        ckpt = load_checkpoint(path, device="cpu")  # once: its counters, then its policy
        rows = command_response(ckpt, args.robot, commands, args.num_envs, args.steps, args.settle, args.seed, args.device)
        counters = ckpt.counters
        probes.append({"checkpoint": path, "env_steps": int(counters["env_steps"]), "updates": int(counters["updates"]), "rows": rows})
        for row in rows:
            print(json.dumps({"checkpoint": path, **row}))
    setting = {"device": args.device, "commit": args.commit, "robot": args.robot, "num_envs": args.num_envs, "steps": args.steps,
               "settle": args.settle}
    if len(probes) == 1:
        report = {"bench": "command_response", **setting, **probes[0]}
    else:
        report = {"bench": "command_response_trace", **setting, "checkpoints": sorted(probes, key=lambda p: p["env_steps"])}
    if args.what:
        report["run"] = args.what
    if args.out:
        args.out.write_text(json.dumps(report, indent=1))
        if len(probes) > 1:
            plot_trace(report, args.out.with_suffix(".png"))


if __name__ == "__main__":
    main()
