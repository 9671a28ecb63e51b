"""Velocity tracking on flat ground for a mixed cohort: the rsl_rl ``VecEnv`` over :class:`HeteroScene`.

Task, as the paper's appendix (Isaac Lab's flat-terrain velocity task per robot):

* control at 50 Hz (physics dt 0.005 s, decimation 4); actions are joint position targets
  ``q* = q_default + action_scale[robot] * a`` tracked by the scene's PD (scale and gains from
  :func:`qwm_newton.sim.scene.control_gains`);
* observation (48): base lin vel, base ang vel (body frame), projected gravity, command
  (vx, vy, wz), joint pos - default, joint vel, previous action; additive uniform noise (lin vel
  0.1, ang vel 0.2, gravity 0.05, joint pos 0.01, joint vel 1.5), off with ``observation_noise=False``;
* commands: vx, vy, wz each U(-1, 1), resampled every 10 s (Isaac Lab's ``resampling_time_range``)
  and at reset; 2 % of resampled commands are zero (Isaac Lab's ``rel_standing_envs``);
* rewards: :mod:`qwm_newton.sim.kernels.rewards` terms with each robot's weights
  (:mod:`qwm_newton.sim.reward_config`), each term multiplied by the control dt (0.02 s) as Isaac Lab's
  RewardManager does;
* contacts: net contact force above 1 N on the trunk, thighs, calves and feet (the scene's force
  sensor, max over the control step's physics steps; foot timers advance every physics step), or
  geometric with ``SceneConfig(contact_sensing="geometry")``;
* terminations: base (trunk) contact or tilt beyond ``max_tilt`` (terminal), and a time-out after
  1000 steps (20 s), reported in ``extras["time_outs"]``; a world whose state turns non-finite is
  reset and counted (``extras["episode"]["nonfinite_resets"]``), and never reaches an observation;
* randomisation (all seeded, ``randomize=False`` turns it off): added base mass (large robots
  U(-5, 5) kg, small U(-1, 3) kg) and base COM shift (U(+-0.05, +-0.05, +-0.01) m) at start-up;
  pushes adding U(-0.5, 0.5) m/s to the base x/y velocity every U(10, 15) s; at reset a base x/y
  offset U(-0.5, 0.5) m, yaw U(-pi, pi), base velocity U(-0.5, 0.5) (zero for the small Unitrees),
  joints at default x U(0.8, 1.2) (ANYmal, B2), nominal (small Unitrees) or default + U(-0.05, 0.05)
  rad (Spot and robots outside the cohort).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from rsl_rl.env import VecEnv

from qwm_newton.errors import QwmInputError
from qwm_newton.robots import template as T
from qwm_newton.robots.cohort import ROBOT_IDS, stage_path
from qwm_newton.robots.profiles import robot_profile
from qwm_newton.sim.observation import OBS_GROUPS
from qwm_newton.sim.reward_config import CONTACT_FORCE_THRESHOLD, RewardOverride, tracking_terms
from qwm_newton.sim.scene import FORCE_COLUMNS, HeteroScene, SceneConfig, load_robot

NUM_OBS = 48
NUM_ACTIONS = T.NUM_JOINTS

OBS_NOISE = {"lin_vel": 0.1, "ang_vel": 0.2, "gravity": 0.05, "command": 0.0, "joint_pos": 0.01, "joint_vel": 1.5, "action": 0.0}
"""Half-widths of the additive uniform observation noise per channel group (paper, tab:phys_rand)."""


def observation_noise_vector(noise: dict[str, float] = OBS_NOISE) -> np.ndarray:
    """The 48 per-channel noise half-widths in observation order."""
    return np.concatenate([np.full(n, noise[g], dtype=np.float32) for g, n in OBS_GROUPS])


def payload_inertia(trunk_mass: np.ndarray, payload_mass: np.ndarray, offset: np.ndarray) -> np.ndarray:
    """What a point payload ``payload_mass`` [n] at ``offset`` [n, 3] from the COM of a trunk of mass ``trunk_mass``
    [n] adds to the trunk's inertia tensor about the combined COM [n, 3, 3]: the parallel-axis term of the two
    bodies, m_r (|d|^2 I - d d^T) with the reduced mass m_r = M m / (M + m) (kg m^2)."""
    d = np.asarray(offset, dtype=np.float64)
    reduced = np.asarray(trunk_mass, dtype=np.float64) * payload_mass / (np.asarray(trunk_mass) + payload_mass)
    outer = np.einsum("ni,nj->nij", d, d)
    eye = np.einsum("n,ij->nij", np.einsum("ni,ni->n", d, d), np.eye(3))
    return (reduced[:, None, None] * (eye - outer)).astype(np.float32)


@dataclass(frozen=True)
class EnvConfig:
    """Configuration of :class:`HeteroLocomotionEnv`."""

    robots: tuple[str, ...] = ROBOT_IDS
    """Robot ids of the shipped cohort, or paths of template stages."""
    num_envs: int = 8
    """Number of parallel environments."""
    seed: int = 0
    """Seed of every random choice (assignment, randomisation, commands, noise)."""
    device: str = "cpu"
    """Warp/torch device."""
    episode_length_s: float = 20.0
    """Episode time-out (s): 1000 control steps."""
    observation_noise: bool = True
    """Add the paper's uniform observation noise (switch off for evaluation)."""
    randomize: bool = True
    """Domain randomisation (masses, COM, pushes, reset state)."""
    added_mass_large: tuple[float, float] = (-5.0, 5.0)
    """Added base mass of large robots (kg)."""
    added_mass_small: tuple[float, float] = (-1.0, 3.0)
    """Added base mass of small robots (A1, Go1, Go2) (kg)."""
    com_shift: tuple[float, float, float] = (0.05, 0.05, 0.01)
    """Half-widths of the base COM shift in x, y, z (m)."""
    push_velocity: float = 0.5
    """Half-width of the push velocity added to base x/y (m/s)."""
    push_interval_s: tuple[float, float] = (10.0, 15.0)
    """Time between pushes (s)."""
    reset_base_xy: float = 0.5
    """Half-width of the base x/y offset at reset (m)."""
    reset_base_velocity: float = 0.5
    """Half-width of the base velocity at reset (m/s, rad/s); 0 for the small Unitrees."""
    max_tilt: float = 1.0
    """Terminate when the base tilts more than this from upright (rad)."""
    contact_tolerance: float = 0.002
    """With ``scene.contact_sensing="geometry"``: a collider whose lowest point is below this height (m)
    touches the ground. (The default, force sensing, uses net contact force > 1 N.)"""
    command_resampling_s: tuple[float, float] = (10.0, 10.0)
    """Command resampling interval (s)."""
    robot_assignment: tuple[int, ...] | None = None
    """Explicit env -> robot index (length num_envs, e.g. a rank's share of a multi-GPU run,
    :func:`qwm_newton.learning.distributed.shard_assignment`); None: the balanced seeded assignment."""
    reward_overrides: tuple[RewardOverride, ...] = ()
    """Term weights replaced in the robots' weight sets (``qwm train --reward-weight``); empty: the paper's tables."""
    scene: SceneConfig = field(default_factory=SceneConfig)
    """Physics settings; its num_envs/seed/device are overridden by the fields above."""


