"""Reward terms of the velocity-tracking task as Warp functions, and the kernels that evaluate them.

The paper (appendix "Environment Details & Reward Structure") uses Isaac Lab's default reward terms
and weights for every robot: the ``LocomotionVelocityRoughEnvCfg`` terms with each robot's flat-terrain
overrides for ANYmal-B/C/D and the Unitree robots (the *standard* family, ``FAMILY_STANDARD = 0``),
and the terms of ``SpotFlatEnvCfg`` for Spot (the *Spot* family, ``FAMILY_SPOT = 1``). Each term here
re-implements the math of the Isaac Lab function named in the list below; the weights and constants
live in :mod:`qwm_newton.sim.reward_config`.

Conventions
-----------
* Every ``@wp.func`` term is pure and returns the *unweighted, un-dt-scaled* value, like an Isaac Lab
  reward function. Isaac Lab's ``RewardManager`` then forms ``weight * term * dt`` per term, with
  ``dt`` the environment step (0.02 s here: 4 x 0.005 s for the standard family, 10 x 0.002 s in
  Isaac Lab's Spot config); :func:`weighted_reward_sum` does the same and, like the manager, skips
  terms whose weight is exactly zero (so a NaN in a disabled term cannot leak into the reward).
* Units: SI throughout: m, s, rad, m/s, rad/s, N m; per-foot times in s.
* Frames: ``base_lin_vel_b``, ``base_ang_vel_b`` and ``projected_gravity_b`` are in the base (body)
  frame; ``command`` is ``(vx, vy, wz)`` in the base frame; ``foot_vel_w`` is the world-frame linear
  velocity of each foot point and ``foot_height`` its height above the ground in m.
* Joints: 12 per robot in the canonical leg-major order (FL, FR, RL, RR) x (hip_abduction,
  hip_flexion, knee), arrays of shape ``[num_envs, 12]``.
* Feet: 4 per robot in leg order FL, FR, RL, RR, arrays of shape ``[num_envs, 4]``. The foot timers
  (``current_air_time``, ``current_contact_time``, ``last_air_time``, ``last_contact_time``,
  ``first_contact``) are those of Isaac Lab's ``ContactSensor`` and come from
  :func:`qwm_newton.sim.kernels.feet.update_foot_timers`.
* Column order of the term arrays is :data:`TERM_NAMES`; the names are Isaac Lab's term (config
  attribute) names and double as config keys and log keys.

Terms
-----
Column name, then the Isaac Lab function it re-implements (and the ``@wp.func`` here of the same
name), then its value. ``c`` is the command, ``v``/``w`` the base linear/angular velocity, ``g`` the
projected gravity, ``f`` runs over the feet and ``j`` over the 12 joints.

Standard family:

* ``track_lin_vel_xy_exp``: ``mdp.track_lin_vel_xy_exp``, exp(-||c_xy - v_xy||^2 / std^2)
* ``track_ang_vel_z_exp``: ``mdp.track_ang_vel_z_exp``, exp(-(c_z - w_z)^2 / std^2)
* ``feet_air_time``: ``mdp.feet_air_time``, sum_f (last_air_time_f - threshold) * first_contact_f,
  0 unless ||c_xy|| > 0.1
* ``lin_vel_z_l2``: ``mdp.lin_vel_z_l2``, v_z^2
* ``ang_vel_xy_l2``: ``mdp.ang_vel_xy_l2``, w_x^2 + w_y^2
* ``flat_orientation_l2``: ``mdp.flat_orientation_l2``, g_x^2 + g_y^2
* ``dof_torques_l2``: ``mdp.joint_torques_l2``, sum_j tau_j^2
* ``dof_acc_l2``: ``mdp.joint_acc_l2``, sum_j qdd_j^2
* ``action_rate_l2``: ``mdp.action_rate_l2``, sum_j (a_j - a_prev_j)^2

Both families:

* ``undesired_contacts``: ``mdp.undesired_contacts``, number of bodies with contact force > 1 N

Spot family:

* ``gait``: ``spot_mdp.GaitReward`` (``gait_reward``), product of 2 sync and 4 async rewards
* ``base_linear_velocity``: ``spot_mdp.base_linear_velocity_reward``, exp(-||c_xy - v_xy|| / std) * ramp,
  ramp = max(1 + ramp_rate (||c_xy|| - ramp_at_vel), 1)
* ``base_angular_velocity``: ``spot_mdp.base_angular_velocity_reward``, exp(-|c_z - w_z| / std)
* ``air_time``: ``spot_mdp.air_time_reward``, sum_f of a mode-time reward (see :func:`air_time_reward`)
* ``foot_clearance``: ``spot_mdp.foot_clearance_reward``,
  exp(-sum_f (h_f - target)^2 tanh(tanh_mult ||v_f,xy||) / std)
* ``base_motion``: ``spot_mdp.base_motion_penalty``, 0.8 v_z^2 + 0.2 (|w_x| + |w_y|)
* ``base_orientation``: ``spot_mdp.base_orientation_penalty``, ||g_xy||
* ``action_smoothness``: ``spot_mdp.action_smoothness_penalty``, ||a - a_prev||
* ``air_time_variance``: ``spot_mdp.air_time_variance_penalty``,
  var_f(min(last_air_time, 0.5)) + var_f(min(last_contact_time, 0.5))
* ``foot_slip``: ``spot_mdp.foot_slip_penalty``, sum_f contact_f ||v_f,xy||
* ``joint_pos``: ``spot_mdp.joint_position_penalty``, ||q - q_default||, x stand_still_scale when standing
* ``joint_vel``: ``spot_mdp.joint_velocity_penalty``, ||qd||
* ``joint_acc``: ``spot_mdp.joint_acceleration_penalty``, ||qdd||
* ``joint_torques``: ``spot_mdp.joint_torques_penalty``, ||tau||

(``mdp`` is ``isaaclab.envs.mdp`` / ``isaaclab_tasks.manager_based.locomotion.velocity.mdp``; ``spot_mdp``
is ``isaaclab_tasks.manager_based.locomotion.velocity.config.spot.mdp``.) The only term both families
share with identical math is ``undesired_contacts``; every other pair that looks alike differs (squared
vs. plain norms), so each keeps its own column.

Details carried over from Isaac Lab
-----------------------------------
* Spot's "moving" gate (``gait``, ``air_time``, ``joint_pos``) is ``||command|| > 0`` over all three
  command components (yaw rate included) *or* ``||v_xy|| > velocity_threshold`` (0.5 m/s); the standard
  family's ``feet_air_time`` gate is ``||command_xy|| > 0.1``.
* ``gait`` uses the synchronised foot pairs of Isaac Lab's trot, ``(fl_foot, hr_foot)`` and
  ``(fr_foot, hl_foot)``, i.e. FL+RR and FR+RL here. It multiplies ``sync(FL, RR) * sync(FR, RL)`` with the
  four anti-synchronised pairs ``async(FL, FR) * async(RR, RL) * async(FL, RL) * async(FR, RR)``, on the
  *current* air/contact times, each squared error clipped at ``max_err^2``; ``std`` divides the squared
  errors directly (it is not squared).
* ``air_time_variance`` uses ``torch.var``'s default, the unbiased (n - 1 = 3) variance over the 4 feet.
* Spot's ``joint_vel`` and ``joint_acc`` configs name the joints ``.*_h[xy]``, but Isaac Lab's penalty
  functions ignore the joint selection and take the norm over all joints; so do these (all 12).
* ``foot_clearance`` uses the foot's world z in Isaac Lab; on the flat ground plane at z = 0 that is
  ``foot_height``.
* The contact inputs mirror Isaac Lab's force-history tests: for ``foot_slip`` and ``undesired_contacts``
  Isaac Lab counts a body in contact when its net contact force exceeded 1 N in any of the last 3
  physics steps (``ContactSensorCfg.history_length = 3``, updated at the physics rate). The scene
  fills ``foot_contact`` and ``undesired_contact_count`` that way (or from the latest physics step,
  a close approximation).
* ``undesired_contacts`` is not among Isaac Lab's Spot terms (Spot terminates on body/leg contact
  instead); the paper's Spot table lists it with weight -1, so the Spot family uses it too.

Inputs (all indexed by env, ``N = num_envs``)
---------------------------------------------
See :func:`compute_reward_terms`. Beyond the state listed above, ``robot_index[N]`` maps an env to its
robot row, ``robot_family[num_robots]`` maps a robot to its family, and ``weights[num_robots,
num_terms]`` (from :func:`qwm_newton.sim.reward_config.reward_weight_matrix`) holds the per-robot weights.
"""

