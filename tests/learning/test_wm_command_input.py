"""The velocity command as an input of the world model's state (``command_channels``) and command
relabelling in imagination (``behavior.command_relabel``), debug preset on the CPU."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from qwm_newton.errors import QwmInputError
from qwm_newton.learning.world_model import ActorCritic, QWMAgent, WorldModel, WorldModelConfig, preset
from qwm_newton.learning.world_model.behavior import relabel_commands, replay_lambda_returns
from qwm_newton.sim.observation import OBS_GROUPS, obs_channels

B, T = 3, 6
CMD = (9, 12)


def command_config(relabel: float = 0.0) -> WorldModelConfig:
    config = preset("debug")
    return dataclasses.replace(
        config, command_channels=CMD, behavior=dataclasses.replace(config.behavior, command_relabel=relabel)
    )


def batch_with_commands(config: WorldModelConfig, seed: int = 0) -> dict[str, torch.Tensor]:
    """Random observations whose command channels hold one command per sequence (as the env's do between
    resamplings), a command that changes mid-sequence in sequence 1."""
    g = torch.Generator().manual_seed(seed)
    obs = torch.randn(B, T, config.obs_dim, generator=g)
    command = torch.rand(B, 1, 3, generator=g) * 2 - 1
    obs[..., CMD[0] : CMD[1]] = command
    obs[1, 4:, CMD[0]] = 0.75
    return {
        "obs": obs,
        "action": torch.randn(B, T, config.action_dim, generator=g),
        "reward": torch.randn(B, T, generator=g),
        "is_first": torch.zeros(B, T, dtype=torch.bool),
        "is_terminal": torch.zeros(B, T, dtype=torch.bool),
        "is_last": torch.zeros(B, T, dtype=torch.bool),
        "mu": torch.rand(B, config.mu_dim, generator=g),
    }


def test_the_observation_layout_places_the_command_at_channels_9_to_12():
    assert sum(size for _, size in OBS_GROUPS) == 48
    assert obs_channels("command") == (9, 12) and obs_channels("action") == (36, 48)
    with pytest.raises(KeyError, match="no observation group 'torque'"):
        obs_channels("torque")


def test_the_env_writes_its_command_into_those_channels():
    from qwm_newton.sim.env import EnvConfig, HeteroLocomotionEnv

    env = HeteroLocomotionEnv(EnvConfig(robots=("go1",), num_envs=4, seed=3))
    for _ in range(3):
        obs, *_ = env.step(torch.zeros(4, env.num_actions))
    lo, hi = obs_channels("command")
    command = env.privileged_state()["command"]
    assert command.abs().max() > 0.05  # commands are drawn from U(-1, 1), not all zero
    assert torch.equal(obs["policy"][:, lo:hi], command)


def test_the_feature_ends_with_the_observed_command_and_the_prior_carries_it_unchanged():
    torch.manual_seed(0)
    config = command_config()
    model = WorldModel(config)
    batch = batch_with_commands(config)
    assert config.feat_dim == preset("debug").feat_dim + 3 == model.rssm.feat_dim
    post, prior = model.observe(batch)
    feat = model.rssm.feature(post)
    command = batch["obs"][..., 9:12]
    assert torch.equal(feat[..., -3:], command) and torch.equal(model.rssm.feature(prior)[..., -3:], command)
    start = {key: value[:, -1] for key, value in post.items()}
    states, _ = model.rssm.imagine(lambda f: torch.randn(f.shape[0], config.action_dim), start, batch["mu"], 7)
    assert torch.equal(states["command"], command[:, -1].expand(8, B, 3))
    # the dynamics ignore the command (it is exogenous): h and z of a rollout do not depend on it
    other = {**start, "command": -start["command"]}
    torch.manual_seed(1)
    a = model.rssm.img_step(start, torch.ones(B, config.action_dim), batch["mu"], sample=False)
    b = model.rssm.img_step(other, torch.ones(B, config.action_dim), batch["mu"], sample=False)
    assert torch.equal(a["deter"], b["deter"]) and torch.equal(a["stoch"], b["stoch"])
    assert torch.equal(b["command"], -start["command"])
    # the heads read it: the reward head's prediction of the same latent changes with the command
    model.reward_head.out.weight.data.normal_()
    assert not torch.allclose(model.reward_head.mean(model.rssm.feature(a)), model.reward_head.mean(model.rssm.feature(b)))


def test_open_loop_holds_the_last_observed_command():
    torch.manual_seed(0)
    config = command_config()
    model = WorldModel(config)
    batch = batch_with_commands(config)
    out = model.open_loop(batch, context=2)
    assert out["obs"].shape == (B, T - 2, config.obs_dim)
    # sequence 1's command changes at step 4, after the context: the rollout keeps the last observed one,
    # so its predictions equal those of a batch whose command never changed
    held = {**batch, "obs": batch["obs"].clone()}
    held["obs"][1, 4:, 9:12] = batch["obs"][1, 1, 9:12]
    assert torch.equal(model.open_loop(held, context=2)["obs"], out["obs"])
    # and a different command in the context changes them
    moved = {**batch, "obs": batch["obs"].clone()}
    moved["obs"][:, :2, 9:12] += 0.5
    assert not torch.allclose(model.open_loop(moved, context=2)["obs"], out["obs"])


def test_a_model_without_the_command_input_refuses_none_and_one_with_it_needs_the_command():
    config = command_config()
    model = WorldModel(config)
    state = model.rssm.initial(2)
    assert torch.equal(state["command"], torch.zeros(2, 3))
    embed = torch.zeros(2, config.encoder.fusion_units)
    with pytest.raises(ValueError, match="takes the velocity command as an input"):
        model.rssm.post_step(state, torch.zeros(2, 12), embed, torch.zeros(2, 10), torch.ones(2, dtype=torch.bool))
    plain = WorldModel(preset("debug"))
    assert "command" not in plain.rssm.initial(2) and plain.command(torch.zeros(2, 48)) is None


@pytest.mark.parametrize(
    "changes, message",
    [
        ({"command_channels": (9, 60)}, "command_channels must be"),
        ({"command_channels": (12, 9)}, "command_channels must be"),
        ({"behavior": {"command_relabel": 1.5}}, "command_relabel must lie in"),
        ({"behavior": {"command_relabel": 0.5}, "command_channels": None}, "needs command_channels"),
    ],
)
def test_bad_command_settings_are_input_errors(changes, message):
    data = command_config().to_dict()
    for key, value in changes.items():
        if isinstance(value, dict):
            data[key].update(value)
        else:
            data[key] = value
    with pytest.raises(QwmInputError, match=message):
        WorldModelConfig.from_dict(data)


def test_relabelling_permutes_the_commands_of_the_chosen_share():
    torch.manual_seed(0)
    n = 4000
    start = {"deter": torch.randn(n, 4), "command": torch.randn(n, 3)}
    same, none = relabel_commands(start, 0.0)
    assert not none.any() and torch.equal(same["command"], start["command"])
    moved, chosen = relabel_commands(start, 0.3)
    assert 0.27 < chosen.float().mean() < 0.33
    assert torch.equal(moved["command"][~chosen], start["command"][~chosen])
    assert torch.equal(moved["deter"], start["deter"])
    all_moved, chosen = relabel_commands(start, 1.0)
    assert chosen.all()
    # a permutation: the same commands, each exactly once
    assert torch.equal(all_moved["command"].sort(0).values, start["command"].sort(0).values)
    assert (all_moved["command"] != start["command"]).any(-1).float().mean() > 0.99


def test_relabelled_rollouts_imagine_the_new_command_and_the_replay_loss_keeps_the_observed_one():
    """With every start relabelled, the imagined features carry the other commands, while the critic's
    replay loss is the one computed by hand from the observed features, bootstrapped with the critic's value
    of them (the relabelled rollouts' returns belong to other commands)."""
    torch.manual_seed(0)
    config = command_config(relabel=1.0)
    model, ac = WorldModel(config), ActorCritic(config)
    ac.critic.out.weight.data.normal_(std=0.1)
    batch = batch_with_commands(config)
    post, _ = model.observe(batch)
    start = {key: value.flatten(0, 1).detach() for key, value in post.items()}
    mu = batch["mu"].repeat_interleave(T, 0)
    replay = {key: batch[key] for key in ("reward", "is_last", "is_terminal")}
    torch.manual_seed(5)
    out = ac.loss(model, start, mu, torch.ones(B * T), replay)
    torch.manual_seed(5)
    rollout = ac.imagine(model, start, mu, torch.ones(B * T))
    assert rollout.relabelled.all()
    assert torch.equal(rollout.feat[1:, :, -3:], rollout.feat[:1, :, -3:].expand(config.behavior.horizon, -1, -1))
    assert not torch.equal(rollout.feat[0, :, -3:], start["command"])
    observed = model.rssm.feature(start)
    with torch.no_grad():
        boot = ac.critic.mean(observed).reshape(B, T)
        target = replay_lambda_returns(batch["reward"], batch["is_last"], batch["is_terminal"], boot, 0.95, config.behavior.discount)
        raw = ac.critic(observed.reshape(B, T, -1)[:, :-1])
        slow = ac.slow_critic.mean(observed.reshape(B, T, -1)[:, :-1])
        by_hand = (ac.critic.raw_loss(raw, target) + ac.critic.raw_loss(raw, slow)).mean()
    assert config.behavior.lam == 0.95 and config.behavior.slow_critic_reg == 1.0
    assert out.metrics["replay_value_loss"] == pytest.approx(float(by_hand), rel=1e-5)


def test_the_agent_acts_on_the_observed_command_and_keeps_it_in_its_state():
    torch.manual_seed(0)
    config = command_config()
    agent = QWMAgent(config)
    obs = torch.randn(2, 48)
    action, state = agent.act(obs, torch.zeros(2, 10), deterministic=True)
    assert torch.equal(state["command"], obs[:, 9:12])
    # the same latent, another command: the actor's action changes (it reads the command directly)
    agent.actor_critic.actor.body[0].weight.data.normal_()
    feat = agent.world_model.rssm.feature(state)
    swapped = {**state, "command": state["command"].flip(0)}
    a = agent.actor_critic.policy(feat).mean
    b = agent.actor_critic.policy(agent.world_model.rssm.feature(swapped)).mean
    assert not torch.allclose(a, b)
    assert action.shape == (2, 12)


def test_a_train_step_with_relabelling_runs_and_updates_the_actor():
    torch.manual_seed(0)
    config = command_config(relabel=0.5)
    agent = QWMAgent(config)
    batch = batch_with_commands(config)
    batch["robot_index"] = torch.zeros(B, T, dtype=torch.long)
    before = [p.detach().clone() for p in agent.actor_critic.actor.parameters()]
    metrics = agent.train_step(batch)
    assert all(torch.isfinite(torch.tensor(v)) for k, v in metrics.items() if "ev" not in k and "acc" not in k)
    assert any(not torch.equal(a, p) for a, p in zip(before, agent.actor_critic.actor.parameters(), strict=True))


def test_the_trainer_sets_the_command_channels_from_the_observation_layout():
    from qwm_newton.learning.qwm_trainer import QWMTrainConfig, world_model_config

    on = world_model_config(QWMTrainConfig(preset="debug", command_input=True), 1, 0.02)
    off = world_model_config(QWMTrainConfig(preset="debug", command_input=False), 1, 0.02)
    assert on.command_channels == obs_channels("command") and off.command_channels is None
    relabel = world_model_config(
        QWMTrainConfig(preset="debug", command_input=True, overrides=("behavior.command_relabel=0.25",)), 1, 0.02
    )
    assert relabel.behavior.command_relabel == 0.25
    with pytest.raises(QwmInputError, match="needs command_channels"):
        world_model_config(
            QWMTrainConfig(preset="debug", command_input=False, overrides=("behavior.command_relabel=0.25",)), 1, 0.02
        )
    assert QWMTrainConfig().command_input  # the default since 2026-12-15


def test_a_run_that_predicted_the_command_resumes_only_with_no_command_input(tmp_path):
    from qwm_newton.learning.qwm_trainer import QWMTrainConfig, build_qwm_trainer

    def trainer(command_input: bool, resume: bool):
        cfg = QWMTrainConfig(preset="debug", num_envs=2, steps=40, seed=0, command_input=command_input)
        return build_qwm_trainer(("go1",), (), cfg, tmp_path / "run", resume=resume)

    old = trainer(False, False)
    old.collect()
    old.save()
    with pytest.raises(QwmInputError, match="--no-command-input"):
        trainer(True, True)
    resumed = trainer(False, True)
    assert resumed.wm_config.command_channels is None and resumed.env_steps == old.env_steps


def test_the_multi_gpu_relaunch_passes_the_command_input_choice_on():
    from qwm_newton.cli.train import _relaunch_argv

    def flags(value):
        argv = _relaunch_argv(command_input=value, gpus=2)
        return argv[argv.index("train") + 1 :]

    assert flags(True) == ["--command-input", "--gpus", "2"] and flags(False) == ["--no-command-input", "--gpus", "2"]
    assert flags(None) == ["--gpus", "2"]
