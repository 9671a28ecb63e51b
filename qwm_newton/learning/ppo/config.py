"""The baselines' settings: :data:`ALGOS`, :class:`PPOConfig` (with ``bot-ppo``'s :class:`BoTConfig`) and its
:data:`PRESETS`, the per-robot Isaac Lab configs (:func:`isaaclab_flat_config`), the observation groups each
algorithm's networks read (:func:`obs_groups`) and the ``train_cfg`` dict handed to rsl_rl (:func:`rsl_rl_train_cfg`).

Light: imports neither torch nor rsl_rl, so ``--algo`` choices and configs are known without them.

Hyperparameters (:class:`PPOConfig`) are Isaac Lab's flat-terrain rsl_rl runner configurations,
``source/isaaclab_tasks/isaaclab_tasks/manager_based/locomotion/velocity/config/<robot>/agents/rsl_rl_ppo_cfg.py``
in isaac-sim/IsaacLab (``AnymalDFlatPPORunnerCfg`` and friends, read 2026): 24 steps per env and
iteration, actor and critic MLPs [128, 128, 128] with ELU, Gaussian actions with initial std 1.0,
no observation normalisation, value-loss coefficient 1.0 with the clipped value loss, clip 0.2,
5 epochs of 4 mini-batches, Adam at 1e-3 with the KL-adaptive schedule (desired KL 0.01), gamma
0.99, lambda 0.95, gradient-norm clip 1.0, save every 50 iterations. The entropy coefficient is
0.005 in ANYmal-B/C/D's files (the default here, used for the mixed cohort) and 0.01 in A1/Go1/Go2's;
Spot's flat file differs more ([512, 256, 128], value-loss coefficient 0.5, entropy 0.0025).
:func:`isaaclab_flat_config` returns the file of a given robot (B2 has none in Isaac Lab; it gets the
Unitree values). Isaac Lab trains these for 300 iterations of 4096 envs x 24 steps (29.5 M env steps),
starting from random episode lengths (``init_at_random_ep_len=True`` in its ``train.py``).

``bot-ppo`` keeps these PPO settings (PME-PPO's: the Body Transformer paper's A1 walking policy also
trains with rsl_rl's PPO and legged_gym's defaults, which Isaac Lab's flat config follows) and replaces
the two MLPs by Body Transformers (:class:`BoTConfig`, the architecture from the paper's code).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Literal

from qwm_newton.errors import QwmInputError

ALGOS: tuple[str, ...] = ("ppo", "pme-ppo", "specialist", "bot-ppo")
"""The model-free algorithms :mod:`qwm_newton.learning.ppo` trains."""


@dataclass(frozen=True)
class BoTConfig:
    """The Body Transformer actor and critic of ``bot-ppo`` (:mod:`qwm_newton.learning.ppo.bot`).

    Defaults: the Unitree A1 walking policy of Sferrazza et al. 2024, "Body Transformer: Leveraging Robot
    Embodiment for Policy Learning" (arXiv 2408.06316; its code's ``a1_walk/.../a1_field_config.py``,
    ``A1FieldCfgPPO.policy``: embedding 64, 2 heads, feed-forward 128, 8 layers), with the paper's BoT-Mix
    layout (its Isaac Gym humanoid PPO config, ``HumanoidBobTransformer.yaml``, has ``bias_type: mixed``)
    instead of that file's BoT-Hard (``is_mixed = False``).
    """

    embed_dim: int = 64
    """Width of every node token (BoT A1: 64)."""
    num_heads: int = 2
    """Attention heads per layer; must divide ``embed_dim`` (BoT A1: 2)."""
    feedforward_dim: int = 128
    """Hidden width of each layer's feed-forward block (BoT A1: 128)."""
    num_layers: int = 8
    """Transformer layers (BoT A1: 8; with ``mix``, 4 masked and 4 full)."""
    layout: Literal["mix", "hard"] = "mix"
    """``mix`` (BoT-Mix: masked and full layers alternate, the first masked) or ``hard`` (BoT-Hard: every layer
    masked by the kinematic graph)."""
    activation: Literal["relu", "gelu", "elu"] = "relu"
    """Activation of the feed-forward blocks (BoT: ReLU, PyTorch's transformer default; GELU is its other one)."""
    use_mu: bool = False
    """Append the morphology vector mu (the env's ``morphology`` group) to the base node's input, in actor
    and critic. Off by default: the paper's BoT-PPO reads proprioception only and infers the morphology."""

    def __post_init__(self) -> None:
        from qwm_newton.config_io import check_choices

        check_choices(self, "bot.")
        for name in ("embed_dim", "num_heads", "feedforward_dim", "num_layers"):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise QwmInputError(f"BoT config: {name} must be a positive integer, not {value!r}")
        if self.embed_dim % self.num_heads:
            raise QwmInputError(f"BoT config: num_heads {self.num_heads} does not divide embed_dim {self.embed_dim}")
        if not isinstance(self.use_mu, bool):
            raise QwmInputError(f"BoT config: use_mu must be true or false, not {self.use_mu!r}")

    def masked_layers(self) -> tuple[bool, ...]:
        """Per layer, whether its attention is restricted to the kinematic graph."""
        return tuple(self.layout == "hard" or i % 2 == 0 for i in range(self.num_layers))


