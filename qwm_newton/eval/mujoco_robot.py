"""A robot's original description (MJCF or URDF) in MuJoCo's C engine, driven in the policy's joint order.

``qwm play --engine mujoco`` (:mod:`qwm_newton.eval.play`) runs exported policies on it, and both engines render
their videos with it. :func:`load_description` compiles the file with ``mujoco.MjSpec`` as published, plus
what a closed loop needs and the file lacks, each recorded in :attr:`MujocoRobot.notes`:

* a ground plane (friction :data:`FLOOR_FRICTION`, the training scene's) and, for URDF (which MuJoCo
  loads fixed to the world), a free joint on the root link;
* the physics step of the training scene (the description's own ``timestep`` is replaced);
* the description's actuators disabled (``mjDSBL_ACTUATION``): the exported PD law is applied by the
  caller as generalised forces (``qfrc_applied``) on the 12 joint DoFs;
* each leg joint's armature raised to at least ``damping * physics_dt`` where it is lower (the explicit-PD
  stability floor the training scene applies too, ``scene.joint_armature``);
* for URDF, masses and inertias from the ``<inertial>`` elements only (``inertiafromgeom="false"``, URDF's
  meaning: MuJoCo's default gives a link without one the mass of its colliders at 1000 kg/m^3, 40 kg on
  ANYmal's base), as the project's stages are authored; an MJCF keeps its own ``inertiafromgeom``;
* ``compiler.balanceinertia`` on, and a body whose inertia matrix has a non-positive principal moment
  repaired (ANYmal-C's URDF: its ``hatch`` link), so the published file compiles;
* mesh geoms whose mesh file is missing removed (Spot's collision meshes are not shipped): a body left
  without colliders does not touch anything.

The description's passive joint properties (damping, friction loss, spring stiffness) stay as published
unless ``passive="off"`` zeroes them (the training scene has none). Joints map to the template order
(:data:`qwm_newton.robots.template.JOINT_NAMES`) by the exported ``source_joint_names`` when the description has all
of them, else by the leg geometry (the hip joints' quadrant in the base frame, then each leg's chain outwards,
the rule of :func:`qwm_newton.robots.authoring.read_description`); where both are available they must agree.

``mujoco`` is imported inside the functions; rendering needs an off-screen OpenGL (``MUJOCO_GL=egl`` or
``osmesa``: :func:`prefer_headless_gl` sets egl where nothing is set).
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from qwm_newton.errors import QwmInputError
from qwm_newton.robots import template as T

DESCRIPTION_SUFFIXES: tuple[str, ...] = (".xml", ".mjcf", ".urdf")
"""Description files MuJoCo reads: MJCF (``.xml``, ``.mjcf``) and URDF."""

FLOOR_NAME = "qwm_floor"
FLOOR_FRICTION = 0.8
"""Sliding friction of the added ground plane: the training scene's (``SceneConfig.friction``). MuJoCo
takes the larger of two geoms' frictions (unless a geom's ``priority`` is higher, as Go1's feet)."""

PASSIVE_MODES: tuple[str, ...] = ("keep", "off")


def prefer_headless_gl() -> None:
    """``MUJOCO_GL=egl`` where no OpenGL backend is chosen (MuJoCo reads it when it is first imported)."""
    os.environ.setdefault("MUJOCO_GL", "egl")