from __future__ import annotations

import warp as wp

from qwm_newton.sim import reward_config as _tables
from qwm_newton.sim.kernels.feet import FootTimers
from qwm_newton.sim.kernels.locomotion import StateFeatures
from qwm_newton.sim.reward_config import TERM_NAMES

STANDARD_TERMS: tuple[str, ...] = TERM_NAMES[:10]
"""Terms of the standard family (ANYmal and Unitree robots)."""

SPOT_TERMS: tuple[str, ...] = TERM_NAMES[9:]
"""Terms of the Spot family (``undesired_contacts`` is shared)."""

NUM_TERMS = len(TERM_NAMES)

FAMILY_STANDARD = wp.constant(_tables.FAMILY_STANDARD)
"""Reward family id of the ANYmal and Unitree robots (:data:`qwm_newton.sim.reward_config.FAMILY_STANDARD`)."""

FAMILY_SPOT = wp.constant(_tables.FAMILY_SPOT)
"""Reward family id of Boston Dynamics Spot (:data:`qwm_newton.sim.reward_config.FAMILY_SPOT`)."""


_NUM_TERMS = wp.constant(NUM_TERMS)

# column of each term in the term arrays
_TRACK_LIN_VEL_XY_EXP = wp.constant(TERM_NAMES.index("track_lin_vel_xy_exp"))
_TRACK_ANG_VEL_Z_EXP = wp.constant(TERM_NAMES.index("track_ang_vel_z_exp"))
_FEET_AIR_TIME = wp.constant(TERM_NAMES.index("feet_air_time"))
_LIN_VEL_Z_L2 = wp.constant(TERM_NAMES.index("lin_vel_z_l2"))
_ANG_VEL_XY_L2 = wp.constant(TERM_NAMES.index("ang_vel_xy_l2"))
_FLAT_ORIENTATION_L2 = wp.constant(TERM_NAMES.index("flat_orientation_l2"))
_DOF_TORQUES_L2 = wp.constant(TERM_NAMES.index("dof_torques_l2"))
_DOF_ACC_L2 = wp.constant(TERM_NAMES.index("dof_acc_l2"))
_ACTION_RATE_L2 = wp.constant(TERM_NAMES.index("action_rate_l2"))
_UNDESIRED_CONTACTS = wp.constant(TERM_NAMES.index("undesired_contacts"))
_GAIT = wp.constant(TERM_NAMES.index("gait"))
_BASE_LINEAR_VELOCITY = wp.constant(TERM_NAMES.index("base_linear_velocity"))
_BASE_ANGULAR_VELOCITY = wp.constant(TERM_NAMES.index("base_angular_velocity"))
_AIR_TIME = wp.constant(TERM_NAMES.index("air_time"))
_FOOT_CLEARANCE = wp.constant(TERM_NAMES.index("foot_clearance"))
_BASE_MOTION = wp.constant(TERM_NAMES.index("base_motion"))
_BASE_ORIENTATION = wp.constant(TERM_NAMES.index("base_orientation"))
_ACTION_SMOOTHNESS = wp.constant(TERM_NAMES.index("action_smoothness"))
_AIR_TIME_VARIANCE = wp.constant(TERM_NAMES.index("air_time_variance"))
_FOOT_SLIP = wp.constant(TERM_NAMES.index("foot_slip"))
_JOINT_POS = wp.constant(TERM_NAMES.index("joint_pos"))
_JOINT_VEL = wp.constant(TERM_NAMES.index("joint_vel"))
_JOINT_ACC = wp.constant(TERM_NAMES.index("joint_acc"))
_JOINT_TORQUES = wp.constant(TERM_NAMES.index("joint_torques"))


