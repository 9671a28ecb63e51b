"""Read and validate one robot stage written in the canonical template, and run its kinematics.

:func:`read_robot_stage` turns a ``.usda`` file that follows :mod:`qwm_newton.robots.template`
into immutable Python data in SI units (radians, metres, kilograms, N*m), checking every
structural and numeric fact that later code relies on. Any problem raises
:class:`~qwm_newton.errors.QwmInputError` naming the file and the offending prim.

:func:`forward_kinematics` places every body, joint and foot for given joint angles,
with numpy only (the stage has already been read).

Conventions: quaternions are ``(x, y, z, w)`` as in :mod:`qwm_newton.robots.spatial`; "world"
is the stage's world frame, in which the stage places the bodies at zero joint angles
(the template puts the base frame at the origin, so world = base frame there).
pxr is imported inside functions so ``import qwm_newton`` stays light.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import MappingProxyType

import numpy as np

from qwm_newton.errors import QwmInputError
from qwm_newton.robots import template as T
from qwm_newton.robots.spatial import Transform, joint_child_pose

POSITION_TOLERANCE_M = 1e-4
"""Largest disagreement (m) allowed between a joint's two frames at zero pose, and
between a calf's ``qwm:footPoint`` and its foot sphere's centre."""

ROTATION_TOLERANCE_RAD = 1e-3
"""Largest angle (rad) allowed between a joint's two frames at zero pose."""


def _frozen(a) -> np.ndarray:
    out = np.array(a, dtype=np.float64)
    out.setflags(write=False)
    return out


@dataclass(frozen=True)
class Pose:
    """A rigid pose: ``x_world = rotation @ x_local + position``."""

    position: np.ndarray
    """Origin of the local frame in the parent/world frame, m, shape (3,)."""
    rotation: np.ndarray
    """Rotation matrix taking local vectors to parent/world vectors, shape (3, 3)."""

    def transform(self) -> Transform:
        """As a :class:`qwm_newton.robots.spatial.Transform` (a mutable copy)."""
        return Transform(self.position.copy(), self.rotation.copy())

    @staticmethod
    def of(transform: Transform) -> Pose:
        """Freeze a :class:`~qwm_newton.robots.spatial.Transform`."""
        return Pose(_frozen(transform.p), _frozen(transform.R))


@dataclass(frozen=True)
class Body:
    """One rigid body of the template, as authored."""

    name: str
    """Template name, e.g. ``"FL_thigh"``."""
    prim_path: str
    """USD prim path of the body."""
    mass: float
    """``physics:mass``, kg (> 0)."""
    center_of_mass: np.ndarray
    """``physics:centerOfMass`` in the body frame, m, shape (3,)."""
    principal_moments: np.ndarray
    """``physics:diagonalInertia``: principal moments of inertia about the COM, kg*m^2, shape (3,)."""
    principal_axes: np.ndarray
    """``physics:principalAxes`` as a unit quaternion (x, y, z, w) rotating the principal
    frame into the body frame."""
    pose: Pose
    """World pose of the body frame at zero joint angles."""


@dataclass(frozen=True)
class Joint:
    """One revolute joint of the template, in SI units."""

    name: str
    """Template name, e.g. ``"FL_knee"``."""
    prim_path: str
    """USD prim path of the joint."""
    leg: str
    """Leg it belongs to (``"FL"``, ``"FR"``, ``"RL"``, ``"RR"``)."""
    kind: str
    """``"hip_abduction"``, ``"hip_flexion"`` or ``"knee"``."""
    body0: str
    """Template name of the parent body."""
    body1: str
    """Template name of the child body."""
    frame0: Pose
    """Joint frame in ``body0``'s frame (``physics:localPos0``/``localRot0``)."""
    frame1: Pose
    """Joint frame in ``body1``'s frame (``physics:localPos1``/``localRot1``)."""
    axis: np.ndarray
    """Unit rotation axis in ``body0``'s frame (the joint frame's +X), shape (3,)."""
    lower_limit: float
    """Lower position limit, rad."""
    upper_limit: float
    """Upper position limit, rad."""
    default_position: float
    """Default (standing) position, rad (``qwm:defaultJointPosition``)."""
    effort_limit: float
    """Torque limit, N*m (``qwm:effortLimit``, > 0)."""
    velocity_limit: float
    """Speed limit, rad/s (``qwm:velocityLimit``); NaN where the sources give none."""
    stiffness: float
    """PD stiffness, N*m/rad (``qwm:stiffness``)."""
    damping: float
    """PD damping, N*m*s/rad (``qwm:damping``)."""


