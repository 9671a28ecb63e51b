"""QWM training loop on the CPU: collection into the replay, updates, checkpoints and resume, the CLI."""

from __future__ import annotations

import dataclasses

import pytest
import torch
from qwm_cli import invoke_qwm

from qwm_newton.learning.checkpoint import load_checkpoint, save_checkpoint
from qwm_newton.learning.qwm_trainer import QWMTrainConfig, QWMTrainer

COHORT = ("go1", "spot")


def _trainer(tmp_path, **kw):
    cfg = QWMTrainConfig(preset="debug", num_envs=4, steps=400, seed=1, train_ratio=32.0, **kw)
    return QWMTrainer(COHORT, (), cfg, tmp_path)


def test_collection_marks_episode_boundaries_and_robots(tmp_path):
    tr = _trainer(tmp_path)
    for _ in range(12):
        tr.collect()
    replay = tr.replay
    assert len(replay) >= 12 * 4
    # every env's first stored step starts an episode; robot index and mu follow the env
    assert bool(replay.data["is_first"][:, 0].all())
    assert torch.equal(replay.per_env["robot_index"], tr.env.robot_index)
    assert torch.allclose(replay.per_env["mu"], tr.env.mu)
    batch = replay.sample(16, 8, torch.Generator().manual_seed(0))
    assert torch.allclose(batch["mu"], torch.as_tensor(tr.env.mu_by_robot)[batch["robot_index"]])


def test_the_replay_stores_each_steps_tracking_reward_with_its_reward(tmp_path):
    """Step k's reward and its tracking part are stored with the observation k + 1 (the replay's layout), where no
    episode ended in between; a first step carries neither."""
    tr = _trainer(tmp_path, random_initial_episode_length=False)
    reported = [tr.collect() for _ in range(6)]
    data = tr.replay.data
    assert float(data["tracking_reward"][:, 0].abs().sum()) == 0.0 == float(data["reward"][:, 0].abs().sum())
    for k, extras in enumerate(reported[:-1]):
        ended = extras["time_outs"] | extras["terminated"]
        assert not bool(ended.any())
        assert torch.equal(data["tracking_reward"][:, k + 1], extras["tracking_reward"])
    # the tracking terms are positive; the rest of the reward (penalties, air time) is what the head would fit
    assert bool((data["tracking_reward"][:, 1:6] > 0.0).all())
    assert not torch.allclose(data["tracking_reward"][:, 1:6], data["reward"][:, 1:6])


def test_a_run_with_decoded_tracking_rewards_trains_and_checkpoints(tmp_path):
    tr = _trainer(tmp_path, overrides=("behavior.reward_source=decoded_tracking",))
    assert tr.agent.tracking is not None and tr.agent.tracking.spot.tolist() == [False, True]
    for _ in range(20):
        tr.collect()
    metrics = tr.run_updates(3)
    assert tr.updates == 3 and all(v == v for k, v in metrics.items() if k.startswith(("model/loss", "behavior/")))
    saved = load_checkpoint(tr.save())
    assert saved.config["world_model"]["behavior"]["reward_source"] == "decoded_tracking"
    assert "data.tracking_reward" in saved.state["replay"]


def test_first_episodes_start_at_seeded_random_lengths(tmp_path):
    """As rsl_rl's init_at_random_ep_len: the envs' first time-outs are spread over an episode."""
    cfg = QWMTrainConfig(preset="debug", num_envs=16, steps=400, seed=1)
    lengths = QWMTrainer(COHORT, (), cfg, tmp_path / "a").env.episode_length_buf.clone()
    assert int(lengths.min()) >= 0 and int(lengths.max()) < 1000
    assert len(set(lengths.tolist())) > 8  # 16 draws from 1000 values
    assert torch.equal(QWMTrainer(COHORT, (), cfg, tmp_path / "b").env.episode_length_buf, lengths)
    other = QWMTrainer(COHORT, (), dataclasses.replace(cfg, seed=2), tmp_path / "c").env.episode_length_buf
    assert not torch.equal(other, lengths)
    plain = QWMTrainer(COHORT, (), dataclasses.replace(cfg, random_initial_episode_length=False), tmp_path / "d")
    assert int(plain.env.episode_length_buf.abs().sum()) == 0
    # an env 1 step before its time-out ends its episode at the first step, the others run on
    tr = QWMTrainer(COHORT, (), cfg, tmp_path / "e")
    last = int(tr.env.episode_length_buf.argmax())
    tr.env.episode_length_buf[last] = tr.env.max_episode_length - 1
    extras = tr.collect()
    assert bool(extras["time_outs"][last]) and int(extras["time_outs"].sum()) == 1


def test_updates_reduce_the_world_model_loss(tmp_path):
    tr = _trainer(tmp_path)
    for _ in range(40):
        tr.collect()
    probe = tr.replay.sample(8, 8, torch.Generator().manual_seed(3))

    def probe_loss():
        torch.manual_seed(0)  # the same latent samples before and after
        with torch.no_grad():
            out = tr.agent.world_model.loss(probe)
        return out.metrics

    before = probe_loss()
    tr.run_updates(60)
    after = probe_loss()
    assert tr.updates == 60
    assert after["loss"] < before["loss"] - 1.0
    assert after["decoder"] < 0.97 * before["decoder"]


def test_the_world_model_sees_rewards_per_second_and_dreamers_return_floor(tmp_path):
    """The env's rewards are dt-scaled (Isaac Lab, 0.005 s x 4 = 0.02); the world model sees them x 1/dt,
    so DreamerV3's floor of 1 on the return range applies unscaled."""
    tr = _trainer(tmp_path)
    assert tr.env.control_dt == pytest.approx(0.02)
    assert tr.wm_config.reward_scale == pytest.approx(50.0)
    assert tr.wm_config.behavior.return_norm_limit == pytest.approx(1.0)
    assert tr.agent.actor_critic.return_normalizer.limit == pytest.approx(1.0)


