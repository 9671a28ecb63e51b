"""Each robot stands: from its default pose with zero actions, the base holds its touchdown height.

A wrong mass, gain, joint frame or armature shows here as a sag, a tilt or a fall.
"""

import numpy as np
import pytest

from qwm_newton.robots.cohort import ROBOT_IDS

STEPS = 100  # 2 s of control at 50 Hz
SETTLE = 25  # the first 0.5 s: Isaac Lab's spawn heights sit up to 7.5 cm above touchdown


def _stand(robots=ROBOT_IDS, **scene):
    import torch

    from qwm_newton.sim.env import EnvConfig, HeteroLocomotionEnv
    from qwm_newton.sim.scene import SceneConfig

    n = len(robots)
    env = HeteroLocomotionEnv(
        EnvConfig(
            robots=tuple(robots),
            num_envs=n,
            randomize=False,
            observation_noise=False,
            robot_assignment=tuple(range(n)),
            scene=SceneConfig(**scene),
        )
    )
    heights, tilt, done = [], [], np.zeros(n, dtype=bool)
    for _ in range(STEPS):
        obs, _, dones, _ = env.step(torch.zeros(n, 12))
        done |= dones.numpy().astype(bool)
        heights.append(env.scene.state_0.body_q.numpy().reshape(n, -1, 7)[:, 0, 2].copy())
        tilt.append(np.linalg.norm(obs["critic"][:, 6:8].numpy(), axis=1))
    touchdown = np.array([r.touchdown_height for r in env.scene.robots])
    return np.array(heights), np.array(tilt), done, touchdown


@pytest.fixture(scope="module")
def stance():
    return _stand()


@pytest.mark.parametrize("index, robot_id", list(enumerate(ROBOT_IDS)))
def test_robot_holds_its_stance_for_two_seconds(stance, index, robot_id):
    heights, tilt, done, touchdown = stance
    assert not done[index], f"{robot_id} terminated"
    held = heights[SETTLE:, index]
    assert held.min() > touchdown[index] - 0.03, f"{robot_id} sank to {held.min():.3f} m (touchdown {touchdown[index]:.3f})"
    assert held.max() < touchdown[index] + 0.01
    assert tilt[:, index].max() < 0.1  # projected gravity's horizontal part: under ~6 degrees of tilt
    assert np.ptp(heights[-10:, index]) < 0.003  # at rest, not bouncing


def test_stage_gains_alone_do_not_hold_the_anymals():
    """Why the scene scales gains: with the public PD configs as they are the ANYmals sink > 10 cm."""
    heights, _, _, touchdown = _stand(stance_gains=False)
    sag = touchdown - heights[-1]
    for robot_id in ("anymal_c", "anymal_d", "spot"):
        assert sag[ROBOT_IDS.index(robot_id)] > 0.10, robot_id


def test_armature_and_gains_reach_the_model():
    """Stage armature (Unitree MJCFs 0.01, B2 0.1) or the default where none, floored at kd dt; gains x k, x sqrt(k)."""
    from qwm_newton.robots.cohort import stage_path
    from qwm_newton.robots.profiles import PROFILES
    from qwm_newton.sim.scene import HeteroScene, SceneConfig, load_robot

    robots = [load_robot(stage_path(r)) for r in ("go1", "b2", "anymal_b")]
    assert np.isnan(robots[2].armature).all()  # the ANYmal URDF gives none
    scene = HeteroScene(robots, SceneConfig(num_envs=3, robot_assignment=(0, 1, 2), default_armature=0.02))
    arm = scene.model.joint_armature.numpy().reshape(3, 18)[:, 6:]
    kd_b = 5.0 * np.sqrt(PROFILES["anymal_b"].stance_gain_scale)  # 10 N m s/rad: floor 10 x 0.005 = 0.05 > 0.02
    np.testing.assert_allclose(arm, [[0.01] * 12, [0.1] * 12, [kd_b * 0.005] * 12], rtol=1e-6)
    plain = HeteroScene(robots, SceneConfig(num_envs=3, robot_assignment=(0, 1, 2), default_armature=0.02, stance_gains=False))
    np.testing.assert_allclose(plain.model.joint_armature.numpy().reshape(3, 18)[2, 6:], 0.025, rtol=1e-6)  # kd 5
    assert scene.stiffness_np[0, 0] == pytest.approx(20.0 * PROFILES["go1"].stance_gain_scale)
    assert scene.damping_np[2, 0] == pytest.approx(5.0 * np.sqrt(PROFILES["anymal_b"].stance_gain_scale))


