#!/usr/bin/env bash
# One prepared GPU session for the SAC speed work, in the order the numbers matter, each stage
# once (a rerun skips the stages with a DONE marker in OUT_DIR and those that no longer fit):
#   bench    scripts/bench_update.py: ms per env step of the scripts' own steps, eager / compile /
#            cudagraphs, the paper's SimBa networks at dog-run's dimensions
#   parity   scripts/gpu/sac_parity.py: eager vs --compile --cudagraphs losses, same random numbers
#   census   scripts/gpu/sync_census.py: host syncs per step of the captured loop (CUDA only)
#   sps_*    sac_pegrad.py against sac_lambda.py --lam 0 on ENV, eager then fast (--compile
#            --cudagraphs; --compile on a CPU), one run each; sps_table: steady and whole-run SPS
# Nothing here has run on a GPU yet; every stage runs on a CPU with DEVICE=cpu (tests/test_gpu_carry.py
# runs it so, with tiny knobs). scripts/gpu/README.md has the call plan for a 15-minute GPU loan.
#
#   bash scripts/gpu_sac_speed.sh                              # defaults below
#   BUDGET_S=280 bash scripts/gpu_sac_speed.sh                 # stop starting stages that do not fit
#   DRY_RUN=1 bash scripts/gpu_sac_speed.sh                    # print the stages' commands only
#
# Knobs (environment): OUT_DIR (runs/gpu_sac_speed), DEVICE (cuda), ENV (dog-run), MODES ("eager
# compile cudagraphs"; cudagraphs is dropped on a CPU), BENCH_ARGS (bench_update.py's sizes:
# "--archs simba --iters 20 --repeats 3"), PARITY_ARGS (""), STEPS per SPS run (2500),
# LEARNING_STARTS (1000), LOG_EVERY (250), SPS_MODES ("eager fast"), SPS_ARGS (further flags of
# every SPS run), SKIP
# (stage names not to run, e.g. "census sps"), BUDGET_S / DEADLINE, DRY_RUN, and OUT (the device
# tool's return folder: see scripts/gpu/lib.sh).
set -uo pipefail
cd "$(dirname "$0")/.."
. scripts/gpu/lib.sh
gpu_init gpu_sac_speed runs/gpu_sac_speed
DEVICE="${DEVICE:-cuda}"
ENV="${ENV:-dog-run}"
MODES="${MODES:-eager compile cudagraphs}"
BENCH_ARGS="${BENCH_ARGS:---archs simba --iters 20 --repeats 3}"
PARITY_ARGS="${PARITY_ARGS:-}"
STEPS="${STEPS:-2500}"
LS="${LEARNING_STARTS:-1000}"
LOG_EVERY="${LOG_EVERY:-250}"
SPS_ARGS="${SPS_ARGS:-}"
SPS_MODES="${SPS_MODES:-eager fast}"
SKIP=" ${SKIP:-} "
export OMP_NUM_THREADS="${OMP_NUM_THREADS:-4}"
[ "$DEVICE" = cuda ] || MODES="${MODES//cudagraphs/}"
CUDA_FLAG=$([ "$DEVICE" = cuda ] && echo --cuda || echo --no-cuda)
FAST=$([ "$DEVICE" = cuda ] && echo "--compile --cudagraphs" || echo "--compile")
skip() { [[ "$SKIP" == *" $1 "* ]]; }

gpu_need torch mujoco dm_control gymnasium tyro || exit 3
[ "${DRY_RUN:-0}" = 1 ] || { nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader 2>/dev/null || echo "no nvidia-smi"
  "$PYTHON" -c "import torch; print('torch', torch.__version__, 'cuda', torch.cuda.is_available(), torch.cuda.get_device_name() if torch.cuda.is_available() else '')"
  date -u +%FT%TZ; } | tee "$OUT_DIR/gpu.txt"

# shellcheck disable=SC2086  # the *_ARGS knobs are word lists
skip bench || gpu_stage bench 150 "$PYTHON" scripts/bench_update.py --device "$DEVICE" --modes $MODES $BENCH_ARGS
skip parity || gpu_stage parity 60 "$PYTHON" scripts/gpu/sac_parity.py --device "$DEVICE" --out "$OUT_DIR/parity" $PARITY_ARGS
if [ "$DEVICE" = cuda ] && ! skip census; then
  gpu_stage census 40 "$PYTHON" scripts/gpu/sync_census.py --env "$ENV" --learning-starts "$LS" --steps 300 \
    --run-dir "$OUT_DIR/census_run"
fi
if ! skip sps; then  # PEGrad against lambda = 0, eager then fast; no evaluation (it would dominate)
  for mode in $SPS_MODES; do
    for s in sac_pegrad sac_lambda; do
      lam=$([ "$s" = sac_lambda ] && echo "--lam 0" || echo)
      extra=$([ "$mode" = fast ] && echo "$FAST" || echo)
      [ -f "$OUT_DIR/sps_${s}_$mode.DONE" ] || rm -rf "$OUT_DIR/sps_${s}_$mode"  # a killed run restarts whole
      gpu_stage "sps_${s}_$mode" 40 "$PYTHON" "$s.py" --env "$ENV" $lam $extra $CUDA_FLAG --total-timesteps "$STEPS" \
        --learning-starts "$LS" --eval-every 0 --checkpoint-every 0 --log-every "$LOG_EVERY" \
        --print-every "$STEPS" --run-dir "$OUT_DIR/sps_${s}_$mode" $SPS_ARGS
    done
  done
  rm -f "$OUT_DIR/sps_table.DONE"  # the table is remade from whatever runs exist
  gpu_stage sps_table 5 "$PYTHON" scripts/gpu/sps_table.py "$OUT_DIR" --learning-starts "$LS"
fi
echo "gpu_sac_speed.sh: wrote $OUT_DIR"