def test_runs_decode_their_tracking_rewards_unless_plain_dreamerv3_or_without_the_command_input():
    from qwm_newton.errors import QwmInputError
    from qwm_newton.learning.qwm_trainer import world_model_config

    def source(**kw):
        return world_model_config(QWMTrainConfig(preset="debug", **kw), 2, 0.02).behavior.reward_source

    assert source() == "decoded_tracking"
    assert source(ablation="dreamerv3") == "head" and source(command_input=False) == "head"
    assert source(ablation="wo_arn") == "decoded_tracking" and source(reward_source="head") == "head"
    assert source(reward_source="decoded_tracking_only") == "decoded_tracking_only"
    assert source(overrides=("behavior.reward_source=head",)) == "head"  # --set comes last
    with pytest.raises(QwmInputError, match="must be one of"):
        QWMTrainConfig(reward_source="simulator")
    with pytest.raises(QwmInputError, match="needs command_channels"):
        source(command_input=False, reward_source="decoded_tracking")


def test_overrides_apply_after_the_run_settings_and_bad_ones_fail(tmp_path):
    from qwm_newton.errors import QwmInputError

    tr = _trainer(tmp_path, overrides=("reward_scale=1", "arn.statistic=return", "behavior.horizon=5"))
    assert tr.wm_config.reward_scale == 1.0 and tr.wm_config.arn.statistic == "return"
    assert tr.wm_config.behavior.horizon == 5 and tr.wm_config.num_robots == 2  # the run's own settings stay
    for bad, message in [
        (("behavior.nope=1",), "unknown world-model config key"),
        (("nope.horizon=1",), "unknown world-model config section"),
        (("behavior.horizon=five",), "expected a int"),
        (("behavior.horizon",), "key=value"),
        (("behavior.horizon=0",), "must be positive"),
        (("arn.statistic=median",), "'reward' or 'return'"),
    ]:
        with pytest.raises(QwmInputError, match=message):
            _trainer(tmp_path / "bad", overrides=bad)


def test_episode_logs_carry_the_tracking_fraction_of_each_term(tmp_path):
    """tracking/<robot>/lin_vel is the lin-velocity term's episode sum over its maximum, weight * dt * the
    steps summed: an episode that began before the env (here 995 steps before) counts only its steps since.
    tracking_step/<robot>/* averages the same kernels over the steps collected since the last log."""
    from qwm_newton.sim.reward_config import reward_weights, tracking_terms

    tr = _trainer(tmp_path, random_initial_episode_length=False)
    tr.env.episode_length_buf.fill_(tr.env.max_episode_length - 5)
    for _ in range(5):
        tr.collect()
    stats = tr.episode_stats
    for robot in COHORT:
        lin, yaw = tracking_terms(robot)
        for kind, term in (("lin_vel", lin), ("yaw", yaw)):
            fraction = stats[f"tracking/{robot}/{kind}"]
            assert stats[f"episode_length/{robot}"] == pytest.approx(1000.0)
            most = getattr(reward_weights(robot), term) * tr.env.control_dt * 5
            assert fraction == pytest.approx(stats[f"reward_terms/{robot}/{term}"] / most, rel=1e-5)
            assert 0.0 < fraction <= 1.5  # an exp kernel (Spot's linear term ramps above 1 m/s)
    # the per-step means over the same five steps (every env's whole counted episode) agree, then restart
    per_step = tr.step_tracking()
    assert set(per_step) == {f"tracking_step/{robot}/{kind}" for robot in COHORT for kind in ("lin_vel", "yaw")}
    for robot in COHORT:
        for kind in ("lin_vel", "yaw"):
            assert per_step[f"tracking_step/{robot}/{kind}"] == pytest.approx(stats[f"tracking/{robot}/{kind}"], rel=1e-5)
    assert tr.step_tracking() == {}
    tr.collect()
    assert 0.0 < tr.step_tracking()["tracking_step/go1/lin_vel"] <= 1.0


def test_collect_with_an_external_policy_stores_its_actions(tmp_path, ppo_ckpt):
    """--collect-with: the replay holds the given policy's deterministic actions, not the QWM actor's."""
    from qwm_newton.eval.evaluate import load_policy

    teacher, _ = load_policy(ppo_ckpt)
    tr = _trainer(tmp_path / "exact", collect_with=str(ppo_ckpt), collect_noise=0.0)
    expected = teacher(tr._obs, tr.env.is_first).clamp(-10.0, 10.0)
    tr.collect()
    stored = tr.replay.data["action"][:, 0]
    assert torch.allclose(stored, expected, atol=1e-6)
    assert float(stored.abs().sum()) > 0.0
    from qwm_newton.errors import QwmInputError

    with pytest.raises(QwmInputError, match="collect_noise .* must be a non-negative number"):
        QWMTrainConfig(collect_with=str(ppo_ckpt), collect_noise=-0.1)
    # with --collect-noise the stored actions scatter around the policy's with that std
    tr = QWMTrainer(COHORT, (), QWMTrainConfig(preset="debug", num_envs=64, steps=400, seed=1, collect_with=str(ppo_ckpt)),
                    tmp_path / "noisy")
    expected = teacher(tr._obs, tr.env.is_first)
    tr.collect()
    noise = tr.replay.data["action"][:, 0] - expected
    assert float(noise.mean().abs()) < 0.05 and float(noise.std()) == pytest.approx(0.5, rel=0.05)


