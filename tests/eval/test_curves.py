"""Learning-curve summaries (qwm_newton.eval.curves) on hand-made curves."""

from __future__ import annotations

import pytest

from qwm_newton.eval.curves import first_sustained, smooth, summarize


def _points(values, step=100, dt=2.0):
    return [(step * (i + 1), dt * i, float(v)) for i, v in enumerate(values)]


def test_first_sustained_needs_a_whole_window_above_the_threshold():
    values = [950, 100, 920, 930, 940, 960, 990]  # the spurious first point does not count
    assert first_sustained(_points(values), 900.0, window=3) == (300, 4.0)
    assert first_sustained(_points(values), 995.0, window=3) is None


def test_summary_finds_when_the_return_reaches_90_percent_of_its_final_value():
    lengths = [1000.0] * 8
    returns = [-1.0, 2.0, 10.0, 25.0, 28.0, 29.0, 30.0, 31.0]  # final (last 3) = 30, 90 % = 27
    s = summarize({"episode_length": {"go1": _points(lengths)}, "episode_return": {"go1": _points(returns)}}, window=3)["go1"]
    assert s["final_return"] == 30.0
    assert s["return_at_90pct_of_final"] == {"env_step": 500, "wall_s": 8.0}
    assert s["first_over_900"] == {"env_step": 100, "wall_s": 0.0}
    assert s["last_episode_length"] == 1000.0 and s["last_episode_return"] == 31.0
    assert s["final_episode_length"] == 1000.0
    falling = summarize({"episode_length": {"b2": _points([20.0] * 5)}, "episode_return": {"b2": _points([-3.0] * 5)}}, window=3)
    assert falling["b2"]["return_at_90pct_of_final"] is None and falling["b2"]["first_over_900"] is None
    tail = summarize({"episode_length": {"b2": _points([1000.0, 1000.0, 400.0, 700.0])}, "episode_return": {}}, window=3)
    assert tail["b2"]["final_episode_length"] == 700.0  # (1000 + 400 + 700) / 3


def test_smoothing_is_tensorboards_debiased_moving_average():
    # weight 0.5: m1 = 0.5, m2 = 0.25 + 1 = 1.25, m3 = 0.625 + 2 = 2.625; divided by 1 - 0.5**i
    assert smooth([1.0, 2.0, 4.0], 0.5) == pytest.approx([1.0, 1.25 / 0.75, 2.625 / 0.875])
    assert smooth([3.0, -1.0, 7.0], 0.0) == [3.0, -1.0, 7.0]
    assert smooth([5.0] * 20, 0.9) == pytest.approx([5.0] * 20)  # a constant stays put: no pull towards 0
    with pytest.raises(ValueError, match="smoothing weight"):
        smooth([1.0], 1.0)


def test_return_panels_go_symlog_only_when_robot_scales_differ_tenfold(tmp_path):
    from qwm_newton.eval.curves import plot_curves, return_axis_scale

    lengths = {"go1": _points([1000.0] * 3), "spot": _points([1000.0] * 3)}
    alike = {"episode_length": lengths, "episode_return": {"go1": _points([1, 4, 9]), "spot": _points([-2, 30, 80])}}
    apart = {"episode_length": lengths, "episode_return": {"go1": _points([1, 4, 9]), "spot": _points([-2, 120, 250])}}
    assert return_axis_scale(alike) == "linear"  # 80 < 10 x 9
    assert return_axis_scale(apart) == "symlog"  # 250 > 10 x 9
    assert return_axis_scale({"episode_return": {"go1": _points([0.0, 0.0]), "spot": _points([5.0])}}) == "linear"
    png = plot_curves(apart, tmp_path / "curves.png", "two robots")
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 10_000
    raw = plot_curves(apart, tmp_path / "raw.png", "two robots", smoothing=0.0)
    assert raw.read_bytes() != png.read_bytes()  # the smoothed curves are drawn over the raw ones


def test_a_resumed_runs_wall_time_leaves_out_the_time_between_its_segments(tmp_path):
    from torch.utils.tensorboard import SummaryWriter

    from qwm_newton.eval.curves import read_curves

    # the first segment ran 100 s from wall clock 1,000; it was resumed at 50,000 and ran 40 s more
    for folder, start, steps in (("a", 1_000.0, (100, 200, 300)), ("b", 50_000.0, (400, 500))):
        writer = SummaryWriter(str(tmp_path / folder))
        for i, step in enumerate(steps):
            span = 100.0 if folder == "a" else 40.0
            wall = start + span * i / (len(steps) - 1)
            writer.add_scalar("episode_length/go1", 500.0 + step, step, walltime=wall)
            writer.add_scalar("tracking_step/go1/lin_vel", step / 1000.0, step, walltime=wall)
            writer.add_scalar("tracking_step/go1/yaw", 0.5, step, walltime=wall)
        writer.close()
    curves = read_curves(tmp_path)
    points = curves["episode_length"]["go1"]
    assert [p[0] for p in points] == [100, 200, 300, 400, 500]
    assert [p[1] for p in points] == [0.0, 50.0, 100.0, 100.0, 140.0]
    assert points[-1][2] == 1000.0
    # the per-step linear tracking is read beside them (not the yaw), and drawn as a third row
    assert [p[2] for p in curves["tracking_lin_vel"]["go1"]] == pytest.approx([0.1, 0.2, 0.3, 0.4, 0.5])
    from PIL import Image

    from qwm_newton.eval.curves import plot_curves

    three = Image.open(plot_curves(curves, tmp_path / "three.png", "resumed"))
    two = Image.open(plot_curves({**curves, "tracking_lin_vel": {}}, tmp_path / "two.png", "resumed"))
    assert three.size[1] == pytest.approx(1.5 * two.size[1], rel=0.02)


def test_a_run_that_logged_only_the_per_step_tracking_has_no_curves(tmp_path):
    from torch.utils.tensorboard import SummaryWriter

    from qwm_newton.errors import QwmInputError
    from qwm_newton.eval.curves import read_curves

    writer = SummaryWriter(str(tmp_path))
    writer.add_scalar("tracking_step/go1/lin_vel", 0.2, 100)
    writer.close()
    with pytest.raises(QwmInputError, match="no per-robot episode scalars"):
        read_curves(tmp_path)
