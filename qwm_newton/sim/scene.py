"""The heterogeneous Newton scene: every robot of a cohort as separate worlds of one model.

One :class:`newton.solvers.SolverMuJoCo` (MuJoCo Warp, ``separate_worlds=True``) steps all worlds.
The stages share the canonical template (:mod:`qwm_newton.robots.template`), so MuJoCo Warp batches them
as one structure whose per-world fields (body frames, masses, inertias, collider sizes, joint
ranges) differ. Actuation is an explicit PD in a Warp kernel at the physics rate, with per-robot
gains and torque limits read from the stages and a per-env ``effort_scale``; where a stage gives a
DC-motor peak torque and a velocity limit, the torque also follows Isaac Lab's ``DCMotorCfg``
torque-speed curve.

Index tables (``q_start``, ``qd_start``, ``body_start`` per env; per-robot parameter rows) are built
once here; no other code computes offsets.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from qwm_newton.errors import QwmInputError
from qwm_newton.morphology.features import GRAVITY
from qwm_newton.robots import template as T
from qwm_newton.sim.warp_runtime import import_newton, import_warp

# Stance gains: each robot's factor k on its stage's PD gains is its RobotProfile.stance_gain_scale
# (qwm_newton/robots/profiles.py): the scene simulates stiffness x k and damping x sqrt(k) (the same damping
# ratio) and the profile's action scale / k. The stages carry the closest public PD configs (Isaac Lab's
# DC-motor configs, walk-these-ways' Go1, robot_lab's B2), with which no robot holds its default stance:
# with zero actions the bases sink 3-39 cm below touchdown height in 2 s (docs/environment.md, "Stance
# gains"); Isaac Lab itself drives ANYmal and Go1 with actuator networks, which are much stiffer. k is the
# smallest power of two with which the robot, from its default pose with zero actions, settles within 3 cm
# of its touchdown height in 2 s and stays there (tests/sim/test_stance.py). A robot outside the registry
# keeps its stage's gains; SceneConfig(stance_gains=False) does so for every robot.

SENSED_COLLIDERS: tuple[tuple[str, str], ...] = (
    (T.BASE_NAME, "collision_trunk"),
    *((f"{leg}_thigh", "collision_thigh") for leg in T.LEG_NAMES),
    *((f"{leg}_calf", "collision_calf") for leg in T.LEG_NAMES),
    *((f"{leg}_calf", T.FOOT_COLLIDER) for leg in T.LEG_NAMES),
)
"""Colliders whose contact force the scene measures per env: trunk, 4 thighs, 4 calves, 4 feet."""
NUM_SENSED = len(SENSED_COLLIDERS)
FIRST_FOOT = SENSED_COLLIDERS.index((f"{T.LEG_NAMES[0]}_calf", T.FOOT_COLLIDER))
FORCE_COLUMNS = (
    SENSED_COLLIDERS.index((T.BASE_NAME, "collision_trunk")),
    SENSED_COLLIDERS.index((f"{T.LEG_NAMES[0]}_thigh", "collision_thigh")),
    SENSED_COLLIDERS.index((f"{T.LEG_NAMES[0]}_calf", "collision_calf")),
    FIRST_FOOT,
)
"""Columns of :attr:`HeteroScene.contact_force` the state kernel reads: the trunk, and the first
(FL) thigh, calf and foot; leg ``l``'s collider is ``first + l`` (legs in ``template.LEG_NAMES`` order)."""


