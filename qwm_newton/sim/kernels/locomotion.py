"""Warp kernels of the heterogeneous locomotion scene: actuation, state features, observations, resets.

Layout (the canonical template, see :mod:`qwm_newton.robots.template`): every world holds one robot with
13 bodies (base, then hip/thigh/calf per leg FL, FR, RL, RR), one free joint and 12 revolute joints.
Per env ``e`` the scene passes ``q_start[e]``/``qd_start[e]`` (offsets of the free joint in
``joint_q``/``joint_qd``; the 12 joint coordinates follow at ``+7``/``+6``) and ``body_start[e]``
(the base body; the calf of leg ``l`` is ``body_start + 3 + 3 l``). Per-robot parameters are rows of
``[num_robots, ...]`` arrays indexed by ``robot_index[e]``.

Frames and units: Newton's free-joint ``joint_q`` is (position, quaternion xyzw) of the base in the
world; its ``joint_qd`` is (linear, angular) velocity in the world frame. Body-frame quantities
rotate by the inverse base orientation. SI units throughout. Contacts are either net contact forces
(``use_force``: the scene's per-collider max force over the control step, columns trunk, 4 thighs,
4 calves, 4 feet, above ``force_threshold``, Isaac Lab's 1 N) or geometric on the flat ground plane
z = 0 (a collider touches when its lowest point is below ``contact_tolerance``).
"""

from __future__ import annotations

import warp as wp

from qwm_newton.robots import template as T

# the template's counts (defined once, in qwm_newton.robots.template), as Warp constants of these kernels
NUM_JOINTS = wp.constant(T.NUM_JOINTS)
NUM_FEET = wp.constant(T.NUM_LEGS)


@wp.struct
class EnvLayout:
    """Where each env's robot lives in Newton's flat arrays, and which robot it is (the scene's :attr:`layout`)."""

    q_start: wp.array(dtype=wp.int32)
    """Offset of env e's free joint in ``joint_q``."""
    qd_start: wp.array(dtype=wp.int32)
    """Offset of env e's free joint in ``joint_qd``."""
    body_start: wp.array(dtype=wp.int32)
    """Index of env e's base body (the calf of leg l is ``body_start + 3 + 3 l``)."""
    robot_index: wp.array(dtype=wp.int32)
    """Row of env e's robot in the per-robot arrays."""


@wp.struct
class CollisionGeometry:
    """Per-robot collider geometry the state kernel tests against the ground plane (the scene's
    :attr:`collision_geometry`); capsule end points are in the link frame, flattened as ``[robot * 4 + leg]``."""

    foot_point: wp.array2d(dtype=wp.vec3)
    """[robot, leg] foot sphere centre in the calf frame."""
    foot_radius: wp.array2d(dtype=float)
    """[robot, leg] foot sphere radius."""
    thigh_a: wp.array(dtype=wp.vec3)
    """Thigh capsule end point a."""
    thigh_b: wp.array(dtype=wp.vec3)
    """Thigh capsule end point b."""
    thigh_radius: wp.array2d(dtype=float)
    """[robot, leg] thigh capsule radius."""
    calf_a: wp.array(dtype=wp.vec3)
    """Calf capsule end point a."""
    calf_b: wp.array(dtype=wp.vec3)
    """Calf capsule end point b."""
    calf_radius: wp.array2d(dtype=float)
    """[robot, leg] calf capsule radius."""
    trunk_pose: wp.array(dtype=wp.transform)
    """[robot] trunk box pose in the base frame."""
    trunk_half: wp.array(dtype=wp.vec3)
    """[robot] trunk box half extents."""


@wp.struct
class ContactSensing:
    """How contacts are decided: net contact forces or geometry on the plane z = 0."""

    use_force: int
    """1: net contact forces above :attr:`force_threshold`; 0: geometric contacts."""
    contact_force: wp.array2d(dtype=float)
    """[env, collider] max net force over the control step (the scene's ``contact_force``)."""
    force_columns: wp.vec4i
    """Columns of the trunk and of leg 0's thigh, calf and foot (leg l at + l)."""
    force_threshold: float
    """N above which a sensed collider touches (Isaac Lab's 1 N)."""
    contact_tolerance: float
    """M below which a collider's lowest point touches the plane (geometric contacts)."""