@dataclass(frozen=True)
class PPOConfig:
    """rsl_rl runner, model and PPO settings. Defaults: Isaac Lab's ``AnymalDFlatPPORunnerCfg``."""

    # runner
    num_steps_per_env: int = 24
    """Env steps collected per env and iteration (Isaac Lab: 24)."""
    save_interval: int = 50
    """Write a checkpoint every this many iterations, and after the last (Isaac Lab: 50)."""
    keep_last: int = 5
    """Keep this many newest checkpoints in ``out`` (0 keeps all)."""
    init_at_random_ep_len: bool = True
    """Start every env at a random episode length to spread the time-outs (Isaac Lab's train.py: True)."""

    # actor and critic
    actor_hidden_dims: tuple[int, ...] = (128, 128, 128)
    """Hidden layer widths of the actor MLP (Isaac Lab flat: [128, 128, 128])."""
    critic_hidden_dims: tuple[int, ...] = (128, 128, 128)
    """Hidden layer widths of the critic MLP (Isaac Lab flat: [128, 128, 128])."""
    activation: str = "elu"
    """Activation of both MLPs (Isaac Lab: elu)."""
    init_noise_std: float = 1.0
    """Initial standard deviation of the Gaussian action distribution (Isaac Lab: 1.0)."""
    std_type: str = "scalar"
    """Parameterisation of the learned action std, ``scalar`` or ``log`` (rsl_rl default: scalar)."""
    actor_obs_normalization: bool = False
    """Empirical normalisation of the actor input (Isaac Lab flat: False)."""
    critic_obs_normalization: bool = False
    """Empirical normalisation of the critic input (Isaac Lab flat: False)."""
    privileged_critic: bool = False
    """Critic reads the noiseless ``critic`` group instead of ``policy`` (Isaac Lab: False, critic = policy obs)."""
    bot: BoTConfig = field(default_factory=BoTConfig)
    """The Body Transformer of ``bot-ppo`` (the other algorithms ignore it)."""

    # PPO
    value_loss_coef: float = 1.0
    """Weight of the value loss (Isaac Lab: 1.0; Spot: 0.5)."""
    use_clipped_value_loss: bool = True
    """Clip the value update like the policy ratio (Isaac Lab: True)."""
    clip_param: float = 0.2
    """PPO ratio clip (Isaac Lab: 0.2)."""
    entropy_coef: float = 0.005
    """Entropy bonus (Isaac Lab ANYmal-B/C/D: 0.005; A1/Go1/Go2: 0.01; Spot: 0.0025)."""
    num_learning_epochs: int = 5
    """Passes over each rollout (Isaac Lab: 5)."""
    num_mini_batches: int = 4
    """Mini-batches per pass (Isaac Lab: 4)."""
    learning_rate: float = 1.0e-3
    """Initial Adam learning rate (Isaac Lab: 1e-3)."""
    schedule: str = "adaptive"
    """``adaptive`` (KL-driven learning rate) or ``fixed`` (Isaac Lab: adaptive)."""
    gamma: float = 0.99
    """Discount (Isaac Lab: 0.99)."""
    lam: float = 0.95
    """GAE lambda (Isaac Lab: 0.95)."""
    desired_kl: float = 0.01
    """Target KL of the adaptive schedule (Isaac Lab: 0.01)."""
    max_grad_norm: float = 1.0
    """Gradient-norm clip of actor and critic (Isaac Lab: 1.0)."""
    normalize_advantage_per_mini_batch: bool = False
    """Normalise advantages per mini-batch instead of per rollout (Isaac Lab / rsl_rl default: False)."""
    optimizer: str = "adam"
    """Optimiser name understood by rsl_rl (Isaac Lab / rsl_rl default: adam)."""

    # console
    rsl_rl_console_log: bool = False
    """Print rsl_rl's per-iteration console block (off: only the Rich progress bar is shown)."""

    def to_dict(self) -> dict:
        """JSON-able form (tuples become lists; :mod:`qwm_newton.config_io`)."""
        from qwm_newton.config_io import to_dict

        return to_dict(self)

    @classmethod
    def from_dict(cls, data: Mapping) -> PPOConfig:
        """Inverse of :meth:`to_dict`; unknown keys raise :class:`QwmInputError`, missing keys take defaults."""
        from qwm_newton.config_io import from_dict

        return from_dict(cls, data, "PPO config")


