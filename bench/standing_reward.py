"""Analysis: what standing still earns each robot, and for which commands falling pays better.

A policy that has not learned to walk can still stand. Standing earns the velocity-tracking
terms ``w_lin * exp(-||c_xy||^2 / std^2) + w_ang * exp(-c_z^2 / std^2)`` (the robot's velocity
is ~0, so the error is the command itself) and pays the penalties of holding the pose, mostly
``dof_torques_l2``. Where the penalties exceed the tracking reward the per-step reward is
negative, and a return-maximising policy that can only stand does better by ending the episode
(a fall stops the penalties; nothing in the paper's reward tables penalises termination).

This script measures the penalties of each standard-family robot standing in its default pose
(zero actions, no randomisation, the env's own reward kernels), then evaluates the standing
reward (the reward kernels' own tracking terms at zero velocity) over commands drawn uniformly from
the env's command ranges (``vx, vy, wz`` in [-1, 1]) and reports the share of commands for which
standing earns less than nothing. Spot's reward family (ramped, gait-enforcing terms) is not of
this form and is left out.

    python bench/standing_reward.py --out bench/results/standing_reward.json
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

TRACKING_TERMS = ("track_lin_vel_xy_exp", "track_ang_vel_z_exp")


def standing_penalty(
    robots: tuple[str, ...], envs_per_robot: int, steps: int, device: str
) -> tuple[dict[str, dict[str, float]], float]:
    """Per robot, the mean weighted reward per env step of every non-tracking term while standing;
    and the env's control dt."""
    import torch

    from qwm_newton.sim.env import EnvConfig, HeteroLocomotionEnv

    env = HeteroLocomotionEnv(
        EnvConfig(robots=robots, num_envs=envs_per_robot * len(robots), seed=0, device=device, randomize=False)
    )
    env.reset()
    zero = torch.zeros(env.num_envs, env.num_actions, device=env.device)
    sums = torch.zeros(env.num_envs, len(env.term_names), device=env.device)
    alive = torch.ones(env.num_envs, dtype=torch.bool, device=env.device)
    for _ in range(steps):
        _, _, dones, _ = env.step(zero)
        sums += env.terms_t
        alive &= ~dones
    if not bool(alive.all()):
        fallen = sorted({env.robot_ids[int(i)] for i in env.robot_index[~alive]})
        raise SystemExit(f"robots fell or timed out while standing with zero actions: {', '.join(fallen)}")
    out = {}
    for k, rid in enumerate(env.robot_ids):
        rows = sums[env.robot_index == k].mean(0) / steps
        out[rid] = {n: float(rows[j]) for j, n in enumerate(env.term_names) if n not in TRACKING_TERMS and float(rows[j]) != 0.0}
    return out, env.control_dt


def _standing_tracking_kernel():
    """A Warp kernel: the two tracking terms (the reward kernels' own ``@wp.func``s) of a robot at
    rest, weighted, for each command."""
    import warp as wp

    from qwm_newton.sim.kernels.rewards import track_ang_vel_z_exp, track_lin_vel_xy_exp

    @wp.kernel
    def standing_tracking(
        commands: wp.array(dtype=wp.vec3), lin_std: float, ang_std: float, w_lin: float, w_ang: float,
        out: wp.array(dtype=float),
    ):
        i = wp.tid()
        at_rest = wp.vec3(0.0, 0.0, 0.0)
        out[i] = w_lin * track_lin_vel_xy_exp(at_rest, commands[i], lin_std) + w_ang * track_ang_vel_z_exp(
            at_rest, commands[i], ang_std
        )

    return standing_tracking


def standing_reward_share(robot: str, penalty_per_step: float, dt: float, samples: int, seed: int) -> dict[str, float]:
    """Standing reward per step over commands drawn uniformly from the env's command ranges
    (:func:`~qwm_newton.sim.kernels.commands.velocity_command_params`): its mean and the share below zero."""
    import numpy as np
    import warp as wp

    from qwm_newton.sim.kernels.commands import velocity_command_params
    from qwm_newton.sim.reward_config import StandardRewardParams, reward_weights

    weights = reward_weights(robot)
    params = StandardRewardParams()
    ranges = velocity_command_params()
    rng = np.random.default_rng(seed)
    commands = np.stack(
        [rng.uniform(*r, size=samples) for r in (ranges.lin_vel_x, ranges.lin_vel_y, ranges.ang_vel_z)], axis=1
    ).astype(np.float32)
    tracking = wp.zeros(samples, dtype=float, device="cpu")
    wp.launch(
        _standing_tracking_kernel(), dim=samples, device="cpu",
        inputs=[wp.array(commands, dtype=wp.vec3, device="cpu"), params.lin_vel_std, params.ang_vel_std,
                weights.track_lin_vel_xy_exp, weights.track_ang_vel_z_exp],
        outputs=[tracking],
    )
    reward = dt * tracking.numpy().astype(np.float64) + penalty_per_step
    return {
        "tracking_per_step_max": dt * (weights.track_lin_vel_xy_exp + weights.track_ang_vel_z_exp),
        "standing_reward_per_step_mean": float(reward.mean()),
        "share_of_commands_negative": float((reward < 0).mean()),
    }


def main() -> None:
    from qwm_newton.robots.cohort import ROBOT_IDS
    from qwm_newton.sim.reward_config import FAMILY_STANDARD, reward_family

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--robots", default=",".join(r for r in ROBOT_IDS if reward_family(r) == FAMILY_STANDARD))
    parser.add_argument("--envs-per-robot", type=int, default=4)
    parser.add_argument("--steps", type=int, default=250, help="control steps standing (after the settling step)")
    parser.add_argument("--samples", type=int, default=1_000_000, help="commands drawn per robot")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--out", type=Path)
    args = parser.parse_args()
    robots = tuple(args.robots.split(","))
    penalties, dt = standing_penalty(robots, args.envs_per_robot, args.steps, args.device)
    report = {}
    for rid in robots:
        total = sum(penalties[rid].values())
        report[rid] = {"penalty_per_step": total, "penalty_terms": penalties[rid], **standing_reward_share(rid, total, dt, args.samples, 0)}
        print(
            f"{rid:9s} penalty/step {total:+.5f} (torques {penalties[rid].get('dof_torques_l2', 0.0):+.5f})  "
            f"tracking max {report[rid]['tracking_per_step_max']:.4f}  mean standing reward {report[rid]['standing_reward_per_step_mean']:+.5f}  "
            f"commands where standing < 0: {100 * report[rid]['share_of_commands_negative']:.1f} %"
        )
    if args.out:
        args.out.write_text(json.dumps({"device": args.device, "steps": args.steps, "robots": report}, indent=1))


if __name__ == "__main__":
    main()
