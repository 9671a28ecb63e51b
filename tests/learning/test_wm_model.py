"""World model, RSSM, ablations and the agent (debug preset, CPU)."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from qwm_newton.errors import QwmInputError
from qwm_newton.learning.world_model import ABLATIONS, PRESETS, QWMAgent, WorldModel, WorldModelConfig, preset
from qwm_newton.learning.world_model.config import OptimConfig

B, T = 4, 8


def synthetic_batch(config: WorldModelConfig, seed: int = 0) -> dict[str, torch.Tensor]:
    """A fixed batch with smooth observations, two robots and one episode start mid-sequence."""
    generator = torch.Generator().manual_seed(seed)
    time = torch.arange(T, dtype=torch.float32)
    phase = torch.rand(B, 1, 1, generator=generator) * 6.28
    obs = torch.sin(time.view(1, T, 1) * 0.7 + phase + torch.arange(config.obs_dim) * 0.1)
    action = torch.cos(time.view(1, T, 1) * 0.5 + phase + torch.arange(config.action_dim) * 0.3)
    robot_index = torch.tensor([0, 1, 0, 1]).view(B, 1).expand(B, T)
    mu = torch.stack([torch.linspace(-1, 1, config.mu_dim), torch.linspace(1, -1, config.mu_dim)])[robot_index]
    is_first = torch.zeros(B, T, dtype=torch.bool)
    is_first[:, 0] = True
    is_first[2, 5] = True
    is_terminal = torch.zeros(B, T, dtype=torch.bool)
    is_terminal[2, 4] = True
    reward = obs[..., 0] * torch.where(robot_index == 0, 1.0, 100.0)
    return {
        "obs": obs,
        "action": action,
        "reward": reward,
        "is_first": is_first,
        "is_terminal": is_terminal,
        "is_last": is_terminal.clone(),
        "robot_index": robot_index,
        "mu": mu,
    }


def debug(ablation: str = "full", **optim) -> WorldModelConfig:
    config = preset("debug", ablation)
    return dataclasses.replace(config, optim=dataclasses.replace(config.optim, **optim)) if optim else config


def test_presets_have_paper_sizes_and_round_trip_through_dict():
    paper = preset("paper")
    assert (paper.obs_dim, paper.mu_dim, paper.action_dim) == (48, 10, 12)
    assert (paper.encoder.proprio_units, paper.encoder.proprio_layers) == (1024, 5)
    assert (paper.encoder.morph_units, paper.encoder.morph_layers, paper.encoder.fusion_units) == (512, 2, 1024)
    assert (paper.rssm.deter, paper.rssm.stoch, paper.rssm.classes, paper.rssm.unimix) == (512, 32, 32, 0.01)
    assert paper.feat_dim == 1536
    assert (paper.heads.reward_layers, paper.heads.cont_layers, paper.heads.num_bins) == (4, 2, 255)
    assert (paper.behavior.actor_layers, paper.behavior.critic_layers) == (3, 3)
    assert (paper.behavior.min_std, paper.behavior.max_std) == (0.1, 2.0)
    model = WorldModel(paper)
    assert model.encoder.fusion[0].in_features == 1536
    assert model.rssm.img_in[0].in_features == 1024 + 12 + 10
    assert model.rssm.post_net[0][0].in_features == 512 + 1024
    for name in PRESETS:
        config = preset(name)
        assert WorldModelConfig.from_dict(config.to_dict()) == config
    with pytest.raises(QwmInputError):
        preset("huge")
    with pytest.raises(QwmInputError):
        WorldModelConfig.from_dict({"rssm": {"deterr": 3}})
    for bad in (-1e-4, float("nan")):
        with pytest.raises(QwmInputError, match="entropy_coef must be a non-negative number"):
            WorldModelConfig.from_dict({"behavior": {"entropy_coef": bad}})


def test_shapes_and_dtypes_through_every_module():
    torch.manual_seed(0)
    config = debug()
    model = WorldModel(config)
    batch = synthetic_batch(config)
    rssm = model.rssm
    embed = model.encoder(batch["obs"], batch["mu"])
    assert embed.shape == (B, T, config.encoder.fusion_units) and embed.dtype == torch.float32
    post, prior = model.observe(batch)
    for state in (post, prior):
        assert state["deter"].shape == (B, T, config.rssm.deter)
        assert state["stoch"].shape == (B, T, config.rssm.stoch, config.rssm.classes)
        assert state["logits"].shape == state["stoch"].shape
        assert all(value.dtype == torch.float32 for value in state.values())
    feat = rssm.feature(post)
    assert feat.shape == (B, T, config.feat_dim)
    assert model.decoder(feat).shape == (B, T, config.obs_dim)
    assert model.reward_head(feat).shape == (B, T, config.heads.num_bins)
    assert model.reward_head.mean(feat).shape == (B, T)
    assert model.cont_head.prob(feat).shape == (B, T)
    start = {key: value[:, -1] for key, value in post.items()}
    step = rssm.img_step(start, torch.zeros(B, config.action_dim), batch["mu"][:, -1])
    assert step["deter"].shape == (B, config.rssm.deter)
    states, actions = rssm.imagine(lambda f: torch.zeros(f.shape[0], config.action_dim), start, batch["mu"][:, -1], 5)
    assert states["stoch"].shape == (6, B, config.rssm.stoch, config.rssm.classes)
    assert actions.shape == (5, B, config.action_dim)
    assert torch.equal(states["deter"][0], start["deter"])
    out = model.loss(batch)
    assert out.loss.dim() == 0 and torch.isfinite(out.loss)
    assert {"loss", "decoder", "reward", "cont", "dyn", "rep", "kl"} <= set(out.metrics)
    assert all(isinstance(value, float) for value in out.metrics.values())
    assert out.metrics["dyn"] >= config.rssm.kl_free_bits and out.metrics["rep"] >= config.rssm.kl_free_bits
    assert not out.posterior["deter"].requires_grad
    predicted = model.open_loop(batch, context=3)
    assert predicted["obs"].shape == (B, T - 3, config.obs_dim)
    assert predicted["reward"].shape == (B, T - 3)


def test_fresh_reward_head_predicts_zero_and_mu_may_be_per_sequence():
    torch.manual_seed(0)
    config = debug()
    model = WorldModel(config)
    batch = synthetic_batch(config)
    post, _ = model.observe(batch, sample=False)
    assert model.reward_head.mean(model.rssm.feature(post)).abs().max() < 1e-6
    per_sequence = {**batch, "mu": batch["mu"][:, 0]}
    post_seq, _ = model.observe(per_sequence, sample=False)
    assert torch.allclose(post_seq["deter"], post["deter"])
    open_seq = model.open_loop(per_sequence, context=3)
    open_step = model.open_loop(batch, context=3)
    assert torch.allclose(open_seq["obs"], open_step["obs"]) and torch.allclose(open_seq["reward"], open_step["reward"])


def test_observe_resets_state_where_is_first():
    torch.manual_seed(0)
    config = debug()
    model = WorldModel(config)
    batch = synthetic_batch(config)
    tail = {key: value[:, 5:] for key, value in batch.items()}
    tail["is_first"] = torch.ones_like(tail["is_first"][:, :1]).expand(-1, T - 5).clone()
    tail["is_first"][:, 1:] = batch["is_first"][:, 6:]
    joined = {key: value.clone() for key, value in batch.items()}
    joined["is_first"][:, 5] = True
    post_joined, _ = model.observe(joined, sample=False)
    post_tail, _ = model.observe(tail, sample=False)
    assert torch.allclose(post_joined["deter"][:, 5:], post_tail["deter"], atol=1e-6)
    assert torch.equal(post_joined["stoch"][:, 5:], post_tail["stoch"])
    # a reset at step 5 differs from carrying the history through it
    carried, _ = model.observe(batch, sample=False)
    assert not torch.allclose(carried["deter"][0, 5], post_joined["deter"][0, 5])


def test_observe_equals_obs_step_by_step():
    """observe's batched prior (computed after the loop) is the prior obs_step gives at every step."""
    torch.manual_seed(0)
    config = debug()
    rssm = WorldModel(config).rssm
    embed = torch.randn(B, T, rssm.post_net[0][0].in_features - config.rssm.deter)
    prev_action = torch.randn(B, T, config.action_dim)
    mu = torch.randn(B, config.mu_dim)
    is_first = torch.zeros(B, T, dtype=torch.bool)
    is_first[:, 0] = True
    is_first[1, 4] = True
    post, prior = rssm.observe(embed, prev_action, mu, is_first, sample=False)
    state = rssm.initial(B)
    for t in range(T):
        state, step_prior = rssm.obs_step(state, prev_action[:, t], embed[:, t], mu, is_first[:, t], sample=False)
        for key in ("deter", "stoch", "logits"):
            torch.testing.assert_close(post[key][:, t], state[key])
            torch.testing.assert_close(prior[key][:, t], step_prior[key])


