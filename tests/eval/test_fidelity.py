"""Open-loop prediction fidelity (qwm_newton.eval.fidelity): the NMSE arithmetic and the `qwm open-loop` command."""

from __future__ import annotations

import json
import math

import pytest
import torch
from qwm_cli import invoke_qwm

from qwm_newton.eval.fidelity import nmse_by_step


def test_nmse_is_the_summed_error_over_each_robots_total_variance_by_hand():
    # robot 0: two trajectories, two steps; dim 0 takes 0, 2 / 2, 0 (variance 1), dim 1 takes 4, 4 / 6, 6
    # (variance 1): total variance 2
    recorded = torch.tensor([[[0.0, 4.0], [2.0, 4.0]], [[2.0, 6.0], [0.0, 6.0]]])
    predicted = torch.tensor([[[0.0, 5.0], [0.0, 5.0]], [[0.0, 5.0], [0.0, 5.0]]])
    # squared errors summed over dims: trajectory 0: 0 + 1, 4 + 1; trajectory 1: 4 + 1, 0 + 1
    nmse, count = nmse_by_step(predicted, recorded, torch.tensor([0, 0]), num_robots=2)
    assert count.tolist() == [2, 0]
    assert nmse[0].tolist() == pytest.approx([(1 + 5) / 2 / 2, (5 + 1) / 2 / 2])
    assert torch.isnan(nmse[1]).all()  # no trajectories of robot 1
    still, _ = nmse_by_step(predicted, torch.ones_like(recorded), torch.tensor([0, 0]), num_robots=1)
    assert torch.isnan(still).all()  # nothing moves: no variance to normalise by


def test_a_perfect_prediction_scores_zero_and_the_robots_mean_scores_one():
    g = torch.Generator().manual_seed(0)
    index = torch.tensor([0, 0, 0, 1, 1, 1, 1])
    scale = torch.where(index == 1, 100.0, 0.01).view(-1, 1, 1)  # robots 10^4 apart in scale
    recorded = torch.randn(7, 6, 3, generator=g) * scale
    exact, _ = nmse_by_step(recorded.clone(), recorded, index, 2)
    assert exact.abs().max() == 0.0
    mean = torch.stack([recorded[index == r].mean(dim=(0, 1)) for r in (0, 1)])[index].unsqueeze(1).expand_as(recorded)
    flat, _ = nmse_by_step(mean, recorded, index, 2)
    # the variance is the mean squared deviation over the window: averaged over steps, exactly 1 per robot,
    # whatever the robots' scales
    assert flat.mean(dim=1).tolist() == pytest.approx([1.0, 1.0], rel=1e-5)


def test_shapes_must_agree():
    with pytest.raises(ValueError, match="must both be"):
        nmse_by_step(torch.zeros(2, 3, 4), torch.zeros(2, 4, 4), torch.zeros(2, dtype=torch.long), 1)


def test_cli_open_loop_scores_the_holdout_zero_shot(qwm_ckpt):
    result = invoke_qwm(["open-loop", str(qwm_ckpt), "--num-envs", "4", "--context", "3", "--horizon", "12", "--json"])
    assert result.exit_code == 0, result.output
    report = json.loads(result.output)
    assert report["context"] == 3 and report["horizon"] == 12
    (a1,) = report["robots"]  # the checkpoint's holdout by default
    assert a1["robot"] == "a1" and 0 < a1["trajectories"] <= 4
    assert len(a1["nmse"]) == 12 and all(math.isfinite(v) and v >= 0.0 for v in a1["nmse"])
    assert a1["mean_nmse"] == pytest.approx(sum(a1["nmse"]) / 12)
    table = invoke_qwm(["open-loop", str(qwm_ckpt), "--robots", "go1", "--num-envs", "2", "--horizon", "10"])
    assert table.exit_code == 0 and "step 10" in table.output and "go1" in table.output


def test_cli_open_loop_refuses_a_checkpoint_without_a_world_model(tmp_path):
    from qwm_newton.learning.checkpoint import Checkpoint, save_checkpoint

    path = save_checkpoint(tmp_path / "ppo.safetensors", Checkpoint("ppo", ["go1"], [], {}, {}, {}, {"w": torch.zeros(2)}))
    result = invoke_qwm(["open-loop", str(path)])
    assert result.exit_code == 2
    assert "needs a QWM checkpoint" in result.output and "Traceback" not in result.output
    bad = invoke_qwm(["open-loop", str(path), "--horizon", "0"])
    assert bad.exit_code == 2 and "must be positive" in bad.output