@dataclass
class MujocoRobot:
    """A compiled description and the index tables of the policy's 12 joints (template order)."""

    path: Path
    model: object
    """``mujoco.MjModel``."""
    data: object
    """``mujoco.MjData``."""
    base_body: int
    """Body id of the floating base (trunk)."""
    free_qpos: int
    """qpos address of the base's free joint (position, then quaternion w x y z)."""
    free_dof: int
    """qvel address of the free joint (linear velocity in the world frame, angular in the base frame)."""
    qpos_adr: np.ndarray
    """[12] qpos address of each template joint."""
    dof_adr: np.ndarray
    """[12] qvel / qfrc address of each template joint."""
    joint_names: list[str]
    """[12] the description's joint name of each template joint."""
    mapped_by: str
    """"name" (the exported source joint names) or "geometry" (hip quadrants and leg chains)."""
    trunk_geoms: frozenset[int]
    """Geoms of the base body (a contact of one with the floor is a fall)."""
    floor_geom: int
    notes: list[str] = field(default_factory=list)

    # ------------------------------------------------------------------ state

    def set_state(self, base_pos, base_quat_wxyz, joint_pos, base_lin_vel_w=None, base_ang_vel_b=None, joint_vel=None) -> None:
        """Write a state (template joint order) and recompute the derived quantities (``mj_forward``)."""
        import mujoco

        d = self.data
        d.qpos[self.free_qpos : self.free_qpos + 3] = base_pos
        d.qpos[self.free_qpos + 3 : self.free_qpos + 7] = base_quat_wxyz
        d.qpos[self.qpos_adr] = joint_pos
        d.qvel[:] = 0.0
        if base_lin_vel_w is not None:
            d.qvel[self.free_dof : self.free_dof + 3] = base_lin_vel_w
        if base_ang_vel_b is not None:
            d.qvel[self.free_dof + 3 : self.free_dof + 6] = base_ang_vel_b
        if joint_vel is not None:
            d.qvel[self.dof_adr] = joint_vel
        mujoco.mj_forward(self.model, d)

    def reset(self, base_height: float, default_pos) -> None:
        """The training's start: base upright at ``base_height`` over the origin, joints at the default pose, at rest."""
        import mujoco

        mujoco.mj_resetData(self.model, self.data)
        self.set_state([0.0, 0.0, base_height], [1.0, 0.0, 0.0, 0.0], default_pos)

    def base_rotation(self) -> np.ndarray:
        """3x3 rotation base -> world."""
        import mujoco

        mat = np.zeros(9)
        mujoco.mju_quat2Mat(mat, self.data.qpos[self.free_qpos + 3 : self.free_qpos + 7])
        return mat.reshape(3, 3)

    def proprioception(self) -> dict[str, np.ndarray]:
        """The env's state features in its frames: base linear velocity of the base's centre of mass (Newton's
        free-joint velocity is COM-referenced) and angular velocity in the base frame, projected gravity, base
        height (of the base frame's origin), joint positions and velocities (template order)."""
        d = self.data
        rot = self.base_rotation()
        v_origin_w = d.qvel[self.free_dof : self.free_dof + 3]
        ang_b = np.array(d.qvel[self.free_dof + 3 : self.free_dof + 6])
        com_b = self.model.body_ipos[self.base_body]
        lin_b = rot.T @ v_origin_w + np.cross(ang_b, com_b)
        return {
            "lin_vel_b": lin_b,
            "ang_vel_b": ang_b,
            "gravity_b": rot.T @ np.array([0.0, 0.0, -1.0]),
            "base_pos": np.array(d.qpos[self.free_qpos : self.free_qpos + 3]),
            "joint_pos": np.array(d.qpos[self.qpos_adr]),
            "joint_vel": np.array(d.qvel[self.dof_adr]),
        }

    def trunk_touches_floor(self) -> bool:
        """Whether a collider of the base body is in contact with the ground plane."""
        d = self.data
        for k in range(d.ncon):
            pair = (int(d.contact.geom1[k]), int(d.contact.geom2[k]))
            if self.floor_geom in pair and (pair[0] in self.trunk_geoms or pair[1] in self.trunk_geoms):
                return True
        return False

    def physics_step(self, torque) -> None:
        """One ``mj_step`` with ``torque`` (template order) applied on the joint DoFs."""
        import mujoco

        self.data.qfrc_applied[self.dof_adr] = torque
        mujoco.mj_step(self.model, self.data)


# ---------------------------------------------------------------------------- loading