def _mu_gradient(model: WorldModel, batch: dict[str, torch.Tensor]) -> torch.Tensor | None:
    mu = batch["mu"].clone().requires_grad_(True)
    loss = model.loss({**batch, "mu": mu}).loss
    (grad,) = torch.autograd.grad(loss, mu, allow_unused=True)
    return grad


def test_gradients_reach_both_towers_and_the_mu_path_into_the_gru():
    torch.manual_seed(0)
    config = debug()
    model = WorldModel(config)
    batch = synthetic_batch(config)
    model.loss(batch).loss.backward()
    assert model.encoder.proprio_tower[0].weight.grad.abs().sum() > 0
    assert model.encoder.morph_tower[0].weight.grad.abs().sum() > 0
    mu_columns = model.rssm.img_in[0].weight.grad[:, -config.mu_dim :]
    assert mu_columns.abs().sum() > 0
    assert model.rssm.gru.weight_ih.grad.abs().sum() > 0
    model.zero_grad()
    grad = _mu_gradient(model, batch)
    assert grad is not None and grad.abs().sum() > 0
    # the RSSM path alone: gradient of the GRU state w.r.t. mu with the embedding held fixed
    embed = model.encoder(batch["obs"], batch["mu"]).detach()
    mu = batch["mu"].clone().requires_grad_(True)
    post, _ = model.rssm.observe(embed, batch["action"], mu, batch["is_first"])
    (grad_rssm,) = torch.autograd.grad(post["deter"].sum(), mu, allow_unused=True)
    assert grad_rssm is not None and grad_rssm.abs().sum() > 0


