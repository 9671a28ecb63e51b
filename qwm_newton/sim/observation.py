"""The layout of the 48-dim proprioceptive observation (the paper's o_t), shared by the env that writes it
and the world model that reads its command channels. Plain Python: importing it needs no simulator."""

from __future__ import annotations

OBS_GROUPS: tuple[tuple[str, int], ...] = (
    ("lin_vel", 3),
    ("ang_vel", 3),
    ("gravity", 3),
    ("command", 3),
    ("joint_pos", 12),
    ("joint_vel", 12),
    ("action", 12),
)
"""The observation's channel groups and their sizes, in order: base linear and angular velocity and projected
gravity (body frame), the velocity command (vx, vy, wz), joint positions relative to the default pose, joint
velocities, and the previous action."""


def obs_channels(group: str) -> tuple[int, int]:
    """Channels [lo, hi) of observation group ``group`` (a name of :data:`OBS_GROUPS`)."""
    lo = 0
    for name, size in OBS_GROUPS:
        if name == group:
            return lo, lo + size
        lo += size
    raise KeyError(f"no observation group '{group}' (known: {', '.join(name for name, _ in OBS_GROUPS)})")


PREDICTED_GROUPS: tuple[str, ...] = ("lin_vel", "ang_vel", "gravity", "joint_pos", "joint_vel")
"""The groups a dynamics model predicts and the open-loop NMSE scores: every group but the velocity command and the
previous action, which are inputs of an open-loop rollout (the paper treats the command channels "as inputs rather
than predicted quantities"; the previous action is the recorded action itself)."""


def predicted_channels() -> list[int]:
    """The observation channels of :data:`PREDICTED_GROUPS`, in order."""
    return [c for group in PREDICTED_GROUPS for c in range(*obs_channels(group))]
