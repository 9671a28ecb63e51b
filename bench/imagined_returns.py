"""What a QWM world model predicts each policy earns: imagined rewards of its actor, of zero actions, and of
another policy acting on the model's decoded observations, from the same posterior states.

    python bench/imagined_returns.py runs/go1/ckpt_17280.safetensors \
        --teacher tests/fixtures/ppo_go1_walker.safetensors --robot go1 --out imagined.json

Collects ``--steps`` env steps of ``--num-envs`` envs with the teacher (the data a ``--collect-with`` run
learns from), filters them with the world model, and from every posterior state rolls the prior
``--horizon`` steps under each policy (latent modes, deterministic actions), recording the mean predicted
reward per step (in the model's units: × reward scale, ARN-normalised) and the mean real reward per step of
the collected data in the same units (its tracking terms alone for a ``decoded_tracking_only`` model). If
the model rates the walker no higher than standing still, no actor-critic can learn to walk from it; if it
does and the actor still stands, the actor's optimisation is what fails (docs/notes.md, 2026-12-15).

The rating is the model's imagined reward as its actor-critic sees it (``behavior.reward_source``: the reward head's,
or the tracking terms of the decoded states plus or instead of it; no disagreement penalty). Beside it,
``imagined_vel_error_xy`` gives each policy's mean |v_xy - c_xy| of the decoded
imagined observations against the command (m/s), and ``walker_real_vel_error_xy`` the recording's own: an
imagined trajectory that tracks (a low error) where the real one does not is a dynamics exploit; a reward
rating far above what the decoded error implies is a reward-head exploit (docs/notes.md, 2026-12-18).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def record_walker(ckpt, walker, robot: str, num_envs: int, steps: int, seed: int, randomize: bool,
                  stop_on_done: bool = False):
    """``(batch, env)``: ``walker`` (a :func:`~qwm_newton.eval.evaluate.load_policy` policy) run ``steps`` steps on ``robot`` in ``ckpt``'s evaluation
    env; ``batch`` holds ``obs``, ``action``, ``reward`` and its tracking share ``tracking_reward`` [N, T, ...]
    (reward[t] follows action[t]).
    ``stop_on_done`` refuses a recording with an episode end inside it."""
    import torch

    from qwm_newton.eval.evaluate import evaluation_env

    env, _ = evaluation_env(ckpt, (robot,), num_envs, seed, "cpu", randomize)
    obs = env.get_observations()
    rows = {"obs": [], "action": [], "reward": [], "tracking_reward": []}
    with torch.inference_mode():
        for _ in range(steps):
            action = walker(obs, env.is_first.clone()).float()
            rows["obs"].append(obs["policy"].clone())
            rows["action"].append(action.clone())
            obs, reward, dones, extras = env.step(action)
            rows["reward"].append(reward.clone())
            rows["tracking_reward"].append(extras["tracking_reward"].clone())
            if stop_on_done and bool(dones.any()):
                raise RuntimeError("an episode ended inside the recording; use fewer --steps")
    return {k: torch.stack(v, 1) for k, v in rows.items()}, env


def imagined_rewards(checkpoint: str, teacher: str, robot: str, num_envs: int, steps: int, horizon: int, seed: int) -> dict:
    import torch
    from tensordict import TensorDict

    from qwm_newton.eval.evaluate import _qwm_agent, load_policy
    from qwm_newton.learning.checkpoint import load_checkpoint
    from qwm_newton.learning.world_model.behavior import imagined_rewards as model_rewards
    from qwm_newton.learning.world_model.tracking import TrackingTerms
    from qwm_newton.sim.observation import obs_channels

    vel, cmd = obs_channels("lin_vel")[0], obs_channels("command")[0]
    vel_xy, cmd_xy = slice(vel, vel + 2), slice(cmd, cmd + 2)  # the planar base velocity and velocity command
    ckpt = load_checkpoint(checkpoint)
    agent = _qwm_agent(ckpt, "cpu")
    wm = agent.world_model
    walker, _ = load_policy(teacher)
    batch, env = record_walker(ckpt, walker, robot, num_envs, steps, seed, True)
    mu = env.mu.float()
    scale = agent.config.reward_scale
    if robot not in ckpt.cohort:
        raise SystemExit(f"error: '{robot}' is not in the checkpoint's cohort ({', '.join(ckpt.cohort)})")
    robot_index = torch.full((num_envs,), list(ckpt.cohort).index(robot), dtype=torch.long)
    divisor = float(agent.reward_normalizer.divisor(robot_index)[0]) if agent.reward_normalizer is not None else 1.0
    with torch.no_grad():
        model_batch = {
            "obs": batch["obs"],
            "action": batch["action"],
            "is_first": torch.zeros(num_envs, steps, dtype=torch.bool),
            "mu": mu,
        }
        post, _ = wm.observe(model_batch, sample=False)
        start = {k: v[:, steps // 4 :].flatten(0, 1) for k, v in post.items()}  # past a context of steps / 4
        mu_start = mu.repeat_interleave(steps - steps // 4, 0)
        command = batch["obs"][:, steps // 4 :, cmd_xy].flatten(0, 1)  # held fixed in imagination
        agent.tracking = TrackingTerms.of(tuple(ckpt.cohort), env.control_dt)  # the agent's units for the starts' robot
        tracking = agent.imagined_tracking({"robot_index": torch.full((len(mu_start),), int(robot_index[0]))})

        def roll(policy) -> tuple[float, float]:
            state, total, error = dict(start), 0.0, 0.0
            for t in range(horizon):
                feat = wm.rssm.feature(state)
                action = policy(feat, t)
                state = wm.rssm.img_step(state, action, mu_start if wm.rssm.use_mu else None, False)
                after = wm.rssm.feature(state)
                total += float(model_rewards(wm, torch.stack([feat, after]), action.unsqueeze(0), 0.0, tracking)[0].mean())
                error += float((wm.decoder.predict(after)[:, vel_xy] - command).norm(dim=-1).mean())
            return total / horizon, error / horizon

        ac = agent.actor_critic

        def qwm_actor(feat, t):  # a gait generator's phase starts at 0 with the imagined rollout
            phase = None if ac.gait is None else torch.full((len(feat),), t * ac.gait.rate)
            shape = env.gait_shape[:1].expand(len(feat), -1)  # one robot: its gait shape for every start
            return ac.joint_targets(ac.policy(ac.policy_inputs(feat, phase)).mean, phase, wm.rssm.feature_command(feat), shape)

        def walker_on_decoded(feat, t):  # a recurrent walker (a QWM policy) filters the decoded observations
            decoded = wm.decoder.predict(feat)
            groups = TensorDict({"policy": decoded, "critic": decoded, "morphology": mu_start}, batch_size=[len(decoded)])
            return walker(groups, torch.zeros(len(decoded), dtype=torch.bool)).float()

        policies = {
            "qwm_actor": qwm_actor,
            "zero_action": lambda feat, t: torch.zeros(len(feat), agent.config.action_dim),
            "walker_on_decoded_obs": walker_on_decoded,
        }
        imagined, vel_error = {}, {}
        for name, policy in policies.items():
            getattr(walker, "reset", lambda: None)()  # a recurrent walker starts afresh on the imagined batch
            reward, error = roll(policy)
            imagined[name], vel_error[name] = round(reward, 4), round(error, 4)
    # the real reward the rating compares with: the tracking share alone where the model's source drops the rest
    source = agent.config.behavior.reward_source
    real_reward = batch["tracking_reward"] if source == "decoded_tracking_only" else batch["reward"]
    real = float((real_reward[:, steps // 4 :] * scale / divisor).mean())
    recorded = batch["obs"][:, steps // 4 :]
    real_error = float((recorded[..., vel_xy] - recorded[..., cmd_xy]).norm(dim=-1).mean())
    return {"robot": robot, "horizon": horizon, "reward_source": source,
            "imagined_reward_per_step": imagined, "walker_real_reward_per_step": round(real, 4),
            "imagined_vel_error_xy": vel_error, "walker_real_vel_error_xy": round(real_error, 4)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("checkpoint")
    parser.add_argument("--teacher", required=True, help="the walking policy's checkpoint (any algorithm)")
    parser.add_argument("--robot", default="go1")
    parser.add_argument("--num-envs", type=int, default=16)
    parser.add_argument("--steps", type=int, default=64)
    parser.add_argument("--horizon", type=int, default=15)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args()
    if min(args.num_envs, args.steps, args.horizon) < 1 or args.steps < 4:
        parser.error("--num-envs and --horizon must be positive, --steps at least 4")
    result = imagined_rewards(args.checkpoint, args.teacher, args.robot, args.num_envs, args.steps, args.horizon, args.seed)
    text = json.dumps(result, indent=1)
    if args.out is not None:
        args.out.write_text(text + "\n")
    print(text)


if __name__ == "__main__":
    main()