@dataclass(frozen=True)
class Foot:
    """The foot of one leg: the centre of the sphere collider on the calf."""

    leg: str
    """Leg name."""
    point: np.ndarray
    """Foot point (sphere centre) in the calf frame, m, shape (3,) (``qwm:footPoint``)."""
    radius: float
    """Foot sphere radius, m."""


@dataclass(frozen=True)
class RobotStage:
    """A validated robot stage in the canonical template."""

    path: str
    """File the stage was read from."""
    root_prim: str
    """Path of the default prim, ``/<robot_id>``."""
    robot_id: str
    """``qwm:robotId``."""
    nominal_base_height: float
    """``qwm:nominalBaseHeight``, m."""
    touchdown_base_height: float
    """``qwm:touchdownBaseHeight``, m: base height at which the lowest foot touches flat
    ground in the default pose."""
    actuator_model: str
    """``qwm:actuatorModel`` (free text; empty if unauthored)."""
    source: str
    """``qwm:source`` (free text; empty if unauthored)."""
    provenance_notes: tuple[str, ...]
    """``qwm:provenanceNotes`` (empty if unauthored)."""
    bodies: Mapping[str, Body]
    """The 13 bodies by template name, in :data:`~qwm_newton.robots.template.BODY_NAMES` order."""
    joints: Mapping[str, Joint]
    """The 12 joints by template name, in :data:`~qwm_newton.robots.template.JOINT_NAMES` order."""
    feet: Mapping[str, Foot]
    """The 4 feet by leg name, in :data:`~qwm_newton.robots.template.LEG_NAMES` order."""

    @property
    def total_mass(self) -> float:
        """Sum of the 13 body masses, kg."""
        return float(sum(b.mass for b in self.bodies.values()))

    def default_joint_positions(self) -> np.ndarray:
        """Default joint positions (rad) in canonical joint order, shape (12,)."""
        return np.array([self.joints[n].default_position for n in T.JOINT_NAMES])


@dataclass(frozen=True)
class KinematicState:
    """World-frame result of :func:`forward_kinematics`, arrays in canonical order."""

    joint_positions: np.ndarray
    """The joint angles used, rad, shape (12,) in :data:`~qwm_newton.robots.template.JOINT_NAMES` order."""
    body_positions: np.ndarray
    """Body frame origins, m, shape (13, 3) in :data:`~qwm_newton.robots.template.BODY_NAMES` order."""
    body_rotations: np.ndarray
    """Body frame rotations (local -> world), shape (13, 3, 3)."""
    joint_origins: np.ndarray
    """Joint frame origins, m, shape (12, 3)."""
    joint_axes: np.ndarray
    """Unit joint axes, shape (12, 3)."""
    foot_points: np.ndarray
    """Foot points (foot sphere centres), m, shape (4, 3) in :data:`~qwm_newton.robots.template.LEG_NAMES` order."""

    def body_pose(self, name: str) -> Pose:
        """World pose of the body ``name``."""
        i = T.BODY_NAMES.index(name)
        return Pose(self.body_positions[i], self.body_rotations[i])

    def joint_origin(self, name: str) -> np.ndarray:
        """World origin of the joint ``name``."""
        return self.joint_origins[T.JOINT_NAMES.index(name)]

    def joint_axis(self, name: str) -> np.ndarray:
        """World axis of the joint ``name``."""
        return self.joint_axes[T.JOINT_NAMES.index(name)]

    def foot_point(self, leg: str) -> np.ndarray:
        """World foot point of ``leg``."""
        return self.foot_points[T.LEG_NAMES.index(leg)]

    def in_base_frame(self) -> KinematicState:
        """The same state expressed in the base body's frame."""
        R0 = self.body_rotations[0]
        p0 = self.body_positions[0]

        def pts(a):
            return _frozen((np.asarray(a) - p0) @ R0)

        return KinematicState(
            joint_positions=self.joint_positions,
            body_positions=pts(self.body_positions),
            body_rotations=_frozen(np.einsum("ji,njk->nik", R0, self.body_rotations)),
            joint_origins=pts(self.joint_origins),
            joint_axes=_frozen(np.asarray(self.joint_axes) @ R0),
            foot_points=pts(self.foot_points),
        )


