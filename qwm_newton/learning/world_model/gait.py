"""The policy's trot generator (:class:`~qwm_newton.learning.world_model.config.GaitConfig`): the joint targets are a
trot oscillation the actor modulates plus the actor's residual.

The generator is a pure function of the actor's output and the gait phase phi, so the same :class:`TrotGenerator`
composes the joint targets in the simulator (:meth:`QWMAgent.act`, which keeps each env's phase in its state), in
imagination (the phase of every rollout advancing from its start state's) and in an exported policy. The leg phases
are :class:`~qwm_newton.learning.exploration.TrotNoise`'s: with zero actor output and both amplitudes equal the
generator is TrotNoise's forward trot with no turn, at that amplitude and the configured cadence.
"""

from __future__ import annotations

import math

import torch
from torch import nn

from qwm_newton.learning.exploration import TROT_JOINT_PHASE, TROT_LEG_PHASE
from qwm_newton.learning.world_model.config import GaitConfig


class TrotGenerator(nn.Module):
    """Joint targets [..., 12] from actor outputs [..., 15] and gait phases [...] (canonical joint order, leg-major).

    Its tables are non-persistent buffers: they follow the module's device and are not part of a checkpoint (the
    config defines them)."""

    def __init__(self, config: GaitConfig):
        super().__init__()
        if config.kind != "trot":
            raise ValueError(f"TrotGenerator needs gait.kind='trot', not {config.kind!r}")
        self.hip_amplitude = float(config.hip_amplitude)
        """Hip-flexion amplitude at zero actor output."""
        self.knee_amplitude = float(config.knee_amplitude)
        """Knee amplitude at zero actor output."""
        self.abduction_amplitude = float(config.abduction_amplitude)
        """Abduction amplitude at zero actor output."""
        self.command_speed = float(config.command_speed)
        """Commanded forward speed at which the amplitudes are full (0: they do not follow the command)."""
        self.robot_shape = bool(config.robot_shape)
        """Whether the pattern is multiplied by each env's gait shape (:mod:`qwm_newton.robots.gait_shape`)."""
        self.lowest_scale = -1.0 if config.backward_trot else 0.0
        """Lower bound of the feedforward's scale s: -1 trots backward for a backward command, 0 stands."""
        self.rate = 2.0 * math.pi * config.hz * config.control_dt
        """Phase advance per control step (rad)."""
        joints = [(leg, kind) for leg in range(4) for kind in range(3)]
        self.register_buffer("leg_phase", torch.tensor([TROT_LEG_PHASE[leg] for leg, _ in joints]), persistent=False)
        """Each joint's leg phase [12]."""
        self.register_buffer("hip", torch.tensor([float(kind == 1) for _, kind in joints]), persistent=False)
        """1 on the hip-flexion joints [12]."""
        self.register_buffer("knee", torch.tensor([float(kind == 2) for _, kind in joints]), persistent=False)
        """1 on the knee joints [12]."""
        self.register_buffer("abduction", torch.tensor([float(kind == 0) for _, kind in joints]), persistent=False)
        """1 on the abduction joints [12]."""
        self.register_buffer("side", torch.tensor([1.0 if leg in (0, 2) else -1.0 for leg, _ in joints]), persistent=False)
        """+1 on the left legs (FL, RL), -1 on the right [12]."""
        self.knee_lead = TROT_JOINT_PHASE[2] - TROT_JOINT_PHASE[1]
        """How far the knee leads the hip in a forward trot (a quarter cycle)."""

    def advance(self, phase: torch.Tensor) -> torch.Tensor:
        """The phase one control step later, in [0, 2 pi)."""
        return torch.remainder(phase + self.rate, 2.0 * math.pi)

    def step_phase(self, previous: torch.Tensor, is_first: torch.Tensor) -> torch.Tensor:
        """The phase of this control step from the previous step's ``previous`` [N]: 0 where ``is_first`` [N] (every
        episode starts its gait at 0), else one step further."""
        return torch.where(is_first.bool(), torch.zeros_like(previous), self.advance(previous))

    @staticmethod
    def clock(phase: torch.Tensor) -> torch.Tensor:
        """The actor's and critic's view of the phase, (cos phi, sin phi) [..., 2]."""
        return torch.stack([torch.cos(phase), torch.sin(phase)], -1)

    @staticmethod
    def at_own_amplitudes(policy_action: torch.Tensor, keep: torch.Tensor) -> torch.Tensor:
        """Actor outputs ``policy_action`` [..., 15] with the three modulations (u_h, u_k, u_t) set to 0 where ``keep``
        [...] is true, the residual r as it was: there :meth:`joint_targets` trots at the generator's own amplitudes."""
        residual, modulations = policy_action[..., :12], policy_action[..., 12:]
        return torch.cat([residual, torch.where(keep.unsqueeze(-1), 0.0, modulations)], -1)

    def joint_targets(self, policy_action: torch.Tensor, phase: torch.Tensor, command: torch.Tensor | None = None,
                      shape: torch.Tensor | None = None) -> torch.Tensor:
        """``r + g * (1 + u_t side) ((A_h + u_h) H(phi) + (A_k + u_k) K(phi) + A_a A(phi))`` [..., 12] of actor outputs
        ``policy_action`` [..., 15] = (r [12], u_h, u_k, u_t) at phases ``phase`` [...] (the formula of
        :class:`~qwm_newton.learning.world_model.config.GaitConfig`); with a command feedforward
        (``command_speed`` > 0) A_h, A_k and A_a are scaled by |s|, s and max(s, 0), s = clip(vx / command_speed, 0, 1)
        (from -1 with ``backward_trot``) of the commands ``command`` [..., 3]. g is the robots' gait shape ``shape``
        [..., 12] (:func:`~qwm_newton.robots.gait_shape.gait_shape`) when ``robot_shape`` is on, else 1; None is the
        reference robot's, Go1's, all ones."""
        residual, u_hip, u_knee, u_turn = policy_action[..., :12], policy_action[..., 12:13], policy_action[..., 13:14], policy_action[..., 14:15]
        angle = phase.unsqueeze(-1).to(policy_action.dtype) + self.leg_phase
        hip_amplitude, knee_amplitude, abduction_amplitude = self.hip_amplitude, self.knee_amplitude, self.abduction_amplitude
        if self.command_speed > 0.0:
            if command is None:
                raise ValueError("this gait follows the command (gait.command_speed > 0); pass it")
            s = (command[..., 0:1].to(policy_action.dtype) / self.command_speed).clamp(self.lowest_scale, 1.0)
            hip_amplitude, knee_amplitude = hip_amplitude * s.abs(), knee_amplitude * s
            abduction_amplitude = abduction_amplitude * s.clamp(min=0.0)  # the forward trot's: none in a backward one
        hip = (hip_amplitude + u_hip) * torch.sin(angle) * self.hip
        knee = (knee_amplitude + u_knee) * torch.sin(angle + self.knee_lead) * self.knee
        abduction = -abduction_amplitude * self.side * torch.cos(angle) * self.abduction
        pattern = (1.0 + u_turn * self.side) * (hip + knee + abduction)
        if self.robot_shape and shape is not None:
            pattern = pattern * shape.to(pattern.dtype)
        return residual + pattern
