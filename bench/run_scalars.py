"""Summarise a run's TensorBoard scalars: the mean of each tag over windows of the run, as JSON.

    python bench/run_scalars.py runs/go1 [--match tracking/ model/reward_ev] [--windows 4]

Each tag's logged values are split by env step into ``--windows`` equal spans of the run and averaged
in each (the last span is "the last 1/windows of the run"); ``--match`` keeps tags containing any of
the given substrings. Used to read the learning diagnostics of a QWM run (docs/notes.md) without
TensorBoard's UI.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def scalar_series(run_dir: str | Path, match: tuple[str, ...] = ()) -> dict[str, list[tuple[int, float]]]:
    """``{tag: [(env step, value), ...]}`` of every matching tag, over all the run's event files (a resumed run
    writes one per segment); ``match`` keeps tags containing any of its substrings (empty: every tag)."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    series: dict[str, list[tuple[int, float]]] = {}
    for path in sorted(Path(run_dir).rglob("events.out.tfevents.*")):
        acc = EventAccumulator(str(path), size_guidance={"scalars": 0})
        acc.Reload()
        for tag in acc.Tags().get("scalars", []):
            if match and not any(m in tag for m in match):
                continue
            series.setdefault(tag, []).extend((e.step, e.value) for e in acc.Scalars(tag))
    return series


def scalar_windows(run_dir: str | Path, match: tuple[str, ...] = (), windows: int = 4) -> dict:
    """``{"steps": [span ends], "tags": {tag: [mean of each span, None where nothing was logged]}}``."""
    series = scalar_series(run_dir, match)
    if not series:
        raise SystemExit(f"error: no matching scalars under {run_dir}")
    return window_means(series, windows)


def window_means(series: dict[str, list[tuple[int, float]]], windows: int = 4) -> dict:
    """:func:`scalar_windows` of series already read (:func:`scalar_series`; at least one point): the spans end at
    ``k / windows`` of the largest step among them."""
    last = max(step for points in series.values() for step, _ in points)
    ends = [last * (k + 1) / windows for k in range(windows)]
    out: dict[str, list[float | None]] = {}
    for tag, points in sorted(series.items()):
        means = []
        for k, end in enumerate(ends):
            start = ends[k - 1] if k else -1
            values = [v for s, v in points if start < s <= end]
            means.append(round(sum(values) / len(values), 4) if values else None)
        out[tag] = means
    return {"steps": [int(e) for e in ends], "tags": out}


def matching(series: dict[str, list[tuple[int, float]]], match: tuple[str, ...]) -> dict[str, list[tuple[int, float]]]:
    """The tags of ``series`` containing any of ``match``'s substrings."""
    return {tag: points for tag, points in series.items() if any(m in tag for m in match)}


def last_value(points: list[tuple[int, float]]) -> float:
    """The value at the largest step of one tag's points (of the last file where two have the same)."""
    return max(reversed(points), key=lambda p: p[0])[1]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run_dir")
    parser.add_argument("--match", nargs="*", default=[], help="keep tags containing any of these substrings")
    parser.add_argument("--windows", type=int, default=4, help="spans of the run to average over")
    args = parser.parse_args()
    if args.windows < 1:
        parser.error("--windows must be positive")
    print(json.dumps(scalar_windows(args.run_dir, tuple(args.match), args.windows), indent=1))


if __name__ == "__main__":
    main()