@dataclass(frozen=True)
class RobotModel:
    """What the scene needs of one robot, read from its stage through Newton's USD importer."""

    robot_id: str
    """Robot id (the stage's ``qwm:robotId``)."""
    stage: Path
    """Path of the stage."""
    total_mass: float
    """Sum of body masses (kg)."""
    base_mass: float
    """Mass of the base (trunk) body (kg)."""
    base_height: float
    """Nominal spawn base height (m)."""
    default_pos: np.ndarray
    """[12] default joint positions (rad), canonical order."""
    lower: np.ndarray
    """[12] lower joint limits (rad)."""
    upper: np.ndarray
    """[12] upper joint limits (rad)."""
    stiffness: np.ndarray
    """[12] PD stiffness (N m/rad)."""
    damping: np.ndarray
    """[12] PD damping (N m s/rad)."""
    effort_limit: np.ndarray
    """[12] torque limits (N m)."""
    saturation_effort: np.ndarray
    """[12] DC-motor peak torque (N m) of the torque-speed curve; NaN: none (ideal PD)."""
    velocity_limit: np.ndarray
    """[12] joint velocity limits (rad/s) of the torque-speed curve; NaN: none."""
    armature: np.ndarray
    """[12] joint armature (kg m^2) from the stage; NaN where the stage gives none."""
    touchdown_height: float
    """Base height (m) at which the lowest foot touches flat ground at the default pose."""
    foot_point: np.ndarray
    """[4, 3] foot point in each calf frame (m)."""
    foot_radius: np.ndarray
    """[4] foot sphere radius (m)."""
    thigh_capsule: np.ndarray
    """[4, 2, 3] thigh capsule segment end points in the thigh frame."""
    thigh_radius: np.ndarray
    """[4] thigh capsule radius."""
    calf_capsule: np.ndarray
    """[4, 2, 3] calf capsule segment end points in the calf frame."""
    calf_radius: np.ndarray
    """[4] calf capsule radius."""
    trunk_pose: np.ndarray
    """[7] trunk box pose in the base frame (p, q xyzw)."""
    trunk_half: np.ndarray
    """[3] trunk box half extents."""
    sensor_shapes: tuple[int, ...]
    """Local shape indices of the contact-sensed colliders, in :data:`SENSED_COLLIDERS` order."""
    builder: object
    """The Newton ModelBuilder holding this robot (one world's worth)."""


def _capsule_ends(xform, half_height: float) -> np.ndarray:
    from qwm_newton.robots.spatial import Transform

    t = Transform.from_pq(list(xform)[:3], list(xform)[3:7])
    return np.stack([t.apply([0.0, 0.0, -half_height]), t.apply([0.0, 0.0, half_height])])


