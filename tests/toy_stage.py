"""A small builder of valid template stages (with pxr), :func:`write_template_stage`, with the toy robot's
known geometry, the ways to break a stage one thing at a time (:data:`MALFORMED`), and the legs' names in
the reference robot data (:func:`source_legs`): shared by the stage, morphology and CLI tests."""

from __future__ import annotations

import math
from collections.abc import Callable
from pathlib import Path

import numpy as np

from qwm_newton.robots import template as T

# ----------------------------------------------------------------------------- toy stage

# Geometry of the toy robot (base frame, zero pose); chosen so every feature has a known value.
TOY_HAA_X, TOY_HAA_Y = 0.30, 0.10  # hip-abduction joints at (+-0.30, +-0.10, 0)
TOY_HIP_OFFSET = 0.08  # HAA -> HFE: 0.08 m outboard
TOY_KNEE_FROM_HFE = (0.0, 0.02, -0.25)  # 0.02 m outboard along the flexion axis: thigh lever 0.25
TOY_FOOT_FROM_KNEE = (0.01, 0.0, -0.30)  # calf lever sqrt(0.3^2 + 0.01^2)
TOY_FOOT_RADIUS = 0.02
TOY_MASSES = {"base": 10.0, "hip": 1.0, "thigh": 1.5, "calf": 0.5}  # total 22 kg
TOY_EFFORTS = {"hip_abduction": 20.0, "hip_flexion": 30.0, "knee": 40.0}  # mean 30 N*m
DOG_POSE = {"hip_abduction": 0.0, "hip_flexion": 0.8, "knee": -1.5}
X_POSE_FRONT = {"hip_abduction": 0.0, "hip_flexion": 0.4, "knee": -0.8}
X_POSE_REAR = {"hip_abduction": 0.0, "hip_flexion": -0.4, "knee": 0.8}

SIDE = {"FL": (1, 1), "FR": (1, -1), "RL": (-1, 1), "RR": (-1, -1)}  # (x sign, y sign)
QUAT_X_TO_Y = (math.sqrt(0.5), 0.0, 0.0, math.sqrt(0.5))  # (w, x, y, z): 90 deg about z, +X -> +Y


def toy_points(leg: str) -> dict[str, np.ndarray]:
    """Zero-pose positions (base frame) of one toy leg's joints and foot."""
    sx, sy = SIDE[leg]
    haa = np.array([sx * TOY_HAA_X, sy * TOY_HAA_Y, 0.0])
    hfe = haa + np.array([0.0, sy * TOY_HIP_OFFSET, 0.0])
    knee = hfe + np.array([TOY_KNEE_FROM_HFE[0], sy * TOY_KNEE_FROM_HFE[1], TOY_KNEE_FROM_HFE[2]])
    foot = knee + np.array(TOY_FOOT_FROM_KNEE)
    return {"haa": haa, "hfe": hfe, "knee": knee, "foot": foot}