# --------------------------------------------------------------------------- reading


class _Reader:
    """Reads attributes of one stage, raising QwmInputError that names file and prim."""

    def __init__(self, path: str):
        self.path = path

    def fail(self, message: str, prim=None) -> QwmInputError:
        prim_path = None if prim is None else (prim if isinstance(prim, str) else str(prim.GetPath()))
        return QwmInputError(message, path=self.path, prim=prim_path)

    def raw(self, prim, name: str, *, required: bool = True):
        attr = prim.GetAttribute(name)
        value = attr.Get() if attr and attr.IsValid() else None
        if value is None and required:
            raise self.fail(f"missing attribute {name}", prim)
        return value

    def numbers(self, prim, name: str, size: int | None, *, allow_nan: bool = False) -> np.ndarray | float:
        value = self.raw(prim, name)
        try:
            if size is None:
                arr = np.array(float(value))
            elif hasattr(value, "GetReal"):  # Gf.Quat*: store as (x, y, z, w)
                im = value.GetImaginary()
                arr = np.array([im[0], im[1], im[2], value.GetReal()], dtype=np.float64)
            else:
                arr = np.array([float(v) for v in value], dtype=np.float64)
        except (TypeError, ValueError):
            raise self.fail(f"attribute {name} is not numeric (got {value!r})", prim) from None
        if size is not None and arr.shape != (size,):
            raise self.fail(f"attribute {name} has {arr.size} components, expected {size}", prim)
        bad = ~np.isfinite(arr)
        if allow_nan:
            bad &= ~np.isnan(arr)
        if bad.any():
            raise self.fail(f"attribute {name} is not finite ({_fmt(arr)})", prim)
        return float(arr) if size is None else arr

    def number(self, prim, name: str, *, allow_nan: bool = False) -> float:
        return self.numbers(prim, name, None, allow_nan=allow_nan)  # type: ignore[return-value]

    def text(self, prim, name: str, *, required: bool = True) -> str:
        value = self.raw(prim, name, required=required)
        if value is None:
            return ""
        if not isinstance(value, str):
            raise self.fail(f"attribute {name} is not a string", prim)
        return value

    def unit_quat(self, prim, name: str) -> np.ndarray:
        q = self.numbers(prim, name, 4)
        n = float(np.linalg.norm(q))
        if n < 1e-6:
            raise self.fail(f"attribute {name} is a zero quaternion", prim)
        return q / n


def _fmt(arr) -> str:
    a = np.atleast_1d(arr)
    return ", ".join(f"{v:g}" for v in a)


def open_stage(path: Path):
    """``Usd.Stage.Open`` with a missing, non-file or unparsable stage (a truncated ``.usda``) as a
    one-line :class:`~qwm_newton.errors.QwmInputError` instead of USD's multi-line error."""
    from pxr import Tf, Usd

    spath = str(path)
    if not path.exists():
        raise QwmInputError("no such file", path=spath)
    if not path.is_file():
        raise QwmInputError("not a file", path=spath)
    try:
        stage = Usd.Stage.Open(spath, Usd.Stage.LoadAll)
    except Tf.ErrorException as exc:
        first = str(exc).strip().splitlines()
        detail = first[-1].strip() if first else "unreadable"
        raise QwmInputError(f"not a readable USD stage ({detail})", path=spath) from None
    if stage is None:
        raise QwmInputError("not a readable USD stage", path=spath)
    return stage


