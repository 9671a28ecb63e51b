"""How large each robot's PPO advantages are in a QWM checkpoint's imagination, robot by robot.

    python bench/advantage_scales.py runs/cohort/ckpt_4768.safetensors --robots go1,anymal_c --out adv.json

For each robot the checkpoint's own deployed policy drives ``--num-envs`` envs of its evaluation env for ``--steps``
steps; the world model filters the recording, and from every posterior state past the first quarter (the context)
the actor imagines one PPO rollout of the checkpoint's horizon (:func:`~qwm_newton.learning.world_model.behavior.ppo_rollout`:
the sampling policy, the model's rewards in its units, GAE under its critic). It reports per robot the std of the
advantages, the mean imagined reward per step and its std over the rollouts, and the std of the critic's values of
the start states (an advantage std near the rewards' is the actions' signal; one far above it, the critic's error
over a value spread of this size). PPO normalises the advantages per
minibatch (rsl_rl's), so every robot's share one std and a robot whose advantages are a fraction of the others' gets
that fraction of the actor's gradient. The gait phase of each
start is the deployed policy's: 0 at the recording's first step, one step further each step (an episode that ends
inside the recording restarts its gait, which this assumes it does not).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def advantage_scale(ckpt, agent, policy, robot: str, num_envs: int, steps: int, seed: int) -> dict:
    """The figures of the module docstring for one robot of the checkpoint's cohort."""
    import torch
    from imagined_returns import record_walker

    from qwm_newton.learning.world_model.behavior import metrics_by_robot, ppo_rollout
    from qwm_newton.learning.world_model.tracking import TrackingTerms

    getattr(policy, "reset", lambda: None)()
    batch, env = record_walker(ckpt, policy, robot, num_envs, steps, seed, True)
    wm, ac = agent.world_model, agent.actor_critic
    index = list(ckpt.cohort).index(robot)
    context = steps // 4
    with torch.no_grad():
        mu = env.mu.float()
        post, _ = wm.observe({"obs": batch["obs"], "action": batch["action"], "mu": mu,
                              "is_first": torch.zeros(num_envs, steps, dtype=torch.bool)}, sample=False)
        start = {k: v[:, context:].flatten(0, 1) for k, v in post.items()}
        n = num_envs * (steps - context)
        robots = torch.full((n,), index, dtype=torch.long)
        agent.tracking = TrackingTerms.of(tuple(ckpt.cohort), env.control_dt)
        tracking = agent.imagined_tracking({"robot_index": robots})
        phase = None
        if ac.gait is not None:  # every recorded episode starts its gait at 0 (step_phase) and advances it each step
            phase = torch.remainder(torch.arange(context, steps, dtype=torch.float32) * ac.gait.rate, 2.0 * torch.pi).repeat(num_envs)
        shape = env.gait_shape[:1].expand(n, -1).float() if ac.gait is not None else None
        rollout = ppo_rollout(ac, wm, start, mu.repeat_interleave(steps - context, 0) if wm.rssm.use_mu else None,
                              torch.ones(n), tracking, phase, None, shape, robots)
    per_start = rollout.rewards.mean(0)  # [N]: each rollout's mean reward per step
    return {"robot": robot, "starts": n, "horizon": int(rollout.rewards.shape[0]),
            "advantage_std": round(metrics_by_robot(rollout)[f"advantage_std_{index}"], 5),
            "imagined_reward_per_step": round(float(rollout.rewards.mean()), 4),
            "imagined_reward_std_over_rollouts": round(float(per_start.std()), 4),
            "value_std": round(float(rollout.values[0].std()), 4),  # the critic's spread over the start states
            "alive": round(float(rollout.alive.mean()), 4)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("checkpoint")
    parser.add_argument("--robots", required=True, help="comma list of robots of the checkpoint's cohort")
    parser.add_argument("--num-envs", type=int, default=16)
    parser.add_argument("--steps", type=int, default=64)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--commit", default="", help="commit the figures were taken at (recorded)")
    parser.add_argument("--what", default="", help="what the checkpoint is (recorded)")
    parser.add_argument("--out", type=Path)
    args = parser.parse_args()

    import sys

    import torch

    from qwm_newton.eval.evaluate import load_policy

    sys.path.insert(0, str(Path(__file__).parent))  # imagined_returns' recorder
    policy, ckpt = load_policy(args.checkpoint)
    if ckpt.algo != "qwm":
        raise SystemExit(f"error: {args.checkpoint} is a {ckpt.algo} checkpoint; this bench needs a QWM one")
    agent = policy.agent  # the deployed policy's agent: one load, one model
    torch.manual_seed(args.seed)  # the rollouts' action samples, whatever loading drew
    robots = args.robots.split(",")
    foreign = [r for r in robots if r not in ckpt.cohort]  # ARN and the tracking terms know the training robots only
    if foreign:
        raise SystemExit(f"error: {', '.join(foreign)} not in the checkpoint's cohort ({', '.join(ckpt.cohort)})")
    rows = [advantage_scale(ckpt, agent, policy, r, args.num_envs, args.steps, args.seed) for r in robots]
    for row in rows:
        print(json.dumps(row))
    if args.out:
        report = {"bench": "advantage_scales", "device": "cpu", "commit": args.commit, "what": args.what,
                  "checkpoint": Path(args.checkpoint).name, "num_envs": args.num_envs, "steps": args.steps,
                  "robots": rows}
        args.out.write_text(json.dumps(report, indent=1))


if __name__ == "__main__":
    main()
