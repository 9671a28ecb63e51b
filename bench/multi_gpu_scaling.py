"""Benchmark: env steps/s and gradient steps/s of `qwm train` on 1, 2, 4, ... GPUs of one host.

Each configuration is a real training run under ``torch.distributed.run`` (``qwm train --gpus N``)
for a fixed number of env steps per GPU; the figures are read back from the run's TensorBoard
scalars (``perf/env_steps_per_s``, ``perf/updates_per_s`` for QWM; rsl_rl's ``Perf/total_fps``
for the PPO variants), together with the device names.

    python bench/multi_gpu_scaling.py --gpus 1 2 4 --algo qwm --preset paper --envs-per-gpu 2048 \\
        --steps-per-gpu 400000 --out bench/results/multi_gpu_scaling.json
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path


def last_scalar(run_dir: Path, tags: tuple[str, ...]) -> float | None:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    values = []
    for events in sorted(run_dir.rglob("events.out.tfevents.*")):
        acc = EventAccumulator(str(events), size_guidance={"scalars": 0})
        acc.Reload()
        for tag in tags:
            if tag in acc.Tags().get("scalars", []):
                values = [e.value for e in acc.Scalars(tag)]
    return values[-1] if values else None


def main() -> None:
    import torch

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--gpus", type=int, nargs="+", default=[1, 2, 4])
    parser.add_argument("--algo", default="qwm")
    parser.add_argument("--preset", default="paper")
    parser.add_argument("--envs-per-gpu", type=int, default=2048)
    parser.add_argument("--steps-per-gpu", type=int, default=400_000)
    parser.add_argument("--out", type=Path, default=Path("bench/results/multi_gpu_scaling.json"))
    args = parser.parse_args()

    available = torch.cuda.device_count()
    results = {"devices": [torch.cuda.get_device_name(i) for i in range(available)], "algo": args.algo, "runs": []}
    for n in args.gpus:
        if n > available:
            results["runs"].append({"gpus": n, "skipped": f"only {available} CUDA device(s)"})
            continue
        run_dir = Path(tempfile.mkdtemp(prefix=f"qwm_scaling_{n}_"))
        cmd = [
            sys.executable, "-m", "qwm_newton.cli", "train", "--gpus", str(n), "--algo", args.algo,
            "--cohort", "all", "--holdout", "anymal_d", "--num-envs", str(n * args.envs_per_gpu),
            "--steps", str(n * args.steps_per_gpu), "--device", "cuda:0", "--out", str(run_dir),
        ]
        if args.algo == "qwm":
            cmd += ["--preset", args.preset]
        proc = subprocess.run(cmd, capture_output=True, text=True)
        run = {"gpus": n, "num_envs": n * args.envs_per_gpu, "returncode": proc.returncode}
        if proc.returncode != 0:
            run["stderr_tail"] = proc.stderr[-2000:]
        else:
            run["env_steps_per_s"] = last_scalar(run_dir, ("perf/env_steps_per_s", "Perf/total_fps"))
            run["grad_steps_per_s"] = last_scalar(run_dir, ("perf/updates_per_s",))
        results["runs"].append(run)
        print(json.dumps(run), flush=True)
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(results, indent=2))
    print(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
