"""Rigid transforms in NumPy (float64): quaternions are (x, y, z, w), Warp's order.

Used when authoring stages and when reading them back (forward kinematics), so both
sides share one convention.
"""

from __future__ import annotations

import numpy as np


def quat_to_matrix(q) -> np.ndarray:
    """Rotation matrix of a unit quaternion (x, y, z, w)."""
    x, y, z, w = (float(v) for v in q)
    n = x * x + y * y + z * z + w * w
    if n == 0.0:
        raise ValueError("zero quaternion")
    s = 2.0 / n
    return np.array(
        [
            [1 - s * (y * y + z * z), s * (x * y - z * w), s * (x * z + y * w)],
            [s * (x * y + z * w), 1 - s * (x * x + z * z), s * (y * z - x * w)],
            [s * (x * z - y * w), s * (y * z + x * w), 1 - s * (x * x + y * y)],
        ]
    )


def matrix_to_quat(m) -> np.ndarray:
    """Unit quaternion (x, y, z, w) with w >= 0 of a proper rotation matrix."""
    m = np.asarray(m, dtype=np.float64)
    tr = np.trace(m)
    if tr > 0:
        s = 2.0 * np.sqrt(tr + 1.0)
        w, x, y, z = 0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = 2.0 * np.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
        w, x, y, z = (m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s
    elif m[1, 1] > m[2, 2]:
        s = 2.0 * np.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
        w, x, y, z = (m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s
    else:
        s = 2.0 * np.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
        w, x, y, z = (m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s
    q = np.array([x, y, z, w])
    q /= np.linalg.norm(q)
    return -q if q[3] < 0 else q


def axis_angle_matrix(axis, angle: float) -> np.ndarray:
    """Rotation matrix about a unit ``axis`` by ``angle`` radians (Rodrigues)."""
    a = np.asarray(axis, dtype=np.float64)
    a = a / np.linalg.norm(a)
    k = np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])
    return np.eye(3) + np.sin(angle) * k + (1.0 - np.cos(angle)) * (k @ k)


def rotation_between(a, b) -> np.ndarray:
    """The smallest rotation matrix taking unit vector ``a`` onto unit vector ``b``."""
    a = np.asarray(a, dtype=np.float64) / np.linalg.norm(a)
    b = np.asarray(b, dtype=np.float64) / np.linalg.norm(b)
    c = float(np.dot(a, b))
    if c > 1.0 - 1e-12:
        return np.eye(3)
    if c < -1.0 + 1e-12:
        # 180 degrees about any axis orthogonal to a
        ortho = np.cross(a, [1.0, 0.0, 0.0])
        if np.linalg.norm(ortho) < 1e-6:
            ortho = np.cross(a, [0.0, 1.0, 0.0])
        return axis_angle_matrix(ortho, np.pi)
    v = np.cross(a, b)
    return axis_angle_matrix(v, np.arctan2(np.linalg.norm(v), c))


class Transform:
    """A rigid transform ``x -> R x + p`` (float64)."""

    __slots__ = ("p", "R")

    def __init__(self, p=(0.0, 0.0, 0.0), R=None):
        self.p = np.asarray(p, dtype=np.float64).reshape(3)
        self.R = np.eye(3) if R is None else np.asarray(R, dtype=np.float64).reshape(3, 3)

    @classmethod
    def from_pq(cls, p, q) -> Transform:
        """From a position and an (x, y, z, w) quaternion."""
        return cls(p, quat_to_matrix(q))

    @property
    def q(self) -> np.ndarray:
        """Rotation as an (x, y, z, w) quaternion."""
        return matrix_to_quat(self.R)

    def __mul__(self, other: Transform) -> Transform:
        return Transform(self.R @ other.p + self.p, self.R @ other.R)

    def inverse(self) -> Transform:
        Rt = self.R.T
        return Transform(-Rt @ self.p, Rt)

    def apply(self, point) -> np.ndarray:
        """Transform a point."""
        return self.R @ np.asarray(point, dtype=np.float64) + self.p


def joint_child_pose(parent: Transform, frame_parent: Transform, frame_child: Transform, angle: float = 0.0) -> Transform:
    """World pose of a revolute joint's child body: ``parent * frame_parent * Rot_x(angle) * frame_child^-1``.

    ``frame_parent``/``frame_child`` are the joint frame in the parent's and the child's body frame,
    with the joint axis as the frame's +X (the template's convention); at ``angle = 0`` the axis
    does not matter.
    """
    rotation = Transform(R=axis_angle_matrix((1.0, 0.0, 0.0), angle)) if angle else Transform()
    return parent * frame_parent * rotation * frame_child.inverse()
