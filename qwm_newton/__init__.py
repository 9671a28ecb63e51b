"""qwm-newton: a morphology-conditioned world model for cross-embodiment quadruped locomotion.

The public API is a thin layer over private modules; heavy packages (pxr, torch, warp,
newton) are imported lazily inside functions so ``import qwm_newton`` stays light.
"""

from __future__ import annotations

from qwm_newton.cohort import ROBOT_IDS, parse_cohort, stage_path
from qwm_newton.errors import QwmInputError

__version__ = "0.1.0"

__all__ = ["ROBOT_IDS", "QwmInputError", "parse_cohort", "stage_path", "__version__"]
