"""The heterogeneous scene and the velocity-tracking environment on Warp's CPU device."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from qwm_newton.robots.cohort import ROBOT_IDS, SMALL_ROBOTS
from qwm_newton.sim.env import EnvConfig, HeteroLocomotionEnv, observation_noise_vector
from qwm_newton.sim.kernels.rewards import TERM_NAMES
from qwm_newton.sim.reward_config import reward_weight_matrix
from qwm_newton.sim.scene import assign_robots


@pytest.fixture(scope="module")
def env():
    return HeteroLocomotionEnv(EnvConfig(num_envs=16, seed=3))


def test_assignment_is_balanced_and_seeded():
    a = assign_robots(20, 8, seed=1)
    counts = np.bincount(a, minlength=8)
    assert counts.max() - counts.min() <= 1 and counts.sum() == 20
    assert np.array_equal(a, assign_robots(20, 8, seed=1))
    assert not np.array_equal(a, assign_robots(20, 8, seed=2))


def test_each_world_carries_its_stage_mass_plus_randomised_base_mass(env, actuator_facts):
    masses = env.scene.world_masses()
    for e in range(env.num_envs):
        rid = env.robot_ids[env.scene.robot_index_np[e]]
        expected = actuator_facts[rid]["total_mass_kg"]["value"] + env.added_base_mass[e]
        assert masses[e] == pytest.approx(expected, abs=1e-3), rid


def test_randomisation_ranges_hold(env):
    for e in range(env.num_envs):
        rid = env.robot_ids[env.scene.robot_index_np[e]]
        lo, hi = (-1.0, 3.0) if rid in SMALL_ROBOTS else (-5.0, 5.0)
        assert lo <= env.added_base_mass[e] <= hi
    shift = np.abs(env.base_com_shift)
    assert np.all(shift <= np.array([0.05, 0.05, 0.01]) + 1e-7)
    assert shift[:, 0].max() > 0.0  # randomisation is on


def test_mu_per_env_is_the_robot_row(env):
    for e in range(env.num_envs):
        r = env.scene.robot_index_np[e]
        np.testing.assert_allclose(env.mu[e].numpy(), env.mu_by_robot[r])
    # normalised over this cohort: every feature spans [-1, 1] except the binary knee flag maps to +-1
    assert env.mu.min() >= -1.0 - 1e-6 and env.mu.max() <= 1.0 + 1e-6


def test_observation_layout_and_commands(env):
    obs = env.get_observations()
    assert obs["policy"].shape == (env.num_envs, 48)
    clean = obs["critic"]
    cmd = clean[:, 9:12]
    assert torch.all(cmd.abs() <= 1.0)
    # projected gravity of an upright robot at reset points down; joint offsets start near default
    assert torch.all(clean[:, 8] < -0.99)
    noise = torch.as_tensor(observation_noise_vector())
    assert torch.all((obs["policy"] - clean).abs() <= noise + 1e-6)


def test_reward_weights_follow_robot_index(env):
    weights = reward_weight_matrix(env.robot_ids)
    _, reward, _, _ = env.step(torch.zeros(env.num_envs, 12))
    weighted = env.terms_t
    for e in range(env.num_envs):
        r = env.scene.robot_index_np[e]
        off = weights[r] == 0
        assert torch.all(weighted[e][torch.as_tensor(off)] == 0), env.robot_ids[r]
        assert float(weighted[e].sum()) == pytest.approx(float(reward[e]), abs=1e-5)
    assert len(TERM_NAMES) == weights.shape[1]


def test_random_actions_give_finite_observations_and_time_outs_are_separate():
    env = HeteroLocomotionEnv(EnvConfig(num_envs=8, seed=0, episode_length_s=1.0))
    gen = torch.Generator().manual_seed(0)
    saw_time_out = False
    for _ in range(120):
        obs, reward, dones, extras = env.step(torch.rand(8, 12, generator=gen) * 2 - 1)
        assert torch.isfinite(obs["policy"]).all() and torch.isfinite(reward).all()
        assert not (extras["time_outs"] & extras["terminated"]).any()
        assert torch.equal(dones, extras["time_outs"] | extras["terminated"])
        saw_time_out |= bool(extras["time_outs"].any())
        if dones.any():
            assert torch.all(env.is_first[dones])
            assert torch.all(env.episode_length_buf[dones] == 0)
    assert saw_time_out  # 1 s episodes time out at 50 steps


def test_same_seed_same_trajectory():
    def rollout(seed):
        env = HeteroLocomotionEnv(EnvConfig(num_envs=8, seed=seed))
        gen = torch.Generator().manual_seed(5)
        out = []
        for _ in range(15):
            obs, reward, _, _ = env.step(torch.rand(8, 12, generator=gen) - 0.5)
            out.append(torch.cat([obs["policy"], reward[:, None]], dim=1))
        return torch.stack(out)

    a, b = rollout(11), rollout(11)
    assert torch.equal(a, b)
    assert not torch.equal(a, rollout(12))


def test_effort_scale_zero_removes_all_torque():
    env = HeteroLocomotionEnv(EnvConfig(num_envs=8, seed=0, randomize=False))
    env.effort_scale[:] = 0.0
    env.step(torch.ones(8, 12))
    assert float(env.privileged_state()["joint_torque"].abs().max()) == 0.0
    env.effort_scale[:] = 1.0
    env.step(torch.ones(8, 12))
    assert float(env.privileged_state()["joint_torque"].abs().max()) > 1.0


def test_cohort_subset_and_holdout_robot_indices():
    env = HeteroLocomotionEnv(EnvConfig(robots=("go1", "spot"), num_envs=4, seed=0))
    assert env.robot_ids == ("go1", "spot")
    assert sorted(env.scene.robot_index_np.tolist()) == [0, 0, 1, 1]
    assert set(env.robot_ids) <= set(ROBOT_IDS)


def test_a_nan_world_is_reset_counted_and_never_leaks():
    env = HeteroLocomotionEnv(EnvConfig(num_envs=8, seed=0, randomize=False))
    env.step(torch.zeros(8, 12))
    q = env.wp.to_torch(env.scene.state_0.joint_q)
    q[env.scene.q_start.numpy()[2] + 9] = float("nan")  # a joint of env 2
    obs, reward, dones, extras = env.step(torch.zeros(8, 12))
    assert bool(dones[2]) and bool(extras["terminated"][2])
    assert env.nonfinite_resets == 1
    assert torch.isfinite(obs["policy"]).all() and torch.isfinite(reward).all()
    assert torch.isfinite(extras["final_observation"]).all()
    for _ in range(5):
        obs, reward, _, _ = env.step(torch.zeros(8, 12))
        assert torch.isfinite(obs["policy"]).all() and torch.isfinite(reward).all()


@pytest.mark.parametrize("sensing", ["force", "geometry"])
def test_standing_feet_carry_the_weight_and_are_in_contact(sensing):
    from qwm_newton.sim.scene import SceneConfig

    env = HeteroLocomotionEnv(
        EnvConfig(robots=("go1",), num_envs=2, seed=0, randomize=False, observation_noise=False, scene=SceneConfig(contact_sensing=sensing))
    )
    for _ in range(50):
        env.step(torch.zeros(2, 12))
    contact = env.privileged_state()["foot_contact"]
    assert torch.all(contact == 1)
    assert int(env.wp.to_torch(env.features.undesired_contact_count).sum()) == 0
    assert int(env.wp.to_torch(env.features.base_contact).sum()) == 0
    if sensing == "force":
        forces = env.wp.to_torch(env.scene.contact_force)  # trunk, 4 thighs, 4 calves, 4 feet
        weight = float(env.scene.world_masses()[0]) * 9.81
        feet = forces[:, 9:13].sum(dim=1)
        # the max over the control step's physics steps is at least the static share, and bounded
        assert torch.all(feet > 0.9 * weight) and torch.all(feet < 1.5 * weight)
        assert torch.all(forces[:, :9] == 0.0)


def test_each_sensed_collider_maps_to_its_contact_signal():
    """One collider touching at a time: the state kernel reads the column SENSED_COLLIDERS gives it."""
    from qwm_newton.robots import template as T
    from qwm_newton.sim.scene import SENSED_COLLIDERS

    env = HeteroLocomotionEnv(EnvConfig(robots=("go1",), num_envs=1, seed=0, randomize=False, observation_noise=False))
    env.step(torch.zeros(1, 12))
    forces = env.wp.to_torch(env.scene.contact_force)
    for column, (body, collider) in enumerate(SENSED_COLLIDERS):
        forces.zero_()
        forces[0, column] = 50.0
        env.compute_features()
        feet = env.wp.to_torch(env.features.foot_contact)[0].tolist()
        undesired = int(env.wp.to_torch(env.features.undesired_contact_count)[0])
        base = int(env.wp.to_torch(env.features.base_contact)[0])
        leg = next((i for i, name in enumerate(T.LEG_NAMES) if body.startswith(name)), None)
        if collider == T.FOOT_COLLIDER:
            assert feet == [int(i == leg) for i in range(4)] and undesired == 0 and base == 0, (body, collider)
        elif body == T.BASE_NAME:
            assert feet == [0, 0, 0, 0] and undesired == 0 and base == 1
        else:  # a thigh or a calf
            assert feet == [0, 0, 0, 0] and undesired == 1 and base == 0, (body, collider)
    forces[0] = 0.5  # below Isaac Lab's 1 N threshold: nothing touches
    env.compute_features()
    assert int(env.wp.to_torch(env.features.foot_contact).sum()) == 0 and int(env.wp.to_torch(env.features.undesired_contact_count)[0]) == 0


def test_foot_timers_advance_per_physics_step_with_force_sensing():
    env = HeteroLocomotionEnv(EnvConfig(robots=("go1",), num_envs=1, seed=0, randomize=False, observation_noise=False))
    for _ in range(30):  # settle: the spawn height is above touchdown
        env.step(torch.zeros(1, 12))
    contact_before = env.wp.to_torch(env.foot_timers.current_contact_time).clone()
    for _ in range(5):
        env.step(torch.zeros(1, 12))
    history = env.wp.to_torch(env.scene.foot_contact_history)
    assert history.shape == (4, 1, 4) and bool(history.all())
    # four 5 ms sensor updates per 20 ms control step while every foot stays down
    torch.testing.assert_close(env.wp.to_torch(env.foot_timers.current_contact_time) - contact_before, torch.full((1, 4), 0.1), atol=1e-4, rtol=0)
    assert int(env.wp.to_torch(env.foot_timers.first_contact).sum()) == 0


def test_the_env_is_an_rsl_rl_vec_env_with_its_contract(env):
    from rsl_rl.env import VecEnv

    assert isinstance(env, VecEnv)
    assert (env.num_actions, env.max_episode_length) == (12, 1000)
    assert env.episode_length_buf.shape == (env.num_envs,) and env.cfg is not None


def test_payload_inertia_is_the_two_point_masses_inertia_about_their_common_com():
    from qwm_newton.sim.env import payload_inertia

    rng = np.random.default_rng(0)
    trunk, payload = rng.uniform(5, 30, 4), rng.uniform(0.5, 6, 4)
    offset = rng.normal(0, 0.2, (4, 3))
    added = payload_inertia(trunk, payload, offset)
    for e in range(4):  # the trunk as a point at its COM (its own inertia is what the payload adds to)
        points = np.stack([np.zeros(3), offset[e]])
        masses = np.array([trunk[e], payload[e]])
        r = points - (masses[:, None] * points).sum(0) / masses.sum()
        direct = sum(m * (v @ v * np.eye(3) - np.outer(v, v)) for m, v in zip(masses, r, strict=True))
        np.testing.assert_allclose(added[e], direct, rtol=1e-5, atol=1e-8)
    assert np.allclose(payload_inertia(trunk, payload, np.zeros((4, 3))), 0.0)


def test_a_payload_changes_the_trunks_mass_com_and_inertia_together_and_is_undone(env):
    from qwm_newton.robots import template as T

    model, base = env.scene.model, np.arange(env.num_envs) * T.NUM_BODIES
    read = lambda name: getattr(model, name).numpy()[base].astype(np.float64)  # noqa: E731
    before = {name: read(name) for name in ("body_mass", "body_com", "body_inertia", "body_inv_inertia")}
    nominal = np.array([env.scene.robots[r].total_mass for r in env.scene.robot_index_np])
    offset = np.array([0.1, 0.0, 0.05])
    env.set_payload(0.2, offset)
    try:
        payload, trunk = 0.2 * nominal, before["body_mass"]
        np.testing.assert_allclose(read("body_mass") - trunk, payload, rtol=1e-5)
        np.testing.assert_allclose(read("body_com") - before["body_com"], (payload / (trunk + payload))[:, None] * offset, atol=1e-6)
        reduced = trunk * payload / (trunk + payload)
        expected = np.array([[0.05**2, 0, -0.1 * 0.05], [0, 0.1**2 + 0.05**2, 0], [-0.1 * 0.05, 0, 0.1**2]])
        np.testing.assert_allclose(read("body_inertia") - before["body_inertia"], reduced[:, None, None] * expected, atol=1e-5)
        np.testing.assert_allclose(read("body_inv_inertia") @ read("body_inertia"), np.broadcast_to(np.eye(3), (env.num_envs, 3, 3)), atol=1e-4)
        obs = env.step(torch.zeros(env.num_envs, 12))[0]
        assert torch.isfinite(obs["policy"]).all()
    finally:
        env.set_payload(0.0)
    for name, value in before.items():
        np.testing.assert_allclose(read(name), value, rtol=1e-6, atol=1e-7)


def test_set_commands_re_observes_with_the_step_s_own_noise():
    """Re-observing after a command change draws no fresh noise (the noise is a function of the seed, the env and the
    step count): only the command channels change, and setting the same command back gives the same observation."""
    from qwm_newton.sim.observation import obs_channels

    env = HeteroLocomotionEnv(EnvConfig(robots=("go1",), num_envs=2, seed=5, observation_noise=True))
    env.step(torch.zeros(2, env.num_actions))
    before = env.get_observations()["policy"].clone()
    lo, hi = obs_channels("command")  # unscaled and noiseless: vx, vy, wz
    command = before[:, lo:hi].clone()
    env.set_commands(np.array([[0.5, 0.0, 0.0], [0.0, -0.3, 0.2]], np.float32))
    after = env.get_observations()["policy"]
    assert torch.equal(torch.cat([after[:, :lo], after[:, hi:]], 1), torch.cat([before[:, :lo], before[:, hi:]], 1))
    assert torch.allclose(after[:, lo:hi], torch.tensor([[0.5, 0.0, 0.0], [0.0, -0.3, 0.2]]))
    assert float((before[:, :lo] - env.get_observations()["critic"][:, :lo]).abs().max()) > 0.0  # the noise is there
    env.set_commands(command.numpy())  # the command the env had drawn, back
    assert torch.equal(env.get_observations()["policy"], before)


def test_reward_overrides_reweight_the_env_s_terms_for_their_set_only():
    from qwm_newton.sim.reward_config import parse_reward_overrides

    def stand(overrides):
        env = HeteroLocomotionEnv(EnvConfig(robots=("anymal_c", "go1"), num_envs=4, seed=1, reward_overrides=overrides))
        for _ in range(5):
            _, reward, _, extras = env.step(torch.zeros(env.num_envs, 12))
        return env, reward, env.terms_t.clone(), extras["tracking_fraction"]

    paper_env, paper_reward, paper_terms, paper_fraction = stand(())
    # ANYmal-C's linear tracking weight doubled, its torque penalty off; Go1's weights (another set) unchanged
    env, reward, terms, fraction = stand(parse_reward_overrides(["anymal_flat.dof_torques_l2=0", "anymal_flat.track_lin_vel_xy_exp=2"]))
    torques, lin = TERM_NAMES.index("dof_torques_l2"), TERM_NAMES.index("track_lin_vel_xy_exp")
    anymal = env.robot_index.cpu().numpy() == env.robot_ids.index("anymal_c")
    assert (paper_terms[anymal, torques] < 0).all() and (terms[anymal, torques] == 0).all()  # standing ANYmal-C pays for torque
    torch.testing.assert_close(terms[anymal, lin], 2 * paper_terms[anymal, lin])
    torch.testing.assert_close(reward[anymal], paper_reward[anymal] - paper_terms[anymal, torques] + paper_terms[anymal, lin])
    torch.testing.assert_close(terms[~anymal], paper_terms[~anymal])
    torch.testing.assert_close(fraction, paper_fraction)  # the kernel's share of its maximum does not depend on the weight
    assert env.reward_weights[env.robot_ids.index("anymal_c"), lin] == 2.0