PRESETS: dict[str, PPOConfig] = {
    "isaaclab": PPOConfig(),
    "tiny": PPOConfig(
        num_steps_per_env=4,
        save_interval=1,
        keep_last=3,
        actor_hidden_dims=(32, 32),
        critic_hidden_dims=(32, 32),
        num_learning_epochs=2,
        num_mini_batches=2,
        bot=BoTConfig(embed_dim=16, num_heads=2, feedforward_dim=32, num_layers=2),
    ),
}
"""``isaaclab``: the defaults above; ``tiny``: small nets and rollouts for CPU tests."""


def isaaclab_flat_config(robot: str | None = None, base: PPOConfig | None = None, total_mass: float | None = None) -> PPOConfig:
    """Isaac Lab's flat-terrain rsl_rl runner config for ``robot`` (None: the mixed-cohort default), from its
    profile's :class:`~qwm_newton.robots.profiles.PPOOverrides`.

    ANYmal-B/C/D and None: entropy 0.005 (``Anymal*FlatPPORunnerCfg``); A1, Go1, Go2: entropy 0.01
    (``UnitreeA1/Go1/Go2FlatPPORunnerCfg``); B2 (no Isaac Lab config): the Unitree values; Spot
    (``SpotFlatPPORunnerCfg``): [512, 256, 128] MLPs, value-loss coefficient 0.5, entropy 0.0025; a robot
    outside the registry (``total_mass`` given): its size class's values.
    """
    from qwm_newton.robots.profiles import PROFILES, robot_profile

    base = base or PPOConfig()
    ppo = (PROFILES["anymal_d"] if robot is None else robot_profile(robot, total_mass)).ppo
    config = dataclasses.replace(base, entropy_coef=ppo.entropy_coef)
    if ppo.hidden_dims is not None:
        config = dataclasses.replace(config, actor_hidden_dims=ppo.hidden_dims, critic_hidden_dims=ppo.hidden_dims)
    if ppo.value_loss_coef is not None:
        config = dataclasses.replace(config, value_loss_coef=ppo.value_loss_coef)
    return config


