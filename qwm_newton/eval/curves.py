"""Learning curves from a run's TensorBoard logs: per-robot episode length and return vs env steps and wall time.

Works for every algorithm: QWM logs ``episode_length/<robot>`` and ``episode_return/<robot>`` against
env steps; the PPO runner logs the same under ``by_env_steps/``. QWM runs also log
``tracking_step/<robot>/lin_vel``, the per-step linear-velocity tracking as a share of its maximum
(which, unlike the episode means, measures a run in which few episodes have finished yet); it is read as
the ``tracking_lin_vel`` curves and drawn as a third row. Wall time is each event's wall
clock relative to the run's first event, counting only the time the run ran: a resumed run writes a new
event file, and each file's events start where the earlier files' span ended (the time between a stop
and the resume, hours or days, is left out).
"""

from __future__ import annotations

import json
import textwrap
from pathlib import Path

from qwm_newton.errors import QwmInputError


def read_curves(run_dir: str | Path) -> dict[str, dict[str, list[tuple[int, float, float]]]]:
    """``{"episode_length": {robot: [(env_step, wall_s, value), ...]}, "episode_return": {...},
    "tracking_lin_vel": {...}}`` (the last empty for runs that do not log it)."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    run_dir = Path(run_dir)
    files = sorted(run_dir.rglob("events.out.tfevents.*"))
    if not files:
        raise QwmInputError("no TensorBoard event files", path=str(run_dir))
    curves: dict[str, dict[str, list]] = {"episode_length": {}, "episode_return": {}, "tracking_lin_vel": {}}
    segments = []  # one per event file: (its first and last wall clock, its (kind, robot, step, wall clock, value) events)
    for f in files:
        acc = EventAccumulator(str(f), size_guidance={"scalars": 0})
        acc.Reload()
        tags = acc.Tags().get("scalars", [])
        events = []
        for tag in tags:
            # the PPO runner logs per-robot scalars twice: by iteration and (by_env_steps/) by env steps
            if not tag.startswith("by_env_steps/") and f"by_env_steps/{tag.lstrip('/')}" in tags:
                continue
            name = tag.removeprefix("by_env_steps/").lstrip("/")
            kind, _, robot = name.partition("/")
            if kind == "tracking_step" and robot.endswith("/lin_vel"):
                kind, robot = "tracking_lin_vel", robot.removesuffix("/lin_vel")
            if kind in curves and robot and "/" not in robot:
                events.extend((kind, robot, ev.step, ev.wall_time, ev.value) for ev in acc.Scalars(tag))
        if events:
            segments.append((min(e[3] for e in events), max(e[3] for e in events), events))
    if not any(e[0] != "tracking_lin_vel" for *_, events in segments for e in events):  # the tracking alone is no curve set
        raise QwmInputError("no per-robot episode scalars in the logs", path=str(run_dir))
    timed = []
    ran = 0.0  # the seconds the earlier segments spanned
    for start, end, events in sorted(segments, key=lambda seg: seg[0]):
        timed.extend((kind, robot, step, ran + wall - start, value) for kind, robot, step, wall, value in events)
        ran += end - start
    for kind, robot, step, wall, value in sorted(timed, key=lambda e: (e[0], e[1], e[2])):
        curves[kind].setdefault(robot, []).append((int(step), round(wall, 2), float(value)))
    return curves


def return_axis_scale(curves: dict, spread: float = 10.0) -> str:
    """``"symlog"`` when the robots' largest absolute returns differ by more than ``spread`` times
    (Spot's ~250 beside the small robots' few units would flatten them on a linear axis), else
    ``"linear"``."""
    peaks = [max(abs(p[2]) for p in points) for points in curves.get("episode_return", {}).values() if points]
    peaks = [p for p in peaks if p > 0]
    return "symlog" if len(peaks) > 1 and max(peaks) > spread * min(peaks) else "linear"


def smooth(values: list[float], weight: float = 0.9) -> list[float]:
    """TensorBoard's smoothing: a debiased exponential moving average, ``weight`` of the past kept per point.

    ``m_i = weight * m_{i-1} + (1 - weight) * v_i`` from ``m_0 = 0``, reported as ``m_i / (1 - weight**i)``,
    so the first point is the first value instead of being pulled towards zero.
    """
    if not 0.0 <= weight < 1.0:
        raise ValueError(f"smoothing weight must be in [0, 1), not {weight}")
    out, last = [], 0.0
    for i, value in enumerate(values, start=1):
        last = weight * last + (1.0 - weight) * value
        out.append(last / (1.0 - weight**i))
    return out


def plot_curves(curves: dict, out_png: str | Path, title: str = "", smoothing: float = 0.9) -> Path:
    """A 2 x 2 PNG: episode length and return per robot, against env steps and wall time, and a third row
    of the per-step linear tracking where the run logged it. Each robot's
    logged means are drawn faintly, with their :func:`smooth` curve (``smoothing``, TensorBoard's slider;
    0 draws the raw values alone) over them in the same colour: a log point's mean covers only the
    episodes that ended since the last one, few with random initial episode lengths, so the raw lines
    are noisy. The return panels use a symlog axis where the robots' returns differ in scale by more
    than 10x."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    kinds = ["episode_length", "episode_return"] + (["tracking_lin_vel"] if curves.get("tracking_lin_vel") else [])
    fig, axes = plt.subplots(len(kinds), 2, figsize=(12, 4 * len(kinds)), constrained_layout=True)
    return_scale = return_axis_scale(curves)
    for row, kind in enumerate(kinds):
        for col, (xi, xlabel) in enumerate(((0, "env steps"), (1, "wall time (s)"))):
            ax = axes[row, col]
            for robot, points in sorted(curves[kind].items()):
                xs, ys = [p[xi] for p in points], [p[2] for p in points]
                if smoothing > 0:
                    (raw,) = ax.plot(xs, ys, alpha=0.25, linewidth=0.8)
                    ax.plot(xs, smooth(ys, smoothing), color=raw.get_color(), label=robot)
                else:
                    ax.plot(xs, ys, label=robot)
            ax.set_xlabel(xlabel)
            ax.set_ylabel(kind.replace("_", " "))
            if kind == "episode_return" and return_scale == "symlog":
                ax.set_yscale("symlog", linthresh=1.0)
                ax.set_ylabel("episode return (symlog)")
            if kind == "tracking_lin_vel":
                ax.set_ylabel("linear tracking per step (share of max)")
                ax.set_ylim(0.0, 1.0)
            ax.grid(alpha=0.3)
    axes[0, 0].legend(fontsize=8)
    if title:
        fig.suptitle("\n".join(textwrap.wrap(title, 150)), fontsize=10)
    from qwm_newton.atomic_file import atomic_output

    out_png = Path(out_png)
    with atomic_output(out_png, "curves figure", out_png.with_name(f".{out_png.name}.tmp")) as tmp:
        fig.savefig(tmp, dpi=110, format="png")
    plt.close(fig)
    return out_png


