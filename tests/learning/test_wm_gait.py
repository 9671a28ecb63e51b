"""The policy's trot generator (``gait.kind=trot``): the joint targets it composes, the phase the agent keeps, the
phases imagination continues, and what the trainer stores."""

from __future__ import annotations

import dataclasses
import math

import pytest
import torch

from qwm_newton.errors import QwmInputError
from qwm_newton.learning.exploration import TrotNoise
from qwm_newton.learning.world_model import QWMAgent, preset
from qwm_newton.learning.world_model.config import GaitConfig, apply_overrides
from qwm_newton.learning.world_model.gait import TrotGenerator

DT = 0.02


def _config(**gait):
    cfg = preset("debug")
    return dataclasses.replace(cfg, gait=GaitConfig(kind="trot", control_dt=DT, **gait), command_channels=(9, 12))


def _trot_noise(n: int, amplitude: float, hz: float, direction: float, turn: float) -> TrotNoise:
    """TrotNoise with every env at phase 0 and the given direction and turn (its first draw made)."""
    noise = TrotNoise(torch.full((n,), amplitude), DT, (hz, hz), torch.Generator().manual_seed(0))
    noise.sample()
    noise.direction.fill_(direction)
    noise.turn.fill_(turn)
    noise._phase.zero_()
    return noise


@pytest.mark.parametrize(("u_knee", "u_turn", "direction", "turn"), [(0.0, 0.0, 1.0, 0.0), (-5.0, 0.0, -1.0, 0.0), (0.0, 0.3, 1.0, 0.3)])
def test_the_generator_is_trotnoise_s_trot_forward_backward_and_turning(u_knee, u_turn, direction, turn):
    # amplitude 2.5: u_k = -5 flips the knee's quarter-cycle lead into a lag (TrotNoise's backward trot); u_t is its turn
    gen = TrotGenerator(GaitConfig(kind="trot", hz=3.0, hip_amplitude=2.5, knee_amplitude=2.5, abduction_amplitude=0.0, control_dt=DT))
    assert gen.rate == pytest.approx(2.0 * math.pi * 3.0 * DT)
    noise = _trot_noise(3, 2.5, 3.0, direction, turn)
    out = torch.zeros(3, 15)
    out[:, 13], out[:, 14] = u_knee, u_turn
    for t in range(12):
        expected = noise.sample()
        assert torch.allclose(gen.joint_targets(out, torch.full((3,), t * gen.rate)), expected, atol=1e-5), t


def test_the_residual_adds_and_minus_the_amplitudes_switch_the_trot_off():
    gen = TrotGenerator(GaitConfig(kind="trot", hip_amplitude=0.5, knee_amplitude=2.5, abduction_amplitude=0.0, control_dt=DT))
    residual = torch.randn(5, 12)
    phase = torch.rand(5) * 2 * math.pi
    off = torch.cat([residual, torch.full((5, 1), -0.5), torch.full((5, 1), -2.5), torch.randn(5, 1)], -1)
    assert torch.allclose(gen.joint_targets(off, phase), residual, atol=1e-6)
    on = torch.cat([residual, torch.zeros(5, 3)], -1)
    keep = torch.tensor([True, False, True, False, False])
    held = gen.joint_targets(gen.at_own_amplitudes(off, keep), phase)  # --collect-gait-share: the kept rows trot again
    assert torch.allclose(held[keep], gen.joint_targets(on, phase)[keep], atol=1e-6)
    assert torch.allclose(held[~keep], residual[~keep], atol=1e-6)
    trot = gen.joint_targets(on, phase) - residual
    # the abduction joints never oscillate; diagonal legs (FL/RR) move together, side by side (FL/FR) opposite
    assert torch.all(trot[:, 0::3] == 0.0)
    assert torch.allclose(trot[:, 1], trot[:, 10], atol=1e-6) and torch.allclose(trot[:, 1], -trot[:, 4], atol=1e-6)
    assert float(trot.abs().max()) <= 2.5 + 1e-6


