"""The Analytical-mu predictor (the paper's unmodeled-dynamics study): a rigid-body simulator of the nominal robot
used as an open-loop predictor, not a controller.

It is a second Newton scene of the same robots in the same env layout as the true env, at their nominal
parameters: the stages' masses, inertias, friction, joint damping, armature, PD gains, action scale and
torque limits, with no domain randomisation (added mass, COM shift, pushes), no observation noise, no torque
attenuation and no payload. It is never told a perturbation of the true env. Given the true env's simulator
state at some step (base pose and velocity and joint positions and velocities copied exactly, with the
contact solver's warm start, the command and the previous action:
:meth:`~qwm_newton.sim.env.HeteroLocomotionEnv.simulator_state`) it replays a recorded action sequence through
the same action -> joint target -> PD torque -> MuJoCo Warp path (:meth:`HeteroLocomotionEnv.step`), without
observation feedback, and returns the observations it predicts. On a true env that is itself nominal
(``randomize=False``, ``effort_scale`` 1, no payload) the prediction equals the true observations bit for bit;
copying the state without the warm start leaves differences of ~1e-6 that grow over the horizon.

The nominal twin never terminates on tilt or time-out (the true robot's episode decides which windows are
scored); where its base touches the ground it would be reset, and from then on its prediction holds the last
observation before the reset (counted in the returned ``fell``).
"""

from __future__ import annotations

import dataclasses
import math
from typing import TYPE_CHECKING

from qwm_newton.sim.observation import obs_channels

if TYPE_CHECKING:
    import torch


def nominal_twin(env):
    """A :class:`~qwm_newton.sim.env.HeteroLocomotionEnv` of ``env``'s robots, env -> robot assignment, scene settings
    and mu normaliser at nominal parameters: no domain randomisation, no observation noise, ``effort_scale`` 1, no
    payload, no tilt termination or time-out."""
    from qwm_newton.sim.env import HeteroLocomotionEnv

    cfg = dataclasses.replace(
        env.cfg,
        robot_assignment=tuple(int(r) for r in env.scene.robot_index_np),
        randomize=False,
        observation_noise=False,
        max_tilt=math.pi,  # tilted when gravity_z > -cos(pi) = 1: never
        episode_length_s=1.0e9,
    )
    return HeteroLocomotionEnv(cfg, mu_normalizer=env.mu_normalizer)


class AnalyticalMuPredictor:
    """Open-loop prediction by the nominal twin of a true env (module docstring).

    ``AnalyticalMuPredictor(env)`` builds the twin once; :meth:`predict` may be called for any number of
    windows of that env (or of another env of the same robots and assignment)."""

    def __init__(self, env):
        self.twin = nominal_twin(env)
        """The nominal env that simulates the predictions."""

    def predict(self, state: dict, actions: torch.Tensor, commands: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """``(observations [N, H, 48], fell [N] bool)``: the noiseless observations after each of the ``H`` recorded
        ``actions`` [N, H, 12], simulated from the true env's ``state`` (``simulator_state()`` taken when it observed
        the step the first action was chosen at). ``commands`` [N, H, 3], if given, is the true env's command at
        each predicted step, shown in the observation's command channels (an input, not a prediction: it changes
        nothing physical). ``fell``: the twin's base touched the ground within the window (its prediction then
        holds the observation before)."""
        import torch

        twin = self.twin
        if actions.dim() != 3 or actions.shape[0] != twin.num_envs or actions.shape[2] != twin.num_actions:
            raise ValueError(f"actions must be [{twin.num_envs}, H, {twin.num_actions}], not {tuple(actions.shape)}")
        n, horizon = actions.shape[0], actions.shape[1]
        if commands is not None and tuple(commands.shape) != (n, horizon, 3):
            raise ValueError(f"commands must be [{n}, {horizon}, 3], not {tuple(commands.shape)}")
        lo, hi = obs_channels("command")
        predicted = []
        fell = torch.zeros(n, dtype=torch.bool, device=twin.device)
        with torch.inference_mode():
            twin.set_simulator_state(state)
            for k in range(horizon):
                obs, _, dones, extras = twin.step(actions[:, k].to(twin.device))
                now = obs["critic"]
                if bool(dones.any()):
                    now = torch.where(dones[:, None], extras["final_observation"], now)
                if commands is not None:
                    twin.set_commands(commands[:, k].cpu().numpy())  # the next step starts from the true command
                    now = now.clone()
                    now[:, lo:hi] = commands[:, k].to(now.device, now.dtype)
                if predicted:
                    now = torch.where(fell[:, None], predicted[-1], now)
                predicted.append(now.clone())
                fell |= dones
        return torch.stack(predicted, 1), fell
