#!/usr/bin/env bash
# Run a benchmark/training job on a GPU machine whose packed wheels are unpacked under /tmp/site.
#
# Getting the wheels there (one `run` call per part, back to back, from the repository root):
#   ../shared/tools/gpu-bundle -o .gpu -r bench/gpu-requirements.txt       # here, once (3 parts of ~44 MB)
#   run 1 (carry .gpu/a): mkdir -p /tmp/gp && cp .gpu/a/* /tmp/gp/        ... the same for b
#   run 3 (carry .gpu/c):
#     mkdir -p /tmp/gp /tmp/site && cp .gpu/c/* /tmp/gp/ && cat /tmp/gp/part* | xz -d | tar -x -C /tmp/site \
#       && bash bench/gpu_run.sh scene $OUT
#   later calls on the same warm machine: bash bench/gpu_run.sh ppo $OUT, and so on.
# (The first session bundled without pyvers, cloudpickle and GitPython/gitdb/smmap and carried them
# separately; bench/gpu-requirements.txt now lists them.)
#
# Usage: bench/gpu_run.sh MODE OUTDIR   (PPO_SECONDS, PME_SECONDS, WM_SECONDS, QWM_SECONDS shorten a mode's run)
#   scene : scene throughput, mixed vs single robot, 4096 and 8192 envs
#   scene-kernels : per-kernel GPU time of the mixed and the Go1 scene at 4096 envs (no CUDA graph)
#   ppo   : Go1 specialist PPO for ~4.5 min of wall time, then its learning curves and its last checkpoint
#   pme   : PME-PPO on the cohort holding out ANYmal-D for ~7 min, then its curves and its last checkpoint
#   bot   : PME-PPO then BoT-PPO on the cohort holding out ANYmal-D, BOT_SECONDS (default 240) each, their curves
#   wm    : world-model throughput (paper preset): eager, whole update compiled (CUDA graphs, plain), batch 64
#           (WM_VARIANTS picks the variants, WM_BATCH64=0 skips the batch-64 run)
#   wm-update : the same train_step variants on a synthetic replay (no simulator, no Warp compilation; it needs
#               only PyTorch, so it runs on a bare machine, without the wheel parts; WM_BATCH sets the sequences per
#               update, e.g. 64 for the issue's larger-batch route to 28k replayed steps/s; WM_PRESET and WM_ENVS another
#               preset and env count, e.g. WM_PRESET=trot WM_ENVS=1792 for the default cohort run's update)
#   qwm   : a ~5 min QWM run (paper preset, holdout ANYmal-D) with curves
#   qwm-long : QWM_SECONDS (default 540) more of one long QWM run in /tmp/qwm_long, resumed where the last
#              call stopped: back-to-back calls on one warm machine make the issue's 25-minute run
#   qwm-bg : the same run in the background (its own process session, so it trains on between calls and
#            while the curves are written): start or find it, wait QWM_SECONDS (default 240), return curves
#            (QWM_PRESET, QWM_ENVS, QWM_DEVICE change the run, for qwm-long too: QWM_PRESET=debug
#            QWM_DEVICE=cpu tries it here)
#   qwm-bg-stop : the last call of such a run: SIGTERM it (it checkpoints), then `qwm eval` of its policy
#            (OUTDIR/<run>_eval.json) and `qwm open-loop` of its world model on all eight robots
#            (OUTDIR/<run>_open_loop.json; OPEN_LOOP=0 skips it), the model's rating of its policy from its own
#            states on RATE_ROBOTS (OUTDIR/<run>_rating_<robot>.json, bench/imagined_returns.py), and its curves;
#            CKPT_BACK=1 also returns the checkpoint in 15 MiB parts (OUTDIR/<run>_ckpt.part00, ...), CKPT_BACK=agent
#            its agent copy without the replay (bench/agent_checkpoint.py), in the same parts; that copy carries the run
#            on in a later session: carry it (e.g. with .gpu/c), `mkdir -p /tmp/<run> && cp <copy> /tmp/<run>/ckpt_<steps>
#            .safetensors` (the name qwm-bg-stop printed), then qwm-bg resumes it with the replay prefilled again: one
#            sequence length per env (32 steps x 1,792 envs = 57,344 env steps for the trot cohort) collected without
#            updates, which QWM_STEPS must leave room for (session 31's resumed c11 stopped inside them)
#   warp-cache-check : build and step the scene (2048 envs, CHECK_ENVS) and count the CUDA modules it still
#              had to compile after the restored cache (bench/warp_cache_aot.py --check)
# Warp's kernel cache (a fresh machine spends ~120 s of its first training call compiling it): every mode
# ends by printing the cache's size; WARP_CACHE_OUT=1 also packs it into OUTDIR/warp_cache.tar.xz (it
# comes back if under 16 MiB). Without a GPU, `python bench/warp_cache_aot.py --out .gpu/warp_cache.tar.xz`
# builds the scene's modules for sm_90 here (~5 min on two cores, ~3 MB). Either file is carried with
# the first part (carry [".gpu/a", ".gpu/warp_cache.tar.xz"], cp .gpu/a/* .gpu/warp_cache.tar.xz /tmp/gp/),
# and unpacked into the cache before the mode runs (the same code and Warp version give the same hashes).
set -uo pipefail
mode=$1 out=$2
repo=$(pwd)
mkdir -p "$out"
# the package, one copy per call (no pip install there): a background run started by an earlier call keeps
# importing from its own
pkg=/tmp/pkg-$(date +%s%N)
mkdir -p "$pkg" && cp -r qwm_newton "$pkg/"
export PYTHONPATH=/tmp/site:$pkg
# Warp's kernel cache folder (one Python start-up to ask; it does not move during the call)
cache=$(python -c "import warp; warp.init(); print('WARP_CACHE=' + str(warp.config.kernel_cache_dir))" 2>/dev/null \
  | sed -n 's/^WARP_CACHE=//p')
