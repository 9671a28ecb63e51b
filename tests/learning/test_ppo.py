"""PPO, PME-PPO and specialist PPO on rsl-rl-lib: training runs, mu reaches PME-PPO, checkpoints round-trip."""

from __future__ import annotations

import dataclasses
import json

import pytest
import torch
from qwm_cli import invoke_qwm

from qwm_newton.errors import QwmInputError
from qwm_newton.learning.checkpoint import Checkpoint, load_checkpoint, save_checkpoint
from qwm_newton.learning.ppo import (
    PRESETS,
    PPOConfig,
    PPOTrainer,
    isaaclab_flat_config,
    load_ppo_policy,
    obs_groups,
    train_ppo,
)
from qwm_newton.sim.env import EnvConfig, HeteroLocomotionEnv

COHORT = ("go1", "spot")
TINY = PRESETS["tiny"]  # 8 envs x 4 steps = 32 env steps per iteration


@pytest.fixture(scope="module")
def env():
    return HeteroLocomotionEnv(EnvConfig(robots=COHORT, num_envs=8, seed=0))


def _params(module) -> dict[str, torch.Tensor]:
    return {k: v.detach().clone() for k, v in module.state_dict().items()}


def _fixed_obs(env):
    obs = env.get_observations().clone()
    obs["policy"] = torch.randn(obs["policy"].shape, generator=torch.Generator().manual_seed(7))
    return obs


def test_isaaclab_defaults_and_obs_groups():
    cfg = PPOConfig()
    assert cfg.num_steps_per_env == 24 and cfg.actor_hidden_dims == (128, 128, 128) == cfg.critic_hidden_dims
    assert (cfg.activation, cfg.init_noise_std, cfg.value_loss_coef, cfg.clip_param) == ("elu", 1.0, 1.0, 0.2)
    assert (cfg.entropy_coef, cfg.num_learning_epochs, cfg.num_mini_batches, cfg.learning_rate) == (0.005, 5, 4, 1e-3)
    assert (cfg.schedule, cfg.gamma, cfg.lam, cfg.desired_kl, cfg.max_grad_norm) == ("adaptive", 0.99, 0.95, 0.01, 1.0)
    assert not cfg.actor_obs_normalization and not cfg.critic_obs_normalization and cfg.use_clipped_value_loss
    assert isaaclab_flat_config("go1").entropy_coef == 0.01
    assert isaaclab_flat_config("spot").actor_hidden_dims == (512, 256, 128)
    assert PPOConfig.from_dict(json.loads(json.dumps(TINY.to_dict()))) == TINY
    assert obs_groups("ppo", cfg) == {"actor": ["policy"], "critic": ["policy"]}
    assert obs_groups("specialist", cfg) == {"actor": ["policy"], "critic": ["policy"]}
    assert obs_groups("pme-ppo", cfg) == {"actor": ["policy", "morphology"], "critic": ["policy", "morphology"]}
    privileged = dataclasses.replace(cfg, privileged_critic=True)
    assert obs_groups("pme-ppo", privileged)["critic"] == ["critic", "morphology"]
    with pytest.raises(QwmInputError):
        obs_groups("sac", cfg)


def test_iterations_run_and_change_the_parameters(env, tmp_path):
    trainer = PPOTrainer("ppo", env, TINY, tmp_path, cohort=COHORT, seed=1)
    actor0, critic0 = _params(trainer.alg.actor), _params(trainer.alg.critic)
    final = trainer.train(steps=64)
    assert trainer.iterations == 2 and trainer.env_steps == 64
    assert final == tmp_path / "ckpt_64.safetensors" and final.is_file()
    for before, module in ((actor0, trainer.alg.actor), (critic0, trainer.alg.critic)):
        after = module.state_dict()
        assert all(torch.isfinite(v).all() for v in after.values())
        assert any(not torch.equal(before[k], after[k]) for k in before)
    assert list(tmp_path.glob("events.out.tfevents.*")), "TensorBoard event file"


def test_pme_ppo_feeds_mu_and_ppo_does_not(env, tmp_path):
    actions = {}
    for algo in ("pme-ppo", "ppo"):
        trainer = PPOTrainer(algo, env, TINY, tmp_path / algo, cohort=COHORT, seed=2)
        policy, ckpt = load_ppo_policy(trainer.train(steps=32))
        assert ckpt.config["obs_groups"]["actor"] == (["policy", "morphology"] if algo == "pme-ppo" else ["policy"])
        obs = _fixed_obs(env)
        base = policy(obs)
        other_mu = obs.clone()
        other_mu["morphology"] = obs["morphology"].flip(0)  # each env gets another robot's mu
        assert not torch.equal(obs["morphology"], other_mu["morphology"])
        other_critic = obs.clone()
        other_critic["critic"] = obs["critic"] + 1.0
        actions[algo] = (base, policy(other_mu), policy(other_critic))
    base, moved, same = actions["pme-ppo"]
    assert (base - moved).abs().max() > 1e-4, "PME-PPO's action must depend on mu"
    assert torch.equal(base, same)
    base, moved, same = actions["ppo"]
    assert torch.equal(base, moved) and torch.equal(base, same)