def load_robot(stage: str | Path, usd=None) -> RobotModel:
    """Load one template stage with Newton's USD importer into a :class:`RobotModel` (``usd``: the stage
    already opened by :func:`~qwm_newton.robots.stage.open_stage`, so it is read once)."""
    newton = import_newton()
    stage = Path(stage)
    from qwm_newton.robots.stage import open_stage

    usd = open_stage(stage) if usd is None else usd
    root = usd.GetDefaultPrim()
    if root is None or not root.GetAttribute(T.ATTR_ROBOT_ID).IsValid():
        raise QwmInputError("not a qwm template stage (no default prim with qwm:robotId)", path=str(stage))
    robot_id = root.GetAttribute(T.ATTR_ROBOT_ID).Get()

    def joint_attr(name: str, attr: str) -> float:
        prim = usd.GetPrimAtPath(root.GetPath().AppendChild(T.JOINTS_SCOPE).AppendChild(name))
        a = prim.GetAttribute(attr) if prim else None
        return float(a.Get()) if a is not None and a.IsValid() and a.Get() is not None else float("nan")

    saturation = np.array([joint_attr(n, T.ATTR_SATURATION_EFFORT) for n in T.JOINT_NAMES])
    velocity_limit = np.array([joint_attr(n, T.ATTR_VELOCITY_LIMIT) for n in T.JOINT_NAMES])
    base_height = float(root.GetAttribute(T.ATTR_BASE_HEIGHT).Get())

    builder = newton.ModelBuilder()
    newton.solvers.SolverMuJoCo.register_custom_attributes(builder)
    builder.add_usd(usd, floating=True, enable_self_collisions=False)  # the stage opened (and checked) above
    if builder.body_count != T.NUM_BODIES or builder.joint_count != T.NUM_JOINTS + 1:
        raise QwmInputError(
            f"not the canonical template ({builder.body_count} bodies, {builder.joint_count} joints)", path=str(stage)
        )
    labels = [label.rsplit("/", 1)[-1] for label in builder.body_label]
    if labels != list(T.BODY_NAMES):
        raise QwmInputError(f"bodies out of template order: {labels}", path=str(stage))
    dofs = [builder.joint_qd_start[j + 1] for j in range(T.NUM_JOINTS)]
    coords = [builder.joint_q_start[j + 1] for j in range(T.NUM_JOINTS)]
    stiffness = np.array([builder.joint_target_ke[d] for d in dofs])
    damping = np.array([builder.joint_target_kd[d] for d in dofs])
    default_pos = np.array([builder.joint_target_q[c] for c in coords])
    armature = np.array([joint_attr(n, T.ATTR_ARMATURE) for n in T.JOINT_NAMES])
    # the scene drives joints with its own PD kernel: no MuJoCo actuators
    for d in dofs:
        builder.joint_target_ke[d] = 0.0
        builder.joint_target_kd[d] = 0.0
        builder.joint_target_mode[d] = int(newton.JointTargetMode.NONE)
    for c, q in zip(coords, default_pos, strict=True):
        builder.joint_q[c] = float(q)

    shapes = {}
    for s in range(builder.shape_count):
        name = builder.shape_label[s].rsplit("/", 1)[-1]
        body = labels[builder.shape_body[s]]
        shapes[(body, name)] = s
    trunk = shapes[(T.BASE_NAME, "collision_trunk")]
    feet, foot_r, thighs, thigh_r, calves, calf_r = [], [], [], [], [], []
    for leg in T.LEG_NAMES:
        s = shapes[(f"{leg}_calf", T.FOOT_COLLIDER)]
        feet.append(list(builder.shape_transform[s])[:3])
        foot_r.append(builder.shape_scale[s][0])
        s = shapes[(f"{leg}_thigh", "collision_thigh")]
        thighs.append(_capsule_ends(builder.shape_transform[s], builder.shape_scale[s][1]))
        thigh_r.append(builder.shape_scale[s][0])
        s = shapes[(f"{leg}_calf", "collision_calf")]
        calves.append(_capsule_ends(builder.shape_transform[s], builder.shape_scale[s][1]))
        calf_r.append(builder.shape_scale[s][0])
    return RobotModel(
        robot_id=robot_id,
        stage=stage,
        total_mass=float(sum(builder.body_mass)),
        base_mass=float(builder.body_mass[0]),
        base_height=base_height,
        default_pos=default_pos,
        lower=np.array([builder.joint_limit_lower[d] for d in dofs]),
        upper=np.array([builder.joint_limit_upper[d] for d in dofs]),
        stiffness=stiffness,
        damping=damping,
        effort_limit=np.array([builder.joint_effort_limit[d] for d in dofs]),
        saturation_effort=saturation,
        velocity_limit=velocity_limit,
        armature=armature,
        touchdown_height=float(root.GetAttribute(T.ATTR_TOUCH_HEIGHT).Get()),
        foot_point=np.array(feet),
        foot_radius=np.array(foot_r),
        thigh_capsule=np.array(thighs),
        thigh_radius=np.array(thigh_r),
        calf_capsule=np.array(calves),
        calf_radius=np.array(calf_r),
        trunk_pose=np.array(list(builder.shape_transform[trunk])),
        trunk_half=np.array(list(builder.shape_scale[trunk])),
        sensor_shapes=tuple(shapes[key] for key in SENSED_COLLIDERS),
        builder=builder,
    )


@dataclass(frozen=True)
class ControlGains:
    """How one robot's actions become torques in the scene: ``q* = default_pos + action_scale * a``,
    ``tau = stiffness (q* - q) - damping qd``, clipped to the effort limit (and the DC-motor curve)."""

    gain_scale: float
    """Factor k on the stage gains (1 without stance gains or for robots outside the cohort)."""
    stiffness: np.ndarray
    """[12] PD stiffness (N m/rad): the stage's x k."""
    damping: np.ndarray
    """[12] PD damping (N m s/rad): the stage's x sqrt(k)."""
    action_scale: float
    """Rad per unit action: the source config's / k (the same torque per unit action)."""
    default_pos: np.ndarray
    """[12] default joint positions (rad), canonical order."""
    effort_limit: np.ndarray
    """[12] torque limits (N m)."""

    @property
    def gait_shape(self) -> np.ndarray:
        """[12] the robot's gait shape (:func:`~qwm_newton.robots.gait_shape.gait_shape` of its default pose, simulated
        action scale and PD gains)."""
        from qwm_newton.robots.gait_shape import gait_shape

        return gait_shape(self.default_pos, self.action_scale, self.stiffness, self.damping)

    def as_json(self) -> dict:
        """Plain lists and floats (for exported policies' metadata)."""
        return {
            "gain_scale": float(self.gain_scale),
            "action_scale": float(self.action_scale),
            "stiffness": [float(v) for v in self.stiffness],
            "damping": [float(v) for v in self.damping],
            "default_joint_pos": [float(v) for v in self.default_pos],
            "effort_limit": [float(v) for v in self.effort_limit],
            "gait_shape": [float(v) for v in self.gait_shape],
        }