def test_collect_with_share_and_noise_spread_and_correlation(tmp_path, ppo_ckpt):
    """--collect-with-share: the lowest env ids take the policy's actions, the rest the QWM actor's;
    --collect-noise-spread: noise std 0 .. collect_noise over the policy's envs; --noise-correlation: the
    added noise persists from one step to the next."""
    from qwm_newton.errors import QwmInputError
    from qwm_newton.eval.evaluate import load_policy

    teacher, _ = load_policy(ppo_ckpt)
    cfg = QWMTrainConfig(preset="debug", num_envs=64, steps=400, seed=1, collect_with=str(ppo_ckpt), collect_with_share=0.5,
                         collect_noise=0.8, collect_noise_spread=True, noise_correlation=0.95,
                         random_initial_episode_length=False)
    tr = QWMTrainer(COHORT, (), cfg, tmp_path / "mixed")
    rows = torch.arange(64)

    def last_stored():
        return tr.replay.data["action"][rows, (tr.replay.head - 1) % tr.replay.capacity]

    deviations = []
    for _ in range(2):
        expected = teacher(tr._obs, tr.env.is_first.clone())
        tr.collect()
        deviations.append(last_stored() - expected)
    taught = deviations[0][:32]
    # env 0 has no noise; the std grows linearly with the env id up to 0.8 at the last taught env
    assert float(taught[0].abs().max()) < 1e-6
    low, high = float(taught[1:11].std()), float(taught[22:32].std())
    assert low == pytest.approx(0.8 * 5.5 / 31, rel=0.35) and high == pytest.approx(0.8 * 26.5 / 31, rel=0.35)
    # consecutive draws of the taught envs are correlated (0.95), not independent
    scaled = [d[1:32] / torch.linspace(0.8 / 31, 0.8, 32)[1:].unsqueeze(-1) for d in deviations]
    corr = float((scaled[0] * scaled[1]).mean() / (scaled[0] * scaled[0]).mean())
    assert corr == pytest.approx(0.95, abs=0.1)
    # the actor's envs act with the (untrained) QWM actor, whose std is ~0.7, far from the teacher's mean
    assert float(deviations[0][32:].std()) > 0.3
    # the actor's filter state carries the actions the envs took
    assert torch.equal(tr._state["action"], last_stored())
    for bad in ({"collect_with_share": 0.0}, {"collect_with_share": 1.5}, {"noise_correlation": 1.0}):
        with pytest.raises(QwmInputError, match="must lie in"):
            QWMTrainConfig(collect_with=str(ppo_ckpt), **bad)


def test_collect_switch_steps_hands_envs_between_the_policies(tmp_path, ppo_ckpt):
    """--collect-switch-steps S: every step each env re-draws its driver with probability 1 / S (the policy with
    probability --collect-with-share), so the drivers change inside episodes at the rate (1 / S) * 2 share (1 - share)
    and every env is driven by both."""
    from qwm_newton.errors import QwmInputError
    from qwm_newton.eval.evaluate import load_policy

    teacher, _ = load_policy(ppo_ckpt)
    cfg = QWMTrainConfig(preset="debug", num_envs=64, steps=400, seed=3, collect_with=str(ppo_ckpt), collect_with_share=0.5,
                         collect_noise=0.0, collect_switch_steps=4.0, random_initial_episode_length=False)
    tr = QWMTrainer(COHORT, (), cfg, tmp_path / "switch")
    rows = torch.arange(64)

    def driven_by_the_policy(trainer, steps):  # [steps, envs]: the QWM actor's samples (std ~0.7) never match
        taught = []
        for _ in range(steps):
            expected = teacher(trainer._obs, trainer.env.is_first.clone())
            trainer.collect()
            stored = trainer.replay.data["action"][rows, (trainer.replay.head - 1) % trainer.replay.capacity]
            taught.append((stored - expected).abs().amax(-1) < 1e-6)
        return torch.stack(taught)

    taught = driven_by_the_policy(tr, 40)
    assert float(taught.float().mean()) == pytest.approx(0.5, abs=0.08)
    changes = float((taught[1:] != taught[:-1]).float().mean())
    assert changes == pytest.approx(0.25 * 0.5, abs=0.03)
    both = taught.any(0) & ~taught.all(0)
    assert float(both.float().mean()) > 0.9
    # without switching the lowest ids keep the policy for the whole run
    fixed = QWMTrainer(COHORT, (), dataclasses.replace(cfg, collect_switch_steps=0.0), tmp_path / "fixed")
    assert torch.equal(driven_by_the_policy(fixed, 5), (rows < 32).expand(5, -1))
    for bad in (0.5, -1.0, float("nan")):
        with pytest.raises(QwmInputError, match="collect_switch_steps"):
            QWMTrainConfig(collect_with=str(ppo_ckpt), collect_switch_steps=bad)


def _params(agent):
    return torch.cat([p.detach().flatten() for p in agent.world_model.parameters()])


def test_resume_gives_the_same_next_update(tmp_path):
    tr = _trainer(tmp_path)
    for _ in range(20):
        tr.collect()
    tr.run_updates(2)
    path = tr.save()
    tr.run_updates(1)
    expected = _params(tr.agent)

    resumed = _trainer(tmp_path / "other")
    resumed.restore(load_checkpoint(path))
    assert resumed.updates == 2 and resumed.env_steps == tr.env_steps - 0
    resumed.run_updates(1)
    assert torch.equal(_params(resumed.agent), expected)


def test_a_replay_saved_with_mu_per_step_restarts_empty_and_says_why(tmp_path):
    """Checkpoints from before the per-env mu layout still resume: networks and counters, not the replay."""
    tr = _trainer(tmp_path)
    for _ in range(10):
        tr.collect()
    ckpt = tr.checkpoint()
    replay = ckpt.state["replay"]
    steps = replay["data.obs"].shape[1]
    replay["data.mu"] = replay.pop("env.mu").unsqueeze(1).expand(-1, steps, -1).contiguous()
    replay["data.robot_index"] = replay.pop("env.robot_index").unsqueeze(1).expand(-1, steps).contiguous()
    resumed = _trainer(tmp_path / "other")
    resumed.restore(ckpt)
    assert not resumed.replay_restored and len(resumed.replay) == 0 and resumed.env_steps == tr.env_steps
    assert resumed.replay_restore_note == "the checkpoint's replay stores mu per step (a layout before per-env mu)"
    assert resumed._prefill_from == tr.env_steps  # prefilled again before updates resume


