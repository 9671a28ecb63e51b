"""Author canonical-template USD stages from MJCF/URDF robot descriptions.

Reading uses Newton's own importers (``ModelBuilder.add_mjcf`` / ``add_urdf`` with
``collapse_fixed_joints=True`` and zero shape density, so only the description's
``<inertial>`` masses count and links welded to a parent are merged into it with their
mass, centre of mass and inertia combined by Newton). Writing uses UsdPhysics schemas;
facts with no UsdPhysics home go in ``qwm:`` attributes (see :mod:`qwm_newton.robots.template`).

What is carried over unchanged (up to the float32 precision of Newton's builder, undone by
printing each value as the shortest decimal that round-trips through float32): every
body's mass, centre of mass and inertia (as principal moments and principal axes), every
joint frame, axis and limit. What is derived, and documented in ``qwm:provenanceNotes`` of
each stage: the primitive colliders (trunk box, hip sphere, link capsules; the foot
sphere is the description's own), the touchdown base height, and any actuator value the
facts file leaves open.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from qwm_newton.errors import QwmInputError
from qwm_newton.robots import template as T
from qwm_newton.robots.spatial import Transform, joint_child_pose, matrix_to_quat, rotation_between


@dataclass
class BodyFacts:
    """Inertial facts of one template body, in its own frame."""

    source_name: str
    """Link/body name in the description (after fixed links were merged into it)."""
    mass: float
    """Mass in kg."""
    com: np.ndarray
    """Centre of mass in the body frame (m)."""
    inertia: np.ndarray
    """3x3 inertia tensor about the COM, body frame (kg m^2)."""
    pose: Transform
    """World pose at zero joint angles with the base frame at the origin."""
    round_radius: float | None = None
    """Radius of the thickest round primitive collider of this body in the description, if any."""
    box_half_extents: np.ndarray | None = None
    """Half extents of the largest box collider of this body in the description, if any."""
    box_pose: Transform | None = None
    """Pose of that box in the body frame."""


@dataclass
class JointFacts:
    """One revolute joint of the template."""

    source_name: str
    """Joint name in the description."""
    parent: str
    """Template name of body0."""
    child: str
    """Template name of body1."""
    frame_parent: Transform
    """Joint frame in body0's frame; its +X is the joint axis."""
    frame_child: Transform
    """Joint frame in body1's frame; equal to frame_parent in world at zero pose."""
    lower: float
    """Lower position limit (rad)."""
    upper: float
    """Upper position limit (rad)."""
    stiffness: float = math.nan
    """PD stiffness (N m / rad)."""
    damping: float = math.nan
    """PD damping (N m s / rad)."""
    effort_limit: float = math.nan
    """Torque limit (N m)."""
    velocity_limit: float = math.nan
    """Velocity limit (rad/s); NaN where no source gives one."""
    saturation_effort: float = math.nan
    """Peak torque of a DC-motor torque-speed model (N m); NaN where no source gives one."""
    default_position: float = math.nan
    """Default standing joint position (rad)."""
    armature: float = math.nan
    """Joint armature (reflected rotor inertia, kg m^2) from the description; NaN where it gives none."""


@dataclass
class RobotFacts:
    """Everything a template stage holds, before it is written."""

    robot_id: str
    description: Path
    bodies: dict[str, BodyFacts]
    joints: dict[str, JointFacts]
    foot_points: dict[str, np.ndarray]
    """Per leg: foot point (foot sphere centre) in the calf frame."""
    foot_radius: dict[str, float]
    nominal_base_height: float = math.nan
    touchdown_base_height: float = math.nan
    actuator_model: str = "ideal PD (description gains)"
    source: str = ""
    notes: list[str] = field(default_factory=list)


def f32(x: float) -> float:
    """The shortest decimal that round-trips through float32, as a float64.

    Newton's builder stores float32; this recovers the description's decimal value
    (0.1881 instead of 0.18809999525547028) for any value with at most ~7 digits.
    """
    return float(np.format_float_positional(np.float32(x), unique=True, trim="-"))


def _f32v(v) -> np.ndarray:
    return np.array([f32(x) for x in np.asarray(v, dtype=np.float64).ravel()]).reshape(np.shape(v))


def _tf(xform) -> Transform:
    """Warp transformf -> Transform (position rounded back to the description decimals)."""
    vals = [float(v) for v in xform]
    q = np.array(vals[3:7])
    q /= np.linalg.norm(q)
    return Transform.from_pq(_f32v(vals[:3]), q)


def _load_builder(path: Path):
    import warnings

    from qwm_newton.sim.warp_runtime import import_newton

    newton = import_newton()
    builder = newton.ModelBuilder()
    builder.default_shape_cfg.density = 0.0  # only <inertial> masses count
    suffix = path.suffix.lower()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            if suffix == ".urdf":
                builder.add_urdf(str(path), floating=True, collapse_fixed_joints=True, hide_visuals=True)
            elif suffix in (".xml", ".mjcf"):
                builder.add_mjcf(
                    str(path),
                    floating=True,
                    collapse_fixed_joints=True,
                    parse_meshes=False,
                    parse_visuals=False,
                    parse_sites=False,
                )
            else:
                raise QwmInputError("not a robot description (expected .urdf, .xml or .mjcf)", path=str(path))
        except QwmInputError:
            raise
        except Exception as exc:  # importer errors: malformed XML, unknown tags...
            first_line = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
            raise QwmInputError(f"cannot import description: {first_line}", path=str(path)) from exc
    return builder


def _leaf(label: str) -> str:
    return label.rsplit("/", 1)[-1]


