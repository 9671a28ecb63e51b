"""The eight-robot cohort shipped with the package, and cohort/holdout parsing."""

from __future__ import annotations

from importlib import resources
from pathlib import Path

from qwm_newton.errors import QwmInputError
from qwm_newton.robots.profiles import PROFILES

ROBOT_IDS: tuple[str, ...] = tuple(PROFILES)
"""Robot ids of the shipped cohort, in the canonical robot-index order (the registry's order)."""

SMALL_ROBOTS: frozenset[str] = frozenset(rid for rid, profile in PROFILES.items() if profile.small)
"""The cohort robots of the paper's "small" randomisation group (:attr:`RobotProfile.size_class`)."""


def stage_path(robot_id: str) -> Path:
    """Path of the shipped USD stage of ``robot_id``."""
    if robot_id not in ROBOT_IDS:
        raise QwmInputError(f"unknown robot '{robot_id}' (known: {', '.join(ROBOT_IDS)})")
    return Path(str(resources.files("qwm_newton.robots.usd_assets") / f"{robot_id}.usda"))


def split_robot_list(text: str | None) -> tuple[str, ...]:
    """``"go1, spot,"`` -> ``("go1", "spot")``; None or empty -> ``()``."""
    return tuple(n.strip() for n in text.split(",") if n.strip()) if text else ()


STAGE_SUFFIXES = (".usda", ".usd", ".usdc")
"""File suffixes of a robot given as a stage path instead of a cohort id."""


def check_robot(name: str, option: str) -> str:
    """``name`` if it is a cohort robot id or an existing stage file (a user's robot, e.g. authored with
    ``qwm author-usd``); otherwise a one-line :class:`QwmInputError` naming ``option``."""
    if name in ROBOT_IDS:
        return name
    if Path(name).suffix.lower() in STAGE_SUFFIXES:
        if not Path(name).is_file():
            raise QwmInputError(f"{option}: stage file not found", path=name)
        return name
    raise QwmInputError(f"unknown robot '{name}' in {option} (known: {', '.join(ROBOT_IDS)}, or a .usda stage path)")


def parse_cohort(cohort: str, holdout: str | None = None) -> tuple[str, ...]:
    """Parse ``--cohort`` ("all" or a comma list of robot ids and stage paths) minus ``--holdout`` (the same,
    or None).

    Cohort robots keep the canonical order of :data:`ROBOT_IDS`; stage paths follow in the order given.
    """
    names = ROBOT_IDS if cohort.strip() == "all" else tuple(check_robot(n, "--cohort") for n in split_robot_list(cohort))
    held = {check_robot(n, "--holdout") for n in split_robot_list(holdout)}
    chosen = tuple(n for n in ROBOT_IDS if n in names and n not in held)
    chosen += tuple(dict.fromkeys(n for n in names if n not in ROBOT_IDS and n not in held))
    if not chosen:
        raise QwmInputError("the cohort is empty after removing the holdout")
    return chosen
