"""bench/gait_statistics.py and bench/trot_prior.py on the committed Go1 walker and small checkpoints (CPU)."""

from __future__ import annotations

from pathlib import Path

import pytest

WALKER = Path(__file__).resolve().parents[1] / "fixtures" / "ppo_go1_walker.safetensors"


def test_the_walker_trots_at_a_few_hertz(load_bench):
    stats = load_bench("gait_statistics").gait_statistics(str(WALKER), "go1", 4, 200, 60, 0, "cpu")
    assert stats["falls"] == 0
    assert 3.0 <= stats["peak_hz"]["knee"] <= 6.5  # a stride of a few hertz, not the 50 Hz control rate
    knee = stats["correlation_with_FL"]["knee"]
    assert knee["FL"] == pytest.approx(1.0)
    assert knee["RR"] > 0.2 and knee["FR"] < -0.2 and knee["RL"] < -0.2  # the diagonal pair together
    assert all(0.3 < s < 3.0 for s in stats["action_std"].values())


def test_the_trot_prior_alone_walks_go1_both_ways(load_bench):
    """bench/trot_prior.py: open-loop TrotNoise at amplitude 2.5 moves Go1 forward on the forward trots and backward
    on the backward ones, without a fall (what makes --collect-trot worth having)."""
    stats = load_bench("trot_prior").trot_prior("go1", 2.5, (2.0, 4.0), 12, 200, 50, 0, "cpu")
    assert stats["falls"] == 0
    assert stats["forward_trots_vx"] > 0.1 and stats["backward_trots_vx"] < -0.1
    assert stats["speed_xy"] > 0.15


def test_the_straight_trot_tracks_the_linear_command_and_loses_to_standing_on_yaw(load_bench):
    """bench/trot_prior.py --commands --straight: at a 0.5 m/s command Go1's open-loop trot earns more of the
    linear-velocity term than standing does, and less of the yaw term (it wobbles): the case for a generator
    inside the policy (gait.kind=trot), whose residual can steer it."""
    row = load_bench("trot_prior").trot_reward_vs_standing("go1", 2.5, 0.5, 4, 0, steps=150, settle=50, straight=True)
    trot, stand = row["trot"]["terms"], row["zero_actions"]["terms"]
    assert trot["track_lin_vel_xy_exp"] > 1.5 * stand["track_lin_vel_xy_exp"]
    assert trot["track_ang_vel_z_exp"] < 0.8 * stand["track_ang_vel_z_exp"]
    assert row["trot"]["rest_per_step"] < row["zero_actions"]["rest_per_step"] < 0.0  # the trot pays more penalties


def test_trot_prior_steps_and_settle_reach_every_mode_and_default_to_its_own_window(load_bench):
    """--steps / --settle are passed to the mode that runs (--commands ignored them before); left out, each mode keeps
    the window its records were taken with (300 / 100 for --commands, 250 / 80 with --generator, 250 / 50 alone)."""
    import argparse

    bench = load_bench("trot_prior")
    unset = argparse.Namespace(steps=None, settle=None)
    assert bench.run_window(bench.trot_reward_vs_standing, unset) == {"steps": 300, "settle": 100}
    assert bench.run_window(bench.generator_reward, unset) == {"steps": 250, "settle": 80}
    assert bench.run_window(bench.trot_prior, unset) == {"steps": 250, "settle": 50}
    given = argparse.Namespace(steps=120, settle=None)
    assert bench.run_window(bench.trot_reward_vs_standing, given) == {"steps": 120, "settle": 100}


@pytest.mark.parametrize("bench", ["trot_prior", "gait_statistics"])
def test_a_policy_plan_sees_mu_normalised_as_its_training_cohort_did(load_bench, qwm_ckpt, monkeypatch, bench):
    """bench/trot_prior.py --commands --policy and bench/gait_statistics.py: the policy's robot gets the mu its training
    cohort's normaliser gives, as in qwm eval; with the single robot's own normaliser a PME-PPO checkpoint's Go1 stood
    where qwm eval walked it."""
    import qwm_newton.sim.env as env_module
    from qwm_newton.learning.checkpoint import load_checkpoint

    built = []

    class Recording(env_module.HeteroLocomotionEnv):
        def __init__(self, cfg, mu_normalizer=None):
            super().__init__(cfg, mu_normalizer=mu_normalizer)
            built.append(self)

    monkeypatch.setattr(env_module, "HeteroLocomotionEnv", Recording)
    if bench == "trot_prior":
        load_bench(bench).trot_reward_vs_standing("go1", 2.5, 0.5, 2, 0, steps=2, settle=0, policy=str(qwm_ckpt))
        assert len(built) == 3  # trot, zero actions, the policy
    else:
        load_bench(bench).gait_statistics(str(qwm_ckpt), "go1", 2, 4, 0, 0, "cpu")
        assert len(built) == 1
    trained = load_checkpoint(qwm_ckpt).mu_normalizer  # go1 and spot's
    assert all(env.mu_normalizer.to_dict() == trained for env in built)
    alone = env_module.EnvConfig(robots=("go1",), num_envs=2, seed=0, device="cpu")
    assert Recording(alone).mu_normalizer.to_dict() != trained  # what the plans saw before: go1's own, a different mu


def test_the_model_s_rating_of_the_generator_s_trot_is_the_sum_of_its_terms(load_bench, qwm_ckpt):
    """bench/trot_prior.py --checkpoint --generator: the rating of each roll splits into the decoded tracking terms and
    the reward head's prediction, which add up to it (no disagreement charge); the simulator's tracking terms of the
    recorded trot lie within their weights."""
    from qwm_newton.sim.reward_config import reward_weights

    row = load_bench("trot_prior").model_trot_velocity(str(qwm_ckpt), "go1", 2.5, (1.5, 4.5), 4, 8, 6, 0, generator=(4.0, 1.0, 2.5, 1.3))
    for plan in ("trot", "zero_actions"):
        parts = row["model_rating_terms"][plan]
        assert parts["linear"] + parts["yaw"] + parts["head"] == pytest.approx(row["model_rating"][plan], rel=1e-4, abs=1e-6)
        assert 0.0 <= parts["cont"] <= 1.0
    weights, dt = reward_weights("go1"), 0.02
    simulator = row["simulator_plan"]
    scale = row["scale"]
    assert 0.0 < simulator["linear"] <= weights.track_lin_vel_xy_exp * dt * scale + 1e-6
    assert 0.0 < simulator["yaw"] <= weights.track_ang_vel_z_exp * dt * scale + 1e-6
    assert simulator["terminated"] == 0.0
    # the simulator's zero-action twin starts the roll from the recorded state, and then stops trotting: it pays
    # less in penalties than the trot over the same steps
    zero = row["simulator_zero_actions"]
    assert zero["start_offset"] == 0.0
    assert zero["penalties"] > simulator["penalties"]
    assert 0.0 < zero["linear"] <= weights.track_lin_vel_xy_exp * dt * scale + 1e-6