for packed in "$repo/.gpu/warp_cache.tar.xz" /tmp/gp/warp_cache.tar.xz; do
  if [ -f "$packed" ]; then
    [ -n "$cache" ] && mkdir -p "$cache" && tar -xJf "$packed" -C "$cache" \
      && echo "warp kernel cache restored from $packed into $cache"
    break
  fi
done
cuda_modules() { [ -n "${1:-}" ] && [ -d "$1" ] && find "$1" -name '*.ptx' -o -name '*.cubin' | sort; }
cuda_modules "$cache" > /tmp/warp_modules_before
cd /tmp  # from the repository root its own qwm_newton/ would be imported instead of this call's copy
quiet() { grep -v "Warning\|warn(\|import_mujoco\|set_const"; }
report() {  # run_dir name title: curves (PNG + JSON) and the run's TensorBoard events (every scalar) into OUTDIR
  python -c "import json; from qwm_newton.eval.curves import write_report; print(json.dumps(write_report('$1', '$out/$2', '$3')))" 2>&1 | quiet | tail -3
  n=0; for f in $(find "$1" -name 'events.out.tfevents.*' | sort); do cp "$f" "$out/$2.$n.tfevents" && n=$((n + 1)); done
}
# the long run of qwm-long and qwm-bg (QWM_ARGS adds options, e.g. "--set behavior.entropy_coef=3e-4"; QWM_STEPS ends
# it by itself at that many env steps, e.g. a control stopped where another run's checkpoint was taken); QWM_RUN
# names it (its folder /tmp/$QWM_RUN, pid and log beside it), so several can train side by side on one GPU;
# QWM_COHORT and QWM_HOLDOUT (empty: none) choose its robots
run_name=${QWM_RUN:-qwm_long}
run_dir=/tmp/$run_name
holdout=(--holdout "${QWM_HOLDOUT-anymal_d}")
[ -z "${QWM_HOLDOUT-anymal_d}" ] && holdout=()
long_run=(--cohort "${QWM_COHORT:-all}" "${holdout[@]}" --preset "${QWM_PRESET:-paper}" --num-envs "${QWM_ENVS:-2048}" ${QWM_ARGS:-}
          --steps "${QWM_STEPS:-500000000}" --device "${QWM_DEVICE:-cuda:0}" --out "$run_dir")
