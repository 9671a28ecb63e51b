"""Body Transformer PPO (``bot-ppo``): the attention mask is the template's kinematic graph, masked layers keep
each joint's action local to its receptive field, training through rsl_rl learns, and the exports give the live
policy's actions."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import torch
from qwm_cli import invoke_qwm
from tensordict import TensorDict

from qwm_newton.errors import QwmInputError
from qwm_newton.learning.ppo import PRESETS, BoTConfig, PPOConfig, obs_groups, rsl_rl_train_cfg
from qwm_newton.robots import template as T

COHORT = ("go1", "spot")
TINY = PRESETS["tiny"]  # 8 envs x 4 steps per iteration; a BoT of width 16 with 2 layers (BoT-Mix)


def _parents_from_names() -> list[int]:
    """Parent node of each node, read off the joint names alone: node 0 is the base, node 1 + j joint j; a leg's
    first joint hangs on the base, each further joint on the joint before it in the same leg."""
    parents = [-1]
    previous: dict[str, int] = {}
    for j, name in enumerate(T.JOINT_NAMES):
        leg, kind = name.split("_", 1)
        assert (kind == "hip_abduction") == (leg not in previous), name
        parents.append(previous.get(leg, 0))
        previous[leg] = 1 + j
    return parents


def _distances(parents: list[int]) -> np.ndarray:
    """Graph distance between every two nodes of the tree given by ``parents`` (breadth-first search)."""
    n = len(parents)
    neighbours = [[k for k in range(n) if parents[i] == k or parents[k] == i] for i in range(n)]
    dist = np.full((n, n), -1)
    for start in range(n):
        dist[start, start] = 0
        frontier = [start]
        while frontier:
            reached = []
            for i in frontier:
                for k in neighbours[i]:
                    if dist[start, k] < 0:
                        dist[start, k] = dist[start, i] + 1
                        reached.append(k)
            frontier = reached
    return dist


def _model(bot: BoTConfig, readout: str = "joints", groups: tuple[str, ...] = ("policy",), output_dim: int = 12, std: float = 0.0):
    """A BoT actor (``joints``) or critic (``pool``) as rsl_rl builds it; ``std`` > 0 redraws every weight from
    N(0, std^2), so that the layers pass much between tokens (at the paper's initialisation, std 0.02 in most of
    the layers, a node three edges away moves an action by ~1e-6 through three masked layers)."""
    from rsl_rl.utils import resolve_class

    cfg = rsl_rl_train_cfg("bot-ppo", dataclasses.replace(PPOConfig(), bot=bot))["actor" if readout == "joints" else "critic"]
    model_class, kwargs = resolve_class(cfg)
    obs = TensorDict({"policy": torch.zeros(2, 48), "morphology": torch.zeros(2, 10)}, [2])
    torch.manual_seed(0)
    model = model_class(obs, {"x": list(groups)}, "x", output_dim, **kwargs).eval()
    if std > 0:
        with torch.no_grad():
            for param in model.body.parameters():
                param.normal_(0.0, std)
    return model


def _node_channels(node: int, with_mu: bool = False) -> list[int]:
    """The observation channels of ``node`` by the env's layout (lin vel 3, ang vel 3, gravity 3, command 3,
    joint pos 12, joint vel 12, last action 12), mu's 10 after them on the base."""
    if node == 0:
        return list(range(12)) + (list(range(48, 58)) if with_mu else [])
    j = node - 1
    return [12 + j, 24 + j, 36 + j]