def first_sustained(points: list, threshold: float, window: int = 10) -> tuple[int, float] | None:
    """(env step, wall s) of the first point from which ``window`` consecutive values exceed ``threshold``.

    A single early point can exceed it spuriously (episode lengths start at random offsets, as in
    Isaac Lab's ``init_at_random_ep_len``), so a sustained run is required.
    """
    for i in range(len(points)):
        run = points[i : i + window]
        if len(run) == window and all(v > threshold for _, _, v in run):
            return points[i][0], points[i][1]
    return None


def summarize(curves: dict, window: int = 10) -> dict:
    """Per robot: last episode length/return, the final episode length (the mean of the last ``window``
    points), when mean episode length first stayed above 900, and when the return first stayed at
    90 % of its final value (the mean of the last ``window`` points; None unless that is positive).
    With robots that stand from the start, and episodes that start at random lengths, the episode
    length is above 900 from the first iteration; the return is then the measure of learning."""
    out = {}
    for robot, points in curves["episode_length"].items():
        first = first_sustained(points, 900.0, window)
        returns = curves["episode_return"].get(robot, [])
        final = sum(v for _, _, v in returns[-window:]) / len(returns[-window:]) if returns else None
        final_length = sum(v for _, _, v in points[-window:]) / len(points[-window:])
        near = first_sustained(returns, 0.9 * final, window) if final is not None and final > 0 else None
        out[robot] = {
            "last_env_step": points[-1][0],
            "last_wall_s": points[-1][1],
            "last_episode_length": round(points[-1][2], 1),
            "last_episode_return": round(returns[-1][2], 3) if returns else None,
            "final_episode_length": round(final_length, 1),
            "first_over_900": {"env_step": first[0], "wall_s": first[1]} if first else None,
            "final_return": round(final, 3) if final is not None else None,
            "return_at_90pct_of_final": {"env_step": near[0], "wall_s": near[1]} if near else None,
        }
    return out


def write_report(run_dir: str | Path, out_prefix: str | Path, title: str = "") -> dict:
    """Curves JSON + PNG + summary for ``run_dir``; returns the summary."""
    curves = read_curves(run_dir)
    out_prefix = Path(out_prefix)
    out_prefix.parent.mkdir(parents=True, exist_ok=True)
    plot_curves(curves, out_prefix.with_suffix(".png"), title)
    summary = summarize(curves)
    from qwm_newton.atomic_file import atomic_write_text

    atomic_write_text(out_prefix.with_suffix(".json"), json.dumps({"summary": summary, "curves": curves}))
    return summary