def test_resume_refuses_a_different_run(tmp_path):
    from qwm_newton.errors import QwmInputError

    tr = _trainer(tmp_path)
    ckpt = tr.checkpoint()
    other = QWMTrainer(("go1", "a1"), (), tr.cfg, tmp_path / "x")
    with pytest.raises(QwmInputError, match="cohort"):
        other.restore(ckpt)
    with pytest.raises(QwmInputError, match="qwm"):
        tr.restore(dataclasses.replace(ckpt, algo="ppo"))


def test_checkpoint_round_trip_and_foreign_files(tmp_path):
    from safetensors.torch import save_file

    from qwm_newton.errors import QwmInputError

    tr = _trainer(tmp_path)
    path = save_checkpoint(tmp_path / "ckpt_0.safetensors", tr.checkpoint())
    ckpt = load_checkpoint(path)
    assert ckpt.algo == "qwm" and ckpt.cohort == list(COHORT)
    state = ckpt.state["agent"]
    for key, value in tr.agent.state_dict().items():
        assert torch.equal(state[key], value), key
    foreign = tmp_path / "foreign.safetensors"
    save_file({"w": torch.zeros(2)}, str(foreign))
    with pytest.raises(QwmInputError, match="not a qwm-newton checkpoint"):
        load_checkpoint(foreign)
    corrupt = tmp_path / "corrupt.safetensors"
    corrupt.write_bytes(path.read_bytes()[:100])
    with pytest.raises(QwmInputError, match="not a readable checkpoint"):
        load_checkpoint(corrupt)
    assert not list(tmp_path.glob(".*.tmp"))  # atomic writes leave no temporary file


def test_cli_train_smoke_run_and_resume(tmp_path):
    out = tmp_path / "run"
    args = ["train", "--cohort", "go1,spot", "--preset", "debug", "--num-envs", "4", "--device", "cpu", "--out", str(out)]
    result = invoke_qwm([*args, "--steps", "80"])
    assert result.exit_code == 0, result.output
    assert (out / "ckpt_80.safetensors").is_file()
    assert list((out / "tb").glob("events.out.tfevents.*"))
    result = invoke_qwm([*args, "--steps", "120", "--resume"])
    assert result.exit_code == 0, result.output
    assert load_checkpoint(out / "ckpt_120.safetensors").counters["env_steps"] == 120


def test_per_robot_metrics_are_logged_under_each_robot_s_name(tmp_path):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    out = tmp_path / "run"
    args = ["train", "--cohort", "go1,spot", "--preset", "debug", "--num-envs", "4", "--device", "cpu", "--out", str(out),
            "--steps", "80", "--set", "behavior.algorithm=ppo"]
    result = invoke_qwm(args)
    assert result.exit_code == 0, result.output
    acc = EventAccumulator(str(next((out / "tb").glob("events.out.tfevents.*"))), size_guidance={"scalars": 0})
    acc.Reload()
    tags = set(acc.Tags()["scalars"])
    for robot in ("go1", "spot"):
        assert {f"arn/sigma_R/{robot}", f"behavior/advantage_std/{robot}", f"behavior/imag_return/{robot}"} <= tags
        assert all(event.value > 0.0 for event in acc.Scalars(f"behavior/advantage_std/{robot}"))
    assert not any(tag.startswith(("arn/scale_", "behavior/advantage_std_", "behavior/imag_return_")) for tag in tags)


@pytest.mark.parametrize(
    "args, message",
    [
        (["--algo", "sac"], "unknown --algo"),
        (["--cohort", "go1,robodog"], "unknown robot"),
        (["--holdout", "go1", "--cohort", "go1"], "empty"),
        (["--algo", "specialist"], "--robot"),
        (["--resume"], "no checkpoint"),
        (["--algo", "ppo", "--batch-size", "4"], "apply to --algo qwm only"),
        (["--batch-size", "0"], "--batch-size must be positive"),
        (["--compile", "fastest"], "unknown --compile mode"),
        (["--algo", "pme-ppo", "--compile", "default"], "apply to --algo qwm only"),
        (["--entropy-coef", "-1e-4"], "--entropy-coef must be a non-negative number"),
        (["--entropy-coef", "nan"], "--entropy-coef must be a non-negative number"),
        (["--algo", "ppo", "--entropy-coef", "0"], "apply to --algo qwm only"),
        (["--algo", "ppo", "--no-command-input"], "apply to --algo qwm only"),
        (["--algo", "ppo", "--collect-switch-steps", "50"], "apply to --algo qwm only"),
        (["--algo", "ppo", "--reward-source", "head"], "apply to --algo qwm only"),
        (["--algo", "ppo", "--collect-gait-share", "0.25"], "apply to --algo qwm only"),
        (["--preset", "debug", "--collect-gait-share", "1.5"], "must lie in [0, 1]"),
        (["--preset", "debug", "--cohort", "go1", "--collect-gait-share", "0.25"], "it needs a policy with the generator"),
        (["--cohort", "go1", "--ablation", "dreamerv3", "--collect-gait-share", "0.25"], "it needs a policy with the generator"),
        (["--reward-source", "simulator"], "--reward-source) must be one of"),
        (["--no-command-input", "--reward-source", "decoded_tracking"], "needs command_channels"),
        (["--collect-switch-steps", "50"], "need --collect-with"),
        (["--preset", "smoke", "--no-command-input", "--set", "behavior.command_relabel=0.5"], "command_relabel needs command_channels"),
        (["--command-input", "--set", "behavior.command_relabel=2"], "command_relabel must lie in [0, 1]"),
        (["--reward-weight", "anymal_c.feet_air_time=0"], "unknown reward weight set 'anymal_c'"),
        (["--algo", "ppo", "--reward-weight", "anymal_flat.feet_air_time"], "SET.TERM=WEIGHT"),
    ],
)
def test_cli_train_bad_input_is_one_line_exit_2(tmp_path, args, message):
    result = invoke_qwm(["train", "--out", str(tmp_path / "empty"), "--device", "cpu", *args])
    assert result.exit_code == 2
    assert message in result.output
    assert "Traceback" not in result.output