def read_description(path: str | Path, robot_id: str | None = None) -> RobotFacts:
    """Read an MJCF/URDF quadruped into :class:`RobotFacts` in the canonical template.

    Raises :class:`QwmInputError` when the description is not a 12-joint quadruped with
    a base and three revolute joints per leg.
    """
    from qwm_newton.sim.warp_runtime import import_newton

    newton = import_newton()
    path = Path(path)
    if not path.is_file():
        raise QwmInputError("no such file", path=str(path))
    builder = _load_builder(path)
    robot_id = robot_id or path.stem

    free = [j for j in range(builder.joint_count) if builder.joint_type[j] == newton.JointType.FREE]
    revolute = [j for j in range(builder.joint_count) if builder.joint_type[j] == newton.JointType.REVOLUTE]
    if len(free) != 1:
        raise QwmInputError(f"expected one floating base, found {len(free)}", path=str(path))
    if len(revolute) != T.NUM_JOINTS or builder.joint_count != T.NUM_JOINTS + 1:
        raise QwmInputError(
            f"not a template quadruped: {len(revolute)} revolute of {builder.joint_count} joints (expected 12 revolute + free)",
            path=str(path),
        )
    base = builder.joint_child[free[0]]

    children: dict[int, list[int]] = {}
    for j in revolute:
        children.setdefault(builder.joint_parent[j], []).append(j)
    hips = children.get(base, [])
    if len(hips) != T.NUM_LEGS:
        raise QwmInputError(f"expected 4 legs on the base, found {len(hips)}", path=str(path))

    # zero-pose world poses by walking the joint tree (Newton's URDF importer leaves body_q at identity)
    body_world = {base: Transform()}
    pending = list(revolute)
    while pending:
        for j in list(pending):
            parent = builder.joint_parent[j]
            if parent in body_world:
                body_world[builder.joint_child[j]] = joint_child_pose(
                    body_world[parent], _tf(builder.joint_X_p[j]), _tf(builder.joint_X_c[j])
                )
                pending.remove(j)
                break
        else:
            raise QwmInputError("joint tree is not connected to the base", path=str(path))

    def joint_world_pos(j: int) -> np.ndarray:
        return (body_world[builder.joint_parent[j]] * _tf(builder.joint_X_p[j])).p

    chains: dict[str, list[int]] = {}
    for hj in hips:
        chain = [hj]
        while len(chain) < 3:
            nxt = children.get(builder.joint_child[chain[-1]], [])
            if len(nxt) != 1:
                raise QwmInputError(
                    f"leg starting at joint '{_leaf(builder.joint_label[hj])}' does not have three segments",
                    path=str(path),
                )
            chain.append(nxt[0])
        if children.get(builder.joint_child[chain[-1]]):
            raise QwmInputError(f"leg '{_leaf(builder.joint_label[hj])}' has more than three segments", path=str(path))
        x, y, _ = joint_world_pos(hj)
        leg = ("F" if x > 0 else "R") + ("L" if y > 0 else "R")
        if leg in chains:
            raise QwmInputError(f"two legs map to {leg}; hips must lie in four quadrants", path=str(path))
        chains[leg] = chain

    # shapes per body
    shapes: dict[int, list[int]] = {}
    for s in range(builder.shape_count):
        shapes.setdefault(builder.shape_body[s], []).append(s)

    def body_facts(b: int) -> BodyFacts:
        inertia = np.array([[float(builder.body_inertia[b][r][c]) for c in range(3)] for r in range(3)])
        facts = BodyFacts(
            source_name=_leaf(builder.body_label[b]),
            mass=f32(builder.body_mass[b]),
            com=_f32v(list(builder.body_com[b])),
            inertia=0.5 * (inertia + inertia.T),
            pose=body_world[b],
        )
        check_inertial(facts, path)
        best_box = 0.0
        for s in shapes.get(b, []):
            kind = builder.shape_type[s]
            scale = [float(v) for v in builder.shape_scale[s]]
            if kind in (newton.GeoType.SPHERE, newton.GeoType.CAPSULE, newton.GeoType.CYLINDER):
                facts.round_radius = max(facts.round_radius or 0.0, f32(scale[0]))
            elif kind == newton.GeoType.BOX:
                vol = scale[0] * scale[1] * scale[2]
                if vol > best_box:
                    best_box = vol
                    facts.box_half_extents = _f32v(scale)
                    facts.box_pose = _tf(builder.shape_transform[s])
        return facts

    bodies: dict[str, BodyFacts] = {T.BASE_NAME: body_facts(base)}
    joints: dict[str, JointFacts] = {}
    foot_points: dict[str, np.ndarray] = {}
    foot_radius: dict[str, float] = {}
    x_axis = np.array([1.0, 0.0, 0.0])
    for leg in T.LEG_NAMES:
        if leg not in chains:
            raise QwmInputError(f"no {leg} leg found", path=str(path))
        chain = chains[leg]
        parent_name = T.BASE_NAME
        for j, kind, seg in zip(chain, T.JOINT_KINDS, T.LEG_SEGMENTS, strict=True):
            child_name = f"{leg}_{seg}"
            bodies[child_name] = body_facts(builder.joint_child[j])
            qd = builder.joint_qd_start[j]
            axis = np.array([float(v) for v in builder.joint_axis[qd]])
            align = Transform(R=rotation_between(x_axis, axis))
            joints[f"{leg}_{kind}"] = JointFacts(
                source_name=_leaf(builder.joint_label[j]),
                parent=parent_name,
                child=child_name,
                frame_parent=_tf(builder.joint_X_p[j]) * align,
                frame_child=_tf(builder.joint_X_c[j]) * align,
                lower=f32(builder.joint_limit_lower[qd]),
                upper=f32(builder.joint_limit_upper[qd]),
                stiffness=f32(builder.joint_target_ke[qd]) if builder.joint_target_ke[qd] > 0 else math.nan,
                damping=f32(builder.joint_target_kd[qd]) if builder.joint_target_kd[qd] > 0 else math.nan,
                effort_limit=f32(builder.joint_effort_limit[qd]) if builder.joint_effort_limit[qd] < 1e5 else math.nan,
                velocity_limit=f32(builder.joint_velocity_limit[qd]) if builder.joint_velocity_limit[qd] < 1e5 else math.nan,
                armature=f32(builder.joint_armature[qd]) if builder.joint_armature[qd] > 0 else math.nan,
            )
            parent_name = child_name
        calf = builder.joint_child[chain[2]]
        knee_in_calf = _tf(builder.joint_X_c[chain[2]]).p
        spheres = [s for s in shapes.get(calf, []) if builder.shape_type[s] == newton.GeoType.SPHERE]
        if not spheres:
            raise QwmInputError(f"{leg} calf '{_leaf(builder.body_label[calf])}' has no sphere foot collider", path=str(path))
        foot = max(spheres, key=lambda s: np.linalg.norm(_tf(builder.shape_transform[s]).p - knee_in_calf))
        foot_points[leg] = _tf(builder.shape_transform[foot]).p
        foot_radius[leg] = f32(builder.shape_scale[foot][0])

    return RobotFacts(
        robot_id=robot_id,
        description=path,
        bodies=bodies,
        joints=joints,
        foot_points=foot_points,
        foot_radius=foot_radius,
        source=f"{path.name} (read with Newton's {'URDF' if path.suffix.lower() == '.urdf' else 'MJCF'} importer, fixed links merged)",
    )