def _first_line(exc: Exception) -> str:
    text = str(exc).strip()
    line = text.splitlines()[0] if text else type(exc).__name__
    return line.removeprefix("Error: ").strip()


def _mesh_file(spec, mesh, path: Path) -> Path:
    meshdir = Path(spec.meshdir or "")
    file = Path(mesh.file)
    return file if file.is_absolute() else path.parent / meshdir / file


def _drop_missing_meshes(spec, path: Path, notes: list[str]) -> None:
    missing = {m.name for m in spec.meshes if m.file and not _mesh_file(spec, m, path).is_file()}
    if not missing:
        return
    dropped = [g for g in spec.geoms if g.meshname in missing]
    for geom in dropped:
        spec.delete(geom)
    for mesh in [m for m in spec.meshes if m.name in missing]:
        spec.delete(mesh)
    notes.append(
        f"{len(missing)} mesh files missing ({', '.join(sorted(missing))}): their {len(dropped)} geoms were removed "
        "(those bodies have no colliders)"
    )


def _repair_inertias(spec, notes: list[str]) -> None:
    """Replace a full inertia matrix with a non-positive principal moment by its principal moments clipped to
    a small positive value (``balanceinertia`` then fixes the triangle inequality)."""
    import mujoco

    repaired = []
    for body in spec.bodies:
        full = np.array(body.fullinertia, dtype=float)
        if not body.explicitinertial or np.isnan(full[0]) or not np.any(full):
            continue
        matrix = np.array([[full[0], full[3], full[4]], [full[3], full[1], full[5]], [full[4], full[5], full[2]]])
        moments, axes = np.linalg.eigh(matrix)
        if moments.min() > 1e-12 * max(moments.max(), 1e-12):
            continue
        if np.linalg.det(axes) < 0:
            axes[:, 0] = -axes[:, 0]
        quat = np.zeros(4)
        mujoco.mju_mat2Quat(quat, axes.reshape(-1))
        body.inertia = np.maximum(moments, max(1e-6 * moments.max(), 1e-9))
        body.iquat = quat
        body.fullinertia = [np.nan, 0, 0, 0, 0, 0]
        repaired.append(body.name)
    if repaired:
        notes.append(f"inertia with a non-positive principal moment clipped: {', '.join(repaired)}")


def _add_floor(spec) -> None:
    import mujoco

    spec.add_texture(
        name="qwm_grid", type=mujoco.mjtTexture.mjTEXTURE_2D, builtin=mujoco.mjtBuiltin.mjBUILTIN_CHECKER,
        rgb1=[0.32, 0.36, 0.42], rgb2=[0.22, 0.25, 0.3], width=300, height=300, mark=mujoco.mjtMark.mjMARK_EDGE,
        markrgb=[0.5, 0.55, 0.6],
    )
    spec.add_texture(
        name="qwm_sky", type=mujoco.mjtTexture.mjTEXTURE_SKYBOX, builtin=mujoco.mjtBuiltin.mjBUILTIN_GRADIENT,
        rgb1=[0.55, 0.68, 0.82], rgb2=[0.12, 0.16, 0.22], width=256, height=1536,
    )
    material = spec.add_material(name="qwm_grid_material", texrepeat=[2, 2], texuniform=True, reflectance=0.05)
    material.textures[mujoco.mjtTextureRole.mjTEXROLE_RGB] = "qwm_grid"
    spec.worldbody.add_geom(
        name=FLOOR_NAME, type=mujoco.mjtGeom.mjGEOM_PLANE, size=[0.0, 0.0, 0.05], material="qwm_grid_material",
        friction=[FLOOR_FRICTION, 0.005, 0.0001], contype=1, conaffinity=1, condim=3,
    )
    spec.worldbody.add_light(name="qwm_sun", pos=[0.0, 0.0, 6.0], dir=[0.2, 0.3, -1.0], type=mujoco.mjtLightType.mjLIGHT_DIRECTIONAL, diffuse=[0.6, 0.6, 0.6])