def test_ablation_switches_map_onto_the_named_variants():
    from qwm_newton.learning.world_model.config import ABLATIONS, ablation_from_switches

    assert ablation_from_switches() == "full"
    assert ablation_from_switches(use_pme=False, use_arn=False) == "dreamerv3"
    assert ablation_from_switches(use_arn=False, mu_in_rssm=False) == "wo_arn_rssm_conditioning"
    assert ablation_from_switches(mu_in_encoder=False) == "wo_encoder_conditioning"
    # both mu paths off is the no-PME model; no-PME makes the mu switches irrelevant
    assert ablation_from_switches(mu_in_rssm=False, mu_in_encoder=False) == "wo_pme"
    assert ablation_from_switches(use_pme=False, mu_in_rssm=False) == "wo_pme"
    assert set(ABLATIONS) >= {"full", "wo_pme", "wo_arn", "dreamerv3"}


def test_cli_ablation_switch_trains_plain_dreamerv3(tmp_path):
    """Under the default preset (trot), the switches train DreamerV3's own learner: no generator, no gait share."""
    out = tmp_path / "dv3"
    args = ["train", "--cohort", "go1,spot", "--num-envs", "2", "--device", "cpu", "--out", str(out),
            "--steps", "80", "--no-pme", "--no-arn"]
    result = invoke_qwm(args)
    assert result.exit_code == 0, result.output
    cfg = load_checkpoint(out / "ckpt_80.safetensors").config
    assert cfg["train"]["preset"] == "trot" and cfg["train"]["collect_gait_share"] == 0.0
    assert cfg["world_model"]["gait"]["kind"] == "none" and cfg["world_model"]["behavior"]["algorithm"] == "dreamerv3"
    assert cfg["train"]["ablation"] == "dreamerv3"
    assert cfg["world_model"]["ablation"] == {
        "use_pme": False, "use_arn": False, "mu_in_rssm": True, "mu_in_encoder": True, "dreamerv3_learner": True,
    }
    assert cfg["world_model"]["behavior"]["reward_source"] == "head"  # DreamerV3's reward head
    both = invoke_qwm([*args, "--ablation", "wo_arn"])
    assert both.exit_code == 2 and "not both" in both.output


def test_qwm_train_defaults_to_the_trot_preset_on_the_cpu_too(tmp_path):
    """Without ``--preset`` the run is ``trot`` (:data:`DEFAULT_PRESET`), the preset whose runs walk, with its gait share
    and its continuation weight; the CLI says so."""
    out = tmp_path / "default"
    result = invoke_qwm(["train", "--cohort", "go1", "--num-envs", "2", "--steps", "80", "--device", "cpu", "--out", str(out)])
    assert result.exit_code == 0, result.output
    assert "preset: trot (the default" in result.output
    cfg = load_checkpoint(out / "ckpt_80.safetensors").config
    assert cfg["train"]["preset"] == "trot" and cfg["train"]["collect_gait_share"] == 0.25
    assert cfg["world_model"]["gait"]["kind"] == "trot" and cfg["world_model"]["heads"]["cont_terminal_weight"] == 10.0
    assert cfg["world_model"]["behavior"]["algorithm"] == "ppo"


def test_the_dreamerv3_ablation_is_plain_dreamerv3_under_every_preset():
    """``--ablation dreamerv3`` (the paper's failing baseline) keeps the preset's model and run sizes but learns as
    DreamerV3 does: under ``--preset trot`` no gait generator, no gait share, DreamerV3's actor-critic and the reward
    head's rewards, where the full model has PPO on the decoded tracking terms through the generator."""
    from qwm_newton.learning.qwm_trainer import world_model_config
    from qwm_newton.learning.world_model.config import BehaviorConfig

    full_run, plain_run = QWMTrainConfig.from_preset("trot", robots=7), QWMTrainConfig.from_preset("trot", robots=7, ablation="dreamerv3")
    full, plain = world_model_config(full_run, 7, 0.02), world_model_config(plain_run, 7, 0.02)
    assert (full.gait.kind, full.behavior.algorithm, full.behavior.horizon, full.behavior.reward_source) == ("trot", "ppo", 8, "decoded_tracking")
    assert (plain.gait.kind, plain.behavior.algorithm, plain.behavior.reward_source) == ("none", "dreamerv3", "head")
    assert (plain.behavior.horizon, plain.behavior.discount) == (BehaviorConfig().horizon, BehaviorConfig().discount) == (15, 1 - 1 / 333)
    assert plain.policy_dim == plain.action_dim == 12 and plain.policy_feat_dim == plain.feat_dim  # the actor outputs joint targets
    assert (full_run.collect_gait_share, plain_run.collect_gait_share) == (0.25, 0.0)
    assert QWMTrainConfig.from_preset("trot", overrides=("gait.kind=none",)).collect_gait_share == 0.0  # no generator either
    assert (plain.ablation.use_pme, plain.ablation.use_arn) == (False, False)
    # the same model and batch: only the learner differs
    assert (plain.rssm, plain.encoder, plain.heads, plain.replay) == (full.rssm, full.encoder, full.heads, full.replay)
    assert (plain.behavior.actor_units, plain.behavior.critic_head) == (full.behavior.actor_units, full.behavior.critic_head)
    # the other ablations keep the preset's learner
    no_arn = world_model_config(QWMTrainConfig.from_preset("trot", ablation="wo_arn"), 1, 0.02)
    assert (no_arn.gait.kind, no_arn.behavior.algorithm, no_arn.ablation.use_arn) == ("trot", "ppo", False)


