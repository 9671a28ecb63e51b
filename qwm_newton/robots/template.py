"""The canonical quadruped template every robot stage follows.

Newton's MuJoCo Warp solver batches worlds only when their structure matches, so all
robots share one topology and differ only in parameters. The template is:

* one floating base body ``base`` (free root joint, added by the importer: a USD rigid
  body with no joint to the world is floating);
* per leg, in the fixed order :data:`LEG_NAMES` (front-left, front-right, rear-left,
  rear-right), three bodies ``<leg>_hip``, ``<leg>_thigh``, ``<leg>_calf``;
* per leg three revolute joints ``<leg>_hip_abduction`` (base -> hip),
  ``<leg>_hip_flexion`` (hip -> thigh) and ``<leg>_knee`` (thigh -> calf), in leg-major
  order: :data:`JOINT_NAMES` is the canonical joint order used for actions and
  observations everywhere in the project;
* colliders, the same number and kinds on every robot (:data:`COLLIDERS`): a box on the
  base, a sphere on each hip, a capsule on each thigh, a capsule plus the sphere foot on
  each calf.

Prim layout of a stage (``/<robot_id>`` is the default prim)::

    /<robot_id>                      Xform, ArticulationRootAPI, qwm:* attributes
    /<robot_id>/base                 Xform, RigidBodyAPI, MassAPI
    /<robot_id>/base/collision_trunk Cube (scaled to a box), CollisionAPI
    /<robot_id>/FL_hip ...           bodies are siblings under the root, placed at the
                                     zero-pose world transform of the description
    /<robot_id>/joints/FL_knee       RevoluteJoint with limits and an angular DriveAPI
"""

from __future__ import annotations

LEG_NAMES: tuple[str, ...] = ("FL", "FR", "RL", "RR")
"""Canonical leg order: front-left, front-right, rear-left, rear-right."""

LEG_SEGMENTS: tuple[str, ...] = ("hip", "thigh", "calf")
"""Bodies of one leg, from the base outwards."""

JOINT_KINDS: tuple[str, ...] = ("hip_abduction", "hip_flexion", "knee")
"""Revolute joints of one leg, from the base outwards."""

BASE_NAME = "base"

BODY_NAMES: tuple[str, ...] = (BASE_NAME,) + tuple(f"{leg}_{seg}" for leg in LEG_NAMES for seg in LEG_SEGMENTS)
"""All 13 bodies in canonical order."""

JOINT_NAMES: tuple[str, ...] = tuple(f"{leg}_{kind}" for leg in LEG_NAMES for kind in JOINT_KINDS)
"""The 12 revolute joints in canonical (leg-major) order."""

NUM_LEGS = len(LEG_NAMES)
NUM_JOINTS = len(JOINT_NAMES)
NUM_BODIES = len(BODY_NAMES)

FOOT_COLLIDER = "collision_foot"
"""Name of the sphere foot collider under each ``<leg>_calf`` body."""

COLLIDERS: dict[str, tuple[tuple[str, str], ...]] = {
    "base": (("collision_trunk", "Cube"),),
    "hip": (("collision_hip", "Sphere"),),
    "thigh": (("collision_thigh", "Capsule"),),
    "calf": (("collision_calf", "Capsule"), (FOOT_COLLIDER, "Sphere")),
}
"""Collider prims per body kind: (prim name, USD geometry type)."""

JOINTS_SCOPE = "joints"

# Namespaced custom attributes for facts with no UsdPhysics home. All angles in radians,
# lengths in metres, torques in N*m (SI, unlike UsdPhysics' degree-based joint attributes).
ATTR_ROBOT_ID = "qwm:robotId"
ATTR_BASE_HEIGHT = "qwm:nominalBaseHeight"
ATTR_TOUCH_HEIGHT = "qwm:touchdownBaseHeight"
ATTR_ACTUATOR_MODEL = "qwm:actuatorModel"
ATTR_SOURCE = "qwm:source"
ATTR_NOTES = "qwm:provenanceNotes"
ATTR_DEFAULT_POS = "qwm:defaultJointPosition"
ATTR_EFFORT_LIMIT = "qwm:effortLimit"
ATTR_VELOCITY_LIMIT = "qwm:velocityLimit"
ATTR_SATURATION_EFFORT = "qwm:saturationEffort"
"""Peak motor torque of a DC-motor model (N m): with the velocity limit it bounds the torque as
``sat * (+-1 - qd / v_max)``, clipped to the effort limit (Isaac Lab's ``DCMotorCfg``); NaN: none."""
ATTR_STIFFNESS = "qwm:stiffness"
ATTR_DAMPING = "qwm:damping"
ATTR_ARMATURE = "newton:armature"
"""Joint armature (kg m^2), only where the description gives one; Newton's own attribute, which its USD
importer reads (the scene adds ``SceneConfig.default_armature`` where a stage has none)."""
ATTR_LEG = "qwm:leg"
ATTR_JOINT_KIND = "qwm:jointKind"
ATTR_FOOT_POINT = "qwm:footPoint"
"""On each calf body: the foot point (centre of the foot sphere) in the calf's frame."""


def leg_joint_names(leg: str) -> tuple[str, str, str]:
    """Canonical joint names of one leg, base outwards."""
    return tuple(f"{leg}_{kind}" for kind in JOINT_KINDS)  # type: ignore[return-value]


def leg_body_names(leg: str) -> tuple[str, str, str]:
    """Canonical body names of one leg, base outwards."""
    return tuple(f"{leg}_{seg}" for seg in LEG_SEGMENTS)  # type: ignore[return-value]


def joint_links() -> tuple[tuple[str, str, str], ...]:
    """``(joint, parent body, child body)`` for the 12 joints in canonical order: per leg base -> hip
    (``hip_abduction``), hip -> thigh (``hip_flexion``), thigh -> calf (``knee``)."""
    links = []
    for leg in LEG_NAMES:
        bodies = (BASE_NAME, *leg_body_names(leg))
        links += [(joint, bodies[k], bodies[k + 1]) for k, joint in enumerate(leg_joint_names(leg))]
    return tuple(links)