def _joint_tree(model, base: int) -> dict[int, list[int]]:
    """Hinge joints by the hinge joint (or -1: the base) nearest above their body."""
    import mujoco

    hinge_of_body = {int(model.jnt_bodyid[j]): j for j in range(model.njnt) if model.jnt_type[j] == mujoco.mjtJoint.mjJNT_HINGE}
    tree: dict[int, list[int]] = {}
    for body, joint in hinge_of_body.items():
        up = int(model.body_parentid[body])
        while up != base and up not in hinge_of_body and up != 0:
            up = int(model.body_parentid[up])
        if up == 0:
            continue
        tree.setdefault(-1 if up == base else hinge_of_body[up], []).append(joint)
    return tree


def _map_by_geometry(model, data, base: int, path: Path) -> list[int]:
    """Template joint order from the leg geometry: hips (hinges right below the base) by quadrant in the base frame
    (x > 0 front, y > 0 left), then each leg's chain of three hinges outwards."""
    tree = _joint_tree(model, base)
    hips = tree.get(-1, [])
    if len(hips) != T.NUM_LEGS:
        raise QwmInputError(f"expected 4 legs on the base, found {len(hips)} hinge joints below it", path=str(path))
    rot = data.xmat[base].reshape(3, 3)
    legs: dict[str, list[int]] = {}
    for hip in hips:
        x, y, _ = rot.T @ (data.xanchor[hip] - data.xpos[base])
        leg = ("F" if x > 0 else "R") + ("L" if y > 0 else "R")
        if leg in legs:
            raise QwmInputError(f"two legs map to {leg}; hips must lie in four quadrants of the base", path=str(path))
        chain = [hip]
        while len(chain) < 3:
            below = tree.get(chain[-1], [])
            if len(below) != 1:
                raise QwmInputError(f"leg {leg} does not have a chain of three hinge joints", path=str(path))
            chain.append(below[0])
        if tree.get(chain[-1]):
            raise QwmInputError(f"leg {leg} has more than three hinge joints", path=str(path))
        legs[leg] = chain
    return [j for leg in T.LEG_NAMES for j in legs[leg]]