@wp.struct
class RewardParams:
    """Term constants (std, thresholds) of both families; filled by :func:`qwm_newton.sim.reward_config.reward_params`.

    Field names and meanings are those of :class:`qwm_newton.sim.reward_config.StandardRewardParams` and
    :class:`qwm_newton.sim.reward_config.SpotRewardParams`.
    """

    # standard family
    lin_vel_std: float
    ang_vel_std: float
    air_time_threshold: float
    air_time_command_threshold: float
    # Spot family
    base_lin_vel_std: float
    base_lin_vel_ramp_at_vel: float
    base_lin_vel_ramp_rate: float
    base_ang_vel_std: float
    command_threshold: float
    velocity_threshold: float
    mode_time: float
    gait_std: float
    gait_max_err: float
    foot_clearance_target_height: float
    foot_clearance_std: float
    foot_clearance_tanh_mult: float
    air_time_variance_clip: float
    stand_still_scale: float


# ---------------------------------------------------------------------------------------------
# Row helpers (per-env rows of [num_envs, 12] joint arrays and [num_envs, 4] foot arrays)
# ---------------------------------------------------------------------------------------------


@wp.func
def row_sum_sq(x: wp.array2d(dtype=float), env: int) -> float:
    """sum_j x[env, j]^2 over one row."""
    total = float(0.0)
    for j in range(x.shape[1]):
        total += x[env, j] * x[env, j]
    return total