def test_the_attention_mask_is_the_templates_kinematic_graph_with_self_loops():
    from qwm_newton.learning.ppo.bot import attention_mask, node_features, node_parents

    parents = _parents_from_names()
    assert parents == [-1, 0, 1, 2, 0, 4, 5, 0, 7, 8, 0, 10, 11]
    assert list(node_parents()) == parents
    expected = torch.eye(13, dtype=torch.bool)
    for child, parent in enumerate(parents):
        if parent >= 0:
            expected[child, parent] = expected[parent, child] = True
    assert torch.equal(attention_mask(), expected)
    assert int(attention_mask().sum()) == 13 + 2 * 12  # self-loops plus both directions of the 12 edges
    # the models carry it as the additive bias of their masked layers, BoT-Mix alternating masked and full
    model = _model(BoTConfig())
    assert torch.equal(model.body.mask_bias == 0, expected) and torch.isinf(model.body.mask_bias[~expected]).all()
    assert [layer.masked for layer in model.body.layers] == [True, False] * 4
    assert BoTConfig(layout="hard", num_layers=3).masked_layers() == (True, True, True)
    # and each node's token reads that node's channels of the observation
    assert [list(c) for c in node_features(10)] == [_node_channels(n, with_mu=True) for n in range(13)]


@pytest.mark.parametrize("masked_layers", [1, 2, 3])
def test_a_joints_action_depends_only_on_nodes_within_its_receptive_field(masked_layers):
    """BoT-Hard with L layers: the action of joint j changes with a node's observation iff the node is at most L
    edges from j's node (outside: bit for bit the same; inside, three layers deep, by > 1e-5 with these weights);
    one full-attention layer (BoT-Mix) makes every action depend on every node."""
    dist = _distances(_parents_from_names())
    for layout, layers in (("hard", masked_layers), ("mix", 2 * masked_layers)):
        model = _model(BoTConfig(embed_dim=16, num_heads=2, feedforward_dim=32, num_layers=layers, layout=layout), std=0.5)
        x = torch.randn(4, 48, generator=torch.Generator().manual_seed(1))
        with torch.no_grad():
            base = model.as_jit()(x)
            for node in range(13):
                moved = x.clone()
                moved[:, _node_channels(node)] += 1.0
                changed = (model.as_jit()(moved) - base).abs().amax(dim=0)  # [12]
                for j in range(12):
                    inside = layout == "mix" or dist[1 + j, node] <= masked_layers
                    if inside:
                        assert changed[j] > 1e-6, (layout, node, j, float(changed[j]))
                    else:
                        assert changed[j] == 0.0, (layout, node, j, float(changed[j]))


def test_mu_joins_the_base_token_only_with_the_switch():
    assert BoTConfig().use_mu is False
    off = PPOConfig()
    on = dataclasses.replace(off, bot=BoTConfig(use_mu=True))
    assert obs_groups("bot-ppo", off) == {"actor": ["policy"], "critic": ["policy"]}
    assert obs_groups("bot-ppo", on) == {"actor": ["policy", "morphology"], "critic": ["policy", "morphology"]}
    # one masked layer: mu reaches exactly the base's neighbours, the four hip abduction joints
    model = _model(BoTConfig(embed_dim=16, num_layers=1, layout="hard", use_mu=True), groups=("policy", "morphology"), std=0.5)
    assert model.body.tokenizer.base.in_features == 22
    x = torch.randn(3, 58, generator=torch.Generator().manual_seed(2))
    moved = x.clone()
    moved[:, 48:] += 1.0
    with torch.no_grad():
        changed = (model.as_jit()(moved) - model.as_jit()(x)).abs().amax(dim=0)
    hips = [name.endswith("_hip_abduction") for name in T.JOINT_NAMES]
    assert all(bool(c > 1e-4) for c, hip in zip(changed, hips) if hip)
    assert all(float(c) == 0.0 for c, hip in zip(changed, hips) if not hip)


def test_the_critic_pools_the_tokens_and_bad_configs_are_one_line_errors():
    critic = _model(BoTConfig(embed_dim=16, num_layers=2), readout="pool", output_dim=1)
    assert critic.as_jit()(torch.zeros(5, 48)).shape == (5, 1)
    for bad, message in (
        ({"embed_dim": 10, "num_heads": 4}, "does not divide"),
        ({"layout": "soft"}, "config field bot.layout must be 'mix' or 'hard', not 'soft'"),
        ({"num_layers": 0}, "num_layers must be a positive integer"),
    ):
        with pytest.raises(QwmInputError, match=message):
            BoTConfig(**bad)
    with pytest.raises(QwmInputError, match="unknown PPO config 'bot' key"):
        PPOConfig.from_dict({"bot": {"width": 3}})
    assert PPOConfig.from_dict(json.loads(json.dumps(TINY.to_dict()))) == TINY
    assert PPOConfig.from_dict({}).bot == BoTConfig()  # checkpoints from before bot-ppo


