"""How a policy moves its legs: the temporal and inter-leg structure of its actions in the simulator.

    python bench/gait_statistics.py tests/fixtures/ppo_go1_walker.safetensors --robot go1 --out gait.json

Runs the checkpoint's deterministic policy (any algorithm) on ``--num-envs`` envs for ``--steps`` control steps,
drops the first ``--settle`` steps, and reports per joint (canonical order, :data:`~qwm_newton.robots.template.JOINT_NAMES`)
the std over time of the actions (mean over envs); the dominant frequency of the hip-flexion and knee actions (the
peak of their mean amplitude spectrum, Hz); and the correlation over time of each leg's hip-flexion and knee
actions with the front-left leg's (a trot: the diagonal RR positive, FR and RL negative). It is what
:class:`~qwm_newton.learning.exploration.TrotNoise`'s cadence range and amplitudes are set against
(docs/notes.md, 2026-12-22): independent draws at the 50 Hz control rate have a flat spectrum and no inter-leg
correlation, a gait has a peak of a few Hz and a diagonal pattern.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np


def gait_statistics(checkpoint: str, robot: str, num_envs: int, steps: int, settle: int, seed: int, device: str) -> dict:
    """The statistics of the module docstring, as a JSON-ready dict."""
    import torch

    from qwm_newton.eval.evaluate import evaluation_env, load_policy
    from qwm_newton.robots.template import JOINT_NAMES, LEG_NAMES

    policy, ckpt = load_policy(checkpoint, device=device)
    env, _ = evaluation_env(ckpt, (robot,), num_envs, seed, device, True)  # mu normalised by the policy's training cohort
    obs = env.get_observations()
    actions, falls = [], 0
    with torch.no_grad():
        for t in range(steps):
            action = policy(obs, env.is_first.clone())
            obs, _, dones, extras = env.step(action)
            falls += int(extras["terminated"].sum())
            if t >= settle:
                actions.append(action.float().cpu().numpy())
    a = np.asarray(actions)  # [T, N, 12]
    centred = a - a.mean(0, keepdims=True)
    spectrum = np.abs(np.fft.rfft(centred, axis=0)).mean(1)  # [F, 12]
    freqs = np.fft.rfftfreq(a.shape[0], d=env.control_dt)

    def peak(j: int) -> float:
        return float(freqs[1 + int(np.argmax(spectrum[1:, j]))])

    def corr(i: int, j: int) -> float:
        return float(np.mean([np.corrcoef(a[:, n, i], a[:, n, j])[0, 1] for n in range(a.shape[1])]))

    kinds = {"hip_flexion": 1, "knee": 2}
    return {
        "checkpoint": str(checkpoint),
        "robot": robot,
        "device": device,
        "num_envs": num_envs,
        "steps": steps,
        "settle": settle,
        "falls": falls,
        "action_std": {name: float(s) for name, s in zip(JOINT_NAMES, a.std(0).mean(0), strict=True)},
        "peak_hz": {kind: float(np.mean([peak(3 * leg + k) for leg in range(4)])) for kind, k in kinds.items()},
        "correlation_with_FL": {kind: {leg: corr(k, 3 * i + k) for i, leg in enumerate(LEG_NAMES)} for kind, k in kinds.items()},
        "FL_hip_knee_correlation": corr(1, 2),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("checkpoint")
    parser.add_argument("--robot", default="go1")
    parser.add_argument("--num-envs", type=int, default=8)
    parser.add_argument("--steps", type=int, default=300)
    parser.add_argument("--settle", type=int, default=100, help="first steps dropped (the start from rest)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--commit", default="", help="commit the figures were taken at (recorded)")
    parser.add_argument("--out", type=Path)
    args = parser.parse_args()
    stats = gait_statistics(args.checkpoint, args.robot, args.num_envs, args.steps, args.settle, args.seed, args.device)
    report = {"bench": "gait_statistics", "commit": args.commit, **stats}
    print(json.dumps({k: report[k] for k in ("peak_hz", "correlation_with_FL", "FL_hip_knee_correlation", "falls")}, indent=1))
    print("action std:", {k: round(v, 2) for k, v in report["action_std"].items()})
    if args.out:
        args.out.write_text(json.dumps(report, indent=1))


if __name__ == "__main__":
    main()
