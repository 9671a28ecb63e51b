"""The cohort stages against their source descriptions, loaded back with Newton's USD importer."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from conftest import DESCRIPTION_FILES, REPO, TOY_GAINS
from qwm_cli import invoke_qwm

from qwm_newton.robots import template as T
from qwm_newton.robots.authoring import author_stage, principal_axes, read_description
from qwm_newton.robots.cohort import ROBOT_IDS, stage_path
from qwm_newton.robots.spatial import quat_to_matrix
from qwm_newton.sim.warp_runtime import import_newton

# README of shared/robots: base height at which the lowest foot touches the ground at the default pose
README_TOUCHDOWN = {
    "anymal_b": 0.497,
    "anymal_c": 0.549,
    "anymal_d": 0.589,
    "a1": 0.302,
    "go1": 0.325,
    "go2": 0.324,
    "b2": 0.544,
    "spot": 0.519,
}


@pytest.fixture(scope="module")
def newton():
    return import_newton()


@pytest.fixture(scope="module")
def descriptions(robots_dir):
    """RobotFacts read straight from each description (no actuator facts)."""
    return {r: read_description(robots_dir / DESCRIPTION_FILES[r], robot_id=r) for r in ROBOT_IDS}


def _load_stage(newton, robot_id):
    builder = newton.ModelBuilder()
    builder.add_usd(str(stage_path(robot_id)), floating=True)
    return builder


@pytest.mark.parametrize("robot_id", ROBOT_IDS)
def test_newton_loads_stage_with_template_counts_mass_limits_and_gains(newton, robot_id, actuator_facts, descriptions):
    builder = _load_stage(newton, robot_id)
    facts = actuator_facts[robot_id]
    assert builder.body_count == T.NUM_BODIES
    assert builder.joint_count == T.NUM_JOINTS + 1
    assert builder.joint_type[0] == newton.JointType.FREE
    assert all(t == newton.JointType.REVOLUTE for t in builder.joint_type[1:])
    assert [label.rsplit("/", 1)[-1] for label in builder.joint_label[1:]] == list(T.JOINT_NAMES)
    expected_mass = facts["total_mass_kg"]["value"]
    assert sum(builder.body_mass) == pytest.approx(expected_mass, rel=1e-5)
    # 4 colliders per leg + the trunk box
    assert builder.shape_count == 1 + 4 * T.NUM_LEGS
    desc = descriptions[robot_id]
    for i, name in enumerate(T.JOINT_NAMES):
        dof = builder.joint_qd_start[i + 1]
        j = desc.joints[name]
        assert builder.joint_limit_lower[dof] == pytest.approx(j.lower, abs=1e-6), name
        assert builder.joint_limit_upper[dof] == pytest.approx(j.upper, abs=1e-6), name
        kind = name.split("_", 1)[1]
        assert builder.joint_target_ke[dof] == pytest.approx(facts["pd_gains"]["stiffness"], rel=1e-6)
        assert builder.joint_target_kd[dof] == pytest.approx(facts["pd_gains"]["damping"], rel=1e-6)
        effort = facts["effort_limit_Nm"][kind]
        if effort is None:  # Spot knee: peak of the angle-dependent lookup
            effort = 113.236015
        assert builder.joint_effort_limit[dof] == pytest.approx(effort, rel=1e-6)
        default = facts["default_joint_pos"]["values_rad"][j.source_name]
        assert builder.joint_target_q[builder.joint_q_start[i + 1]] == pytest.approx(default, abs=1e-6)


@pytest.mark.parametrize("robot_id", ROBOT_IDS)
def test_inertia_and_zero_pose_match_description(newton, robot_id, descriptions):
    """Principal moments/axes in the stage rebuild each description inertia tensor; bodies sit where FK puts them."""
    builder = _load_stage(newton, robot_id)
    desc = descriptions[robot_id]
    for b, name in enumerate(T.BODY_NAMES):
        src = desc.bodies[name]
        assert builder.body_mass[b] == pytest.approx(src.mass, rel=1e-6)
        np.testing.assert_allclose(np.array(builder.body_com[b]), src.com, atol=1e-6)
        inertia = np.array([[builder.body_inertia[b][r][c] for c in range(3)] for r in range(3)])
        scale = np.abs(src.inertia).max()
        np.testing.assert_allclose(inertia, src.inertia, atol=1e-5 * scale, err_msg=name)
        pose = builder.body_q[b]
        np.testing.assert_allclose(np.array(pose[:3]), src.pose.p, atol=1e-6, err_msg=name)
        np.testing.assert_allclose(quat_to_matrix(list(pose[3:7])), src.pose.R, atol=1e-6, err_msg=name)


def test_principal_axes_rebuild_a_rotated_tensor():
    rng = np.random.default_rng(0)
    a = rng.normal(size=(3, 3))
    tensor = a @ a.T + np.eye(3) * 0.1
    moments, axes = principal_axes(tensor)
    assert np.linalg.det(axes) == pytest.approx(1.0)
    np.testing.assert_allclose(axes @ np.diag(moments) @ axes.T, tensor, atol=1e-12)


@pytest.mark.parametrize("robot_id", ROBOT_IDS)
def test_touchdown_height_matches_reference_table(robot_id):
    from pxr import Usd

    stage = Usd.Stage.Open(str(stage_path(robot_id)))
    root = stage.GetDefaultPrim()
    touchdown = root.GetAttribute(T.ATTR_TOUCH_HEIGHT).Get()
    assert round(touchdown, 3) == pytest.approx(README_TOUCHDOWN[robot_id], abs=1.5e-3)


@pytest.mark.parametrize("robot_id", ROBOT_IDS)
def test_usd_validators_report_no_errors(robot_id):
    from pxr import Usd, UsdValidation

    validators = UsdValidation.ValidationRegistry().GetOrLoadAllValidators()
    physics = [v for v in validators if v.GetMetadata().name.startswith("usdPhysicsValidators")]
    assert len(physics) >= 3  # joint, collider, rigid body, articulation checkers
    errors = UsdValidation.ValidationContext(validators).Validate(Usd.Stage.Open(str(stage_path(robot_id))))
    assert [e.GetMessage() for e in errors] == []


def test_validators_do_catch_a_broken_joint(tmp_path):
    """The check above can fail: a joint whose body0 points nowhere is reported."""
    from pxr import Sdf, Usd, UsdPhysics, UsdValidation

    broken = tmp_path / "broken.usda"
    broken.write_text(stage_path("go1").read_text())
    stage = Usd.Stage.Open(str(broken))
    joint = UsdPhysics.RevoluteJoint.Get(stage, "/go1/joints/FL_knee")
    joint.GetBody0Rel().SetTargets([Sdf.Path("/go1/nothing_here")])
    validators = UsdValidation.ValidationRegistry().GetOrLoadAllValidators()
    assert UsdValidation.ValidationContext(validators).Validate(stage)


def _to_12_digits(text: str) -> str:
    """``text`` with every decimal number rounded to 12 significant digits: the principal axes of an inertia tensor
    come from LAPACK, whose last bit differs between BLAS builds (numpy 2.4.6 against the build the stages were
    written with moved one capsule's quaternion by one ulp), and USD writes the shortest repr of each double."""
    import re

    return re.sub(r"-?\d+\.\d+(?:e[-+]?\d+)?", lambda m: f"{float(m.group()):.12g}", text)


@pytest.mark.parametrize("robot_id", ["go2", "anymal_c", "spot"])
def test_shipped_stage_is_what_author_usd_writes(robot_id, robots_dir, tmp_path):
    out = tmp_path / f"{robot_id}.usda"
    author_stage(robots_dir / DESCRIPTION_FILES[robot_id], out, actuators=robots_dir / "actuators.json")
    assert _to_12_digits(out.read_text()) == _to_12_digits(stage_path(robot_id).read_text())


def test_the_stage_comparison_ignores_the_last_bits_but_not_a_changed_value():
    assert _to_12_digits("x = (0.14539034756611577, -0)") == _to_12_digits("x = (0.1453903475661158, -0)")
    assert _to_12_digits("height = 0.2977602409617531") != _to_12_digits("height = 0.2977602419617531")
    assert _to_12_digits("radius = 0.024") != _to_12_digits("radius = 0.025")


def test_velocity_limits_carried_or_nan(actuator_facts):
    from pxr import Usd

    stage = Usd.Stage.Open(str(stage_path("b2")))
    knee = stage.GetPrimAtPath("/b2/joints/RL_knee")
    assert knee.GetAttribute(T.ATTR_VELOCITY_LIMIT).Get() == 14.0
    spot = Usd.Stage.Open(str(stage_path("spot")))
    assert math.isnan(spot.GetPrimAtPath("/spot/joints/FL_knee").GetAttribute(T.ATTR_VELOCITY_LIMIT).Get())


# ----------------------------------------------------------------------------- CLI


def test_cli_authors_a_stage(robots_dir, tmp_path):
    out = tmp_path / "a1.usda"
    result = invoke_qwm(["author-usd", str(robots_dir / "a1.xml"), "--actuators", str(robots_dir / "actuators.json"),
                         "-o", str(out)])
    assert result.exit_code == 0, result.output
    assert "12.4530 kg" in result.output
    assert out.read_text() == stage_path("a1").read_text()


def test_cli_missing_file_is_one_line_exit_2(tmp_path):
    result = invoke_qwm(["author-usd", str(tmp_path / "nope.urdf"), "-o", str(tmp_path / "x.usda")])
    assert result.exit_code == 2
    assert "nope.urdf" in result.output and "no such file" in result.output
    assert "Traceback" not in result.output


def test_cli_rejects_a_non_quadruped(tmp_path):
    urdf = tmp_path / "arm.urdf"
    urdf.write_text(
        """<robot name="arm">
  <link name="base"><inertial><mass value="1"/><inertia ixx="0.01" iyy="0.01" izz="0.01" ixy="0" ixz="0" iyz="0"/></inertial></link>
  <link name="l1"><inertial><mass value="1"/><inertia ixx="0.01" iyy="0.01" izz="0.01" ixy="0" ixz="0" iyz="0"/></inertial></link>
  <joint name="j1" type="revolute"><parent link="base"/><child link="l1"/><axis xyz="0 0 1"/>
    <limit lower="-1" upper="1" effort="10" velocity="1"/></joint>
</robot>"""
    )
    out = tmp_path / "arm.usda"
    result = invoke_qwm(["author-usd", str(urdf), "-o", str(out)])
    assert result.exit_code == 2
    assert "arm.urdf" in result.output and "not a template quadruped" in result.output
    assert not out.exists()


def test_cli_rejects_malformed_xml(tmp_path):
    bad = tmp_path / "bad.xml"
    bad.write_text("<mujoco><worldbody><body></mujoco>")
    result = invoke_qwm(["author-usd", str(bad), "-o", str(tmp_path / "bad.usda")])
    assert result.exit_code == 2
    assert "bad.xml" in result.output
    assert "Traceback" not in result.output


def test_cli_authors_a_quadruped_written_here(toy_urdf, tmp_path):
    """The positive control of the bad-mass tests below: the toy URDF itself is a valid quadruped."""
    from qwm_newton.robots.stage import read_robot_stage

    out = tmp_path / "toy.usda"
    result = invoke_qwm(["author-usd", str(toy_urdf()), "-o", str(out), *TOY_GAINS])
    assert result.exit_code == 0, result.output
    stage = read_robot_stage(out)
    assert stage.total_mass == pytest.approx(6.0 + 4 * (0.5 + 1.0 + 0.2), rel=1e-6)


@pytest.mark.parametrize(
    "kw, message",
    [
        ({"thigh_mass": "NaN"}, "mass must be a positive number of kg (got nan)"),
        ({"base_mass": "nan"}, "mass must be a positive number of kg (got nan)"),
        ({"thigh_mass": "-1"}, "mass must be a positive number of kg (got -1)"),
        ({"thigh_mass": "0"}, "mass must be a positive number of kg (got 0)"),
        ({"thigh_ixx": "NaN"}, "inertia tensor is not finite"),
        ({"thigh_ixx": "-0.002"}, "inertia tensor has a negative principal moment"),
    ],
    ids=["nan-mass", "nan-base-mass", "negative-mass", "zero-mass", "nan-inertia", "negative-inertia"],
)
def test_cli_rejects_a_bad_mass_or_inertia_and_writes_nothing(toy_urdf, tmp_path, kw, message):
    """A NaN mass used to end in numpy's LinAlgError, a negative one in a stage the stage reader then rejects."""
    urdf = toy_urdf("bad", **kw)
    out = tmp_path / "bad.usda"
    result = invoke_qwm(["author-usd", str(urdf), "-o", str(out), *TOY_GAINS])
    assert result.exit_code == 2, result.output
    assert message in result.output and "bad.urdf" in result.output
    assert "Traceback" not in result.output and len(result.output.strip().splitlines()) == 1
    assert not out.exists() and not list(tmp_path.glob(".*"))


_GEOMETRY_LEGS = {"FL": ("LF", "FL", "fl"), "FR": ("RF", "FR", "fr"), "RL": ("LH", "RL", "hl"), "RR": ("RH", "RR", "hr")}


@pytest.mark.parametrize("robot_id", ROBOT_IDS)
def test_joint_and_foot_positions_match_reference_geometry(newton, robot_id, actuator_facts):
    """Independent check: joint origins and foot centres (zero pose, base frame) from actuators.json."""
    builder = _load_stage(newton, robot_id)
    legs = actuator_facts[robot_id]["geometry"]["legs"]
    from qwm_newton.robots.spatial import Transform

    def tf(x):
        return Transform.from_pq(list(x)[:3], list(x)[3:7])

    for leg in T.LEG_NAMES:
        ref = next(legs[k] for k in _GEOMETRY_LEGS[leg] if k in legs)
        for kind, key in zip(T.JOINT_KINDS, ("hip_abduction_joint_xyz", "hip_flexion_joint_xyz", "knee_joint_xyz"), strict=True):
            j = 1 + T.JOINT_NAMES.index(f"{leg}_{kind}")
            child = builder.joint_child[j]
            pos = (tf(builder.body_q[child]) * tf(builder.joint_X_c[j])).p
            np.testing.assert_allclose(pos, ref[key], atol=2e-5, err_msg=f"{leg} {kind}")
        calf = 1 + T.BODY_NAMES.index(f"{leg}_calf") - 1
        foot_shape = next(
            s for s in range(builder.shape_count)
            if builder.shape_body[s] == calf and builder.shape_label[s].endswith(T.FOOT_COLLIDER)
        )
        foot = (tf(builder.body_q[calf]) * tf(builder.shape_transform[foot_shape])).p
        np.testing.assert_allclose(foot, ref["foot_sphere_center_xyz"], atol=2e-5, err_msg=f"{leg} foot")


def test_cli_brings_a_new_quadruped_with_command_line_actuators(robots_dir, tmp_path):
    """Without a facts file the description plus --stiffness/--damping/--effort-limit make a valid stage."""
    from qwm_newton.morphology import compute_mu_raw
    from qwm_newton.robots.stage import read_robot_stage

    out = tmp_path / "mydog.usda"
    args = ["author-usd", str(robots_dir / "go1.xml"), "-o", str(out)]
    missing = invoke_qwm(args)
    assert missing.exit_code == 2 and "--damping" in missing.output
    result = invoke_qwm([*args, "--stiffness", "20", "--damping", "0.5", "--effort-limit", "23.7"])
    assert result.exit_code == 0, result.output
    stage = read_robot_stage(out)
    assert stage.robot_id == "mydog"
    assert all(j.stiffness == 20.0 and j.effort_limit == 23.7 for j in stage.joints.values())
    # the kinematics are the description's whatever the actuator facts: same mu geometry as the shipped Go1
    mine, shipped = compute_mu_raw(stage).as_dict(), compute_mu_raw(stage_path("go1")).as_dict()
    for key in ("thigh_length", "calf_length", "hip_longitudinal", "log_total_mass"):
        assert mine[key] == pytest.approx(shipped[key])
    bad = invoke_qwm([*args, "--stiffness", "-3", "--damping", "0.5", "--effort-limit", "23.7"])
    assert bad.exit_code == 2 and "--stiffness" in bad.output


def test_derived_and_mirrored_stances_on_the_cohorts_descriptions(robots_dir):
    """The derived pose of a description without defaults is close to the published one where the robot
    stands at ~0.7 of its reach (Go1, B2: Isaac Lab / robot_lab thigh 0.8, calf -1.5); --stance mirrors the
    hip abduction onto the right legs (Go1's published +0.1 left, -0.1 right) and keeps thigh and knee."""
    from qwm_newton.robots.authoring import derived_stance, mirrored_stance, read_description

    for robot_id, name in (("go1", "go1.xml"), ("b2", "b2.xml")):
        pose = derived_stance(read_description(robots_dir / name, robot_id=robot_id))
        for leg in ("FL", "FR", "RL", "RR"):
            assert pose[f"{leg}_hip_flexion"] == pytest.approx(0.8, abs=0.05), (robot_id, leg)
            assert pose[f"{leg}_knee"] == pytest.approx(-1.5, abs=0.12), (robot_id, leg)
    anymal = derived_stance(read_description(robots_dir / "anymal_c.urdf", robot_id="anymal_c"))
    assert anymal["FL_knee"] < 0 < anymal["RL_knee"]  # the X configuration: the limits choose each knee's way
    go1 = mirrored_stance(read_description(robots_dir / "go1.xml", robot_id="go1"), (0.1, 0.8, -1.5))
    assert (go1["FL_hip_abduction"], go1["FR_hip_abduction"], go1["RR_hip_abduction"]) == pytest.approx((0.1, -0.1, -0.1))
    assert go1["FR_hip_flexion"] == pytest.approx(0.8) and go1["RR_knee"] == pytest.approx(-1.5)


@pytest.mark.parametrize("stance, message", [("0,1", "three numbers"), ("0,a,1", "three numbers"),
                                              ("0,3.0,-1.5", "outside its limits")])
def test_cli_stance_errors_are_one_line(toy_urdf, tmp_path, stance, message):
    out = tmp_path / "toy.usda"
    result = invoke_qwm(["author-usd", str(toy_urdf()), "-o", str(out), *TOY_GAINS, "--stance", stance])
    assert result.exit_code == 2 and message in result.output and "Traceback" not in result.output
    assert not out.exists()


def test_cli_stance_sets_the_default_pose(toy_urdf, tmp_path):
    from qwm_newton.robots.stage import read_robot_stage

    out = tmp_path / "toy.usda"
    result = invoke_qwm(["author-usd", str(toy_urdf()), "-o", str(out), *TOY_GAINS, "--stance", "0.1,0.9,-1.6"])
    assert result.exit_code == 0, result.output
    joints = read_robot_stage(out).joints
    assert joints["FL_hip_abduction"].default_position == pytest.approx(0.1)
    assert joints["FR_hip_abduction"].default_position == pytest.approx(-0.1)  # the toy's axes are all +x: mirrored
    assert joints["RR_hip_flexion"].default_position == pytest.approx(0.9)
    assert joints["RL_knee"].default_position == pytest.approx(-1.6)
    assert "--stance 0.1, 0.9, -1.6" in result.output


EXAMPLE_FACTS = REPO / "docs" / "actuators.example.json"


def test_the_documented_example_actuator_file_authors_the_toy(toy_urdf, tmp_path):
    from qwm_newton.robots.stage import read_robot_stage

    out = tmp_path / "toy.usda"
    result = invoke_qwm(["author-usd", str(toy_urdf()), "-o", str(out), "--actuators", str(EXAMPLE_FACTS)])
    assert result.exit_code == 0, result.output
    stage = read_robot_stage(out)
    knee = stage.joints["RR_knee"]
    assert (knee.stiffness, knee.damping, knee.effort_limit, knee.default_position) == pytest.approx((40.0, 1.0, 20.0, -1.5))
    assert stage.nominal_base_height == pytest.approx(0.32)


@pytest.mark.parametrize(
    "change, message",
    [
        (lambda e: e.update(pd_gain=e.pop("pd_gains")), "unknown key 'pd_gain' (did you mean 'pd_gains'?)"),
        (lambda e: e["pd_gains"].update(stifness=e["pd_gains"].pop("stiffness")), "'pd_gains.stifness' (did you mean"),
        (lambda e: e["joint_groups"]["knee"].append("tail_joint"), "names 'tail_joint', which is not a leg joint"),
        (lambda e: e.update(effort_limit_Nm=[20.0]), "'effort_limit_Nm' must be a JSON object"),
        (lambda e: e["pd_gains"].update(stiffness="stiff"), "pd_gains.stiffness is not a number"),
    ],
    ids=["typo-key", "typo-sub-key", "foreign-joint", "not-an-object", "not-a-number"],
)
def test_a_malformed_actuator_file_is_a_one_line_error(toy_urdf, tmp_path, change, message):
    facts = json.loads(EXAMPLE_FACTS.read_text())
    change(facts["toy"])
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps(facts))
    out = tmp_path / "toy.usda"
    result = invoke_qwm(["author-usd", str(toy_urdf()), "-o", str(out), "--actuators", str(bad)])
    assert result.exit_code == 2 and message in result.output and "Traceback" not in result.output
    assert not out.exists()