def obs_groups(algo: str, config: PPOConfig) -> dict[str, list[str]]:
    """rsl_rl ``obs_groups`` of ``algo``: which env observation groups the actor and the critic read."""
    check_algo(algo)
    critic_obs = "critic" if config.privileged_critic else "policy"
    if algo == "pme-ppo" or (algo == "bot-ppo" and config.bot.use_mu):
        return {"actor": ["policy", "morphology"], "critic": [critic_obs, "morphology"]}
    return {"actor": ["policy"], "critic": [critic_obs]}


def check_algo(algo: str) -> None:
    """Raise :class:`QwmInputError` unless ``algo`` is one of :data:`ALGOS`."""
    if algo not in ALGOS:
        raise QwmInputError(f"unknown model-free algorithm '{algo}' (known: {', '.join(ALGOS)})")


def _bot_model_cfg(bot: BoTConfig, readout: str) -> dict:
    """Constructor arguments of :class:`qwm_newton.learning.ppo.bot.BoTModel` (rsl_rl's ``resolve_class`` form)."""
    return {
        "class_name": "qwm_newton.learning.ppo.bot:BoTModel",
        "readout": readout,
        "embed_dim": bot.embed_dim,
        "num_heads": bot.num_heads,
        "feedforward_dim": bot.feedforward_dim,
        "masked_layers": list(bot.masked_layers()),
        "activation": bot.activation,
    }


def rsl_rl_train_cfg(algo: str, config: PPOConfig) -> dict:
    """The ``train_cfg`` dict of rsl_rl 5.x's ``OnPolicyRunner`` for ``algo`` and ``config``.

    ``bot-ppo``'s actor and critic are :class:`qwm_newton.learning.ppo.bot.BoTModel` (joint-token and pooled readouts),
    the others' rsl_rl's ``MLPModel``; the distribution and the PPO settings are the same for all.
    """
    check_algo(algo)
    distribution = {
        "class_name": "rsl_rl.modules.distribution:GaussianDistribution",
        "init_std": config.init_noise_std,
        "std_type": config.std_type,
    }
    if algo == "bot-ppo":
        actor = _bot_model_cfg(config.bot, "joints")
        critic = _bot_model_cfg(config.bot, "pool")
    else:
        actor = {"class_name": "rsl_rl.models:MLPModel", "hidden_dims": list(config.actor_hidden_dims), "activation": config.activation}
        critic = {"class_name": "rsl_rl.models:MLPModel", "hidden_dims": list(config.critic_hidden_dims), "activation": config.activation}
    actor.update(obs_normalization=config.actor_obs_normalization, distribution_cfg=distribution)
    critic.update(obs_normalization=config.critic_obs_normalization)
    algorithm = {
        "class_name": "rsl_rl.algorithms:PPO",
        "value_loss_coef": config.value_loss_coef,
        "use_clipped_value_loss": config.use_clipped_value_loss,
        "clip_param": config.clip_param,
        "entropy_coef": config.entropy_coef,
        "num_learning_epochs": config.num_learning_epochs,
        "num_mini_batches": config.num_mini_batches,
        "learning_rate": config.learning_rate,
        "schedule": config.schedule,
        "gamma": config.gamma,
        "lam": config.lam,
        "desired_kl": config.desired_kl,
        "max_grad_norm": config.max_grad_norm,
        "normalize_advantage_per_mini_batch": config.normalize_advantage_per_mini_batch,
        "optimizer": config.optimizer,
        "rnd_cfg": None,
        "symmetry_cfg": None,
    }
    return {
        "num_steps_per_env": config.num_steps_per_env,
        "save_interval": config.save_interval,
        "obs_groups": obs_groups(algo, config),
        "actor": actor,
        "critic": critic,
        "algorithm": algorithm,
        "logger": "tensorboard",
        "check_for_nan": True,
        "torch_compile_mode": None,
    }