def control_gains(robot: RobotModel, stance_gains: bool = True) -> ControlGains:
    """The gains, action scale and limits the scene simulates for ``robot`` (its
    :class:`~qwm_newton.robots.profiles.RobotProfile`: stance-gain factor and action scale)."""
    from qwm_newton.robots.profiles import robot_profile

    profile = robot_profile(robot.robot_id, robot.total_mass)
    k = profile.stance_gain_scale if stance_gains else 1.0
    return ControlGains(
        gain_scale=k,
        stiffness=robot.stiffness * k,
        damping=robot.damping * np.sqrt(k),
        action_scale=profile.action_scale / k,
        default_pos=robot.default_pos.copy(),
        effort_limit=robot.effort_limit.copy(),
    )


def joint_armature(robot: RobotModel, gains: ControlGains, cfg: SceneConfig) -> np.ndarray:
    """[12] armature of the leg joints: the stage's, else ``cfg.default_armature``, and at least
    ``damping * physics_dt``, so the explicit PD's damping cannot flip a joint's velocity sign within
    a physics step (kd dt / I <= 1) however light the link (ANYmal-B's calf at 0.35 kg chattered)."""
    armature = np.where(np.isfinite(robot.armature), robot.armature, cfg.default_armature)
    return np.maximum(armature, gains.damping * cfg.physics_dt)


def assign_robots(num_envs: int, num_robots: int, seed: int) -> np.ndarray:
    """Balanced, seeded env -> robot assignment: counts differ by at most one."""
    if num_envs < num_robots:
        raise QwmInputError(f"--num-envs {num_envs} is smaller than the cohort ({num_robots} robots)")
    base = np.arange(num_envs) % num_robots
    return np.random.default_rng(seed).permutation(base).astype(np.int32)


@dataclass(frozen=True)
class SceneConfig:
    """Physics settings of the scene."""

    num_envs: int = 8
    """Number of environments (one Newton world each)."""
    seed: int = 0
    """Seed of the env -> robot assignment and of the start-up randomisation."""
    device: str = "cpu"
    """Warp device, "cpu" or "cuda:N"."""
    physics_dt: float = 0.005
    """Physics step (s)."""
    decimation: int = 4
    """Physics steps per control step (control at 1 / (dt * decimation) = 50 Hz)."""
    friction: float = 0.8
    """Sliding friction of every collider (the paper's static friction U(0.8, 0.8); MuJoCo has one coefficient)."""
    njmax: int = 160
    """Constraint rows per world for MuJoCo Warp."""
    nconmax: int = 48
    """Contacts per world for MuJoCo Warp."""
    use_cuda_graph: bool = True
    """Capture the decimated physics step in a CUDA graph (CUDA devices only)."""
    solver_iterations: int = 10
    """MuJoCo (Newton) solver iterations per physics step. Batched worlds iterate until the slowest
    converges, so a cap keeps a mixed batch (heavy robots with many contacts) from being paced
    by its hardest world."""
    ls_iterations: int = 20
    """Line-search iterations per solver iteration."""
    contact_sensing: str = "force"
    """"force": contacts are net contact forces above 1 N (Newton's SensorContact on MuJoCo's contacts,
    max over the physics steps of a control step, as Isaac Lab's contact-sensor history);
    "geometry": a collider touches when its lowest point is below the env's contact tolerance."""
    robot_assignment: tuple[int, ...] | None = None
    """Explicit env -> robot index (length num_envs); None: :func:`assign_robots` with ``seed``."""
    stance_gains: bool = True
    """Simulate each cohort robot's stage gains scaled by its profile's ``stance_gain_scale`` (so it holds its
    stance) and its action scale divided by the same factor (the same torque per unit action);
    False: the stage gains and the source action scales as they are."""
    default_armature: float = 0.01
    """Joint armature (reflected rotor inertia, kg m^2) of leg joints whose stage gives none (the
    ANYmal URDFs and Spot; the Unitree MJCFs give 0.01, B2's 0.1); every joint also gets at least
    damping x physics_dt (:func:`joint_armature`)."""

    @property
    def control_dt(self) -> float:
        """Seconds per control step: ``physics_dt * decimation``."""
        return self.physics_dt * self.decimation


