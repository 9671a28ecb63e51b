"""bench/agent_checkpoint.py: the agent copy of a QWM checkpoint keeps the agent bit for bit, drops the replay,
loads as a policy, and carries a run on (replay prefilled again); bad input is one line and exit code 2."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
import torch

SCRIPT = Path(__file__).resolve().parents[2] / "bench" / "agent_checkpoint.py"


def test_the_copy_keeps_the_agent_drops_the_replay_and_acts_the_same(load_bench, qwm_ckpt, tmp_path):
    from qwm_newton.eval.evaluate import load_policy
    from qwm_newton.learning.checkpoint import load_checkpoint

    out = tmp_path / "agent.safetensors"
    sizes = load_bench("agent_checkpoint").agent_checkpoint(qwm_ckpt, out)
    full, copy = load_checkpoint(qwm_ckpt), load_checkpoint(out)
    assert set(copy.state) == {"agent"} and "replay" in full.state
    assert sizes["copy_bytes"] == out.stat().st_size < sizes["source_bytes"] == Path(qwm_ckpt).stat().st_size
    assert (copy.algo, copy.cohort, copy.holdout, copy.config, copy.counters, copy.mu_normalizer) == (
        full.algo, full.cohort, full.holdout, full.config, full.counters, full.mu_normalizer)
    flat_full, flat_copy = full.state["agent"], copy.state["agent"]
    assert flat_full.keys() == flat_copy.keys() and all(torch.equal(flat_full[k], flat_copy[k]) for k in flat_full)
    # the two policies give the same deterministic action from the same observation
    (p_full, _), (p_copy, _) = load_policy(qwm_ckpt), load_policy(out)
    agent = p_full.agent
    gen = torch.Generator().manual_seed(0)
    obs = {"policy": torch.randn(3, agent.config.obs_dim, generator=gen), "morphology": torch.randn(3, agent.config.mu_dim, generator=gen)}
    first = torch.ones(3, dtype=torch.bool)
    assert torch.equal(p_full(obs, first), p_copy(obs, first))


def test_the_copy_carries_a_run_on_with_its_agent_and_counters_and_a_prefilled_replay(load_bench, tmp_path, capsys):
    from qwm_newton.learning.checkpoint import load_checkpoint
    from qwm_newton.learning.qwm_trainer import QWMTrainConfig, QWMTrainer, build_qwm_trainer

    cfg = QWMTrainConfig(preset="debug", num_envs=4, steps=400, seed=2, train_ratio=8.0)
    first = QWMTrainer(("go1",), (), cfg, tmp_path / "first")
    for _ in range(12):
        first.collect()
    first.run_updates(2)
    full = first.save()
    moved = tmp_path / "moved"  # the run's folder on another machine: only the copy, under the checkpoint's own name
    load_bench("agent_checkpoint").agent_checkpoint(full, moved / full.name)
    tr = build_qwm_trainer(("go1",), (), cfg, moved, resume=True)
    assert "no replay" in capsys.readouterr().err and not tr.replay_restored
    assert (tr.env_steps, tr.updates) == (first.env_steps, first.updates) == (48, 2)
    saved = load_checkpoint(full).state["agent"]
    assert all(torch.equal(value.cpu(), saved[key]) for key, value in tr.agent.state_dict().items())
    # no updates are earned until the empty replay holds one sequence length per env again
    seq = tr.wm_config.replay.seq_len
    for _ in range(seq - 1):
        tr.collect()
    assert tr._update_credit == pytest.approx(load_checkpoint(full).counters["update_credit"])
    tr.collect()
    tr.collect()
    assert tr._update_credit > load_checkpoint(full).counters["update_credit"]
    metrics = tr.run_updates(1)
    # (no episode ended in the replay, so the continuation accuracy on terminal steps has no samples: NaN)
    assert tr.updates == 3 and metrics["model/loss"] > 0
    assert all(torch.isfinite(torch.tensor(v)) for k, v in metrics.items() if k != "model/cont_acc_terminal")


def test_bad_input_is_one_line_and_exit_2(ppo_ckpt, qwm_ckpt, tmp_path):
    for source, out, message in [(tmp_path / "missing.safetensors", tmp_path / "a.safetensors", "no such checkpoint"),
                                 (ppo_ckpt, tmp_path / "b.safetensors", "not a QWM checkpoint"),
                                 (qwm_ckpt, qwm_ckpt, "would overwrite its source")]:
        result = subprocess.run([sys.executable, str(SCRIPT), str(source), str(out)], capture_output=True, text=True)
        assert result.returncode == 2 and message in result.stderr and "Traceback" not in result.stderr, result.stderr
        assert len(result.stderr.strip().splitlines()) == 1
    assert Path(qwm_ckpt).stat().st_size > 0  # the refused overwrite left the source as it was
