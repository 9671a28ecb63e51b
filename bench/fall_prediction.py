"""Whether a QWM world model knows its policy's falls: its continuation head on the states where the robot really fell.

    python bench/fall_prediction.py runs/cohort/ckpt_54016.safetensors --robot b2 --out falls.json

``--num-envs`` envs of the robot run the checkpoint's deterministic policy for ``--steps`` control steps in its
evaluation env (no observation noise), with the velocity commands the env draws. The model filters every env's
observations as the policy does; after each step it also filters the observation the step ended on (for an env that
fell, the fallen observation the env reports before its reset, ``extras["final_observation"]``), and reads its
continuation head's p(continue) there. Reported: the falls, the mean p(continue) on the fallen observations and on
the others, the share of falls it marks terminal (p < 0.5, the mode imagination uses), and the share of other steps
it marks terminal.

An actor trained in imagination is penalised for a fall only if the model ends the imagined episode there: a model
that gives fallen states p(continue) ~1 lets its actor fall for free (the cohort's B2, docs/notes.md, 2026-12-23).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def fall_prediction(checkpoint, robot: str, num_envs: int, steps: int, seed: int, device: str = "cpu",
                    effort_scale: float = 1.0) -> dict:
    """The statistics of the module docstring, JSON-ready; ``effort_scale`` multiplies the realised torques (the env's
    ``effort_scale``: below 1 a weakened robot, at 0 one that collapses)."""
    import torch

    from qwm_newton.errors import QwmInputError
    from qwm_newton.eval.evaluate import evaluation_env, load_policy

    policy, ckpt = load_policy(checkpoint, device)
    agent = getattr(policy, "agent", None)
    if agent is None:
        raise QwmInputError("not a QWM checkpoint: only a world model has a continuation head", path=str(checkpoint))
    wm = agent.world_model
    env, _ = evaluation_env(ckpt, (robot,), num_envs, seed, device, False)
    env.effort_scale.fill_(effort_scale)
    obs = env.get_observations()
    fallen, live = [], []
    with torch.inference_mode():
        for _ in range(steps):
            action = policy(obs, env.is_first.clone())
            obs, _, _, extras = env.step(action)
            ended = extras["terminated"]
            seen = obs["policy"].clone()
            if bool(ended.any()):
                seen[ended] = extras["final_observation"][ended]
            state = policy.state
            mu = obs["morphology"].float() if wm.uses_mu else None
            embed = wm.encoder(seen.float(), mu if wm.encoder.use_mu else None)
            latent = {key: state[key] for key in ("deter", "stoch", "logits")}
            post, _ = wm.rssm.obs_step(latent, state["action"], embed, mu if wm.rssm.use_mu else None,
                                       torch.zeros_like(ended), sample=False, command=wm.command(seen.float()))
            p = wm.cont_head.prob(wm.rssm.feature(post)).float().cpu()
            fallen.append(p[ended.cpu()])
            live.append(p[~ended.cpu()])
    fallen_p, live_p = torch.cat(fallen), torch.cat(live)
    return {
        "robot": robot, "num_envs": num_envs, "steps": steps, "effort_scale": effort_scale, "falls": int(fallen_p.numel()),
        "p_continue_fallen": float(fallen_p.mean()) if fallen_p.numel() else None,
        "p_continue_other": float(live_p.mean()),
        "falls_marked_terminal": float((fallen_p < 0.5).float().mean()) if fallen_p.numel() else None,
        "other_marked_terminal": float((live_p < 0.5).float().mean()),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("checkpoint", help="a QWM checkpoint (or its agent copy, bench/agent_checkpoint.py)")
    parser.add_argument("--robot", default="go1")
    parser.add_argument("--num-envs", type=int, default=8)
    parser.add_argument("--steps", type=int, default=300)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--effort-scale", type=float, default=1.0, help="realised torque factor (0: the robot collapses)")
    parser.add_argument("--commit", default="", help="commit the figures were taken at (recorded)")
    parser.add_argument("--what", default="", help="one line: which run the checkpoint is of (recorded)")
    parser.add_argument("--out", type=Path)
    args = parser.parse_args()
    from qwm_newton.errors import QwmInputError

    try:
        row = fall_prediction(args.checkpoint, args.robot, args.num_envs, args.steps, args.seed, args.device, args.effort_scale)
    except QwmInputError as exc:  # a missing file, a foreign or non-QWM checkpoint, an unknown robot
        parser.exit(2, f"error: {exc}\n")
    print(json.dumps(row))
    if args.out:
        report = {"bench": "fall_prediction", "device": args.device, "commit": args.commit, "what": args.what,
                  "checkpoint": Path(args.checkpoint).name, **row}
        args.out.write_text(json.dumps(report, indent=1))


if __name__ == "__main__":
    main()
