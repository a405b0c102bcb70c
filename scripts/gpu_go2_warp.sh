#!/usr/bin/env bash
# One prepared GPU session for the Go2 MuJoCo Warp backend (issue 11): correctness on CUDA, the
# simulator and full-loop PPO benchmarks, then a pegrad vs penalty training pair with the standing and
# walking protocols at the end. Everything is written under OUT (default runs/gpu_go2_warp).
#
#   bash scripts/gpu_go2_warp.sh                       # defaults below
#   TRAIN_STEPS=20000000 bash scripts/gpu_go2_warp.sh  # longer training runs
#
# Knobs (environment): OUT, NUM_ENVS (4096), TRAIN_STEPS per method (4096*24*200), SKIP_TESTS=1, SKIP_BENCH=1.
set -uo pipefail
cd "$(dirname "$0")/.."
OUT="${OUT:-runs/gpu_go2_warp}"
NUM_ENVS="${NUM_ENVS:-4096}"
TRAIN_STEPS="${TRAIN_STEPS:-$((4096 * 24 * 200))}"
mkdir -p "$OUT"
export OMP_NUM_THREADS="${OMP_NUM_THREADS:-4}"
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader | tee "$OUT/gpu.txt" || true
python -c "import envs.go2_warp as w; print('warp device', w.default_device(), 'kernel cache', w.kernel_cache_dir())" | tee -a "$OUT/gpu.txt"
if [ "${SKIP_TESTS:-0}" != 1 ]; then  # the comparison test runs on cpu and cuda here
  python -m pytest -q tests/test_go2.py -k "warp" 2>&1 | tail -3 | tee "$OUT/tests.txt"
fi
if [ "${SKIP_BENCH:-0}" != 1 ]; then
  python scripts/bench_go2.py --backend warp --device cuda --num-envs 64 256 1024 4096 --seconds 3 --no-raw 2>&1 | tee "$OUT/bench_go2.txt"
  python scripts/bench_ppo.py --env-backend warp --device cuda --num-envs "$NUM_ENVS" --iterations 5 --rounds 2 \
    --torch-threads 4 2>&1 | grep -v '^iter' | tee "$OUT/bench_ppo.txt"
fi
for m in pegrad penalty; do  # the evaluation (C backend, CPU) runs once, at the end
  python ppo_pegrad_go2.py --method "$m" --env-backend warp --device cuda --num-envs "$NUM_ENVS" \
    --total-timesteps "$TRAIN_STEPS" --eval-every "$TRAIN_STEPS" --checkpoint-every "$TRAIN_STEPS" \
    --run-dir "$OUT/train_$m" 2>&1 | tee "$OUT/train_$m.log" | grep -E '^(iter [0-9]*0/|evaluation|protocol|standing|walking|-)' || true
done