def test_config_checks_the_generator_s_settings():
    with pytest.raises(QwmInputError, match="gait.hz"):
        _config(hz=0.0)
    with pytest.raises(QwmInputError, match="gait.hip_amplitude"):
        _config(hip_amplitude=float("nan"))
    with pytest.raises(QwmInputError, match="gait.abduction_amplitude"):
        _config(abduction_amplitude=float("inf"))
    with pytest.raises(QwmInputError, match="gait.kind"):
        apply_overrides(preset("debug"), ["gait.kind=gallop"])
    with pytest.raises(QwmInputError, match="action_dim 12"):
        dataclasses.replace(preset("debug"), action_dim=8, gait=GaitConfig(kind="trot"))
    cfg = apply_overrides(preset("debug"), ["gait.kind=trot", "gait.hz=2.0"])
    assert cfg.policy_dim == 15 and cfg.policy_feat_dim == cfg.feat_dim + 2
    plain = preset("debug")
    assert plain.policy_dim == 12 and plain.policy_feat_dim == plain.feat_dim


def test_act_keeps_each_env_s_phase_from_its_episode_start_and_composes_the_joint_targets():
    torch.manual_seed(0)
    agent = QWMAgent(_config())
    ac, gen = agent.actor_critic, agent.actor_critic.gait
    obs, mu = torch.randn(3, 48), torch.randn(3, 10)
    state, phases = None, []
    for t in range(5):
        first = torch.tensor([t == 0, t == 0 or t == 3, t == 0])
        action, new_state = agent.act(obs, mu, state, first, deterministic=True)
        phase = new_state["gait_phase"]
        phases.append(phase.clone())
        mean = ac.policy(ac.policy_inputs(agent.world_model.rssm.feature(new_state), phase)).mean
        assert torch.allclose(action, gen.joint_targets(mean, phase), atol=1e-6)
        assert torch.equal(new_state["action"], action)  # the model filters with the joint targets taken
        state = new_state
    phases = torch.stack(phases)
    assert torch.allclose(phases[:, 0], torch.arange(5) * gen.rate, atol=1e-6)
    assert torch.allclose(phases[:, 1], torch.tensor([0, 1, 2, 0, 1]) * gen.rate, atol=1e-6)
    # near zero output, the initial policy trots: its knee targets swing at the knee amplitude
    assert float(action[:, 2::3].abs().max()) > 1.0


def test_imagination_continues_each_start_s_gait_and_steps_the_model_with_its_joint_targets():
    torch.manual_seed(1)
    agent = QWMAgent(_config())
    ac, wm, gen = agent.actor_critic, agent.world_model, agent.actor_critic.gait
    n, horizon = 4, ac.config.horizon
    start = wm.rssm.initial(n)
    start_phase = torch.tensor([0.0, 1.0, 3.0, 6.0])
    torch.manual_seed(5)
    feat, inputs, outputs, joint = ac.imagine_policy(wm, start, torch.zeros(n, 10), start_phase, lambda x: torch.zeros(x.shape[0], 15))
    phases = torch.remainder(start_phase + gen.rate * torch.arange(horizon + 1).unsqueeze(-1), 2 * math.pi)
    assert inputs.shape == (horizon + 1, n, feat.shape[-1] + 2)
    assert torch.allclose(inputs[..., :-2], feat) and torch.allclose(inputs[..., -2:], gen.clock(phases), atol=1e-5)
    assert torch.allclose(joint, gen.joint_targets(outputs, phases[:-1]), atol=1e-6)

    def replay(actions):  # the same latent draws (same seed), the given actions
        torch.manual_seed(5)
        state = start
        for t in range(horizon):
            state = wm.rssm.img_step(state, actions[t], torch.zeros(n, 10))
        return state["deter"]

    # the joint targets, not the actor's outputs, drove the model
    assert torch.allclose(replay(joint), feat[-1][..., : wm.rssm.deter], atol=1e-6)
    assert not torch.allclose(replay(outputs[..., :12]), feat[-1][..., : wm.rssm.deter], atol=1e-3)
    with pytest.raises(ValueError, match="gait phase"):
        ac.imagine_policy(wm, start, torch.zeros(n, 10), None, lambda x: torch.zeros(x.shape[0], 15))


def _batch(b=3, t=8, phase=True):
    batch = {
        "obs": torch.randn(b, t, 48), "action": torch.randn(b, t, 12), "reward": torch.randn(b, t),
        "tracking_reward": torch.zeros(b, t), "is_first": torch.zeros(b, t, dtype=torch.bool),
        "is_terminal": torch.zeros(b, t, dtype=torch.bool), "is_last": torch.zeros(b, t, dtype=torch.bool),
        "mu": torch.randn(b, t, 10), "robot_index": torch.zeros(b, t, dtype=torch.long),
    }
    if phase:
        batch["gait_phase"] = torch.rand(b, t) * 2 * math.pi
    return batch


