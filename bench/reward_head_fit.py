"""How fast the world model's reward head learns what the env pays, on fixed data: world-model updates only.

    python bench/reward_head_fit.py --robot go1 --collect 400 --updates 2000 \
        --variant new: --variant dt_scaled:reward_scale=1,arn.statistic=return --out bench/results/reward_head_fit_cpu.json

Collects ``--collect`` env steps of ``--num-envs`` envs of one robot with the untrained QWM actor (the
data every run starts from), then, for each ``--variant NAME:section.field=value,...`` (overrides of the
run's world-model config, as ``qwm train --set``), trains a fresh world model on batches of that fixed
replay and records, every ``--eval-every`` updates, the reward head's explained variance and the
critic-free model losses on ``--eval-batches`` fixed batches (rewards in each variant's own units: its
reward scale and ARN). Separates "the model cannot see the reward" from everything behaviour learning
adds (docs/notes.md, 2026-12-15).

``--collect-with CKPT`` collects with that checkpoint's deterministic policy instead (``qwm train --collect-with``),
e.g. one that falls. Each curve point also has the continuation head's accuracy on the probes' terminal steps (the
falls; ``cont_acc_terminal``, with their count ``terminal_steps``) and on the others (``cont_acc_live``): whether a
variant such as ``heads.cont_terminal_weight=10`` makes the model end imagined episodes where the robot fell
(docs/notes.md, 2026-12-23).
"""

from __future__ import annotations

import argparse
import json
import platform
import subprocess
import tempfile
import time
from pathlib import Path


def parse_variant(text: str) -> tuple[str, tuple[str, ...]]:
    """``"name:a.b=1,c=2"`` -> ``("name", ("a.b=1", "c=2"))``."""
    name, sep, rest = text.partition(":")
    if not sep or not name:
        raise SystemExit(f"error: --variant '{text}' is not NAME:key=value,... (NAME: for the run's defaults)")
    return name, tuple(item for item in rest.split(",") if item)


def fit(trainer, overrides: tuple[str, ...], updates: int, eval_every: int, eval_batches: int, seed: int) -> dict:
    """Train a fresh world model (the trainer's config with ``overrides``) on the trainer's replay."""
    import torch

    from qwm_newton.learning.world_model.agent import QWMAgent
    from qwm_newton.learning.world_model.config import apply_overrides
    from qwm_newton.learning.world_model.model import explained_variance

    torch.manual_seed(seed)
    config = apply_overrides(trainer.wm_config, overrides)
    agent = QWMAgent(config, device=trainer.device)
    rc = config.replay
    sampler = torch.Generator().manual_seed(seed + 1)
    probe_gen = torch.Generator().manual_seed(seed + 2)
    probes = [trainer.replay.sample(rc.batch_size, rc.seq_len, probe_gen) for _ in range(eval_batches)]
    curve = []
    t0 = time.perf_counter()
    for update in range(updates + 1):
        if update % eval_every == 0:
            preds, targets, continues, terminal = [], [], [], []
            with torch.no_grad():
                for probe in probes:  # scaled and normalised by ARN's current state, not updated here
                    batch, _ = agent.prepare_batch(probe, update_statistics=False)
                    post, _ = agent.world_model.observe(batch)
                    feat = agent.world_model.rssm.feature(post)
                    preds.append(agent.world_model.reward_head.mean(feat))
                    targets.append(agent.world_model.reward_target(batch))  # without the tracking terms if decoded
                    continues.append(agent.world_model.cont_head.prob(feat) > 0.5)
                    terminal.append(batch["is_terminal"].bool())
            ev = float(explained_variance(torch.cat(preds), torch.cat(targets)))
            said, ended = torch.cat(continues), torch.cat(terminal)
            point = {"update": update, "reward_ev": round(ev, 4), "terminal_steps": int(ended.sum()),
                     "cont_acc_terminal": round(float((~said[ended]).float().mean()), 4) if bool(ended.any()) else None,
                     "cont_acc_live": round(float(said[~ended].float().mean()), 4), "wall_s": round(time.perf_counter() - t0, 1)}
            curve.append(point)
        if update < updates:
            batch, _ = agent.prepare_batch(trainer.replay.sample(rc.batch_size, rc.seq_len, sampler))
            agent.update_world_model(batch)
    return {"overrides": list(overrides), "reward_scale": config.reward_scale, "curve": curve}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--robot", default="go1")
    parser.add_argument("--preset", default="smoke")
    parser.add_argument("--num-envs", type=int, default=16)
    parser.add_argument("--collect", type=int, default=400, help="collect steps (each of --num-envs envs)")
    parser.add_argument("--updates", type=int, default=2000)
    parser.add_argument("--eval-every", type=int, default=250)
    parser.add_argument("--eval-batches", type=int, default=8)
    parser.add_argument("--variant", action="append", default=[], help="NAME:section.field=value,... (repeatable)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--collect-with", default=None, help="collect with this checkpoint's policy (any algorithm)")
    parser.add_argument("--out", type=Path, default=None, help="write the result JSON here too")
    args = parser.parse_args()
    variants = [parse_variant(v) for v in (args.variant or ["defaults:"])]
    if min(args.collect, args.updates, args.eval_every, args.eval_batches, args.num_envs) < 1:
        parser.error("--collect, --updates, --eval-every, --eval-batches and --num-envs must be positive")

    from qwm_newton.learning.qwm_trainer import QWMTrainConfig, QWMTrainer

    cfg = QWMTrainConfig(preset=args.preset, num_envs=args.num_envs, steps=10**9, seed=args.seed, device=args.device,
                         collect_with=args.collect_with)
    with tempfile.TemporaryDirectory() as tmp:
        trainer = QWMTrainer((args.robot,), (), cfg, Path(tmp))
        t0 = time.perf_counter()
        for _ in range(args.collect):
            trainer.collect()
        collect_s = time.perf_counter() - t0
        results = {
            name: fit(trainer, overrides, args.updates, args.eval_every, args.eval_batches, args.seed)
            for name, overrides in variants
        }
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip()
    record = {
        "bench": "reward_head_fit",
        "device": args.device if args.device != "cpu" else f"CPU ({platform.processor() or platform.machine()})",
        "commit": commit,
        "robot": args.robot,
        "preset": args.preset,
        "env_steps": args.collect * args.num_envs,
        "collect_with": Path(args.collect_with).name if args.collect_with else None,
        "collect_s": round(collect_s, 1),
        "variants": results,
    }
    text = json.dumps(record, indent=1)
    if args.out is not None:
        args.out.write_text(text + "\n")
    print(text)


if __name__ == "__main__":
    main()