@pytest.mark.parametrize(
    "flag, value, section, key, expected",
    [
        ("--batch-size", "2", "replay", "batch_size", 2),  # debug preset: 4
        ("--entropy-coef", "3e-4", "behavior", "entropy_coef", 3e-4),  # preset: 3e-5 (DreamerV3's value given)
    ],
)
def test_cli_model_option_reaches_the_checkpoint_and_resume_needs_the_same(tmp_path, flag, value, section, key, expected):
    out = tmp_path / "run"
    args = ["train", "--cohort", "go1,spot", "--preset", "debug", "--num-envs", "4", "--device", "cpu", "--out", str(out)]
    result = invoke_qwm([*args, "--steps", "40", flag, value])
    assert result.exit_code == 0, result.output
    ckpt = load_checkpoint(out / "ckpt_40.safetensors")
    assert ckpt.config["world_model"][section][key] == pytest.approx(expected)
    same = invoke_qwm([*args, "--steps", "80", "--resume", flag, value])
    assert same.exit_code == 0, same.output
    other = invoke_qwm([*args, "--steps", "120", "--resume"])
    assert other.exit_code == 2 and "config differs" in other.output


@pytest.mark.parametrize("algo", ["qwm", "ppo"])
def test_cli_reward_weights_reach_the_env_and_the_checkpoint_and_resume_needs_the_same(tmp_path, algo):
    """``--reward-weight`` is kept in the checkpoint (what it does to the env: tests/sim/test_env.py) and a resume with
    other weights is refused, for QWM and the PPO baselines; one with the same weights in another order continues."""
    from qwm_newton.learning.checkpoint import latest_checkpoint

    out = tmp_path / algo
    args = ["train", "--algo", algo, "--cohort", "go1", "--num-envs", "4", "--device", "cpu", "--out", str(out)]
    if algo == "qwm":
        args += ["--preset", "debug"]
    weights = ["--reward-weight", "unitree_small_flat.dof_torques_l2=0", "--reward-weight", "unitree_small_flat.feet_air_time=1"]
    result = invoke_qwm([*args, "--steps", "40", *weights])
    assert result.exit_code == 0, result.output
    first = latest_checkpoint(out)
    recorded = load_checkpoint(first).config["reward_overrides"]
    assert recorded == ["unitree_small_flat.dof_torques_l2=0.0", "unitree_small_flat.feet_air_time=1.0"]
    if algo == "ppo":  # (QWM's resume runs the same check_same_run; a PPO iteration is 24 x 4 env steps, and cheap)
        same = invoke_qwm([*args, "--steps", "200", "--resume", *weights[2:], *weights[:2]])
        assert same.exit_code == 0, same.output  # the same weights in another order
        assert latest_checkpoint(out) != first
    other = invoke_qwm([*args, "--steps", "400", "--resume"])
    assert other.exit_code == 2 and "reward weights" in other.output and "Traceback" not in other.output


def test_cli_compile_compiles_the_update_and_a_run_resumes_without_it(tmp_path, monkeypatch):
    """--compile reaches QWMAgent.compile (here on Dynamo's eager backend: inductor would take
    minutes on two cores); the mode is not part of the model, so resuming eagerly is fine."""
    from qwm_newton.learning.world_model.agent import QWMAgent

    seen = []
    original = QWMAgent.compile

    def compile_eagerly(self, mode="default", backend="inductor"):
        seen.append(mode)
        original(self, "default", backend="eager")

    monkeypatch.setattr(QWMAgent, "compile", compile_eagerly)
    out = tmp_path / "compiled"
    args = ["train", "--cohort", "go1,spot", "--preset", "debug", "--num-envs", "4", "--device", "cpu", "--out", str(out)]
    result = invoke_qwm([*args, "--steps", "40", "--compile", "reduce-overhead"])
    assert result.exit_code == 0, result.output
    assert seen == ["reduce-overhead"]
    assert load_checkpoint(out / "ckpt_40.safetensors").counters["updates"] > 0
    resumed = invoke_qwm([*args, "--steps", "80", "--resume"])
    assert resumed.exit_code == 0, resumed.output
    assert seen == ["reduce-overhead"]
    eager = invoke_qwm([*args, "--steps", "120", "--resume", "--compile", "none"])
    assert eager.exit_code == 0, eager.output
    assert seen == ["reduce-overhead"] and load_checkpoint(out / "ckpt_120.safetensors").counters["updates"] > 0


def test_the_update_compiles_by_default_only_in_one_cuda_process():
    """No --compile: CUDA graphs for one process on a CUDA device (c12c's 15.3 updates/s, docs/notes.md, session 33),
    eager on the CPU and under DDP; a given mode wins, "none" is eager everywhere, an unknown one is refused."""
    from qwm_newton.errors import QwmInputError
    from qwm_newton.learning.qwm_trainer import CUDA_DEFAULT_COMPILE, resolve_compile_mode

    assert CUDA_DEFAULT_COMPILE == "reduce-overhead"
    assert resolve_compile_mode(None, "cuda:0") == "reduce-overhead"
    assert resolve_compile_mode(None, "cuda:1", world_size=1) == "reduce-overhead"
    assert resolve_compile_mode(None, "cpu") is None
    assert resolve_compile_mode(None, "cuda:0", world_size=2) is None
    assert resolve_compile_mode("none", "cuda:0") is None
    assert resolve_compile_mode("default", "cpu") == "default"
    assert resolve_compile_mode("max-autotune", "cuda:0", world_size=4) == "max-autotune"
    with pytest.raises(QwmInputError, match="unknown --compile mode 'fast'.*none"):
        resolve_compile_mode("fast", "cuda:0")


