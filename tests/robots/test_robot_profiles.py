"""The robot registry: the cohort's profiles, the rule for a robot outside the table, and every reader of it."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import TOY_GAINS
from qwm_cli import invoke_qwm

from qwm_newton.errors import QwmInputError
from qwm_newton.robots.cohort import ROBOT_IDS, SMALL_ROBOTS
from qwm_newton.robots.profiles import PROFILES, SCALED_RESET, SMALL_MASS_LIMIT, derived_profile, robot_profile


def test_the_cohort_is_the_registry_and_its_source_facts():
    assert ROBOT_IDS == ("anymal_b", "anymal_c", "anymal_d", "a1", "go1", "go2", "b2", "spot")
    assert SMALL_ROBOTS == {"a1", "go1", "go2"}
    # the source configs' action scales (Isaac Lab's ANYmal 0.5, Unitree 0.25, Spot 0.2; robot_lab's B2 0.25)
    assert {r: p.action_scale for r, p in PROFILES.items()} == {
        "anymal_b": 0.5, "anymal_c": 0.5, "anymal_d": 0.5, "a1": 0.25, "go1": 0.25, "go2": 0.25, "b2": 0.25, "spot": 0.2}
    assert {r: p.stance_gain_scale for r, p in PROFILES.items()} == {
        "anymal_b": 4.0, "anymal_c": 8.0, "anymal_d": 8.0, "a1": 4.0, "go1": 4.0, "go2": 4.0, "b2": 4.0, "spot": 8.0}
    assert PROFILES["anymal_c"].reset.joint_scale == (0.8, 1.2) and PROFILES["b2"].reset == SCALED_RESET
    assert PROFILES["spot"].reset.joint_offset == 0.05 and not PROFILES["go1"].reset.base_velocity


def test_a_robot_outside_the_table_gets_its_class_from_its_mass_and_keeps_its_stage_gains():
    light, heavy = derived_profile("my_dog", SMALL_MASS_LIMIT - 1.0), derived_profile("my_big_dog", SMALL_MASS_LIMIT + 1.0)
    assert (light.size_class, heavy.size_class) == ("small", "large")
    assert light.stance_gain_scale == heavy.stance_gain_scale == 1.0 and light.action_scale == heavy.action_scale == 0.25
    assert (light.reward_weights, heavy.reward_weights) == ("unitree_small_flat", "anymal_flat")
    assert light.reset == PROFILES["go1"].reset and heavy.reset == PROFILES["anymal_d"].reset
    assert robot_profile("go1", total_mass=99.0) is PROFILES["go1"]  # the table wins over the mass
    with pytest.raises(QwmInputError, match="needs its total mass"):
        robot_profile("my_dog")


def test_the_ppo_baselines_read_the_profiles():
    from qwm_newton.learning.ppo import isaaclab_flat_config

    assert isaaclab_flat_config().entropy_coef == 0.005  # the mixed cohort: ANYmal's
    assert isaaclab_flat_config("go1").entropy_coef == isaaclab_flat_config("b2").entropy_coef == 0.01
    spot = isaaclab_flat_config("spot")
    assert (spot.actor_hidden_dims, spot.value_loss_coef, spot.entropy_coef) == ((512, 256, 128), 0.5, 0.0025)
    assert isaaclab_flat_config("my_dog", total_mass=9.0).entropy_coef == 0.01


def test_an_env_with_a_users_quadruped_reads_its_derived_profile(toy_urdf, tmp_path):
    """A quadruped authored here (9.2 kg): small, the small-robot reward weights, no stance factor."""
    from qwm_newton.sim.env import EnvConfig, HeteroLocomotionEnv
    from qwm_newton.sim.reward_config import reward_weight_matrix

    stage = tmp_path / "toy.usda"
    result = invoke_qwm(["author-usd", str(toy_urdf()), "-o", str(stage), *TOY_GAINS])
    assert result.exit_code == 0, result.output
    env = HeteroLocomotionEnv(EnvConfig(robots=("anymal_d", str(stage)), num_envs=2, device="cpu", randomize=False))
    toy = env.profiles[1]
    assert env.robot_ids[1] == toy.robot_id and toy.size_class == "small" and toy.stance_gain_scale == 1.0
    np.testing.assert_array_equal(env.reward_weights, reward_weight_matrix(["anymal_d", "go1"]))
    assert env.scene.action_scale_np[1] == pytest.approx(0.25)  # the default scale, no stance factor
    assert env.scene.stiffness_np[1, 0] == pytest.approx(20.0)  # the stage's own gain


def test_cohorts_take_stage_paths_and_qwm_trains_on_a_users_quadruped(toy_urdf, tmp_path):
    """``qwm train --cohort go1,toy.usda``: a user's robot trains beside a cohort robot and evaluates."""
    from qwm_newton.learning.checkpoint import latest_checkpoint, load_checkpoint
    from qwm_newton.robots.cohort import parse_cohort

    stage = tmp_path / "toy.usda"
    assert invoke_qwm(["author-usd", str(toy_urdf()), "-o", str(stage), *TOY_GAINS]).exit_code == 0
    assert parse_cohort(f"{stage},spot,go1", "spot") == ("go1", str(stage))  # ids in canonical order, then paths
    with pytest.raises(QwmInputError, match="stage file not found"):
        parse_cohort("go1,nothere.usda")
    out = tmp_path / "run"
    result = invoke_qwm(["train", "--cohort", f"go1,{stage}", "--preset", "debug", "--num-envs", "4",
                         "--steps", "40", "--device", "cpu", "--out", str(out)])
    assert result.exit_code == 0, result.output
    ckpt = load_checkpoint(latest_checkpoint(out))
    assert ckpt.cohort == ["go1", str(stage)]
    evaluated = invoke_qwm(["eval", str(latest_checkpoint(out)), "--num-envs", "2", "--steps", "5", "--json"])
    assert evaluated.exit_code == 0, evaluated.output
    assert "toy" in evaluated.output
    # the specialist of a user's robot: its PPO config from its stage's mass (small: the Unitree entropy)
    spec = tmp_path / "spec"
    result = invoke_qwm(["train", "--algo", "specialist", "--robot", str(stage), "--num-envs", "4",
                         "--steps", "96", "--device", "cpu", "--out", str(spec)])
    assert result.exit_code == 0, result.output
    ckpt = load_checkpoint(latest_checkpoint(spec))
    assert ckpt.cohort == [str(stage)] and ckpt.config["ppo"]["entropy_coef"] == 0.01
