"""What ``qwm train --algo`` trains, and which robots a run trains on: the checks every entry point shares. The CLI
reports their errors and :func:`~qwm_newton.learning.ppo.train_ppo` applies them too, so a Python caller meets the
same rules. Light: no torch."""

from __future__ import annotations

from qwm_newton.errors import QwmInputError
from qwm_newton.learning.ppo.config import ALGOS as PPO_ALGOS

ALGOS: tuple[str, ...] = ("qwm", *PPO_ALGOS)
"""Every training algorithm: the world model (``qwm``) and the model-free baselines."""


def check_training_algo(algo: str) -> None:
    """Raise :class:`QwmInputError` unless ``algo`` is one of :data:`ALGOS`."""
    if algo not in ALGOS:
        raise QwmInputError(f"unknown --algo '{algo}' (known: {', '.join(ALGOS)})")


def training_robots(algo: str, cohort: tuple[str, ...], holdout: tuple[str, ...], robot: str | None):
    """``(robots, robot)``: the robots ``algo`` trains on. A ``specialist`` trains on ``(robot,)`` alone (a cohort
    robot id or a stage path, not one of ``holdout``); every other algorithm trains on ``cohort`` (already without
    ``holdout``) and takes no ``robot``."""
    from qwm_newton.robots.cohort import check_robot

    check_training_algo(algo)
    if algo == "specialist":
        if not robot:
            raise QwmInputError("--algo specialist needs --robot ROBOT_ID (the one robot it trains on)")
        robot = check_robot(robot, "--robot")
        if robot in holdout:
            raise QwmInputError(f"--robot {robot} is in --holdout")
        return (robot,), robot
    if robot:
        raise QwmInputError(f"--robot applies to --algo specialist only, not {algo}")
    if not cohort:
        raise QwmInputError("the cohort is empty")
    return tuple(cohort), None
