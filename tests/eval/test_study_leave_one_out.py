"""The leave-one-out driver: one `qwm train` run per holdout, each scored zero-shot on the robot it never saw,
resumable per holdout."""

from __future__ import annotations

import json

import pytest
from qwm_cli import invoke_qwm

from qwm_newton.errors import QwmInputError
from qwm_newton.eval.studies.leave_one_out import LeaveOneOutConfig, leave_one_out, run_folder, train_command, write_outputs

TINY = LeaveOneOutConfig(
    algo="qwm", holdouts=("a1",), cohort="go1,spot,a1", steps=12, num_envs=2,
    train_args=("--preset", "debug", "--train-ratio", "64"), eval_seeds=(0,), eval_envs=2, eval_steps=10,
)


def test_the_train_command_is_the_one_a_user_would_type(tmp_path):
    cmd = train_command(TINY, "a1", tmp_path / "run", "cpu", resume=True)
    assert cmd[1:4] == ["-m", "qwm_newton.cli", "train"]
    args = cmd[4:]
    assert args[args.index("--holdout") + 1] == "a1" and args[args.index("--cohort") + 1] == "go1,spot,a1"
    assert args[args.index("--steps") + 1] == "12" and "--resume" in args and args[-4:] == list(TINY.train_args)
    assert "--resume" not in train_command(TINY, "a1", tmp_path / "run", "cpu", resume=False)


def test_each_holdout_is_trained_without_it_scored_on_it_and_not_redone(tmp_path):
    from qwm_newton.learning.checkpoint import load_checkpoint

    results = leave_one_out(TINY, tmp_path, progress=False)
    block = results["holdouts"]["a1"]
    ckpt = load_checkpoint(block["checkpoint"])
    assert "a1" not in ckpt.cohort and tuple(ckpt.holdout) == ("a1",) and ckpt.algo == "qwm"
    row = next(iter(block["zero_shot"]["robots"]["a1"]["rows"].values()))
    assert row["zero_shot"] is True and row["seeds"] == [0]
    assert row["summary"]["episode_length"]["mean"] == pytest.approx(10.0)  # no fall in 10 steps of a fresh robot
    scored = run_folder(tmp_path, "a1") / "zero_shot" / "zero_shot.json"
    stamp = scored.stat().st_mtime_ns
    saved = {p: p.stat().st_mtime_ns for p in run_folder(tmp_path, "a1").glob("ckpt_*.safetensors")}
    again = leave_one_out(TINY, tmp_path, progress=False)  # resumed: the run is finished, its score is kept
    assert again["holdouts"]["a1"]["checkpoint"] == block["checkpoint"]
    assert load_checkpoint(block["checkpoint"]).counters == ckpt.counters  # not trained further
    assert {p: p.stat().st_mtime_ns for p in saved} == saved  # a finished run is not saved again
    assert scored.stat().st_mtime_ns == stamp and again["holdouts"]["a1"]["zero_shot"] == block["zero_shot"]
    files = write_outputs(again, tmp_path)
    table = files[1].read_text()
    summary = row["summary"]
    assert f"| a1 | `{block['checkpoint']}` | {summary['episode_length']['mean']:.1f} ± 0.0 |" in table
    assert json.loads(files[0].read_text())["holdouts"]["a1"]["zero_shot"] == block["zero_shot"]


@pytest.mark.parametrize(
    ("changes", "message"),
    [
        ({"algo": "sac"}, "unknown --algo"),
        ({"algo": "specialist"}, "never holds a robot out"),
        ({"holdouts": ()}, "at least one holdout"),
        ({"holdouts": ("go1", "go1")}, "twice"),
        ({"holdouts": ("robodog",)}, "unknown robot"),
        ({"steps": 0}, "--steps must be positive"),
        ({"eval_seeds": ()}, "--eval-seeds"),
    ],
)
def test_a_bad_config_is_an_input_error(changes, message):
    import dataclasses

    with pytest.raises(QwmInputError, match=message):
        dataclasses.replace(TINY, **changes)


def test_cli_leave_one_out_bad_input_is_one_line_exit_2(tmp_path):
    result = invoke_qwm(["study", "leave-one-out", "-o", str(tmp_path), "--holdouts", "robodog"])
    assert result.exit_code == 2, result.output
    assert len(result.output.strip().splitlines()) == 1 and "unknown robot" in result.output and "Traceback" not in result.output
