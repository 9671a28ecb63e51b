"""Reading and validating template stages; forward kinematics (the toy stages come from ``tests/toy_stage.py``)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from toy_stage import (
    MALFORMED,
    TOY_FOOT_FROM_KNEE,
    TOY_FOOT_RADIUS,
    source_legs,
    toy_points,
    write_template_stage,
)

from qwm_newton.errors import QwmInputError
from qwm_newton.robots import template as T
from qwm_newton.robots.cohort import ROBOT_IDS, stage_path
from qwm_newton.robots.stage import forward_kinematics, read_robot_stage


def test_toy_stage_reads_back_in_si_units(tmp_path):
    st = read_robot_stage(write_template_stage(tmp_path / "toy.usda"))
    assert st.robot_id == "toy" and st.root_prim == "/toy"
    assert tuple(st.bodies) == T.BODY_NAMES and tuple(st.joints) == T.JOINT_NAMES
    assert st.total_mass == pytest.approx(22.0)
    knee = st.joints["FL_knee"]
    assert (knee.body0, knee.body1, knee.leg, knee.kind) == ("FL_thigh", "FL_calf", "FL", "knee")
    assert knee.lower_limit == pytest.approx(math.radians(-170.0))
    assert knee.upper_limit == pytest.approx(math.radians(170.0))
    assert knee.default_position == pytest.approx(-1.5) and knee.effort_limit == pytest.approx(40.0)
    assert math.isnan(knee.velocity_limit) and st.joints["FL_hip_flexion"].velocity_limit == 20.0
    np.testing.assert_allclose(knee.axis, [0.0, 1.0, 0.0], atol=1e-7)
    np.testing.assert_allclose(st.joints["RR_hip_abduction"].axis, [1.0, 0.0, 0.0], atol=1e-7)
    np.testing.assert_allclose(st.bodies["RL_calf"].pose.position, toy_points("RL")["knee"], atol=1e-7)
    np.testing.assert_allclose(st.bodies["FL_calf"].principal_axes, [0.0, 0.0, 0.0, 1.0])  # (x, y, z, w)
    assert st.feet["FR"].radius == pytest.approx(TOY_FOOT_RADIUS)
    assert st.provenance_notes == ("written by tests",)


def test_forward_kinematics_zero_pose_reproduces_placements(tmp_path):
    st = read_robot_stage(write_template_stage(tmp_path / "toy.usda"))
    fk = forward_kinematics(st, np.zeros(12))
    for i, name in enumerate(T.BODY_NAMES):
        np.testing.assert_allclose(fk.body_positions[i], st.bodies[name].pose.position, atol=1e-7)
    for leg in T.LEG_NAMES:
        np.testing.assert_allclose(fk.foot_point(leg), toy_points(leg)["foot"], atol=1e-6)
        np.testing.assert_allclose(fk.joint_origin(f"{leg}_knee"), toy_points(leg)["knee"], atol=1e-6)


def test_forward_kinematics_rotates_about_each_joint_axis(tmp_path):
    st = read_robot_stage(write_template_stage(tmp_path / "toy.usda"))
    p = toy_points("FL")
    # Knee +90 deg about +y: the calf vector (dx, 0, dz) -> (dz, 0, -dx).
    fk = forward_kinematics(st, {"FL_knee": math.pi / 2})
    d = np.array(TOY_FOOT_FROM_KNEE)
    np.testing.assert_allclose(fk.foot_point("FL"), p["knee"] + np.array([d[2], 0.0, -d[0]]), atol=1e-6)
    # Hip abduction rotates the whole leg about the x axis through the HAA joint; distances stay.
    a = 0.3
    fk = forward_kinematics(st, {"FL_hip_abduction": a})
    Rx = np.array([[1, 0, 0], [0, math.cos(a), -math.sin(a)], [0, math.sin(a), math.cos(a)]])
    np.testing.assert_allclose(fk.foot_point("FL"), p["haa"] + Rx @ (p["foot"] - p["haa"]), atol=1e-6)
    np.testing.assert_allclose(fk.joint_axis("FL_hip_flexion"), Rx @ [0.0, 1.0, 0.0], atol=1e-7)
    # Other legs untouched.
    np.testing.assert_allclose(fk.foot_point("RR"), toy_points("RR")["foot"], atol=1e-6)
    with pytest.raises(ValueError):
        forward_kinematics(st, {"FL_toe": 0.1})
    with pytest.raises(ValueError):
        forward_kinematics(st, np.zeros(11))


def test_forward_kinematics_in_base_frame_is_invariant_to_base_placement(tmp_path):
    from pxr import Gf, UsdGeom

    def move_whole_robot(stage, root):
        # A rigid motion of the root moves all bodies; joints are relative, so stay valid.
        xf = UsdGeom.Xformable(stage.GetPrimAtPath(root))
        xf.AddTranslateOp().Set(Gf.Vec3d(1.0, -2.0, 0.5))
        xf.AddOrientOp().Set(Gf.Quatf(Gf.Rotation(Gf.Vec3d(0, 0, 1), 30.0).GetQuat()))

    st = read_robot_stage(write_template_stage(tmp_path / "moved.usda", mutate=move_whole_robot))
    q = st.default_joint_positions()
    fk = forward_kinematics(st, q)
    assert not np.allclose(fk.body_positions[0], 0.0)
    ref = forward_kinematics(read_robot_stage(write_template_stage(tmp_path / "toy.usda")), q)
    np.testing.assert_allclose(fk.in_base_frame().foot_points, ref.foot_points, atol=1e-6)


@pytest.mark.parametrize("case", list(MALFORMED))
def test_malformed_stage_names_file_and_prim(tmp_path, case):
    mutate, prim, what = MALFORMED[case]
    path = write_template_stage(tmp_path / "bad.usda", mutate=mutate)
    with pytest.raises(QwmInputError) as err:
        read_robot_stage(path)
    assert err.value.path == str(path)
    assert err.value.prim == prim
    assert what in str(err.value)
    assert str(err.value).startswith(f"{path}: prim {prim}: ")


def test_missing_and_unreadable_files(tmp_path):
    with pytest.raises(QwmInputError, match="no such file") as err:
        read_robot_stage(tmp_path / "nope.usda")
    assert err.value.path == str(tmp_path / "nope.usda")
    junk = tmp_path / "junk.usda"
    junk.write_text("this is not a USD layer\n")
    with pytest.raises(QwmInputError, match="not a readable USD stage") as err:
        read_robot_stage(junk)
    assert err.value.path == str(junk)


def test_stage_units_are_checked(tmp_path):
    from pxr import UsdGeom

    path = write_template_stage(tmp_path / "cm.usda", mutate=lambda s, r: UsdGeom.SetStageMetersPerUnit(s, 0.01))
    with pytest.raises(QwmInputError, match="metersPerUnit is 0.01"):
        read_robot_stage(path)


# ----------------------------------------------------------------------------- shipped stages


@pytest.mark.parametrize("robot_id", ROBOT_IDS)
def test_shipped_stage_matches_source_geometry_and_mass(robot_id, actuator_facts):
    facts = actuator_facts[robot_id]
    st = read_robot_stage(stage_path(robot_id))
    assert st.robot_id == robot_id
    assert st.total_mass == pytest.approx(facts["total_mass_kg"]["value"], rel=1e-5)
    fk = forward_kinematics(st, np.zeros(12)).in_base_frame()
    for leg, src in source_legs(robot_id).items():
        g = facts["geometry"]["legs"][src]
        np.testing.assert_allclose(fk.joint_origin(f"{leg}_hip_abduction"), g["hip_abduction_joint_xyz"], atol=2e-5)
        np.testing.assert_allclose(fk.joint_origin(f"{leg}_hip_flexion"), g["hip_flexion_joint_xyz"], atol=2e-5)
        np.testing.assert_allclose(fk.joint_origin(f"{leg}_knee"), g["knee_joint_xyz"], atol=2e-5)
        np.testing.assert_allclose(fk.foot_point(leg), g["foot_sphere_center_xyz"], atol=2e-5)
        assert st.feet[leg].radius == pytest.approx(g["foot_sphere_radius"], rel=1e-5)
        # At zero pose every flexion/knee axis is base +/-y (shared/robots/README.md, "Leg geometry").
        for kind in ("hip_flexion", "knee"):
            assert abs(fk.joint_axis(f"{leg}_{kind}")[1]) == pytest.approx(1.0, abs=1e-6)
