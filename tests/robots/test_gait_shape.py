"""The gait shape maps the trot generator's pattern (Go1's units) onto each robot: the same joint angles, every knee
bent the way Go1's is, and the PD servo's lag at the cadence made up to Go1's."""

from __future__ import annotations

import numpy as np
import pytest

from qwm_newton.robots.cohort import ROBOT_IDS
from qwm_newton.robots.gait_shape import (
    REFERENCE_CADENCE_HZ,
    REFERENCE_PD_LAG,
    REFERENCE_RAD_PER_ACTION,
    gait_shape,
    pd_lag_factor,
)
from qwm_newton.robots.template import JOINT_NAMES

KNEES = [i for i, name in enumerate(JOINT_NAMES) if name.endswith("_knee")]


@pytest.fixture(scope="module")
def cohort_gains():
    from qwm_newton.sim.env import resolve_stage
    from qwm_newton.sim.scene import control_gains, load_robot

    return {robot: control_gains(load_robot(resolve_stage(robot))) for robot in ROBOT_IDS}


def _shape(gains):
    return gait_shape(gains.default_pos, gains.action_scale, gains.stiffness, gains.damping)


HIPS = [i for i, name in enumerate(JOINT_NAMES) if name.endswith("_hip_flexion")]


def test_every_robot_moves_its_joints_through_go1_s_angles(cohort_gains):
    for robot, gains in cohort_gains.items():
        # one pattern unit is REFERENCE_RAD_PER_ACTION rad of joint target, on the hips times the lag factor
        lag = np.ones(12)
        lag[HIPS] = pd_lag_factor(gains.stiffness, gains.damping)[HIPS]
        assert np.allclose(np.abs(_shape(gains)) * gains.action_scale / lag, REFERENCE_RAD_PER_ACTION), robot
        assert np.array_equal(_shape(gains), gains.gait_shape), robot  # what the scene's control facts give
    assert np.allclose(_shape(cohort_gains["go1"]), 1.0)
    spot = _shape(cohort_gains["spot"])  # 0.025 rad per unit against 0.0625; its hip servo a little faster than Go1's
    others = [i for i in range(12) if i not in HIPS]
    assert np.allclose(spot[others], 2.5) and np.allclose(spot[HIPS], 2.4432, atol=1e-3)


def test_the_servo_lag_is_made_up_to_go1_s_at_the_cadence(cohort_gains):
    """A PD joint follows its target, to first order, with gain 1 / sqrt(1 + (omega D / K)^2); the factor restores Go1's
    gain, so the ANYmals' damped hip servos (D / K 0.044-0.063 s against Go1's 0.0125) get 1.4-1.8 times the pattern,
    their knees and abductions none."""
    go1 = cohort_gains["go1"]
    assert np.allclose(go1.damping / go1.stiffness, REFERENCE_PD_LAG)
    from qwm_newton.learning.world_model.config import GaitConfig

    assert GaitConfig().hz == REFERENCE_CADENCE_HZ
    omega = 2.0 * np.pi * REFERENCE_CADENCE_HZ
    for robot, gains in cohort_gains.items():
        gain = 1.0 / np.sqrt(1.0 + (omega * gains.damping / gains.stiffness) ** 2)
        assert np.allclose(gain * pd_lag_factor(gains.stiffness, gains.damping), 1.0 / np.sqrt(1.0 + (omega * REFERENCE_PD_LAG) ** 2)), robot
    factors = {robot: float(pd_lag_factor(g.stiffness, g.damping)[0]) for robot, g in cohort_gains.items()}
    assert factors["anymal_c"] == pytest.approx(1.426, abs=0.005) and factors["anymal_d"] == pytest.approx(1.426, abs=0.005)
    assert factors["anymal_b"] == pytest.approx(1.776, abs=0.005)
    assert all(0.95 < factors[r] < 1.05 for r in ("go1", "a1", "go2", "b2", "spot"))
    anymal = _shape(cohort_gains["anymal_c"])
    assert np.allclose(anymal[HIPS], 1.426, atol=1e-3) and np.allclose(np.abs(np.delete(anymal, HIPS)), 1.0)
    with pytest.raises(ValueError, match="stiffness must be positive"):
        pd_lag_factor(np.zeros(12), np.ones(12))


def test_a_positive_knee_pattern_straightens_every_knee_as_it_does_go1_s(cohort_gains):
    for robot, gains in cohort_gains.items():
        shape = _shape(gains)
        target = gains.default_pos + gains.action_scale * 0.5 * shape  # half a unit of positive pattern on every joint
        assert np.all(np.abs(target[KNEES]) < np.abs(gains.default_pos[KNEES])), robot
        # hip flexion and abduction turn about the same axes on every stage: never flipped
        others = [i for i in range(12) if i not in KNEES]
        assert np.all(shape[others] > 0.0), robot
    anymal = cohort_gains["anymal_c"]
    signs = np.sign(_shape(anymal)[KNEES])
    assert signs.tolist() == [1.0, 1.0, -1.0, -1.0]  # "X" legs: the hind knees point forward and bend the other way


def test_shapes_stack_per_robot_and_refuse_a_non_positive_action_scale(cohort_gains):
    go1, spot = cohort_gains["go1"], cohort_gains["spot"]
    table = np.stack([go1.gait_shape, spot.gait_shape])  # the env's per-robot table (HeteroLocomotionEnv.gait_shape_by_robot)
    assert table.shape == (2, 12) and table.dtype == np.float32
    assert np.allclose(table[0], 1.0) and np.allclose(table[1], _shape(spot))
    with pytest.raises(ValueError, match="positive"):
        gait_shape(go1.default_pos, 0.0, go1.stiffness, go1.damping)