def test_ablations_remove_the_mu_paths_exactly():
    torch.manual_seed(0)
    batch = synthetic_batch(debug())
    stoch_flat = debug().rssm.stoch * debug().rssm.classes

    no_pme = WorldModel(debug("wo_pme"))
    assert no_pme.encoder.morph_tower is None
    assert no_pme.rssm.img_in[0].in_features == stoch_flat + 12
    assert _mu_gradient(no_pme, batch) is None
    without_mu = {key: value for key, value in batch.items() if key != "mu"}
    assert torch.isfinite(no_pme.loss(without_mu).loss)

    no_encoder = WorldModel(debug("wo_encoder_conditioning"))
    assert no_encoder.encoder.morph_tower is None
    assert no_encoder.encoder.fusion[0].in_features == debug().encoder.proprio_units
    mu = batch["mu"].clone().requires_grad_(True)
    embed = no_encoder.encoder(batch["obs"], mu)
    assert torch.autograd.grad(embed.sum(), mu, allow_unused=True)[0] is None
    assert _mu_gradient(no_encoder, batch).abs().sum() > 0  # mu still reaches the GRU

    no_rssm = WorldModel(debug("wo_rssm_conditioning"))
    assert no_rssm.rssm.img_in[0].in_features == stoch_flat + 12
    embed = no_rssm.encoder(batch["obs"], batch["mu"]).detach()
    mu = batch["mu"].clone().requires_grad_(True)
    post, _ = no_rssm.rssm.observe(embed, batch["action"], mu, batch["is_first"])
    assert torch.autograd.grad(post["deter"].sum(), mu, allow_unused=True)[0] is None
    assert _mu_gradient(no_rssm, batch).abs().sum() > 0  # mu still reaches the encoder

    dreamer = QWMAgent(debug("dreamerv3"))
    assert dreamer.reward_normalizer is None and not dreamer.world_model.uses_mu
    metrics = dreamer.train_step({key: value for key, value in batch.items() if key not in ("mu", "robot_index")})
    assert not any(key.startswith("arn/") for key in metrics)
    assert ABLATIONS["dreamerv3"].encoder_uses_mu is False and ABLATIONS["dreamerv3"].rssm_uses_mu is False


def test_world_model_loss_decreases_on_a_fixed_batch():
    torch.manual_seed(0)
    agent = QWMAgent(debug(world_model_lr=3e-3))
    batch = synthetic_batch(agent.config)
    losses = [agent.train_step(batch)["model/loss"] for _ in range(25)]
    assert all(torch.isfinite(torch.tensor(losses)))
    assert sum(losses[-5:]) / 5 < 0.7 * sum(losses[:5]) / 5