@wp.func
def row_sum_sq_diff(a: wp.array2d(dtype=float), b: wp.array2d(dtype=float), env: int) -> float:
    """sum_j (a[env, j] - b[env, j])^2 over one row."""
    total = float(0.0)
    for j in range(a.shape[1]):
        d = a[env, j] - b[env, j]
        total += d * d
    return total


@wp.func
def feet_row(x: wp.array2d(dtype=float), env: int) -> wp.vec4:
    """The 4 per-foot values of one env as a vec4 (FL, FR, RL, RR)."""
    return wp.vec4(x[env, 0], x[env, 1], x[env, 2], x[env, 3])


@wp.func
def feet_flag_row(x: wp.array2d(dtype=wp.int32), env: int) -> wp.vec4:
    """The 4 per-foot 0/1 flags of one env as a float vec4 (nonzero -> 1)."""
    return wp.vec4(
        wp.where(x[env, 0] != 0, 1.0, 0.0),
        wp.where(x[env, 1] != 0, 1.0, 0.0),
        wp.where(x[env, 2] != 0, 1.0, 0.0),
        wp.where(x[env, 3] != 0, 1.0, 0.0),
    )


@wp.func
def feet_planar_speed_row(v: wp.array2d(dtype=wp.vec3), env: int) -> wp.vec4:
    """||v_xy|| of the 4 feet of one env (world frame, m/s)."""
    return wp.vec4(
        wp.length(wp.vec2(v[env, 0][0], v[env, 0][1])),
        wp.length(wp.vec2(v[env, 1][0], v[env, 1][1])),
        wp.length(wp.vec2(v[env, 2][0], v[env, 2][1])),
        wp.length(wp.vec2(v[env, 3][0], v[env, 3][1])),
    )


@wp.func
def planar_norm(v: wp.vec3) -> float:
    """||(v_x, v_y)||."""
    return wp.sqrt(v[0] * v[0] + v[1] * v[1])


# ---------------------------------------------------------------------------------------------
# Standard family (Isaac Lab LocomotionVelocityRoughEnvCfg + flat overrides)
# ---------------------------------------------------------------------------------------------


@wp.func
def track_lin_vel_xy_exp(lin_vel_b: wp.vec3, command: wp.vec3, std: float) -> float:
    """exp(-||c_xy - v_xy||^2 / std^2) (Isaac Lab std = sqrt(0.25))."""
    ex = command[0] - lin_vel_b[0]
    ey = command[1] - lin_vel_b[1]
    return wp.exp(-(ex * ex + ey * ey) / (std * std))


@wp.func
def track_ang_vel_z_exp(ang_vel_b: wp.vec3, command: wp.vec3, std: float) -> float:
    """exp(-(c_z - w_z)^2 / std^2) (Isaac Lab std = sqrt(0.25))."""
    e = command[2] - ang_vel_b[2]
    return wp.exp(-(e * e) / (std * std))


