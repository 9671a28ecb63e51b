"""Analysis: what standing still earns each robot, and for which commands falling pays better.

A policy that has not learned to walk can still stand. Standing earns the velocity-tracking
terms ``w_lin * exp(-||c_xy||^2 / std^2) + w_ang * exp(-c_z^2 / std^2)`` (the robot's velocity
is ~0, so the error is the command itself) and pays the penalties of holding the pose, mostly
``dof_torques_l2``. Where the penalties exceed the tracking reward the per-step reward is
negative, and a return-maximising policy that can only stand does better by ending the episode
(a fall stops the penalties; nothing in the paper's reward tables penalises termination).

This script measures the penalties of each standard-family robot standing in its default pose
(zero actions, no randomisation, the env's own reward kernels), then evaluates the standing
reward over commands drawn from the env's command ranges (uniform ``vx, vy, wz`` in [-1, 1]) and
reports the share of commands for which standing earns less than nothing. Spot's reward family
(ramped, gait-enforcing terms) is not of this form and is left out.

    python bench/standing_reward.py --out bench/results/standing_reward.json
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

TRACKING_TERMS = ("track_lin_vel_xy_exp", "track_ang_vel_z_exp")


def standing_penalty(robots: tuple[str, ...], envs_per_robot: int, steps: int, device: str) -> dict[str, dict[str, float]]:
    """Per robot: the mean weighted reward per env step of every non-tracking term while standing."""
    import torch

    from qwm_newton.env import EnvConfig, HeteroLocomotionEnv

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
    return out


def standing_reward_share(robot: str, penalty_per_step: float, samples: int, seed: int) -> dict[str, float]:
    """Standing reward per step over uniformly drawn commands: its mean and the share below zero."""
    import numpy as np

    from qwm_newton.env import EnvConfig
    from qwm_newton.rewards import StandardRewardParams, reward_weights

    dt = EnvConfig().scene.control_dt
    weights = reward_weights(robot)
    params = StandardRewardParams()
    rng = np.random.default_rng(seed)
    vx, vy, wz = rng.uniform(-1.0, 1.0, size=(3, samples))
    tracking = weights.track_lin_vel_xy_exp * np.exp(-(vx**2 + vy**2) / params.lin_vel_std**2) + (
        weights.track_ang_vel_z_exp * np.exp(-(wz**2) / params.ang_vel_std**2)
    )
    reward = dt * tracking + penalty_per_step
    return {
        "tracking_per_step_max": dt * (weights.track_lin_vel_xy_exp + weights.track_ang_vel_z_exp),
        "standing_reward_per_step_mean": float(reward.mean()),
        "share_of_commands_negative": float((reward < 0).mean()),
    }


def main() -> None:
    from qwm_newton.cohort import ROBOT_IDS
    from qwm_newton.rewards import FAMILY_STANDARD, reward_family

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--robots", default=",".join(r for r in ROBOT_IDS if reward_family(r) == FAMILY_STANDARD))
    parser.add_argument("--envs-per-robot", type=int, default=4)
    parser.add_argument("--steps", type=int, default=250, help="control steps standing (after the settling step)")
    parser.add_argument("--samples", type=int, default=1_000_000, help="commands drawn per robot")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--out", type=Path)
    args = parser.parse_args()
    robots = tuple(args.robots.split(","))
    penalties = standing_penalty(robots, args.envs_per_robot, args.steps, args.device)
    report = {}
    for rid in robots:
        total = sum(penalties[rid].values())
        report[rid] = {"penalty_per_step": total, "penalty_terms": penalties[rid], **standing_reward_share(rid, total, args.samples, 0)}
        print(
            f"{rid:9s} penalty/step {total:+.5f} (torques {penalties[rid].get('dof_torques_l2', 0.0):+.5f})  "
            f"tracking max {report[rid]['tracking_per_step_max']:.4f}  mean standing reward {report[rid]['standing_reward_per_step_mean']:+.5f}  "
            f"commands where standing < 0: {100 * report[rid]['share_of_commands_negative']:.1f} %"
        )
    if args.out:
        args.out.write_text(json.dumps({"device": args.device, "steps": args.steps, "robots": report}, indent=1))


if __name__ == "__main__":
    main()