def test_arn_normalises_the_rewards_the_model_sees():
    torch.manual_seed(0)
    agent = QWMAgent(debug())
    batch = synthetic_batch(agent.config)
    batch["is_first"][:, 1:] = False
    batch["reward"] = torch.linspace(-1.0, 2.0, T) * torch.where(batch["robot_index"] == 0, 1.0, 100.0)
    metrics = agent.train_step(batch)
    scales = agent.reward_normalizer.scale
    assert metrics["arn/scale_1"] == pytest.approx(scales[1].item())
    assert scales[1] / scales[0] == pytest.approx(100.0, rel=1e-4)
    assert agent.reward_normalizer.count.tolist()[:3] == [1, 1, 0]


def _assert_same_state(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor]) -> None:
    assert a.keys() == b.keys()
    for key in a:
        assert torch.equal(a[key], b[key]), key


def test_state_dict_round_trip_gives_the_same_next_update(tmp_path):
    from safetensors.torch import load_file, save_file

    batch = synthetic_batch(debug())
    torch.manual_seed(0)
    original = QWMAgent(debug())
    for _ in range(2):
        original.train_step(batch)
    state = original.state_dict()
    assert all(isinstance(value, torch.Tensor) for value in state.values())
    assert any(key.startswith("optimizer.world_model.") and key.endswith("exp_avg") for key in state)
    save_file(state, str(tmp_path / "agent.safetensors"))
    torch.save(state, tmp_path / "agent.pt")
    loaded = (load_file(str(tmp_path / "agent.safetensors")), torch.load(tmp_path / "agent.pt", weights_only=True))
    for loaded_state in loaded:
        torch.manual_seed(123)
        restored = QWMAgent(debug())
        restored.load_state_dict(loaded_state)
        _assert_same_state(restored.state_dict(), state)
    torch.manual_seed(7)
    original_metrics = original.train_step(batch)
    torch.manual_seed(7)
    restored_metrics = restored.train_step(batch)
    assert original_metrics == restored_metrics
    _assert_same_state(original.state_dict(), restored.state_dict())
    assert restored.train_steps == 3


def test_loading_a_foreign_checkpoint_raises_input_error():
    torch.manual_seed(0)
    state = QWMAgent(preset("debug", "wo_pme")).state_dict()
    with pytest.raises(QwmInputError):
        QWMAgent(debug()).load_state_dict(state)
    broken = QWMAgent(debug()).state_dict()
    broken["surprise"] = torch.zeros(1)
    with pytest.raises(QwmInputError):
        QWMAgent(debug()).load_state_dict(broken)


def test_act_filters_per_env_and_resets_on_is_first():
    torch.manual_seed(0)
    agent = QWMAgent(debug())
    config = agent.config
    obs = torch.randn(3, config.obs_dim)
    mu = torch.rand(3, config.mu_dim) * 2 - 1
    action, state = agent.act(obs, mu, deterministic=True)
    assert action.shape == (3, config.action_dim)
    assert set(state) == {"deter", "stoch", "logits", "action"}
    assert torch.equal(state["action"], action)
    action2, state2 = agent.act(obs, mu, state, torch.tensor([True, False, False]), deterministic=True)
    assert torch.allclose(action2[0], action[0]) and torch.allclose(state2["deter"][0], state["deter"][0])
    assert not torch.allclose(state2["deter"][1], state["deter"][1])
    sampled, _ = agent.act(obs, mu, state)
    assert sampled.shape == (3, config.action_dim) and not torch.equal(sampled, action2)


def test_dynamics_actor_gradient_and_bf16_flag_train():
    torch.manual_seed(0)
    config = debug(bf16_autocast=True)
    config = dataclasses.replace(config, behavior=dataclasses.replace(config.behavior, actor_gradient="dynamics"))
    agent = QWMAgent(config)
    batch = synthetic_batch(config)
    before = [p.clone() for p in agent.actor_critic.actor.parameters()]
    for _ in range(2):
        metrics = agent.train_step(batch)
    assert all(torch.isfinite(torch.tensor(value)) for value in metrics.values())
    moved = [not torch.equal(a, b) for a, b in zip(before, agent.actor_critic.actor.parameters(), strict=True)]
    assert any(moved)
    assert isinstance(agent.config.optim, OptimConfig)