@wp.func
def feet_air_time(
    first_contact: wp.vec4, last_air_time: wp.vec4, command: wp.vec3, threshold: float, command_threshold: float
) -> float:
    """sum_f (last_air_time_f - threshold) over feet that landed this env step; 0 if ||c_xy|| <= command_threshold."""
    total = float(0.0)
    for f in range(4):
        total += (last_air_time[f] - threshold) * first_contact[f]
    if planar_norm(command) > command_threshold:
        return total
    return 0.0


@wp.func
def lin_vel_z_l2(lin_vel_b: wp.vec3) -> float:
    """v_z^2."""
    return lin_vel_b[2] * lin_vel_b[2]


@wp.func
def ang_vel_xy_l2(ang_vel_b: wp.vec3) -> float:
    """w_x^2 + w_y^2."""
    return ang_vel_b[0] * ang_vel_b[0] + ang_vel_b[1] * ang_vel_b[1]


@wp.func
def flat_orientation_l2(projected_gravity_b: wp.vec3) -> float:
    """g_x^2 + g_y^2 of the unit gravity direction in the base frame."""
    return projected_gravity_b[0] * projected_gravity_b[0] + projected_gravity_b[1] * projected_gravity_b[1]


@wp.func
def joint_torques_l2(joint_torque: wp.array2d(dtype=float), env: int) -> float:
    """sum_j tau_j^2 (term ``dof_torques_l2``)."""
    return row_sum_sq(joint_torque, env)


@wp.func
def joint_acc_l2(joint_acc: wp.array2d(dtype=float), env: int) -> float:
    """sum_j qdd_j^2 (term ``dof_acc_l2``)."""
    return row_sum_sq(joint_acc, env)


@wp.func
def action_rate_l2(action: wp.array2d(dtype=float), prev_action: wp.array2d(dtype=float), env: int) -> float:
    """sum_j (a_j - a_prev_j)^2."""
    return row_sum_sq_diff(action, prev_action, env)


@wp.func
def undesired_contacts(contact_count: int) -> float:
    """Number of undesired bodies whose contact force exceeds the threshold (counted by the scene)."""
    return float(contact_count)


# ---------------------------------------------------------------------------------------------
# Spot family (Isaac Lab SpotFlatEnvCfg / config/spot/mdp/rewards.py)
# ---------------------------------------------------------------------------------------------


@wp.func
def spot_is_moving(command: wp.vec3, lin_vel_b: wp.vec3, command_threshold: float, velocity_threshold: float) -> bool:
    """Spot's gate: ||command|| (all 3 components) > command_threshold or ||v_xy|| > velocity_threshold."""
    return wp.length(command) > command_threshold or planar_norm(lin_vel_b) > velocity_threshold


@wp.func
def base_linear_velocity_reward(
    lin_vel_b: wp.vec3, command: wp.vec3, std: float, ramp_at_vel: float, ramp_rate: float
) -> float:
    """exp(-||c_xy - v_xy|| / std) * max(1 + ramp_rate (||c_xy|| - ramp_at_vel), 1)."""
    error = wp.length(wp.vec2(command[0] - lin_vel_b[0], command[1] - lin_vel_b[1]))
    ramp = wp.max(1.0 + ramp_rate * (planar_norm(command) - ramp_at_vel), 1.0)
    return wp.exp(-error / std) * ramp


@wp.func
def base_angular_velocity_reward(ang_vel_b: wp.vec3, command: wp.vec3, std: float) -> float:
    """exp(-|c_z - w_z| / std)."""
    return wp.exp(-wp.abs(command[2] - ang_vel_b[2]) / std)


@wp.func
def gait_sync(air_a: float, air_b: float, contact_a: float, contact_b: float, std: float, max_err: float) -> float:
    """exp(-(min((air_a - air_b)^2, max_err^2) + min((contact_a - contact_b)^2, max_err^2)) / std)."""
    cap = max_err * max_err
    se_air = wp.min((air_a - air_b) * (air_a - air_b), cap)
    se_contact = wp.min((contact_a - contact_b) * (contact_a - contact_b), cap)
    return wp.exp(-(se_air + se_contact) / std)


