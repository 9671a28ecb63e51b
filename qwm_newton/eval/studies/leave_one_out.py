"""The paper's leave-one-out protocol: train one algorithm once per held-out robot, then score each run zero-shot on
the robot it never saw.

For every holdout ``h`` of :attr:`LeaveOneOutConfig.holdouts` (the paper's: ANYmal-D, Go1, B2) the driver runs
``qwm train --algo ALGO --cohort COHORT --holdout h --steps N --out OUT/holdout_h`` as a subprocess (the command a
user would type, so a run here is a run there; extra ``qwm train`` options pass through verbatim), then the
zero-shot study (:mod:`qwm_newton.eval.studies.zero_shot`) of that run's final checkpoint on ``h`` into
``OUT/holdout_h/zero_shot/``. It is resumable per holdout: a run folder that already holds checkpoints is resumed
(``--resume``; a finished run returns at once), and a holdout whose zero-shot results exist for the same
checkpoint is not evaluated again. ``OUT/leave_one_out.json`` and ``.md`` gather the holdouts' rows.
"""

from __future__ import annotations

import json
import subprocess
import sys
from dataclasses import asdict, dataclass, field
from pathlib import Path

from qwm_newton.errors import QwmInputError


@dataclass(frozen=True)
class LeaveOneOutConfig:
    """What :func:`leave_one_out` trains and evaluates."""

    algo: str = "qwm"
    """The training algorithm (``qwm train --algo``)."""
    holdouts: tuple[str, ...] = ("anymal_d", "go1", "b2")
    """The robots held out, one run each (the paper's three)."""
    cohort: str = "all"
    """The training cohort before the holdout is removed (``qwm train --cohort``)."""
    steps: int | None = None
    """Env steps per run; None: ``qwm train``'s default for the algorithm and preset."""
    num_envs: int | None = None
    """Envs per run; None: ``qwm train``'s default."""
    seed: int = 0
    """Training seed of every run."""
    train_args: tuple[str, ...] = ()
    """Further ``qwm train`` options, passed verbatim (e.g. ``("--preset", "smoke")``)."""
    eval_seeds: tuple[int, ...] = (0, 1, 2)
    """Evaluation seeds of the zero-shot study."""
    eval_envs: int = 128
    """Envs per evaluation seed."""
    eval_steps: int = 1000
    """Control steps per evaluation (1000: one full episode)."""
    specialists: tuple[str, ...] = field(default_factory=tuple)
    """Reward references of the zero-shot study (specialist checkpoints); none: absolute rewards."""

    def __post_init__(self) -> None:
        from qwm_newton.learning.algorithms import check_training_algo
        from qwm_newton.robots.cohort import check_robot

        check_training_algo(self.algo)
        if self.algo == "specialist":
            raise QwmInputError("leave-one-out trains a multi-robot algorithm; a specialist never holds a robot out")
        if not self.holdouts:
            raise QwmInputError("give at least one holdout")
        if len(set(self.holdouts)) != len(self.holdouts):
            raise QwmInputError("a holdout is listed twice")
        for robot in self.holdouts:
            check_robot(robot, "--holdouts")
        for name, value in (("--steps", self.steps), ("--num-envs", self.num_envs)):
            if value is not None and value < 1:
                raise QwmInputError(f"{name} must be positive")
        if min(self.eval_envs, self.eval_steps) < 1 or not self.eval_seeds:
            raise QwmInputError("--eval-envs, --eval-steps and --eval-seeds must be positive / non-empty")


def run_folder(out: str | Path, holdout: str) -> Path:
    """``OUT/holdout_<robot>``: the training run of one holdout (a stage path's file stem for a user's robot)."""
    return Path(out) / f"holdout_{Path(holdout).stem if holdout.endswith(('.usd', '.usda', '.usdc')) else holdout}"


def train_command(config: LeaveOneOutConfig, holdout: str, out: Path, device: str, resume: bool) -> list[str]:
    """The ``qwm train`` command line of one holdout's run."""
    cmd = [sys.executable, "-m", "qwm_newton.cli", "train", "--algo", config.algo, "--cohort", config.cohort,
           "--holdout", holdout, "--seed", str(config.seed), "--device", device, "--out", str(out)]
    if config.steps is not None:
        cmd += ["--steps", str(config.steps)]
    if config.num_envs is not None:
        cmd += ["--num-envs", str(config.num_envs)]
    return cmd + (["--resume"] if resume else []) + list(config.train_args)