def load_description(
    path: str | Path,
    *,
    physics_dt: float,
    damping=None,
    source_joint_names=None,
    passive: str = "keep",
    image_size: tuple[int, int] = (640, 480),
) -> MujocoRobot:
    """Compile ``path`` (MJCF or URDF) for a closed loop driven by explicit joint torques (module docstring).

    ``damping`` ([12], template order): the PD damping, for the armature floor; ``source_joint_names`` ([12]):
    the description's names of the template joints, if known; ``passive``: "keep" the description's joint
    damping, friction loss and stiffness, or "off"; ``image_size``: the largest (width, height) rendered.
    A missing, unreadable or non-quadruped description is a one-line :class:`QwmInputError`.
    """
    prefer_headless_gl()
    import mujoco

    path = Path(path)
    if not path.is_file():
        raise QwmInputError("description not found", path=str(path))
    if path.suffix.lower() not in DESCRIPTION_SUFFIXES:
        raise QwmInputError(f"not a robot description (expected {', '.join(DESCRIPTION_SUFFIXES)})", path=str(path))
    if passive not in PASSIVE_MODES:
        raise QwmInputError(f"unknown --passive '{passive}' (choose {' or '.join(PASSIVE_MODES)})")
    notes: list[str] = []
    try:
        spec = mujoco.MjSpec.from_file(str(path))
    except Exception as exc:  # MuJoCo's parser: malformed XML, unknown elements
        raise QwmInputError(f"cannot read the description: {_first_line(exc)}", path=str(path)) from None
    spec.compiler.balanceinertia = True
    if path.suffix.lower() == ".urdf":
        # URDF: a link without <inertial> is massless (MuJoCo's default "auto" would give ANYmal's base the mass
        # of its collision box at 1000 kg/m^3, 40 kg); the project's stages are authored by the same rule
        spec.compiler.inertiafromgeom = mujoco.mjtInertiaFromGeom.mjINERTIAFROMGEOM_FALSE
    _drop_missing_meshes(spec, path, notes)
    _repair_inertias(spec, notes)
    if not any(j.type == mujoco.mjtJoint.mjJNT_FREE for j in spec.joints):
        root = spec.worldbody.first_body()
        if root is None:
            raise QwmInputError("the description has no bodies", path=str(path))
        root.add_freejoint()
        notes.append(f"free joint added to the root body '{root.name}' (the description fixes it to the world)")
    _add_floor(spec)
    spec.option.timestep = physics_dt
    width, height = image_size
    spec.visual.global_.offwidth = max(int(spec.visual.global_.offwidth), int(width))
    spec.visual.global_.offheight = max(int(spec.visual.global_.offheight), int(height))
    try:
        model = spec.compile()
    except Exception as exc:
        raise QwmInputError(f"MuJoCo cannot compile the description: {_first_line(exc)}", path=str(path)) from None

    free = [j for j in range(model.njnt) if model.jnt_type[j] == mujoco.mjtJoint.mjJNT_FREE]
    hinges = [j for j in range(model.njnt) if model.jnt_type[j] == mujoco.mjtJoint.mjJNT_HINGE]
    others = model.njnt - len(free) - len(hinges)
    if len(free) != 1:
        raise QwmInputError(f"expected one floating base, found {len(free)} free joints", path=str(path))
    if len(hinges) != T.NUM_JOINTS or others:
        raise QwmInputError(
            f"the description has {len(hinges)} hinge joints{f' and {others} other joints' if others else ''}; "
            f"the policy drives {T.NUM_JOINTS}",
            path=str(path),
        )
    base = int(model.jnt_bodyid[free[0]])
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    by_geometry = _map_by_geometry(model, data, base, path)
    names = [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_JOINT, j) for j in range(model.njnt)]
    order, mapped_by = by_geometry, "geometry"
    if source_joint_names and all(n in names for n in source_joint_names):
        by_name = [names.index(n) for n in source_joint_names]
        if by_name != by_geometry:
            diff = [f"{T.JOINT_NAMES[k]}: {names[a]} by name, {names[b]} by geometry"
                    for k, (a, b) in enumerate(zip(by_name, by_geometry, strict=True)) if a != b]
            raise QwmInputError(f"joint names and leg geometry disagree ({'; '.join(diff[:3])})", path=str(path))
        order, mapped_by = by_name, "name"

    model.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_ACTUATION)
    if model.nu:
        notes.append(f"the description's {model.nu} actuators disabled; the exported PD drives the joints")
    dof_adr = np.array([model.jnt_dofadr[j] for j in order])
    if passive == "off":
        model.dof_damping[dof_adr] = 0.0
        model.dof_frictionloss[dof_adr] = 0.0
        model.jnt_stiffness[order] = 0.0
        notes.append("the description's joint damping, friction loss and stiffness set to zero (--passive off)")
    else:
        kept = []
        if np.any(model.dof_damping[dof_adr]):
            kept.append(f"damping {_span(model.dof_damping[dof_adr])} N m s/rad")
        if np.any(model.dof_frictionloss[dof_adr]):
            kept.append(f"friction loss {_span(model.dof_frictionloss[dof_adr])} N m")
        if np.any(model.jnt_stiffness[order]):
            kept.append(f"stiffness {_span(model.jnt_stiffness[order])} N m/rad")
        if kept:
            notes.append(f"the description's passive joint {', '.join(kept)} kept (the training scene has none; --passive off)")
    if damping is not None:
        floor = np.asarray(damping, dtype=float) * physics_dt
        low = model.dof_armature[dof_adr] < floor
        if low.any():
            model.dof_armature[dof_adr] = np.maximum(model.dof_armature[dof_adr], floor)
            notes.append(f"armature raised to damping x dt ({floor[low].max():.4g} kg m^2) on {int(low.sum())} joints")
    mujoco.mj_forward(model, data)
    floor_geom = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, FLOOR_NAME)
    trunk = frozenset(g for g in range(model.ngeom) if model.geom_bodyid[g] == base and g != floor_geom)
    return MujocoRobot(
        path=path, model=model, data=data, base_body=base,
        free_qpos=int(model.jnt_qposadr[free[0]]), free_dof=int(model.jnt_dofadr[free[0]]),
        qpos_adr=np.array([model.jnt_qposadr[j] for j in order]), dof_adr=dof_adr,
        joint_names=[names[j] for j in order], mapped_by=mapped_by, trunk_geoms=trunk, floor_geom=floor_geom, notes=notes,
    )