def resolve_stage(robot: str) -> Path:
    """Robot id of the shipped cohort -> its stage; otherwise a path to a stage."""
    if robot in ROBOT_IDS:
        return stage_path(robot)
    path = Path(robot)
    if not path.is_file():
        raise QwmInputError(f"'{robot}' is neither a cohort robot ({', '.join(ROBOT_IDS)}) nor a stage file")
    return path


class HeteroLocomotionEnv(VecEnv):
    """rsl_rl ``VecEnv`` (a subclass of :class:`rsl_rl.env.VecEnv`) over a mixed-robot Newton scene.

    Attributes (the rsl_rl contract plus what the world model needs):

    * ``num_envs``, ``num_actions`` (12), ``num_obs`` (48), ``max_episode_length`` (1000),
      ``episode_length_buf`` (torch long ``[num_envs]``), ``device``, ``cfg``;
    * ``robot_ids`` (tuple, robot index -> id), ``robot_index`` (torch long ``[num_envs]``),
      ``mu`` (torch ``[num_envs, 10]``, normalised), ``mu_raw_by_robot`` (``[num_robots, 10]``);
    * ``gait_shape`` (torch ``[num_envs, 12]``) and ``gait_shape_by_robot`` (``[num_robots, 12]``): each robot's
      per-joint gains of a trot generator written in Go1's units (:mod:`qwm_newton.robots.gait_shape`);
    * ``is_first`` (torch bool ``[num_envs]``): the current observation starts an episode;
    * ``effort_scale`` (torch ``[num_envs]``, default 1): multiplies the realised torque (test-time
      torque attenuation without touching mu or the stage);
    * ``term_names``: reward term names (log keys).

    ``get_observations()`` and ``step()`` return a TensorDict with groups ``policy`` (noisy 48-dim
    observation), ``critic`` (the noiseless observation, privileged), ``morphology`` (mu) and ``gait_shape``
    (robot facts a policy's trot generator reads, not observations; rsl_rl's policies ignore the group).
    ``step()``'s extras hold ``time_outs`` and ``terminated`` (bool ``[num_envs]``), ``tracking_reward``
    (``[num_envs]``, the two velocity-tracking terms' share of the returned reward, zero where the reward is),
    ``tracking_fraction`` (``[num_envs, 2]``, this step's linear-velocity and yaw tracking terms over their
    weight × dt: the unweighted kernels, 1 at perfect tracking, Spot's ramped linear term more above its ramp
    speed; the per-step form of the episodes' ``tracking/<robot>/*``),
    ``log`` (scalars
    for rsl_rl's logger, keys starting with "/"), and, on steps where an episode ended,
    ``episode`` (per-robot means) and ``final_observation`` (``[num_envs, 48]``, the observation
    each finished env ended on before its auto-reset; rows of other envs equal the returned obs).
    """

    def __init__(self, cfg: EnvConfig, mu_normalizer=None):
        import torch

        from qwm_newton.sim import reward_config as reward_cfg
        from qwm_newton.sim.kernels import commands as cmd_k
        from qwm_newton.sim.kernels.rewards import TERM_NAMES
        from qwm_newton.sim.warp_runtime import import_warp

        wp = import_warp()
        self.wp = wp
        self.cfg = cfg
        from qwm_newton.robots.stage import open_stage

        stages = [resolve_stage(r) for r in cfg.robots]
        usds = [open_stage(s) for s in stages]  # each stage is opened once: for the scene and for mu
        robots = [load_robot(s, u) for s, u in zip(stages, usds, strict=True)]
        assignment = cfg.robot_assignment if cfg.robot_assignment is not None else cfg.scene.robot_assignment
        overrides = {"num_envs": cfg.num_envs, "seed": cfg.seed, "device": cfg.device, "robot_assignment": assignment}
        scene_cfg = dataclasses.replace(cfg.scene, **overrides)
        self.scene = HeteroScene(robots, scene_cfg)
        self.robot_ids = tuple(r.robot_id for r in robots)
        self.profiles = tuple(robot_profile(r.robot_id, r.total_mass) for r in robots)
        """Each robot's :class:`~qwm_newton.robots.profiles.RobotProfile` (the registry's, or derived from its
        stage's mass for a robot outside it), in robot-index order."""
        self.num_envs = cfg.num_envs
        self.num_actions = NUM_ACTIONS
        self.num_obs = NUM_OBS
        self.control_dt = scene_cfg.control_dt
        self.max_episode_length = int(round(cfg.episode_length_s / self.control_dt))
        dev = self.scene.device
        self.device = str(wp.device_to_torch(dev))
        self.term_names = TERM_NAMES
        n = self.num_envs

        # morphology
        from qwm_newton.morphology import MorphologyNormalizer, compute_mu_raw
        from qwm_newton.robots.stage import read_robot_stage

        features = [compute_mu_raw(read_robot_stage(s, u)) for s, u in zip(stages, usds, strict=True)]
        self.mu_raw_by_robot = np.stack([f.as_array() for f in features]).astype(np.float32)
        self.mu_normalizer = mu_normalizer or MorphologyNormalizer.fit(features)
        normalised = [self.mu_normalizer.transform(f) for f in features]
        self.mu_by_robot = np.stack([m for m, _ in normalised]).astype(np.float32)
        self.mu_out_of_range = np.stack([o for _, o in normalised])
        """[num_robots, 10] True where a robot's raw feature lies outside the normaliser's cohort range."""

        def zeros(shape, dtype=float):
            return wp.zeros(shape, dtype=dtype, device=dev)

        self._action = zeros((n, NUM_ACTIONS))
        self._prev_action = zeros((n, NUM_ACTIONS))
        self._lin_vel_b = zeros(n, wp.vec3)
        self._ang_vel_b = zeros(n, wp.vec3)
        self._gravity_b = zeros(n, wp.vec3)
        self._base_height = zeros(n)
        self._joint_pos = zeros((n, NUM_ACTIONS))
        self._joint_pos_rel = zeros((n, NUM_ACTIONS))
        self._joint_vel = zeros((n, NUM_ACTIONS))
        self._prev_joint_vel = zeros((n, NUM_ACTIONS))
        self._joint_acc = zeros((n, NUM_ACTIONS))
        self._foot_contact = zeros((n, 4), wp.int32)
        self._foot_height = zeros((n, 4))
        self._foot_vel_w = zeros((n, 4), wp.vec3)
        self._undesired = zeros(n, wp.int32)
        self._base_contact = zeros(n, wp.int32)
        self._non_finite = zeros(n, wp.int32)
        from qwm_newton.sim.kernels.locomotion import ContactSensing, StateFeatures

        self.features = StateFeatures()
        """The state kernel's outputs (Warp arrays, per env): base velocities and gravity in the base frame, base
        height, joint positions, velocities and accelerations, foot contacts, heights and velocities, undesired and
        base contacts, non-finite flags; see :class:`~qwm_newton.sim.kernels.locomotion.StateFeatures`."""
        for name, array in (
            ("base_lin_vel_b", self._lin_vel_b), ("base_ang_vel_b", self._ang_vel_b), ("projected_gravity_b", self._gravity_b),
            ("base_height", self._base_height), ("joint_pos", self._joint_pos), ("joint_pos_rel", self._joint_pos_rel),
            ("joint_vel", self._joint_vel), ("joint_acc", self._joint_acc), ("foot_contact", self._foot_contact),
            ("foot_height", self._foot_height), ("foot_vel_w", self._foot_vel_w), ("undesired_contact_count", self._undesired),
            ("base_contact", self._base_contact), ("non_finite", self._non_finite),
        ):
            setattr(self.features, name, array)
        self._contact_sensing = ContactSensing()
        self._contact_sensing.use_force = int(self.scene.cfg.contact_sensing == "force")
        self._contact_sensing.contact_force = self.scene.contact_force
        self._contact_sensing.force_columns = wp.vec4i(*FORCE_COLUMNS)
        self._contact_sensing.force_threshold = CONTACT_FORCE_THRESHOLD
        self._contact_sensing.contact_tolerance = self.cfg.contact_tolerance
        self._air = zeros((n, 4))
        self._contact_t = zeros((n, 4))
        self._last_air = zeros((n, 4))
        self._last_contact = zeros((n, 4))
        self._first_contact = zeros((n, 4), wp.int32)
        self._first_air = zeros((n, 4), wp.int32)
        from qwm_newton.sim.kernels.feet import FootTimers

        self._foot_timers = FootTimers()
        for name, array in (
            ("current_air_time", self._air), ("current_contact_time", self._contact_t), ("last_air_time", self._last_air),
            ("last_contact_time", self._last_contact), ("first_contact", self._first_contact), ("first_air", self._first_air),
        ):
            setattr(self._foot_timers, name, array)
        self._command = zeros(n, wp.vec3)
        self._command_time = zeros(n)
        self._command_rng = zeros(n, wp.uint32)
        self._terms = zeros((n, len(TERM_NAMES)))
        self._weighted = zeros((n, len(TERM_NAMES)))
        self._reward = zeros(n)
        self._obs = zeros((n, NUM_OBS))
        self._obs_clean = zeros((n, NUM_OBS))
        self._reset_mask = zeros(n, wp.int32)
        self._push_mask = zeros(n, wp.int32)
        self._episode_count = zeros(n, wp.int32)
        self._joint_default = wp.array(self.scene.default_pos.numpy()[self.scene.robot_index_np], device=dev)
        self._noise = wp.array(observation_noise_vector(), device=dev)
        self._weights_np = reward_cfg.reward_weight_matrix(self.profiles, cfg.reward_overrides)
        self._weights = wp.array(self._weights_np, device=dev)
        self.num_robots_in_env = len(self.robot_ids)
        self._families = wp.array(reward_cfg.reward_families(self.profiles), device=dev)
        self._reward_params = reward_cfg.reward_params()
        self._cmd_params = cmd_k.velocity_command_params(resampling_time=cfg.command_resampling_s)
        wp.launch(cmd_k.init_command_rng, dim=n, inputs=[cfg.seed], outputs=[self._command_rng], device=dev)

        # reset rules per robot (its profile's)
        resets = [p.reset for p in self.profiles]
        scale = np.array([r.joint_scale for r in resets], dtype=np.float32)
        self._joint_scale_range = wp.array(scale, dtype=wp.vec2, device=dev)
        self._joint_offset_range = wp.array(np.array([r.joint_offset for r in resets], dtype=np.float32), device=dev)
        vel = [cfg.reset_base_velocity if r.base_velocity else 0.0 for r in resets]
        self._base_vel_range = wp.array(np.array(vel, dtype=np.float32), device=dev)

        # torch views (zero-copy)
        to_t = wp.to_torch
        self.action_t = to_t(self._action)
        self.obs_t = to_t(self._obs)
        self.obs_clean_t = to_t(self._obs_clean)
        self.reward_t = to_t(self._reward)
        self.terms_t = to_t(self._weighted)
        self._tracking_pick_np = np.asarray([[TERM_NAMES.index(name) for name in tracking_terms(profile)] for profile in self.profiles])
        """Each robot's (linear-velocity, yaw) tracking-term columns of :attr:`terms_t` [num_robots, 2]."""
        most = np.take_along_axis(self._weights_np, self._tracking_pick_np, axis=1) * self.control_dt
        self._tracking_inverse_most_np = np.divide(1.0, most, out=np.zeros_like(most), where=most > 0.0)
        """1 / (weight x dt) of those columns (0 for a zero weight): a column's value times it is the term's kernel."""
        self._tracking_pick = torch.as_tensor(self._tracking_pick_np, dtype=torch.long, device=self.device)
        self._tracking_inverse_most = torch.as_tensor(self._tracking_inverse_most_np, dtype=torch.float32, device=self.device)
        self.effort_scale = to_t(self.scene.effort_scale)
        self._reset_mask_t = to_t(self._reset_mask)
        self._prev_action_t = to_t(self._prev_action)
        self._prev_joint_vel_t = to_t(self._prev_joint_vel)
        self._episode_count_t = to_t(self._episode_count)
        self.robot_index = torch.as_tensor(self.scene.robot_index_np, dtype=torch.long, device=self.device)
        self.mu = torch.as_tensor(self.mu_by_robot, device=self.device)[self.robot_index]
        self.gait_shape_by_robot = np.stack([gains.gait_shape for gains in self.scene.control_gains])
        """[num_robots, 12] each robot's gait shape (:attr:`~qwm_newton.sim.scene.ControlGains.gait_shape`)."""
        self.gait_shape = torch.as_tensor(self.gait_shape_by_robot, device=self.device)[self.robot_index]
        self.episode_length_buf = torch.zeros(n, dtype=torch.long, device=self.device)
        self.is_first = torch.ones(n, dtype=torch.bool, device=self.device)
        self._rng = np.random.default_rng(cfg.seed + 1)
        self._push_timer = self._rng.uniform(*cfg.push_interval_s, size=n)
        self._episode_return = torch.zeros(n, device=self.device)
        self._episode_terms = torch.zeros(n, len(TERM_NAMES), device=self.device)
        self._episode_steps = torch.zeros(n, device=self.device)
        """Steps each env's episode sums hold: its episode length unless the episode began before this env
        object (a random initial length, a resumed run); the tracking shares divide by it."""
        self._nonfinite_total = torch.zeros((), dtype=torch.long, device=self.device)
        self.payload_fraction = np.zeros(n, dtype=np.float32)
        self.payload_com_offset = np.zeros((n, 3), dtype=np.float32)
        if cfg.randomize:
            lo_hi = np.array([cfg.added_mass_small if p.small else cfg.added_mass_large for p in self.profiles])
            ri = self.scene.robot_index_np
            self._dr_added_mass = self._rng.uniform(lo_hi[ri, 0], lo_hi[ri, 1]).astype(np.float32)
            self._dr_com_shift = (self._rng.uniform(-1.0, 1.0, size=(n, 3)) * np.array(cfg.com_shift)).astype(np.float32)
        else:
            self._dr_added_mass = np.zeros(n, dtype=np.float32)
            self._dr_com_shift = np.zeros((n, 3), dtype=np.float32)
        self._apply_base_inertial()
        self._step_count = 0
        self.reset()

    # ---------------------------------------------------------------- helpers

    @property
    def added_base_mass(self) -> np.ndarray:
        """Start-up randomised added base mass per env (kg)."""
        return self._dr_added_mass.copy()

    @property
    def base_com_shift(self) -> np.ndarray:
        """Start-up randomised base COM shift per env (m)."""
        return self._dr_com_shift.copy()

    @property
    def foot_timers(self):
        """The per-foot gait timers of the last step (:class:`~qwm_newton.sim.kernels.feet.FootTimers`: Warp arrays
        [num_envs, 4] of the current and last air and contact times in s and the first-contact and first-air flags),
        which Isaac Lab keeps in its contact sensor's data. The env updates them in place every step: read, or copy
        with ``wp.to_torch(...).clone()``; do not write."""
        return self._foot_timers

    @property
    def reward_weights(self) -> np.ndarray:
        """The reward weights [robots in profile order, terms in ``TERM_NAMES`` order] the reward kernel applies, a copy."""
        return self._weights_np.copy()

    def _apply_base_inertial(self) -> None:
        robots = self.scene.robots
        ri = self.scene.robot_index_np
        total = np.array([robots[r].total_mass for r in ri], dtype=np.float32)
        base = np.array([robots[r].base_mass for r in ri], dtype=np.float32)
        payload = self.payload_fraction * total
        trunk = base + self._dr_added_mass
        com = self._dr_com_shift + (payload / (trunk + payload))[:, None] * self.payload_com_offset
        self.scene.set_base_inertial_offsets(
            self._dr_added_mass + payload, com, payload_inertia(trunk, payload, self.payload_com_offset)
        )

    def set_payload(self, fraction, com_offset=None) -> None:
        """Add ``fraction`` x nominal total mass to each env's trunk as a point mass at ``com_offset`` (m, base
        frame, from the trunk's COM): the trunk's mass, COM and inertia tensor change together
        (:func:`payload_inertia`), as the paper's payload study asks ("update the link inertia consistently")."""
        self.payload_fraction = np.broadcast_to(np.asarray(fraction, dtype=np.float32), (self.num_envs,)).copy()
        off = np.zeros(3) if com_offset is None else com_offset
        self.payload_com_offset = np.broadcast_to(np.asarray(off, dtype=np.float32), (self.num_envs, 3)).copy()
        self._apply_base_inertial()

    def set_commands(self, commands) -> None:
        """Replace every env's velocity command by ``commands`` [num_envs, 3] (vx, vy, wz in the base frame) and
        observe again, so that :meth:`get_observations` shows it (a scripted schedule, ``qwm play``). The env's
        own sampler still resamples on its timer: set the schedule's command before every step to hold it."""
        cmd = np.asarray(commands, dtype=np.float32)
        if cmd.shape != (self.num_envs, 3):
            raise ValueError(f"expected commands of shape ({self.num_envs}, 3), got {cmd.shape}")
        self._command.assign(cmd)
        self._observe()

    def set_policy_mu(self, mu_raw) -> None:
        """Show the policy the raw morphology vectors ``mu_raw`` [num_envs, 10] (normalised by the env's
        normaliser, in the ``morphology`` observation group and ``mu``) instead of each env's own robot's; the
        simulated robots are unchanged (the paper's mu-perturbation study). The robots' own vectors stay in
        :attr:`mu_raw_by_robot`."""
        import torch

        raw = np.asarray(mu_raw, dtype=np.float64)
        if raw.shape != (self.num_envs, self.mu_raw_by_robot.shape[1]):
            raise ValueError(f"expected mu_raw of shape ({self.num_envs}, {self.mu_raw_by_robot.shape[1]}), got {raw.shape}")
        normalised = np.stack([self.mu_normalizer.transform(row)[0] for row in raw]).astype(np.float32)
        self.mu.copy_(torch.as_tensor(normalised, device=self.device))

    def _launch(self, kernel, dim, inputs, outputs=()):
        self.wp.launch(kernel, dim=dim, inputs=inputs, outputs=list(outputs), device=self.scene.device)

    def compute_features(self) -> None:
        """Recompute :attr:`features` from the simulator state (every step does; a caller that changes the state or
        the contact forces by hand calls it before reading them)."""
        from qwm_newton.sim.kernels.locomotion import compute_state_features

        s = self.scene
        st = s.state_0
        self._launch(
            compute_state_features,
            self.num_envs,
            [
                st.joint_q, st.joint_qd, st.body_q, st.body_qd, s.model.body_com, s.layout, s.default_pos,
                s.collision_geometry, self._contact_sensing, self.control_dt, self._prev_joint_vel, self.features,
            ],
        )

    def _observe(self) -> None:
        from qwm_newton.sim.kernels.locomotion import compute_observations

        self._launch(
            compute_observations,
            self.num_envs,
            [
                self._lin_vel_b, self._ang_vel_b, self._gravity_b, self._command, self._joint_pos_rel,
                self._joint_vel, self._prev_action, self._noise, int(self.cfg.observation_noise),
                self.cfg.seed, self._step_count,
            ],
            [self._obs, self._obs_clean],
        )

    def _reset_envs(self, mask) -> None:
        """Reset the envs where the torch bool tensor ``mask`` is True (no host round trip)."""
        import torch

        from qwm_newton.sim.kernels import commands as cmd_k
        from qwm_newton.sim.kernels.feet import reset_foot_timers
        from qwm_newton.sim.kernels.locomotion import reset_robot_state

        s = self.scene
        self._reset_mask_t.copy_(mask.to(torch.int32))
        self._launch(
            reset_robot_state,
            self.num_envs,
            [
                self._reset_mask, s.robot_index, s.q_start, s.qd_start, s.default_pos, s.lower, s.upper,
                s.base_height, self._joint_scale_range, self._joint_offset_range, self._base_vel_range,
                self.cfg.reset_base_xy, int(self.cfg.randomize), self.cfg.seed, self._episode_count,
            ],
            [s.state_0.joint_q, s.state_0.joint_qd],
        )
        self._launch(
            reset_foot_timers,
            (self.num_envs, 4),
            [self._reset_mask],
            [self._air, self._contact_t, self._last_air, self._last_contact, self._first_contact, self._first_air],
        )
        self._launch(
            cmd_k.reset_velocity_commands,
            self.num_envs,
            [self._reset_mask, self._cmd_params, self._command_rng, self._command_time],
            [self._command],
        )
        keep = (~mask).to(torch.float32)[:, None]
        self.action_t.mul_(keep)
        self._prev_action_t.mul_(keep)
        self._prev_joint_vel_t.mul_(keep)
        self.episode_length_buf.masked_fill_(mask, 0)
        self._episode_return.masked_fill_(mask, 0.0)
        self._episode_terms.mul_(keep)
        self._episode_steps.masked_fill_(mask, 0.0)
        self._episode_count_t.add_(mask.to(torch.int32))
        self.is_first |= mask

    # ---------------------------------------------------------------- VecEnv

    def _obs_dict(self):
        import torch
        from tensordict import TensorDict

        # a world that blew up this step is reset before its observation is returned; the guard
        # below only catches values that are finite in the simulator but overflow in float32 math
        finite = torch.nan_to_num
        return TensorDict(
            {
                "policy": finite(self.obs_t, 0.0, 0.0, 0.0),
                "critic": finite(self.obs_clean_t, 0.0, 0.0, 0.0),
                "morphology": self.mu.clone(),
                "gait_shape": self.gait_shape,
            },
            batch_size=[self.num_envs],
            device=self.device,
        )

    def reset(self):
        """Reset every env; returns the observation TensorDict."""
        import torch

        self._reset_envs(torch.ones(self.num_envs, dtype=torch.bool, device=self.device))
        self.wp.to_torch(self._joint_vel).zero_()
        self._features_from_joints_only()
        self._observe()
        return self._obs_dict()

    def _features_from_joints_only(self) -> None:
        # after a reset the body poses are stale until the next physics step; joint-space features are exact
        self.compute_features()
        self.wp.to_torch(self._joint_acc).zero_()

    def get_observations(self):
        """The current observation TensorDict (``policy``, ``critic``, ``morphology``)."""
        return self._obs_dict()

    def privileged_state(self) -> dict:
        """Noiseless state for evaluation and open-loop prediction (torch tensors, copies)."""
        wp = self.wp
        st = self.scene.state_0
        q = wp.to_torch(st.joint_q).view(self.num_envs, T.NUM_JOINTS + 7)
        return {
            "obs": self.obs_clean_t.clone(),
            "base_pos": q[:, :3].clone(),
            "base_quat": q[:, 3:7].clone(),
            "base_lin_vel_b": wp.to_torch(self._lin_vel_b).clone(),
            "base_ang_vel_b": wp.to_torch(self._ang_vel_b).clone(),
            "command": wp.to_torch(self._command).clone(),
            "joint_pos": wp.to_torch(self._joint_pos).clone(),
            "joint_vel": wp.to_torch(self._joint_vel).clone(),
            "joint_torque": wp.to_torch(self.scene.torque).clone(),
            "foot_contact": wp.to_torch(self._foot_contact).clone(),
            "robot_index": self.robot_index.clone(),
            "mu": self.mu.clone(),
        }

    SIMULATOR_STATE_KEYS = ("joint_q", "joint_qd", "body_q", "body_qd", "warm_start", "command", "prev_action", "robot_index")
    """The entries of :meth:`simulator_state`."""

    def _simulator_arrays(self) -> tuple:
        st = self.scene.state_0
        return (st.joint_q, st.joint_qd, st.body_q, st.body_qd, self.scene.solver.mjw_data.qacc_warmstart, self._command,
                self._prev_action)

    def simulator_state(self) -> dict:
        """Copies (torch tensors) of what the next steps' physics and observation depend on besides the model, the
        PD targets and the episode bookkeeping: ``scene.state_0``'s ``joint_q``, ``joint_qd``, ``body_q`` and
        ``body_qd`` (flat Newton arrays), the MuJoCo solver's acceleration warm start (``warm_start``
        ``[num_envs, dofs]``; its constraint solve starts from it), the velocity ``command`` ``[num_envs, 3]``, the
        ``prev_action`` ``[num_envs, 12]`` the observation shows, and the ``robot_index`` of each env (checked, not
        copied). :meth:`set_simulator_state` puts it into another env of the same robots and env -> robot
        assignment (a second scene replaying this one's state: :mod:`qwm_newton.eval.analytical_mu`)."""
        arrays = [self.wp.to_torch(a) for a in self._simulator_arrays()] + [self.robot_index]
        return {key: a.clone() for key, a in zip(self.SIMULATOR_STATE_KEYS, arrays, strict=True)}

    def set_simulator_state(self, state: dict) -> None:
        """Overwrite this env's simulator state with ``state`` (:meth:`simulator_state` of an env of the same robots
        and assignment, else a ValueError), recompute :attr:`features` and observe again, so that
        :meth:`get_observations` shows the copied state. Episode lengths, timers and the reward bookkeeping are
        left as they are; the model (masses, ``effort_scale``) is this env's own."""
        import torch

        if set(state) != set(self.SIMULATOR_STATE_KEYS):
            raise ValueError(f"a simulator state has the entries {', '.join(self.SIMULATOR_STATE_KEYS)}, not {', '.join(state)}")
        if not torch.equal(state["robot_index"].to(self.robot_index.device), self.robot_index):
            raise ValueError("the simulator state comes from an env with another env -> robot assignment")
        for key, array in zip(self.SIMULATOR_STATE_KEYS, self._simulator_arrays(), strict=False):
            target = self.wp.to_torch(array)
            if tuple(state[key].shape) != tuple(target.shape):
                raise ValueError(f"simulator state '{key}' has shape {tuple(state[key].shape)}, this env's {tuple(target.shape)}")
            target.copy_(state[key].to(target.device, target.dtype))
        self.compute_features()
        self._observe()

    def step(self, actions):
        """Apply actions [num_envs, 12]; returns (obs, rewards, dones, extras) as rsl_rl expects."""
        import torch

        from qwm_newton.sim.kernels import commands as cmd_k
        from qwm_newton.sim.kernels.feet import update_foot_timers
        from qwm_newton.sim.kernels.locomotion import action_to_target, push_robots
        from qwm_newton.sim.kernels.rewards import compute_reward_terms, weighted_reward_sum

        s = self.scene
        n = self.num_envs
        self.is_first.zero_()  # in place: rsl_rl steps under torch.inference_mode
        self.action_t.copy_(torch.nan_to_num(actions.detach().to(self.device, torch.float32), 0.0, 0.0, 0.0))
        self._launch(action_to_target, (n, NUM_ACTIONS), [self._action, s.robot_index, s.default_pos, s.action_scale], [s.target])
        wp = self.wp
        wp.copy(self._prev_joint_vel, self._joint_vel)
        s.step()
        self._step_count += 1
        self.compute_features()
        timers = [self._air, self._contact_t, self._last_air, self._last_contact, self._first_contact, self._first_air]
        if s.cfg.contact_sensing == "force":
            # Isaac Lab updates its contact sensor every physics step: replay the control step's substeps
            history = s.foot_contact_history
            for k in range(s.cfg.decimation):
                self._launch(update_foot_timers, (n, 4), [history[k], s.cfg.physics_dt, self.control_dt], timers)
        else:
            self._launch(update_foot_timers, (n, 4), [self._foot_contact, self.control_dt, self.control_dt], timers)
        self._launch(cmd_k.step_velocity_commands, n, [self.control_dt, self._cmd_params, self._command_rng, self._command_time], [self._command])
        self._launch(
            compute_reward_terms,
            n,
            [
                self.features, self._command, self._joint_default, s.torque, self._action, self._prev_action, self._foot_timers,
                s.robot_index, self._families, self._reward_params,
            ],
            [self._terms],
        )
        self._launch(weighted_reward_sum, n, [self._terms, s.robot_index, self._weights, self.control_dt], [self._reward, self._weighted])
        wp.copy(self._prev_action, self._action)

        non_finite = wp.to_torch(self._non_finite).bool()
        reward = torch.where(non_finite, torch.zeros_like(self.reward_t), torch.nan_to_num(self.reward_t, 0.0, 0.0, 0.0))
        terms = torch.nan_to_num(self.terms_t, 0.0, 0.0, 0.0)
        rows = self.robot_index
        tracking_terms_now = torch.where(non_finite[:, None], 0.0, terms.gather(1, self._tracking_pick[rows]))
        tracking = tracking_terms_now.sum(-1)
        tracking_fraction = tracking_terms_now * self._tracking_inverse_most[rows]
        self.episode_length_buf += 1
        gravity_z = wp.to_torch(self._gravity_b)[:, 2]
        tilted = gravity_z > -float(np.cos(self.cfg.max_tilt))
        terminated = wp.to_torch(self._base_contact).bool() | tilted | non_finite
        time_outs = (self.episode_length_buf >= self.max_episode_length) & ~terminated
        dones = terminated | time_outs

        self._episode_return += reward
        self._episode_terms += terms
        self._episode_steps += 1.0
        extras = {"time_outs": time_outs.clone(), "terminated": terminated.clone(), "tracking_reward": tracking,
                  "tracking_fraction": tracking_fraction, "log": {}}
        self._nonfinite_total += non_finite.sum()
        extras["log"]["/nonfinite_resets"] = self._nonfinite_total
        any_done = bool(dones.any())  # the one host sync per step
        if any_done:
            # rsl_rl's logger reads extras["episode"] when present, else extras["log"]
            extras["episode"] = {**self._episode_summary(dones), "nonfinite_resets": self._nonfinite_total}

        # pushes
        if self.cfg.randomize:
            self._push_timer -= self.control_dt
            push = self._push_timer <= 0.0
            if push.any():
                self._push_mask.assign(push.astype(np.int32))
                self._launch(push_robots, n, [self._push_mask, s.qd_start, self.cfg.push_velocity, self.cfg.seed, self._step_count], [s.state_0.joint_qd])
                self._push_timer[push] = self._rng.uniform(*self.cfg.push_interval_s, size=int(push.sum()))

        if any_done:
            # the observation each finished episode ended on, before the auto-reset replaces it
            self._observe()
            extras["final_observation"] = torch.nan_to_num(self.obs_t, 0.0, 0.0, 0.0)
            self._reset_envs(dones)
            self._features_from_joints_only()
        self._observe()
        return self._obs_dict(), reward.clone(), dones.clone(), extras

    @property
    def nonfinite_resets(self) -> int:
        """Number of env resets caused by a non-finite state since construction."""
        return int(self._nonfinite_total)

    def _episode_summary(self, dones) -> dict[str, float]:
        """Mean episode return, length and per-term sums of the envs finishing now, per robot.

        Reduced on the device with one transfer to the host.
        """
        import torch

        r = self.num_robots_in_env
        idx = self.robot_index[dones]
        count = torch.zeros(r, device=self.device).index_add_(0, idx, torch.ones_like(idx, dtype=torch.float32))
        ret = torch.zeros(r, device=self.device).index_add_(0, idx, self._episode_return[dones])
        length = torch.zeros(r, device=self.device).index_add_(0, idx, self.episode_length_buf[dones].float())
        terms = torch.zeros(r, len(self.term_names), device=self.device).index_add_(0, idx, self._episode_terms[dones])
        summed = torch.zeros(r, device=self.device).index_add_(0, idx, self._episode_steps[dones])
        packed = torch.cat([count[:, None], ret[:, None], length[:, None], summed[:, None], terms], dim=1).cpu().numpy()
        out: dict[str, float] = {}
        for k, rid in enumerate(self.robot_ids):
            n = packed[k, 0]
            if n == 0:
                continue
            out[f"episode_return/{rid}"] = float(packed[k, 1] / n)
            out[f"episode_length/{rid}"] = float(packed[k, 2] / n)
            for j, name in enumerate(self.term_names):
                if self._weights_np[k, j] != 0.0:
                    out[f"reward_terms/{rid}/{name}"] = float(packed[k, 4 + j] / n)
            for kind, j, inverse_most in zip(("lin_vel", "yaw"), self._tracking_pick_np[k], self._tracking_inverse_most_np[k], strict=True):
                if inverse_most > 0.0:  # the sum over its most, kernel 1 at every summed step
                    out[f"tracking/{rid}/{kind}"] = float(packed[k, 4 + j] * inverse_most / packed[k, 3])
        return out

    def close(self) -> None:
        """Release nothing explicitly; present for the VecEnv-style interface."""
