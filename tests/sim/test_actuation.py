"""The PD / DC-motor torque model of the scene, through a tiny kernel, and its per-robot parameters."""

from __future__ import annotations

import math

import numpy as np
import pytest

from qwm_newton.robots import template as T
from qwm_newton.robots.cohort import stage_path
from qwm_newton.sim.warp_runtime import import_warp

wp = import_warp()


def _run(cases):
    from qwm_newton.sim.kernels.locomotion import dc_motor_torque

    @wp.kernel
    def kernel(c: wp.array2d(dtype=float), out: wp.array(dtype=float)):
        i = wp.tid()
        out[i] = dc_motor_torque(c[i, 0], c[i, 1], c[i, 2], c[i, 3], c[i, 4])

    arr = wp.array(np.array(cases, dtype=np.float32), device="cpu")
    out = wp.zeros(len(cases), dtype=float, device="cpu")
    wp.launch(kernel, dim=len(cases), inputs=[arr], outputs=[out], device="cpu")
    return out.numpy()


def test_dc_motor_torque_speed_curve_hand_computed():
    # (command, qd, effort limit, saturation, velocity limit); A1: 33.5 N m, 21 rad/s
    cases = [
        (30.0, 10.0, 33.5, 33.5, 21.0),   # tau_max = 33.5 (1 - 10/21) = 17.5476
        (-40.0, 10.0, 33.5, 33.5, 21.0),  # tau_min = clip(33.5 (-1 - 10/21), -33.5, 0) = -33.5
        (5.0, 10.0, 33.5, 33.5, 21.0),    # inside the band: unchanged
        (50.0, 25.0, 33.5, 33.5, 21.0),   # faster than v_max: no positive torque at all
        (100.0, 0.0, 80.0, 120.0, 7.5),   # ANYmal: saturation above the limit, clipped to 80
        (100.0, 3.0, 80.0, 120.0, 7.5),   # 120 (1 - 0.4) = 72
        (-500.0, 5.0, 45.0, 45.0, 1.0e9), # ideal PD (no curve): plain clipping
    ]
    expected = [33.5 * (1 - 10 / 21), -33.5, 5.0, 0.0, 80.0, 72.0, -45.0]
    np.testing.assert_allclose(_run(cases), expected, rtol=1e-5, atol=1e-5)


def test_stages_carry_saturation_only_where_the_sources_give_it(actuator_facts):
    from pxr import Usd

    for robot, knee_sat in (("a1", 33.5), ("b2", 320.0), ("anymal_c", 120.0)):
        stage = Usd.Stage.Open(str(stage_path(robot)))
        knee = stage.GetPrimAtPath(f"/{robot}/joints/FL_knee")
        assert knee.GetAttribute(T.ATTR_SATURATION_EFFORT).Get() == knee_sat
    spot = Usd.Stage.Open(str(stage_path("spot")))
    assert math.isnan(spot.GetPrimAtPath("/spot/joints/FL_knee").GetAttribute(T.ATTR_SATURATION_EFFORT).Get())


def test_scene_applies_the_curve_per_robot():
    from qwm_newton.sim.scene import HeteroScene, SceneConfig, load_robot

    robots = [load_robot(stage_path(r)) for r in ("a1", "spot")]
    scene = HeteroScene(robots, SceneConfig(num_envs=2, contact_sensing="geometry"))
    assert scene.dc_motor[0].all() and not scene.dc_motor[1].any()
    vmax = scene.velocity_limit.numpy()
    assert vmax[0, 0] == pytest.approx(21.0) and vmax[1, 0] == pytest.approx(1.0e9)
    sat = scene.saturation_effort.numpy()
    np.testing.assert_allclose(sat[1], scene.effort_limit.numpy()[1])