def _sigterm_self():
    import os
    import signal

    os.kill(os.getpid(), signal.SIGTERM)


def _ctrl_c():
    raise KeyboardInterrupt


@pytest.mark.parametrize("interrupt", [_ctrl_c, _sigterm_self], ids=["ctrl-c", "sigterm"])
def test_an_interrupted_run_keeps_its_last_step_and_resumes_from_it(tmp_path, monkeypatch, interrupt):
    """Ctrl-C (or ``timeout -s INT``, as bench/gpu_run.sh's qwm-long uses) and SIGTERM (``kill``, ``timeout``,
    schedulers) checkpoint the last step; without the SIGTERM handler the process would simply die."""
    import signal

    from qwm_newton.learning.qwm_trainer import train_qwm

    cfg = QWMTrainConfig(preset="debug", num_envs=4, steps=400, seed=1, train_ratio=32.0)
    original = QWMTrainer.update
    handler = signal.getsignal(signal.SIGTERM)

    def update_then_interrupt(self):
        metrics = original(self)
        if self.env_steps >= 40:
            interrupt()
        return metrics

    monkeypatch.setattr(QWMTrainer, "update", update_then_interrupt)
    with pytest.raises(KeyboardInterrupt):
        train_qwm(COHORT, (), cfg, tmp_path, progress=False)
    saved = load_checkpoint(tmp_path / "ckpt_40.safetensors")
    assert saved.counters["env_steps"] == 40 and saved.counters["updates"] > 0
    assert signal.getsignal(signal.SIGTERM) is handler  # restored once training stops
    monkeypatch.setattr(QWMTrainer, "update", original)
    path = train_qwm(COHORT, (), dataclasses.replace(cfg, steps=80), tmp_path, resume=True, progress=False)
    resumed = load_checkpoint(path)
    assert path.name == "ckpt_80.safetensors" and resumed.counters["updates"] > saved.counters["updates"]


def test_a_diverged_update_stops_with_a_clear_error(tmp_path, monkeypatch):
    tr = _trainer(tmp_path)
    for _ in range(10):
        tr.collect()
    monkeypatch.setattr(tr.agent, "train_step", lambda batch: {"model/loss": float("nan")})
    with pytest.raises(FloatingPointError, match="non-finite model/loss at update 1"):
        tr.run_updates(1)


def test_a_gpus_relaunch_passes_every_given_option_on(monkeypatch):
    """``--gpus N`` re-launches the CLI under torch.distributed.run: every given option must reach
    the ranks, a zero entropy bonus included (the launch itself is recorded, not run)."""
    import qwm_newton.cli.train as train_cli

    launched = []
    monkeypatch.setattr(train_cli.subprocess, "call", lambda argv: launched.append(argv) or 0)
    given = {"--cohort": "go1,spot", "--preset": "smoke", "--ablation": "wo_arn", "--steps": "100", "--num-envs": "8",
             "--device": "cpu", "--seed": "3", "--out": "runs/x", "--train-ratio": "0.5", "--compile": "default",
             "--entropy-coef": "0.0", "--reward-weight": "anymal_flat.feet_air_time=0.0", "--gpus": "2"}
    result = invoke_qwm(["train", *[item for pair in given.items() for item in pair], "--resume"])
    assert result.exit_code == 0, result.output
    (argv,) = launched
    assert "--nproc-per-node=2" in argv
    args = argv[argv.index("qwm_newton.cli") + 1:]
    assert args[0] == "train"
    for flag, value in given.items():
        assert args[args.index(flag) + 1] == value, flag
    assert "--resume" in args and "--batch-size" not in args and "--robot" not in args


def test_run_sizes_live_in_the_presets_so_the_api_runs_what_the_cli_runs():
    from qwm_newton.errors import QwmInputError
    from qwm_newton.learning.qwm_trainer import RUN_PRESETS

    paper = QWMTrainConfig.from_preset("paper")
    assert (paper.num_envs, paper.steps, paper.train_ratio) == (4096, 50_000_000, 0.5)
    assert QWMTrainConfig.from_preset("smoke") == QWMTrainConfig()  # the dataclass defaults are the smoke run
    assert QWMTrainConfig.from_preset("paper", num_envs=2048).num_envs == 2048  # a given field wins
    assert set(RUN_PRESETS) == {"paper", "smoke", "trot", "debug"}
    trot = QWMTrainConfig.from_preset("trot")
    assert (trot.preset, trot.num_envs, trot.steps, trot.train_ratio) == ("trot", 256, 117_000, 64.0)
    with pytest.raises(QwmInputError, match="unknown world-model preset"):
        QWMTrainConfig.from_preset("huge")


def test_the_trot_preset_is_the_smoke_model_with_the_settings_its_measured_runs_passed():
    """``--preset trot`` is what t14 (H100) and t17c (CPU) ran as ``--preset smoke --set ...`` (docs/notes.md,
    2026-12-22, session 24): the same widths, the trot generator with its feedforward, PPO in imagination; with the
    continuation weight and the gait share of the cohort run c8 (session 29)."""
    from qwm_newton.errors import QwmInputError
    from qwm_newton.learning.qwm_trainer import world_model_config

    measured = ("gait.kind=trot", "gait.command_speed=0.5", "gait.backward_trot=true", "behavior.algorithm=ppo",
                "behavior.horizon=8", "behavior.ppo_epochs=2", "behavior.ppo_minibatches=2", "heads.cont_terminal_weight=10")
    assert QWMTrainConfig.from_preset("trot", robots=7).collect_gait_share == 0.25  # c8's --collect-gait-share
    trot = world_model_config(QWMTrainConfig(preset="trot"), 1, 0.02)
    # one robot: its 16 sequences per robot are the smoke batch of 16 the measured runs used
    assert trot == world_model_config(QWMTrainConfig(preset="smoke", overrides=(*measured, "replay.sequences_per_robot=16")), 1, 0.02)
    assert trot.replay.batch_size == 16
    assert trot.behavior.ppo_discount == 0.99 and trot.gait.abduction_amplitude == 1.3 and trot.gait.control_dt == 0.02
    with pytest.raises(QwmInputError, match="needs command_channels"):  # the feedforward reads the command
        world_model_config(QWMTrainConfig(preset="trot", command_input=False), 1, 0.02)