class HeteroScene:
    """Newton model, solver and state of a mixed-robot batch of worlds.

    Attributes documented here are stable API for the environment:

    * ``robots``: list of :class:`RobotModel`, index = robot index.
    * ``robot_index``: Warp int32 array ``[num_envs]``; ``robot_index_np`` its NumPy copy.
    * ``q_start``, ``qd_start``, ``body_start``: Warp int32 ``[num_envs]`` index tables.
    * per-robot Warp arrays ``default_pos``, ``lower``, ``upper``, ``stiffness``, ``damping``,
      ``effort_limit`` (``[num_robots, 12]``), ``action_scale`` (``[num_robots]``), collider tables.
    * ``target`` ``[num_envs, 12]`` joint targets the PD tracks; ``torque`` the last realised torque;
      ``effort_scale`` ``[num_envs]`` multiplies the torque (default 1).
    """

    def __init__(self, robots: list[RobotModel], cfg: SceneConfig):
        newton = import_newton()
        wp = import_warp()
        self.wp = wp
        self.cfg = cfg
        self.robots = robots
        self.device = wp.get_device(cfg.device)
        self.num_envs = cfg.num_envs
        self.num_robots = len(robots)
        if cfg.robot_assignment is None:
            self.robot_index_np = assign_robots(cfg.num_envs, self.num_robots, cfg.seed)
        else:
            self.robot_index_np = np.asarray(cfg.robot_assignment, dtype=np.int32)
            if self.robot_index_np.shape != (cfg.num_envs,) or not (
                (self.robot_index_np >= 0) & (self.robot_index_np < self.num_robots)
            ).all():
                raise QwmInputError(f"robot_assignment must hold {cfg.num_envs} robot indices in [0, {self.num_robots})")

        control = [control_gains(r, cfg.stance_gains) for r in robots]
        self.control_gains = tuple(control)
        """Each robot's :class:`ControlGains` as simulated (scene robot order)."""
        for robot, gains in zip(robots, control, strict=True):
            for j, value in enumerate(joint_armature(robot, gains, cfg)):
                robot.builder.joint_armature[robot.builder.joint_qd_start[j + 1]] = float(value)
        scene = newton.ModelBuilder()
        newton.solvers.SolverMuJoCo.register_custom_attributes(scene)
        for r in self.robot_index_np:
            robot = robots[r]
            scene.add_world(robot.builder, xform=wp.transform(wp.vec3(0.0, 0.0, robot.base_height), wp.quat_identity()))
        scene.add_ground_plane()
        for s in range(scene.shape_count):
            scene.shape_material_mu[s] = cfg.friction
        self.model = scene.finalize(device=self.device)
        self.model.set_gravity((0.0, 0.0, -GRAVITY))
        import warnings

        with warnings.catch_warnings():
            # known and documented: Newton 1.8 declares mujoco ~=3.17 while the pinned 4.0.x works
            warnings.filterwarnings("ignore", message="MuJoCo dependency version mismatch")
            self.solver = self._make_solver(newton, cfg)
        self._silence_capped_linesearch_warning()
        if cfg.contact_sensing not in ("force", "geometry"):
            raise QwmInputError(f"contact_sensing must be 'force' or 'geometry', not '{cfg.contact_sensing}'")
        self.contact_force = wp.zeros((cfg.num_envs, NUM_SENSED), dtype=float, device=self.device)
        """Max net contact force (N) of each sensed collider over the last control step's physics steps."""
        self.foot_contact_history = wp.zeros((cfg.decimation, cfg.num_envs, T.NUM_LEGS), dtype=wp.int32, device=self.device)
        """Per physics step of the last control step: foot contact (net force > 1 N), for the foot timers."""
        self._sensor = self._contacts = self._observables = None
        if cfg.contact_sensing == "force":
            self._make_contact_sensor(newton, robots)
        self.state_0 = self.model.state()
        self.state_1 = self.model.state()
        self.control = self.model.control()
        newton.eval_fk(self.model, self.state_0.joint_q, self.state_0.joint_qd, self.state_0)

        q_start = self.model.joint_q_start.numpy()
        qd_start = self.model.joint_qd_start.numpy()
        per_world = T.NUM_JOINTS + 1
        self.q_start = wp.array(q_start[0 : per_world * self.num_envs : per_world].astype(np.int32), device=self.device)
        self.qd_start = wp.array(qd_start[0 : per_world * self.num_envs : per_world].astype(np.int32), device=self.device)
        self.body_start = wp.array((np.arange(self.num_envs) * T.NUM_BODIES).astype(np.int32), device=self.device)
        self.robot_index = wp.array(self.robot_index_np, dtype=wp.int32, device=self.device)

        def rows(name):
            return wp.array(np.stack([getattr(r, name) for r in robots]).astype(np.float32), device=self.device)

        self.default_pos = rows("default_pos")
        self.lower = rows("lower")
        self.upper = rows("upper")
        self.gain_scale = np.array([c.gain_scale for c in control])
        """[num_robots] factor k on each robot's stage gains (stiffness x k, damping x sqrt(k))."""
        self.stiffness_np = np.stack([c.stiffness for c in control])
        """[num_robots, 12] simulated PD stiffness (N m/rad)."""
        self.damping_np = np.stack([c.damping for c in control])
        """[num_robots, 12] simulated PD damping (N m s/rad)."""
        self.stiffness = wp.array(self.stiffness_np.astype(np.float32), device=self.device)
        self.damping = wp.array(self.damping_np.astype(np.float32), device=self.device)
        self.effort_limit = rows("effort_limit")
        # DC-motor torque-speed curve where the stage gives both a peak torque and a velocity limit;
        # elsewhere sat = effort limit and an unreachable speed, i.e. ideal PD with torque clipping
        sat = np.stack([r.saturation_effort for r in robots])
        vmax = np.stack([r.velocity_limit for r in robots])
        curve = np.isfinite(sat) & np.isfinite(vmax)
        effort = np.stack([r.effort_limit for r in robots])
        self.dc_motor = curve
        """[num_robots, 12] True where the joint follows the DC-motor torque-speed curve."""
        self.saturation_effort = wp.array(np.where(curve, sat, effort).astype(np.float32), device=self.device)
        self.velocity_limit = wp.array(np.where(curve, vmax, 1.0e9).astype(np.float32), device=self.device)
        self.base_height = wp.array(np.array([r.base_height for r in robots], dtype=np.float32), device=self.device)
        self.action_scale_np = np.array([c.action_scale for c in control])
        """[num_robots] simulated action scale (rad per unit action)."""
        self.action_scale = wp.array(self.action_scale_np.astype(np.float32), device=self.device)
        self.foot_point = wp.array(np.stack([r.foot_point for r in robots]).astype(np.float32), dtype=wp.vec3, device=self.device)
        self.foot_radius = rows("foot_radius")
        self.thigh_a = wp.array(np.concatenate([r.thigh_capsule[:, 0] for r in robots]).astype(np.float32), dtype=wp.vec3, device=self.device)
        self.thigh_b = wp.array(np.concatenate([r.thigh_capsule[:, 1] for r in robots]).astype(np.float32), dtype=wp.vec3, device=self.device)
        self.thigh_radius = rows("thigh_radius")
        self.calf_a = wp.array(np.concatenate([r.calf_capsule[:, 0] for r in robots]).astype(np.float32), dtype=wp.vec3, device=self.device)
        self.calf_b = wp.array(np.concatenate([r.calf_capsule[:, 1] for r in robots]).astype(np.float32), dtype=wp.vec3, device=self.device)
        self.calf_radius = rows("calf_radius")
        self.trunk_pose = wp.array(np.stack([r.trunk_pose for r in robots]).astype(np.float32), dtype=wp.transform, device=self.device)
        self.trunk_half = wp.array(np.stack([r.trunk_half for r in robots]).astype(np.float32), dtype=wp.vec3, device=self.device)
        from qwm_newton.sim.kernels.locomotion import CollisionGeometry, EnvLayout

        self.layout = EnvLayout()
        """Per env: free-joint offsets, base body and robot row, as the state kernel reads them."""
        for name in ("q_start", "qd_start", "body_start", "robot_index"):
            setattr(self.layout, name, getattr(self, name))
        self.collision_geometry = CollisionGeometry()
        """Per robot: the feet, thigh and calf capsules and the trunk box the state kernel tests for contact."""
        for name in ("foot_point", "foot_radius", "thigh_a", "thigh_b", "thigh_radius", "calf_a", "calf_b", "calf_radius",
                     "trunk_pose", "trunk_half"):
            setattr(self.collision_geometry, name, getattr(self, name))

        n = self.num_envs
        self.target = wp.zeros((n, T.NUM_JOINTS), dtype=float, device=self.device)
        self.torque = wp.zeros((n, T.NUM_JOINTS), dtype=float, device=self.device)
        self.effort_scale = wp.ones(n, dtype=float, device=self.device)
        # nominal inertial parameters of every body, restored before each randomisation
        self.nominal_body_mass = self.model.body_mass.numpy().copy()
        self.nominal_body_com = self.model.body_com.numpy().copy()
        self.nominal_body_inertia = self.model.body_inertia.numpy().copy()
        self.nominal_body_inv_inertia = self.model.body_inv_inertia.numpy().copy()
        self._graph = None

    def _make_solver(self, newton, cfg: SceneConfig):
        """One MuJoCo Warp solver over all worlds (separate_worlds), with the configured limits."""
        return newton.solvers.SolverMuJoCo(
            self.model,
            separate_worlds=True,
            njmax=cfg.njmax,
            nconmax=cfg.nconmax,
            disable_contacts=False,
            iterations=cfg.solver_iterations,
            ls_iterations=cfg.ls_iterations,
        )

    def _make_contact_sensor(self, newton, robots: list[RobotModel]) -> None:
        from newton.sensors import SensorContact

        starts = self.model.shape_world_start.numpy()
        shapes = [int(starts[w]) + local for w, r in enumerate(self.robot_index_np) for local in robots[r].sensor_shapes]
        self._sensor = SensorContact(self.model, sensing_shapes=shapes, request_contact_attributes=False)
        self._contacts = newton.Contacts(self.solver.get_max_contact_count(), 0, device=self.device)
        self._observables = self.solver.observables(kinds=self._sensor.solver_observable_kinds, contacts=self._contacts)

    def _silence_capped_linesearch_warning(self) -> None:
        # The line-search cap (SceneConfig.ls_iterations) is deliberate; MuJoCo Warp would print a
        # warning every step it is reached. Other overflow warnings (contacts, constraints) stay on.
        import mujoco_warp as mjw

        opt = self.solver.mjw_model.opt
        opt.warn_overflow = int(opt.warn_overflow) & ~int(mjw.OverflowType.LS_ITERATIONS)

    # ------------------------------------------------------------------ physics

    def world_masses(self) -> np.ndarray:
        """Total mass of each world (kg), from the live model."""
        return self.model.body_mass.numpy().reshape(self.num_envs, T.NUM_BODIES).sum(axis=1)

    def set_base_inertial_offsets(
        self, added_mass: np.ndarray, com_shift: np.ndarray, added_inertia: np.ndarray | None = None
    ) -> None:
        """Set each env's base mass to nominal + ``added_mass[e]``, its COM to nominal + ``com_shift[e]`` and its
        inertia tensor (about its COM, body frame) to nominal + ``added_inertia[e]`` [3, 3] (None: nominal, Isaac
        Lab's ``randomize_rigid_body_mass`` default)."""
        newton = import_newton()
        mass = self.nominal_body_mass.copy()
        com = self.nominal_body_com.copy()
        inertia = self.nominal_body_inertia.copy()
        inv_inertia = self.nominal_body_inv_inertia.copy()
        base = np.arange(self.num_envs) * T.NUM_BODIES
        mass[base] += np.asarray(added_mass, dtype=np.float32)
        com[base] += np.asarray(com_shift, dtype=np.float32)
        if added_inertia is not None:  # only the changed tensors are inverted again: the others keep their bits
            added = np.asarray(added_inertia, dtype=np.float32)
            changed = base[np.any(added != 0.0, axis=(1, 2))]
            inertia[base] += added
            inv_inertia[changed] = np.linalg.inv(inertia[changed].astype(np.float64)).astype(np.float32)
        if np.any(mass[base] <= 0.0):
            raise QwmInputError("randomised base mass would be non-positive")
        self.model.body_mass.assign(mass)
        self.model.body_com.assign(com)
        inv = np.where(mass > 0, 1.0 / mass, 0.0).astype(np.float32)
        self.model.body_inv_mass.assign(inv)
        self.model.body_inertia.assign(inertia)
        self.model.body_inv_inertia.assign(inv_inertia)
        self.solver.notify_model_changed(newton.ModelFlags.BODY_INERTIAL_PROPERTIES)

    def _physics_step(self) -> None:
        from qwm_newton.sim.kernels.locomotion import max_contact_force, pd_torques, store_foot_contact
        from qwm_newton.sim.reward_config import CONTACT_FORCE_THRESHOLD  # imports Warp (kernels.rewards): here, not at the top

        wp = self.wp
        self.contact_force.zero_()
        for substep in range(self.cfg.decimation):
            wp.launch(
                pd_torques,
                dim=(self.num_envs, T.NUM_JOINTS),
                inputs=[
                    self.state_0.joint_q,
                    self.state_0.joint_qd,
                    self.q_start,
                    self.qd_start,
                    self.robot_index,
                    self.target,
                    self.stiffness,
                    self.damping,
                    self.effort_limit,
                    self.saturation_effort,
                    self.velocity_limit,
                    self.effort_scale,
                ],
                outputs=[self.control.joint_f, self.torque],
                device=self.device,
            )
            if self._sensor is None:
                self.solver.step(self.state_0, self.state_1, self.control, None, self.cfg.physics_dt)
            else:
                self.solver.step(
                    self.state_0, self.state_1, self.control, self._contacts, self.cfg.physics_dt,
                    observables=self._observables,
                )
                self._sensor.update(self.state_1, self._contacts, observables=self._observables)
                wp.launch(
                    max_contact_force,
                    dim=(self.num_envs, NUM_SENSED),
                    inputs=[self._sensor.total_force, NUM_SENSED],
                    outputs=[self.contact_force],
                    device=self.device,
                )
                wp.launch(
                    store_foot_contact,
                    dim=(self.num_envs, T.NUM_LEGS),
                    inputs=[self._sensor.total_force, NUM_SENSED, FIRST_FOOT, CONTACT_FORCE_THRESHOLD, substep],
                    outputs=[self.foot_contact_history],
                    device=self.device,
                )
            self.state_0, self.state_1 = self.state_1, self.state_0

    def step(self) -> None:
        """Advance one control step (``decimation`` physics steps), graph-captured on CUDA."""
        wp = self.wp
        if self.device.is_cuda and self.cfg.use_cuda_graph and self.cfg.decimation % 2 == 0:
            # an even number of state swaps leaves state_0 where the graph expects it
            if self._graph is None:
                self._physics_step()  # this step also compiles kernels and allocates outside the capture
                with wp.ScopedCapture(device=self.device) as capture:
                    self._physics_step()  # recorded, not executed
                self._graph = capture.graph
                return
            wp.capture_launch(self._graph)
        else:
            self._physics_step()
