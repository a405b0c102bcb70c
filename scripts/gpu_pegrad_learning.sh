#!/usr/bin/env bash
# One prepared GPU session for the paper's tasks: dog-run and h1-walk, Base (lambda = 0), the
# paper's PEGrad (Algorithm 1 verbatim) and today's default PEGrad, all six runs side by side on
# one GPU for whatever time the budget leaves, with the paper's networks and the PEGrad
# diagnostics logged. Stages (a rerun skips what has a DONE marker in OUT_DIR):
#   learn     the six runs in parallel, each stopped after RUN_SECONDS (or at the budget) with SIGINT:
#             run_harness ends it at its last checkpoint (RUN_DIR/checkpoints/last.pt, every
#             EVAL_EVERY steps), and the next call, or a later loan that carries the resume state
#             back, continues it (scripts/sweep.sh --exec-list resumes from last.pt). Done only
#             when every run reached STEPS.
#   summary   the last evaluation of every run and the diagnostics (scripts/plot.py):
#             OUT_DIR/summary.md and OUT_DIR/diagnostics.md
# Nothing here has run on a GPU yet; the whole script runs on a CPU with DEVICE=cpu and tiny knobs
# (tests/test_gpu_carry.py). scripts/gpu/README.md has the call plan for a 15-minute GPU loan.
#
#   bash scripts/gpu_pegrad_learning.sh                  # 8 minutes per run, 6 at once
#   BUDGET_S=200 bash scripts/gpu_pegrad_learning.sh     # whatever fits in 200 s
#
# Runs go to OUT_DIR/TASK/METHOD/seed1, so scripts/plot.py reads them.
# Knobs (environment): OUT_DIR (runs/gpu_pegrad_learning), DEVICE (cuda), TASKS ("dog-run h1-walk"),
# METHODS ("base pegrad-paper pegrad-default"), RUN_SECONDS per run (480; or MINUTES), STEPS (2000000, the cap if
# RUN_SECONDS does not end it first), EVAL_EVERY (10000, also the checkpoint interval), EVAL_EPISODES (5),
# SEED (1), EXTRA (further args for every run, e.g. "--arch mlp"), BUDGET_S / DEADLINE, DRY_RUN,
# OUT (the device tool's return folder: see scripts/gpu/lib.sh).
set -uo pipefail
cd "$(dirname "$0")/.."
. scripts/gpu/lib.sh
gpu_init gpu_pegrad_learning runs/gpu_pegrad_learning
DEVICE="${DEVICE:-cuda}"
TASKS="${TASKS:-dog-run h1-walk}"
METHODS="${METHODS:-base pegrad-paper pegrad-default}"
SECONDS_PER_RUN="${RUN_SECONDS:-480}"
[ -n "${MINUTES:-}" ] && SECONDS_PER_RUN=$(awk -v m="$MINUTES" "BEGIN { print int(m * 60) }")
STEPS="${STEPS:-2000000}"
EVAL_EVERY="${EVAL_EVERY:-10000}"
EVAL_EPISODES="${EVAL_EPISODES:-5}"
SEED="${SEED:-1}"
read -r -a EXTRA <<< "${EXTRA:-}"
export OMP_NUM_THREADS="${OMP_NUM_THREADS:-2}"
if [ "$DEVICE" = cuda ]; then FAST=(--cuda --compile --cudagraphs); else FAST=(--no-cuda); fi

gpu_need torch mujoco dm_control gymnasium tyro || exit 3
gpu_unpack_resume
[ "${DRY_RUN:-0}" = 1 ] || { nvidia-smi --query-gpu=name,memory.total --format=csv,noheader 2>/dev/null || echo "no nvidia-smi"
  "$PYTHON" -c "import torch; print('torch', torch.__version__, 'cuda', torch.cuda.is_available())"; } | tee "$OUT_DIR/gpu.txt"

# the methods as the paper sweeps define them: Algorithm 1 with every energy option pinned (the
# pegrad-paper variant of scripts/sweeps/paper_dmc.conf, read from there) and the scripts' default,
# unpinned (a resumed run keeps the flags its checkpoint stored). sweep.sh builds each run's command
# (base = sac_lambda.py --lam 0, with --small-control on h1-*) and, per run, starts it or resumes it
# from RUN_DIR/checkpoints/last.pt (--exec-list, as a Slurm array task does)
PAPER=$(sed -n 's/^variant = pegrad-paper sac_pegrad.py //p' scripts/sweeps/paper_dmc.conf)
[ -n "$PAPER" ] || { echo "gpu_pegrad_learning: no pegrad-paper variant in scripts/sweeps/paper_dmc.conf" >&2; exit 2; }
bash scripts/sweep.sh --list --tasks "${TASKS// /,}" --methods "${METHODS// /,}" --seeds "$SEED" \
  --root "$OUT_DIR" --python "$PYTHON" --variant "pegrad-paper sac_pegrad.py $PAPER" --variant "pegrad-default sac_pegrad.py" \
  --total-timesteps "$STEPS" -- --eval-every "$EVAL_EVERY" --eval-episodes "$EVAL_EPISODES" \
  --checkpoint-every "$EVAL_EVERY" --print-every "$EVAL_EVERY" "${FAST[@]}" "${EXTRA[@]}" > "$OUT_DIR/runs.tsv" || exit 2
RUN_DIRS=()
while IFS=$'\t' read -r d _; do RUN_DIRS+=("${d#"$OUT_DIR"/}"); done < "$OUT_DIR/runs.tsv"

learn() {  # the runs in parallel, each for at most RUN_SECONDS (or what the budget leaves)
  local secs="$SECONDS_PER_RUN" left pids=() i n
  left=$(gpu_left); [ $((left - 45)) -lt "$secs" ] && secs=$((left - 45))
  n=$(wc -l < "$OUT_DIR/runs.tsv")
  echo "learn: $n runs, at most $secs s each, logs in $OUT_DIR/*/*/seed$SEED.log"
  for ((i = 0; i < n; i++)); do
    timeout -s INT -k 60 "$secs" bash scripts/sweep.sh --exec-list "$OUT_DIR/runs.tsv" --index "$i" > /dev/null &
    pids+=($!)
  done
  for p in "${pids[@]}"; do wait "$p"; done
  local f done=0
  for f in "$OUT_DIR"/*/*/seed"$SEED".log; do [ -f "$f" ] && { echo "== $f"; tail -n 3 "$f"; }; done
  for d in "${RUN_DIRS[@]}"; do [ -f "$OUT_DIR/$d/DONE" ] && done=$((done + 1)); done
  echo "learn: $done of $n runs reached $STEPS steps"
  [ "$done" = "$n" ]
}
summary() {  # the last evaluation of every run (return, energy per step) and the diagnostics over its second half
  "$PYTHON" scripts/plot.py "$OUT_DIR" --select final --no-figures --diagnostics --out "$OUT_DIR" > /dev/null \
    && cat "$OUT_DIR/summary.md" "$OUT_DIR/diagnostics.md"
}
gpu_stage learn 90 learn
rm -f "$OUT_DIR/summary.DONE"  # remade from whatever the runs reached
gpu_stage summary 10 summary
gpu_pack_resume "${RUN_DIRS[@]}"
echo "gpu_pegrad_learning.sh: wrote $OUT_DIR"
