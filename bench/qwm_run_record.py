"""Record a QWM run as data: per-robot episode length and tracking over the last 10 % of the run, the
learning diagnostics over the run, and (optionally) its ``qwm eval --json``; plus its curves PNG.

    python bench/qwm_run_record.py RUN_DIR --what "QWM paper, cohort minus ANYmal-D, 13 min" \
        --device "NVIDIA H100 80GB HBM3" --commit 58e0b6e --eval eval.json --out bench/results/qwm_cohort_h100.json

RUN_DIR is a run's output folder (or any folder holding its TensorBoard event files). The record is the
``qwm_run`` kind of ``bench/make_docs.py`` (docs/performance.md); issue goal 5's numbers are its
``robots`` table (``episode_length``, ``tracking_lin_vel``, ``tracking_yaw``: means of the logged values
over the last ``--last`` fraction of the run's env steps).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from run_scalars import last_value, matching, scalar_series, window_means  # noqa: E402  (bench/ is no package)

DIAGNOSTICS = (
    "model/reward_ev",
    "model/cont_acc_terminal",
    "model/cont_acc_live",
    "behavior/value_ev",
    "behavior/replay_value_ev",
    "behavior/actor_std",
    "behavior/imag_return",
    "behavior/imag_disagreement",
    "model/loss",
)
"""The learning diagnostics recorded over the run (four spans; a tag the run did not log, e.g.
``behavior/imag_disagreement`` without an ensemble, is left out)."""


def record(
    run_dir: str | Path, what: str, device: str, commit: str, eval_json: str | Path | None, last: float, curves: dict | None = None
) -> dict:
    """The ``qwm_run`` record of ``run_dir`` (see the module docstring); ``curves``: its
    :func:`~qwm_newton.eval.curves.read_curves`, when the caller has read them already."""
    from qwm_newton.eval.curves import read_curves

    windows = max(1, round(1.0 / last))
    series = scalar_series(run_dir)  # every tag, one read of the event files
    tail = window_means(matching(series, ("episode_length/", "tracking/", "tracking_step/")), windows)
    diagnostics = window_means(matching(series, DIAGNOSTICS), 4)
    curves = read_curves(run_dir) if curves is None else curves
    lengths = curves["episode_length"]
    wall = max(points[-1][1] for points in lengths.values())
    robots = {}
    for robot in sorted(lengths):
        values = {
            "episode_length": tail["tags"].get(f"episode_length/{robot}", [None])[-1],
            "tracking_lin_vel": tail["tags"].get(f"tracking/{robot}/lin_vel", [None])[-1],
            "tracking_yaw": tail["tags"].get(f"tracking/{robot}/yaw", [None])[-1],
        }
        for kind in ("lin_vel", "yaw"):  # the per-step means, in runs made since 2026-12-21
            step = tail["tags"].get(f"tracking_step/{robot}/{kind}")
            if step is not None:
                values[f"tracking_step_{kind}"] = step[-1]
        robots[robot] = values
    updates = last_value(series["perf/updates"]) if "perf/updates" in series else None  # the run's last count
    out = {
        "bench": "qwm_run",
        "what": what,
        "device": device,
        "commit": commit,
        "env_steps": tail["steps"][-1],
        "updates": None if updates is None else int(updates),
        "wall_s": round(wall, 1),
        "last_fraction": 1.0 / windows,
        "robots": robots,
        "diagnostics": {"steps": diagnostics["steps"], **diagnostics["tags"]},
    }
    if eval_json is not None:
        evaluation = json.loads(Path(eval_json).read_text())
        keep = ("robot", "envs", "mean_episode_length", "fall_rate", "velocity_error", "tracking_lin_vel", "tracking_yaw")
        out["eval"] = {
            "steps": evaluation["run"]["steps"],
            "robots": [{k: r[k] for k in keep if k in r} for r in evaluation["robots"]],
        }
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run_dir")
    parser.add_argument("--what", required=True, help="one line: what ran (preset, robots, settings, length)")
    parser.add_argument("--device", required=True)
    parser.add_argument("--commit", required=True, help="the commit whose tree ran")
    parser.add_argument("--eval", dest="eval_json", default=None, help="the run's `qwm eval --json` output")
    parser.add_argument("--last", type=float, default=0.1, help="fraction of the run the robots table averages")
    parser.add_argument("--out", type=Path, required=True, help="the JSON to write; the curves PNG goes beside it")
    args = parser.parse_args()
    if not 0.0 < args.last <= 1.0:
        parser.error("--last must lie in (0, 1]")
    from qwm_newton.eval.curves import plot_curves, read_curves

    curves = read_curves(args.run_dir)
    data = record(args.run_dir, args.what, args.device, args.commit, args.eval_json, args.last, curves)
    args.out.write_text(json.dumps(data, indent=1) + "\n")
    plot_curves(curves, args.out.with_suffix(".png"), title=args.what)
    print(json.dumps(data["robots"], indent=1))


if __name__ == "__main__":
    main()