@wp.func
def gait_async(air_a: float, air_b: float, contact_a: float, contact_b: float, std: float, max_err: float) -> float:
    """exp(-(min((air_a - contact_b)^2, max_err^2) + min((contact_a - air_b)^2, max_err^2)) / std)."""
    cap = max_err * max_err
    se_0 = wp.min((air_a - contact_b) * (air_a - contact_b), cap)
    se_1 = wp.min((contact_a - air_b) * (contact_a - air_b), cap)
    return wp.exp(-(se_0 + se_1) / std)


@wp.func
def gait_reward(
    air_time: wp.vec4,
    contact_time: wp.vec4,
    command: wp.vec3,
    lin_vel_b: wp.vec3,
    std: float,
    max_err: float,
    command_threshold: float,
    velocity_threshold: float,
) -> float:
    """Trot enforcement: sync(FL, RR) sync(FR, RL) async(FL, FR) async(RR, RL) async(FL, RL) async(FR, RR).

    ``air_time``/``contact_time`` are the current air/contact times of (FL, FR, RL, RR); 0 unless moving.
    """
    fl = 0
    fr = 1
    rl = 2
    rr = 3
    sync = gait_sync(air_time[fl], air_time[rr], contact_time[fl], contact_time[rr], std, max_err) * gait_sync(
        air_time[fr], air_time[rl], contact_time[fr], contact_time[rl], std, max_err
    )
    anti = (
        gait_async(air_time[fl], air_time[fr], contact_time[fl], contact_time[fr], std, max_err)
        * gait_async(air_time[rr], air_time[rl], contact_time[rr], contact_time[rl], std, max_err)
        * gait_async(air_time[fl], air_time[rl], contact_time[fl], contact_time[rl], std, max_err)
        * gait_async(air_time[fr], air_time[rr], contact_time[fr], contact_time[rr], std, max_err)
    )
    if spot_is_moving(command, lin_vel_b, command_threshold, velocity_threshold):
        return sync * anti
    return 0.0


@wp.func
def air_time_reward(
    air_time: wp.vec4,
    contact_time: wp.vec4,
    command: wp.vec3,
    lin_vel_b: wp.vec3,
    mode_time: float,
    command_threshold: float,
    velocity_threshold: float,
) -> float:
    """Sum over feet of the mode-time reward on current air/contact times.

    Moving: t = max(air, contact) if that is below ``mode_time``, else 0. Standing:
    clip(contact - air, -mode_time, mode_time).
    """
    moving = spot_is_moving(command, lin_vel_b, command_threshold, velocity_threshold)
    total = float(0.0)
    for f in range(4):
        t_max = wp.max(air_time[f], contact_time[f])
        r = wp.clamp(contact_time[f] - air_time[f], -mode_time, mode_time)
        if moving:
            r = wp.where(t_max < mode_time, wp.min(t_max, mode_time), 0.0)
        total += r
    return total


@wp.func
def foot_clearance_reward(
    foot_height: wp.vec4, foot_planar_speed: wp.vec4, target_height: float, std: float, tanh_mult: float
) -> float:
    """exp(-sum_f (h_f - target_height)^2 tanh(tanh_mult ||v_f,xy||) / std)."""
    total = float(0.0)
    for f in range(4):
        dz = foot_height[f] - target_height
        total += dz * dz * wp.tanh(tanh_mult * foot_planar_speed[f])
    return wp.exp(-total / std)


@wp.func
def base_motion_penalty(lin_vel_b: wp.vec3, ang_vel_b: wp.vec3) -> float:
    """0.8 v_z^2 + 0.2 (|w_x| + |w_y|) (coefficients fixed in Isaac Lab)."""
    return 0.8 * lin_vel_b[2] * lin_vel_b[2] + 0.2 * (wp.abs(ang_vel_b[0]) + wp.abs(ang_vel_b[1]))


@wp.func
def base_orientation_penalty(projected_gravity_b: wp.vec3) -> float:
    """||g_xy||."""
    return planar_norm(projected_gravity_b)


@wp.func
def action_smoothness_penalty(
    action: wp.array2d(dtype=float), prev_action: wp.array2d(dtype=float), env: int
) -> float:
    """||a - a_prev|| (L2 norm, not squared)."""
    return wp.sqrt(row_sum_sq_diff(action, prev_action, env))


