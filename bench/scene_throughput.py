"""Benchmark: control env-steps/s of the mixed eight-robot scene vs a single-robot scene.

Runs the full environment step (PD at the physics rate, MuJoCo Warp physics, state features,
foot timers, commands, rewards, observations with noise, randomisation and resets) with random
actions, and writes the figures with the device name to a JSON file.

    python bench/scene_throughput.py --num-envs 4096 --steps 200 --device cuda:0 --out bench/results.json
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path


def kernel_times(env, steps: int, gen, actions) -> list[dict]:
    """Per-kernel GPU time (ms per control step) over ``steps`` steps, largest first (Warp activity timing)."""
    import warp as wp

    wp.timing_begin(cuda_filter=wp.TIMING_KERNEL | wp.TIMING_KERNEL_BUILTIN, synchronize=True)
    for _ in range(steps):
        env.step(actions.uniform_(-1.0, 1.0, generator=gen))
    results = wp.timing_end(synchronize=True)
    totals: dict[str, list[float]] = {}
    for r in results:
        entry = totals.setdefault(r.name, [0.0, 0])
        entry[0] += r.elapsed
        entry[1] += 1
    rows = [{"kernel": k, "ms_per_step": round(v[0] / steps, 4), "launches_per_step": v[1] / steps} for k, v in totals.items()]
    return sorted(rows, key=lambda row: -row["ms_per_step"])[:25]


def measure(
    robots: tuple[str, ...], num_envs: int, steps: int, warmup: int, device: str, contact_sensing: str, kernel_timing: int = 0
) -> dict:
    import torch

    from qwm_newton.sim.env import EnvConfig, HeteroLocomotionEnv
    from qwm_newton.sim.scene import SceneConfig

    t0 = time.perf_counter()
    # kernel timing needs the kernels launched one by one, not replayed from a CUDA graph
    scene = SceneConfig(contact_sensing=contact_sensing, use_cuda_graph=kernel_timing == 0)
    env = HeteroLocomotionEnv(EnvConfig(robots=robots, num_envs=num_envs, seed=0, device=device, scene=scene))
    build_s = time.perf_counter() - t0
    gen = torch.Generator(device=env.device).manual_seed(0)
    actions = torch.empty(num_envs, 12, device=env.device)
    for _ in range(warmup):
        env.step(actions.uniform_(-1.0, 1.0, generator=gen))
    if kernel_timing:  # instead of the timed steps
        return {"robots": list(robots), "num_envs": num_envs, "kernels": kernel_times(env, kernel_timing, gen, actions)}
    if env.device.startswith("cuda"):
        torch.cuda.synchronize()
    t0 = time.perf_counter()
    for _ in range(steps):
        env.step(actions.uniform_(-1.0, 1.0, generator=gen))
    if env.device.startswith("cuda"):
        torch.cuda.synchronize()
    elapsed = time.perf_counter() - t0
    return {
        "robots": list(robots),
        "num_envs": num_envs,
        "steps": steps,
        "build_s": round(build_s, 2),
        "seconds": round(elapsed, 3),
        "env_steps_per_s": round(num_envs * steps / elapsed, 1),
    }


def main() -> None:
    from qwm_newton.robots.cohort import ROBOT_IDS

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--num-envs", type=int, nargs="+", default=[4096])
    parser.add_argument("--steps", type=int, default=200)
    parser.add_argument("--warmup", type=int, default=20)
    parser.add_argument("--device", default="cuda:0")
    parser.add_argument("--single-robot", default="go1")
    parser.add_argument("--contact-sensing", choices=("force", "geometry"), default="force")
    parser.add_argument("--kernel-timing", type=int, default=0, metavar="STEPS",
                        help="instead of throughput: per-kernel GPU time over STEPS steps without the CUDA graph")
    parser.add_argument("--commit", default="", help="commit the figures were taken at (recorded)")
    parser.add_argument("--out", type=Path, default=Path("bench/scene_throughput.json"))
    args = parser.parse_args()

    from qwm_newton.sim.warp_runtime import import_warp

    wp = import_warp()
    device_name = wp.get_device(args.device).name
    results = {"device": device_name, "commit": args.commit, "contact_sensing": args.contact_sensing, "runs": []}
    for n in args.num_envs:
        for robots in (ROBOT_IDS, (args.single_robot,)):
            run = measure(robots, n, args.steps, args.warmup, args.device, args.contact_sensing, args.kernel_timing)
            results["runs"].append(run)
            print(json.dumps(run), flush=True)
            args.out.parent.mkdir(parents=True, exist_ok=True)
            args.out.write_text(json.dumps(results, indent=2))
    print(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