def read_robot_stage(path: str | Path, stage=None) -> RobotStage:
    """Open ``path`` (or read ``stage``, the ``Usd.Stage`` of ``path`` already opened by :func:`open_stage`),
    check it against the canonical template and return its contents in SI units.

    Raises :class:`~qwm_newton.errors.QwmInputError` (naming the file and, where there is
    one, the prim) for: a missing or unreadable file; no default prim, or one without
    ``PhysicsArticulationRootAPI``; stage units other than Z-up metres/kilograms; not a
    quadruped of the template (legs other than FL, FR, RL, RR, an extra rigid body, no
    base); a leg without its three segments (a missing hip/thigh/calf body or joint, or
    foot); a body without ``PhysicsMassAPI``, without an authored mass or with mass <= 0;
    a non-finite number (NaN or inf; only ``qwm:velocityLimit`` may be NaN, meaning
    unknown); a joint that is not the template's revolute X-axis joint between the
    template's bodies; joint frames that disagree with the body placements at zero pose.
    """
    from pxr import UsdGeom, UsdPhysics

    path = Path(path)
    spath = str(path)
    stage = open_stage(path) if stage is None else stage
    rd = _Reader(spath)

    root = stage.GetDefaultPrim()
    if not root or not root.IsValid():
        raise rd.fail("the stage has no defaultPrim")
    root_path = str(root.GetPath())
    if not root.HasAPI(UsdPhysics.ArticulationRootAPI):
        raise rd.fail("no PhysicsArticulationRootAPI on the default prim (not an articulation)", root)

    if UsdGeom.GetStageUpAxis(stage) != UsdGeom.Tokens.z:
        raise rd.fail(f"upAxis is {UsdGeom.GetStageUpAxis(stage)}, expected Z")
    mpu = UsdGeom.GetStageMetersPerUnit(stage)
    if not math.isclose(mpu, 1.0, rel_tol=1e-9):
        raise rd.fail(f"metersPerUnit is {mpu:g}, expected 1")
    kpu = UsdPhysics.GetStageKilogramsPerUnit(stage)
    if not math.isclose(kpu, 1.0, rel_tol=1e-9):
        raise rd.fail(f"kilogramsPerUnit is {kpu:g}, expected 1")

    _check_topology(stage, root, rd)

    bodies = {name: _read_body(stage, root_path, name, rd) for name in T.BODY_NAMES}
    joints = {name: _read_joint(stage, root_path, name, bodies, rd) for name in T.JOINT_NAMES}
    feet = {leg: _read_foot(stage, root_path, leg, rd) for leg in T.LEG_NAMES}

    robot_id = rd.text(root, T.ATTR_ROBOT_ID)
    if not robot_id:
        raise rd.fail(f"attribute {T.ATTR_ROBOT_ID} is empty", root)
    notes = rd.raw(root, T.ATTR_NOTES, required=False)
    return RobotStage(
        path=spath,
        root_prim=root_path,
        robot_id=robot_id,
        nominal_base_height=rd.number(root, T.ATTR_BASE_HEIGHT),
        touchdown_base_height=rd.number(root, T.ATTR_TOUCH_HEIGHT),
        actuator_model=rd.text(root, T.ATTR_ACTUATOR_MODEL, required=False),
        source=rd.text(root, T.ATTR_SOURCE, required=False),
        provenance_notes=tuple(str(n) for n in notes) if notes is not None else (),
        bodies=MappingProxyType(bodies),
        joints=MappingProxyType(joints),
        feet=MappingProxyType(feet),
    )


