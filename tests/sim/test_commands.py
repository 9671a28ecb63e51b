"""Seeded velocity-command sampling: ranges, reproducibility, standing envs and timed resampling."""

from __future__ import annotations

import numpy as np
import pytest
import warp as wp

from qwm_newton.sim.kernels import commands as C

DEVICE = "cpu"
N = 256


class Commands:
    def __init__(self, seed: int, params: C.VelocityCommandParams, num_envs: int = N):
        self.n = num_envs
        self.params = params
        self.rng = wp.zeros(num_envs, dtype=wp.uint32, device=DEVICE)
        self.time_left = wp.zeros(num_envs, dtype=float, device=DEVICE)
        self.command = wp.zeros(num_envs, dtype=wp.vec3, device=DEVICE)
        wp.launch(C.init_command_rng, dim=num_envs, inputs=[seed], outputs=[self.rng], device=DEVICE)

    def reset(self, mask=None):
        mask = np.ones(self.n, dtype=np.int32) if mask is None else np.asarray(mask, dtype=np.int32)
        wp.launch(
            C.reset_velocity_commands,
            dim=self.n,
            inputs=[wp.array(mask, dtype=wp.int32, device=DEVICE), self.params],
            outputs=[self.rng, self.time_left, self.command],
            device=DEVICE,
        )

    def step(self, dt: float):
        wp.launch(
            C.step_velocity_commands,
            dim=self.n,
            inputs=[dt, self.params],
            outputs=[self.rng, self.time_left, self.command],
            device=DEVICE,
        )


def test_defaults_in_range_and_timer():
    cmds = Commands(seed=7, params=C.velocity_command_params())
    cmds.reset()
    c = cmds.command.numpy()
    assert np.all(c >= -1.0) and np.all(c < 1.0)
    np.testing.assert_array_equal(cmds.time_left.numpy(), np.full(N, 10.0, dtype=np.float32))
    standing = np.all(c == 0.0, axis=1)
    assert standing.sum() <= 0.1 * N  # rel_standing_envs = 0.02
    moving = c[~standing]
    assert np.all(moving.std(axis=0) > 0.4)  # spread over [-1, 1): std of U(-1, 1) is 0.577
    assert np.all(np.abs(moving.mean(axis=0)) < 0.15)


def test_same_seed_same_commands_other_seed_differs():
    runs = []
    for seed in (3, 3, 4):
        cmds = Commands(seed=seed, params=C.velocity_command_params(resampling_time=(0.5, 1.5)))
        cmds.reset()
        history = [cmds.command.numpy().copy()]
        for _ in range(8):
            cmds.step(0.25)
            history.append(cmds.command.numpy().copy())
        runs.append((np.stack(history), cmds.time_left.numpy().copy()))
    np.testing.assert_array_equal(runs[0][0], runs[1][0])
    np.testing.assert_array_equal(runs[0][1], runs[1][1])
    assert not np.allclose(runs[0][0], runs[2][0])


def test_resamples_exactly_when_timer_expires():
    cmds = Commands(seed=11, params=C.velocity_command_params(resampling_time=(1.0, 1.0), rel_standing_envs=0.0))
    cmds.reset()
    first = cmds.command.numpy().copy()
    for _ in range(3):  # 0.75 s left after three 0.25 s steps
        cmds.step(0.25)
        np.testing.assert_array_equal(cmds.command.numpy(), first)
    cmds.step(0.25)  # timer reaches 0 -> new command, timer back to 1 s
    second = cmds.command.numpy()
    assert np.all(np.any(second != first, axis=1))
    np.testing.assert_array_equal(cmds.time_left.numpy(), np.ones(N, dtype=np.float32))


def test_reset_resamples_only_masked_envs_and_standing_share():
    cmds = Commands(seed=5, params=C.velocity_command_params(rel_standing_envs=1.0))
    cmds.reset()
    assert not cmds.command.numpy().any()  # every env standing: zero command
    cmds.params = C.velocity_command_params(rel_standing_envs=0.0)
    mask = np.zeros(N, dtype=np.int32)
    mask[::2] = 1
    cmds.reset(mask)
    c = cmds.command.numpy()
    assert np.all(np.any(c[::2] != 0.0, axis=1))
    assert not c[1::2].any()


@pytest.mark.parametrize("share", [0.25])
def test_standing_share_is_roughly_rel_standing_envs(share):
    cmds = Commands(seed=1, params=C.velocity_command_params(rel_standing_envs=share), num_envs=2048)
    cmds.reset()
    standing = np.all(cmds.command.numpy() == 0.0, axis=1).mean()
    assert standing == pytest.approx(share, abs=0.05)