def test_checkpoint_round_trip(env, tmp_path):
    trainer = PPOTrainer("pme-ppo", env, TINY, tmp_path / "a", cohort=COHORT, holdout=("anymal_d",), seed=3)
    path = trainer.train(steps=64)
    ckpt = load_checkpoint(path)
    assert (ckpt.algo, ckpt.cohort, ckpt.holdout) == ("pme-ppo", list(COHORT), ["anymal_d"])
    assert ckpt.mu_normalizer == env.mu_normalizer.to_dict()
    assert PPOConfig.from_dict(ckpt.config["ppo"]) == TINY
    assert ckpt.counters["iterations"] == 2 and ckpt.counters["env_steps"] == 64

    fresh = PPOTrainer("pme-ppo", env, TINY, tmp_path / "b", cohort=COHORT, seed=99)
    assert any(not torch.equal(v, trainer.alg.actor.state_dict()[k]) for k, v in fresh.alg.actor.state_dict().items())
    fresh.load_state(ckpt)
    assert torch.equal(torch.get_rng_state(), ckpt.state["rng"]["torch"])
    for mine, theirs in ((fresh.alg.actor, trainer.alg.actor), (fresh.alg.critic, trainer.alg.critic)):
        for k, v in theirs.state_dict().items():
            assert torch.equal(mine.state_dict()[k], v), k
    opt_a, opt_b = trainer.alg.optimizer.state_dict(), fresh.alg.optimizer.state_dict()
    assert opt_a["param_groups"] == opt_b["param_groups"]
    for i, st in opt_a["state"].items():
        assert all(torch.equal(st[k], opt_b["state"][i][k]) for k in st)
    assert fresh.alg.learning_rate == trainer.alg.learning_rate
    assert fresh.runner.current_learning_iteration == 2

    obs = _fixed_obs(env)
    policy, _ = load_ppo_policy(path)
    with torch.inference_mode():
        expected = trainer.alg.actor(obs)
        assert torch.equal(fresh.alg.actor(obs), expected)
    assert torch.equal(policy(obs), expected)


def test_train_ppo_resume_continues_and_refuses_mismatches(tmp_path):
    out = tmp_path / "run"
    first = train_ppo("ppo", COHORT, (), 8, 64, 0, "cpu", out, False, None, TINY)
    assert first.name == "ckpt_64.safetensors"
    with pytest.raises(QwmInputError, match="already holds checkpoints"):
        train_ppo("ppo", COHORT, (), 8, 128, 0, "cpu", out, False, None, TINY)
    with pytest.raises(QwmInputError, match="pme-ppo|ppo"):
        train_ppo("pme-ppo", COHORT, (), 8, 128, 0, "cpu", out, True, None, TINY)
    with pytest.raises(QwmInputError, match="cohort"):
        train_ppo("ppo", ("go1",), (), 8, 128, 0, "cpu", out, True, None, TINY)
    final = train_ppo("ppo", COHORT, (), 8, 128, 0, "cpu", out, True, None, TINY)
    ckpt = load_checkpoint(final)
    assert final.name == "ckpt_128.safetensors"
    assert ckpt.counters["iterations"] == 4 and ckpt.counters["env_steps"] == 128
    assert len(list(out.glob("events.out.tfevents.*"))) == 2
    # asking for fewer steps than done returns the latest checkpoint without training
    assert train_ppo("ppo", COHORT, (), 8, 96, 0, "cpu", out, True, None, TINY) == final
    with pytest.raises(QwmInputError, match="nothing to resume"):
        train_ppo("ppo", COHORT, (), 8, 64, 0, "cpu", tmp_path / "empty", True, None, TINY)


def test_specialist_trains_one_robot(tmp_path):
    with pytest.raises(QwmInputError, match="--robot"):
        train_ppo("specialist", COHORT, (), 8, 32, 0, "cpu", tmp_path / "x", False, None, TINY)
    with pytest.raises(QwmInputError, match="specialist only"):
        train_ppo("ppo", COHORT, (), 8, 32, 0, "cpu", tmp_path / "x", False, "go1", TINY)
    path = train_ppo("specialist", COHORT, (), 4, 16, 0, "cpu", tmp_path / "go1", False, "go1", TINY)
    policy, ckpt = load_ppo_policy(path)
    assert ckpt.algo == "specialist" and ckpt.cohort == ["go1"] and ckpt.config["robot"] == "go1"
    assert policy.obs_groups == ["policy"]


