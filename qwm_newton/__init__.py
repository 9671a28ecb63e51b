"""qwm-newton: a morphology-conditioned world model for cross-embodiment quadruped locomotion.

The public API is a thin layer over the modules; heavy packages (pxr, torch, warp, newton) are
imported lazily, on first use of a name below, so ``import qwm_newton`` stays light.
"""

from __future__ import annotations

import importlib

from qwm_newton.cohort import ROBOT_IDS, parse_cohort, stage_path
from qwm_newton.errors import QwmInputError

__version__ = "0.1.0"

_LAZY: dict[str, str] = {
    # robots and morphology
    "author_stage": "qwm_newton.authoring",
    "read_robot_stage": "qwm_newton.robot_stage",
    "compute_mu_raw": "qwm_newton.morphology",
    "MorphologyNormalizer": "qwm_newton.morphology",
    "leave_one_out_zscores": "qwm_newton.morphology",
    # simulation
    "EnvConfig": "qwm_newton.env",
    "HeteroLocomotionEnv": "qwm_newton.env",
    "SceneConfig": "qwm_newton.scene",
    "HeteroScene": "qwm_newton.scene",
    # learning
    "QWMAgent": "qwm_newton.world_model.agent",
    "QWMTrainConfig": "qwm_newton.qwm_trainer",
    "train_qwm": "qwm_newton.qwm_trainer",
    "PPOConfig": "qwm_newton.ppo",
    "train_ppo": "qwm_newton.ppo",
    "evaluate": "qwm_newton.evaluation",
    "export_policy": "qwm_newton.export",
    "load_checkpoint": "qwm_newton.checkpoint",
}

__all__ = ["ROBOT_IDS", "QwmInputError", "parse_cohort", "stage_path", "__version__", *_LAZY]


def __getattr__(name: str):
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module 'qwm_newton' has no attribute '{name}'")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value