def mjcf_position_actuators(path: Path) -> dict[str, dict[str, str]]:
    """Per joint name, the attributes of the MJCF ``<position>`` actuator driving it, with its default classes
    resolved (the top-level ``<default>``, then the class chain from the outermost to the actuator's own
    ``class``, then the element's attributes; MuJoCo's inheritance)."""
    import xml.etree.ElementTree as ET

    root = ET.parse(path).getroot()
    classes: dict[str, dict[str, str]] = {}

    def walk(element, inherited: dict[str, str]) -> None:
        own = dict(inherited)
        position = element.find("position")
        if position is not None:
            own.update(position.attrib)
        classes[element.get("class", "main")] = own
        for child in element.findall("default"):
            walk(child, own)

    for top in root.findall("default"):
        walk(top, {})
    out: dict[str, dict[str, str]] = {}
    for actuators in root.findall("actuator"):
        for element in actuators.findall("position"):
            attrs = {**classes.get(element.get("class", "main"), classes.get("main", {})), **element.attrib}
            if "joint" in attrs:
                out[attrs["joint"]] = attrs
    return out


def apply_mjcf_position_actuators(robot: RobotFacts) -> None:
    """Fill each joint's PD gains and torque limit from the MJCF position servo driving it where neither
    Newton's importer, the actuators file nor the command line set them: ``kp`` -> stiffness, ``kv`` -> damping (``dampratio`` needs the joint's
    reflected inertia and is not converted), ``forcerange`` -> effort limit (its largest magnitude); each
    value's origin is recorded in ``robot.notes``."""
    servos = mjcf_position_actuators(robot.description)  # Newton's importer has parsed this XML already
    filled: dict[str, list[str]] = {}
    for name, joint in robot.joints.items():
        attrs = servos.get(joint.source_name)
        if attrs is None:
            continue
        values = {"stiffness": attrs.get("kp"), "damping": attrs.get("kv")}
        force = attrs.get("forcerange")
        what = f"{joint.source_name} position actuator forcerange"
        values["effort_limit"] = max(abs(_number(v, what, robot.description)) for v in force.split()) if force else None
        for what, value in values.items():
            if value is not None and math.isnan(getattr(joint, what)):
                setattr(joint, what, _number(value, f"{joint.source_name} position actuator {what}", robot.description))
                filled.setdefault(what, []).append(name)
        if "dampratio" in attrs and math.isnan(joint.damping):
            robot.notes.append(f"{joint.source_name}: the MJCF servo's dampratio is not converted; pass --damping")
    for what, names in filled.items():
        robot.notes.append(f"{what.replace('_', ' ')} of {len(names)} joints from the MJCF position actuators")


def check_inertial(body: BodyFacts, path: str | Path) -> None:
    """Refuse a body (after fixed links are merged) whose mass is not a positive number or whose inertia
    tensor is not finite or has a negative principal moment: the rules the stage reader applies
    (:mod:`qwm_newton.robots.stage`), checked before a stage is written (:class:`QwmInputError`)."""
    where = f"link '{body.source_name}'"
    if not (math.isfinite(body.mass) and body.mass > 0.0):
        raise QwmInputError(f"{where}: mass must be a positive number of kg (got {body.mass:g})", path=str(path))
    if not np.all(np.isfinite(body.com)):
        raise QwmInputError(f"{where}: centre of mass is not finite", path=str(path))
    if not np.all(np.isfinite(body.inertia)):
        raise QwmInputError(f"{where}: inertia tensor is not finite", path=str(path))
    moments = np.linalg.eigvalsh(body.inertia)
    if np.any(moments < 0.0):
        shown = ", ".join(f"{m:.3g}" for m in moments)
        raise QwmInputError(f"{where}: inertia tensor has a negative principal moment ({shown} kg m^2)", path=str(path))


def _group_of(entry: dict, source_joint: str, kind: str) -> str:
    for group, names in entry.get("joint_groups", {}).items():
        if source_joint in names:
            return group
    return kind


