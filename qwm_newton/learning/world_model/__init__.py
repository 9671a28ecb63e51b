"""Pure-PyTorch core of QWM: a mu-conditioned DreamerV3 world model and its actor-critic.

Importing this package imports torch; :mod:`qwm_newton` itself does not import it.
"""

from __future__ import annotations

from qwm_newton.learning.world_model.agent import AgentState, QWMAgent
from qwm_newton.learning.world_model.behavior import ActorCritic, ReturnNormalizer, lambda_returns
from qwm_newton.learning.world_model.config import (
    ABLATIONS,
    PRESETS,
    AblationConfig,
    ARNConfig,
    BehaviorConfig,
    EncoderConfig,
    EnsembleConfig,
    HeadsConfig,
    OptimConfig,
    ReplayConfig,
    RSSMConfig,
    WorldModelConfig,
    preset,
)
from qwm_newton.learning.world_model.distributions import TwoHot, UnimixCategorical, bounded_gaussian, symexp, symlog
from qwm_newton.learning.world_model.model import WorldModel, WorldModelOutput
from qwm_newton.learning.world_model.networks import DualTowerEncoder
from qwm_newton.learning.world_model.rssm import RSSM, ModelState

__all__ = [
    "ABLATIONS",
    "PRESETS",
    "RSSM",
    "ARNConfig",
    "AblationConfig",
    "ActorCritic",
    "AgentState",
    "BehaviorConfig",
    "DualTowerEncoder",
    "EncoderConfig",
    "EnsembleConfig",
    "HeadsConfig",
    "ModelState",
    "OptimConfig",
    "QWMAgent",
    "RSSMConfig",
    "ReplayConfig",
    "ReturnNormalizer",
    "TwoHot",
    "UnimixCategorical",
    "WorldModel",
    "WorldModelConfig",
    "WorldModelOutput",
    "bounded_gaussian",
    "lambda_returns",
    "preset",
    "symexp",
    "symlog",
]
