"""Does a QWM world model's state carry the velocity command? Decoded and probed from the latent, filtered and
open loop.

    python bench/command_probe.py runs/go1/ckpt_40000.safetensors \
        --teacher tests/fixtures/ppo_go1_walker.safetensors --robot go1 --out probe.json

The teacher (deterministic) drives ``--num-envs`` envs of one robot for ``--steps`` steps (each env keeps the one
command it drew, as commands resample every 10 s); the world model filters the recording (latent modes). Reported
per command channel (vx, vy, wz), as R² = 1 - MSE / Var over the steps after ``--context``:

* ``posterior_decode``: the decoder's command channels from the filtered states;
* ``open_loop_first5`` / ``open_loop_last10``: the same from the prior rolled open loop from ``--context`` with the
  recorded actions (the first 5 and the last 10 predicted steps): whether imagination keeps the command;
* ``linear_probe``: a ridge regression from the filtered feature to the command, fitted on the first half of the
  envs and scored on the other half (what a linear read-out such as the actor's first layer can find).

A checkpoint with the command as an input (``qwm train --command-input``) carries it exactly in its state: its
``linear_probe`` reads 1.0 (the decoder, a learned read-out, need not).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from imagined_returns import record_walker  # noqa: E402  (bench/ is no package)


def r_squared(predicted, true) -> list[float]:
    """Per-channel 1 - MSE / Var over every leading dim of ``predicted``/``true`` [..., C]."""
    flat_p, flat_t = predicted.reshape(-1, predicted.shape[-1]), true.reshape(-1, true.shape[-1])
    mse = ((flat_p - flat_t) ** 2).mean(0)
    return [round(float(x), 4) for x in 1.0 - mse / flat_t.var(0).clamp_min(1e-12)]


def command_probe(checkpoint: str, teacher: str, robot: str, num_envs: int, steps: int, context: int, seed: int) -> dict:
    import torch

    from qwm_newton.eval.evaluate import _qwm_agent, load_policy
    from qwm_newton.learning.checkpoint import load_checkpoint
    from qwm_newton.sim.observation import obs_channels

    ckpt = load_checkpoint(checkpoint)
    agent = _qwm_agent(ckpt, "cpu")
    wm = agent.world_model
    walker, _ = load_policy(teacher)
    recording, env = record_walker(ckpt, walker, robot, num_envs, steps, seed, False, stop_on_done=True)
    recorded = recording["obs"]
    batch = {"obs": recorded, "action": recording["action"], "is_first": torch.zeros(num_envs, steps, dtype=torch.bool),
             "mu": env.mu.float()}
    lo, hi = obs_channels("command")
    command = recorded[..., lo:hi]
    with torch.no_grad():
        post, _ = wm.observe(batch, sample=False)
        feat = wm.rssm.feature(post)[:, context:]
        decoded = wm.decoder.predict(feat)[..., lo:hi]
        open_loop = wm.open_loop(batch, context)["obs"][..., lo:hi]
        half = num_envs // 2
        x = torch.cat([feat, torch.ones(*feat.shape[:-1], 1)], -1)
        train, test = x[:half].reshape(-1, x.shape[-1]), x[half:].reshape(-1, x.shape[-1])
        weights = torch.linalg.solve(train.T @ train + 0.1 * torch.eye(x.shape[-1]), train.T @ command[:half, context:].reshape(-1, 3))
        probe = (test @ weights).reshape(num_envs - half, steps - context, 3)
    return {
        "checkpoint": str(checkpoint),
        "robot": robot,
        "num_envs": num_envs,
        "steps": steps,
        "context": context,
        "seed": seed,
        "command_input": wm.config.command_channels is not None,
        "posterior_decode": r_squared(decoded, command[:, context:]),
        "open_loop_first5": r_squared(open_loop[:, :5], command[:, context : context + 5]),
        "open_loop_last10": r_squared(open_loop[:, -10:], command[:, -10:]),
        "linear_probe": r_squared(probe, command[half:, context:]),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("checkpoint")
    parser.add_argument("--teacher", required=True, help="the walking policy's checkpoint (any algorithm)")
    parser.add_argument("--robot", default="go1")
    parser.add_argument("--num-envs", type=int, default=64)
    parser.add_argument("--steps", type=int, default=60)
    parser.add_argument("--context", type=int, default=20)
    parser.add_argument("--seed", type=int, default=3)
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args()
    if args.num_envs < 4 or not 0 < args.context < args.steps - 10:
        parser.error("--num-envs must be at least 4 and --context in (0, --steps - 10)")
    result = command_probe(args.checkpoint, args.teacher, args.robot, args.num_envs, args.steps, args.context, args.seed)
    text = json.dumps(result, indent=1)
    if args.out is not None:
        args.out.write_text(text + "\n")
    print(text)


if __name__ == "__main__":
    main()