def _number(value, what: str, facts_path: Path) -> float:
    if value is None:
        return math.nan
    try:
        return float(value)
    except (TypeError, ValueError) as exc:
        raise QwmInputError(f"{what} is not a number: {value!r}", path=str(facts_path)) from exc


ACTUATOR_KEYS: dict[str, tuple[str, ...]] = {
    "pd_gains": ("stiffness", "damping"),
    "effort_limit_Nm": (*T.JOINT_KINDS, "saturation_effort"),
    "velocity_limit_rad_s": T.JOINT_KINDS,
    "joint_groups": T.JOINT_KINDS,
    "default_joint_pos": ("values_rad",),
    "init_base_height_m": ("value",),
    "actuator_model": (),
}
"""The keys of a robot's entry that ``author-usd --actuators`` reads, with the sub-keys it reads
(docs/robots.md, "Actuator facts"). Any other key is provenance and ignored, unless it is a near-miss of a
read key (a typo), which is an error."""


def check_actuator_entry(entry, key: str, robot: RobotFacts, facts_path: Path) -> None:
    """One-line :class:`QwmInputError` for an entry that is not a mapping, a key that looks like a typo of
    one the tool reads, a non-mapping section, or a joint name that is not the description's."""
    import difflib

    where = f"entry '{key}'"
    if not isinstance(entry, dict):
        raise QwmInputError(f"{where} is not a JSON object", path=str(facts_path))
    for name, value in entry.items():
        if name not in ACTUATOR_KEYS:
            close = difflib.get_close_matches(name, ACTUATOR_KEYS, n=1, cutoff=0.8)
            if close:
                raise QwmInputError(f"{where}: unknown key '{name}' (did you mean '{close[0]}'?)", path=str(facts_path))
            continue
        if name == "actuator_model" or value is None:
            continue
        if not isinstance(value, dict):
            raise QwmInputError(f"{where}: '{name}' must be a JSON object", path=str(facts_path))
        for sub in value:
            close = difflib.get_close_matches(sub, ACTUATOR_KEYS[name], n=1, cutoff=0.8)
            if sub not in ACTUATOR_KEYS[name] and close:
                raise QwmInputError(f"{where}: unknown key '{name}.{sub}' (did you mean '{close[0]}'?)", path=str(facts_path))
    joints = {j.source_name for j in robot.joints.values()}
    named = [(f"joint_groups.{g}", n) for g, names in (entry.get("joint_groups") or {}).items() for n in names]
    named += [("default_joint_pos.values_rad", n) for n in ((entry.get("default_joint_pos") or {}).get("values_rad") or {})]
    for section, name in named:
        if name not in joints:
            raise QwmInputError(
                f"{where}: {section} names '{name}', which is not a leg joint of {robot.description.name}", path=str(facts_path)
            )


def apply_actuator_facts(robot: RobotFacts, facts_path: str | Path, robot_id: str | None = None) -> None:
    """Fill gains, limits, default pose, base height and actuator model from a facts file.

    The format (docs/robots.md, "Actuator facts"; an example in ``docs/actuators.example.json``): one entry
    per robot id with ``pd_gains``, ``effort_limit_Nm`` / ``velocity_limit_rad_s`` per joint group
    (``hip_abduction``, ``hip_flexion``, ``knee``), ``joint_groups``, ``default_joint_pos.values_rad``,
    ``init_base_height_m.value`` and ``actuator_model``; :func:`check_actuator_entry` checks it.
    """
    facts_path = Path(facts_path)
    try:
        data = json.loads(facts_path.read_text())
    except FileNotFoundError as exc:
        raise QwmInputError("no such file", path=str(facts_path)) from exc
    except json.JSONDecodeError as exc:
        raise QwmInputError(f"not valid JSON ({exc.msg}, line {exc.lineno})", path=str(facts_path)) from exc
    key = robot_id or robot.robot_id
    if key not in data:
        raise QwmInputError(f"no entry for robot '{key}'", path=str(facts_path))
    entry = data[key]
    check_actuator_entry(entry, key, robot, facts_path)
    gains = entry.get("pd_gains", {})
    effort = entry.get("effort_limit_Nm", {})
    velocity = entry.get("velocity_limit_rad_s") or {}
    defaults = entry.get("default_joint_pos", {}).get("values_rad", {})
    for name, joint in robot.joints.items():
        kind = name.split("_", 1)[1]
        group = _group_of(entry, joint.source_name, kind)
        if "stiffness" in gains:
            joint.stiffness = _number(gains["stiffness"], "pd_gains.stiffness", facts_path)
            joint.damping = _number(gains.get("damping"), "pd_gains.damping", facts_path)
        limit = _number(effort.get(group), f"effort_limit_Nm.{group}", facts_path)
        if math.isnan(limit) and f"{group}_note" in effort:
            note = effort[f"{group}_note"]
            peak = _peak_from_note(note)
            if peak is not None:
                limit = peak
                msg = f"{group} effort limit {peak} N*m is the peak of an angle-dependent limit (flagged): {note}"
                if msg not in robot.notes:
                    robot.notes.append(msg)
        if not math.isnan(limit):
            joint.effort_limit = limit
        saturation = effort.get("saturation_effort")
        if isinstance(saturation, dict):
            saturation = saturation.get(group)
        sat = _number(saturation, "effort_limit_Nm.saturation_effort", facts_path)
        if not math.isnan(sat):
            joint.saturation_effort = sat
        vel = _number(velocity.get(group), f"velocity_limit_rad_s.{group}", facts_path)
        if not math.isnan(vel):
            joint.velocity_limit = vel
        if joint.source_name in defaults:
            joint.default_position = _number(defaults[joint.source_name], "default_joint_pos", facts_path)
    height = entry.get("init_base_height_m", {}).get("value")
    if height is not None:
        robot.nominal_base_height = _number(height, "init_base_height_m", facts_path)
    model = entry.get("actuator_model", {})
    if isinstance(model, dict):
        main = model.get("isaac_lab") or model.get("robot_lab") or model.get("alternative_in_same_file")
        robot.actuator_model = main if isinstance(main, str) else json.dumps(main, sort_keys=True)
        if "pd_gains" in entry and isinstance(gains.get("source"), dict) and gains["source"].get("note"):
            robot.notes.append(f"PD gains: {gains['source']['note']}")
    robot.source += f"; actuator facts from {facts_path.name}[{key}]"


