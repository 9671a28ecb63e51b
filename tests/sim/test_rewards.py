"""Reward terms, weighted dt-scaled sums and the per-robot weight table against hand-computed values."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import warp as wp

from qwm_newton.robots.cohort import ROBOT_IDS
from qwm_newton.sim import reward_config as cfg
from qwm_newton.sim.kernels import rewards as R

DEVICE = "cpu"
DT = 0.02
COL = {name: k for k, name in enumerate(R.TERM_NAMES)}

# envs: 0 ANYmal-D, 1 Go1 (same state as env 0), 2 Spot moving, 3 Spot standing, 4 Go1 with a tiny command
ROBOTS = ("anymal_d", "go1", "spot")
ROBOT_INDEX = [0, 1, 2, 2, 1]
LIN_VEL = [(0.5, 0.2, 0.1), (0.5, 0.2, 0.1), (0.5, 0.2, 0.1), (0.1, 0.1, 0.1), (0.5, 0.2, 0.1)]
ANG_VEL = (0.1, -0.2, 0.3)
GRAVITY = (0.1, -0.2, -0.97)
COMMAND = [(1.0, 0.0, 0.5), (1.0, 0.0, 0.5), (1.5, 0.0, 0.5), (0.0, 0.0, 0.0), (0.05, 0.05, 0.5)]
UNDESIRED = [2, 2, 1, 0, 3]
# feet FL, FR, RL, RR (a trot: FL+RR in stance, FR+RL in swing)
FOOT_CONTACT = (1, 0, 0, 1)
FIRST_CONTACT = (1, 0, 0, 1)
AIR_TIME = (0.0, 0.25, 0.35, 0.0)
CONTACT_TIME = (0.2, 0.0, 0.0, 0.1)
LAST_AIR_TIME = (0.6, 0.3, 0.2, 0.1)
LAST_CONTACT_TIME = (0.4, 0.2, 0.4, 0.2)
FOOT_HEIGHT = (0.0, 0.12, 0.08, 0.02)
FOOT_VEL = ((0.03, 0.04, 0.5), (0.3, 0.4, 0.1), (0.0, 0.2, 0.0), (0.1, 0.0, 0.0))  # planar 0.05, 0.5, 0.2, 0.1


def _batch() -> dict:
    n = len(ROBOT_INDEX)

    def vec3(values):
        return wp.array(np.asarray(values, dtype=np.float32), dtype=wp.vec3, device=DEVICE)

    def joints(value):
        return wp.array(np.full((n, 12), value, dtype=np.float32), dtype=float, device=DEVICE)

    def feet(values, dtype=float):
        np_dtype = np.int32 if dtype is wp.int32 else np.float32
        return wp.array(np.tile(np.asarray(values, dtype=np_dtype), (n, 1)), dtype=dtype, device=DEVICE)

    return dict(
        base_lin_vel_b=vec3(LIN_VEL),
        base_ang_vel_b=vec3([ANG_VEL] * n),
        projected_gravity_b=vec3([GRAVITY] * n),
        command=vec3(COMMAND),
        joint_pos=joints(0.4),
        joint_default=joints(0.3),
        joint_vel=joints(0.5),
        joint_acc=joints(2.0),
        joint_torque=joints(1.0),
        action=joints(0.1),
        prev_action=joints(0.0),
        foot_contact=feet(FOOT_CONTACT, wp.int32),
        first_contact=feet(FIRST_CONTACT, wp.int32),
        current_air_time=feet(AIR_TIME),
        current_contact_time=feet(CONTACT_TIME),
        last_air_time=feet(LAST_AIR_TIME),
        last_contact_time=feet(LAST_CONTACT_TIME),
        foot_height=feet(FOOT_HEIGHT),
        foot_vel_w=wp.array(np.tile(np.asarray(FOOT_VEL, dtype=np.float32), (n, 1, 1)), dtype=wp.vec3, device=DEVICE),
        undesired_contact_count=wp.array(np.asarray(UNDESIRED, dtype=np.int32), dtype=wp.int32, device=DEVICE),
        robot_index=wp.array(np.asarray(ROBOT_INDEX, dtype=np.int32), dtype=wp.int32, device=DEVICE),
        robot_family=wp.array(cfg.reward_families(ROBOTS), dtype=wp.int32, device=DEVICE),
    )


@pytest.fixture(scope="module")
def computed():
    b = _batch()
    n = len(ROBOT_INDEX)
    terms = wp.empty((n, R.NUM_TERMS), dtype=float, device=DEVICE)
    from qwm_newton.sim.kernels.feet import FootTimers
    from qwm_newton.sim.kernels.locomotion import StateFeatures

    features, timers = StateFeatures(), FootTimers()
    for name in ("base_lin_vel_b", "base_ang_vel_b", "projected_gravity_b", "joint_pos", "joint_vel", "joint_acc", "foot_contact",
                 "foot_height", "foot_vel_w", "undesired_contact_count"):
        setattr(features, name, b[name])
    for name in ("first_contact", "current_air_time", "current_contact_time", "last_air_time", "last_contact_time"):
        setattr(timers, name, b[name])
    wp.launch(
        R.compute_reward_terms,
        dim=n,
        inputs=[features, b["command"], b["joint_default"], b["joint_torque"], b["action"], b["prev_action"], timers,
                b["robot_index"], b["robot_family"], cfg.reward_params()],
        outputs=[terms],
        device=DEVICE,
    )
    weights = wp.array(cfg.reward_weight_matrix(ROBOTS), dtype=float, device=DEVICE)
    reward = wp.empty(n, dtype=float, device=DEVICE)
    weighted = wp.empty((n, R.NUM_TERMS), dtype=float, device=DEVICE)
    wp.launch(
        R.weighted_reward_sum,
        dim=n,
        inputs=[terms, b["robot_index"], weights, DT],
        outputs=[reward, weighted],
        device=DEVICE,
    )
    return terms.numpy(), reward.numpy(), weighted.numpy()


# --- expected unweighted terms, by hand -------------------------------------------------------

STANDARD_A = {  # env 0 and env 1: v = (0.5, 0.2, 0.1), w = (0.1, -0.2, 0.3), cmd = (1, 0, 0.5)
    "track_lin_vel_xy_exp": math.exp(-((1.0 - 0.5) ** 2 + (0.0 - 0.2) ** 2) / 0.25),  # exp(-1.16)
    "track_ang_vel_z_exp": math.exp(-((0.5 - 0.3) ** 2) / 0.25),  # exp(-0.16)
    "feet_air_time": (0.6 - 0.5) * 1 + (0.1 - 0.5) * 1,  # FL and RR landed: -0.3
    "lin_vel_z_l2": 0.1**2,
    "ang_vel_xy_l2": 0.1**2 + 0.2**2,
    "flat_orientation_l2": 0.1**2 + 0.2**2,
    "dof_torques_l2": 12 * 1.0**2,
    "dof_acc_l2": 12 * 2.0**2,
    "action_rate_l2": 12 * 0.1**2,
    "undesired_contacts": 2.0,
}
STANDARD_TINY_COMMAND = dict(  # env 4: cmd = (0.05, 0.05, 0.5): ||c_xy|| = 0.0707 <= 0.1 gates feet_air_time
    STANDARD_A,
    track_lin_vel_xy_exp=math.exp(-((0.05 - 0.5) ** 2 + (0.05 - 0.2) ** 2) / 0.25),  # exp(-0.9)
    feet_air_time=0.0,
    undesired_contacts=3.0,
)

_FOOT_CLEARANCE_SUM = (
    (0.0 - 0.1) ** 2 * math.tanh(2.0 * 0.05)
    + (0.12 - 0.1) ** 2 * math.tanh(2.0 * 0.5)
    + (0.08 - 0.1) ** 2 * math.tanh(2.0 * 0.2)
    + (0.02 - 0.1) ** 2 * math.tanh(2.0 * 0.1)
)
SPOT_MOVING = {  # env 2: v = (0.5, 0.2, 0.1), cmd = (1.5, 0, 0.5)
    # sync(FL,RR): contact 0.2 vs 0.1; sync(FR,RL): air 0.25 vs 0.35; std 0.1
    # async(FL,FR): (0.2-0.25)^2; async(RR,RL): (0.1-0.35)^2 = 0.0625 clipped to 0.2^2 = 0.04;
    # async(FL,RL): (0.2-0.35)^2; async(FR,RR): (0.25-0.1)^2
    "gait": math.exp(-(0.01 + 0.01 + 0.0025 + 0.04 + 0.0225 + 0.0225) / 0.1),
    "base_linear_velocity": math.exp(-math.sqrt(1.0**2 + 0.2**2) / 1.0) * (1.0 + 0.5 * (1.5 - 1.0)),
    "base_angular_velocity": math.exp(-abs(0.5 - 0.3) / 2.0),
    "air_time": 0.2 + 0.25 + 0.0 + 0.1,  # max(air, contact) per foot if < 0.3, else 0 (RL: 0.35)
    "foot_clearance": math.exp(-_FOOT_CLEARANCE_SUM / 0.05),
    "base_motion": 0.8 * 0.1**2 + 0.2 * (0.1 + 0.2),
    "base_orientation": math.sqrt(0.1**2 + 0.2**2),
    "action_smoothness": math.sqrt(12 * 0.1**2),
    # last air (0.6 -> 0.5, 0.3, 0.2, 0.1): mean 0.275, sum sq dev 0.0875; last contact: mean 0.3, 0.04; / (4 - 1)
    "air_time_variance": 0.0875 / 3 + 0.04 / 3,
    "foot_slip": 1 * 0.05 + 1 * 0.1,  # FL and RR in contact
    "joint_pos": math.sqrt(12 * 0.1**2),
    "joint_vel": math.sqrt(12 * 0.5**2),
    "joint_acc": math.sqrt(12 * 2.0**2),
    "joint_torques": math.sqrt(12 * 1.0**2),
    "undesired_contacts": 1.0,
}
SPOT_STANDING = dict(  # env 3: cmd = 0, ||v_xy|| = 0.141 <= 0.5
    SPOT_MOVING,
    gait=0.0,
    base_linear_velocity=math.exp(-math.sqrt(0.1**2 + 0.1**2) / 1.0) * 1.0,  # ramp clamps at 1
    base_angular_velocity=math.exp(-abs(0.0 - 0.3) / 2.0),
    air_time=0.2 + (-0.25) + (-0.3) + 0.1,  # clip(contact - air, -0.3, 0.3)
    joint_pos=5.0 * math.sqrt(12 * 0.1**2),
    undesired_contacts=0.0,
)
EXPECTED = [STANDARD_A, STANDARD_A, SPOT_MOVING, SPOT_STANDING, STANDARD_TINY_COMMAND]


@pytest.mark.parametrize("env", range(len(EXPECTED)))
def test_terms_match_hand_values(computed, env):
    terms = computed[0]
    expected = EXPECTED[env]
    for name in R.TERM_NAMES:
        value = expected.get(name, 0.0)  # the other family's columns are 0
        assert terms[env, COL[name]] == pytest.approx(value, rel=1e-5, abs=1e-6), name


def test_weighted_dt_scaled_sum_per_robot(computed):
    terms, reward, weighted = computed
    e = math.exp
    anymal_d = DT * (
        1.0 * e(-1.16) + 0.5 * e(-0.16) + 0.5 * (-0.3) - 2.0 * 0.01 - 0.05 * 0.05 - 5.0 * 0.05
        - 2.5e-5 * 12 - 2.5e-7 * 48 - 0.01 * 0.12 - 1.0 * 2
    )
    go1 = DT * (  # same state as ANYmal-D, Go1 weights, no undesired-contact penalty
        1.5 * e(-1.16) + 0.75 * e(-0.16) + 0.25 * (-0.3) - 2.0 * 0.01 - 0.05 * 0.05 - 2.5 * 0.05
        - 2.0e-4 * 12 - 2.5e-7 * 48 - 0.01 * 0.12
    )
    s = SPOT_MOVING
    spot = DT * (
        10.0 * s["gait"] + 5.0 * s["base_linear_velocity"] + 5.0 * s["base_angular_velocity"] + 5.0 * 0.55
        + 0.5 * s["foot_clearance"] - 2.0 * 0.068 - 3.0 * math.sqrt(0.05) - 1.0 * math.sqrt(0.12) - 1.0 * 0.0425
        - 0.5 * 0.15 - 0.7 * math.sqrt(0.12) - 1.0e-2 * math.sqrt(3.0) - 1.0e-4 * math.sqrt(48.0)
        - 5.0e-4 * math.sqrt(12.0) - 1.0 * 1
    )
    assert reward[0] == pytest.approx(anymal_d, rel=1e-5)
    assert reward[1] == pytest.approx(go1, rel=1e-5)
    assert reward[2] == pytest.approx(spot, rel=1e-5)
    assert abs(reward[0] - reward[1]) > 1e-3  # same state, different robot
    np.testing.assert_allclose(weighted.sum(axis=1), reward, rtol=1e-5, atol=1e-7)
    w = cfg.reward_weight_matrix(ROBOTS)
    np.testing.assert_allclose(weighted, DT * w[ROBOT_INDEX] * terms, rtol=1e-6, atol=1e-9)


def test_zero_weight_term_never_leaks():
    terms = np.zeros((1, R.NUM_TERMS), dtype=np.float32)
    terms[0, COL["undesired_contacts"]] = np.nan  # Go1 has undesired_contacts weight 0
    terms[0, COL["lin_vel_z_l2"]] = 0.25
    reward = wp.empty(1, dtype=float, device=DEVICE)
    weighted = wp.empty((1, R.NUM_TERMS), dtype=float, device=DEVICE)
    wp.launch(
        R.weighted_reward_sum,
        dim=1,
        inputs=[
            wp.array(terms, dtype=float, device=DEVICE),
            wp.array([0], dtype=wp.int32, device=DEVICE),
            wp.array(cfg.reward_weight_matrix(["go1"]), dtype=float, device=DEVICE),
            DT,
        ],
        outputs=[reward, weighted],
        device=DEVICE,
    )
    assert reward.numpy()[0] == pytest.approx(DT * -2.0 * 0.25)
    assert weighted.numpy()[0, COL["undesired_contacts"]] == 0.0


@wp.kernel
def _eval_funcs(out: wp.array(dtype=float)):
    v = wp.vec3(0.5, 0.2, 0.0)
    cmd = wp.vec3(1.0, 0.0, 0.0)
    out[0] = R.track_lin_vel_xy_exp(v, cmd, 0.5)
    # Spot's gate: ||cmd|| > 0 (yaw rate alone counts) or ||v_xy|| > 0.5
    out[1] = wp.where(R.spot_is_moving(wp.vec3(0.0, 0.0, 0.2), wp.vec3(0.0), 0.0, 0.5), 1.0, 0.0)
    out[2] = wp.where(R.spot_is_moving(wp.vec3(0.0), wp.vec3(0.4, 0.4, 0.0), 0.0, 0.5), 1.0, 0.0)
    out[3] = wp.where(R.spot_is_moving(wp.vec3(0.0), wp.vec3(0.3, 0.3, 0.0), 0.0, 0.5), 1.0, 0.0)
    # perfect trot timing: FL+RR 0.2 s in stance, FR+RL 0.2 s in swing
    air = wp.vec4(0.0, 0.2, 0.2, 0.0)
    contact = wp.vec4(0.2, 0.0, 0.0, 0.2)
    out[4] = R.gait_reward(air, contact, cmd, v, 0.1, 0.2, 0.0, 0.5)
    out[5] = R.unbiased_variance4(wp.vec4(1.0, 2.0, 3.0, 4.0))
    out[6] = R.feet_air_time(wp.vec4(0.0, 1.0, 0.0, 0.0), wp.vec4(0.9, 0.8, 0.7, 0.6), wp.vec3(0.0, 0.2, 0.0), 0.5, 0.1)


def test_wp_funcs_in_tiny_kernel():
    out = wp.zeros(7, dtype=float, device=DEVICE)
    wp.launch(_eval_funcs, dim=1, outputs=[out], device=DEVICE)
    got = out.numpy()
    assert got[0] == pytest.approx(math.exp(-(0.25 + 0.04) / 0.25), rel=1e-6)
    assert got[1:4].tolist() == [1.0, 1.0, 0.0]  # ||(0.4, 0.4)|| = 0.566 > 0.5; ||(0.3, 0.3)|| = 0.424
    assert got[4] == pytest.approx(1.0)
    assert got[5] == pytest.approx(5.0 / 3.0)  # sum of squared deviations 5, / (4 - 1)
    assert got[6] == pytest.approx(0.8 - 0.5)


# --- the configuration tables -----------------------------------------------------------------

PAPER_STANDARD = {  # tab:reward_weights, rows in STANDARD_TERMS order
    #            lin   ang   air   lin_z ang_xy flat  torque   acc      rate   contacts
    "anymal_d": (1.0, 0.5, 0.5, -2.0, -0.05, -5.0, -2.5e-5, -2.5e-7, -0.01, -1.0),
    "anymal_c": (1.0, 0.5, 0.5, -2.0, -0.05, -5.0, -2.5e-5, -2.5e-7, -0.01, -1.0),
    "anymal_b": (1.0, 0.5, 0.5, -2.0, -0.05, -5.0, -2.5e-5, -2.5e-7, -0.01, -1.0),
    "a1": (1.5, 0.75, 0.25, -2.0, -0.05, -2.5, -2.0e-4, -2.5e-7, -0.01, 0.0),
    "go1": (1.5, 0.75, 0.25, -2.0, -0.05, -2.5, -2.0e-4, -2.5e-7, -0.01, 0.0),
    "go2": (1.5, 0.75, 0.25, -2.0, -0.05, -2.5, -2.0e-4, -2.5e-7, -0.01, 0.0),
    "b2": (1.0, 0.75, 0.5, -2.0, -0.05, -5.0, -2.0e-5, -2.5e-7, -0.01, 0.0),
}
PAPER_SPOT = {  # tab:spot_weights
    "gait": 10.0, "base_linear_velocity": 5.0, "base_angular_velocity": 5.0, "air_time": 5.0,
    "foot_clearance": 0.5, "joint_pos": -0.7, "joint_vel": -0.01, "undesired_contacts": -1.0,
    "base_motion": -2.0, "base_orientation": -3.0, "action_smoothness": -1.0, "air_time_variance": -1.0,
    "foot_slip": -0.5, "joint_acc": -1.0e-4, "joint_torques": -5.0e-4,
}  # fmt: skip


def test_weight_matrix_is_the_paper_table():
    robots = tuple(PAPER_STANDARD) + ("spot",)
    matrix = cfg.reward_weight_matrix(robots)
    assert matrix.shape == (8, R.NUM_TERMS) and matrix.dtype == np.float32
    for row, robot in enumerate(robots[:-1]):
        expected = np.zeros(R.NUM_TERMS, dtype=np.float32)
        expected[: len(R.STANDARD_TERMS)] = PAPER_STANDARD[robot]
        np.testing.assert_array_equal(matrix[row], expected, err_msg=robot)
    expected = np.zeros(R.NUM_TERMS, dtype=np.float32)
    for name, weight in PAPER_SPOT.items():
        expected[COL[name]] = weight
    np.testing.assert_array_equal(matrix[-1], expected)


def test_families_and_the_rule_for_a_robot_outside_the_registry():
    from qwm_newton.errors import QwmInputError
    from qwm_newton.robots.profiles import PROFILES, derived_profile

    assert [cfg.reward_family(r) for r in PAPER_STANDARD] == [cfg.FAMILY_STANDARD] * 7
    assert cfg.reward_family("spot") == cfg.FAMILY_SPOT
    # a user's robot: the small-robot set below 20 kg, ANYmal's above, by its profile
    light, heavy = derived_profile("some_new_dog", 9.0), derived_profile("some_big_dog", 45.0)
    assert cfg.reward_family(light) == cfg.reward_family(heavy) == cfg.FAMILY_STANDARD
    np.testing.assert_array_equal(cfg.reward_weight_matrix([light, heavy]), cfg.reward_weight_matrix(["go1", "anymal_d"]))
    with pytest.raises(QwmInputError, match="needs its total mass"):
        cfg.reward_weights("some_new_dog")  # no mass, no class
    assert cfg.reward_families(["go2", "spot"]).tolist() == [0, 1]
    assert set(PROFILES) == set(ROBOT_IDS) and {p.reward_weights for p in PROFILES.values()} == set(cfg.WEIGHT_SETS)


def test_names_and_params_are_consistent():
    assert len(set(R.TERM_NAMES)) == R.NUM_TERMS
    assert [f.name for f in dataclasses.fields(cfg.StandardRewardWeights)] == list(R.STANDARD_TERMS)
    assert {f.name for f in dataclasses.fields(cfg.SpotRewardWeights)} == set(R.SPOT_TERMS)
    param_fields = [f.name for f in dataclasses.fields(cfg.StandardRewardParams)] + [
        f.name for f in dataclasses.fields(cfg.SpotRewardParams)
    ]
    assert param_fields == list(R.RewardParams.vars)
    params = cfg.reward_params()
    assert params.lin_vel_std == pytest.approx(math.sqrt(0.25))
    assert (params.gait_std, params.gait_max_err, params.mode_time) == pytest.approx((0.1, 0.2, 0.3))


def test_reward_overrides_change_one_set_and_refuse_bad_text():
    from qwm_newton.errors import QwmInputError

    overrides = cfg.parse_reward_overrides(["anymal_flat.feet_air_time=0", " anymal_flat.dof_torques_l2 = -5e-6"])
    assert [str(o) for o in overrides] == ["anymal_flat.feet_air_time=0.0", "anymal_flat.dof_torques_l2=-5e-06"]
    robots = ("anymal_b", "anymal_c", "anymal_d", "go1", "b2", "spot")
    paper, changed = cfg.reward_weight_matrix(robots), cfg.reward_weight_matrix(robots, overrides)
    air, torques = COL["feet_air_time"], COL["dof_torques_l2"]
    assert paper[0, air] == 0.5 and paper[0, torques] == pytest.approx(-2.5e-5)
    np.testing.assert_array_equal(changed[:3, air], 0.0)  # every robot of the set, and only its two columns
    np.testing.assert_allclose(changed[:3, torques], -5e-6)
    rest = np.ones(R.NUM_TERMS, bool)
    rest[[air, torques]] = False
    np.testing.assert_array_equal(changed[:3][:, rest], paper[:3][:, rest])
    np.testing.assert_array_equal(changed[3:], paper[3:])  # Go1, B2 (its own set, also ANYmal's 0.5 air time) and Spot
    assert cfg.reward_weights("anymal_c", overrides).feet_air_time == 0.0 and cfg.ANYMAL_FLAT.feet_air_time == 0.5
    # the text round-trips exactly, so a checkpoint's record parses back to the same override
    assert cfg.parse_reward_overrides([str(o) for o in overrides]) == overrides
    assert cfg.RewardOverride.parse(str(cfg.RewardOverride("b2_flat", "feet_air_time", 0.1234567891))).weight == 0.1234567891
    for text, message in (
        ("anymal_flat.feet_air_time", "SET.TERM=WEIGHT"),
        ("feet_air_time=0", "SET.TERM=WEIGHT"),
        ("anymal_c.feet_air_time=0", "unknown reward weight set 'anymal_c'"),
        ("spot_flat.feet_air_time=0", "has no term 'feet_air_time'"),
        ("anymal_flat.feet_air_time=lots", "must be a number"),
        ("anymal_flat.feet_air_time=nan", "finite number"),
    ):
        with pytest.raises(QwmInputError, match=message):
            cfg.parse_reward_overrides([text])
    with pytest.raises(QwmInputError, match="more than once"):
        cfg.parse_reward_overrides(["b2_flat.feet_air_time=0", "b2_flat.feet_air_time=1"])