@wp.struct
class StateFeatures:
    """What :func:`compute_state_features` writes: everything rewards, terminations and observations read
    (the env's :attr:`features`; per env, SI units, base-frame quantities rotated by the inverse base orientation)."""

    base_lin_vel_b: wp.array(dtype=wp.vec3)
    """Base linear velocity, base frame."""
    base_ang_vel_b: wp.array(dtype=wp.vec3)
    """Base angular velocity, base frame."""
    projected_gravity_b: wp.array(dtype=wp.vec3)
    """Unit gravity direction, base frame."""
    base_height: wp.array(dtype=float)
    """Base z."""
    joint_pos: wp.array2d(dtype=float)
    """Joint positions."""
    joint_pos_rel: wp.array2d(dtype=float)
    """Joint positions minus the robot's default pose."""
    joint_vel: wp.array2d(dtype=float)
    """Joint velocities."""
    joint_acc: wp.array2d(dtype=float)
    """Finite difference of joint velocity over one control step."""
    foot_contact: wp.array2d(dtype=wp.int32)
    """[env, leg] 1 where the foot touches."""
    foot_height: wp.array2d(dtype=float)
    """[env, leg] foot sphere centre z."""
    foot_vel_w: wp.array2d(dtype=wp.vec3)
    """[env, leg] foot point velocity, world frame."""
    undesired_contact_count: wp.array(dtype=wp.int32)
    """Thighs and calves touching."""
    base_contact: wp.array(dtype=wp.int32)
    """1 where the trunk touches."""
    non_finite: wp.array(dtype=wp.int32)
    """1 where the free joint's or a joint's state is not finite."""


@wp.func
def base_quat(joint_q: wp.array(dtype=float), q0: int) -> wp.quat:
    return wp.quat(joint_q[q0 + 3], joint_q[q0 + 4], joint_q[q0 + 5], joint_q[q0 + 6])


@wp.func
def capsule_lowest_z(body: wp.transform, a: wp.vec3, b: wp.vec3, radius: float) -> float:
    """Lowest world z of a capsule given by its segment end points ``a``, ``b`` in the body frame."""
    za = wp.transform_point(body, a)[2]
    zb = wp.transform_point(body, b)[2]
    return wp.min(za, zb) - radius


