"""QWM's periodic checkpoints: by env steps or wall-clock minutes, so that a run killed outright loses at
most one interval; ``--checkpoint-every``; what Ctrl-C / SIGTERM tell the user."""

from __future__ import annotations

import dataclasses
import os
import signal
import subprocess
import sys
import time

import pytest
from qwm_cli import invoke_qwm

from qwm_newton.learning.checkpoint import latest_checkpoint, load_checkpoint
from qwm_newton.learning.qwm_trainer import QWMTrainConfig, QWMTrainer, train_qwm

COHORT = ("go1", "spot")
ARGS = ["train", "--cohort", "go1,spot", "--preset", "debug", "--num-envs", "4", "--device", "cpu"]


def _saves(monkeypatch) -> list[int]:
    """Env steps of every :meth:`QWMTrainer.save` call (the saves still happen)."""
    seen: list[int] = []
    original = QWMTrainer.save

    def recording(self):
        seen.append(self.env_steps)
        return original(self)

    monkeypatch.setattr(QWMTrainer, "save", recording)
    return seen


def test_checkpoints_by_env_steps_by_minutes_or_only_at_the_end(tmp_path, monkeypatch):
    base = QWMTrainConfig(preset="debug", num_envs=4, steps=40, seed=1, train_ratio=8.0, keep_last=10)
    assert QWMTrainConfig().checkpoint_minutes == 15.0 and QWMTrainConfig().checkpoint_every == 0  # default: by time
    seen = _saves(monkeypatch)
    train_qwm(COHORT, (), dataclasses.replace(base, checkpoint_every=16, checkpoint_minutes=0.0), tmp_path / "steps", progress=False)
    assert seen == [16, 32, 40]
    seen.clear()
    train_qwm(COHORT, (), dataclasses.replace(base, checkpoint_every=0, checkpoint_minutes=0.0), tmp_path / "end", progress=False)
    assert seen == [40]
    seen.clear()
    # an interval shorter than one collect step: a checkpoint after every step (4 envs each)
    train_qwm(COHORT, (), dataclasses.replace(base, checkpoint_every=0, checkpoint_minutes=1e-9), tmp_path / "time", progress=False)
    assert seen == list(range(4, 44, 4))
    assert sorted(int(p.stem.split("_")[1]) for p in (tmp_path / "time").glob("ckpt_*.safetensors")) == seen


@pytest.mark.parametrize(
    "value, message",
    [("ten", "--checkpoint-every must be env steps"), ("-5", "--checkpoint-every must be env steps"),
     ("-1min", "--checkpoint-every must be env steps"), ("nanmin", "--checkpoint-every must be env steps")],
)
def test_cli_checkpoint_every_bad_values_are_one_line_exit_2(tmp_path, value, message):
    result = invoke_qwm([*ARGS, "--out", str(tmp_path / "x"), "--checkpoint-every", value])
    assert result.exit_code == 2 and message in result.output and "Traceback" not in result.output


def test_cli_checkpoint_every_is_qwm_only_and_parses_steps_and_minutes(tmp_path):
    from qwm_newton.cli.train import parse_checkpoint_every

    assert parse_checkpoint_every("500000") == (500000, 0.0)
    assert parse_checkpoint_every("15min") == (0, 15.0) and parse_checkpoint_every("2.5m") == (0, 2.5)
    assert parse_checkpoint_every("0") == (0, 0.0) and parse_checkpoint_every(None) is None
    result = invoke_qwm(["train", "--algo", "ppo", "--device", "cpu", "--out", str(tmp_path / "p"),
                         "--checkpoint-every", "100"])
    assert result.exit_code == 2 and "apply to --algo qwm only" in result.output


def test_a_sigkilled_run_resumes_from_its_last_periodic_checkpoint(tmp_path):
    """A real ``qwm train`` process, killed with SIGKILL (no handler runs) after its first periodic
    checkpoint: the checkpoint is whole (atomic write, digest checked on load) and --resume continues it."""
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "qwm_newton.cli", *ARGS, "--out", str(out), "--checkpoint-every", "16"]
    proc = subprocess.Popen([*cmd, "--steps", "4000"], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        deadline = time.monotonic() + 300
        while not out.is_dir() or latest_checkpoint(out) is None:
            assert proc.poll() is None, proc.stderr.read().decode()
            assert time.monotonic() < deadline, "no periodic checkpoint within 300 s"
            time.sleep(0.2)
        os.kill(proc.pid, signal.SIGKILL)
        assert proc.wait(timeout=60) == -signal.SIGKILL
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        proc.stderr.close()
    killed = load_checkpoint(latest_checkpoint(out))
    done = killed.counters["env_steps"]
    assert done >= 16 and done % 16 == 0 and not list(out.glob(".*.tmp"))
    result = invoke_qwm([*ARGS, "--out", str(out), "--checkpoint-every", "16", "--steps", str(done + 16), "--resume"])
    assert result.exit_code == 0, result.output
    resumed = load_checkpoint(out / f"ckpt_{done + 16}.safetensors")
    assert resumed.counters["env_steps"] == done + 16 and resumed.counters["updates"] > killed.counters["updates"]


def test_ctrl_c_says_where_the_checkpoint_is_and_how_to_resume(tmp_path, monkeypatch):
    original = QWMTrainer.update

    def update_then_interrupt(self):
        metrics = original(self)
        if self.env_steps >= 20:
            raise KeyboardInterrupt
        return metrics

    monkeypatch.setattr(QWMTrainer, "update", update_then_interrupt)
    out = tmp_path / "run"
    result = invoke_qwm([*ARGS, "--out", str(out), "--steps", "400"])
    assert result.exit_code == 130, result.output
    saved = out / "ckpt_20.safetensors"
    assert f"interrupted: latest checkpoint {saved}; run the same qwm train command with --resume to continue" in " ".join(
        result.output.split()
    )
    assert load_checkpoint(saved).counters["env_steps"] == 20