def _span(values) -> str:
    lo, hi = float(np.min(values)), float(np.max(values))
    return f"{lo:g}" if lo == hi else f"{lo:g}-{hi:g}"


# ---------------------------------------------------------------------------- rendering


class FrameRenderer:
    """Off-screen RGB frames of a :class:`MujocoRobot`, the camera following the base."""

    def __init__(self, robot: MujocoRobot, width: int, height: int, distance: float):
        import mujoco

        self.robot = robot
        robot.model.light_castshadow[:] = 0  # shadow maps cost 3-7x per frame in a CPU renderer; no physics effect
        self.renderer = _make_renderer(robot.model, width, height)
        self.camera = mujoco.MjvCamera()
        self.camera.type = mujoco.mjtCamera.mjCAMERA_TRACKING
        self.camera.trackbodyid = robot.base_body
        self.camera.distance = distance
        self.camera.azimuth = 120.0
        self.camera.elevation = -18.0
        self.option = mujoco.MjvOption()
        self.option.geomgroup[:] = 1  # collision geoms too: the stripped descriptions keep only those (group 3)
        self.option.sitegroup[:] = 0

    def render(self) -> np.ndarray:
        """[height, width, 3] uint8 of the current state."""
        self.renderer.update_scene(self.robot.data, camera=self.camera, scene_option=self.option)
        return self.renderer.render().copy()

    def close(self) -> None:
        self.renderer.close()


def _make_renderer(model, width: int, height: int):
    """``mujoco.Renderer`` with an off-screen OpenGL context: the backend MuJoCo chose when it was first imported
    (``MUJOCO_GL``), unless that is GLFW without a display (mujoco was imported before :func:`prefer_headless_gl`,
    e.g. by Newton's solver), then ``MUJOCO_GL``'s choice, EGL and OSMesa."""
    import mujoco
    from mujoco.rendering.classic import gl_context

    current = getattr(getattr(gl_context, "GLContext", None), "__module__", "") or ""
    headless = not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))
    errors = []
    if current and not (current.startswith("mujoco.glfw") and headless):
        try:
            return mujoco.Renderer(model, height, width)
        except Exception as exc:
            errors.append(f"{current.split('.')[1] if '.' in current else current}: {_first_line(exc)}")
    wanted = os.environ.get("MUJOCO_GL", "").strip().lower()
    for backend in dict.fromkeys([b for b in (wanted, "egl", "osmesa") if b in ("egl", "osmesa")]):
        if current.startswith(f"mujoco.{backend}"):
            continue
        try:
            module = __import__(f"mujoco.{backend}", fromlist=["GLContext"])
            gl_context.GLContext = module.GLContext  # what mujoco.Renderer instantiates
            return mujoco.Renderer(model, height, width)
        except Exception as exc:
            errors.append(f"{backend}: {_first_line(exc)}")
    raise QwmInputError(f"cannot render off-screen ({'; '.join(errors)}); set MUJOCO_GL=egl or osmesa")
