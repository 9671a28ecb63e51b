"""The eight-robot cohort shipped with the package, and cohort/holdout parsing."""

from __future__ import annotations

from importlib import resources
from pathlib import Path

from qwm_newton.errors import QwmInputError
from qwm_newton.robot_profiles import PROFILES

ROBOT_IDS: tuple[str, ...] = tuple(PROFILES)
"""Robot ids of the shipped cohort, in the canonical robot-index order (the registry's order)."""

SMALL_ROBOTS: frozenset[str] = frozenset(rid for rid, profile in PROFILES.items() if profile.small)
"""The cohort robots of the paper's "small" randomisation group (:attr:`RobotProfile.size_class`)."""


def stage_path(robot_id: str) -> Path:
    """Path of the shipped USD stage of ``robot_id``."""
    if robot_id not in ROBOT_IDS:
        raise QwmInputError(f"unknown robot '{robot_id}' (known: {', '.join(ROBOT_IDS)})")
    return Path(str(resources.files("qwm_newton.usd_assets") / f"{robot_id}.usda"))


def split_robot_list(text: str | None) -> tuple[str, ...]:
    """``"go1, spot,"`` -> ``("go1", "spot")``; None or empty -> ``()``."""
    return tuple(n.strip() for n in text.split(",") if n.strip()) if text else ()


def parse_cohort(cohort: str, holdout: str | None = None) -> tuple[str, ...]:
    """Parse ``--cohort`` ("all" or a comma list) minus ``--holdout`` (a comma list or None).

    Keeps the canonical order of :data:`ROBOT_IDS`.
    """
    names = ROBOT_IDS if cohort.strip() == "all" else split_robot_list(cohort)
    unknown = [n for n in names if n not in ROBOT_IDS]
    if unknown:
        raise QwmInputError(f"unknown robot(s) in --cohort: {', '.join(unknown)} (known: {', '.join(ROBOT_IDS)})")
    held = split_robot_list(holdout)
    unknown = [n for n in held if n not in ROBOT_IDS]
    if unknown:
        raise QwmInputError(f"unknown robot(s) in --holdout: {', '.join(unknown)}")
    chosen = tuple(n for n in ROBOT_IDS if n in names and n not in held)
    if not chosen:
        raise QwmInputError("the cohort is empty after removing the holdout")
    return chosen
