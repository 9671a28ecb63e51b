"""Sequence replay: layout, episode boundaries, ring wrap-around and checkpointing."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from qwm_newton.learning.replay import STEP_KEYS, SequenceReplay

OBS, ACT, MU = 5, 3, 2


def make_step(num: int, **overrides) -> dict[str, torch.Tensor]:
    step = {
        "obs": torch.zeros(num, OBS),
        "action": torch.zeros(num, ACT),
        "reward": torch.zeros(num),
        "tracking_reward": torch.zeros(num),
        "is_first": torch.zeros(num, dtype=torch.bool),
        "is_terminal": torch.zeros(num, dtype=torch.bool),
        "is_last": torch.zeros(num, dtype=torch.bool),
        "robot_index": torch.zeros(num, dtype=torch.long),
        "mu": torch.zeros(num, MU),
    }
    step.update(overrides)
    return step


def fill_with_episodes(replay: SequenceReplay, steps: int, seed: int) -> None:
    """Random-length episodes per env; obs[0] = global episode id, obs[1] = step within the episode."""
    generator = torch.Generator().manual_seed(seed)
    num = replay.num_envs
    episode = torch.arange(num, dtype=torch.float32)
    t_in_episode = torch.zeros(num)
    remaining = torch.randint(2, 9, (num,), generator=generator)
    next_episode = float(num)
    for _ in range(steps):
        first = t_in_episode == 0
        last = remaining == 1
        terminal = last & (torch.rand(num, generator=generator) < 0.5)
        obs = torch.zeros(num, OBS)
        obs[:, 0] = episode
        obs[:, 1] = t_in_episode
        replay.add(
            make_step(
                num,
                obs=obs,
                is_first=first,
                is_last=last,
                is_terminal=terminal,
                robot_index=torch.arange(num) % 3,
                mu=torch.ones(num, MU),
            )
        )
        t_in_episode += 1
        remaining -= 1
        for env in last.nonzero().flatten().tolist():
            episode[env] = next_episode
            next_episode += 1
            t_in_episode[env] = 0
            remaining[env] = int(torch.randint(2, 9, (1,), generator=generator))


def test_sample_layout_and_dtypes():
    replay = SequenceReplay(num_envs=3, capacity=50, obs_dim=OBS, action_dim=ACT, mu_dim=MU)
    fill_with_episodes(replay, 30, seed=0)
    batch = replay.sample(7, 10, torch.Generator().manual_seed(0))
    assert set(batch) == set(STEP_KEYS)
    assert batch["obs"].shape == (7, 10, OBS) and batch["obs"].dtype == torch.float32
    assert batch["action"].shape == (7, 10, ACT)
    assert batch["mu"].shape == (7, 10, MU)
    for key in ("reward", "is_first", "is_terminal", "is_last", "robot_index"):
        assert batch[key].shape == (7, 10)
    assert batch["is_first"].dtype == torch.bool and batch["robot_index"].dtype == torch.long
    assert len(replay) == 90


def test_sequences_never_cross_an_unmarked_episode_boundary_even_after_wrap_around():
    replay = SequenceReplay(num_envs=4, capacity=23, obs_dim=OBS, action_dim=ACT, mu_dim=MU)
    fill_with_episodes(replay, 100, seed=1)  # each ring has wrapped several times
    assert replay.count.tolist() == [23] * 4
    batch = replay.sample(512, 12, torch.Generator().manual_seed(2))
    episode, t = batch["obs"][..., 0], batch["obs"][..., 1]
    continues = (episode[:, 1:] == episode[:, :-1]) & (t[:, 1:] == t[:, :-1] + 1)
    starts = batch["is_first"][:, 1:] & (t[:, 1:] == 0)
    assert (continues | starts).all()
    assert (continues ^ batch["is_first"][:, 1:]).all()  # is_first exactly at the boundaries
    assert (batch["is_first"][:, 1:] <= batch["is_last"][:, :-1]).all()
    assert (batch["is_last"] >= batch["is_terminal"]).all()
    # every window of every env is reachable: 4 envs x (23 - 12 + 1) starts
    assert replay.num_windows(12).tolist() == [12] * 4


def test_replay_marks_missing_episode_starts():
    replay = SequenceReplay(num_envs=2, capacity=10, obs_dim=OBS, action_dim=ACT, mu_dim=MU)
    replay.add(make_step(2))  # first stored step: forced is_first
    replay.add(make_step(2, is_terminal=torch.tensor([True, False])))  # terminal implies last
    replay.add(make_step(2))  # after a last step: forced is_first for env 0
    data = replay.data
    assert data["is_first"][:, 0].tolist() == [True, True]
    assert data["is_last"][:, 1].tolist() == [True, False]
    assert data["is_first"][:, 2].tolist() == [True, False]


def test_partial_adds_store_final_observations_of_done_envs():
    replay = SequenceReplay(num_envs=3, capacity=10, obs_dim=OBS, action_dim=ACT, mu_dim=MU)
    replay.add(make_step(3, is_first=torch.ones(3, dtype=torch.bool)))
    final = make_step(1, obs=torch.full((1, OBS), 7.0), is_last=torch.tensor([True]))
    replay.add(final, env_ids=torch.tensor([1]))
    replay.add(make_step(3, is_first=torch.tensor([False, True, False])))
    assert replay.count.tolist() == [2, 3, 2]
    assert replay.data["obs"][1, 1, 0] == 7.0
    with pytest.raises(ValueError):
        replay.sample(1, 4)
    with pytest.raises(KeyError):
        replay.add({"obs": torch.zeros(3, OBS)})
    with pytest.raises(ValueError):
        replay.add(make_step(2))


def test_a_replay_saved_before_tracking_rewards_loads_with_them_zero():
    replay = SequenceReplay(num_envs=2, capacity=8, obs_dim=OBS, action_dim=ACT, mu_dim=MU)
    for t in range(5):
        replay.add(make_step(2, reward=torch.full((2,), float(t)), tracking_reward=torch.full((2,), 0.5 * t)))
    old = {k: v for k, v in replay.state_dict().items() if k != "data.tracking_reward"}
    restored = SequenceReplay(num_envs=2, capacity=8, obs_dim=OBS, action_dim=ACT, mu_dim=MU)
    restored.load_state_dict(old)
    assert torch.equal(restored.data["reward"], replay.data["reward"]) and float(replay.data["tracking_reward"].sum()) == 10.0
    assert float(restored.data["tracking_reward"].abs().sum()) == 0.0


def test_state_dict_round_trip_reproduces_samples(tmp_path):
    replay = SequenceReplay(num_envs=3, capacity=17, obs_dim=OBS, action_dim=ACT, mu_dim=MU)
    fill_with_episodes(replay, 40, seed=3)
    torch.save(replay.state_dict(), tmp_path / "replay.pt")
    restored = SequenceReplay(num_envs=3, capacity=17, obs_dim=OBS, action_dim=ACT, mu_dim=MU)
    restored.load_state_dict(torch.load(tmp_path / "replay.pt", weights_only=True))
    a = replay.sample(9, 6, torch.Generator().manual_seed(4))
    b = restored.sample(9, 6, torch.Generator().manual_seed(4))
    assert all(torch.equal(a[key], b[key]) for key in STEP_KEYS)
    fill_with_episodes(replay, 5, seed=5)
    fill_with_episodes(restored, 5, seed=5)
    assert torch.equal(replay.head, restored.head)
    with pytest.raises(ValueError):
        SequenceReplay(num_envs=3, capacity=16, obs_dim=OBS, action_dim=ACT, mu_dim=MU).load_state_dict(
            replay.state_dict()
        )


def test_robot_and_mu_are_kept_once_per_env_and_broadcast_in_samples():
    replay = SequenceReplay(num_envs=3, capacity=12, obs_dim=OBS, action_dim=ACT, mu_dim=MU)
    robot = torch.tensor([2, 0, 1])
    mu = torch.tensor([[0.5, -1.0], [1.5, 2.0], [-0.25, 0.75]])
    for t in range(8):
        obs = torch.zeros(3, OBS)
        obs[:, 0] = torch.arange(3).float()  # obs[0] = env id
        replay.add(make_step(3, obs=obs, robot_index=robot, mu=mu))
    state = replay.state_dict()
    assert "data.mu" not in state and state["env.mu"].shape == (3, MU)
    batch = replay.sample(64, 5, torch.Generator().manual_seed(0))
    env = batch["obs"][:, 0, 0].long()
    assert torch.equal(batch["robot_index"], robot[env].unsqueeze(1).expand(-1, 5))
    assert torch.equal(batch["mu"], mu[env].unsqueeze(1).expand(-1, 5, -1))
    # a step that would relabel an env's stored steps is refused, and nothing is written
    with pytest.raises(ValueError, match="mu"):
        replay.add(make_step(3, robot_index=robot, mu=mu + torch.tensor([[0.0, 0.0], [0.0, 0.1], [0.0, 0.0]])))
    with pytest.raises(ValueError, match="robot_index"):
        replay.add(make_step(1, robot_index=torch.tensor([1]), mu=mu[:1]), env_ids=torch.tensor([0]))
    assert replay.count.tolist() == [8, 8, 8] and torch.equal(replay.per_env["mu"], mu)


def test_rows_for_robots_pairs_each_robots_saved_rows_with_its_envs():
    from qwm_newton.learning.replay import rows_for_robots

    saved = np.array([0, 1, 2, 0, 1, 2, 0, 1])
    now = np.array([1, 0, 0, 2, 1, 2, 1, 0])
    rows = rows_for_robots(saved, now)
    assert rows.tolist() == [1, 0, 3, 2, 4, 5, 7, 6]
    assert (saved[rows] == now).all() and sorted(rows.tolist()) == list(range(8))
    assert rows_for_robots(saved, saved).tolist() == list(range(8))
    assert rows_for_robots(saved, np.array([0, 0, 2, 0, 1, 2, 0, 1])) is None  # robot counts differ
    assert rows_for_robots(saved, now[:7]) is None


def test_global_assignment_is_each_ranks_layout_in_rank_order():
    from qwm_newton.learning.distributed import global_assignment, shard_assignment
    from qwm_newton.sim.scene import assign_robots

    assert global_assignment(10, 3, 5, 1).tolist() == assign_robots(10, 3, 5).tolist()
    two = global_assignment(10, 3, 5, 2)
    assert two[:5].tolist() == shard_assignment(10, 3, 5, 0, 2).tolist()
    assert two[5:].tolist() == shard_assignment(10, 3, 5, 1, 2).tolist()
    assert np.bincount(two).tolist() == np.bincount(assign_robots(10, 3, 5)).tolist() == [4, 3, 3]


def test_sampling_by_robot_gives_each_robot_its_share_whatever_its_env_count():
    # robot 0 has one env, robot 1 five, robot 2 two; robot 3 one env with fewer steps than a window
    robots = torch.tensor([1, 0, 1, 2, 1, 1, 2, 1, 3])
    replay = SequenceReplay(num_envs=9, capacity=40, obs_dim=OBS, action_dim=ACT, mu_dim=MU)
    obs = torch.zeros(9, OBS)
    obs[:, 0] = torch.arange(9, dtype=torch.float32)  # obs[0] names the env a window came from
    live = torch.arange(8)
    replay.add(make_step(9, obs=obs, robot_index=robots))
    for _ in range(29):
        replay.add(make_step(8, obs=obs[live], robot_index=robots[live]), env_ids=live)
    gen = torch.Generator().manual_seed(0)
    batch = replay.sample(12, 10, gen, by_robot=True)
    assert torch.bincount(batch["robot_index"][:, 0], minlength=4).tolist() == [4, 4, 4, 0]
    assert (robots[batch["obs"][:, 0, 0].long()] == batch["robot_index"][:, 0]).all()  # each window is its env's
    counts = torch.bincount(replay.sample(14, 10, gen, by_robot=True)["robot_index"][:, 0], minlength=4)
    assert counts.sum() == 14 and (counts[:3] >= 4).all() and counts[3] == 0  # 4 each, the 2 left over uniform
    # uniform over all windows robot 0's single env gets 1/8 of a batch, stratified 1/3
    uniform = replay.sample(3000, 10, gen)["robot_index"][:, 0]
    assert abs(float((uniform == 0).float().mean()) - 1 / 8) < 0.03
    # within a robot, uniform over its envs: robot 1's five envs share its 4,000 sequences evenly
    envs = replay.sample(12000, 10, gen, by_robot=True)["obs"][:, 0, 0].long()
    share = torch.bincount(envs[robots[envs] == 1], minlength=9)[[0, 2, 4, 5, 7]].float() / 4000
    assert torch.allclose(share, torch.full((5,), 0.2), atol=0.03)
