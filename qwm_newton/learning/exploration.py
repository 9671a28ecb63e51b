"""Exploration for data collection: temporally correlated Gaussian draws, trot-phase oscillations (one stream per env),
and the envs a collection setting applies to.

An AR(1) (discretised Ornstein-Uhlenbeck) process with unit marginal variance,

    eps_t = rho * eps_{t-1} + sqrt(1 - rho^2) * xi_t,   xi_t ~ N(0, I),   eps_0 = xi_0,

restarted at every episode start. ``rho = 0`` gives the i.i.d. draws of an ordinary Gaussian policy; with
``rho > 0`` each draw keeps the same N(0, 1) marginal, so a policy's sample ``mean + std * eps_t`` keeps its
distribution at every step while the noise persists for about ``1 / (1 - rho)`` steps and moves the body
further (i.i.d. joint-target noise at 50 Hz mostly cancels out within a stride: issue 18's diagnosis; pink
noise, Eberhard et al., ICLR 2023, makes the same argument).
"""

from __future__ import annotations

import math

import torch


class CorrelatedNoise:
    """Per-env AR(1) standard-normal noise of ``shape`` [num_envs, dim] with correlation ``rho`` in [0, 1)."""

    def __init__(self, num_envs: int, dim: int, rho: float, device: torch.device | str = "cpu"):
        if not 0.0 <= rho < 1.0:  # NaN fails too
            raise ValueError(f"the noise correlation must lie in [0, 1), not {rho}")
        self.rho = rho
        self._eps = torch.zeros(num_envs, dim, device=device)
        self._started = torch.zeros(num_envs, dtype=torch.bool, device=device)

    def sample(self, is_first: torch.Tensor | None = None) -> torch.Tensor:
        """The next draw [num_envs, dim]; envs where ``is_first`` [num_envs] is true start a fresh stream."""
        xi = torch.randn_like(self._eps)
        fresh = ~self._started if is_first is None else (~self._started | is_first.to(self._eps.device).bool())
        carried = self.rho * self._eps + math.sqrt(1.0 - self.rho * self.rho) * xi
        self._eps = torch.where(fresh.unsqueeze(-1), xi, carried)
        self._started.fill_(True)
        return self._eps.clone()


def noise_levels(num_envs: int, largest: float, spread: bool, offset: int = 0, total: int | None = None) -> torch.Tensor:
    """The collection noise std of each env [num_envs]: ``largest`` for all, or with ``spread`` a population
    of levels evenly from 0 to ``largest`` over the ``total`` envs of the run (Ape-X's per-actor exploration
    levels), of which these are the envs ``offset .. offset + num_envs - 1`` (a rank's share)."""
    total = num_envs if total is None else total
    if not spread:
        return torch.full((num_envs,), float(largest))
    ids = torch.arange(offset, offset + num_envs, dtype=torch.float32)
    return largest * ids / max(total - 1, 1)


def share_per_robot(robot_index: torch.Tensor, share: float) -> torch.Tensor:
    """Envs [num_envs] bool chosen evenly within each robot's envs (in env order): of a robot's n envs, the j-th is
    chosen when floor((j + 1) share) > floor(j share), so round-down(n share) of them, spread out rather than in a
    block (the robots are interleaved over the envs, so a stride over all envs would miss some robots)."""
    if not 0.0 <= share <= 1.0:  # NaN fails too
        raise ValueError(f"the share must lie in [0, 1], not {share}")
    chosen = torch.zeros(robot_index.shape, dtype=torch.bool, device=robot_index.device)
    for robot in torch.unique(robot_index).tolist():
        ids = (robot_index == robot).nonzero().flatten()
        j = torch.arange(len(ids), dtype=torch.float64, device=robot_index.device)
        chosen[ids] = torch.floor((j + 1) * share) > torch.floor(j * share)
    return chosen


TROT_LEG_PHASE = (0.0, math.pi, math.pi, 0.0)
"""Phase of each leg (canonical order FL, FR, RL, RR: :data:`~qwm_newton.robots.template.LEG_NAMES`) in a trot:
the diagonal pairs FL/RR and FR/RL swing half a cycle apart."""

TROT_JOINT_PHASE = (None, 0.0, 0.5 * math.pi)
"""Phase of each joint kind of a leg (abduction, hip flexion, knee: :data:`~qwm_newton.robots.template.JOINT_KINDS`)
relative to its leg, for a forward trot: the knee leads the hip by a quarter cycle, so a foot traces a loop rather
than a line (the phase lag of central pattern generators); a backward trot lags it by as much. None: no oscillation
(the abduction joints)."""

TROT_TURN = 0.5
"""Largest left/right amplitude asymmetry of a trot: the left legs swing with (1 + d), the right with (1 - d) times
the env's amplitude, d drawn uniformly from [-TROT_TURN, TROT_TURN] per episode, so the trots turn both ways."""


