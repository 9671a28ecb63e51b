#!/usr/bin/env bash
# Run a benchmark/training job on a GPU machine that has the packed wheels under /tmp/site
# (see README "Performance" for how the parts get there). Usage: bench/gpu_run.sh MODE OUTDIR
#   scene   : scene throughput, mixed vs single robot, 4096 and 8192 envs
#   ppo     : Go1 specialist PPO for ~4.5 min of wall time, then its learning curves
#   wm      : world-model throughput (paper preset), then a short QWM training run with curves
set -uo pipefail
mode=$1 out=$2
mkdir -p "$out"
# an installed-like layout: cli/ and kernels/ inside the package, as setuptools maps them
rm -rf /tmp/pkg && mkdir -p /tmp/pkg && cp -r qwm_newton /tmp/pkg/ && cp -r kernels /tmp/pkg/qwm_newton/kernels \
  && cp -r cli /tmp/pkg/qwm_newton/cli && cp -r usd_assets /tmp/pkg/qwm_newton/usd_assets
export PYTHONPATH=/tmp/site:/tmp/pkg
quiet() { grep -v "Warning\|warn(\|import_mujoco\|set_const"; }
case $mode in
  scene)
    timeout 560 python bench/scene_throughput.py --num-envs 4096 8192 --steps 100 --warmup 10 --device cuda:0 \
      --out "$out/scene_throughput.json" 2>&1 | quiet | grep '^{' ;;
  ppo)
    timeout -s INT 300 python - <<PY 2>&1 | quiet | tail -5
from pathlib import Path
from qwm_newton.ppo import isaaclab_flat_config, train_ppo
train_ppo("specialist", (), (), 4096, 200_000_000, 0, "cuda:0", Path("/tmp/spec_go1"), False, "go1", isaaclab_flat_config("go1"))
PY
    python -c "import json; from qwm_newton.curves import write_report; print(json.dumps(write_report('/tmp/spec_go1', '$out/ppo_specialist_go1', 'PPO specialist Go1')))" 2>&1 | quiet | tail -3 ;;
  wm)
    timeout 200 python bench/wm_throughput.py --preset paper --num-envs 2048 --train-ratio 0.5 --updates 20 --iterations 20 \
      --device cuda:0 --out "$out/wm_throughput.json" 2>&1 | quiet | tail -14
    timeout -s INT 330 python -m qwm_newton.cli.app train --cohort all --holdout anymal_d --preset paper --num-envs 2048 \
      --steps 5000000 --device cuda:0 --out /tmp/qwm_paper 2>&1 | quiet | tail -3
    python -c "import json; from qwm_newton.curves import write_report; print(json.dumps(write_report('/tmp/qwm_paper', '$out/qwm_paper', 'QWM paper preset, holdout anymal_d')))" 2>&1 | quiet | tail -3 ;;
esac
ls -la "$out"