def test_foreign_corrupt_and_non_ppo_files_are_refused(tmp_path, env):
    from safetensors.torch import save_file

    foreign = tmp_path / "foreign.safetensors"
    save_file({"weight": torch.zeros(3)}, str(foreign), metadata={"format": "pt"})
    with pytest.raises(QwmInputError, match="foreign"):
        load_ppo_policy(foreign)

    good = PPOTrainer("ppo", env, TINY, tmp_path / "run", cohort=COHORT).save()
    corrupt = tmp_path / "corrupt.safetensors"
    data = bytearray(good.read_bytes())
    data[8:40] = b"\xff" * 32  # garble the JSON header
    corrupt.write_bytes(bytes(data))
    with pytest.raises(QwmInputError):
        load_ppo_policy(corrupt)
    truncated = tmp_path / "truncated.safetensors"
    truncated.write_bytes(good.read_bytes()[: len(data) // 2])
    with pytest.raises(QwmInputError):
        load_ppo_policy(truncated)

    qwm = tmp_path / "qwm.safetensors"
    save_checkpoint(qwm, Checkpoint("qwm", list(COHORT), [], env.mu_normalizer.to_dict(), {}, {}, {"w": torch.zeros(2)}))
    with pytest.raises(QwmInputError, match="not a PPO"):
        load_ppo_policy(qwm)

    # a foreign file where a resumed run expects its checkpoints
    out = tmp_path / "resume"
    out.mkdir()
    (out / "ckpt_32.safetensors").write_bytes(foreign.read_bytes())
    with pytest.raises(QwmInputError, match="foreign"):
        train_ppo("ppo", COHORT, (), 8, 64, 0, "cpu", out, True, None, TINY)


def test_cli_trains_a_specialist_and_records_the_algorithm(tmp_path):
    from qwm_newton.learning.checkpoint import latest_checkpoint, load_checkpoint

    out = tmp_path / "spec"
    result = invoke_qwm(["train", "--algo", "specialist", "--robot", "go1", "--num-envs", "4", "--steps", "96", "--device", "cpu",
                         "--out", str(out)])
    assert result.exit_code == 0, result.output
    ckpt = load_checkpoint(latest_checkpoint(out))
    assert ckpt.algo == "specialist" and ckpt.cohort == ["go1"]
    assert ckpt.counters["env_steps"] >= 96


@pytest.mark.parametrize("robot", ["nosuch", "go1,spot", "missing.usda"])
def test_cli_specialist_refuses_anything_but_one_robot(tmp_path, robot):
    result = invoke_qwm(["train", "--algo", "specialist", "--robot", robot, "--out", str(tmp_path / "x")])
    assert result.exit_code == 2
    assert "--robot" in result.output and ("unknown robot" in result.output or "not found" in result.output)
    assert "Traceback" not in result.output
    assert not (tmp_path / "x").exists()


@pytest.mark.parametrize("source_scales", [False, True])
def test_ppo_on_anymal_c_does_not_learn_to_fall_with_the_stance_defaults(tmp_path, monkeypatch, source_scales):
    """Isaac Lab's ANYmal flat PPO, 64 envs, 30 iterations on CPU: with stance gains and the action scale
    divided by k no episode ends in a fall; with stance gains and the source action scales (what the H100
    PME-PPO run used, where ANYmal-B/C then fell within 16 steps) PPO learns to fall within these iterations."""
    import numpy as np

    import qwm_newton.sim.scene as scene
    from qwm_newton.eval.curves import read_curves
    from qwm_newton.learning.ppo import isaaclab_flat_config

    if source_scales:
        stance = scene.control_gains

        def with_source_scale(robot, stance_gains=True):
            gains = stance(robot, stance_gains)
            return dataclasses.replace(gains, action_scale=gains.action_scale * gains.gain_scale)

        monkeypatch.setattr(scene, "control_gains", with_source_scale)
    cfg = isaaclab_flat_config("anymal_c")
    out = tmp_path / "anymal_c"
    train_ppo("specialist", ("anymal_c",), (), 64, 64 * cfg.num_steps_per_env * 30, 0, "cpu", out, False, "anymal_c", cfg)
    lengths = [p[2] for p in read_curves(out)["episode_length"]["anymal_c"]]
    late = float(np.mean(lengths[-len(lengths) // 3 :]))
    if source_scales:
        assert late < 600.0, late  # measured: 1000 -> 129 at the end
    else:
        assert min(lengths) == 1000.0 and late == 1000.0  # only time-outs (rsl_rl staggers the first episodes)


def test_sigterm_checkpoints_the_last_iteration_and_the_run_resumes(tmp_path, monkeypatch):
    import os
    import signal

    from rsl_rl.algorithms import PPO

    original, calls = PPO.update, []

    def update_then_sigterm(self, *args, **kwargs):
        out = original(self, *args, **kwargs)
        calls.append(1)
        if len(calls) == 2:
            os.kill(os.getpid(), signal.SIGTERM)  # as `kill`, `timeout` or a scheduler would
        return out

    monkeypatch.setattr(PPO, "update", update_then_sigterm)
    out = tmp_path / "run"
    with pytest.raises(KeyboardInterrupt):
        train_ppo("ppo", COHORT, (), 8, 128, 0, "cpu", out, False, None, TINY)
    (saved,) = sorted(out.glob("ckpt_*.safetensors"))
    done = load_checkpoint(saved).counters["env_steps"]
    assert done in (32, 64) and saved.name == f"ckpt_{done}.safetensors"  # one or two whole iterations
    monkeypatch.setattr(PPO, "update", original)
    final = train_ppo("ppo", COHORT, (), 8, 128, 0, "cpu", out, True, None, TINY)
    assert final.name == "ckpt_128.safetensors" and load_checkpoint(final).counters["env_steps"] == 128
