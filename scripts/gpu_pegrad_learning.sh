#!/usr/bin/env bash
# One prepared GPU session for issue 10's item 5: dog-run and h1-walk, Base (lambda = 0), the paper's
# PEGrad (Algorithm 1 verbatim) and today's default PEGrad, all six runs side by side on one GPU
# for as long as the budget allows, with the paper's networks and the PEGrad diagnostics logged.
# Nothing here has run on a GPU yet (no GPU was lent while it was written); the whole script runs on
# a CPU with DEVICE=cpu (tested with DEVICE=cpu MINUTES=1.2 STEPS=3000 EXTRA="--arch mlp --hidden-dim 32 --learning-starts 1000").
#
#   bash scripts/gpu_pegrad_learning.sh                  # 8 minutes of training per run, 6 at once
#   MINUTES=20 bash scripts/gpu_pegrad_learning.sh       # longer
#
# Each run is stopped after MINUTES with SIGINT (run_harness ends it with a resume line; its last
# checkpoint is in RUN_DIR/checkpoints, so `python SCRIPT --resume RUN_DIR` continues it on a later
# lease). Runs go to OUT/TASK/METHOD/seed1, so scripts/plot.py reads them; the summary of the last
# evaluations and the diagnostics is OUT/summary.md and OUT/diagnostics.md.
# Knobs (environment): OUT (runs/gpu_pegrad_learning), DEVICE (cuda), TASKS ("dog-run h1-walk"),
# MINUTES (8) per run, STEPS (2000000, the cap if MINUTES does not end it first), EVAL_EVERY
# (10000), EVAL_EPISODES (5), SEED (1), EXTRA (further args for every run, e.g. "--arch mlp").
set -uo pipefail
cd "$(dirname "$0")/.."
OUT="${OUT:-runs/gpu_pegrad_learning}"
DEVICE="${DEVICE:-cuda}"
TASKS="${TASKS:-dog-run h1-walk}"
MINUTES="${MINUTES:-8}"
STEPS="${STEPS:-2000000}"
EVAL_EVERY="${EVAL_EVERY:-10000}"
EVAL_EPISODES="${EVAL_EPISODES:-5}"
SEED="${SEED:-1}"
read -r -a EXTRA <<< "${EXTRA:-}"
mkdir -p "$OUT"
export OMP_NUM_THREADS="${OMP_NUM_THREADS:-2}"
if [ "$DEVICE" = cuda ]; then FAST=(--cuda --compile --cudagraphs); else FAST=(--no-cuda); fi
{ nvidia-smi --query-gpu=name,memory.total --format=csv,noheader 2>/dev/null || echo "no nvidia-smi"
  python -c "import torch; print('torch', torch.__version__, 'cuda', torch.cuda.is_available())"; } | tee "$OUT/gpu.txt"

# the methods, with every energy option pinned (as in scripts/sweeps/*.conf); sweep.sh builds each
# run's command (base = sac_lambda.py --lam 0, with --small-control on h1-*) and, per run, starts it
# or resumes it from RUN_DIR/checkpoints/last.pt (--exec-list, as a Slurm array task does)
PAPER="--energy-loss paper --energy-units raw --projection plain --energy-grad sample --task-ref minibatch --second-moment update"
DEFAULT="--energy-loss paper --energy-units raw --projection plain --energy-grad sample --task-ref ema --energy-cap task --second-moment task"
bash scripts/sweep.sh --list --tasks "${TASKS// /,}" --methods base,pegrad-paper,pegrad-default --seeds "$SEED" \
  --root "$OUT" --python python --variant "pegrad-paper sac_pegrad.py $PAPER" --variant "pegrad-default sac_pegrad.py $DEFAULT" \
  --total-timesteps "$STEPS" -- --eval-every "$EVAL_EVERY" --eval-episodes "$EVAL_EPISODES" \
  --checkpoint-every "$EVAL_EVERY" --print-every "$EVAL_EVERY" "${FAST[@]}" "${EXTRA[@]}" > "$OUT/runs.tsv" || exit 2
pids=()
for ((i = 0; i < $(wc -l < "$OUT/runs.tsv"); i++)); do
  timeout -s INT -k 60 "${MINUTES}m" bash scripts/sweep.sh --exec-list "$OUT/runs.tsv" --index "$i" > /dev/null &
  pids+=($!)
done
echo "gpu_pegrad_learning.sh: ${#pids[@]} runs, ${MINUTES} min each, logs in $OUT/*/*/seed$SEED.log"
for p in "${pids[@]}"; do wait "$p"; done
for f in "$OUT"/*/*/seed"$SEED".log; do echo "== $f"; tail -n 3 "$f"; done

# the last evaluation of every run (return, energy per step) and the diagnostics over its second half
python scripts/plot.py "$OUT" --select final --no-figures --diagnostics --out "$OUT" > /dev/null && cat "$OUT/summary.md"
cat "$OUT/diagnostics.md"
echo "gpu_pegrad_learning.sh: wrote $OUT"