def _check_topology(stage, root, rd: _Reader) -> None:
    """Quadruped of the template: exactly the 13 template rigid bodies and 4 complete legs."""
    from pxr import Usd, UsdPhysics

    root_path = str(root.GetPath())
    rigid = {
        str(p.GetPath())
        for p in Usd.PrimRange(root)
        if p.HasAPI(UsdPhysics.RigidBodyAPI)
    }
    expected = {f"{root_path}/{n}" for n in T.BODY_NAMES}
    extra = sorted(rigid - expected)

    # Legs are recognised by the "<leg>_" prefix of rigid bodies and joints under the root.
    def leg_of(name: str) -> str | None:
        head, sep, _ = name.partition("_")
        return head if sep and head and name != T.BASE_NAME else None

    names = [p.rsplit("/", 1)[-1] for p in rigid if p != f"{root_path}/{T.BASE_NAME}"]
    joints_scope = stage.GetPrimAtPath(f"{root_path}/{T.JOINTS_SCOPE}")
    if joints_scope:
        names += [c.GetName() for c in joints_scope.GetChildren() if c.IsA(UsdPhysics.Joint)]
    legs_found = sorted({leg for n in names if (leg := leg_of(n)) is not None})
    unknown_legs = [leg for leg in legs_found if leg not in T.LEG_NAMES]
    present = [leg for leg in T.LEG_NAMES if leg in legs_found]
    if unknown_legs or len(present) != T.NUM_LEGS:
        found = ", ".join(legs_found) or "none"
        raise rd.fail(
            f"not a quadruped of the template: found {len(legs_found)} leg(s) ({found}), "
            f"expected {T.NUM_LEGS} ({', '.join(T.LEG_NAMES)})",
            root,
        )
    if extra:
        raise rd.fail("not a quadruped of the template: unexpected rigid body", extra[0])
    if joints_scope:
        for child in joints_scope.GetChildren():
            if child.IsA(UsdPhysics.Joint) and child.GetName() not in T.JOINT_NAMES:
                raise rd.fail("not a quadruped of the template: unexpected joint", child)

    base = stage.GetPrimAtPath(f"{root_path}/{T.BASE_NAME}")
    if not base or not base.HasAPI(UsdPhysics.RigidBodyAPI):
        raise rd.fail("not a quadruped of the template: missing base rigid body", f"{root_path}/{T.BASE_NAME}")

    for leg in T.LEG_NAMES:
        for body in T.leg_body_names(leg):
            prim = stage.GetPrimAtPath(f"{root_path}/{body}")
            if not prim or not prim.HasAPI(UsdPhysics.RigidBodyAPI):
                raise rd.fail(
                    f"leg {leg} does not have three segments: missing rigid body {body}", f"{root_path}/{body}"
                )
        for joint in T.leg_joint_names(leg):
            jpath = f"{root_path}/{T.JOINTS_SCOPE}/{joint}"
            prim = stage.GetPrimAtPath(jpath)
            if not prim or not prim.IsA(UsdPhysics.Joint):
                raise rd.fail(f"leg {leg} does not have three segments: missing joint {joint}", jpath)


def _world_pose(prim, rd: _Reader) -> Pose:
    from pxr import Usd, UsdGeom

    m = np.array(UsdGeom.Xformable(prim).ComputeLocalToWorldTransform(Usd.TimeCode.Default()), dtype=np.float64)
    if not np.all(np.isfinite(m)):
        raise rd.fail("transform is not finite", prim)
    R = m[:3, :3].T  # Gf matrices act on row vectors
    if not np.allclose(R.T @ R, np.eye(3), atol=1e-5) or np.linalg.det(R) <= 0:
        raise rd.fail("body transform is not a rigid motion (scaled or sheared)", prim)
    return Pose(_frozen(m[3, :3]), _frozen(R))


def _read_body(stage, root_path: str, name: str, rd: _Reader) -> Body:
    from pxr import UsdPhysics

    prim = stage.GetPrimAtPath(f"{root_path}/{name}")
    if not prim.HasAPI(UsdPhysics.MassAPI):
        raise rd.fail("body has no PhysicsMassAPI", prim)
    attr = UsdPhysics.MassAPI(prim).GetMassAttr()
    if not attr.HasAuthoredValue():
        raise rd.fail("body has no MassAPI mass (physics:mass not authored)", prim)
    mass = rd.number(prim, "physics:mass")
    if mass <= 0.0:
        raise rd.fail(f"body mass must be > 0 kg (got {mass:g})", prim)
    com = rd.numbers(prim, "physics:centerOfMass", 3)
    moments = rd.numbers(prim, "physics:diagonalInertia", 3)
    if np.any(moments < 0.0):
        raise rd.fail(f"physics:diagonalInertia has a negative moment ({_fmt(moments)})", prim)
    axes = rd.unit_quat(prim, "physics:principalAxes")
    return Body(
        name=name,
        prim_path=str(prim.GetPath()),
        mass=mass,
        center_of_mass=_frozen(com),
        principal_moments=_frozen(moments),
        principal_axes=_frozen(axes),
        pose=_world_pose(prim, rd),
    )


def _target_body(prim, rel_name: str, root_path: str, rd: _Reader) -> str:
    rel = prim.GetRelationship(rel_name)
    targets = rel.GetTargets() if rel else []
    if len(targets) != 1:
        raise rd.fail(f"{rel_name} must target exactly one body (has {len(targets)})", prim)
    target = str(targets[0])
    parent, _, leaf = target.rpartition("/")
    if parent != root_path or leaf not in T.BODY_NAMES:
        raise rd.fail(f"{rel_name} targets {target}, which is not a template body", prim)
    return leaf