def _peak_from_note(note: str) -> float | None:
    """The largest 'N*m' number quoted in a note (the peak of an angle-dependent limit)."""
    import re

    values = [float(m) for m in re.findall(r"([0-9]+(?:\.[0-9]+)?) N\*m", note)]
    return max(values) if values else None


STANCE_REACH_FRACTION = 0.7
"""A derived standing pose puts each foot under its hip-flexion joint at this fraction of the leg's reach
(thigh + calf length) below it (the cohort stands at 0.6-0.8 of its reach at its default poses)."""


def joint_axis_in_base(robot: RobotFacts, joint_name: str) -> np.ndarray:
    """Unit axis of ``joint_name`` in the base frame at the zero pose."""
    joint = robot.joints[joint_name]
    parent = leg_forward_kinematics(robot, {})[joint.parent]
    return (parent * joint.frame_parent).R @ np.array([1.0, 0.0, 0.0])


def mirrored_stance(robot: RobotFacts, stance: tuple[float, float, float]) -> dict[str, float]:
    """Default positions of all 12 joints from ``stance`` = (hip abduction, hip flexion, knee) in rad of the
    left legs, mirrored onto the right legs through the sagittal plane: a right joint whose axis is the
    mirror image of its left twin's turns the other way (q_R = -q_L), one whose axis is the negated mirror
    image (thigh and knee axes along +y on both sides) the same way."""
    positions: dict[str, float] = {}
    mirror = np.array([1.0, -1.0, 1.0])
    for front, (left, right) in (("F", ("FL", "FR")), ("R", ("RL", "RR"))):
        for kind, angle in zip(T.JOINT_KINDS, stance, strict=True):
            positions[f"{left}_{kind}"] = float(angle)
            a_left = joint_axis_in_base(robot, f"{left}_{kind}")
            a_right = joint_axis_in_base(robot, f"{right}_{kind}")
            positions[f"{right}_{kind}"] = float(-np.sign(np.dot(a_right, mirror * a_left)) * angle)
    return positions


def derived_stance(robot: RobotFacts, fraction: float = STANCE_REACH_FRACTION) -> dict[str, float]:
    """Per leg, the hip-flexion and knee angles (hip abduction 0) that put the foot point under the hip-flexion
    joint at ``fraction`` of the leg's reach below it, found on the leg's own kinematics within its joint
    limits (a grid of 61 x 61 angles, then the same grid around the best); a two-link leg reaches such a
    point in two ways, and the limits choose the knee's direction."""
    zero = leg_forward_kinematics(robot, {})
    positions: dict[str, float] = {}
    for leg in T.LEG_NAMES:
        abd, flex, knee = T.leg_joint_names(leg)
        positions[abd] = float(np.clip(0.0, robot.joints[abd].lower, robot.joints[abd].upper))
        hip = (zero[robot.joints[flex].parent] * robot.joints[flex].frame_parent).p
        knee_at = (zero[robot.joints[knee].parent] * robot.joints[knee].frame_parent).p
        foot_at = zero[f"{leg}_calf"].apply(robot.foot_points[leg])
        reach = np.linalg.norm(knee_at - hip) + np.linalg.norm(foot_at - knee_at)
        target = hip - np.array([0.0, 0.0, fraction * reach])
        target[1] = foot_at[1]  # keep the foot's lateral offset (hip abduction 0)

        j_abd, j_flex, j_knee = robot.joints[abd], robot.joints[flex], robot.joints[knee]
        hip_body = joint_child_pose(zero[j_abd.parent], j_abd.frame_parent, j_abd.frame_child, positions[abd])

        def miss(q_flex: float, q_knee: float) -> float:  # this leg's chain only
            thigh = joint_child_pose(hip_body, j_flex.frame_parent, j_flex.frame_child, q_flex)
            calf = joint_child_pose(thigh, j_knee.frame_parent, j_knee.frame_child, q_knee)
            return float(np.linalg.norm(calf.apply(robot.foot_points[leg]) - target))

        lo = np.array([robot.joints[flex].lower, robot.joints[knee].lower])
        hi = np.array([robot.joints[flex].upper, robot.joints[knee].upper])
        lo, hi = np.maximum(lo, -math.pi), np.minimum(hi, math.pi)
        best = None
        for _ in range(2):
            grid = [np.linspace(lo[i], hi[i], 61) for i in range(2)]
            best = min(((miss(a, b), a, b) for a in grid[0] for b in grid[1]), key=lambda x: x[0])
            step = (hi - lo) / 60
            lo = np.maximum(lo, np.array(best[1:]) - step)
            hi = np.minimum(hi, np.array(best[1:]) + step)
        positions[flex], positions[knee] = float(best[1]), float(best[2])
    return positions


