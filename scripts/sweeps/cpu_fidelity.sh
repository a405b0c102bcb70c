#!/usr/bin/env bash
# The whole CPU fidelity benchmark (docs/cpu_fidelity.md) in priority order, seed-major: Base and
# the PEGrad forms first, then lambda and PCGrad+, then the extra variants, the fixed-alpha
# root and the x100 root. Finished runs are skipped and interrupted ones resumed, so running it
# again continues where it stopped.
#   scripts/sweeps/cpu_fidelity.sh [ROOT]        (default runs/cpu_fidelity)
set -uo pipefail
cd "$(dirname "$0")/../.." || exit 2
C=scripts/sweeps/cpu_fidelity.conf
R="${1:-runs/cpu_fidelity}"
A=base,pegrad-paper,pegrad-ema,pegrad-critic,pegrad-adam
B=lambda,pcgrad-paper
sweep() { nice -n 10 scripts/sweep.sh --config "$C" "$@"; }
for s in 1 2 3; do
  sweep --root "$R/autotune" --methods "$A" --seeds "$s" -- --autotune
  sweep --root "$R/autotune" --methods "$B" --seeds "$s" -- --autotune
done
for s in 1 2 3; do sweep --root "$R/autotune" --methods pegrad-paper-adam,pcgrad-adam,pegrad-mean,pegrad-adam-mean --seeds "$s" -- --autotune; done
for s in 1 2 3; do sweep --root "$R/fixed" --methods "$A,$B" --seeds "$s" -- --no-autotune; done
for s in 1 2 3; do sweep --root "$R/x100" --methods "$A" --seeds "$s" -- --autotune --energy-weight 100; done