def test_action_clip_bounds_the_action_the_rssm_sees():
    torch.manual_seed(0)
    base = debug()
    mu = torch.zeros(2, base.mu_dim)
    for clip in (None, 1.5):
        model = WorldModel(dataclasses.replace(base, rssm=dataclasses.replace(base.rssm, action_clip=clip)))
        start = model.rssm.initial(2)
        large = model.rssm.img_step(start, torch.full((2, base.action_dim), 9.0), mu, sample=False)
        edge = model.rssm.img_step(start, torch.full((2, base.action_dim), 1.5), mu, sample=False)
        assert torch.equal(large["deter"], edge["deter"]) == (clip is not None)


def test_compiled_rssm_steps_give_the_same_update():
    """compile_rssm (dynamo tracing; the eager backend on CPU) changes nothing numerically."""
    batch = synthetic_batch(debug())
    torch.manual_seed(0)
    plain = QWMAgent(debug())
    compiled = QWMAgent(debug())
    compiled.load_state_dict(plain.state_dict())
    compiled.compile_rssm(backend="eager")
    assert compiled.world_model.rssm.img_step is not plain.world_model.rssm.img_step
    assert compiled.world_model.rssm.post_step is not plain.world_model.rssm.post_step
    torch.manual_seed(3)
    a = plain.train_step(batch)
    torch.manual_seed(3)
    b = compiled.train_step(batch)
    assert a == pytest.approx(b, rel=1e-5, abs=1e-6)


def test_compiled_world_model_loss_gives_the_same_update():
    """compile_world_model traces the whole loss as one graph (eager backend on CPU): same numbers."""
    import torch._dynamo as dynamo

    batch = synthetic_batch(debug())
    torch.manual_seed(0)
    plain = QWMAgent(debug())
    explained = dynamo.explain(plain.world_model.loss_terms)(batch)
    assert explained.graph_break_count == 0
    compiled = QWMAgent(debug())
    compiled.load_state_dict(plain.state_dict())
    compiled.compile_world_model(backend="eager")
    torch.manual_seed(3)
    a = plain.train_step(batch)
    torch.manual_seed(3)
    b = compiled.train_step(batch)
    assert a == pytest.approx(b, rel=1e-5, abs=1e-6)


def test_cont_terminal_weight_scales_the_terminal_steps_loss_and_makes_rare_falls_predicted():
    """heads.cont_terminal_weight w multiplies the continuation loss of the terminal steps by w (live steps: 1).
    With terminals at 1 % of the steps, the unweighted head still says "continues" on all of them after a short
    fit, while w = 50 (about the live / terminal ratio) predicts most of them."""
    from qwm_newton.learning.world_model.networks import ContinuationHead

    torch.manual_seed(0)
    feat = torch.randn(4096, 8)
    cont = (feat[:, 0] < 2.33).float()  # P(x > 2.33) = 1 %: the "fallen" states
    head = ContinuationHead(8, 32, 1)
    plain, _ = head.fit(feat, cont)
    weighted, _ = head.fit(feat, cont, terminal_weight=7.0)
    terminal = cont < 0.5
    assert torch.allclose(weighted[terminal], 7.0 * plain[terminal]) and torch.equal(weighted[~terminal], plain[~terminal])
    from qwm_newton.learning.world_model.config import apply_overrides

    assert apply_overrides(preset("debug"), ("heads.cont_terminal_weight=20",)).heads.cont_terminal_weight == 20.0
    for bad in ("0", "-1", "inf", "nan"):
        with pytest.raises(QwmInputError, match="cont_terminal_weight"):
            apply_overrides(preset("debug"), (f"heads.cont_terminal_weight={bad}",))

    def terminal_accuracy(weight: float) -> tuple[float, float]:
        torch.manual_seed(1)
        head = ContinuationHead(8, 32, 1)
        optim = torch.optim.Adam(head.parameters(), lr=1e-3)
        for _ in range(150):
            loss, _ = head.fit(feat, cont, terminal_weight=weight)
            optim.zero_grad()
            loss.mean().backward()
            optim.step()
        mode = head.mode(feat)
        return float((mode[terminal] == 0.0).float().mean()), float((mode[~terminal] == 1.0).float().mean())

    assert terminal_accuracy(1.0)[0] < 0.2
    on_terminal, on_live = terminal_accuracy(50.0)
    assert on_terminal > 0.8 and on_live > 0.9  # not "everything ends"
