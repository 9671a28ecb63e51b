"""qwm-newton: a morphology-conditioned world model for cross-embodiment quadruped locomotion.

The public API is a thin layer over the modules; heavy packages (pxr, torch, warp, newton) are
imported lazily, on first use of a name below, so ``import qwm_newton`` stays light.
"""

from __future__ import annotations

import importlib

from qwm_newton.errors import QwmInputError
from qwm_newton.robots.cohort import ROBOT_IDS, parse_cohort, stage_path

__version__ = "0.1.0"

_LAZY: dict[str, str] = {
    # robots and morphology
    "author_stage": "qwm_newton.robots.authoring",
    "read_robot_stage": "qwm_newton.robots.stage",
    "compute_mu_raw": "qwm_newton.morphology",
    "MorphologyNormalizer": "qwm_newton.morphology",
    "leave_one_out_zscores": "qwm_newton.morphology",
    # simulation
    "EnvConfig": "qwm_newton.sim.env",
    "HeteroLocomotionEnv": "qwm_newton.sim.env",
    "SceneConfig": "qwm_newton.sim.scene",
    "HeteroScene": "qwm_newton.sim.scene",
    # learning
    "QWMAgent": "qwm_newton.learning.world_model.agent",
    "QWMTrainConfig": "qwm_newton.learning.qwm_trainer",
    "train_qwm": "qwm_newton.learning.qwm_trainer",
    "PPOConfig": "qwm_newton.learning.ppo",
    "train_ppo": "qwm_newton.learning.ppo",
    "evaluate": "qwm_newton.eval.evaluate",
    "export_policy": "qwm_newton.eval.export",
    "load_checkpoint": "qwm_newton.learning.checkpoint",
}

__all__ = ["ROBOT_IDS", "QwmInputError", "parse_cohort", "stage_path", "__version__", *_LAZY]


def __getattr__(name: str):
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module 'qwm_newton' has no attribute '{name}'")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value