def test_the_trot_run_is_sized_per_training_robot(tmp_path):
    """``--preset trot`` on a cohort: 256 envs, 117,000 env steps and 16 sequences per update for each training robot,
    so seven robots make the same 32 updates per collect step as Go1 alone (c4 of docs/notes.md, 2026-12-23)."""
    from qwm_newton.errors import QwmInputError
    from qwm_newton.learning.qwm_trainer import world_model_config

    alone, cohort = QWMTrainConfig.from_preset("trot"), QWMTrainConfig.from_preset("trot", robots=7)
    assert (alone.num_envs, alone.steps, cohort.num_envs, cohort.steps) == (256, 117_000, 1792, 819_000)
    assert QWMTrainConfig.from_preset("paper", robots=7).num_envs == 4096  # the other presets give totals
    assert QWMTrainConfig.from_preset("trot", robots=7, num_envs=2048).num_envs == 2048  # a given field wins
    with pytest.raises(QwmInputError, match="at least one training robot"):
        QWMTrainConfig.from_preset("trot", robots=0)

    def batch(cfg, robots):
        replay = world_model_config(cfg, robots, 0.02).replay
        return replay.batch_size, replay.sequences_per_robot

    assert batch(cohort, 7) == (112, 16) and batch(alone, 1) == (16, 16)
    for cfg in (alone, cohort):  # updates per collect step of all envs: N x ratio / (B x T)
        robots = cfg.num_envs // 256
        assert cfg.num_envs * cfg.train_ratio / (batch(cfg, robots)[0] * 32) == 32.0
    assert batch(dataclasses.replace(cohort, batch_size=40), 7) == (40, 0)  # --batch-size is the whole batch
    assert batch(dataclasses.replace(cohort, overrides=("replay.sequences_per_robot=8",)), 7) == (56, 8)
    whole = ("replay.sequences_per_robot=0", "replay.batch_size=64")
    assert batch(dataclasses.replace(cohort, overrides=whole), 7) == (64, 0)
    assert batch(QWMTrainConfig(preset="smoke"), 7) == (16, 0)  # the other presets keep their whole batch
    with pytest.raises(QwmInputError, match="sequences_per_robot"):  # it would be overwritten
        world_model_config(dataclasses.replace(cohort, overrides=("replay.batch_size=64",)), 7, 0.02)
    with pytest.raises(QwmInputError, match="sequences_per_robot must be 0"):
        world_model_config(dataclasses.replace(cohort, overrides=("replay.sequences_per_robot=-1",)), 7, 0.02)
    # the trainer trains on the scaled batch and earns its updates by it: two robots at 3 sequences each
    cfg = QWMTrainConfig(preset="debug", num_envs=4, train_ratio=12.0, overrides=("replay.sequences_per_robot=3",),
                         random_initial_episode_length=False)
    tr = QWMTrainer(COHORT, (), cfg, tmp_path / "b")
    assert tr.wm_config.replay.batch_size == 6
    sampled, sample = [], tr.replay.sample
    tr.replay.sample = lambda *args, **kwargs: sampled.append(sample(*args, **kwargs)) or sampled[-1]
    for _ in range(tr.wm_config.replay.seq_len):  # the prefill: one sequence length per env
        tr.collect()
    credit = tr._update_credit
    tr.collect()
    assert tr._update_credit - credit == pytest.approx(4 * 12.0 / (6 * 8))  # one step of 4 envs x ratio / (B x T)
    tr.run_updates(4)
    assert [torch.bincount(batch["robot_index"][:, 0].cpu()).tolist() for batch in sampled] == [[3, 3]] * 4  # 3 each


def test_collect_trot_adds_the_oscillations_to_the_actor_s_actions(tmp_path):
    """--collect-trot A: each env's stored action is the actor's plus its trot oscillation, the amplitudes spread
    from 0 (env 0, the actor alone) to A (the last env); the actor filters with the actions taken."""
    from qwm_newton.errors import QwmInputError
    from qwm_newton.learning.exploration import TrotNoise

    def first_actions(trot: float):
        cfg = QWMTrainConfig(preset="debug", num_envs=8, steps=400, seed=1, collect_trot=trot, random_initial_episode_length=False)
        tr = QWMTrainer(COHORT, (), cfg, tmp_path / f"trot{trot}")
        torch.manual_seed(5)  # the actor's draws: the same in both runs
        tr.collect()
        return tr, tr.replay.data["action"][:, 0].clone()

    tr, with_trot = first_actions(3.0)
    _, without = first_actions(0.0)
    twin = TrotNoise(torch.linspace(0.0, 3.0, 8), tr.env.control_dt, tr.cfg.collect_trot_hz, torch.Generator().manual_seed(1 + 37))
    wave = twin.sample()
    assert torch.allclose(with_trot - without, wave, atol=1e-5)  # the actor's sample plus the env's oscillation
    assert float(wave[0].abs().max()) == 0.0 and float(wave[-1].abs().max()) > 0.5
    assert torch.equal(tr._trot.amplitude, torch.linspace(0.0, 3.0, 8))
    assert torch.equal(tr._state["action"], with_trot)  # the actor's filter state carries the actions taken
    with pytest.raises(QwmInputError, match="collect_trot"):
        QWMTrainConfig(collect_trot=-1.0)
    with pytest.raises(QwmInputError, match="collect_trot_hz"):
        QWMTrainConfig(collect_trot=1.0, collect_trot_hz=(3.0, 2.0))
