"""Model-free baselines on rsl-rl-lib: PPO, PME-PPO and the specialist PPO.

All three are rsl_rl's :class:`~rsl_rl.runners.OnPolicyRunner` + :class:`~rsl_rl.algorithms.PPO` with
:class:`~rsl_rl.models.MLPModel` actor and critic, run on :class:`~qwm_newton.env.HeteroLocomotionEnv`
through its ``VecEnv`` interface. They differ only in the scene and the observation groups the
networks read (rsl_rl's ``obs_groups``):

============  ====================================  ===================================  ===================
algo          actor input                           critic input                         scene
============  ====================================  ===================================  ===================
``ppo``       ``policy`` (48, noisy)                ``policy``                           the mixed cohort
``pme-ppo``   ``policy`` + ``morphology`` (mu, 10)  ``policy`` + ``morphology``          the mixed cohort
``specialist`` ``policy``                           ``policy``                           one robot
============  ====================================  ===================================  ===================

The critic reads what the actor reads, as in Isaac Lab's flat velocity tasks (their observation
manager defines only a ``policy`` group, so rsl_rl gives the critic the same noisy observation).
``PPOConfig(privileged_critic=True)`` swaps the critic's ``policy`` group for the noiseless
``critic`` group (PME-PPO's critic then reads ``critic`` + ``morphology``).

Modules, split as rsl_rl splits algorithms, runners and modules: :mod:`qwm_newton.ppo.config` (the
settings and their Isaac Lab sources; light, imported here), :mod:`qwm_newton.ppo.trainer` (training,
checkpoints, TensorBoard scalars, several processes) and :mod:`qwm_newton.ppo.policy` (the deployed
actor). The trainer's and the policy's names below load on first use, so ``import qwm_newton.ppo``
stays light (no torch, rsl_rl, warp or newton).
"""

from __future__ import annotations

import importlib

from qwm_newton.ppo.config import (
    ALGOS,
    PRESETS,
    PPOConfig,
    check_algo,
    isaaclab_flat_config,
    obs_groups,
    rsl_rl_train_cfg,
)

_LAZY: dict[str, str] = {
    "PPOTrainer": "qwm_newton.ppo.trainer",
    "train_ppo": "qwm_newton.ppo.trainer",
    "train_ppo_trainer": "qwm_newton.ppo.trainer",
    "PPOPolicy": "qwm_newton.ppo.policy",
    "load_ppo_policy": "qwm_newton.ppo.policy",
}

__all__ = [
    "ALGOS",
    "PRESETS",
    "PPOConfig",
    "check_algo",
    "isaaclab_flat_config",
    "obs_groups",
    "rsl_rl_train_cfg",
    *_LAZY,
]


def __getattr__(name: str):
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module 'qwm_newton.ppo' has no attribute '{name}'")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value
