#!/usr/bin/env bash
# The Go2 CPU comparison (issue 38, docs/ppo_go2.md): PEGrad and the torque-penalty baseline with the
# CPU recipe of go2_cpu.conf, one core, the two methods taking turns in chunks of CHUNK env steps
# (sweep.sh runs pegrad to the chunk's budget, then penalty, then extends both by a chunk), so that
# both have had the same budget, give or take one chunk, whenever the loop is stopped. Every run
# checkpoints (go2_cpu.conf) and is resumed or extended by sweep.sh, so running this again
# continues where it stopped.
#   scripts/sweeps/go2_cpu.sh [SWEEP.SH OPTIONS...]      e.g. --root runs/go2_cpu --script-dir DIR
# Environment: CHUNK (default 245760 = 40 iterations of 256 envs x 24 steps), BUDGET (default
# 15000000, the conf's total_timesteps), NICE (default 10).
set -uo pipefail
cd "$(dirname "$0")/../.." || exit 2
CHUNK="${CHUNK:-245760}"
BUDGET="${BUDGET:-15000000}"
for ((b = CHUNK; ; b += CHUNK)); do
  (( b > BUDGET )) && b=$BUDGET
  echo "# $(date -u +%FT%TZ) go2_cpu.sh: both methods to $b env steps"
  nice -n "${NICE:-10}" scripts/sweep.sh --config scripts/sweeps/go2_cpu.conf --jobs 1 --total-timesteps "$b" "$@" || exit 1
  (( b >= BUDGET )) && break
done
