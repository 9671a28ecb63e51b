"""Benchmark: per-step latency of an exported policy in TorchScript and ONNX Runtime, one CPU thread, batch 1.

    python bench/policy_latency.py runs/train/ckpt_50000000.safetensors --out /tmp/policy_latency_qwm.json
    python bench/policy_latency.py policy.pt policy.onnx --steps 10000

A checkpoint is exported first (both formats, to a temporary folder); an exported file is timed in its own
runtime (``.pt``: ``torch.jit.load``, ``.onnx``: ONNX Runtime's CPU provider). Each step is one call at batch 1
on observations cycled from a fixed random set, with QWM's recurrent state (``deter``, ``stoch``, previous
action) fed back from the previous call as a deployment loop does; the warm-up calls are not counted. torch
runs with ``torch.set_num_threads(1)``, ONNX Runtime with ``intra_op_num_threads=1`` (and one inter-op
thread). Reports p50 / p99 / mean / max per step in microseconds against the goal p99 < 1 ms (the 50 Hz
control budget is 20 ms), with the machine (CPU model), the load averages before and after, the commit and the
torch and onnxruntime versions.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import tempfile
import time
from pathlib import Path

import numpy as np

GOAL_P99_US = 1000.0


def cpu_model() -> str:
    """The CPU's model name (``/proc/cpuinfo``), else what :mod:`platform` knows."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.lower().startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def _commit() -> str:
    out = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, cwd=Path(__file__).parent)
    return out.stdout.strip() or "unknown"


def _inputs(meta: dict, seed: int, count: int = 64):
    """``count`` observation/mu pairs [1, dim] (float32 numpy) and the zero recurrent state of ``meta``."""
    rng = np.random.default_rng(seed)
    dims = meta["dims"]
    obs = rng.standard_normal((count, 1, dims["obs"])).astype(np.float32)
    mu = rng.uniform(-1, 1, (count, 1, dims["mu"])).astype(np.float32)
    state = {}
    if "feedback" in meta:
        state = {name: np.zeros([1, *shape], np.float32) for name, shape in meta["state_shapes"].items()}
        state["prev_action"] = np.zeros((1, dims["action"]), np.float32)
    return obs, mu, state


def _time_loop(call, meta: dict, steps: int, warmup: int, seed: int) -> list[int]:
    """Per-step nanoseconds of ``call(feed) -> {output name: array}`` over ``steps`` steps after ``warmup``."""
    obs, mu, state = _inputs(meta, seed)
    feedback = meta.get("feedback", {})
    times = []
    for t in range(warmup + steps):
        k = t % len(obs)
        feed = {"obs": obs[k], "mu": mu[k]}
        if state:
            feed.update(state, is_first=np.array([t == 0]))
        start = time.perf_counter_ns()
        outs = call(feed)
        elapsed = time.perf_counter_ns() - start
        if t >= warmup:
            times.append(elapsed)
        state = {name: outs[source] for name, source in feedback.items()}
    return times


def time_torchscript(path: Path, steps: int, warmup: int, seed: int) -> tuple[dict, list[int]]:
    import torch

    extra = {"qwm.json": ""}
    module = torch.jit.load(str(path), _extra_files=extra)
    meta = json.loads(extra["qwm.json"])
    names = meta["inputs"]

    def call(feed):
        with torch.inference_mode():
            outs = module(*[torch.from_numpy(feed[name]) for name in names])
        outs = outs if isinstance(outs, tuple) else (outs,)
        return {name: value.numpy() for name, value in zip(meta["outputs"], outs)}

    return meta, _time_loop(call, meta, steps, warmup, seed)


def time_onnxruntime(path: Path, steps: int, warmup: int, seed: int) -> tuple[dict, list[int]]:
    import onnxruntime as ort

    options = ort.SessionOptions()
    options.intra_op_num_threads = 1
    options.inter_op_num_threads = 1
    options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    session = ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
    meta = json.loads(session.get_modelmeta().custom_metadata_map["qwm.json"])
    names = [o.name for o in session.get_outputs()]

    def call(feed):
        return dict(zip(names, session.run(None, feed)))

    return meta, _time_loop(call, meta, steps, warmup, seed)


def summary(times_ns: list[int]) -> dict:
    """p50 / p99 / mean / max of per-step times, in microseconds."""
    us = np.asarray(times_ns, dtype=np.float64) / 1e3
    return {
        "p50_us": round(float(np.percentile(us, 50)), 2),
        "p99_us": round(float(np.percentile(us, 99)), 2),
        "mean_us": round(float(us.mean()), 2),
        "max_us": round(float(us.max()), 2),
    }


def policy_files(sources: list[Path], folder: Path) -> list[tuple[Path, Path]]:
    """``(source, exported file)`` pairs: an exported file as it is; a checkpoint exported to both formats."""
    from qwm_newton.eval.export import FORMATS, export_policy

    files = []
    for i, source in enumerate(sources):
        if source.suffix.lower() in FORMATS.values():
            files.append((source, source))
            continue
        for fmt, suffix in FORMATS.items():
            files.append((source, export_policy(source, folder / f"{i}_{source.stem}{suffix}", fmt)))
    return files


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("policies", type=Path, nargs="+", help="exported policies (.pt, .onnx) or checkpoints (.safetensors)")
    parser.add_argument("--steps", type=int, default=10_000, help="timed steps per policy and runtime")
    parser.add_argument("--warmup", type=int, default=200, help="untimed calls first")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=None, help="write the JSON here (it is printed either way)")
    args = parser.parse_args()
    if args.steps < 1 or args.warmup < 0:
        parser.error("--steps must be positive and --warmup non-negative")

    import onnxruntime
    import torch

    torch.set_num_threads(1)
    try:
        torch.set_num_interop_threads(1)
    except RuntimeError:  # already set in this process
        pass
    results = []
    load_before = os.getloadavg()
    with tempfile.TemporaryDirectory() as tmp:
        for source, path in policy_files(args.policies, Path(tmp)):
            runtime, timer = ("onnxruntime", time_onnxruntime) if path.suffix.lower() == ".onnx" else ("torchscript", time_torchscript)
            meta, times = timer(path, args.steps, args.warmup, args.seed)
            row = {"source": str(source), "algo": meta["algo"], "runtime": runtime, "steps": len(times), **summary(times)}
            print(json.dumps(row), flush=True)
            results.append(row)
    record = {
        "bench": "policy_latency",
        "device": f"CPU ({cpu_model()})",
        "platform": platform.platform(),
        "cpu_count": os.cpu_count(),
        # other work on the machine shows in the tail of the distribution: the 1/5/15-minute load averages
        "load_average": {"start": [round(x, 2) for x in load_before], "end": [round(x, 2) for x in os.getloadavg()]},
        "commit": _commit(),
        "torch": torch.__version__,
        "onnxruntime": onnxruntime.__version__,
        "threads": 1,
        "batch": 1,
        "warmup": args.warmup,
        "goal_p99_us": GOAL_P99_US,
        "meets_goal": all(r["p99_us"] < GOAL_P99_US for r in results),
        "policies": results,
    }
    text = json.dumps(record, indent=1)
    if args.out is not None:
        args.out.write_text(text + "\n")
    print(text)


if __name__ == "__main__":
    main()