def complete_defaults(robot: RobotFacts, stance: tuple[float, float, float] | None = None) -> None:
    """Derive what no source gave, and record each derivation in ``robot.notes``.

    ``stance`` (the command line's ``--stance``) sets every joint's default position (:func:`mirrored_stance`);
    without it, joints the sources give no default get :func:`derived_stance`'s.
    """
    if stance is not None:
        if len(stance) != 3 or not all(math.isfinite(v) for v in stance):
            raise QwmInputError("--stance needs three finite angles in rad: hip abduction, hip flexion, knee")
        for name, value in mirrored_stance(robot, stance).items():
            joint = robot.joints[name]
            if not joint.lower - 1e-9 <= value <= joint.upper + 1e-9:
                raise QwmInputError(
                    f"--stance puts {name} at {value:.3f} rad, outside its limits [{joint.lower:.3f}, {joint.upper:.3f}]"
                )
            joint.default_position = value
        robot.notes.append(f"default pose from --stance {', '.join(f'{v:g}' for v in stance)} rad, mirrored per side")
    missing = [name for name, joint in robot.joints.items() if math.isnan(joint.default_position)]
    if missing:
        derived = derived_stance(robot)
        for name in missing:
            robot.joints[name].default_position = derived[name]
        robot.notes.append(
            f"{', '.join(missing)}: no default position in the sources; derived so that each foot stands under its hip "
            f"at {STANCE_REACH_FRACTION:g} of the leg's reach"
        )
    for name, joint in robot.joints.items():
        for what in ("stiffness", "damping", "effort_limit"):
            if math.isnan(getattr(joint, what)):
                raise QwmInputError(
                    f"joint '{joint.source_name}' has no {what.replace('_', ' ')} in the description; "
                    f"pass --{what.replace('_', '-')} or --actuators FILE.json",
                    path=str(robot.description),
                )
    robot.touchdown_base_height = touchdown_height(robot)
    if math.isnan(robot.nominal_base_height):
        robot.nominal_base_height = robot.touchdown_base_height
        robot.notes.append("nominal base height: none in the sources; derived as the touchdown height at the default pose")


def leg_forward_kinematics(robot: RobotFacts, joint_positions: dict[str, float]) -> dict[str, Transform]:
    """World poses of all bodies (base at the origin) for the given joint positions."""
    poses = {T.BASE_NAME: Transform()}
    for leg in T.LEG_NAMES:
        for jname in T.leg_joint_names(leg):
            j = robot.joints[jname]
            poses[j.child] = joint_child_pose(poses[j.parent], j.frame_parent, j.frame_child, joint_positions.get(jname, 0.0))
    return poses


def touchdown_height(robot: RobotFacts) -> float:
    """Base height at which the lowest foot sphere touches flat ground at the default pose."""
    poses = leg_forward_kinematics(robot, {n: j.default_position for n, j in robot.joints.items()})
    lowest = min(poses[f"{leg}_calf"].apply(robot.foot_points[leg])[2] - robot.foot_radius[leg] for leg in T.LEG_NAMES)
    return -lowest


# ----------------------------------------------------------------------------- writing


def _gf_quatf(q):
    from pxr import Gf

    return Gf.Quatf(float(q[3]), float(q[0]), float(q[1]), float(q[2]))


def _gf_quatd(q):
    from pxr import Gf

    return Gf.Quatd(float(q[3]), float(q[0]), float(q[1]), float(q[2]))


def _place(xformable, pose: Transform, scale=None) -> None:
    from pxr import Gf

    xformable.AddTranslateOp().Set(Gf.Vec3d(*map(float, pose.p)))
    xformable.AddOrientOp(precision=_usd_double()).Set(_gf_quatd(pose.q))
    if scale is not None:
        xformable.AddScaleOp().Set(Gf.Vec3f(*map(float, scale)))


def _usd_double():
    from pxr import UsdGeom

    return UsdGeom.XformOp.PrecisionDouble


