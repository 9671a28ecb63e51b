"""``qwm study unmodeled-dynamics`` and the Analytical-mu predictor: CPU, the walking Go1 policy or the tiny QWM, a few
envs and steps."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from qwm_cli import invoke_qwm

from qwm_newton.eval.analytical_mu import AnalyticalMuPredictor
from qwm_newton.eval.evaluate import evaluation_env, load_policy
from qwm_newton.eval.studies.unmodeled_dynamics import (
    UnmodeledDynamicsConfig,
    apply_perturbation,
    conditions,
    report_horizons,
    unmodeled_dynamics,
)

WALKER = "tests/fixtures/ppo_go1_walker.safetensors"
"""A walking Go1 specialist (algo ``specialist``, cohort go1, no holdout)."""
LABEL = "specialist (ppo_go1_walker.safetensors)"


def _nominal_env(seed: int = 0, num_envs: int = 2):
    """A go1 env that is exactly nominal: no domain randomisation, no pushes, no observation noise."""
    policy, ckpt = load_policy(WALKER)
    env, _ = evaluation_env(ckpt, ("go1",), num_envs, seed, "cpu", randomize=False)
    assert not env.cfg.randomize and not env.cfg.observation_noise
    return policy, env


def _record(policy, env, steps: int, snapshot_at: int):
    """Observations (noiseless) and actions of ``steps`` steps, and the simulator state shown at step ``snapshot_at``."""
    obs, seen, actions, state = env.get_observations(), [], [], None
    with torch.inference_mode():
        for t in range(steps):
            if t == snapshot_at:
                state = env.simulator_state()
            action = policy(obs, env.is_first.clone())
            seen.append(obs["critic"].clone())
            actions.append(action.clone())
            obs, _, dones, _ = env.step(action)
            assert not dones.any()
    return torch.stack(seen, 1), torch.stack(actions, 1), state


@pytest.mark.parametrize("attenuation", [0.0, 0.2])
def test_the_analytical_predictor_replays_a_nominal_robot_bit_for_bit_and_not_an_attenuated_one(attenuation):
    policy, env = _nominal_env()
    apply_perturbation(env, attenuation, 0.0)
    obs, actions, state = _record(policy, env, 18, snapshot_at=9)
    predictor = AnalyticalMuPredictor(env)
    twin = predictor.twin
    # the twin is the nominal robot whatever the true env's perturbation: full torque, the stage masses
    assert torch.equal(twin.effort_scale, torch.ones(2)) and not twin.cfg.randomize and not twin.cfg.observation_noise
    np.testing.assert_array_equal(twin.scene.model.body_mass.numpy(), twin.scene.nominal_body_mass)
    predicted, fell = predictor.predict(state, actions[:, 9:17], obs[:, 10:18, 9:12])
    assert predicted.shape == (2, 8, 48) and not fell.any()
    error = (predicted - obs[:, 10:18]).abs()
    if attenuation == 0.0:
        assert float(error.max()) == 0.0  # every channel of every step, the same floats
        with pytest.raises(ValueError, match="another env -> robot assignment"):
            twin.set_simulator_state(state | {"robot_index": state["robot_index"] + 1})
        with pytest.raises(ValueError, match="simulator state 'joint_qd' has shape"):
            twin.set_simulator_state(state | {"joint_qd": state["joint_qd"][:-1]})
    else:
        assert float(error[:, 0].max()) > 1e-3 and float(error[:, -1].max()) > 0.1
        assert float(error[..., 9:12].max()) == 0.0 and float(error[..., 36:48].max()) == 0.0  # inputs: command, action


def test_a_perturbation_changes_the_torque_or_the_trunks_mass_com_and_inertia_by_exactly_the_asked_amount_and_nothing_else():
    from qwm_newton.robots import template as T
    from qwm_newton.sim.kernels.locomotion import pd_torques

    def snapshot(env):
        m, s = env.scene.model, env.scene
        arrays = {name: getattr(m, name).numpy().copy() for name in ("body_mass", "body_inv_mass", "body_com", "body_inertia",
                                                                     "body_inv_inertia", "shape_material_mu", "joint_armature")}
        arrays |= {name: getattr(s, name).numpy().copy() for name in ("effort_scale", "stiffness", "damping", "effort_limit",
                                                                      "saturation_effort", "action_scale", "default_pos")}
        return arrays | {"mu": env.mu.numpy().copy()}

    def torque(env):
        s, wp = env.scene, env.wp
        s.target.assign(np.linspace(-0.5, 0.5, 24, dtype=np.float32).reshape(2, 12) + s.default_pos.numpy()[s.robot_index_np])
        wp.launch(pd_torques, dim=(2, 12), inputs=[s.state_0.joint_q, s.state_0.joint_qd, s.q_start, s.qd_start, s.robot_index, s.target,
                                                   s.stiffness, s.damping, s.effort_limit, s.saturation_effort, s.velocity_limit,
                                                   s.effort_scale], outputs=[s.control.joint_f, s.torque], device=s.device)
        return s.torque.numpy().copy()

    _, env = _nominal_env()
    before, tau = snapshot(env), torque(env)
    apply_perturbation(env, 0.2, 0.0)
    after = snapshot(env)
    np.testing.assert_array_equal(after.pop("effort_scale"), np.full(2, np.float32(0.8)))
    before_scale = before.pop("effort_scale")
    np.testing.assert_array_equal(before_scale, np.ones(2))
    for name, value in after.items():
        np.testing.assert_array_equal(value, before[name], err_msg=name)
    tau_attenuated = torque(env)
    assert np.abs(tau).min() > 0.1  # the PD pulls every joint
    np.testing.assert_allclose(tau_attenuated, np.float32(0.8) * tau, rtol=1e-6, atol=0)

    _, env = _nominal_env()
    before = snapshot(env)
    offset = np.array([0.02, -0.01, 0.05])
    apply_perturbation(env, 0.0, 0.2, offset)
    after = snapshot(env)
    robot = env.scene.robots[0]
    trunk = np.arange(2) * T.NUM_BODIES
    others = np.setdiff1d(np.arange(2 * T.NUM_BODIES), trunk)
    added = 0.2 * robot.total_mass
    np.testing.assert_allclose(after["body_mass"][trunk] - before["body_mass"][trunk], added, rtol=1e-5)
    np.testing.assert_allclose(after["body_inv_mass"][trunk], 1.0 / after["body_mass"][trunk], rtol=1e-6)
    share = added / (robot.base_mass + added)
    np.testing.assert_allclose(after["body_com"][trunk] - before["body_com"][trunk], np.tile(share * offset, (2, 1)), atol=1e-6)
    reduced = robot.base_mass * added / (robot.base_mass + added)  # the parallel-axis term of a point payload
    parallel = reduced * (offset @ offset * np.eye(3) - np.outer(offset, offset))
    np.testing.assert_allclose(after["body_inertia"][trunk] - before["body_inertia"][trunk], np.tile(parallel, (2, 1, 1)), atol=1e-6)
    np.testing.assert_allclose(after["body_inv_inertia"][trunk] @ after["body_inertia"][trunk], np.tile(np.eye(3), (2, 1, 1)), atol=1e-4)
    for name in ("body_mass", "body_inv_mass", "body_com", "body_inertia", "body_inv_inertia"):
        np.testing.assert_array_equal(after.pop(name)[others], before.pop(name)[others], err_msg=name)
    for name, value in after.items():  # friction, gains, limits, effort scale and mu: untouched
        np.testing.assert_array_equal(value, before[name], err_msg=name)


def test_the_study_scores_analytical_mu_zero_at_nominal_and_clearly_positive_under_torque_loss_or_payload():
    config = UnmodeledDynamicsConfig(attenuations=(0.0, 0.2), payloads=(0.0, 0.2), seeds=(0,), num_envs=2, steps=26, warmup=8,
                                     context=3, horizon=15)
    assert [c["name"] for c in conditions(config)] == ["nominal", "torque 0.2", "payload 0.2"]
    assert report_horizons(15) == (1, 5, 15) and report_horizons(45) == (1, 5, 15, 45) and report_horizons(6) == (1, 5, 6)
    results, arrays = unmodeled_dynamics([WALKER], None, config, progress=False)
    assert results["robots"] == ["go1"] and results["checkpoints"][0]["world_model"] is False
    analytical = arrays["nmse"][:, 0, 0, 1, 0]  # [conditions, horizon]
    assert np.isfinite(analytical).all() and (arrays["trajectories"] == 2).all()
    assert np.isnan(arrays["nmse"][:, :, :, 0]).all()  # a PPO checkpoint has no world model
    nominal, torque, payload = (results["results"][name]["go1"][LABEL] for name in ("nominal", "torque 0.2", "payload 0.2"))
    assert analytical[0].max() < 1e-6 and nominal["open_loop"]["analytical_mu"]["mean_over_horizon"]["mean"] < 1e-6
    assert analytical[1].mean() > 0.02 and analytical[2].mean() > 0.02
    assert torque["open_loop"]["analytical_mu"]["at"]["15"]["mean"] == pytest.approx(float(analytical[1, -1]))
    assert torque["open_loop"]["world_model"] is None
    assert nominal["closed_loop"]["per_seed"]["length_retained"] == [1.0]
    for row in (torque, payload):
        assert row["closed_loop"]["per_seed"]["episode_length"] == [26.0]  # the walker keeps walking
    print(f"Analytical-mu NMSE, mean over 15 steps: nominal {analytical[0].mean():.3g}, eta 0.2 {analytical[1].mean():.3g}, "
          f"payload 0.2 {analytical[2].mean():.3g}")


def test_cli_writes_the_tables_curves_and_figure_with_a_world_model(tmp_path, qwm_ckpt):
    out = tmp_path / "study"
    result = invoke_qwm(["study", "unmodeled-dynamics", str(qwm_ckpt), "-o", str(out), "--seeds", "1", "--num-envs", "2",
                         "--steps", "20", "--warmup", "5", "--context", "2", "--horizon", "6",
                         "--attenuations", "0,0.2", "--payloads", "0"])
    assert result.exit_code == 0, result.output
    names = ["unmodeled_dynamics.json", "unmodeled_dynamics.md", "unmodeled_dynamics.npz", "unmodeled_dynamics.png"]
    assert sorted(p.name for p in out.iterdir()) == names
    data = json.loads((out / names[0]).read_text())
    assert data["robots"] == ["a1"] and data["seeds"] == [0] and data["horizons"] == [1, 5, 6]  # the holdout by default
    assert [c["name"] for c in data["conditions"]] == ["nominal", "torque 0.2"]
    label = data["checkpoints"][0]["label"]
    for name in ("nominal", "torque 0.2"):
        ol = data["results"][name]["a1"][label]["open_loop"]
        assert ol["world_model"]["mean_over_horizon"]["mean"] > 0.0 and set(ol["world_model"]["at"]) == {"1", "5", "6"}
    assert data["results"]["nominal"]["a1"][label]["open_loop"]["analytical_mu"]["mean_over_horizon"]["mean"] < 1e-6
    assert data["results"]["torque 0.2"]["a1"][label]["open_loop"]["analytical_mu"]["mean_over_horizon"]["mean"] > 1e-3
    with np.load(out / names[2]) as curves:
        assert curves["nmse"].shape == (2, 1, 1, 2, 1, 6) and np.isfinite(curves["nmse"]).all()
        assert list(curves["methods"]) == ["world_model", "analytical_mu"]
    table = (out / names[1]).read_text()
    assert "| torque | 0.2 | a1 |" in table and "## Closed loop" in table
    assert (out / names[3]).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.parametrize(
    "args, message",
    [
        ([], "give at least one checkpoint"),
        ([WALKER, "--attenuations", "0,1"], "every attenuation must lie in [0, 1)"),
        ([WALKER, "--attenuations", "-0.1"], "every attenuation must lie in [0, 1)"),
        ([WALKER, "--attenuations", "a"], "--attenuations takes a comma list of numbers"),
        ([WALKER, "--payloads", "0.1,-0.1"], "every payload must be a non-negative fraction"),
        ([WALKER, "--payloads", "nan"], "every payload must be a non-negative fraction"),
        ([WALKER, "--payload-com", "0,0"], "the payload COM offset takes three finite numbers"),
        ([WALKER, "--seeds", "0"], "--seeds must be positive"),
        ([WALKER, "--horizon", "0"], "--context and --horizon must be positive"),
        ([WALKER, "--horizon", "60"], "does not fit in --steps 60"),
        (["missing.safetensors"], "missing.safetensors: no such checkpoint"),
        (["README.md"], "README.md: not a readable checkpoint"),
        ([WALKER, "--robots", "robodog"], "unknown robot 'robodog'"),
    ],
)
def test_cli_bad_input_is_one_line_exit_2(tmp_path, args, message):
    result = invoke_qwm(["study", "unmodeled-dynamics", *args, "-o", str(tmp_path / "o"), "--steps", "60",
                         "--warmup", "0"])
    assert result.exit_code == 2, result.output
    assert message in result.output and "Traceback" not in result.output
    assert len(result.output.strip().splitlines()) == 1, result.output
    assert not (tmp_path / "o").exists()
