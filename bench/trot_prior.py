"""What the trot prior alone does to a robot: open-loop `TrotNoise` actions in the simulator.

    python bench/trot_prior.py --robot go1 --amplitudes 2.5 5 --out trot.json

For each amplitude, ``--num-envs`` envs act with nothing but :class:`~qwm_newton.learning.exploration.TrotNoise`
oscillations (cadences from ``--hz``, a direction and a turn drawn per env) for ``--steps`` control steps; after the
first ``--settle`` steps it reports the mean forward velocity of the forward and of the backward trots (m/s, base
frame), the correlation over envs of the turn d with the mean yaw rate, the mean planar speed, and the falls. The
exploration prior of ``qwm train --collect-trot`` is worth having only if it moves the base, in both directions
and turning both ways (docs/notes.md, 2026-12-22).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np


def trot_prior(robot: str, amplitude: float, hz: tuple[float, float], num_envs: int, steps: int, settle: int, seed: int, device: str) -> dict:
    """The statistics of the module docstring for one amplitude, as a JSON-ready dict."""
    import torch

    from qwm_newton.learning.exploration import TrotNoise
    from qwm_newton.sim.env import EnvConfig, HeteroLocomotionEnv
    from qwm_newton.sim.observation import obs_channels

    env = HeteroLocomotionEnv(EnvConfig(robots=(robot,), num_envs=num_envs, seed=seed, device=device, observation_noise=False))
    trot = TrotNoise(torch.full((num_envs,), float(amplitude), device=env.device), env.control_dt, hz, torch.Generator().manual_seed(seed))
    vel, ang = obs_channels("lin_vel")[0], obs_channels("ang_vel")[0]
    obs = env.get_observations()
    rows, falls = [], 0
    with torch.no_grad():
        for t in range(steps):
            obs, _, _, extras = env.step(trot.sample(env.is_first.clone()))
            falls += int(extras["terminated"].sum())
            if t >= settle:
                clean = obs["critic"]
                rows.append(torch.stack([clean[:, vel], clean[:, vel + 1], clean[:, ang + 2]], -1).cpu().numpy())
    v = np.asarray(rows)  # [T, N, 3]: vx, vy, wz
    per_env = v.mean(0)
    direction = trot.direction.cpu().numpy()
    turn = trot.turn.cpu().numpy()
    return {
        "amplitude": amplitude,
        "forward_trots_vx": float(per_env[direction > 0, 0].mean()),
        "backward_trots_vx": float(per_env[direction < 0, 0].mean()),
        "turn_yaw_rate_correlation": float(np.corrcoef(turn, per_env[:, 2])[0, 1]),
        "speed_xy": float(np.linalg.norm(v[..., :2], axis=-1).mean()),
        "falls": falls,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--robot", default="go1")
    parser.add_argument("--amplitudes", type=float, nargs="+", default=[2.5])
    parser.add_argument("--hz", type=float, nargs=2, default=[1.5, 4.5])
    parser.add_argument("--num-envs", type=int, default=32)
    parser.add_argument("--steps", type=int, default=250)
    parser.add_argument("--settle", type=int, default=50, help="first steps dropped (the start from rest)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--commit", default="", help="commit the figures were taken at (recorded)")
    parser.add_argument("--out", type=Path)
    args = parser.parse_args()
    runs = [trot_prior(args.robot, a, tuple(args.hz), args.num_envs, args.steps, args.settle, args.seed, args.device) for a in args.amplitudes]
    for run in runs:
        print(json.dumps(run))
    if args.out:
        report = {"bench": "trot_prior", "device": args.device, "commit": args.commit, "robot": args.robot, "hz": args.hz,
                  "num_envs": args.num_envs, "steps": args.steps, "settle": args.settle, "runs": runs}
        args.out.write_text(json.dumps(report, indent=1))


if __name__ == "__main__":
    main()