def test_mjcf_position_servos_give_gains_and_torque_limits(robots_dir):
    """menagerie's Go1 and A1 drive their joints with position servos (kp 100, forcerange by class): the
    torque limits Newton's importer leaves unset come from them (Unitree's 23.7 / 35.55 N m for Go1), and the
    provenance notes say so; Go1's servos have no kv, so damping stays for the user to give."""
    from qwm_newton.robots.authoring import apply_mjcf_position_actuators, mjcf_position_actuators, read_description

    servos = mjcf_position_actuators(robots_dir / "go1.xml")
    assert servos["FL_calf_joint"]["kp"] == "100" and servos["FL_calf_joint"]["forcerange"] == "-35.55 35.55"
    go1 = read_description(robots_dir / "go1.xml", robot_id="go1")
    assert math.isnan(go1.joints["FL_knee"].effort_limit)  # Newton's importer leaves it unset
    apply_mjcf_position_actuators(go1)
    assert [go1.joints[f"FL_{k}"].effort_limit for k in T.JOINT_KINDS] == pytest.approx([23.7, 23.7, 35.55])
    assert go1.joints["RR_knee"].stiffness == pytest.approx(100.0) and math.isnan(go1.joints["RR_knee"].damping)
    assert "effort limit of 12 joints from the MJCF position actuators" in go1.notes
    a1 = read_description(robots_dir / "a1.xml", robot_id="a1")
    apply_mjcf_position_actuators(a1)
    assert a1.joints["FR_hip_flexion"].effort_limit == pytest.approx(33.5)