def write_template_stage(
    path: Path,
    *,
    robot_id: str = "toy",
    knees: str = "dog",
    masses: dict[str, float] | None = None,
    efforts: dict[str, float] | None = None,
    mutate: Callable | None = None,
) -> Path:
    """Write a valid template stage of the toy robot to ``path``.

    ``knees`` is "dog" (all knees backward at the default pose) or "x" (ANYmal-like).
    ``mutate(stage, root_path)`` runs just before saving, to break one thing.
    """
    from pxr import Gf, Sdf, Usd, UsdGeom, UsdPhysics

    masses = {**TOY_MASSES, **(masses or {})}
    efforts = {**TOY_EFFORTS, **(efforts or {})}
    stage = Usd.Stage.CreateNew(str(path))
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.z)
    UsdGeom.SetStageMetersPerUnit(stage, 1.0)
    UsdPhysics.SetStageKilogramsPerUnit(stage, 1.0)
    root_path = f"/{robot_id}"
    root = UsdGeom.Xform.Define(stage, root_path).GetPrim()
    stage.SetDefaultPrim(root)
    UsdPhysics.ArticulationRootAPI.Apply(root)
    for name, typ, value in (
        (T.ATTR_ROBOT_ID, Sdf.ValueTypeNames.String, robot_id),
        (T.ATTR_BASE_HEIGHT, Sdf.ValueTypeNames.Double, 0.5),
        (T.ATTR_TOUCH_HEIGHT, Sdf.ValueTypeNames.Double, 0.45),
        (T.ATTR_ACTUATOR_MODEL, Sdf.ValueTypeNames.String, "ideal PD"),
        (T.ATTR_SOURCE, Sdf.ValueTypeNames.String, "test toy"),
        (T.ATTR_NOTES, Sdf.ValueTypeNames.StringArray, ["written by tests"]),
    ):
        root.CreateAttribute(name, typ, custom=True).Set(value)

    def body(name: str, pos, mass: float):
        xf = UsdGeom.Xform.Define(stage, f"{root_path}/{name}")
        xf.AddTranslateOp(precision=UsdGeom.XformOp.PrecisionDouble).Set(Gf.Vec3d(*map(float, pos)))
        xf.AddOrientOp(precision=UsdGeom.XformOp.PrecisionDouble).Set(Gf.Quatd(1.0))
        prim = xf.GetPrim()
        UsdPhysics.RigidBodyAPI.Apply(prim)
        m = UsdPhysics.MassAPI.Apply(prim)
        m.CreateMassAttr(mass)
        m.CreateCenterOfMassAttr(Gf.Vec3f(0.0, 0.0, -0.01))
        m.CreateDiagonalInertiaAttr(Gf.Vec3f(0.01, 0.02, 0.03))
        m.CreatePrincipalAxesAttr(Gf.Quatf(1.0))
        return prim

    def collider(parent: str, name: str, kind: str, pos=(0.0, 0.0, 0.0), **attrs):
        geom = getattr(UsdGeom, kind).Define(stage, f"{root_path}/{parent}/{name}")
        geom.AddTranslateOp(precision=UsdGeom.XformOp.PrecisionDouble).Set(Gf.Vec3d(*map(float, pos)))
        for attr, value in attrs.items():
            geom.GetPrim().GetAttribute(attr).Set(value)
        UsdPhysics.CollisionAPI.Apply(geom.GetPrim())
        return geom

    body("base", (0.0, 0.0, 0.0), masses["base"])
    trunk = collider("base", "collision_trunk", "Cube", size=2.0)
    trunk.AddScaleOp().Set(Gf.Vec3f(0.35, 0.12, 0.06))
    UsdGeom.Scope.Define(stage, f"{root_path}/{T.JOINTS_SCOPE}")

    for leg in T.LEG_NAMES:
        p = toy_points(leg)
        front = leg.startswith("F")
        pose = DOG_POSE if knees == "dog" else (X_POSE_FRONT if front else X_POSE_REAR)
        body(f"{leg}_hip", p["haa"], masses["hip"])
        collider(f"{leg}_hip", "collision_hip", "Sphere", radius=0.04)
        body(f"{leg}_thigh", p["hfe"], masses["thigh"])
        collider(f"{leg}_thigh", "collision_thigh", "Capsule", radius=0.02, height=0.2)
        calf = body(f"{leg}_calf", p["knee"], masses["calf"])
        collider(f"{leg}_calf", "collision_calf", "Capsule", radius=0.015, height=0.25)
        foot_local = p["foot"] - p["knee"]
        collider(f"{leg}_calf", T.FOOT_COLLIDER, "Sphere", pos=foot_local, radius=TOY_FOOT_RADIUS)
        calf.CreateAttribute(T.ATTR_FOOT_POINT, Sdf.ValueTypeNames.Float3, custom=True).Set(Gf.Vec3f(*foot_local))

        # (body, its origin) from the base outwards; joint k connects chain[k] -> chain[k + 1]
        chain = (
            ("base", np.zeros(3)),
            (f"{leg}_hip", p["haa"]),
            (f"{leg}_thigh", p["hfe"]),
            (f"{leg}_calf", p["knee"]),
        )
        for k, kind in enumerate(T.JOINT_KINDS):
            (b0, o0), (b1, o1) = chain[k], chain[k + 1]
            joint = UsdPhysics.RevoluteJoint.Define(stage, f"{root_path}/{T.JOINTS_SCOPE}/{leg}_{kind}")
            joint.CreateAxisAttr("X")
            joint.CreateBody0Rel().SetTargets([f"{root_path}/{b0}"])
            joint.CreateBody1Rel().SetTargets([f"{root_path}/{b1}"])
            rot = Gf.Quatf(1.0) if kind == "hip_abduction" else Gf.Quatf(*QUAT_X_TO_Y)
            joint.CreateLocalPos0Attr(Gf.Vec3f(*map(float, o1 - o0)))
            joint.CreateLocalRot0Attr(rot)
            joint.CreateLocalPos1Attr(Gf.Vec3f(0.0, 0.0, 0.0))
            joint.CreateLocalRot1Attr(rot)
            joint.CreateLowerLimitAttr(-170.0)
            joint.CreateUpperLimitAttr(170.0)
            drive = UsdPhysics.DriveAPI.Apply(joint.GetPrim(), "angular")
            drive.CreateStiffnessAttr(math.radians(40.0))
            drive.CreateDampingAttr(math.radians(1.0))
            drive.CreateMaxForceAttr(efforts[kind])
            prim = joint.GetPrim()
            for name, typ, value in (
                (T.ATTR_DEFAULT_POS, Sdf.ValueTypeNames.Double, pose[kind]),
                (T.ATTR_EFFORT_LIMIT, Sdf.ValueTypeNames.Double, efforts[kind]),
                (T.ATTR_VELOCITY_LIMIT, Sdf.ValueTypeNames.Double, float("nan") if kind == "knee" else 20.0),
                (T.ATTR_STIFFNESS, Sdf.ValueTypeNames.Double, 40.0),
                (T.ATTR_DAMPING, Sdf.ValueTypeNames.Double, 1.0),
                (T.ATTR_LEG, Sdf.ValueTypeNames.String, leg),
                (T.ATTR_JOINT_KIND, Sdf.ValueTypeNames.String, kind),
            ):
                prim.CreateAttribute(name, typ, custom=True).Set(value)

    if mutate is not None:
        mutate(stage, root_path)
    stage.GetRootLayer().Save()
    return path


