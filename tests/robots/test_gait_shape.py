"""The gait shape maps the trot generator's pattern (Go1's units) onto each robot: the same joint angles, every knee
bent the way Go1's is."""

from __future__ import annotations

import numpy as np
import pytest

from qwm_newton.robots.cohort import ROBOT_IDS
from qwm_newton.robots.gait_shape import REFERENCE_RAD_PER_ACTION, gait_shape, gait_shapes
from qwm_newton.robots.template import JOINT_NAMES

KNEES = [i for i, name in enumerate(JOINT_NAMES) if name.endswith("_knee")]


@pytest.fixture(scope="module")
def cohort_gains():
    from qwm_newton.sim.env import resolve_stage
    from qwm_newton.sim.scene import control_gains, load_robot

    return {robot: control_gains(load_robot(resolve_stage(robot))) for robot in ROBOT_IDS}


def test_every_robot_moves_its_joints_through_go1_s_angles(cohort_gains):
    for robot, gains in cohort_gains.items():
        shape = gait_shape(gains.default_pos, gains.action_scale)
        # one pattern unit is REFERENCE_RAD_PER_ACTION rad of joint target on every joint of every robot
        assert np.allclose(np.abs(shape) * gains.action_scale, REFERENCE_RAD_PER_ACTION), robot
    assert np.allclose(gait_shape(cohort_gains["go1"].default_pos, cohort_gains["go1"].action_scale), 1.0)
    spot = cohort_gains["spot"]
    assert np.allclose(gait_shape(spot.default_pos, spot.action_scale), 2.5)  # 0.025 rad per unit against 0.0625


def test_a_positive_knee_pattern_straightens_every_knee_as_it_does_go1_s(cohort_gains):
    for robot, gains in cohort_gains.items():
        shape = gait_shape(gains.default_pos, gains.action_scale)
        target = gains.default_pos + gains.action_scale * 0.5 * shape  # half a unit of positive pattern on every joint
        assert np.all(np.abs(target[KNEES]) < np.abs(gains.default_pos[KNEES])), robot
        # hip flexion and abduction turn about the same axes on every stage: never flipped
        others = [i for i in range(12) if i not in KNEES]
        assert np.all(shape[others] > 0.0), robot
    anymal = cohort_gains["anymal_c"]
    signs = np.sign(gait_shape(anymal.default_pos, anymal.action_scale)[KNEES])
    assert signs.tolist() == [1.0, 1.0, -1.0, -1.0]  # "X" legs: the hind knees point forward and bend the other way


def test_shapes_stack_per_robot_and_refuse_a_non_positive_action_scale(cohort_gains):
    go1, spot = cohort_gains["go1"], cohort_gains["spot"]
    table = gait_shapes(np.stack([go1.default_pos, spot.default_pos]), np.array([go1.action_scale, spot.action_scale]))
    assert table.shape == (2, 12) and table.dtype == np.float32
    assert np.allclose(table[0], 1.0) and np.allclose(table[1], 2.5)
    with pytest.raises(ValueError, match="positive"):
        gait_shape(go1.default_pos, 0.0)
