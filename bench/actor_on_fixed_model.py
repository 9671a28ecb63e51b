"""Train a fresh actor-critic in a QWM checkpoint's frozen world model, on its own replay: the actor's optimisation
alone, without the model changing under it or new data.

    python bench/actor_on_fixed_model.py runs/go1/ckpt_20000.safetensors --updates 4000 \
        --teacher tests/fixtures/ppo_go1_walker.safetensors --set behavior.actor_gradient=dynamics --out actor.json

The checkpoint's world model and ARN are loaded and never updated; a new actor and critic (the checkpoint's
behaviour config, then ``--set`` overrides of the ``behavior`` section) train by imagination from the posterior
states of batches sampled from the checkpoint's replay. Every ``--every`` updates the actor is scored in the
model (``bench/imagined_returns.py``: its imagined reward per step from the teacher's states, beside zero
actions and the teacher acting on decoded observations), and at the end it is deployed (``qwm eval``'s
tracking fractions). If the actor reaches the teacher's imagined reward but not its tracking, the model is
exploited; if it stays at zero actions' reward while the teacher's is higher, the actor's optimisation fails
(docs/notes.md, 2026-12-15).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from imagined_returns import imagined_rewards  # noqa: E402  (bench/ is no package)


def _fresh_agent(ckpt, overrides: tuple[str, ...], device: str = "cpu"):
    from qwm_newton.learning.world_model.agent import QWMAgent
    from qwm_newton.learning.world_model.config import WorldModelConfig, apply_overrides

    if any(not item.startswith("behavior.") for item in overrides):
        print("error: --set takes behavior.* settings only (the world model is frozen)", file=sys.stderr)
        raise SystemExit(2)
    config = apply_overrides(WorldModelConfig.from_dict(ckpt.config["world_model"]), overrides)
    agent = QWMAgent(config, device=device)
    saved = {k: v.to(device) for k, v in ckpt.state["agent"].items()}
    for prefix, module in (("world_model", agent.world_model), ("reward_normalizer", agent.reward_normalizer)):
        if module is not None:
            module.load_state_dict({k[len(prefix) + 1 :]: v for k, v in saved.items() if k.startswith(prefix + ".")})
    agent.world_model.requires_grad_(False)
    return agent


REWARDS = ("head", "decoded_tracking")
"""What the imagined rewards are (``--reward``): the reward head's (the method's), or the robot's two tracking terms
computed from the decoded observations (:func:`decoded_tracking_rewards`)."""


def decoded_tracking_rewards(robot: str, reward_scale: float, divisor: float, device: str = "cpu"):
    """A stand-in for :func:`qwm_newton.learning.world_model.behavior.imagined_rewards`: r_t = the robot's linear-
    and yaw-velocity tracking terms (:class:`~qwm_newton.learning.world_model.tracking.TrackingTerms`, the env's own)
    of the decoded observation of s_{t+1} against the command carried in the state, in the model's units (x reward
    scale / ARN divisor), minus the same disagreement penalty; every other reward term is left out. The leggedrobotics
    Robotic World Model computes its rewards from predicted states this way. The controlled experiment: with the
    reward head out of the loop, does an actor exploit the dynamics too, or do the decoded states only track when the
    simulator's do (docs/notes.md, 2026-12-18)?"""
    import torch

    from qwm_newton.learning.world_model import behavior
    from qwm_newton.learning.world_model.tracking import TrackingTerms
    from qwm_newton.sim.scene import SceneConfig

    terms, dt = TrackingTerms.of((robot,), device), SceneConfig().control_dt

    def rewards(world_model, feat, actions, penalty):
        cfg = world_model.config
        if cfg.command_channels is None:
            raise SystemExit("error: --reward decoded_tracking needs a model with the command as an input")
        after = feat[1:]
        decoded, command = world_model.decoder.predict(after), after[..., -cfg.command_dim :]
        index = torch.zeros(after.shape[-2], dtype=torch.long, device=after.device)
        tracking = terms.reward(decoded, index, dt, command) * reward_scale / divisor
        return behavior.charge_disagreement(world_model, tracking, feat, actions, penalty)

    return rewards