# ----------------------------------------------------------------------------- toy tests


# ----------------------------------------------------------------------------- malformed stages


def _unapply(api_name):
    def mutate(stage, root):
        from pxr import UsdPhysics

        stage.GetPrimAtPath(root).RemoveAPI(getattr(UsdPhysics, api_name))

    return mutate


def _remove(rel_path):
    def mutate(stage, root):
        stage.RemovePrim(f"{root}/{rel_path}")

    return mutate


def _set(rel_path, attr, value):
    def mutate(stage, root):
        stage.GetPrimAtPath(f"{root}/{rel_path}" if rel_path else root).GetAttribute(attr).Set(value)

    return mutate


def _remove_leg(leg):
    def mutate(stage, root):
        for seg in T.LEG_SEGMENTS:
            stage.RemovePrim(f"{root}/{leg}_{seg}")
        for kind in T.JOINT_KINDS:
            stage.RemovePrim(f"{root}/{T.JOINTS_SCOPE}/{leg}_{kind}")

    return mutate


def _add_fifth_leg(stage, root):
    from pxr import UsdGeom, UsdPhysics

    prim = UsdGeom.Xform.Define(stage, f"{root}/ML_hip").GetPrim()
    UsdPhysics.RigidBodyAPI.Apply(prim)
    UsdPhysics.MassAPI.Apply(prim).CreateMassAttr(1.0)


def _remove_mass_attr(stage, root):
    stage.GetPrimAtPath(f"{root}/FR_thigh").RemoveProperty("physics:mass")


