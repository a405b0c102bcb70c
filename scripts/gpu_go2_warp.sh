#!/usr/bin/env bash
# One prepared GPU session for the Go2 MuJoCo Warp backend, speed numbers first, training last,
# each stage once (a rerun skips the stages with a DONE marker in OUT_DIR and those that no longer
# fit the budget):
#   bench_go2    scripts/bench_go2.py: policy steps/s at 64..4096 envs (the first Warp CUDA kernel
#                compile happens here; later processes load the kernels from Warp's cache)
#   bench_ppo    scripts/bench_ppo.py: PPO+PEGrad against penalty, full loop, NUM_ENVS envs
#   tests        tests/test_go2.py's Warp-vs-C comparison on DEVICE
#   train_*      ppo_pegrad_go2.py pegrad then penalty, TRAIN_STEPS each, at most TRAIN_SECONDS each
#                (then stopped with SIGINT at its last checkpoint; the next call resumes it with
#                --resume); the evaluation protocols (C backend, CPU) run at the end of a finished run
# Nothing here has run on a GPU yet; it all runs on a CPU with DEVICE=cpu and tiny knobs
# (tests/test_gpu_carry.py). scripts/gpu/README.md has the call plan for a 15-minute GPU loan.
#
#   bash scripts/gpu_go2_warp.sh                       # defaults below
#   BUDGET_S=280 bash scripts/gpu_go2_warp.sh          # stop starting stages that do not fit
#   TRAIN_STEPS=20000000 TRAIN_SECONDS=1800 bash scripts/gpu_go2_warp.sh   # a longer training pair
#
# Knobs (environment): OUT_DIR (runs/gpu_go2_warp), DEVICE (cuda), NUM_ENVS (4096), BENCH_ENVS
# ("64 256 1024 4096"), BENCH_SECONDS (1.5), PPO_ITERS (3), TRAIN_STEPS per method (4096*24*30,
# about 2.9M), TRAIN_SECONDS per method (120), CKPT_STEPS (4096*24*5), TRAIN_ARGS (further flags of
# both training runs), PPO_ARGS (of bench_ppo.py), SKIP (stage names, e.g. "tests train"),
# BUDGET_S / DEADLINE, DRY_RUN, OUT (the device tool's return folder: see scripts/gpu/lib.sh).
set -uo pipefail
cd "$(dirname "$0")/.."
. scripts/gpu/lib.sh
gpu_init gpu_go2_warp runs/gpu_go2_warp
DEVICE="${DEVICE:-cuda}"
NUM_ENVS="${NUM_ENVS:-4096}"
BENCH_ENVS="${BENCH_ENVS:-64 256 1024 4096}"
BENCH_SECONDS="${BENCH_SECONDS:-1.5}"
PPO_ITERS="${PPO_ITERS:-3}"
TRAIN_STEPS="${TRAIN_STEPS:-$((4096 * 24 * 30))}"
TRAIN_SECONDS="${TRAIN_SECONDS:-120}"
CKPT_STEPS="${CKPT_STEPS:-$((4096 * 24 * 5))}"
TRAIN_ARGS="${TRAIN_ARGS:-}"
PPO_ARGS="${PPO_ARGS:-}"
SKIP=" ${SKIP:-} "
export OMP_NUM_THREADS="${OMP_NUM_THREADS:-4}"
skip() { [[ "$SKIP" == *" $1 "* ]]; }

gpu_need torch mujoco warp mujoco_warp tyro gymnasium || exit 3
gpu_unpack_resume
[ "${DRY_RUN:-0}" = 1 ] || { nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader 2>/dev/null || echo "no nvidia-smi"
  "$PYTHON" -c "import envs.go2_warp as w, warp; print('warp', warp.__version__, 'device', w.default_device(), 'kernel cache', w.kernel_cache_dir())"
  date -u +%FT%TZ; } 2>&1 | tee "$OUT_DIR/gpu.txt"

# shellcheck disable=SC2086  # BENCH_ENVS and the *_ARGS knobs are word lists
skip bench_go2 || gpu_stage bench_go2 120 "$PYTHON" scripts/bench_go2.py --backend warp --device "$DEVICE" \
  --num-envs $BENCH_ENVS --seconds "$BENCH_SECONDS" --no-raw
skip bench_ppo || gpu_stage bench_ppo 90 "$PYTHON" scripts/bench_ppo.py --env-backend warp --device "$DEVICE" \
  --num-envs "$NUM_ENVS" --iterations "$PPO_ITERS" --rounds 2 --torch-threads 4 $PPO_ARGS
skip tests || gpu_stage tests 60 "$PYTHON" -m pytest -q -p no:cacheprovider tests/test_go2.py \
  -k "test_warp_matches_rollout_backend and $DEVICE"

train() {  # train METHOD: a fresh run, or the resumed one; SIGINT after TRAIN_SECONDS (exit 130: not done)
  local m="$1" d="$OUT_DIR/train_$1"
  local dev=(--device "$DEVICE"); [ "$DEVICE" = cpu ] && dev=(--device cpu --no-cuda)
  if [ -f "$d/checkpoints/last.pt" ]; then
    set -- --resume "$d" --total-timesteps "$TRAIN_STEPS" --eval-every "$TRAIN_STEPS" --checkpoint-every "$CKPT_STEPS"
  else
    rm -rf "$d"
    # shellcheck disable=SC2086
    set -- --method "$m" --env-backend warp "${dev[@]}" --num-envs "$NUM_ENVS" --total-timesteps "$TRAIN_STEPS" \
      --eval-every "$TRAIN_STEPS" --checkpoint-every "$CKPT_STEPS" --run-dir "$d" $TRAIN_ARGS
  fi
  local secs="$TRAIN_SECONDS" left share
  left=$(gpu_left); share=$(( (left - 30) / TRAIN_LEFT ))  # the methods still to train share what is left
  [ "$share" -lt "$secs" ] && secs="$share"
  echo "train_$m: at most $secs s"
  timeout -s INT -k 60 "$secs" "$PYTHON" ppo_pegrad_go2.py "$@" 2>&1 \
    | grep --line-buffered -E '^(iter [0-9]*[05]/|evaluation|protocol|standing|walking|interrupted|estimate|error|Traceback|-)' 
  return "${PIPESTATUS[0]}"
}
if ! skip train; then
  TRAIN_LEFT=2
  for m in pegrad penalty; do
    gpu_stage "train_$m" 60 train "$m"
    TRAIN_LEFT=1
  done
  gpu_pack_resume train_pegrad train_penalty
fi
echo "gpu_go2_warp.sh: wrote $OUT_DIR"
