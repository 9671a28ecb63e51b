"""Base-velocity commands ``(vx, vy, wz)``: seeded per-env sampling and timed resampling.

Reimplements Isaac Lab's ``UniformVelocityCommand`` (``isaaclab/envs/mdp/commands/velocity_command.py``)
with its ``CommandTerm`` timer (``isaaclab/managers/command_manager.py``), as configured by the
paper: all three components uniform in [-1, 1] for every robot (table ``tab:commands``), in the base
frame (m/s, m/s, rad/s).

Defaults (of :func:`velocity_command_params`) and their Isaac Lab source,
``isaaclab_tasks/.../locomotion/velocity/velocity_env_cfg.py`` ``CommandsCfg.base_velocity``:

* ``lin_vel_x = lin_vel_y = ang_vel_z = (-1.0, 1.0)``, as in Isaac Lab and the paper.
* ``resampling_time_range = (10.0, 10.0)`` s: the released 2.x config (e.g. commit a60b949). With
  20 s episodes each env gets a new command at reset and one 10 s later. (A newer development snapshot
  of the file uses ``(1.0e9, 1.0e9)``, i.e. resample only at reset; set ``resampling_time`` to that to
  reproduce it.)
* ``rel_standing_envs = 0.02``: at each resample an env becomes a "standing" env with probability
  0.02 and its command is zero until the next resample. (Spot's own Isaac Lab config uses 0.1 and
  other ranges; the paper uses one command distribution for all robots, so one value applies.)
* Heading: Isaac Lab's default has ``heading_command=True, rel_heading_envs=1.0`` (wz from a P-control
  ``clip(0.5 * wrap(heading_target - heading), -1, 1)``). The paper samples plain ``wz`` in [-1, 1], so
  there is no heading target here and ``wz`` is sampled directly, as Isaac Lab does with
  ``heading_command=False``.

Per-env state: ``rng_state`` (uint32 ``[N]``), ``time_left`` (s, ``[N]``) and ``command`` (vec3 ``[N]``).
``rng_state`` starts from ``wp.rand_init(seed, env)`` (:func:`init_command_rng`) and every draw
advances it, so a seed fixes the whole command sequence of each env independently of the others and
of which envs are reset when.

Call order per env step, as in Isaac Lab's ``ManagerBasedRLEnv.step``: rewards use the command in
force during the step; then :func:`reset_velocity_commands` for envs being reset (new command and
timer), then :func:`step_velocity_commands` for all envs (``time_left -= step_dt``; resample where
``time_left <= 0``). Before the first step, reset all envs.
"""

from __future__ import annotations

import warp as wp


@wp.struct
class VelocityCommandParams:
    """Ranges (low, high) of the command components and the resampling interval, and the standing share."""

    lin_vel_x: wp.vec2
    """m/s."""
    lin_vel_y: wp.vec2
    """m/s."""
    ang_vel_z: wp.vec2
    """rad/s."""
    resampling_time: wp.vec2
    """s. Time until the next resample is drawn uniformly from this range."""
    rel_standing_envs: float
    """Probability that a resampled env gets the zero command."""


def velocity_command_params(
    lin_vel_x: tuple[float, float] = (-1.0, 1.0),
    lin_vel_y: tuple[float, float] = (-1.0, 1.0),
    ang_vel_z: tuple[float, float] = (-1.0, 1.0),
    resampling_time: tuple[float, float] = (10.0, 10.0),
    rel_standing_envs: float = 0.02,
) -> VelocityCommandParams:
    """A :class:`VelocityCommandParams`; the defaults are the paper's ranges and Isaac Lab's timing."""
    params = VelocityCommandParams()
    params.lin_vel_x = wp.vec2(*lin_vel_x)
    params.lin_vel_y = wp.vec2(*lin_vel_y)
    params.ang_vel_z = wp.vec2(*ang_vel_z)
    params.resampling_time = wp.vec2(*resampling_time)
    params.rel_standing_envs = float(rel_standing_envs)
    return params



@wp.func
def resample_velocity_command(
    env: int,
    params: VelocityCommandParams,
    rng_state: wp.array(dtype=wp.uint32),
    time_left: wp.array(dtype=float),
    command: wp.array(dtype=wp.vec3),
):
    """Draw a new timer and command for ``env`` from its RNG stream (``uniform_`` in Isaac Lab: [lo, hi))."""
    state = rng_state[env]
    time_left[env] = wp.randf(state, params.resampling_time[0], params.resampling_time[1])
    vx = wp.randf(state, params.lin_vel_x[0], params.lin_vel_x[1])
    vy = wp.randf(state, params.lin_vel_y[0], params.lin_vel_y[1])
    wz = wp.randf(state, params.ang_vel_z[0], params.ang_vel_z[1])
    if wp.randf(state) <= params.rel_standing_envs:
        command[env] = wp.vec3(0.0, 0.0, 0.0)
    else:
        command[env] = wp.vec3(vx, vy, wz)
    rng_state[env] = state


@wp.kernel
def init_command_rng(seed: int, rng_state: wp.array(dtype=wp.uint32)):
    """``rng_state[e] = wp.rand_init(seed, e)``; launch with ``dim=num_envs``."""
    e = wp.tid()
    rng_state[e] = wp.rand_init(seed, e)


@wp.kernel
def reset_velocity_commands(
    reset_mask: wp.array(dtype=wp.int32),
    params: VelocityCommandParams,
    rng_state: wp.array(dtype=wp.uint32),
    time_left: wp.array(dtype=float),
    command: wp.array(dtype=wp.vec3),
):
    """Resample timer and command of envs with ``reset_mask[e] != 0``; launch with ``dim=num_envs``."""
    e = wp.tid()
    if reset_mask[e] != 0:
        resample_velocity_command(e, params, rng_state, time_left, command)


@wp.kernel
def step_velocity_commands(
    dt: float,
    params: VelocityCommandParams,
    rng_state: wp.array(dtype=wp.uint32),
    time_left: wp.array(dtype=float),
    command: wp.array(dtype=wp.vec3),
):
    """``time_left -= dt`` and resample envs whose timer ran out (``<= 0``); launch with ``dim=num_envs``."""
    e = wp.tid()
    remaining = time_left[e] - dt
    time_left[e] = remaining
    if remaining <= 0.0:
        resample_velocity_command(e, params, rng_state, time_left, command)