def _remove_mass_api(stage, root):
    from pxr import UsdPhysics

    stage.GetPrimAtPath(f"{root}/base").RemoveAPI(UsdPhysics.MassAPI)


MALFORMED = {
    "no articulation root": (_unapply("ArticulationRootAPI"), "/toy", "ArticulationRootAPI"),
    "three legs": (_remove_leg("RR"), "/toy", "not a quadruped"),
    "five legs": (_add_fifth_leg, "/toy", "not a quadruped"),
    "missing calf": (_remove("FL_calf"), "/toy/FL_calf", "does not have three segments"),
    "missing knee joint": (_remove("joints/RL_knee"), "/toy/joints/RL_knee", "does not have three segments"),
    "missing foot": (_remove("FR_calf/collision_foot"), "/toy/FR_calf/collision_foot", "three segments"),
    "no mass": (_remove_mass_attr, "/toy/FR_thigh", "no MassAPI mass"),
    "no MassAPI": (_remove_mass_api, "/toy/base", "no PhysicsMassAPI"),
    "zero mass": (_set("FL_hip", "physics:mass", 0.0), "/toy/FL_hip", "mass must be > 0"),
    "negative mass": (_set("RR_calf", "physics:mass", -1.0), "/toy/RR_calf", "mass must be > 0"),
    "NaN mass": (_set("base", "physics:mass", float("nan")), "/toy/base", "not finite"),
    "NaN inertia": (_set("FL_thigh", "physics:diagonalInertia", (0.1, math.nan, 0.1)), "/toy/FL_thigh", "not finite"),
    "inf effort": (_set("joints/FR_knee", T.ATTR_EFFORT_LIMIT, float("inf")), "/toy/joints/FR_knee", "not finite"),
    "NaN default pose": (_set("joints/RL_hip_flexion", T.ATTR_DEFAULT_POS, float("nan")), "/toy/joints/RL_hip_flexion",
                         "not finite"),
    "NaN limit": (_set("joints/FL_knee", "physics:lowerLimit", float("nan")), "/toy/joints/FL_knee", "not finite"),
    "NaN foot point": (_set("FL_calf", T.ATTR_FOOT_POINT, (0.0, float("nan"), 0.0)), "/toy/FL_calf", "not finite"),
    "NaN joint frame": (_set("joints/FL_knee", "physics:localPos0", (0.0, float("nan"), 0.0)), "/toy/joints/FL_knee",
                        "not finite"),
    "NaN base height": (_set("", T.ATTR_BASE_HEIGHT, float("nan")), "/toy", "not finite"),
    "NaN placement": (_set("FL_hip", "xformOp:translate", (float("nan"), 0.0, 0.0)), "/toy/FL_hip", "not finite"),
    "misplaced body": (
        _set("FL_thigh", "xformOp:translate", (0.5, 0.5, 0.5)), "/toy/joints/FL_hip_flexion", "disagree"
    ),
    "wrong axis": (_set("joints/FL_knee", "physics:axis", "Y"), "/toy/joints/FL_knee", "expected 'X'"),
    "wrong body": (lambda s, r: s.GetPrimAtPath(f"{r}/joints/FL_knee").GetRelationship("physics:body0")
                   .SetTargets([f"{r}/FL_hip"]), "/toy/joints/FL_knee", "expected FL_thigh -> FL_calf"),
}


SOURCE_LEG = {  # template leg -> the leg's key in actuators.json geometry, per naming family
    "anymal": {"FL": "LF", "FR": "RF", "RL": "LH", "RR": "RH"},
    "unitree": {"FL": "FL", "FR": "FR", "RL": "RL", "RR": "RR"},
    "spot": {"FL": "fl", "FR": "fr", "RL": "hl", "RR": "hr"},
}


def source_legs(robot_id: str) -> dict[str, str]:
    return SOURCE_LEG["anymal" if robot_id.startswith("anymal") else ("spot" if robot_id == "spot" else "unitree")]
