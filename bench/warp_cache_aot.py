"""Pre-build Warp's CUDA kernel cache on a machine without a GPU, to spare a fresh GPU machine its compile.

A fresh GPU machine spends ~120 s of its first training call compiling the Warp modules of the
scene (Newton, MuJoCo Warp and this project's kernels). Warp's NVRTC compiles CUDA code without a
driver, so this script builds the environment on the CPU (which defines and loads every module the
env step uses, with the same source as on CUDA), then compiles each loaded module for the given
SM architecture ahead of time (``warp.compile_aot_module``), as PTX and as CUBIN: which of the two
a machine loads depends on its driver (PTX when the driver is at least as new as Warp's CUDA
toolkit, else CUBIN). Only the CUDA artifacts and their metadata are packed::

    python bench/warp_cache_aot.py --arch 90 --out .gpu/warp_cache.tar.xz

``bench/gpu_run.sh`` unpacks a carried ``.gpu/warp_cache.tar.xz`` (or ``/tmp/gp/warp_cache.tar.xz``)
into the GPU machine's kernel cache before its mode runs. Its mode ``warp-cache-check`` runs this
script with ``--check cuda:0``: the scene is built and stepped on the GPU and the CUDA artifacts
the cache gained are counted (0: every module came from the cache) with the time it took.
Modules that only CUDA code paths use and launches with a non-default block size are not covered;
the check shows whether any are left.
"""

from __future__ import annotations

import argparse
import io
import json
import lzma
import tarfile
import tempfile
import time
from pathlib import Path

CUDA_BINARIES = (".ptx", ".cubin")
"""Compiled CUDA modules; with the ``.meta`` file beside them, what a CUDA load reads from the cache."""


def loaded_modules() -> list:
    """The Warp modules loaded on some device so far in this process."""
    import warp._src.context as context

    return [m for m in context.user_modules.values() if getattr(m, "execs", None)]


def cuda_artifacts(cache_dir: Path) -> set[str]:
    """The compiled CUDA modules (PTX and CUBIN files) in a kernel cache."""
    return {str(p.relative_to(cache_dir)) for p in cache_dir.rglob("*") if p.suffix in CUDA_BINARIES}


def pack_cuda_artifacts(cache_dir: Path, out: Path) -> tuple[int, int]:
    """Write the CUDA binaries under ``cache_dir`` and the ``.meta`` files of their module folders into the
    xz-compressed tar ``out`` (sources, CPU objects and CPU-only folders are left out); (files, bytes)."""
    buffer = io.BytesIO()
    files = 0
    cuda_folders = {(cache_dir / name).parent for name in cuda_artifacts(cache_dir)}
    with tarfile.open(fileobj=buffer, mode="w") as tar:
        for path in sorted(cache_dir.rglob("*")):
            if path.is_file() and path.parent in cuda_folders and path.suffix in (*CUDA_BINARIES, ".meta"):
                tar.add(path, arcname=str(path.relative_to(cache_dir)))
                files += 1
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_bytes(lzma.compress(buffer.getvalue(), preset=6))
    return files, out.stat().st_size


def build_and_step(robots: tuple[str, ...], num_envs: int, device: str, steps: int):
    """Build the scene of ``robots`` and take ``steps`` random steps, which loads every module a step uses."""
    import torch

    from qwm_newton.sim.env import EnvConfig, HeteroLocomotionEnv

    env = HeteroLocomotionEnv(EnvConfig(robots=robots, num_envs=num_envs, device=device))
    generator = torch.Generator(device=env.device).manual_seed(0)
    actions = torch.empty(env.num_envs, env.num_actions, device=env.device)
    for _ in range(steps):
        env.step(actions.uniform_(-1.0, 1.0, generator=generator))
    env.reset()
    if str(env.device).startswith("cuda"):
        torch.cuda.synchronize()
    return env


def main() -> None:
    from qwm_newton.robots.cohort import ROBOT_IDS

    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--arch", type=int, default=90, help="SM architecture (90: H100 and H200)")
    parser.add_argument("--holdout", default="anymal_d", choices=ROBOT_IDS, help="robot left out of the scene, as in the paper run")
    parser.add_argument("--steps", type=int, default=30, help="env steps on the CPU to load the step's modules")
    parser.add_argument("--out", type=Path, default=Path(".gpu/warp_cache.tar.xz"))
    parser.add_argument("--check", metavar="DEVICE", help="instead: build and step the scene on DEVICE (cuda:0) with "
                        "the machine's own kernel cache and count the CUDA modules it had to compile")
    parser.add_argument("--num-envs", type=int, default=2048, help="with --check: envs of the scene")
    args = parser.parse_args()

    import warp as wp

    robots = tuple(r for r in ROBOT_IDS if r != args.holdout)
    if args.check:
        wp.init()
        cache_dir = Path(wp.config.kernel_cache_dir)
        before = cuda_artifacts(cache_dir)
        t0 = time.perf_counter()
        build_and_step(robots, args.num_envs, args.check, args.steps)
        compiled = sorted(cuda_artifacts(cache_dir) - before)
        print(json.dumps({"device": wp.get_device(args.check).name, "cached_artifacts_before": len(before),
                          "compiled": len(compiled), "compiled_modules": compiled[:40],
                          "build_and_step_s": round(time.perf_counter() - t0, 1), "num_envs": args.num_envs}, indent=2))
        return

    cache = Path(tempfile.mkdtemp(prefix="qwm_warp_aot_"))
    wp.config.kernel_cache_dir = str(cache)
    wp.init()
    cache_dir = Path(wp.config.kernel_cache_dir)  # Warp adds its version folder
    t0 = time.perf_counter()
    build_and_step(robots, len(robots), "cpu", args.steps)
    modules = loaded_modules()
    t_env = time.perf_counter() - t0
    failed = []
    for module in modules:
        for use_ptx in (True, False):
            try:
                wp.compile_aot_module(module, arch=args.arch, use_ptx=use_ptx)
            except Exception as exc:  # a module NVRTC cannot build here is left to the GPU machine
                failed.append(f"{module.name} ({'ptx' if use_ptx else 'cubin'}): {type(exc).__name__}")
    files, size = pack_cuda_artifacts(cache_dir, args.out)
    print(json.dumps({
        "arch": args.arch, "modules": len(modules), "failed": failed, "files": files,
        "packed_bytes": size, "out": str(args.out), "env_s": round(t_env, 1),
        "compile_s": round(time.perf_counter() - t0 - t_env, 1), "warp": wp.config.version,
    }, indent=2))


if __name__ == "__main__":
    main()