@wp.func
def unbiased_variance4(x: wp.vec4) -> float:
    """Sample variance of 4 values with Bessel's correction (torch.var's default)."""
    mean = (x[0] + x[1] + x[2] + x[3]) * 0.25
    total = float(0.0)
    for f in range(4):
        total += (x[f] - mean) * (x[f] - mean)
    return total / 3.0


@wp.func
def air_time_variance_penalty(last_air_time: wp.vec4, last_contact_time: wp.vec4, clip: float) -> float:
    """var_f(min(last_air_time, clip)) + var_f(min(last_contact_time, clip)), unbiased over the 4 feet."""
    air = wp.vec4(
        wp.min(last_air_time[0], clip),
        wp.min(last_air_time[1], clip),
        wp.min(last_air_time[2], clip),
        wp.min(last_air_time[3], clip),
    )
    contact = wp.vec4(
        wp.min(last_contact_time[0], clip),
        wp.min(last_contact_time[1], clip),
        wp.min(last_contact_time[2], clip),
        wp.min(last_contact_time[3], clip),
    )
    return unbiased_variance4(air) + unbiased_variance4(contact)


@wp.func
def foot_slip_penalty(foot_contact: wp.vec4, foot_planar_speed: wp.vec4) -> float:
    """sum_f contact_f ||v_f,xy||."""
    return wp.dot(foot_contact, foot_planar_speed)


@wp.func
def joint_position_penalty(
    joint_pos: wp.array2d(dtype=float),
    joint_default: wp.array2d(dtype=float),
    env: int,
    command: wp.vec3,
    lin_vel_b: wp.vec3,
    stand_still_scale: float,
    command_threshold: float,
    velocity_threshold: float,
) -> float:
    """||q - q_default||, multiplied by ``stand_still_scale`` when not moving."""
    error = wp.sqrt(row_sum_sq_diff(joint_pos, joint_default, env))
    if spot_is_moving(command, lin_vel_b, command_threshold, velocity_threshold):
        return error
    return stand_still_scale * error


@wp.func
def joint_velocity_penalty(joint_vel: wp.array2d(dtype=float), env: int) -> float:
    """||qd|| over all joints."""
    return wp.sqrt(row_sum_sq(joint_vel, env))


@wp.func
def joint_acceleration_penalty(joint_acc: wp.array2d(dtype=float), env: int) -> float:
    """||qdd|| over all joints."""
    return wp.sqrt(row_sum_sq(joint_acc, env))


@wp.func
def joint_torques_penalty(joint_torque: wp.array2d(dtype=float), env: int) -> float:
    """||tau|| over all joints."""
    return wp.sqrt(row_sum_sq(joint_torque, env))


# ---------------------------------------------------------------------------------------------
# Kernels
# ---------------------------------------------------------------------------------------------


