"""Model-free baselines on rsl-rl-lib: PPO, PME-PPO, the specialist PPO and Body Transformer PPO.

All four are rsl_rl's :class:`~rsl_rl.runners.OnPolicyRunner` + :class:`~rsl_rl.algorithms.PPO`, run on
:class:`~qwm_newton.sim.env.HeteroLocomotionEnv` through its ``VecEnv`` interface, with the same PPO settings.
The first three have :class:`~rsl_rl.models.MLPModel` actor and critic; ``bot-ppo``'s are
:class:`qwm_newton.learning.ppo.bot.BoTModel` (Body Transformer, BoT-Mix: one token per body node, attention
along the template's kinematic graph; Sferrazza et al. 2024, arXiv 2408.06316). They differ in the
networks, the scene and the observation groups the networks read (rsl_rl's ``obs_groups``):

=============  ====================================  ===================================  ===================
algo           actor input                           critic input                         scene
=============  ====================================  ===================================  ===================
``ppo``        ``policy`` (48, noisy)                ``policy``                           the mixed cohort
``pme-ppo``    ``policy`` + ``morphology`` (mu, 10)  ``policy`` + ``morphology``          the mixed cohort
``specialist`` ``policy``                            ``policy``                           one robot
``bot-ppo``    ``policy`` (+ ``morphology`` with     ``policy`` (the same)                the mixed cohort
               ``BoTConfig.use_mu``, on the base
               token)
=============  ====================================  ===================================  ===================

The critic reads what the actor reads, as in Isaac Lab's flat velocity tasks (their observation
manager defines only a ``policy`` group, so rsl_rl gives the critic the same noisy observation).
``PPOConfig(privileged_critic=True)`` swaps the critic's ``policy`` group for the noiseless
``critic`` group (PME-PPO's critic then reads ``critic`` + ``morphology``).

Modules, split as rsl_rl splits algorithms, runners and modules: :mod:`qwm_newton.learning.ppo.config` (the
settings and their Isaac Lab sources; light, imported here), :mod:`qwm_newton.learning.ppo.trainer` (training,
checkpoints, TensorBoard scalars, several processes), :mod:`qwm_newton.learning.ppo.policy` (the deployed
actor) and :mod:`qwm_newton.learning.ppo.bot` (the Body Transformer model class, loaded by rsl_rl on use). The
trainer's and the policy's names below load on first use, so ``import qwm_newton.learning.ppo`` stays light (no
torch, rsl_rl, warp or newton).
"""

from __future__ import annotations

import importlib

from qwm_newton.learning.ppo.config import (
    ALGOS,
    PRESETS,
    BoTConfig,
    PPOConfig,
    check_algo,
    isaaclab_flat_config,
    obs_groups,
    rsl_rl_train_cfg,
)

_LAZY: dict[str, str] = {
    "PPOTrainer": "qwm_newton.learning.ppo.trainer",
    "train_ppo": "qwm_newton.learning.ppo.trainer",
    "train_ppo_trainer": "qwm_newton.learning.ppo.trainer",
    "PPOPolicy": "qwm_newton.learning.ppo.policy",
    "load_ppo_policy": "qwm_newton.learning.ppo.policy",
}

__all__ = [
    "ALGOS",
    "PRESETS",
    "BoTConfig",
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
        raise AttributeError(f"module 'qwm_newton.learning.ppo' has no attribute '{name}'")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value
