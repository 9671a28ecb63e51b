"""One rule for the output folder of a training run, the same for every algorithm.

A run owns its folder: checkpoints are ``ckpt_<env_steps>.safetensors`` and rotation keeps the ones
with the highest step numbers (:func:`~qwm_newton.learning.checkpoint.rotate_checkpoints`). A new run written
into the folder of an older, longer run would therefore have its own checkpoints deleted by rotation,
and :func:`~qwm_newton.learning.checkpoint.latest_checkpoint` would name the old run's. So:

* without ``resume``, the folder must hold no checkpoint (it is created when missing);
* with ``resume``, it must hold one, written by the same algorithm on the same cohort with the same reward weights
  (:func:`~qwm_newton.learning.checkpoint.check_same_run`); the trainer checks the rest of its config.

Every refusal is a one-line :class:`~qwm_newton.errors.QwmInputError` (exit code 2 from the CLI),
raised before any environment is built or any file is written.
"""

from __future__ import annotations

from pathlib import Path

from qwm_newton.errors import QwmInputError
from qwm_newton.learning.checkpoint import Checkpoint, check_same_run, latest_checkpoint, load_checkpoint


def open_run_folder(out: str | Path, algo: str, cohort, resume: bool, reward_overrides=()) -> tuple[Path, Checkpoint] | None:
    """Apply the run-folder rule to ``out`` for a run of ``algo`` on ``cohort`` (robot ids in order) with
    ``reward_overrides`` (:class:`~qwm_newton.sim.reward_config.RewardOverride` s).

    Returns None for a new run (``out`` created if missing), or ``(path, checkpoint)`` of the latest
    checkpoint of the same run when ``resume``.
    """
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise QwmInputError("is not a folder; --out names the run's folder", path=str(out))
    latest = latest_checkpoint(out) if out.is_dir() else None
    if resume:
        if latest is None:
            raise QwmInputError("nothing to resume: no checkpoint (ckpt_<steps>.safetensors) in this folder", path=str(out))
        ckpt = load_checkpoint(latest)
        check_same_run(ckpt, algo, cohort, latest, reward_overrides)
        return latest, ckpt
    if latest is not None:
        raise QwmInputError(
            f"already holds checkpoints (latest {latest.name}); pass --resume to continue that run or choose another --out",
            path=str(out),
        )
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise QwmInputError(f"cannot create the run folder ({exc.strerror or exc})", path=str(out)) from None
    return None