def principal_axes(inertia: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(principal moments, rotation principal->body) of a symmetric inertia tensor."""
    moments, vecs = np.linalg.eigh(inertia)
    if np.linalg.det(vecs) < 0:
        vecs[:, 2] = -vecs[:, 2]
    return moments, vecs


def _colliders(robot: RobotFacts) -> dict[str, list[tuple[str, str, Transform, dict]]]:
    """Primitive colliders per body: (name, type, pose in body frame, size dict)."""
    out: dict[str, list] = {}
    base = robot.bodies[T.BASE_NAME]
    hips = {leg: robot.joints[f"{leg}_hip_abduction"].frame_parent.p for leg in T.LEG_NAMES}
    if base.box_half_extents is not None:
        out[T.BASE_NAME] = [("collision_trunk", "Cube", base.box_pose, {"half_extents": base.box_half_extents})]
    else:
        long = abs(hips["FL"][0] - hips["RL"][0])
        lat = abs(hips["FL"][1] - hips["FR"][1])
        half = np.array([0.5 * long, 0.5 * lat + 0.05, 0.05])
        centre = Transform(np.mean(np.array(list(hips.values())), axis=0))
        out[T.BASE_NAME] = [("collision_trunk", "Cube", centre, {"half_extents": half})]
        robot.notes.append(
            f"trunk collider: the description has no primitive trunk collider; derived box half extents {half.round(4).tolist()} m from the hip-joint footprint"
        )
    for leg in T.LEG_NAMES:
        hip, thigh, calf = (robot.bodies[n] for n in T.leg_body_names(leg))
        haa, hfe, knee = (robot.joints[n] for n in T.leg_joint_names(leg))
        foot_r = robot.foot_radius[leg]
        r_hip = hip.round_radius or 1.5 * foot_r
        out[f"{leg}_hip"] = [("collision_hip", "Sphere", Transform(hfe.frame_parent.p), {"radius": r_hip})]
        r_thigh = thigh.round_radius or foot_r
        out[f"{leg}_thigh"] = [_capsule("collision_thigh", hfe.frame_child.p, knee.frame_parent.p, r_thigh)]
        # the calf capsule stays inside the foot sphere so only the foot touches the ground in stance
        r_calf = min(calf.round_radius or 0.5 * foot_r, 0.8 * foot_r)
        foot = robot.foot_points[leg]
        start = knee.frame_child.p
        direction = (foot - start) / np.linalg.norm(foot - start)
        out[f"{leg}_calf"] = [
            _capsule("collision_calf", start, foot - direction * foot_r, r_calf),
            (T.FOOT_COLLIDER, "Sphere", Transform(foot), {"radius": foot_r}),
        ]
    robot.notes.append(
        "link colliders: hip sphere at the hip-flexion joint, thigh capsule hip-flexion->knee, calf capsule knee->foot; "
        "radii are the thickest round primitive of that link in the description, else derived from the foot radius"
    )
    return out


def _capsule(name: str, a, b, radius: float):
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    length = float(np.linalg.norm(b - a))
    pose = Transform(0.5 * (a + b), rotation_between([0.0, 0.0, 1.0], (b - a) / length))
    return (name, "Capsule", pose, {"radius": radius, "height": length})


def write_stage(robot: RobotFacts, out_path: str | Path) -> Path:
    """Write ``robot`` as a canonical-template ``.usda`` stage (atomically: a temporary file beside it,
    removed if writing fails, then renamed). An output that cannot be written is a :class:`QwmInputError`."""
    from qwm_newton.atomic_file import atomic_output, check_output

    out_path = check_output(out_path, "stage", ".usda")
    # the temporary keeps the suffix USD picks its format by; creating it first gives a clear OSError
    # rather than USD's own error from CreateNew
    with atomic_output(out_path, "stage", out_path.with_name(f".{out_path.stem}.tmp{out_path.suffix}")) as tmp:
        _write_layer(robot, tmp)
    return out_path


def _write_layer(robot: RobotFacts, tmp: Path) -> None:
    from pxr import Gf, Sdf, Usd, UsdGeom, UsdPhysics, Vt

    colliders = _colliders(robot)
    tmp.unlink()
    stage = Usd.Stage.CreateNew(str(tmp))
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.z)
    UsdGeom.SetStageMetersPerUnit(stage, 1.0)
    UsdPhysics.SetStageKilogramsPerUnit(stage, 1.0)
    root_path = Sdf.Path(f"/{robot.robot_id}")
    root = UsdGeom.Xform.Define(stage, root_path)
    stage.SetDefaultPrim(root.GetPrim())
    UsdPhysics.ArticulationRootAPI.Apply(root.GetPrim())
    rp = root.GetPrim()
    rp.CreateAttribute(T.ATTR_ROBOT_ID, Sdf.ValueTypeNames.String, custom=True).Set(robot.robot_id)
    rp.CreateAttribute(T.ATTR_BASE_HEIGHT, Sdf.ValueTypeNames.Double, custom=True).Set(float(robot.nominal_base_height))
    rp.CreateAttribute(T.ATTR_TOUCH_HEIGHT, Sdf.ValueTypeNames.Double, custom=True).Set(round(float(robot.touchdown_base_height), 6))
    rp.CreateAttribute(T.ATTR_ACTUATOR_MODEL, Sdf.ValueTypeNames.String, custom=True).Set(robot.actuator_model)
    rp.CreateAttribute(T.ATTR_SOURCE, Sdf.ValueTypeNames.String, custom=True).Set(robot.source)
    rp.CreateAttribute(T.ATTR_NOTES, Sdf.ValueTypeNames.StringArray, custom=True).Set(Vt.StringArray(list(robot.notes)))

    for name in T.BODY_NAMES:
        body = robot.bodies[name]
        xf = UsdGeom.Xform.Define(stage, root_path.AppendChild(name))
        _place(xf, body.pose)
        prim = xf.GetPrim()
        UsdPhysics.RigidBodyAPI.Apply(prim)
        mass_api = UsdPhysics.MassAPI.Apply(prim)
        moments, axes = principal_axes(body.inertia)
        mass_api.CreateMassAttr(float(body.mass))
        mass_api.CreateCenterOfMassAttr(Gf.Vec3f(*map(float, body.com)))
        mass_api.CreateDiagonalInertiaAttr(Gf.Vec3f(*map(float, moments)))
        mass_api.CreatePrincipalAxesAttr(_gf_quatf(matrix_to_quat(axes)))
        prim.CreateAttribute("qwm:sourceName", Sdf.ValueTypeNames.String, custom=True).Set(body.source_name)
        for cname, ctype, pose, size in colliders[name]:
            cpath = prim.GetPath().AppendChild(cname)
            if ctype == "Cube":
                geom = UsdGeom.Cube.Define(stage, cpath)
                geom.CreateSizeAttr(2.0)
                _place(geom, pose, scale=size["half_extents"])
            elif ctype == "Sphere":
                geom = UsdGeom.Sphere.Define(stage, cpath)
                geom.CreateRadiusAttr(float(size["radius"]))
                _place(geom, pose)
            else:
                geom = UsdGeom.Capsule.Define(stage, cpath)
                geom.CreateRadiusAttr(float(size["radius"]))
                geom.CreateHeightAttr(float(size["height"]))
                geom.CreateAxisAttr(UsdGeom.Tokens.z)
                _place(geom, pose)
            UsdPhysics.CollisionAPI.Apply(geom.GetPrim())
        if name.endswith("_calf"):
            leg = name.split("_")[0]
            prim.CreateAttribute(T.ATTR_FOOT_POINT, Sdf.ValueTypeNames.Float3, custom=True).Set(
                Gf.Vec3f(*map(float, robot.foot_points[leg]))
            )

    UsdGeom.Scope.Define(stage, root_path.AppendChild(T.JOINTS_SCOPE))
    for name in T.JOINT_NAMES:
        j = robot.joints[name]
        joint = UsdPhysics.RevoluteJoint.Define(stage, root_path.AppendChild(T.JOINTS_SCOPE).AppendChild(name))
        joint.CreateBody0Rel().SetTargets([root_path.AppendChild(j.parent)])
        joint.CreateBody1Rel().SetTargets([root_path.AppendChild(j.child)])
        joint.CreateLocalPos0Attr(Gf.Vec3f(*map(float, j.frame_parent.p)))
        joint.CreateLocalRot0Attr(_gf_quatf(j.frame_parent.q))
        joint.CreateLocalPos1Attr(Gf.Vec3f(*map(float, j.frame_child.p)))
        joint.CreateLocalRot1Attr(_gf_quatf(j.frame_child.q))
        joint.CreateAxisAttr(UsdPhysics.Tokens.x)
        joint.CreateLowerLimitAttr(math.degrees(j.lower))
        joint.CreateUpperLimitAttr(math.degrees(j.upper))
        drive = UsdPhysics.DriveAPI.Apply(joint.GetPrim(), UsdPhysics.Tokens.angular)
        drive.CreateTypeAttr(UsdPhysics.Tokens.force)
        # UsdPhysics angular drives are per degree
        drive.CreateStiffnessAttr(j.stiffness * math.pi / 180.0)
        drive.CreateDampingAttr(j.damping * math.pi / 180.0)
        drive.CreateMaxForceAttr(float(j.effort_limit))
        drive.CreateTargetPositionAttr(math.degrees(j.default_position))
        jp = joint.GetPrim()
        leg, kind = name.split("_", 1)
        for attr, value in (
            (T.ATTR_DEFAULT_POS, j.default_position),
            (T.ATTR_EFFORT_LIMIT, j.effort_limit),
            (T.ATTR_VELOCITY_LIMIT, j.velocity_limit),
            (T.ATTR_SATURATION_EFFORT, j.saturation_effort),
            (T.ATTR_STIFFNESS, j.stiffness),
            (T.ATTR_DAMPING, j.damping),
        ):
            jp.CreateAttribute(attr, Sdf.ValueTypeNames.Double, custom=True).Set(float(value))
        if math.isfinite(j.armature):  # Newton's USD importer reads it as the joint's armature
            jp.CreateAttribute(T.ATTR_ARMATURE, Sdf.ValueTypeNames.Float, custom=True).Set(float(j.armature))
        jp.CreateAttribute(T.ATTR_LEG, Sdf.ValueTypeNames.String, custom=True).Set(leg)
        jp.CreateAttribute(T.ATTR_JOINT_KIND, Sdf.ValueTypeNames.String, custom=True).Set(kind)
        jp.CreateAttribute("qwm:sourceName", Sdf.ValueTypeNames.String, custom=True).Set(j.source_name)
    stage.GetRootLayer().Save()
    del stage


@dataclass(frozen=True)
class ActuatorOverrides:
    """Values given on the command line for every joint; None leaves the sources' value."""

    stiffness: float | None = None
    """PD stiffness (N m/rad)."""
    damping: float | None = None
    """PD damping (N m s/rad)."""
    effort_limit: float | None = None
    """Torque limit (N m)."""
    base_height: float | None = None
    """Nominal spawn base height (m)."""
    stance: tuple[float, float, float] | None = None
    """Default pose (hip abduction, hip flexion, knee) in rad of the left legs, mirrored onto the right."""


def apply_overrides(robot: RobotFacts, overrides: ActuatorOverrides) -> None:
    """Apply :class:`ActuatorOverrides`, recording each in ``robot.notes``."""
    for field_name in ("stiffness", "damping", "effort_limit"):
        value = getattr(overrides, field_name)
        if value is None:
            continue
        if not math.isfinite(value) or value < 0 or (field_name != "damping" and value == 0):
            raise QwmInputError(f"--{field_name.replace('_', '-')} must be a positive number, got {value}")
        for joint in robot.joints.values():
            setattr(joint, field_name, float(value))
        robot.notes.append(f"{field_name.replace('_', ' ')} {value} set for every joint on the command line")
    if overrides.base_height is not None:
        if not overrides.base_height > 0:
            raise QwmInputError(f"--base-height must be positive, got {overrides.base_height}")
        robot.nominal_base_height = float(overrides.base_height)
        robot.notes.append(f"nominal base height {overrides.base_height} m set on the command line")


def author_stage(
    description: str | Path,
    out_path: str | Path,
    *,
    actuators: str | Path | None = None,
    robot_id: str | None = None,
    overrides: ActuatorOverrides | None = None,
) -> RobotFacts:
    """Description (+ optional actuator facts and command-line overrides) -> template stage at ``out_path``."""
    robot = read_description(description, robot_id=robot_id or Path(out_path).stem)
    if actuators is not None:
        apply_actuator_facts(robot, actuators, robot_id=robot_id or robot.robot_id)
    if overrides is not None:
        apply_overrides(robot, overrides)
    if Path(description).suffix.lower() == ".xml":
        apply_mjcf_position_actuators(robot)
    complete_defaults(robot, None if overrides is None else overrides.stance)
    write_stage(robot, out_path)
    return robot