def test_stance_gains_keep_the_torque_per_unit_action():
    """kp_sim * scale_sim equals the source config's kp * scale for every robot; off: both unchanged."""
    from qwm_newton.robots.cohort import stage_path
    from qwm_newton.robots.profiles import PROFILES
    from qwm_newton.sim.scene import HeteroScene, SceneConfig, load_robot

    robots = [load_robot(stage_path(r)) for r in ("anymal_c", "go1", "spot")]
    stance = HeteroScene(robots, SceneConfig(num_envs=3, robot_assignment=(0, 1, 2), contact_sensing="geometry"))
    plain = HeteroScene(robots, SceneConfig(num_envs=3, robot_assignment=(0, 1, 2), contact_sensing="geometry", stance_gains=False))
    for i, robot in enumerate(robots):
        source = robot.stiffness * PROFILES[robot.robot_id].action_scale  # e.g. ANYmal-C 40 N m/rad * 0.5 rad = 20 N m
        np.testing.assert_allclose(stance.stiffness_np[i] * stance.action_scale_np[i], source, rtol=1e-6)
        np.testing.assert_allclose(plain.stiffness_np[i] * plain.action_scale_np[i], source, rtol=1e-6)
        assert stance.action_scale_np[i] == pytest.approx(
            PROFILES[robot.robot_id].action_scale / PROFILES[robot.robot_id].stance_gain_scale
        )
    np.testing.assert_allclose(stance.action_scale.numpy(), stance.action_scale_np, rtol=1e-6)
    assert stance.stiffness_np[0, 0] * stance.action_scale_np[0] == pytest.approx(20.0)


def test_a_leg_in_the_air_settles_on_its_target_without_chatter():
    """Gravity off, robot clear of the ground, knee target +0.3 rad: the knee gets there and rests.

    Fails when the explicit PD's damping is unstable for a light link (kd dt / I > 1: the velocity
    flips sign every physics step), as ANYmal-B's calf did without the armature floor.
    """
    from qwm_newton.robots.cohort import stage_path
    from qwm_newton.sim.scene import HeteroScene, SceneConfig, load_robot

    n = len(ROBOT_IDS)
    scene = HeteroScene(
        [load_robot(stage_path(r)) for r in ROBOT_IDS],
        SceneConfig(num_envs=n, robot_assignment=tuple(range(n)), decimation=1, contact_sensing="geometry"),
    )
    scene.model.set_gravity((0.0, 0.0, 0.0))
    q = scene.state_0.joint_q.numpy()
    q_start, qd_start = scene.q_start.numpy(), scene.qd_start.numpy()
    q[q_start + 2] += 2.0  # base 2 m up
    scene.state_0.joint_q.assign(q)
    target = scene.default_pos.numpy()[scene.robot_index.numpy()].copy()
    target[:, 2] += 0.3  # front-left knee
    scene.target.assign(target.astype(np.float32))
    knee_qd = []
    for _ in range(100):  # 0.5 s of physics
        scene.step()
        knee_qd.append(scene.state_0.joint_qd.numpy()[qd_start + 8])
    knee_q = scene.state_0.joint_q.numpy()[q_start + 9]
    knee_qd = np.array(knee_qd)
    for e, robot_id in enumerate(ROBOT_IDS):
        assert abs(knee_q[e] - target[e, 2]) < 0.01, robot_id
        assert np.abs(knee_qd[-40:, e]).max() < 0.05, robot_id  # at rest over the last 0.2 s


def test_a_users_quadruped_stands_on_its_derived_pose(toy_urdf, tmp_path):
    """The toy quadruped's URDF gives no standing pose: author-usd derives one (each foot under its hip at 0.7
    of the leg's reach) and, with its own gains (40 N m/rad, no stance factor outside the registry), it holds
    its touchdown height within 3 cm for 2 s with zero actions."""
    from qwm_newton.robots.authoring import STANCE_REACH_FRACTION, ActuatorOverrides, author_stage

    robot = author_stage(toy_urdf(), tmp_path / "toy.usda", overrides=ActuatorOverrides(stiffness=40.0, damping=1.0))
    assert any("derived so that each foot stands under its hip" in note for note in robot.notes)
    # 0.2 m thigh and calf: the foot 0.28 m below the hip, 0.3 m with the hip and foot offsets of the toy
    assert robot.touchdown_base_height == pytest.approx(STANCE_REACH_FRACTION * 0.4 + 0.02, abs=0.01)
    heights, tilt, done, touchdown = _stand(robots=(str(tmp_path / "toy.usda"),))
    assert not done[0]
    held = heights[SETTLE:, 0]
    assert held.min() > touchdown[0] - 0.03 and held.max() < touchdown[0] + 0.01
    assert tilt[:, 0].max() < 0.1