case $mode in
  scene)  # force contacts (the default); if the force sensor cannot run in the CUDA graph, geometric
    timeout 420 python "$repo/bench/scene_throughput.py" --num-envs 4096 8192 --steps 100 --warmup 10 --device cuda:0 \
      --commit "${QWM_COMMIT:-}" --out "$out/scene_throughput.json" 2>&1 | quiet | grep '^{\|Error\|error' \
      || timeout 300 python "$repo/bench/scene_throughput.py" --num-envs 4096 --steps 50 --warmup 5 --device cuda:0 \
        --contact-sensing geometry --commit "${QWM_COMMIT:-}" --out "$out/scene_throughput_geometry.json" 2>&1 | quiet | grep '^{' ;;
  scene-kernels)  # where the mixed scene's extra time goes: per-kernel GPU time, mixed vs Go1, 4096 envs
    timeout 420 python "$repo/bench/scene_throughput.py" --num-envs 4096 --steps 5 --warmup 5 --kernel-timing 10 \
      --device cuda:0 --commit "${QWM_COMMIT:-}" --out "$out/scene_kernels_4096.json" 2>&1 | quiet | tail -2 | cut -c1-2000 ;;
  ppo)
    timeout -s INT "${PPO_SECONDS:-280}" python -m qwm_newton.cli train --algo specialist --robot go1 --num-envs 4096 --steps 200000000 \
      --device cuda:0 --out /tmp/spec_go1 2>&1 | quiet | tail -3
    report /tmp/spec_go1 ppo_specialist_go1 "PPO specialist Go1"
    # the policy itself (a walking Go1 actor, < 1 MB): the data policy of `qwm train --collect-with`
    ckpt=$(ls -t /tmp/spec_go1/ckpt_*.safetensors 2>/dev/null | head -1)
    [ -n "$ckpt" ] && cp "$ckpt" "$out/ppo_specialist_go1.safetensors" ;;
  pme)
    timeout -s INT "${PME_SECONDS:-420}" python -m qwm_newton.cli train --algo pme-ppo --cohort all --holdout anymal_d --num-envs 4096 \
      --steps 400000000 --device cuda:0 --out /tmp/pme_ppo 2>&1 | quiet | tail -3
    report /tmp/pme_ppo pme_ppo_holdout_anymal_d "PME-PPO, holdout anymal_d"
    # its last checkpoint (a few MB): the cohort's closed-loop gaits, for `bench/trot_prior.py --commands V --policy`
    ckpt=$(ls -t /tmp/pme_ppo/ckpt_*.safetensors 2>/dev/null | head -1)
    [ -n "$ckpt" ] && cp "$ckpt" "$out/pme_ppo_holdout_anymal_d.safetensors" ;;
  bot)  # BoT-PPO and PME-PPO on the cohort holding out ANYmal-D, the same wall-clock each, one after the other in one
         # call (same machine): their curves, whose perf/ scalars give each one's env steps/s with updates (issue 22)
    for algo in pme-ppo bot-ppo; do
      timeout -s INT "${BOT_SECONDS:-240}" python -m qwm_newton.cli train --algo $algo --cohort all --holdout anymal_d \
        --num-envs 4096 --steps 400000000 --device cuda:0 --out /tmp/$algo 2>&1 | quiet | tail -2
      report /tmp/$algo ${algo//-/_}_holdout_anymal_d_${BOT_SECONDS:-240}s "$algo, holdout anymal_d"
    done ;;
  wm)
    # bf16 and the per-step compiled RSSM were measured on an H100 (no gain); the default times the rest
    timeout "${WM_SECONDS:-400}" python "$repo/bench/wm_throughput.py" --preset paper --num-envs 2048 --train-ratio 0.5 --updates 20 \
      --iterations 20 --variants "${WM_VARIANTS:-eager,update_compiled_cudagraphs,update_compiled}" --device cuda:0 \
      --out "$out/wm_throughput.json" 2>&1 | quiet | tail -14
    # the batch lever: if the update is dispatch-bound, 64 sequences cost about what 16 do (WM_BATCH64=0 skips it)
    [ "${WM_BATCH64:-1}" = 0 ] || timeout 150 python "$repo/bench/wm_throughput.py" --preset paper --num-envs 2048 --train-ratio 0.5 --batch-size 64 \
      --updates 5 --iterations 5 --variants eager --device cuda:0 --out "$out/wm_throughput_b64.json" 2>&1 | quiet | tail -3 ;;
  wm-update)  # train_step only, on a synthetic replay: no simulator, so no Warp compilation on a fresh machine
    timeout "${WM_SECONDS:-400}" python "$repo/bench/wm_throughput.py" --preset "${WM_PRESET:-paper}" --num-envs "${WM_ENVS:-2048}" \
      --synthetic-replay --updates 20 \
      ${WM_BATCH:+--batch-size "$WM_BATCH"} --variants "${WM_VARIANTS:-eager,update_compiled_cudagraphs,update_compiled}" --device cuda:0 \
      --out "$out/wm_update.json" 2>&1 | quiet | tail -14 ;;
  qwm)
    timeout -s INT 330 python -m qwm_newton.cli train --cohort all --holdout anymal_d --preset paper --num-envs 2048 \
      --steps 50000000 --device cuda:0 --out /tmp/qwm_paper 2>&1 | quiet | tail -3
    report /tmp/qwm_paper qwm_paper "QWM paper preset, holdout anymal_d" ;;
  qwm-long)
    resume=$([ -d "$run_dir" ] && echo --resume)
    timeout -s INT "${QWM_SECONDS:-540}" python -m qwm_newton.cli train "${long_run[@]}" $resume 2>&1 | quiet | tail -3
    report "$run_dir" "$run_name" "QWM $run_name" ;;
  qwm-bg)  # the same long run in its own process session (setsid), which outlives the call: each call
           # starts it if it is not running (resuming $run_dir), waits QWM_SECONDS, then returns the curves
    pid=$(cat "$run_dir.pid" 2>/dev/null)
    if [ -z "$pid" ] || ! kill -0 "$pid" 2>/dev/null; then
      resume=$(ls "$run_dir"/ckpt_*.safetensors >/dev/null 2>&1 && echo --resume)
      setsid python -m qwm_newton.cli train "${long_run[@]}" $resume >> "$run_dir.log" 2>&1 < /dev/null &
      echo $! > "$run_dir.pid" && echo "qwm-bg: started $run_name (pid $!) ${resume:-fresh}"
    else
      echo "qwm-bg: $run_name (pid $pid) is still going"
    fi
    pid=$(cat "$run_dir.pid")
    for _ in $(seq "${QWM_SECONDS:-240}"); do kill -0 "$pid" 2>/dev/null || break; sleep 1; done
    kill -0 "$pid" 2>/dev/null || echo "qwm-bg: $run_name has stopped"
    quiet < "$run_dir.log" | tr '\r' '\n' | tail -4
    report "$run_dir" "$run_name" "QWM $run_name" ;;
  qwm-bg-stop)  # the last call: SIGTERM the background run, which checkpoints its last step
                # (qwm_newton/learning/signals.py), then score that world model open loop on every robot and
                # its policy closed loop (qwm eval, EVAL_ROBOTS, default: the run's holdout, else its cohort)
    pid=$(cat "$run_dir.pid" 2>/dev/null)
    if [ -n "$pid" ] && kill -0 "$pid" 2>/dev/null; then
      kill -TERM "$pid"
      for _ in $(seq 180); do kill -0 "$pid" 2>/dev/null || break; sleep 1; done
      echo "qwm-bg-stop: $run_name (pid $pid) has $(kill -0 "$pid" 2>/dev/null && echo "not stopped" || echo stopped)"
    fi
    ckpt=$(ls -t "$run_dir"/ckpt_*.safetensors 2>/dev/null | head -1)
    if [ -n "$ckpt" ]; then
      echo "qwm-bg-stop: $ckpt"
      python -m qwm_newton.cli eval "$ckpt" ${EVAL_ROBOTS:+--robots "$EVAL_ROBOTS"} --num-envs "${EVAL_ENVS:-256}" --steps 1000 \
        --device "${QWM_DEVICE:-cuda:0}" --json > "$out/${run_name}_eval.json" 2> /tmp/eval.err || quiet < /tmp/eval.err | tail -3
      python -c "import json; r = json.load(open('$out/${run_name}_eval.json')); print(r)" 2>&1 | cut -c1-1500
      [ "${OPEN_LOOP:-1}" = 0 ] || { python -m qwm_newton.cli open-loop "$ckpt" --robots "${OPEN_LOOP_ROBOTS:-a1,anymal_b,anymal_c,anymal_d,b2,go1,go2,spot}" \
        --num-envs "${OPEN_LOOP_ENVS:-256}" --device "${QWM_DEVICE:-cuda:0}" --json > "$out/${run_name}_open_loop.json" \
        2> /tmp/open_loop.err || quiet < /tmp/open_loop.err | tail -3; }
      # CKPT_BACK=1: the checkpoint itself, in 15 MiB parts (a call returns files of 16 MiB at most, 8 in all, about
      # 64 MiB together: at 256 envs a smoke checkpoint is 91 MB, its replay 69 of them); CKPT_BACK=agent: its agent
      # copy without the replay (bench/agent_checkpoint.py; 24 MB for that run), enough for qwm eval and
      # bench/command_response.py; here, `cat <run>_ckpt.part* > <run>.safetensors` joins the parts
      back=$ckpt
      [ "${CKPT_BACK:-0}" = agent ] && back=/tmp/${run_name}_agent.safetensors \
        && python "$repo/bench/agent_checkpoint.py" "$ckpt" "$back"
      [ "${CKPT_BACK:-0}" != 0 ] && split -b 15m -d "$back" "$out/${run_name}_ckpt.part" && ls -l "$out/${run_name}_ckpt.part"*
      # the model's rating of its own policy from that policy's states (bench/imagined_returns.py; a paper-size checkpoint
      # is too large to come back): RATE_ROBOTS, default none
      for robot in $(echo "${RATE_ROBOTS:-}" | tr , " "); do
        timeout 300 python "$repo/bench/imagined_returns.py" "$ckpt" --teacher "$ckpt" --robot "$robot" --num-envs 64 \
          --steps 64 --out "$out/${run_name}_rating_$robot.json" 2>&1 | quiet | tail -2 | cut -c1-600
      done
    fi
    report "$run_dir" "$run_name" "QWM $run_name" ;;
  warp-cache-check)
    timeout 400 python "$repo/bench/warp_cache_aot.py" --check cuda:0 --num-envs "${CHECK_ENVS:-2048}" 2>&1 | quiet \
      | tail -50 | tee "$out/warp_cache_check.json" ;;
  *) echo "unknown mode $mode" >&2; exit 2 ;;
esac
ls -la "$out"
# how large Warp's kernel cache has grown; WARP_CACHE_OUT=1 packs it into OUTDIR (see the top)
if [ -n "$cache" ] && [ -d "$cache" ]; then
  du -sh "$cache"
  echo "warp: $(cuda_modules "$cache" | comm -13 /tmp/warp_modules_before - | wc -l) CUDA modules compiled in this call," \
    "$(wc -l < /tmp/warp_modules_before) were in the cache"
  if [ "${WARP_CACHE_OUT:-0}" = 1 ]; then  # (an if: a false test as the last command made the call's exit code 1)
    tar -cf - -C "$cache" . | xz -T0 -6 > "$out/warp_cache.tar.xz" && ls -la "$out/warp_cache.tar.xz"
  fi
fi
