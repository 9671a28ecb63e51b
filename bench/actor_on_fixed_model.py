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
(docs/notes.md, 2026-12-15). ``--set behavior.reward_source=decoded_tracking_only`` trains on the tracking terms of
the decoded states instead of the reward head (docs/notes.md, 2026-12-18); ``decoded_tracking`` needs a checkpoint
whose reward head was fitted without them (trained with that source).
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
    from qwm_newton.errors import QwmInputError

    saved_config = WorldModelConfig.from_dict(ckpt.config["world_model"])
    try:
        config = apply_overrides(saved_config, overrides)
    except QwmInputError as exc:  # an unknown key or a bad value: one line, exit code 2
        print(f"error: {exc}", file=sys.stderr)
        raise SystemExit(2) from None
    source, fitted = config.behavior.reward_source, saved_config.behavior.reward_source
    if source == "decoded_tracking" and fitted == "head":  # the head would count the tracking terms twice
        print("error: behavior.reward_source=decoded_tracking needs a reward head fitted without the tracking terms; this "
              "checkpoint's predicts the whole reward (use decoded_tracking_only)", file=sys.stderr)
        raise SystemExit(2)
    tracking = None
    if source != "head":  # the tracking terms of the checkpoint's cohort (the reward tables import Warp)
        from qwm_newton.learning.world_model.tracking import TrackingTerms
        from qwm_newton.sim.scene import SceneConfig

        tracking = TrackingTerms.of(tuple(ckpt.cohort), SceneConfig().control_dt)
    agent = QWMAgent(config, device=device, tracking=tracking)
    saved = {k: v.to(device) for k, v in ckpt.state["agent"].items()}
    for prefix, module in (("world_model", agent.world_model), ("reward_normalizer", agent.reward_normalizer)):
        if module is not None:
            module.load_state_dict({k[len(prefix) + 1 :]: v for k, v in saved.items() if k.startswith(prefix + ".")})
    agent.world_model.requires_grad_(False)
    return agent


def train_actor(
    checkpoint: str, teacher: str, robot: str, updates: int, every: int, overrides: tuple[str, ...], seed: int,
    eval_envs: int, out_dir: Path, device: str = "cpu", batch_size: int | None = None, seconds: float | None = None,
    score: bool = True, deploy: bool = True,
) -> dict:
    import dataclasses

    import torch

    from qwm_newton.learning.checkpoint import load_checkpoint, save_checkpoint
    from qwm_newton.learning.replay import SequenceReplay

    torch.manual_seed(seed)
    ckpt = load_checkpoint(checkpoint)
    agent = _fresh_agent(ckpt, overrides, device)
    saved = ckpt.state["replay"]
    replay = SequenceReplay(int(saved["count"].shape[0]), int(saved["data.obs"].shape[1]), gait_phase="data.gait_phase" in saved)
    replay.load_state_dict(saved)
    rc = agent.config.replay
    sequences = rc.batch_size if batch_size is None else batch_size
    generator = torch.Generator().manual_seed(seed)
    shapes = None
    if agent.actor_critic.gait is not None:  # each replayed robot's gait shape, as the trainer adds it (its env's order)
        from qwm_newton.sim.env import resolve_stage
        from qwm_newton.sim.scene import control_gains, load_robot

        shapes = torch.stack([torch.as_tensor(control_gains(load_robot(resolve_stage(r))).gait_shape) for r in ckpt.cohort])

    def snapshot(tag: str) -> Path:
        path = out_dir / f"actor_{tag}.safetensors"
        config = {**ckpt.config, "world_model": agent.config.to_dict()}
        state = {k: v.detach().cpu() for k, v in agent.state_dict().items()}
        save_checkpoint(path, dataclasses.replace(ckpt, config=config, state={"agent": state}))
        return path

    rows, t0 = [], time.perf_counter()
    for update in range(1, updates + 1):
        out_of_time = seconds is not None and time.perf_counter() - t0 > seconds
        batch = replay.sample(sequences, rc.seq_len, generator)
        if shapes is not None:
            batch["gait_shape"] = shapes[batch["robot_index"].long()]
        batch, _ = agent.prepare_batch(batch, update_statistics=False)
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
    last = snapshot("last")
    deployed = None
    if deploy:  # the simulator (Warp, Newton) is needed from here on only
        from qwm_newton.eval.evaluate import evaluate

        reports, _ = evaluate(str(last), robots=(robot,), num_envs=eval_envs, steps=1000, device=device, progress=False)
        deployed = {r.robot: {"tracking_lin_vel": round(r.tracking_lin_vel, 4), "tracking_yaw": round(r.tracking_yaw, 4),
                              "fall_rate": r.fall_rate} for r in reports}
    return {"checkpoint": checkpoint, "overrides": list(overrides), "reward_source": agent.config.behavior.reward_source,
            "updates": update, "batch_size": sequences, "device": device, "curve": rows, "deployed": deployed}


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
                             args.score, args.deploy)
    text = json.dumps(result, indent=1)
    if args.out is not None:
        args.out.write_text(text + "\n")
    print(text)


if __name__ == "__main__":
    main()