def _read_joint(stage, root_path: str, name: str, bodies: Mapping[str, Body], rd: _Reader) -> Joint:
    from pxr import UsdPhysics

    prim = stage.GetPrimAtPath(f"{root_path}/{T.JOINTS_SCOPE}/{name}")
    leg, _, kind = name.partition("_")
    if not prim.IsA(UsdPhysics.RevoluteJoint):
        raise rd.fail(f"joint is a {prim.GetTypeName() or 'typeless prim'}, expected PhysicsRevoluteJoint", prim)
    axis_token = rd.raw(prim, "physics:axis")
    if axis_token != "X":
        raise rd.fail(f"physics:axis is {axis_token!r}, expected 'X'", prim)

    seq = (T.BASE_NAME,) + T.leg_body_names(leg)
    k = T.JOINT_KINDS.index(kind)
    want0, want1 = seq[k], seq[k + 1]
    body0 = _target_body(prim, "physics:body0", root_path, rd)
    body1 = _target_body(prim, "physics:body1", root_path, rd)
    if (body0, body1) != (want0, want1):
        raise rd.fail(f"joint connects {body0} -> {body1}, expected {want0} -> {want1}", prim)

    if rd.text(prim, T.ATTR_LEG) != leg:
        raise rd.fail(f"{T.ATTR_LEG} is {rd.text(prim, T.ATTR_LEG)!r}, expected {leg!r}", prim)
    if rd.text(prim, T.ATTR_JOINT_KIND) != kind:
        raise rd.fail(f"{T.ATTR_JOINT_KIND} is {rd.text(prim, T.ATTR_JOINT_KIND)!r}, expected {kind!r}", prim)

    frame0 = Transform.from_pq(rd.numbers(prim, "physics:localPos0", 3), rd.unit_quat(prim, "physics:localRot0"))
    frame1 = Transform.from_pq(rd.numbers(prim, "physics:localPos1", 3), rd.unit_quat(prim, "physics:localRot1"))

    # At zero angle both joint frames must coincide in the world (bodies are placed at zero pose).
    w0 = bodies[body0].pose.transform() * frame0
    w1 = bodies[body1].pose.transform() * frame1
    gap = float(np.linalg.norm(w0.p - w1.p))
    if gap > POSITION_TOLERANCE_M:
        raise rd.fail(f"joint frames disagree with the body placements by {gap:.3g} m at zero pose", prim)
    cos = np.clip((np.trace(w0.R.T @ w1.R) - 1.0) / 2.0, -1.0, 1.0)
    angle = float(np.arccos(cos))
    if angle > ROTATION_TOLERANCE_RAD:
        raise rd.fail(f"joint frames disagree with the body placements by {angle:.3g} rad at zero pose", prim)

    lower = math.radians(rd.number(prim, "physics:lowerLimit"))
    upper = math.radians(rd.number(prim, "physics:upperLimit"))
    if lower > upper:
        raise rd.fail(f"lowerLimit {math.degrees(lower):g} deg exceeds upperLimit {math.degrees(upper):g} deg", prim)
    effort = rd.number(prim, T.ATTR_EFFORT_LIMIT)
    if effort <= 0.0:
        raise rd.fail(f"{T.ATTR_EFFORT_LIMIT} must be > 0 N*m (got {effort:g})", prim)
    velocity = rd.number(prim, T.ATTR_VELOCITY_LIMIT, allow_nan=True)
    if velocity <= 0.0:
        raise rd.fail(f"{T.ATTR_VELOCITY_LIMIT} must be > 0 rad/s or NaN (got {velocity:g})", prim)
    stiffness = rd.number(prim, T.ATTR_STIFFNESS)
    damping = rd.number(prim, T.ATTR_DAMPING)
    if stiffness < 0.0 or damping < 0.0:
        raise rd.fail(f"negative PD gain (stiffness {stiffness:g}, damping {damping:g})", prim)

    return Joint(
        name=name,
        prim_path=str(prim.GetPath()),
        leg=leg,
        kind=kind,
        body0=body0,
        body1=body1,
        frame0=Pose.of(frame0),
        frame1=Pose.of(frame1),
        axis=_frozen(frame0.R[:, 0]),
        lower_limit=lower,
        upper_limit=upper,
        default_position=rd.number(prim, T.ATTR_DEFAULT_POS),
        effort_limit=effort,
        velocity_limit=velocity,
        stiffness=stiffness,
        damping=damping,
    )