class TrotNoise:
    """Per-env trot-phase oscillations [num_envs, 12] added to the collected actions: exploration that moves the legs
    as a gait does, where independent draws at the control rate mostly cancel out within a stride.

    Joint j = 3 leg + kind (canonical leg-major order) of env i gets ``amplitude_i (1 +- d_i) sin(2 pi f_i t dt + phi_i
    + TROT_LEG_PHASE[leg] + s_i TROT_JOINT_PHASE[kind])`` (+ d_i on the left legs, - on the right); the abduction
    joints get none. At every episode start each env draws its cadence f_i uniformly from ``hz``, its phase phi_i
    uniformly, its direction s_i = +1 or -1 (a forward or a backward trot) and its turn d_i (:data:`TROT_TURN`), so
    the replay holds strides of many cadences, in both directions, turning both ways. Open loop at amplitude 2.5
    Go1 trots forward at 0.27 m/s with s = +1 and backward at 0.47 m/s with s = -1 (1.5-4.5 Hz, no falls), though
    for less reward than standing earns (it wobbles and pays the action-rate penalties: ``bench/trot_prior.py``);
    Go1's PPO walker moves its joints at about 5 Hz with an action std of ~1 per joint, knees of diagonal legs
    correlated +0.5 and of side-by-side legs -0.4 (docs/notes.md, 2026-12-22). Nothing here is learnt: it is a prior
    on how legs move, not a policy, and the actor never sees it (it is added after the actor's sample; imagination
    samples without it)."""

    def __init__(
        self,
        amplitude: torch.Tensor,
        dt: float,
        hz: tuple[float, float] = (1.5, 4.5),
        generator: torch.Generator | None = None,
    ):
        if not 0.0 < hz[0] <= hz[1]:
            raise ValueError(f"the trot frequencies must satisfy 0 < low <= high, not {hz}")
        self.amplitude = amplitude.float()
        """Amplitude of each env's oscillation, in action units [num_envs]."""
        device = self.amplitude.device
        self.dt = float(dt)
        self.hz = (float(hz[0]), float(hz[1]))
        self._generator = generator
        joints = [(leg, k) for leg in range(4) for k in range(3)]
        self._leg_offset = torch.tensor([TROT_LEG_PHASE[leg] for leg, _ in joints], device=device)
        self._joint_offset = torch.tensor([TROT_JOINT_PHASE[k] or 0.0 for _, k in joints], device=device)
        self._moving = torch.tensor([TROT_JOINT_PHASE[k] is not None for _, k in joints], device=device)
        self._left = torch.tensor([1.0 if leg in (0, 2) else -1.0 for leg, _ in joints], device=device)  # FL, RL
        n = self.amplitude.shape[0]
        self._phase = torch.zeros(n, device=device)
        self._rate = torch.zeros(n, device=device)
        """Phase advance per control step, 2 pi f_i dt."""
        self.direction = torch.ones(n, device=device)
        """Each env's trot direction s_i [num_envs]: +1 forward, -1 backward."""
        self.turn = torch.zeros(n, device=device)
        """Each env's left/right amplitude asymmetry d_i [num_envs]."""
        self._started = torch.zeros(n, dtype=torch.bool, device=device)

    def _uniform(self, n: int) -> torch.Tensor:
        return torch.rand(n, generator=self._generator, device=self._generator.device if self._generator else "cpu").to(self._phase.device)

    def sample(self, is_first: torch.Tensor | None = None) -> torch.Tensor:
        """The oscillation of this step [num_envs, 12]; envs where ``is_first`` [num_envs] is true draw a new cadence,
        phase, direction and turn."""
        fresh = ~self._started if is_first is None else (~self._started | is_first.to(self._phase.device).bool())
        n = int(fresh.sum())
        if n:
            low, high = self.hz
            hz = low + (high - low) * self._uniform(n)
            self._rate[fresh] = 2.0 * math.pi * hz * self.dt
            self._phase[fresh] = 2.0 * math.pi * self._uniform(n)
            self.direction[fresh] = torch.where(self._uniform(n) < 0.5, -1.0, 1.0)
            self.turn[fresh] = TROT_TURN * (2.0 * self._uniform(n) - 1.0)
            self._started.fill_(True)
        angle = self._phase.unsqueeze(-1) + self._leg_offset + self.direction.unsqueeze(-1) * self._joint_offset
        gain = self.amplitude.unsqueeze(-1) * (1.0 + self.turn.unsqueeze(-1) * self._left)
        self._phase = torch.remainder(self._phase + self._rate, 2.0 * math.pi)
        return gain * torch.sin(angle) * self._moving
