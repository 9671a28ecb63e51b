"""The deployed baseline: :func:`load_ppo_policy` rebuilds a checkpoint's deterministic actor as a
:class:`PPOPolicy`, a callable from the env's observation TensorDict to actions. torch, tensordict
and rsl_rl are imported on use.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from qwm_newton.errors import QwmInputError
from qwm_newton.learning.checkpoint import Checkpoint, load_checkpoint
from qwm_newton.learning.ppo.config import ALGOS, PPOConfig, rsl_rl_train_cfg


class PPOPolicy:
    """Deterministic rsl_rl actor (the Gaussian's mean) as a callable ``policy(obs TensorDict) -> actions``."""

    def __init__(self, actor, obs_groups: list[str], device: str):
        self.actor = actor
        """The rsl_rl ``MLPModel``, or ``BoTModel`` for bot-ppo (``as_jit()`` / ``as_onnx()`` for export)."""
        self.obs_groups = list(obs_groups)
        """Observation groups the actor concatenates, in order (e.g. ``["policy", "morphology"]``)."""
        self.device = device

    def __call__(self, obs) -> Any:
        import torch

        with torch.inference_mode():
            inputs = {g: obs[g].to(self.device) for g in self.obs_groups}
            return self.actor(_as_tensordict(inputs))

    def reset(self, dones=None) -> None:
        """No recurrent state: nothing to reset."""


def _as_tensordict(groups: dict):
    from tensordict import TensorDict

    first = next(iter(groups.values()))
    return TensorDict(groups, batch_size=[first.shape[0]], device=first.device)


def load_ppo_policy(checkpoint: str | Path | Checkpoint, device: str = "cpu") -> tuple[PPOPolicy, Checkpoint]:
    """Rebuild the deterministic actor of a ``ppo``/``pme-ppo``/``specialist``/``bot-ppo`` checkpoint.

    Returns ``(policy, ckpt)``; ``policy(obs)`` takes the env's observation TensorDict (it reads the
    groups in ``policy.obs_groups``) and returns actions ``[num_envs, 12]``. A checkpoint of another
    algorithm raises :class:`QwmInputError`.
    """
    import torch
    from rsl_rl.utils import resolve_class

    ckpt = checkpoint if isinstance(checkpoint, Checkpoint) else load_checkpoint(checkpoint)
    where = None if isinstance(checkpoint, Checkpoint) else str(checkpoint)
    if ckpt.algo not in ALGOS:
        raise QwmInputError(f"a '{ckpt.algo}' checkpoint, not a PPO one ({', '.join(ALGOS)})", path=where)
    try:
        cfg = PPOConfig.from_dict(ckpt.config["ppo"])
        groups = ckpt.config["obs_groups"]
        dims = ckpt.config["obs_dims"]
        num_actions = int(ckpt.config["num_actions"])
        dummy = _as_tensordict({g: torch.zeros(1, int(dims[g])) for g in groups["actor"]})
        train_cfg = rsl_rl_train_cfg(ckpt.algo, cfg)
        actor_class, actor_cfg = resolve_class(train_cfg["actor"])
        actor = actor_class(dummy, {"actor": list(groups["actor"])}, "actor", num_actions, **actor_cfg)
        actor.load_state_dict(ckpt.state["actor"], strict=True)
    except (KeyError, TypeError, RuntimeError, ValueError) as exc:
        raise QwmInputError(f"PPO checkpoint is inconsistent ({type(exc).__name__}: {str(exc).splitlines()[0]})", path=where) from exc
    actor.to(device).eval()
    return PPOPolicy(actor, list(groups["actor"]), device), ckpt