@pytest.mark.parametrize("algorithm", ["dreamerv3", "ppo"])
def test_both_actor_critics_learn_with_the_generator_and_need_the_phases(algorithm):
    torch.manual_seed(2)
    cfg = _config()
    agent = QWMAgent(dataclasses.replace(cfg, behavior=dataclasses.replace(cfg.behavior, algorithm=algorithm)))
    before = [p.clone() for p in agent.actor_critic.actor.parameters()]
    metrics = agent.train_step(_batch())
    assert math.isfinite(metrics["behavior/actor_loss"])
    assert any(not torch.equal(a, b) for a, b in zip(before, agent.actor_critic.actor.parameters(), strict=True))
    with pytest.raises(KeyError, match="gait_phase"):
        agent.train_step(_batch(phase=False))


def test_the_trainer_stores_the_phases_and_its_collected_actions_trot(tmp_path):
    from qwm_newton.learning.qwm_trainer import QWMTrainConfig, QWMTrainer

    cfg = QWMTrainConfig(preset="debug", num_envs=4, steps=400, seed=1, train_ratio=32.0, overrides=("gait.kind=trot",))
    tr = QWMTrainer(("go1",), (), cfg, tmp_path)
    assert tr.wm_config.gait.control_dt == pytest.approx(tr.env.control_dt)
    for _ in range(40):
        tr.collect()
    data = tr.replay.data
    rate = tr.agent.actor_critic.gait.rate
    phase, first, last = data["gait_phase"][:, :40], data["is_first"][:, :40], data["is_last"][:, :40]
    steps = phase[:, 1:] - phase[:, :-1]
    inside = ~first[:, 1:] & ~last[:, :-1]
    assert torch.all(phase[first] == 0.0)
    assert torch.allclose(torch.remainder(steps[inside], 2 * math.pi), torch.full_like(steps[inside], rate), atol=1e-4)
    # the FL knee target follows cos(phase) (a quarter cycle ahead of its hip): the collected data carries the trot
    live = ~last
    knee, pattern = data["action"][:, :40, 2][live], torch.cos(phase[live])
    assert float(torch.corrcoef(torch.stack([knee, pattern]))[0, 1]) > 0.6
    metrics = tr.run_updates(2)
    assert math.isfinite(metrics["behavior/actor_loss"]) and math.isfinite(metrics["model/loss"])


def test_collect_gait_share_keeps_the_generator_s_trot_in_its_envs_when_the_actor_switches_it_off(tmp_path, monkeypatch):
    """--collect-gait-share S: in S of each robot's envs the collected actions keep the generator's amplitudes; an
    actor whose gait modulations cancel them (u_h = -A_h, u_k = -A_k) stands elsewhere but trots there."""
    from qwm_newton.learning.qwm_trainer import QWMTrainConfig, QWMTrainer

    cfg = QWMTrainConfig(preset="debug", num_envs=8, steps=400, seed=1, train_ratio=32.0, overrides=("gait.kind=trot",),
                         collect_gait_share=0.5)
    tr = QWMTrainer(("go1", "a1"), (), cfg, tmp_path)
    kept, robot_index = tr._kept_gait, tr.env.robot_index
    assert [int(kept[robot_index == r].sum()) for r in (0, 1)] == [2, 2]
    ac = tr.agent.actor_critic
    off = torch.zeros(15)
    off[12], off[13] = -ac.gait.hip_amplitude, -ac.gait.knee_amplitude

    def standing_actor(feat):  # the trot switched off, residual 0, nearly deterministic
        mean = off.to(feat.device).expand(*feat.shape[:-1], 15)
        return torch.distributions.Independent(torch.distributions.Normal(mean, torch.full_like(mean, 1e-4)), 1)

    monkeypatch.setattr(ac, "policy", standing_actor)
    tr.step_tracking()  # restart its sums
    actor_sums = torch.zeros(2, 3)
    for _ in range(40):
        fraction = tr.collect()["tracking_fraction"]
        for env in (~kept).nonzero().flatten().tolist():  # the actor's envs only
            actor_sums[robot_index[env]] += torch.cat([fraction[env], torch.ones(1)])
    logged = tr.step_tracking()
    for r, robot in enumerate(tr.env.robot_ids):  # tracking_step/* leaves the envs held at the trot out
        assert logged[f"tracking_step/{robot}/lin_vel"] == pytest.approx(float(actor_sums[r, 0] / actor_sums[r, 2]), rel=1e-5)
        assert logged[f"tracking_step/{robot}/yaw"] == pytest.approx(float(actor_sums[r, 1] / actor_sums[r, 2]), rel=1e-5)
    data = tr.replay.data
    live = ~data["is_last"][:, :40]
    knee, pattern = data["action"][:, :40, 2], torch.cos(data["gait_phase"][:, :40])
    for env in range(8):
        if kept[env]:  # the FL knee follows cos(phase) at the generator's amplitude
            r = float(torch.corrcoef(torch.stack([knee[env][live[env]], pattern[env][live[env]]]))[0, 1])
            assert r > 0.99 and float(knee[env][live[env]].abs().max()) > 0.5 * ac.gait.knee_amplitude
        else:  # the actor's own actions: the trot cancelled
            assert float(knee[env][live[env]].abs().max()) < 1e-2
    with pytest.raises(QwmInputError, match="needs a policy with the generator"):
        QWMTrainer(("go1",), (), dataclasses.replace(cfg, overrides=()), tmp_path / "no_gait")
    with pytest.raises(QwmInputError, match="collect_gait_share"):
        QWMTrainConfig(collect_gait_share=1.5)


