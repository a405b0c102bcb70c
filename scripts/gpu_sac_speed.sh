#!/usr/bin/env bash
# One prepared GPU session for the SAC speed work (issue 12): the update benchmark in the three
# modes, a host-sync census of the captured loop, and sac_pegrad.py against sac_lambda.py --lam 0 on
# dog-run with the paper's SimBa networks, eager and compiled + CUDA graphs. Nothing here has run on
# a GPU yet (no GPU was lent while it was written); every command in it runs on a CPU with DEVICE=cpu.
# Everything is written under OUT (default runs/gpu_sac_speed).
#
#   bash scripts/gpu_sac_speed.sh                        # defaults below
#   STEPS=200000 bash scripts/gpu_sac_speed.sh           # longer dog-run runs
#
# Knobs (environment): OUT, DEVICE (cuda), ENV (dog-run), STEPS per run (30000), LEARNING_STARTS
# (5000), SKIP_BENCH=1, SKIP_SYNC=1, SKIP_TRAIN=1.
set -uo pipefail
cd "$(dirname "$0")/.."
OUT="${OUT:-runs/gpu_sac_speed}"
DEVICE="${DEVICE:-cuda}"
ENV="${ENV:-dog-run}"
STEPS="${STEPS:-30000}"
LS="${LEARNING_STARTS:-5000}"
mkdir -p "$OUT"
export OMP_NUM_THREADS="${OMP_NUM_THREADS:-4}"
CUDA_FLAG=$([ "$DEVICE" = cuda ] && echo --cuda || echo --no-cuda)
GRAPHS=$([ "$DEVICE" = cuda ] && echo cudagraphs || echo)
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader | tee "$OUT/gpu.txt" || true
python -c "import torch; print('torch', torch.__version__, 'cuda', torch.cuda.is_available())" | tee -a "$OUT/gpu.txt"

if [ "${SKIP_BENCH:-0}" != 1 ]; then  # ms per env step of the scripts' own steps, per mode
  python scripts/bench_update.py --device "$DEVICE" --archs simba --modes eager compile $GRAPHS \
    --iters 50 --repeats 5 2>&1 | tee "$OUT/bench_update.txt"
fi

if [ "${SKIP_SYNC:-0}" != 1 ] && [ "$DEVICE" = cuda ]; then
  # Host syncs of the captured loop: torch warns on every synchronising call; count them per step
  # over a short run past learning_starts (logging and evaluation are off, so what remains is the
  # per-step traffic: the action copied back and anything hidden).
  python - "$ENV" "$LS" <<'PY' 2>&1 | tee "$OUT/sync_census.txt"
import collections, sys, warnings
import torch
import sac_pegrad
env, ls = sys.argv[1], int(sys.argv[2])
n = 500
args = sac_pegrad.Args(env=env, total_timesteps=ls + n, learning_starts=ls, compile=True, cudagraphs=True,
                       eval_every=0, checkpoint_every=0, log_every=10**9, print_every=10**9,
                       run_dir="runs/gpu_sac_speed/sync_census_run")
torch.cuda.set_sync_debug_mode("warn")
with warnings.catch_warnings(record=True) as w:
    warnings.simplefilter("always")
    sac_pegrad.main(args)
torch.cuda.set_sync_debug_mode(0)
where = collections.Counter()
for x in w:
    if "synchroniz" in str(x.message):
        where[f"{x.filename}:{x.lineno}"] += 1
total = sum(where.values())
print(f"synchronising calls: {total} in {ls + n} env steps ({n} of them learning)")
for k, v in where.most_common(15):
    print(f"  {v:7d}  {k}")
PY
fi

if [ "${SKIP_TRAIN:-0}" != 1 ]; then  # PEGrad against lambda = 0, eager then compiled (+ CUDA graphs)
  for mode in eager fast; do
    extra=$([ "$mode" = fast ] && { [ "$DEVICE" = cuda ] && echo "--compile --cudagraphs" || echo "--compile"; } || echo)
    for s in sac_pegrad sac_lambda; do
      lam=$([ "$s" = sac_lambda ] && echo "--lam 0" || echo)
      python "$s.py" --env "$ENV" $lam $extra $CUDA_FLAG --total-timesteps "$STEPS" --learning-starts "$LS" \
        --eval-every "$STEPS" --eval-episodes 5 --run-dir "$OUT/${s}_$mode" 2>&1 | tee "$OUT/${s}_$mode.log" | tail -2
    done
  done
  python - "$OUT" <<'PY' | tee "$OUT/sps.txt"
import sys
from pathlib import Path
sys.path.insert(0, "scripts")
import plot
out = Path(sys.argv[1])
sps = {}
for d in sorted(out.glob("sac_*_*")):
    if d.is_dir():
        s = plot.read_scalars(d).get("charts/SPS")
        sps[d.name] = float(s[1][-1]) if s else float("nan")
        print(f"{d.name:22s} SPS {sps[d.name]:8.1f}")
for m in ("eager", "fast"):
    a, b = sps.get(f"sac_pegrad_{m}"), sps.get(f"sac_lambda_{m}")
    if a and b:
        print(f"{m}: PEGrad / lambda = {a / b:.3f}")
if sps.get("sac_pegrad_fast") and sps.get("sac_pegrad_eager"):
    print(f"PEGrad fast / eager = {sps['sac_pegrad_fast'] / sps['sac_pegrad_eager']:.2f}x")
PY
fi
echo "gpu_sac_speed.sh: wrote $OUT"
