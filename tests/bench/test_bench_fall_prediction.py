"""bench/fall_prediction.py: the continuation head read on the states where the robot really fell (CPU)."""

from __future__ import annotations

from pathlib import Path

import pytest

WALKER = Path(__file__).resolve().parents[1] / "fixtures" / "ppo_go1_walker.safetensors"


def test_a_collapsing_robot_s_falls_are_found_and_rated(load_bench, qwm_ckpt):
    # no torque: Go1 folds onto its trunk within the first second of every episode, again after each reset
    row = load_bench("fall_prediction").fall_prediction(str(qwm_ckpt), "go1", 2, 120, 0, effort_scale=0.0)
    assert row["falls"] >= 2 and row["effort_scale"] == 0.0
    for key in ("p_continue_fallen", "p_continue_other", "falls_marked_terminal", "other_marked_terminal"):
        assert 0.0 <= row[key] <= 1.0, key
    # the same policy at full torque stands: no falls, and nothing to rate on fallen states
    standing = load_bench("fall_prediction").fall_prediction(str(qwm_ckpt), "go1", 2, 60, 0)
    assert standing["falls"] == 0 and standing["p_continue_fallen"] is None


def test_a_checkpoint_without_a_world_model_is_a_one_line_error(load_bench):
    from qwm_newton.errors import QwmInputError

    with pytest.raises(QwmInputError, match="continuation head"):
        load_bench("fall_prediction").fall_prediction(str(WALKER), "go1", 1, 5, 0)


def test_the_command_line_refuses_a_missing_file_with_one_line_and_exit_code_2(load_bench, monkeypatch, capsys, tmp_path):
    import sys

    monkeypatch.setattr(sys, "argv", ["fall_prediction.py", str(tmp_path / "missing.safetensors")])
    with pytest.raises(SystemExit) as exc:
        load_bench("fall_prediction").main()
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error:") and "missing.safetensors" in err and len(err.splitlines()) == 1
