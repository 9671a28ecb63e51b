"""Data-parallel training on the CPU: two gloo processes (torch.distributed.run) end with identical parameters.

The multi-process tests start ``tests/learning/dist_worker.py`` under ``python -m torch.distributed.run
--standalone --nproc-per-node 2`` (or ``qwm train --gpus 2 --device cpu``, which re-launches itself the
same way); every rank reports digests of its parameters. No GPU is involved: NCCL and several CUDA
devices are not exercised here.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
import torch
from qwm_cli import invoke_qwm

from qwm_newton.errors import QwmInputError
from qwm_newton.learning.checkpoint import load_checkpoint
from qwm_newton.learning.distributed import DistributedContext, shard_assignment, shard_envs, shard_range
from qwm_newton.sim.scene import assign_robots

COHORT = ("go1", "spot")
WORKER = Path(__file__).with_name("dist_worker.py")
QWM_CFG = {"preset": "debug", "num_envs": 8, "steps": 96, "seed": 1, "train_ratio": 32.0, "log_every": 2}


# ---------------------------------------------------------------------------- in-process


def test_shard_range_splits_the_total_contiguously():
    for total, world in ((8, 2), (10, 4), (4096, 8), (7, 3)):
        ranges = [shard_range(total, world, r) for r in range(world)]
        assert [i for r in ranges for i in r] == list(range(total))
        sizes = [shard_envs(total, world, r) for r in range(world)]
        assert max(sizes) - min(sizes) <= 1 and sizes == sorted(sizes, reverse=True)
    with pytest.raises(ValueError):
        shard_range(8, 2, 2)


@pytest.mark.parametrize("total, robots, world", [(20, 8, 2), (4096, 8, 4), (8, 2, 2), (27, 4, 3), (24, 3, 8)])
def test_shard_assignment_gives_every_rank_the_whole_cohort(total, robots, world):
    shares = [shard_assignment(total, robots, seed=5, rank=r, world_size=world) for r in range(world)]
    assert [len(s) for s in shares] == [shard_envs(total, world, r) for r in range(world)]
    # the global robot counts are those of the single-process assignment
    assert Counter(np.concatenate(shares).tolist()) == Counter(assign_robots(total, robots, 5).tolist())
    per_rank = np.array([[np.sum(s == k) for k in range(robots)] for s in shares])
    assert (per_rank >= 1).all(), "every rank holds every robot"
    assert (per_rank.max(1) - per_rank.min(1) <= 1).all(), "balanced within a rank"
    assert (per_rank.max(0) - per_rank.min(0) <= 1).all(), "balanced across ranks"


def test_shard_assignment_on_one_process_is_the_usual_one_and_small_shards_are_refused():
    assert np.array_equal(shard_assignment(10, 3, 7, 0, 1), assign_robots(10, 3, 7))
    with pytest.raises(QwmInputError, match="fewer than the cohort"):
        shard_assignment(12, 8, 0, 0, 2)


def test_single_process_context_calls_no_collective():
    ctx = DistributedContext.single("cpu")
    assert not ctx.is_distributed and ctx.is_main and ctx.backend == "gloo"
    x = torch.arange(6.0).reshape(3, 2)
    assert torch.equal(ctx.gather_rows(x, [3]), x) and torch.equal(ctx.all_gather_cat(x), x)
    assert ctx.mean_dict({"a": 1.0}) == {"a": 1.0} and ctx.sum_int(3) == 3 and ctx.broadcast_bool(True)
    ctx.barrier()
    ctx.destroy()


def test_from_env_without_a_launcher_is_single(monkeypatch):
    monkeypatch.delenv("WORLD_SIZE", raising=False)
    ctx = DistributedContext.from_env("cpu")
    assert (ctx.rank, ctx.world_size, ctx.device) == (0, 1, "cpu")
    # one process follows resolve_device: None is the machine's default, a missing GPU is bad input
    assert DistributedContext.from_env(None).device == ("cuda:0" if torch.cuda.is_available() else "cpu")
    if torch.cuda.device_count() < 8:
        with pytest.raises(QwmInputError, match="cuda:7"):
            DistributedContext.from_env("cuda:7")
    monkeypatch.setenv("WORLD_SIZE", "2")
    monkeypatch.setenv("RANK", "1")
    monkeypatch.setenv("LOCAL_RANK", "1")
    ctx = DistributedContext.from_env("cpu")
    assert (ctx.rank, ctx.world_size, ctx.local_rank, ctx.device, ctx.backend) == (1, 2, 1, "cpu", "gloo")
    if torch.cuda.device_count() < 2:
        with pytest.raises(QwmInputError, match="cuda:1"):
            DistributedContext.from_env("cuda:0")


@pytest.mark.parametrize("args, message", [(["--gpus", "0"], "--gpus must be positive"), (["--gpus", "2"], "needs 2 CUDA GPUs")])
def test_cli_gpus_refused_is_one_line_exit_2(tmp_path, args, message):
    if "needs" in message and torch.cuda.device_count() >= 2:
        pytest.skip("this machine has two GPUs")
    result = invoke_qwm(["train", "--out", str(tmp_path / "x"), *args])
    assert result.exit_code == 2, result.output
    assert message in result.output and "Traceback" not in result.output


# ---------------------------------------------------------------------------- two processes


def _env() -> dict:
    env = dict(os.environ)
    env.pop("WORLD_SIZE", None)
    env["OMP_NUM_THREADS"] = "1"
    return env


def _launch(tmp_path: Path, jobs: list[dict]) -> None:
    spec = tmp_path / "spec.json"
    spec.write_text(json.dumps({"jobs": jobs}))
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "2", str(WORKER), str(spec)]
    proc = subprocess.run(cmd, env=_env(), capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]


def _reports(prefix: Path) -> list[dict]:
    return [json.loads(Path(f"{prefix}.rank{r}.json").read_text()) for r in range(2)]


@pytest.fixture(scope="module")
def two_rank_runs(tmp_path_factory):
    """One launch of two gloo ranks: a QWM run and a PME-PPO run, each from scratch."""
    tmp = tmp_path_factory.mktemp("ddp")
    jobs = [
        {"kind": "qwm", "cohort": list(COHORT), "out": str(tmp / "qwm"), "report": str(tmp / "qwm"), "cfg": QWM_CFG},
        {"kind": "ppo", "algo": "pme-ppo", "cohort": list(COHORT), "out": str(tmp / "ppo"), "report": str(tmp / "ppo"),
         "num_envs": 8, "steps": 64, "seed": 3},
    ]
    _launch(tmp, jobs)
    return tmp


def test_two_qwm_ranks_end_with_identical_parameters_and_arn(two_rank_runs):
    r0, r1 = _reports(two_rank_runs / "qwm")
    assert r0["local_envs"] == r1["local_envs"] == 4
    assert sorted(set(r0["robot_index"])) == sorted(set(r1["robot_index"])) == [0, 1]  # the whole cohort on each
    assert r0["replay_obs"] != r1["replay_obs"], "the ranks trained on different data"
    assert r0["updates"] == r1["updates"] == 20 and r0["env_steps"] == r1["env_steps"] == 96
    assert r0["params"] == r1["params"] and r0["optimizer"] == r1["optimizer"]
    assert r0["params"] != r0["restored_world_model"]  # training moved them
    assert r0["arn_scale"] == r1["arn_scale"] and min(r0["arn_scale"]) > 0


def test_only_rank_zero_writes_checkpoints_and_logs(two_rank_runs):
    for name in ("qwm", "ppo"):
        r0, r1 = _reports(two_rank_runs / name)
        assert r0["checkpoint_writes"] and r1["checkpoint_writes"] == [], name
        assert r0["path"] == r1["path"] and Path(r0["path"]).is_file()
    assert len(list((two_rank_runs / "qwm" / "tb").glob("events.out.tfevents.*"))) == 1
    assert len(list((two_rank_runs / "ppo").glob("events.out.tfevents.*"))) == 1
    ckpt = load_checkpoint(two_rank_runs / "qwm" / "ckpt_96.safetensors")
    assert ckpt.config["distributed"]["world_size"] == 2 and ckpt.counters["env_steps"] == 96
    assert ckpt.state["replay"]["count"].shape == (8,) and len(ckpt.state["rank_generators"]) == 1


def test_two_ppo_ranks_end_with_identical_parameters(two_rank_runs):
    r0, r1 = _reports(two_rank_runs / "ppo")
    assert r0["local_envs"] == r1["local_envs"] == 4
    assert r0["env_steps"] == r1["env_steps"] == 64 and r0["iterations"] == 2
    assert r0["params"] == r1["params"] and r0["learning_rate"] == r1["learning_rate"]
    ckpt = load_checkpoint(r0["path"])
    assert ckpt.config["num_envs"] == 8 and ckpt.config["world_size"] == 2


def test_two_rank_checkpoints_resume_on_one_process(two_rank_runs, tmp_path):
    import shutil

    from qwm_newton.learning.ppo import PRESETS, train_ppo
    from qwm_newton.learning.qwm_trainer import QWMTrainConfig, build_qwm_trainer, run_qwm

    shutil.copytree(two_rank_runs / "qwm", tmp_path / "qwm")
    ckpt = load_checkpoint(tmp_path / "qwm" / "ckpt_96.safetensors")
    cfg = QWMTrainConfig(**{**QWM_CFG, "steps": 112})
    trainer = build_qwm_trainer(COHORT, (), cfg, tmp_path / "qwm", resume=True)
    # two ranks lay the robots out differently from one process: each env takes a saved row of its own robot
    saved = ckpt.state["replay"]
    assert trainer.replay_restored and torch.equal(trainer.replay.per_env["robot_index"], trainer.env.robot_index)
    assert not torch.equal(saved["env.robot_index"], trainer.env.robot_index)  # the case under test
    taken = []
    for env in range(8):
        row = [r for r in range(8) if torch.equal(saved["data.obs"][r], trainer.replay.data["obs"][env])]
        assert len(row) == 1 and saved["env.robot_index"][row[0]] == trainer.env.robot_index[env], env
        assert torch.equal(saved["env.mu"][row[0]], trainer.replay.per_env["mu"][env])
        taken += row
    assert sorted(taken) == list(range(8))  # every saved row kept, none twice
    for key, value in trainer.agent.state_dict().items():
        assert torch.equal(value, ckpt.state["agent"][key]), key
    run_qwm(trainer, progress=False)
    # one process with all 8 envs earns 8 * 32 / (4 * 8) = 8 updates per collect step
    assert trainer.env_steps == 112 and trainer.updates == 20 + 2 * 8

    shutil.copytree(two_rank_runs / "ppo", tmp_path / "ppo")
    final = train_ppo("pme-ppo", COHORT, (), num_envs=8, steps=96, seed=3, device="cpu", out=tmp_path / "ppo",
                      resume=True, robot=None, config=PRESETS["tiny"])
    assert load_checkpoint(final).counters["env_steps"] == 96


def test_one_process_checkpoint_resumes_on_two_ranks_through_the_cli(tmp_path):
    out = tmp_path / "run"
    args = ["train", "--cohort", ",".join(COHORT), "--preset", "debug", "--num-envs", "8", "--device", "cpu",
            "--seed", "1", "--train-ratio", "32", "--out", str(out)]
    result = invoke_qwm([*args, "--steps", "72"])
    assert result.exit_code == 0, result.output
    first = load_checkpoint(out / "ckpt_72.safetensors")
    cmd = [sys.executable, "-m", "qwm_newton.cli", *args, "--steps", "96", "--resume", "--gpus", "2"]
    proc = subprocess.run(cmd, env=_env(), capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert proc.stderr.count("final checkpoint:") == 1  # rank 0 only
    resumed = load_checkpoint(out / "ckpt_96.safetensors")
    assert resumed.config["distributed"]["world_size"] == 2 and resumed.counters["env_steps"] == 96
    # two ranks of 4 envs: 8 * 32 / (2 * 4 * 8) = 4 updates per collect step, 3 collect steps
    assert resumed.counters["updates"] == first.counters["updates"] + 3 * 4
    # rank 1 continued its replay rows (global envs 4..7) from the one-process checkpoint
    assert torch.equal(resumed.state["replay"]["count"], first.state["replay"]["count"] + 3)


def test_resume_with_another_total_of_envs_prefills_an_empty_replay(tmp_path):
    from qwm_newton.learning.qwm_trainer import QWMTrainConfig, build_qwm_trainer, run_qwm

    cfg = QWMTrainConfig(**{**QWM_CFG, "num_envs": 4, "steps": 48})
    first = build_qwm_trainer(COHORT, (), cfg, tmp_path)
    run_qwm(first, progress=False)
    assert first.updates > 0
    cfg = QWMTrainConfig(**{**QWM_CFG, "num_envs": 8, "steps": 48 + 8 * 8})
    trainer = build_qwm_trainer(COHORT, (), cfg, tmp_path, resume=True)
    assert not trainer.replay_restored and len(trainer.replay) == 0
    assert trainer.replay_restore_note == "the checkpoint's replay holds 4 envs, this run 8"
    for _ in range(7):  # one sequence length (8) per env is prefilled before updates resume
        trainer.collect()
        trainer.update()
    assert trainer.updates == first.updates
    trainer.collect()
    trainer.update()
    assert trainer.updates == first.updates + 8