def test_the_command_feedforward_trots_forward_backward_or_stands_with_the_commanded_vx():
    gen = TrotGenerator(GaitConfig(kind="trot", hz=3.0, hip_amplitude=2.5, knee_amplitude=2.5, abduction_amplitude=0.0, command_speed=0.5,
                                   backward_trot=True, control_dt=DT))
    zero = torch.zeros(3, 15)
    command = torch.tensor([[0.8, 0.3, 0.2], [-0.5, 0.0, 0.0], [0.0, 0.9, -0.4]])  # full forward, full backward, none
    noise = {d: _trot_noise(3, 2.5, 3.0, d, 0.0) for d in (1.0, -1.0)}
    for t in range(8):
        forward, backward = noise[1.0].sample(), noise[-1.0].sample()
        out = gen.joint_targets(zero, torch.full((3,), t * gen.rate), command)
        assert torch.allclose(out[0], forward[0], atol=1e-5) and torch.allclose(out[1], backward[1], atol=1e-5)
        assert torch.all(out[2] == 0.0)
    half = gen.joint_targets(zero, torch.full((1,), 1.0), torch.tensor([[0.25, 0.0, 0.0]]))
    assert torch.allclose(half, 0.5 * gen.joint_targets(zero[:1], torch.full((1,), 1.0), torch.tensor([[0.5, 0.0, 0.0]])), atol=1e-6)
    with pytest.raises(ValueError, match="pass it"):
        gen.joint_targets(zero, torch.zeros(3))
    with pytest.raises(QwmInputError, match="command_channels"):
        dataclasses.replace(preset("debug"), gait=GaitConfig(kind="trot", command_speed=0.5))


def test_the_abduction_swings_a_quarter_cycle_behind_the_hip_mirrored_left_to_right():
    gen = TrotGenerator(GaitConfig(kind="trot", hip_amplitude=1.0, knee_amplitude=2.5, abduction_amplitude=1.3, control_dt=DT))
    plain = TrotGenerator(GaitConfig(kind="trot", hip_amplitude=1.0, knee_amplitude=2.5, abduction_amplitude=0.0, control_dt=DT))
    phase = torch.linspace(0.0, 2 * math.pi, 33)[:-1]
    zero = torch.zeros(32, 15)
    out, base = gen.joint_targets(zero, phase), plain.joint_targets(zero, phase)
    assert torch.allclose(out[:, 1::3], base[:, 1::3]) and torch.allclose(out[:, 2::3], base[:, 2::3])  # hips, knees unchanged
    abd, hip = out[:, 0::3], out[:, 1::3]  # [phase, leg] in FL, FR, RL, RR
    assert float(abd.abs().max()) == pytest.approx(1.3, abs=1e-3)
    # FL and RR swing together (a diagonal pair) and so mirror each other's abduction (left +, right -)
    assert torch.allclose(abd[:, 0], -abd[:, 3], atol=1e-6) and torch.allclose(abd[:, 1], -abd[:, 2], atol=1e-6)
    # a quarter cycle behind the hip: the FL abduction at phi equals (1.3 / 1.0) times the FL hip at phi - pi / 2 ... with sign
    # -cos(phi) = sin(phi - pi / 2): the hip's pattern sin(phi) delayed by a quarter cycle
    delayed = torch.roll(hip[:, 0], 8)  # 8 of 32 samples = a quarter cycle later
    assert torch.allclose(abd[:, 0], 1.3 * delayed, atol=1e-5)
    # the turn scales it with the rest of the pattern: a left turn widens the left legs' swing
    turn = zero.clone()
    turn[:, 14] = 0.5
    assert torch.allclose(gen.joint_targets(turn, phase)[:, 0], 1.5 * out[:, 0], atol=1e-6)


