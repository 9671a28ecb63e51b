"""One run-folder rule for every algorithm (:func:`qwm_newton.learning.run_folder.open_run_folder`): a new run needs a
folder without checkpoints, ``--resume`` continues the same run only."""

from __future__ import annotations

import pytest
from qwm_cli import invoke_qwm

from qwm_newton.errors import QwmInputError
from qwm_newton.learning.checkpoint import Checkpoint, latest_checkpoint, save_checkpoint

COHORT = ("go1", "spot")


def _old_run(folder, steps=(400, 440, 480), algo="qwm", cohort=COHORT):
    """Checkpoints of an earlier, longer run in ``folder`` (their content is not read before the refusal)."""
    for step in steps:
        ckpt = Checkpoint(algo=algo, cohort=list(cohort), holdout=[], mu_normalizer={}, config={}, counters={"env_steps": step})
        save_checkpoint(folder / f"ckpt_{step}.safetensors", ckpt)
    return {p.name: p.read_bytes() for p in folder.iterdir()}


def test_a_new_qwm_run_in_an_older_longer_runs_folder_is_refused_and_loses_nothing(tmp_path):
    """Before the rule, this run trained, wrote ckpt_40, and rotation (which keeps the three highest step
    numbers) deleted it at once: the run's only checkpoint was gone and latest_checkpoint named ckpt_480."""
    out = tmp_path / "run"
    out.mkdir()
    before = _old_run(out)
    args = ["train", "--cohort", "go1,spot", "--preset", "debug", "--num-envs", "4", "--steps", "40", "--device", "cpu",
            "--out", str(out)]
    result = invoke_qwm(args)
    assert result.exit_code == 2, result.output
    assert "already holds checkpoints" in result.output and "--resume" in result.output
    assert "Traceback" not in result.output and len(result.output.strip().splitlines()) == 1
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before  # the old run untouched, nothing added
    assert latest_checkpoint(out).name == "ckpt_480.safetensors"


def test_the_rule_is_the_same_for_every_algorithm(tmp_path):
    from qwm_newton.learning.ppo import train_ppo_trainer
    from qwm_newton.learning.qwm_trainer import QWMTrainConfig, build_qwm_trainer

    out = tmp_path / "run"
    out.mkdir()
    _old_run(out)
    with pytest.raises(QwmInputError, match="already holds checkpoints"):
        build_qwm_trainer(COHORT, (), QWMTrainConfig(preset="debug", num_envs=4, steps=40), out)
    with pytest.raises(QwmInputError, match="already holds checkpoints"):
        train_ppo_trainer("ppo", COHORT, num_envs=4, steps=40, out=out)
    # --resume continues the same run only: another algorithm or cohort is refused before any env is built
    with pytest.raises(QwmInputError, match="written by --algo qwm, not ppo"):
        train_ppo_trainer("ppo", COHORT, num_envs=4, steps=40, out=out, resume=True)
    with pytest.raises(QwmInputError, match="cohort go1,spot differs from the requested go1,a1"):
        build_qwm_trainer(("go1", "a1"), (), QWMTrainConfig(preset="debug", num_envs=4, steps=40), out, resume=True)


def test_open_run_folder_creates_resumes_and_refuses(tmp_path):
    from qwm_newton.learning.run_folder import open_run_folder

    fresh = tmp_path / "a" / "b"
    assert open_run_folder(fresh, "qwm", COHORT, resume=False) is None and fresh.is_dir()
    with pytest.raises(QwmInputError, match="nothing to resume: no checkpoint"):
        open_run_folder(fresh, "qwm", COHORT, resume=True)
    _old_run(fresh)
    path, ckpt = open_run_folder(fresh, "qwm", COHORT, resume=True)
    assert path.name == "ckpt_480.safetensors" and ckpt.counters["env_steps"] == 480
    with pytest.raises(QwmInputError, match="written by --algo qwm, not specialist"):
        open_run_folder(fresh, "specialist", ("go1",), resume=True)
    a_file = tmp_path / "file.txt"
    a_file.write_text("x")
    with pytest.raises(QwmInputError, match="file.txt: is not a folder"):
        open_run_folder(a_file, "qwm", COHORT, resume=False)
    with pytest.raises(QwmInputError, match="cannot create the run folder"):
        open_run_folder(a_file / "run", "qwm", COHORT, resume=False)


def test_checkpoint_names_without_a_step_number_are_not_the_runs(tmp_path):
    """A user's ``ckpt_best.safetensors`` beside the run's checkpoints used to end in int()'s ValueError."""
    from qwm_newton.learning.checkpoint import rotate_checkpoints

    _old_run(tmp_path, steps=(40, 80))
    (tmp_path / "ckpt_best.safetensors").write_bytes(b"mine")
    assert latest_checkpoint(tmp_path).name == "ckpt_80.safetensors"
    assert [p.name for p in rotate_checkpoints(tmp_path, 1)] == ["ckpt_80.safetensors"]
    assert (tmp_path / "ckpt_best.safetensors").read_bytes() == b"mine"
