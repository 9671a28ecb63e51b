"""Foot air/contact timers across scripted contact sequences (Isaac Lab ContactSensor semantics)."""

from __future__ import annotations

import numpy as np
import pytest
import warp as wp

from qwm_newton.sim.kernels import feet as F

DEVICE = "cpu"
N_FEET = 4


class Timers:
    def __init__(self, num_envs: int):
        self.n = num_envs
        shape = (num_envs, N_FEET)
        self.air = wp.zeros(shape, dtype=float, device=DEVICE)
        self.contact = wp.zeros(shape, dtype=float, device=DEVICE)
        self.last_air = wp.zeros(shape, dtype=float, device=DEVICE)
        self.last_contact = wp.zeros(shape, dtype=float, device=DEVICE)
        self.first_contact = wp.zeros(shape, dtype=wp.int32, device=DEVICE)
        self.first_air = wp.zeros(shape, dtype=wp.int32, device=DEVICE)

    def update(self, contact_flags, dt: float, step_dt: float):
        flags = np.asarray(contact_flags, dtype=np.int32).reshape(self.n, N_FEET)
        flags = wp.array(flags, dtype=wp.int32, device=DEVICE)
        wp.launch(
            F.update_foot_timers,
            dim=(self.n, N_FEET),
            inputs=[flags, dt, step_dt],
            outputs=[self.air, self.contact, self.last_air, self.last_contact, self.first_contact, self.first_air],
            device=DEVICE,
        )

    def state(self, env: int = 0, foot: int = 0):
        return (
            float(self.air.numpy()[env, foot]),
            float(self.contact.numpy()[env, foot]),
            float(self.last_air.numpy()[env, foot]),
            float(self.last_contact.numpy()[env, foot]),
            int(self.first_contact.numpy()[env, foot]),
            int(self.first_air.numpy()[env, foot]),
        )


def test_scripted_sequence_one_update_per_env_step():
    dt = 0.02
    t = Timers(1)
    # foot FL follows the script; the other feet stay in the air
    script = [1, 1, 0, 0, 0, 1, 1, 0]
    # (air, contact, last_air, last_contact, first_contact, first_air) after each step, by hand:
    expected = [
        (0.0, 0.02, 0.0, 0.0, 1, 0),  # on the ground right after reset: counts as a touchdown
        (0.0, 0.04, 0.0, 0.0, 0, 0),
        (0.02, 0.0, 0.0, 0.06, 0, 1),  # lift-off: stance lasted 0.04 + 0.02
        (0.04, 0.0, 0.0, 0.06, 0, 0),
        (0.06, 0.0, 0.0, 0.06, 0, 0),
        (0.0, 0.02, 0.08, 0.06, 1, 0),  # touchdown: swing lasted 0.06 + 0.02
        (0.0, 0.04, 0.08, 0.06, 0, 0),
        (0.02, 0.0, 0.08, 0.06, 0, 1),
    ]
    for step, (flag, want) in enumerate(zip(script, expected)):
        t.update([flag, 0, 0, 0], dt, dt)
        got = t.state()
        assert got[:4] == pytest.approx(want[:4], abs=1e-6), f"step {step}"
        assert got[4:] == want[4:], f"step {step}"
    # a foot that never touched down: only the air time grows, first_air only on the first update
    assert t.state(foot=1) == pytest.approx((8 * 0.02, 0.0, 0.0, 0.0, 0, 0), abs=1e-6)


def test_physics_rate_updates_flag_the_whole_env_step():
    # Isaac Lab's default: sensor at the physics rate (0.005 s), flags over the env step (0.02 s)
    dt, step_dt = 0.005, 0.02
    t = Timers(1)
    # env step 1: air for 4 substeps; step 2: lands at its first substep (FL) / last substep (FR)
    for _ in range(4):
        t.update([0, 0, 0, 0], dt, step_dt)
    for sub in range(4):
        t.update([1, 1 if sub == 3 else 0, 0, 0], dt, step_dt)
    fl, fr = t.state(foot=0), t.state(foot=1)
    assert fl[4] == 1 and fr[4] == 1  # both landed during this env step
    assert fl[2] == pytest.approx(0.025) and fr[2] == pytest.approx(0.04)  # air time incl. the landing update
    assert fl[1] == pytest.approx(0.02) and fr[1] == pytest.approx(0.005)
    # step 3: still in contact -> no longer a first contact
    for _ in range(4):
        t.update([1, 1, 0, 0], dt, step_dt)
    assert t.state(foot=0)[4] == 0 and t.state(foot=1)[4] == 0
    assert t.state(foot=2)[5] == 0  # in the air for 3 env steps


def test_reset_clears_only_masked_envs():
    t = Timers(2)
    for flags in ([1, 0, 1, 0] * 2, [0, 1, 1, 0] * 2):
        t.update(flags, 0.02, 0.02)
    before = [a.numpy().copy() for a in (t.air, t.contact, t.last_air, t.last_contact, t.first_contact, t.first_air)]
    mask = wp.array([0, 1], dtype=wp.int32, device=DEVICE)
    wp.launch(
        F.reset_foot_timers,
        dim=(2, N_FEET),
        inputs=[mask],
        outputs=[t.air, t.contact, t.last_air, t.last_contact, t.first_contact, t.first_air],
        device=DEVICE,
    )
    for old, arr in zip(before, (t.air, t.contact, t.last_air, t.last_contact, t.first_contact, t.first_air)):
        now = arr.numpy()
        np.testing.assert_array_equal(now[0], old[0])
        assert not now[1].any()
    assert before[3][0, 0] == pytest.approx(0.04) and before[2][0, 1] == pytest.approx(0.04)  # env 0 had history