def test_by_default_a_backward_command_stands_and_a_forward_one_scales_the_whole_trot():
    gen = TrotGenerator(GaitConfig(kind="trot", command_speed=0.5, control_dt=DT))
    zero = torch.zeros(4, 15)
    command = torch.tensor([[-0.8, 0.0, 0.0], [-0.1, 0.4, 0.0], [0.25, 0.0, 0.0], [0.5, 0.0, 0.0]])
    for t in range(6):
        out = gen.joint_targets(zero, torch.full((4,), 0.3 + t * gen.rate), command)
        assert torch.all(out[:2] == 0.0)  # backward commands: the generator stands
        assert torch.allclose(out[2], 0.5 * out[3], atol=1e-6) and float(out[3, 0::3].abs().max()) > 0.1  # abduction too
    both = TrotGenerator(GaitConfig(kind="trot", command_speed=0.5, backward_trot=True, control_dt=DT))
    back = both.joint_targets(zero, torch.full((4,), 0.3), command)
    assert float(back[0, 2::3].abs().max()) > 1.0  # with backward_trot the knees swing for a backward command
    assert torch.all(back[0, 0::3] == 0.0)  # and the abduction stays still (the backward trots measured fell with it)


def test_the_abduction_takes_the_yaw_rocking_out_of_go1_s_open_loop_trot():
    # the physical fact the default rests on (session 23's grid): at a held 0.5 m/s the trot without abduction rocks
    # the base in yaw at the stride frequency (std ~0.5 rad/s); the default abduction cuts that to ~0.1, at no cost in vx
    import numpy as np

    from qwm_newton.sim.env import EnvConfig, HeteroLocomotionEnv
    from qwm_newton.sim.observation import obs_channels

    n, vx_channel, ang_vel_z = 6, obs_channels("lin_vel")[0], obs_channels("ang_vel")[0] + 2
    env = HeteroLocomotionEnv(EnvConfig(robots=("go1",), num_envs=n, seed=0, device="cpu", observation_noise=False))
    held = np.tile(np.array([[0.5, 0.0, 0.0]], np.float32), (n, 1))
    result = {}
    for abduction in (0.0, 1.3):
        gen = TrotGenerator(GaitConfig(kind="trot", abduction_amplitude=abduction, control_dt=env.control_dt))
        phase = 2 * math.pi * torch.rand(n, generator=torch.Generator().manual_seed(0))
        yaw_rate, vx = [], []
        with torch.no_grad():
            for t in range(160):
                env.set_commands(held)
                env.step(gen.joint_targets(torch.zeros(n, 15), phase))
                phase = gen.advance(phase)
                if t >= 60:
                    obs = env.get_observations()["policy"]
                    yaw_rate.append(obs[:, ang_vel_z].clone())
                    vx.append(obs[:, vx_channel].clone())
        yaw_rate, vx = torch.stack(yaw_rate), torch.stack(vx)
        result[abduction] = (float(yaw_rate.std(0).mean()), float(vx.mean()))
    (rock_plain, vx_plain), (rock_abd, vx_abd) = result[0.0], result[1.3]
    assert rock_plain > 0.3 and rock_abd < 0.5 * rock_plain, result
    assert vx_abd > 0.35 and vx_plain > 0.35, result