def leave_one_out(config: LeaveOneOutConfig, out: str | Path, device: str = "cpu", progress: bool = True) -> dict:
    """Train and evaluate every holdout (module docstring); return the gathered results as a JSON-able dict."""
    from qwm_newton.eval.studies.zero_shot import ZeroShotConfig, write_outputs, zero_shot
    from qwm_newton.learning.checkpoint import latest_checkpoint

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    eval_config = ZeroShotConfig(seeds=config.eval_seeds, num_envs=config.eval_envs, steps=config.eval_steps)
    results: dict = {"study": "leave_one_out", "config": asdict(config), "device": device, "holdouts": {}}
    for holdout in config.holdouts:
        run = run_folder(out, holdout)
        resume = run.is_dir() and latest_checkpoint(run) is not None
        code = subprocess.call(train_command(config, holdout, run, device, resume))
        if code != 0:
            raise QwmInputError(f"training the run holding out {holdout} failed (qwm train exit code {code}); "
                                f"fix it and run the same command again: finished holdouts are kept", path=run)
        checkpoint = latest_checkpoint(run)
        if checkpoint is None:
            raise QwmInputError(f"the run holding out {holdout} wrote no checkpoint", path=run)
        scored = run / "zero_shot" / "zero_shot.json"
        previous = json.loads(scored.read_text()) if scored.is_file() else None
        if previous is None or previous.get("checkpoints", [{}])[0].get("path") != str(checkpoint):
            fresh = zero_shot([checkpoint], (holdout,), eval_config, config.specialists, device=device, progress=progress)
            write_outputs(fresh, run / "zero_shot")
            previous = json.loads(scored.read_text())  # as stored, so a resumed driver reports the same dict
        results["holdouts"][holdout] = {"run": str(run), "checkpoint": str(checkpoint), "zero_shot": previous}
    return results


def write_outputs(results: dict, out: str | Path) -> list[Path]:
    """``leave_one_out.json`` and ``.md`` (one row per holdout: the run's zero-shot numbers) in ``out``; each
    holdout's own table and figure are in ``OUT/holdout_<robot>/zero_shot/``."""
    from qwm_newton.atomic_file import atomic_write_text
    from qwm_newton.eval.studies.zero_shot import cell

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    files = [out / "leave_one_out.json", out / "leave_one_out.md"]
    atomic_write_text(files[0], json.dumps(results, indent=1) + "\n")
    cfg = results["config"]
    seeds = ", ".join(str(s) for s in cfg["eval_seeds"])
    with_ref = bool(cfg["specialists"])
    lines = [
        f"# Leave-one-out: {cfg['algo']}",
        "",
        f"One `qwm train --algo {cfg['algo']} --cohort {cfg['cohort']} --holdout ROBOT` run per held-out robot "
        f"(seed {cfg['seed']}, steps {cfg['steps'] or 'the default'}{', ' + ' '.join(cfg['train_args']) if cfg['train_args'] else ''}), "
        f"each scored zero-shot on the robot it never saw: seeds {seeds} x {cfg['eval_envs']} envs, {cfg['eval_steps']} steps, "
        f"device {results['device']}; mean ± std over the seeds. Per-holdout tables and figures: `holdout_<robot>/zero_shot/`.",
        "",
        f"| held out | checkpoint | episode length | {'reward (% of reference)' if with_ref else 'reward per step'} | e_xy (m/s) | e_yaw (rad/s) |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    for robot, block in results["holdouts"].items():
        rows = block["zero_shot"]["robots"][robot]["rows"]
        label, row = next((k, r) for k, r in rows.items() if not r["reference"] or len(rows) == 1)
        s = row["summary"]
        reward = cell(s.get("reward_pct"), 1, " %") if with_ref else cell(s.get("mean_step_reward"), 4)
        lines.append(f"| {robot} | `{block['checkpoint']}` | {cell(s.get('episode_length'), 1)} | {reward} | "
                     f"{cell(s.get('e_xy'), 3)} | {cell(s.get('e_yaw'), 3)} |")
    atomic_write_text(files[1], "\n".join(lines) + "\n")
    return files
