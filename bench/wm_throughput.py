"""Benchmark: world-model gradient steps/s and env steps/s of a full QWM training iteration.

    python bench/wm_throughput.py --preset paper --num-envs 2048 --device cuda:0 --out bench/wm.json

Reports (1) the env steps/s of full iterations (collect one step for all envs + the train-ratio
updates) with the preset's settings, and (2) ``QWMAgent.train_step`` calls/s on replayed batches in
fp32 and under bf16 autocast, each without and with ``torch.compile``d RSSM steps
(``QWMAgent.compile_rssm``), then with the whole world-model loss compiled
(``QWMAgent.compile_world_model``, plain and with CUDA graphs) and with the whole update compiled
(``QWMAgent.compile``: world-model loss, imagination, actor-critic losses; ``qwm train --compile``),
with the warm-up (compile) time of each, and on CUDA (3) the device syncs one update of each
variant makes (:func:`host_syncs`).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path


def main() -> None:
    import torch

    from qwm_newton.learning.qwm_trainer import QWMTrainConfig, QWMTrainer
    from qwm_newton.robots.cohort import ROBOT_IDS

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="paper")
    parser.add_argument("--num-envs", type=int, default=2048)
    parser.add_argument("--train-ratio", type=float, default=0.5)
    parser.add_argument("--batch-size", type=int, default=None, help="sequences per update (default: the preset's)")
    parser.add_argument("--set", dest="overrides", action="append", default=[],
                        help="section.field=value of the world-model config, as `qwm train --set` (repeatable)")
    parser.add_argument("--updates", type=int, default=30)
    parser.add_argument("--iterations", type=int, default=30)
    parser.add_argument("--device", default="cuda:0")
    parser.add_argument("--out", type=Path, default=Path("bench/wm_throughput.json"))
    parser.add_argument("--variants", default=None,
                        help="comma list of the train_step variants to time: eager, bf16, compiled, bf16_compiled, wm_compiled, "
                             "wm_compiled_cudagraphs, update_compiled, update_compiled_cudagraphs, timed in the order given (default: all, in that order)")
    parser.add_argument("--synthetic-replay", action="store_true",
                        help="time train_step only, on a replay of random steps: no simulator, so no Warp kernel "
                        "compilation on a fresh machine (the full-iteration figure is then not measured)")
    args = parser.parse_args()
    from qwm_newton.errors import QwmInputError
    from qwm_newton.learning.world_model.config import apply_overrides, preset

    try:  # a bad --set is a one-line error (exit 2) before anything is built
        apply_overrides(preset(args.preset), tuple(args.overrides))
    except QwmInputError as exc:
        parser.error(str(exc))

    def sync():
        if args.device.startswith("cuda"):
            torch.cuda.synchronize()

    cohort = tuple(r for r in ROBOT_IDS if r != "anymal_d")
    cfg = QWMTrainConfig(preset=args.preset, num_envs=args.num_envs, steps=10**12, device=args.device, train_ratio=args.train_ratio,
                         batch_size=args.batch_size, overrides=tuple(args.overrides))
    device_name = torch.cuda.get_device_name() if args.device.startswith("cuda") else "CPU"
    if args.synthetic_replay:
        agent, replay, wm_config = _synthetic(cfg, cohort)
        generator = torch.Generator(device="cpu").manual_seed(0)
        rc = wm_config.replay
        results = {"device": device_name, "preset": args.preset, "num_envs": args.num_envs, "synthetic_replay": True,
                   "batch": [rc.batch_size, rc.seq_len]}
    else:
        trainer = QWMTrainer(cohort, ("anymal_d",), cfg, Path("/tmp/qwm_bench"))
        agent, replay, generator, rc = trainer.agent, trainer.replay, trainer.generator, trainer.wm_config.replay
        for _ in range(rc.seq_len + 2):
            trainer.collect()
        results = {"device": device_name, "preset": args.preset, "num_envs": args.num_envs, "train_ratio": args.train_ratio,
                   "batch": [rc.batch_size, rc.seq_len]}
        # full iterations first, with the preset's own settings
        trainer._update_credit = 0.0
        sync()
        t0, steps0 = time.perf_counter(), trainer.env_steps
        for _ in range(args.iterations):
            trainer.collect()
            trainer.update()
        sync()
        results["iteration_env_steps_per_s"] = round((trainer.env_steps - steps0) / (time.perf_counter() - t0), 1)
        results["updates_per_iteration"] = args.num_envs * args.train_ratio / (rc.batch_size * rc.seq_len)
    if args.overrides:
        results["overrides"] = list(args.overrides)
    print(json.dumps(results), flush=True)
    base_optim = agent.config.optim

    eager = agent.uncompile
    variants = [  # (name, bf16, set-up); quick ones first: each result is printed as soon as it exists
        ("", False, eager),
        ("_bf16", True, eager),
        ("_compiled", False, lambda: (eager(), agent.compile_rssm())),
        ("_bf16_compiled", True, lambda: (eager(), agent.compile_rssm())),
        ("_wm_compiled", False, lambda: (eager(), agent.compile_world_model())),
        ("_wm_compiled_cudagraphs", False, lambda: (eager(), agent.compile_world_model(mode="reduce-overhead"))),
        ("_update_compiled", False, lambda: (eager(), agent.compile("default"))),
        ("_update_compiled_cudagraphs", False, lambda: (eager(), agent.compile("reduce-overhead"))),
    ]
    by_name = {suffix.lstrip("_") or "eager": (suffix, bf16, setup) for suffix, bf16, setup in variants}
    chosen = list(by_name) if args.variants is None else [v.strip() for v in args.variants.split(",")]
    if not set(chosen) <= set(by_name):
        parser.error(f"unknown variant(s) {sorted(set(chosen) - set(by_name))}; known: {sorted(by_name)}")
    for suffix, bf16, setup in (by_name[name] for name in chosen):  # in the order given
        agent.config = dataclasses.replace(agent.config, optim=dataclasses.replace(base_optim, bf16_autocast=bf16))
        try:
            setup()
            sync()
            t0 = time.perf_counter()
            for _ in range(2):  # warm-up (and compilation)
                agent.train_step(replay.sample(rc.batch_size, rc.seq_len, generator))
            sync()
            results[f"warmup_s{suffix}"] = round(time.perf_counter() - t0, 1)
            t0 = time.perf_counter()
            for _ in range(args.updates):
                agent.train_step(replay.sample(rc.batch_size, rc.seq_len, generator))
            sync()
            results[f"grad_steps_per_s{suffix}"] = round(args.updates / (time.perf_counter() - t0), 2)
            if args.device.startswith("cuda"):  # the sync count needs CUDA's sync debug mode
                batch = replay.sample(rc.batch_size, rc.seq_len, generator)
                results[f"host_syncs_per_update{suffix}"] = host_syncs(lambda: agent.train_step(batch))
        except Exception as exc:  # a variant that fails (a compile error) is recorded; the others still run
            first_line = (str(exc).splitlines() or [""])[0]
            results[f"error{suffix}"] = f"{type(exc).__name__}: {first_line[:300]}"
        print(json.dumps(results), flush=True)
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(results, indent=2))
    print(json.dumps(results, indent=2))


def host_syncs(step) -> int:
    """Device synchronisations during one call of ``step``, as torch's CUDA sync debug mode reports
    them (one warning each: ``.item()``, ``.cpu()``, ``torch.multinomial``'s input check, ...)."""
    import warnings

    import torch

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        torch.cuda.set_sync_debug_mode("warn")
        try:
            step()
        finally:
            torch.cuda.set_sync_debug_mode("default")
    return sum("synchronizing" in str(w.message) for w in caught)


def _synthetic(cfg, cohort):
    """The trainer's agent and replay without a simulator: ``seq_len + 2`` random steps per env (a
    fixed random mu and robot per env, rewards and their tracking parts of the env's dt-scaled size), with the
    cohort's tracking terms (the reward tables import no Warp). The update's cost does not depend on the values,
    only on the shapes."""
    import math

    import torch

    from qwm_newton.learning.qwm_trainer import ACTION_CLIP, world_model_config
    from qwm_newton.learning.replay import SequenceReplay
    from qwm_newton.learning.world_model.agent import QWMAgent
    from qwm_newton.learning.world_model.tracking import TrackingTerms
    from qwm_newton.sim.scene import SceneConfig

    control_dt = SceneConfig().control_dt  # the env's (HeteroLocomotionEnv.control_dt)
    wm_config = world_model_config(cfg, len(cohort), control_dt)
    agent = QWMAgent(wm_config, device=cfg.device, tracking=TrackingTerms.of(tuple(cohort), control_dt))
    n, device = cfg.num_envs, cfg.device
    gait = wm_config.gait.enabled  # the trot preset's policy: each step keeps its gait phase, as the trainer's replay does
    replay = SequenceReplay(n, wm_config.replay.capacity_per_env, device=device, gait_phase=gait)
    mu = torch.randn(n, wm_config.mu_dim, device=device)
    robot = torch.randint(0, len(cohort), (n,), device=device)
    false = torch.zeros(n, dtype=torch.bool, device=device)
    for step in range(wm_config.replay.seq_len + 2):
        replay.add({
            "obs": torch.randn(n, wm_config.obs_dim, device=device),
            "action": (torch.rand(n, wm_config.action_dim, device=device) * 2 - 1) * ACTION_CLIP,
            "reward": control_dt * torch.randn(n, device=device),
            "tracking_reward": control_dt * torch.rand(n, device=device),
            "is_first": false | (step == 0),
            "is_terminal": false,
            "is_last": false,
            "robot_index": robot,
            "mu": mu,
            **({"gait_phase": 2 * math.pi * torch.rand(n, device=device)} if gait else {}),
        })
    return agent, replay, wm_config


if __name__ == "__main__":
    main()