def _read_foot(stage, root_path: str, leg: str, rd: _Reader) -> Foot:
    from pxr import Usd, UsdGeom

    calf = stage.GetPrimAtPath(f"{root_path}/{leg}_calf")
    point = rd.numbers(calf, T.ATTR_FOOT_POINT, 3)
    sphere = stage.GetPrimAtPath(f"{root_path}/{leg}_calf/{T.FOOT_COLLIDER}")
    if not sphere or not sphere.IsA(UsdGeom.Sphere):
        raise rd.fail(
            f"leg {leg} does not have three segments: no foot sphere {T.FOOT_COLLIDER} on {leg}_calf",
            f"{root_path}/{leg}_calf/{T.FOOT_COLLIDER}",
        )
    radius = rd.number(sphere, "radius")
    if radius <= 0.0:
        raise rd.fail(f"foot radius must be > 0 m (got {radius:g})", sphere)
    local = np.array(UsdGeom.Xformable(sphere).GetLocalTransformation(Usd.TimeCode.Default()), dtype=np.float64)
    centre = local[3, :3]
    if not np.all(np.isfinite(centre)) or float(np.linalg.norm(centre - point)) > POSITION_TOLERANCE_M:
        raise rd.fail(
            f"foot sphere centre ({_fmt(centre)}) differs from {T.ATTR_FOOT_POINT} ({_fmt(point)})", sphere
        )
    return Foot(leg=leg, point=_frozen(point), radius=radius)


# --------------------------------------------------------------------------- kinematics


def forward_kinematics(
    stage: RobotStage, joint_positions: Sequence[float] | np.ndarray | Mapping[str, float]
) -> KinematicState:
    """World poses of all bodies, joints and feet for the given joint angles.

    ``joint_positions`` is either 12 angles (rad) in canonical
    :data:`~qwm_newton.robots.template.JOINT_NAMES` order or a mapping from joint name to angle
    (joints left out stay at 0). The base keeps the pose the stage gives it; each child
    body follows ``X_child = X_parent * frame0 * Rot_x(q) * frame1^-1``, a rotation by
    ``q`` about the joint frame's +X (the joint axis). At all-zero angles this reproduces
    the stage's body placements.
    """
    if isinstance(joint_positions, Mapping):
        unknown = sorted(set(joint_positions) - set(T.JOINT_NAMES))
        if unknown:
            raise ValueError(f"unknown joint name(s): {', '.join(unknown)}")
        q = np.array([float(joint_positions.get(n, 0.0)) for n in T.JOINT_NAMES])
    else:
        q = np.asarray(joint_positions, dtype=np.float64).reshape(-1)
        if q.shape != (T.NUM_JOINTS,):
            raise ValueError(f"expected {T.NUM_JOINTS} joint positions, got {q.size}")
    if not np.all(np.isfinite(q)):
        raise ValueError("joint positions must be finite")

    world: dict[str, Transform] = {T.BASE_NAME: stage.bodies[T.BASE_NAME].pose.transform()}
    origins = np.zeros((T.NUM_JOINTS, 3))
    axes = np.zeros((T.NUM_JOINTS, 3))
    for i, name in enumerate(T.JOINT_NAMES):  # leg-major, base outwards: parents come first
        joint = stage.joints[name]
        jw = world[joint.body0] * joint.frame0.transform()
        origins[i] = jw.p
        axes[i] = jw.R[:, 0]
        world[joint.body1] = joint_child_pose(world[joint.body0], joint.frame0.transform(), joint.frame1.transform(), q[i])

    feet = np.array([world[f"{leg}_calf"].apply(stage.feet[leg].point) for leg in T.LEG_NAMES])
    return KinematicState(
        joint_positions=_frozen(q),
        body_positions=_frozen([world[b].p for b in T.BODY_NAMES]),
        body_rotations=_frozen([world[b].R for b in T.BODY_NAMES]),
        joint_origins=_frozen(origins),
        joint_axes=_frozen(axes),
        foot_points=_frozen(feet),
    )


__all__ = [
    "Body",
    "Foot",
    "Joint",
    "KinematicState",
    "Pose",
    "RobotStage",
    "forward_kinematics",
    "read_robot_stage",
]