def train_actor(
    checkpoint: str, teacher: str, robot: str, updates: int, every: int, overrides: tuple[str, ...], seed: int,
    eval_envs: int, out_dir: Path, device: str = "cpu", batch_size: int | None = None, seconds: float | None = None,
    score: bool = True, deploy: bool = True, reward: str = "head",
) -> dict:
    import dataclasses

    import torch

    from qwm_newton.learning.checkpoint import load_checkpoint, save_checkpoint
    from qwm_newton.learning.replay import SequenceReplay
    from qwm_newton.learning.world_model import behavior

    if reward not in REWARDS:
        raise SystemExit(f"error: --reward must be one of {', '.join(REWARDS)}, not {reward!r}")
    torch.manual_seed(seed)
    ckpt = load_checkpoint(checkpoint)
    agent = _fresh_agent(ckpt, overrides, device)
    head_rewards = behavior.imagined_rewards
    if reward == "decoded_tracking":
        if robot not in ckpt.cohort:
            raise SystemExit(f"error: --reward decoded_tracking needs a robot of the checkpoint's cohort ({', '.join(ckpt.cohort)})")
        index = torch.tensor([list(ckpt.cohort).index(robot)], device=device)
        normalizer = agent.reward_normalizer
        divisor = float(normalizer.divisor(index)[0]) if normalizer is not None else 1.0
        behavior.imagined_rewards = decoded_tracking_rewards(robot, agent.config.reward_scale, divisor, device)
    saved = ckpt.state["replay"]
    replay = SequenceReplay(int(saved["count"].shape[0]), int(saved["data.obs"].shape[1]))
    replay.load_state_dict(saved)
    rc = agent.config.replay
    sequences = rc.batch_size if batch_size is None else batch_size
    generator = torch.Generator().manual_seed(seed)

    def snapshot(tag: str) -> Path:
        path = out_dir / f"actor_{tag}.safetensors"
        config = {**ckpt.config, "world_model": agent.config.to_dict()}
        state = {k: v.detach().cpu() for k, v in agent.state_dict().items()}
        save_checkpoint(path, dataclasses.replace(ckpt, config=config, state={"agent": state}))
        return path

    try:
        rows, t0 = [], time.perf_counter()
        for update in range(1, updates + 1):
            out_of_time = seconds is not None and time.perf_counter() - t0 > seconds
            batch, _ = agent.prepare_batch(replay.sample(sequences, rc.seq_len, generator), update_statistics=False)
            with torch.no_grad():
                post, _ = agent.world_model.observe(batch)
            metrics = agent.update_behavior(batch, {k: v.detach() for k, v in post.items()})
            if update % agent.config.behavior.slow_critic_every == 0:
                agent.actor_critic.update_slow_critic()
            if update % every == 0 or update == updates or out_of_time:
                scored = (imagined_rewards(str(snapshot("last")), teacher, robot, 16, 64, agent.config.behavior.horizon, seed) if score
                          else {"imagined_reward_per_step": None, "walker_real_reward_per_step": None})
                row = {
                    "updates": update,
                    "wall_s": round(time.perf_counter() - t0),
                    "imagined_reward_per_step": scored["imagined_reward_per_step"],
                    "teacher_real_reward_per_step": scored["walker_real_reward_per_step"],
                    **{k.split("/")[-1]: round(metrics[k], 4) for k in ("behavior/actor_std", "behavior/value_ev", "behavior/imag_return",
                                                                           "behavior/imag_reward", "behavior/imag_disagreement")
                       if k in metrics},
                }
                rows.append(row)
                print(json.dumps(row), flush=True)
            if out_of_time:
                break
    finally:  # the method's rewards again (the caller's process goes on)
        behavior.imagined_rewards = head_rewards
    last = snapshot("last")
    deployed = None
    if deploy:  # the simulator (Warp, Newton) is needed from here on only
        from qwm_newton.eval.evaluate import evaluate

        reports, _ = evaluate(str(last), robots=(robot,), num_envs=eval_envs, steps=1000, device=device, progress=False)
        deployed = {r.robot: {"tracking_lin_vel": round(r.tracking_lin_vel, 4), "tracking_yaw": round(r.tracking_yaw, 4),
                              "fall_rate": r.fall_rate} for r in reports}
    return {"checkpoint": checkpoint, "overrides": list(overrides), "reward": reward, "updates": update, "batch_size": sequences,
            "device": device, "curve": rows, "deployed": deployed}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("checkpoint")
    parser.add_argument("--teacher", required=True, help="the walking policy's checkpoint (any algorithm)")
    parser.add_argument("--robot", default="go1")
    parser.add_argument("--updates", type=int, default=2000)
    parser.add_argument("--every", type=int, default=500)
    parser.add_argument("--set", dest="overrides", action="append", default=[], help="behavior.field=value (repeatable)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--eval-envs", type=int, default=16)
    parser.add_argument("--device", default="cpu", help="where the actor trains and is evaluated (cpu, cuda:0)")
    parser.add_argument("--batch-size", type=int, default=None, help="sequences per update (default: the checkpoint's)")
    parser.add_argument("--seconds", type=float, default=None, help="stop training after this much wall time, then score")
    parser.add_argument("--no-score", dest="score", action="store_false",
                        help="skip the imagined-reward scoring (it simulates the teacher on the CPU)")
    parser.add_argument("--no-deploy", dest="deploy", action="store_false",
                        help="skip the closing `qwm eval` (train on a machine without the simulator; evaluate the kept actor later)")
    parser.add_argument("--reward", choices=REWARDS, default="head",
                        help="the imagined rewards: the reward head's, or the tracking terms of the decoded states")
    parser.add_argument("--out", type=Path, default=None)
    parser.add_argument("--keep-dir", type=Path, default=None,
                        help="keep the trained actor's checkpoint here (actor_last.safetensors) for bench/action_response.py")
    args = parser.parse_args()
    if min(args.updates, args.every, args.eval_envs) < 1:
        parser.error("--updates, --every and --eval-envs must be positive")
    with tempfile.TemporaryDirectory() as tmp:
        keep = args.keep_dir if args.keep_dir is not None else Path(tmp)
        keep.mkdir(parents=True, exist_ok=True)
        result = train_actor(args.checkpoint, args.teacher, args.robot, args.updates, args.every, tuple(args.overrides),
                             args.seed, args.eval_envs, keep, args.device, args.batch_size, args.seconds,
                             args.score, args.deploy, args.reward)
    text = json.dumps(result, indent=1)
    if args.out is not None:
        args.out.write_text(text + "\n")
    print(text)


if __name__ == "__main__":
    main()
