"""One rank of the multi-process CPU tests (tests/learning/test_distributed.py); run by torch.distributed.run.

``python -m torch.distributed.run --standalone --nproc-per-node 2 tests/learning/dist_worker.py SPEC.json``:
SPEC holds a list of jobs; each rank writes ``<report>.rank<r>.json`` per job with a digest of its
parameters, so the test can compare the ranks. Not collected by pytest (no ``test_`` prefix).
"""

from __future__ import annotations

import hashlib
import json
import sys
from pathlib import Path

import torch


def digest(tensors) -> str:
    h = hashlib.sha256()
    for t in tensors:
        h.update(t.detach().cpu().contiguous().float().numpy().tobytes())
    return h.hexdigest()


WRITES: list[str] = []
"""Checkpoint paths this process wrote (save_checkpoint is wrapped in main)."""


def _count_writes() -> None:
    import qwm_newton.learning.ppo.trainer as ppo_trainer
    import qwm_newton.learning.qwm_trainer as qwm_trainer

    for module in (ppo_trainer, qwm_trainer):
        original = module.save_checkpoint

        def wrapped(path, ckpt, _original=original):
            WRITES.append(str(path))
            return _original(path, ckpt)

        module.save_checkpoint = wrapped


def run_qwm(job: dict, ctx) -> dict:
    from qwm_newton.learning.qwm_trainer import QWMTrainConfig, build_qwm_trainer, run_qwm

    cfg = QWMTrainConfig(**job["cfg"])
    trainer = build_qwm_trainer(tuple(job["cohort"]), (), cfg, Path(job["out"]), resume=job.get("resume", False), dist=ctx)
    restored = digest(trainer.agent.world_model.parameters())
    path = run_qwm(trainer, progress=False)
    agent = trainer.agent
    params = [*agent.world_model.parameters(), *agent.actor_critic.parameters()]
    return {
        "restored_world_model": restored,
        "params": digest(params),
        "optimizer": digest([v for k, v in agent.state_dict().items() if k.startswith("optimizer.")]),
        "arn_scale": agent.reward_normalizer.scale.tolist() if agent.reward_normalizer is not None else None,
        "updates": trainer.updates,
        "env_steps": trainer.env_steps,
        "local_envs": trainer.local_envs,
        "robot_index": trainer.env.robot_index.tolist(),
        "replay_count": trainer.replay.count.tolist(),
        "replay_restored": trainer.replay_restored,
        "replay_obs": digest([trainer.replay.data["obs"]]),
        "path": str(path),
    }


def run_ppo(job: dict, ctx) -> dict:
    from qwm_newton.learning.ppo import PRESETS, train_ppo_trainer

    trainer, path = train_ppo_trainer(job["algo"], tuple(job["cohort"]), num_envs=job["num_envs"], steps=job["steps"],
                                      seed=job["seed"], out=Path(job["out"]), resume=job.get("resume", False),
                                      config=PRESETS["tiny"], dist=ctx, progress=False)
    return {
        "params": digest([*trainer.alg.actor.parameters(), *trainer.alg.critic.parameters()]),
        "learning_rate": trainer.alg.learning_rate,
        "env_steps": trainer.env_steps,
        "iterations": trainer.iterations,
        "local_envs": int(trainer.env.num_envs),
        "path": str(path),
    }


def main() -> None:
    from qwm_newton.learning.distributed import distributed

    spec = json.loads(Path(sys.argv[1]).read_text())
    torch.set_num_threads(1)
    _count_writes()
    with distributed("cpu") as ctx:
        for job in spec["jobs"]:
            WRITES.clear()
            report = (run_qwm if job["kind"] == "qwm" else run_ppo)(job, ctx)
            report.update(rank=ctx.rank, world_size=ctx.world_size, checkpoint_writes=list(WRITES))
            Path(f"{job['report']}.rank{ctx.rank}.json").write_text(json.dumps(report))


if __name__ == "__main__":
    main()