@wp.func
def box_lowest_z(body: wp.transform, box: wp.transform, half: wp.vec3) -> float:
    """Lowest world z of a box with pose ``box`` (in the body frame) and half extents ``half``."""
    t = wp.transform_multiply(body, box)
    lowest = float(1.0e9)
    for i in range(8):
        sx = float(1.0)
        sy = float(1.0)
        sz = float(1.0)
        if i % 2 == 1:
            sx = -1.0
        if (i // 2) % 2 == 1:
            sy = -1.0
        if i >= 4:
            sz = -1.0
        corner = wp.vec3(sx * half[0], sy * half[1], sz * half[2])
        lowest = wp.min(lowest, wp.transform_point(t, corner)[2])
    return lowest


@wp.func
def dc_motor_torque(command: float, qd: float, effort_limit: float, saturation: float, velocity_limit: float) -> float:
    """Isaac Lab's ``DCMotor`` clipping of a torque command at joint speed ``qd``:

    ``tau_max = clip(sat (1 - qd / v_max), 0, limit)``, ``tau_min = clip(sat (-1 - qd / v_max), -limit, 0)``.
    With ``saturation = effort_limit`` and a huge ``velocity_limit`` it is plain clipping to +-limit.
    """
    tau_max = wp.clamp(saturation * (1.0 - qd / velocity_limit), 0.0, effort_limit)
    tau_min = wp.clamp(saturation * (-1.0 - qd / velocity_limit), -effort_limit, 0.0)
    return wp.clamp(command, tau_min, tau_max)


@wp.kernel
def pd_torques(
    joint_q: wp.array(dtype=float),
    joint_qd: wp.array(dtype=float),
    q_start: wp.array(dtype=wp.int32),
    qd_start: wp.array(dtype=wp.int32),
    robot_index: wp.array(dtype=wp.int32),
    target: wp.array2d(dtype=float),
    stiffness: wp.array2d(dtype=float),
    damping: wp.array2d(dtype=float),
    effort_limit: wp.array2d(dtype=float),
    saturation_effort: wp.array2d(dtype=float),
    velocity_limit: wp.array2d(dtype=float),
    effort_scale: wp.array(dtype=float),
    joint_f: wp.array(dtype=float),
    torque: wp.array2d(dtype=float),
):
    """PD with a DC-motor torque-speed limit, times the env's ``effort_scale``.

    Launch with ``dim=(num_envs, 12)``. Writes the generalised force of each joint into
    ``joint_f`` and the realised torque into ``torque`` (for rewards). See :func:`dc_motor_torque`.
    """
    e, j = wp.tid()
    r = robot_index[e]
    q = joint_q[q_start[e] + 7 + j]
    qd = joint_qd[qd_start[e] + 6 + j]
    command = stiffness[r, j] * (target[e, j] - q) - damping[r, j] * qd
    tau = dc_motor_torque(command, qd, effort_limit[r, j], saturation_effort[r, j], velocity_limit[r, j]) * effort_scale[e]
    joint_f[qd_start[e] + 6 + j] = tau
    torque[e, j] = tau


@wp.kernel
def max_contact_force(
    total_force: wp.array(dtype=wp.vec3),
    per_env: int,
    contact_force: wp.array2d(dtype=float),
):
    """``contact_force[e, k] = max(contact_force[e, k], |total_force[e * per_env + k]|)``.

    Accumulates the largest net contact force of each sensed collider over the physics steps of one
    control step (zeroed before the first). Launch with ``dim=(num_envs, per_env)``.
    """
    e, k = wp.tid()
    contact_force[e, k] = wp.max(contact_force[e, k], wp.length(total_force[e * per_env + k]))


@wp.kernel
def store_foot_contact(
    total_force: wp.array(dtype=wp.vec3),
    per_env: int,
    first_foot: int,
    threshold: float,
    substep: int,
    foot_contact_history: wp.array3d(dtype=wp.int32),
):
    """``foot_contact_history[substep, e, f] = |force of foot f| > threshold`` for one physics step.

    The foot columns start at ``first_foot`` within each env's ``per_env`` sensed colliders. Launch
    with ``dim=(num_envs, 4)``.
    """
    e, f = wp.tid()
    force = wp.length(total_force[e * per_env + first_foot + f])
    foot_contact_history[substep, e, f] = wp.where(force > threshold, 1, 0)


@wp.kernel
def action_to_target(
    action: wp.array2d(dtype=float),
    robot_index: wp.array(dtype=wp.int32),
    default_pos: wp.array2d(dtype=float),
    action_scale: wp.array(dtype=float),
    target: wp.array2d(dtype=float),
):
    """Joint position targets q* = q_default + scale * a. Launch with ``dim=(num_envs, 12)``."""
    e, j = wp.tid()
    r = robot_index[e]
    target[e, j] = default_pos[r, j] + action_scale[r] * action[e, j]


@wp.kernel
def compute_state_features(
    joint_q: wp.array(dtype=float),
    joint_qd: wp.array(dtype=float),
    body_q: wp.array(dtype=wp.transform),
    body_qd: wp.array(dtype=wp.spatial_vector),
    body_com: wp.array(dtype=wp.vec3),
    layout: EnvLayout,
    default_pos: wp.array2d(dtype=float),
    geometry: CollisionGeometry,
    sensing: ContactSensing,
    control_dt: float,
    prev_joint_vel: wp.array2d(dtype=float),
    out: StateFeatures,
):
    """Everything rewards, terminations and observations read, from the simulator state, into ``out``.

    Launch with ``dim=num_envs``. ``joint_acc`` is the finite difference of joint velocity over one control step.
    """
    e = wp.tid()
    r = layout.robot_index[e]
    q0 = layout.q_start[e]
    d0 = layout.qd_start[e]
    b0 = layout.body_start[e]
    rot = base_quat(joint_q, q0)
    lin_w = wp.vec3(joint_qd[d0 + 0], joint_qd[d0 + 1], joint_qd[d0 + 2])
    ang_w = wp.vec3(joint_qd[d0 + 3], joint_qd[d0 + 4], joint_qd[d0 + 5])
    out.base_lin_vel_b[e] = wp.quat_rotate_inv(rot, lin_w)
    out.base_ang_vel_b[e] = wp.quat_rotate_inv(rot, ang_w)
    out.projected_gravity_b[e] = wp.quat_rotate_inv(rot, wp.vec3(0.0, 0.0, -1.0))
    out.base_height[e] = joint_q[q0 + 2]

    bad = int(0)
    for k in range(7):
        if not wp.isfinite(joint_q[q0 + k]):
            bad = 1
    for k in range(6):
        if not wp.isfinite(joint_qd[d0 + k]):
            bad = 1
    for j in range(NUM_JOINTS):
        q = joint_q[q0 + 7 + j]
        qd = joint_qd[d0 + 6 + j]
        if not (wp.isfinite(q) and wp.isfinite(qd)):
            bad = 1
        out.joint_pos[e, j] = q
        out.joint_pos_rel[e, j] = q - default_pos[r, j]
        out.joint_vel[e, j] = qd
        out.joint_acc[e, j] = (qd - prev_joint_vel[e, j]) / control_dt
    out.non_finite[e] = bad

    undesired = int(0)
    for leg in range(NUM_FEET):
        thigh = body_q[b0 + 2 + 3 * leg]
        calf = body_q[b0 + 3 + 3 * leg]
        p = wp.transform_point(calf, geometry.foot_point[r, leg])
        h = p[2] - geometry.foot_radius[r, leg]
        out.foot_height[e, leg] = p[2]
        if sensing.use_force != 0:
            out.foot_contact[e, leg] = wp.where(sensing.contact_force[e, sensing.force_columns[3] + leg] > sensing.force_threshold, 1, 0)
        else:
            out.foot_contact[e, leg] = wp.where(h < sensing.contact_tolerance, 1, 0)
        v = body_qd[b0 + 3 + 3 * leg]
        v_lin = wp.spatial_top(v)
        v_ang = wp.spatial_bottom(v)
        com_w = wp.transform_point(calf, body_com[b0 + 3 + 3 * leg])
        out.foot_vel_w[e, leg] = v_lin + wp.cross(v_ang, p - com_w)
        idx = r * NUM_FEET + leg
        if sensing.use_force != 0:
            if sensing.contact_force[e, sensing.force_columns[1] + leg] > sensing.force_threshold:
                undesired += 1
            if sensing.contact_force[e, sensing.force_columns[2] + leg] > sensing.force_threshold:
                undesired += 1
        else:
            if capsule_lowest_z(thigh, geometry.thigh_a[idx], geometry.thigh_b[idx], geometry.thigh_radius[r, leg]) < sensing.contact_tolerance:
                undesired += 1
            if capsule_lowest_z(calf, geometry.calf_a[idx], geometry.calf_b[idx], geometry.calf_radius[r, leg]) < sensing.contact_tolerance:
                undesired += 1
    out.undesired_contact_count[e] = undesired
    if sensing.use_force != 0:
        out.base_contact[e] = wp.where(sensing.contact_force[e, sensing.force_columns[0]] > sensing.force_threshold, 1, 0)
    else:
        out.base_contact[e] = wp.where(box_lowest_z(body_q[b0], geometry.trunk_pose[r], geometry.trunk_half[r]) < sensing.contact_tolerance, 1, 0)


@wp.kernel
def compute_observations(
    base_lin_vel_b: wp.array(dtype=wp.vec3),
    base_ang_vel_b: wp.array(dtype=wp.vec3),
    projected_gravity_b: wp.array(dtype=wp.vec3),
    command: wp.array(dtype=wp.vec3),
    joint_pos_rel: wp.array2d(dtype=float),
    joint_vel: wp.array2d(dtype=float),
    prev_action: wp.array2d(dtype=float),
    noise_scale: wp.array(dtype=float),
    noise_on: int,
    seed: int,
    step: int,
    obs: wp.array2d(dtype=float),
    obs_clean: wp.array2d(dtype=float),
):
    """The 48-value policy observation, with additive uniform noise U(-s, s) per channel.

    Order: base lin vel (3), base ang vel (3), projected gravity (3), command (3), joint pos -
    default (12), joint vel (12), previous action (12). ``noise_scale[48]`` holds each channel's
    half-width. ``obs_clean`` receives the noiseless values. Launch with ``dim=num_envs``.
    """
    e = wp.tid()
    state = wp.rand_init(seed, e * 1000003 + step)
    v = base_lin_vel_b[e]
    w = base_ang_vel_b[e]
    g = projected_gravity_b[e]
    c = command[e]
    for k in range(3):
        obs_clean[e, k] = v[k]
        obs_clean[e, 3 + k] = w[k]
        obs_clean[e, 6 + k] = g[k]
        obs_clean[e, 9 + k] = c[k]
    for j in range(NUM_JOINTS):
        obs_clean[e, 12 + j] = joint_pos_rel[e, j]
        obs_clean[e, 24 + j] = joint_vel[e, j]
        obs_clean[e, 36 + j] = prev_action[e, j]
    for k in range(48):
        noise = float(0.0)
        if noise_on != 0:
            noise = noise_scale[k] * wp.randf(state, -1.0, 1.0)
        obs[e, k] = obs_clean[e, k] + noise


@wp.kernel
def reset_robot_state(
    reset_mask: wp.array(dtype=wp.int32),
    robot_index: wp.array(dtype=wp.int32),
    q_start: wp.array(dtype=wp.int32),
    qd_start: wp.array(dtype=wp.int32),
    default_pos: wp.array2d(dtype=float),
    joint_lower: wp.array2d(dtype=float),
    joint_upper: wp.array2d(dtype=float),
    base_height: wp.array(dtype=float),
    joint_scale_range: wp.array(dtype=wp.vec2),
    joint_offset_range: wp.array(dtype=float),
    base_velocity_range: wp.array(dtype=float),
    base_xy_range: float,
    randomize: int,
    seed: int,
    episode: wp.array(dtype=wp.int32),
    joint_q: wp.array(dtype=float),
    joint_qd: wp.array(dtype=float),
):
    """Reset flagged envs: base at its nominal height with a random x/y offset and yaw, random base
    velocity, joints at the default pose scaled/offset as the robot's reset rule says, zero joint
    velocity. Per robot: ``joint_scale_range`` (multiplicative U(lo, hi)), ``joint_offset_range``
    (additive U(-x, x) rad), ``base_velocity_range`` (U(-x, x) on all 6 base velocity components).
    Results are clipped into the joint limits. Launch with ``dim=num_envs``.
    """
    e = wp.tid()
    if reset_mask[e] == 0:
        return
    r = robot_index[e]
    state = wp.rand_init(seed, e * 7919 + episode[e] * 104729)
    q0 = q_start[e]
    d0 = qd_start[e]
    x = float(0.0)
    y = float(0.0)
    yaw = float(0.0)
    if randomize != 0:
        x = wp.randf(state, -base_xy_range, base_xy_range)
        y = wp.randf(state, -base_xy_range, base_xy_range)
        yaw = wp.randf(state, -wp.pi, wp.pi)
    rot = wp.quat_from_axis_angle(wp.vec3(0.0, 0.0, 1.0), yaw)
    joint_q[q0 + 0] = x
    joint_q[q0 + 1] = y
    joint_q[q0 + 2] = base_height[r]
    joint_q[q0 + 3] = rot[0]
    joint_q[q0 + 4] = rot[1]
    joint_q[q0 + 5] = rot[2]
    joint_q[q0 + 6] = rot[3]
    vr = base_velocity_range[r]
    for k in range(6):
        vel = float(0.0)
        if randomize != 0 and vr > 0.0:
            vel = wp.randf(state, -vr, vr)
        joint_qd[d0 + k] = vel
    scale = joint_scale_range[r]
    offset = joint_offset_range[r]
    for j in range(NUM_JOINTS):
        q = default_pos[r, j]
        if randomize != 0:
            q = q * wp.randf(state, scale[0], scale[1])
            if offset > 0.0:
                q = q + wp.randf(state, -offset, offset)
        joint_q[q0 + 7 + j] = wp.clamp(q, joint_lower[r, j], joint_upper[r, j])
        joint_qd[d0 + 6 + j] = 0.0


@wp.kernel
def push_robots(
    push_mask: wp.array(dtype=wp.int32),
    qd_start: wp.array(dtype=wp.int32),
    push_range: float,
    seed: int,
    step: int,
    joint_qd: wp.array(dtype=float),
):
    """Add U(-push_range, push_range) m/s to the base x and y velocity of flagged envs."""
    e = wp.tid()
    if push_mask[e] == 0:
        return
    state = wp.rand_init(seed, e * 15485863 + step)
    d0 = qd_start[e]
    joint_qd[d0 + 0] = joint_qd[d0 + 0] + wp.randf(state, -push_range, push_range)
    joint_qd[d0 + 1] = joint_qd[d0 + 1] + wp.randf(state, -push_range, push_range)
