"""Per-foot air/contact timers, reproducing Isaac Lab's ``ContactSensor`` bookkeeping (``track_air_time``).

Arrays are ``[num_envs, 4]``, feet in leg order FL, FR, RL, RR; times in s, flags int32 0/1.

State per foot (names as in Isaac Lab's ``ContactSensorData``):

* ``current_air_time``: time since the foot last broke contact, 0 while in contact;
* ``current_contact_time``: time since the foot last made contact, 0 while in the air;
* ``last_air_time``: duration of the latest completed swing, set at touchdown;
* ``last_contact_time``: duration of the latest completed stance, set at lift-off.

:func:`update_foot_timers` is one sensor update, called with ``dt`` = the time since the previous
update. Isaac Lab updates the sensor every physics step (``update_period = sim.dt``, 0.005 s) while the
rewards run every env step (``step_dt`` = 0.02 s); calling it once per env step with ``dt = step_dt``
is the coarser alternative. Per update, with ``c`` the foot's contact flag (net force > 1 N):

* touchdown (``current_air_time > 0`` and ``c``): ``last_air_time = current_air_time + dt``;
* lift-off (``current_contact_time > 0`` and not ``c``): ``last_contact_time = current_contact_time + dt``;
* ``current_air_time`` grows by ``dt`` while not in contact, else becomes 0; ``current_contact_time``
  grows by ``dt`` while in contact, else becomes 0.

The same call also writes Isaac Lab's ``compute_first_contact(step_dt)`` / ``compute_first_air(step_dt)``:
``first_contact`` is 1 when the foot is in contact and made that contact within the last ``step_dt``
(``0 < current_contact_time <= step_dt``), ``first_air`` likewise for the air time; i.e. "landed / lifted
during this env step". The values written by the last update of an env step are the ones to use. Isaac
Lab compares ``time < step_dt + 1e-8``; as the timers only take multiples of ``dt`` this uses the
float-robust ``time < step_dt + 0.5 dt``, which selects the same updates.

As in Isaac Lab, right after a reset a foot already on the ground counts as a touchdown
(``first_contact = 1``, with ``last_air_time = 0``).
"""

from __future__ import annotations

import warp as wp


@wp.struct
class FootTimers:
    """The per-foot timers and flags :func:`update_foot_timers` keeps ([num_envs, 4] each, the env's foot timers),
    as the reward kernel reads them."""

    current_air_time: wp.array2d(dtype=float)
    """Time since the foot last broke contact (s), 0 while in contact."""
    current_contact_time: wp.array2d(dtype=float)
    """Time since the foot last made contact (s), 0 while in the air."""
    last_air_time: wp.array2d(dtype=float)
    """Duration of the latest completed swing (s), set at touchdown."""
    last_contact_time: wp.array2d(dtype=float)
    """Duration of the latest completed stance (s), set at lift-off."""
    first_contact: wp.array2d(dtype=wp.int32)
    """1 where the foot landed during this env step."""
    first_air: wp.array2d(dtype=wp.int32)
    """1 where the foot lifted off during this env step."""


@wp.func
def within_step(time: float, step_dt: float, dt: float) -> wp.int32:
    """1 if ``0 < time`` and the mode began within the last ``step_dt`` (timers are multiples of ``dt``)."""
    if time > 0.0 and time < step_dt + 0.5 * dt:
        return 1
    return 0


@wp.kernel
def update_foot_timers(
    foot_contact: wp.array2d(dtype=wp.int32),
    dt: float,
    step_dt: float,
    current_air_time: wp.array2d(dtype=float),
    current_contact_time: wp.array2d(dtype=float),
    last_air_time: wp.array2d(dtype=float),
    last_contact_time: wp.array2d(dtype=float),
    first_contact: wp.array2d(dtype=wp.int32),
    first_air: wp.array2d(dtype=wp.int32),
):
    """One contact-sensor update of every foot; launch with ``dim=(num_envs, num_feet)``.

    ``foot_contact`` is read; the four timers are read and updated in place; ``first_contact`` and
    ``first_air`` are written.
    """
    e, f = wp.tid()
    in_contact = foot_contact[e, f] != 0
    air = current_air_time[e, f]
    contact = current_contact_time[e, f]

    if in_contact and air > 0.0:
        last_air_time[e, f] = air + dt
    if (not in_contact) and contact > 0.0:
        last_contact_time[e, f] = contact + dt

    if in_contact:
        air = 0.0
        contact = contact + dt
    else:
        air = air + dt
        contact = 0.0
    current_air_time[e, f] = air
    current_contact_time[e, f] = contact

    first_contact[e, f] = within_step(contact, step_dt, dt)
    first_air[e, f] = within_step(air, step_dt, dt)


@wp.kernel
def reset_foot_timers(
    reset_mask: wp.array(dtype=wp.int32),
    current_air_time: wp.array2d(dtype=float),
    current_contact_time: wp.array2d(dtype=float),
    last_air_time: wp.array2d(dtype=float),
    last_contact_time: wp.array2d(dtype=float),
    first_contact: wp.array2d(dtype=wp.int32),
    first_air: wp.array2d(dtype=wp.int32),
):
    """Zero all timers and flags of the feet of envs with ``reset_mask[e] != 0`` (``ContactSensor.reset``).

    Launch with ``dim=(num_envs, num_feet)``.
    """
    e, f = wp.tid()
    if reset_mask[e] == 0:
        return
    current_air_time[e, f] = 0.0
    current_contact_time[e, f] = 0.0
    last_air_time[e, f] = 0.0
    last_contact_time[e, f] = 0.0
    first_contact[e, f] = 0
    first_air[e, f] = 0