@wp.kernel
def compute_reward_terms(
    features: StateFeatures,
    command: wp.array(dtype=wp.vec3),
    joint_default: wp.array2d(dtype=float),
    joint_torque: wp.array2d(dtype=float),
    action: wp.array2d(dtype=float),
    prev_action: wp.array2d(dtype=float),
    timers: FootTimers,
    robot_index: wp.array(dtype=wp.int32),
    robot_family: wp.array(dtype=wp.int32),
    params: RewardParams,
    terms: wp.array2d(dtype=float),
):
    """Unweighted reward terms of every env: ``terms[e, k]`` in :data:`TERM_NAMES` order.

    Launch with ``dim=num_envs``. Only the env's family terms are computed; the other family's
    columns are written as 0. ``undesired_contacts`` is computed for both families.
    """
    e = wp.tid()
    for k in range(_NUM_TERMS):
        terms[e, k] = 0.0

    v = features.base_lin_vel_b[e]
    w = features.base_ang_vel_b[e]
    g = features.projected_gravity_b[e]
    c = command[e]
    family = robot_family[robot_index[e]]

    terms[e, _UNDESIRED_CONTACTS] = undesired_contacts(features.undesired_contact_count[e])

    if family == FAMILY_SPOT:
        air = feet_row(timers.current_air_time, e)
        contact = feet_row(timers.current_contact_time, e)
        speed = feet_planar_speed_row(features.foot_vel_w, e)
        terms[e, _GAIT] = gait_reward(
            air,
            contact,
            c,
            v,
            params.gait_std,
            params.gait_max_err,
            params.command_threshold,
            params.velocity_threshold,
        )
        terms[e, _BASE_LINEAR_VELOCITY] = base_linear_velocity_reward(
            v, c, params.base_lin_vel_std, params.base_lin_vel_ramp_at_vel, params.base_lin_vel_ramp_rate
        )
        terms[e, _BASE_ANGULAR_VELOCITY] = base_angular_velocity_reward(w, c, params.base_ang_vel_std)
        terms[e, _AIR_TIME] = air_time_reward(
            air, contact, c, v, params.mode_time, params.command_threshold, params.velocity_threshold
        )
        terms[e, _FOOT_CLEARANCE] = foot_clearance_reward(
            feet_row(features.foot_height, e),
            speed,
            params.foot_clearance_target_height,
            params.foot_clearance_std,
            params.foot_clearance_tanh_mult,
        )
        terms[e, _BASE_MOTION] = base_motion_penalty(v, w)
        terms[e, _BASE_ORIENTATION] = base_orientation_penalty(g)
        terms[e, _ACTION_SMOOTHNESS] = action_smoothness_penalty(action, prev_action, e)
        terms[e, _AIR_TIME_VARIANCE] = air_time_variance_penalty(
            feet_row(timers.last_air_time, e), feet_row(timers.last_contact_time, e), params.air_time_variance_clip
        )
        terms[e, _FOOT_SLIP] = foot_slip_penalty(feet_flag_row(features.foot_contact, e), speed)
        terms[e, _JOINT_POS] = joint_position_penalty(
            features.joint_pos,
            joint_default,
            e,
            c,
            v,
            params.stand_still_scale,
            params.command_threshold,
            params.velocity_threshold,
        )
        terms[e, _JOINT_VEL] = joint_velocity_penalty(features.joint_vel, e)
        terms[e, _JOINT_ACC] = joint_acceleration_penalty(features.joint_acc, e)
        terms[e, _JOINT_TORQUES] = joint_torques_penalty(joint_torque, e)
    else:
        terms[e, _TRACK_LIN_VEL_XY_EXP] = track_lin_vel_xy_exp(v, c, params.lin_vel_std)
        terms[e, _TRACK_ANG_VEL_Z_EXP] = track_ang_vel_z_exp(w, c, params.ang_vel_std)
        terms[e, _FEET_AIR_TIME] = feet_air_time(
            feet_flag_row(timers.first_contact, e),
            feet_row(timers.last_air_time, e),
            c,
            params.air_time_threshold,
            params.air_time_command_threshold,
        )
        terms[e, _LIN_VEL_Z_L2] = lin_vel_z_l2(v)
        terms[e, _ANG_VEL_XY_L2] = ang_vel_xy_l2(w)
        terms[e, _FLAT_ORIENTATION_L2] = flat_orientation_l2(g)
        terms[e, _DOF_TORQUES_L2] = joint_torques_l2(joint_torque, e)
        terms[e, _DOF_ACC_L2] = joint_acc_l2(features.joint_acc, e)
        terms[e, _ACTION_RATE_L2] = action_rate_l2(action, prev_action, e)


@wp.kernel
def weighted_reward_sum(
    terms: wp.array2d(dtype=float),
    robot_index: wp.array(dtype=wp.int32),
    weights: wp.array2d(dtype=float),
    dt: float,
    reward: wp.array(dtype=float),
    weighted_terms: wp.array2d(dtype=float),
):
    """``reward[e] = dt * sum_k weights[robot_index[e], k] * terms[e, k]``, as Isaac Lab's RewardManager.

    ``weighted_terms[e, k]`` receives each summand ``dt * w * term`` (so its columns sum to
    ``reward[e]``); summing it over an episode gives Isaac Lab's per-term episode sums, logged under
    the names in :data:`TERM_NAMES`. Terms with weight 0 contribute exactly 0. Launch with
    ``dim=num_envs``.
    """
    e = wp.tid()
    r = robot_index[e]
    total = float(0.0)
    for k in range(terms.shape[1]):
        weight = weights[r, k]
        value = float(0.0)
        if weight != 0.0:
            value = dt * weight * terms[e, k]
        weighted_terms[e, k] = value
        total += value
    reward[e] = total