def test_act_feeds_the_observed_command_forward():
    torch.manual_seed(3)
    agent = QWMAgent(_config(command_speed=0.5))
    obs, mu = torch.randn(2, 48), torch.randn(2, 10)
    obs[:, 9:12] = torch.tensor([[0.5, 0.0, 0.0], [0.0, 0.0, 0.0]])  # the command channels (command_channels (9, 12))
    ac = agent.actor_critic
    action, state = agent.act(obs, mu, deterministic=True)
    mean = ac.policy(ac.policy_inputs(agent.world_model.rssm.feature(state), state["gait_phase"])).mean
    assert torch.allclose(action, ac.gait.joint_targets(mean, state["gait_phase"], obs[:, 9:12]), atol=1e-6)
    # at phase 0 the knees sit at their amplitude (cos 0) for the forward command, at ~0 (the actor's ~0 output) for none
    assert float(action[0, 2::3].abs().mean()) > 1.5 > 0.5 > float(action[1, 2::3].abs().mean())


def test_a_shaped_generator_scales_the_pattern_not_the_residual_per_robot():
    cfg = GaitConfig(kind="trot", hip_amplitude=1.0, knee_amplitude=2.5, abduction_amplitude=1.3, control_dt=DT)
    shaped, plain = TrotGenerator(cfg), TrotGenerator(dataclasses.replace(cfg, robot_shape=False))
    out = torch.cat([torch.randn(4, 12), 0.3 * torch.randn(4, 3)], -1)
    phase = torch.rand(4) * 2 * math.pi
    shape = torch.stack([torch.ones(12), torch.full((12,), 2.5), torch.tensor([1.0, 1, 1, 1, 1, 1, 1, 1, -1, 1, 1, -1]), torch.ones(12)])
    pattern = plain.joint_targets(out, phase) - out[:, :12]
    assert torch.allclose(shaped.joint_targets(out, phase, shape=shape) - out[:, :12], pattern * shape, atol=1e-6)
    assert torch.allclose(shaped.joint_targets(out, phase), plain.joint_targets(out, phase))  # None: Go1's all ones
    assert torch.allclose(plain.joint_targets(out, phase, shape=shape), plain.joint_targets(out, phase))  # off: ignored
    assert float(pattern[1].abs().max()) > 0.5  # the comparison is not between zeros


def test_the_trainer_shapes_each_robot_s_trot_in_collection_and_in_imagination(tmp_path):
    from qwm_newton.learning.qwm_trainer import QWMTrainConfig, QWMTrainer

    cfg = QWMTrainConfig(preset="debug", num_envs=4, steps=400, seed=1, train_ratio=32.0, overrides=("gait.kind=trot",))
    tr = QWMTrainer(("go1", "spot"), (), cfg, tmp_path)
    spot = tr.env.robot_index == tr.env.robot_ids.index("spot")
    assert bool(spot.any()) and bool((~spot).any())
    # Spot: 2.5 of its action units per Go1 unit (on the hips times 0.977 for its servo, a little faster than Go1's)
    knees = torch.arange(12) % 3 == 2
    assert torch.allclose(tr.env.gait_shape[spot][:, knees], torch.tensor(2.5)) and torch.allclose(tr.env.gait_shape[~spot], torch.tensor(1.0))
    assert torch.allclose(tr.env.gait_shape[spot][:, 1::3], torch.tensor(2.4432), atol=1e-3)
    for _ in range(40):
        tr.collect()
    # Spot's knee targets swing 2.5 times as many of its own action units as Go1's (the same angles): the FL knee's
    # regression on cos(phase) (its pattern, a quarter cycle ahead of the hip) is the knee amplitude 2.5 on Go1 and
    # 6.25 on Spot; the actor's sampled residual and amplitude changes average out of it
    data = tr.replay.data
    live = ~data["is_last"][:, :40]

    def slope(envs):
        knee, pattern = data["action"][envs, :40, 2][live[envs]], torch.cos(data["gait_phase"][envs, :40][live[envs]])
        centred = pattern - pattern.mean()
        return float((knee * centred).sum() / (centred * centred).sum())

    assert slope(~spot) == pytest.approx(2.5, rel=0.3) and slope(spot) == pytest.approx(2.5 * 2.5, rel=0.3)
    seen = {}
    train_step = tr.agent.train_step

    def spy(batch):
        seen.update(batch)
        return train_step(batch)

    tr.agent.train_step = spy
    metrics = tr.run_updates(1)
    assert math.isfinite(metrics["behavior/actor_loss"])
    rows = seen["robot_index"].long()
    assert torch.equal(seen["gait_shape"], torch.as_tensor(tr.env.gait_shape_by_robot)[rows])