def _ppo_losses(alg, batch: dict) -> tuple[float, float]:
    """rsl_rl PPO's surrogate and (unclipped) value loss of the current actor and critic on a whole rollout."""
    with torch.no_grad():
        alg.actor(batch["obs"], stochastic_output=True)
        ratio = torch.exp(alg.actor.get_output_log_prob(batch["actions"]) - batch["log_prob"])
        clipped = torch.clamp(ratio, 1.0 - alg.clip_param, 1.0 + alg.clip_param)
        surrogate = torch.max(-batch["advantages"] * ratio, -batch["advantages"] * clipped).mean()
        value = (alg.critic(batch["obs"]).squeeze(-1) - batch["returns"]).pow(2).mean()
    return float(surrogate), float(value)


def test_a_ppo_update_lowers_the_loss_and_training_writes_a_checkpoint_of_the_actor(tmp_path):
    """One rollout of 8 envs x 4 steps on go1 and spot, then rsl_rl's PPO update (tiny preset: 2 epochs of 2
    mini-batches, the adaptive learning rate): on that rollout the surrogate loss falls from 0 (ratio 1, normalised
    advantages) below -0.03 and the value loss below 95 % of its start (measured over seeds 0-3: -0.08 to -0.11,
    and 52-85 %). Then two iterations through the runner: finite losses in TensorBoard and a checkpoint whose
    policy is the trained actor."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    from qwm_newton.learning.checkpoint import load_checkpoint
    from qwm_newton.learning.ppo import PPOTrainer, load_ppo_policy
    from qwm_newton.sim.env import EnvConfig, HeteroLocomotionEnv

    env = HeteroLocomotionEnv(EnvConfig(robots=COHORT, num_envs=8, seed=0))
    trainer = PPOTrainer("bot-ppo", env, TINY, tmp_path, cohort=COHORT, holdout=("anymal_d",), seed=0)
    alg = trainer.alg
    assert type(alg.actor).__name__ == "BoTModel" and type(alg.critic).__name__ == "BoTModel"

    obs = env.get_observations()
    alg.train_mode()
    with torch.inference_mode():
        for _ in range(TINY.num_steps_per_env):
            obs, rewards, dones, extras = env.step(alg.act(obs))
            alg.process_env_step(obs, rewards, dones, extras)
        alg.compute_returns(obs)
    st = alg.storage
    batch = {
        "obs": st.observations.flatten(0, 1).clone(),
        "actions": st.actions.flatten(0, 1).clone(),
        "log_prob": st.actions_log_prob.flatten(0, 1).squeeze(-1).clone(),
        "advantages": st.advantages.flatten(0, 1).squeeze(-1).clone(),
        "returns": st.returns.flatten(0, 1).squeeze(-1).clone(),
    }
    surrogate0, value0 = _ppo_losses(alg, batch)
    losses = alg.update()
    surrogate1, value1 = _ppo_losses(alg, batch)
    assert abs(surrogate0) < 1e-5 and np.isfinite(value0) and value0 > 0
    assert surrogate1 < -0.03 and value1 < 0.95 * value0, (surrogate0, surrogate1, value0, value1)
    assert all(np.isfinite(v) for v in losses.values()), losses

    path = trainer.train(steps=2 * 32)
    acc = EventAccumulator(str(next(tmp_path.glob("events.out.tfevents.*"))), size_guidance={"scalars": 0})
    acc.Reload()
    for tag in ("Loss/value", "Loss/surrogate", "Policy/mean_std"):
        values = [e.value for e in acc.Scalars(tag)]
        assert len(values) == 2 and all(np.isfinite(values)), (tag, values)
    ckpt = load_checkpoint(path)
    assert (ckpt.algo, ckpt.cohort, ckpt.holdout) == ("bot-ppo", list(COHORT), ["anymal_d"])
    assert PPOConfig.from_dict(ckpt.config["ppo"]).bot == TINY.bot
    policy, _ = load_ppo_policy(path)
    obs = env.get_observations().clone()
    obs["policy"] = torch.randn(obs["policy"].shape, generator=torch.Generator().manual_seed(3))
    with torch.inference_mode():
        assert torch.equal(policy(obs), alg.actor(obs))
    env.close()


def test_cli_trains_bot_ppo_on_the_cohort(tmp_path):
    """``qwm train --algo bot-ppo`` with the default (paper-size) Body Transformer: one iteration, a checkpoint
    that records the algorithm, the BoT config and the observation groups."""
    from qwm_newton.learning.checkpoint import latest_checkpoint, load_checkpoint

    out = tmp_path / "bot"
    args = ["train", "--algo", "bot-ppo", "--cohort", "go1", "--num-envs", "2", "--steps", "48", "--device", "cpu", "--out", str(out)]
    result = invoke_qwm(args)
    assert result.exit_code == 0, result.output
    ckpt = load_checkpoint(latest_checkpoint(out))
    assert ckpt.algo == "bot-ppo" and ckpt.cohort == ["go1"] and ckpt.counters["env_steps"] == 48
    assert PPOConfig.from_dict(ckpt.config["ppo"]).bot == BoTConfig()
    assert ckpt.config["obs_groups"] == {"actor": ["policy"], "critic": ["policy"]}
    assert ckpt.state["actor"]["body.layers.7.qkv.weight"].shape == (192, 64)  # 8 layers of width 64


@pytest.fixture(scope="module")
def bot_ckpt(tmp_path_factory):
    """A tiny-preset bot-ppo checkpoint trained on go1 and spot with a1 held out (32 env steps)."""
    from qwm_newton.learning.ppo import train_ppo

    return train_ppo("bot-ppo", COHORT, ("a1",), 4, 32, 0, "cpu", tmp_path_factory.mktemp("bot_ppo"), False, None, TINY)


def test_onnx_and_torchscript_match_the_training_policy(bot_ckpt, tmp_path):
    from export_roundtrip import (
        ATOL,
        ORT_RUNNER,
        TORCHSCRIPT_RUNNER,
        assert_close,
        check_metadata,
        record_episode,
        run_in_fresh_process,
    )

    from qwm_newton.eval.export import export_policy

    data_file, data, live = record_episode(bot_ckpt, tmp_path, "bot")
    onnx_actions, onnx_report = run_in_fresh_process(ORT_RUNNER, export_policy(bot_ckpt, tmp_path / "p.onnx"), data_file, tmp_path)
    ts_actions, ts_report = run_in_fresh_process(TORCHSCRIPT_RUNNER, export_policy(bot_ckpt, tmp_path / "p.pt"), data_file, tmp_path)
    assert_close(onnx_actions, live, "ONNX Runtime vs the training code")
    assert_close(ts_actions, live, "TorchScript vs the training code")
    assert_close(onnx_actions, ts_actions, "ONNX Runtime vs TorchScript")
    assert np.abs(live).max() > 100 * ATOL  # the actions are not all within the tolerance of zero
    check_metadata(onnx_report, ts_report, bot_ckpt, "bot-ppo")
    assert onnx_report["meta"]["inputs"] == ["obs", "mu"] and onnx_report["meta"]["outputs"] == ["action"]
    # BoTConfig.use_mu is off: the exported mu input is there (every export has the same signature) and unused
    np.savez(data_file, **dict(data, mu=-data["mu"]))
    flipped, _ = run_in_fresh_process(ORT_RUNNER, tmp_path / "p.onnx", data_file, tmp_path)
    np.testing.assert_array_equal(flipped, onnx_actions)


def test_eval_runs_a_bot_ppo_checkpoint(bot_ckpt):
    result = invoke_qwm(["eval", str(bot_ckpt), "--num-envs", "1", "--steps", "5", "--json"])
    assert result.exit_code == 0, result.output
    report = json.loads(result.output)
    assert report["algo"] == "bot-ppo" and [r["robot"] for r in report["robots"]] == ["a1"]  # the holdout
    assert report["robots"][0]["mean_episode_length"] > 0
