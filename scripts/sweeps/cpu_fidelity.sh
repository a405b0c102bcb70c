#!/usr/bin/env bash
# The whole CPU fidelity benchmark (docs/cpu_fidelity.md) at the config's budget (100k steps) in
# priority order, seed-major: Base, the former default (pegrad-ema), the paper's form, the ema
# direction with the task cap (pegrad-ema-taskcap) and today's default (pegrad-ema-taskcap-vtask) first,
# then seeds 4-5 of Base and both defaults, then the other PEGrad forms, lambda and PCGrad+, the
# extra variants, the fixed-alpha root and the x100 root. Finished runs are skipped and interrupted ones resumed, so running it again
# continues where it stopped. A root of finished 50k runs copied to ROOT/100k/autotune is
# extended to 100k rather than rerun (sweep.sh extends a run whose DONE records fewer steps).
#   scripts/sweeps/cpu_fidelity.sh [ROOT]        (default runs/cpu_fidelity; runs go to ROOT/100k/MODE)
set -uo pipefail
cd "$(dirname "$0")/../.." || exit 2
C=scripts/sweeps/cpu_fidelity.conf
R="${1:-runs/cpu_fidelity}/100k"
CORE=base,pegrad-ema,pegrad-paper,pegrad-ema-taskcap,pegrad-ema-taskcap-vtask
A=pegrad-critic,pegrad-adam
B=lambda,pcgrad-paper
sweep() { nice -n 10 scripts/sweep.sh --config "$C" "$@"; }
for s in 1 2 3; do sweep --root "$R/autotune" --methods "$CORE" --seeds "$s" -- --autotune; done
# seeds 4 and 5 of Base, the former and today's default: 3 seeds left their intervals overlapping
for s in 4 5; do sweep --root "$R/autotune" --methods base,pegrad-ema-taskcap-vtask,pegrad-ema --seeds "$s" -- --autotune; done
for s in 1 2 3; do
  sweep --root "$R/autotune" --methods "$A" --seeds "$s" -- --autotune
  sweep --root "$R/autotune" --methods "$B" --seeds "$s" -- --autotune
done
for s in 1 2 3; do sweep --root "$R/autotune" --methods pegrad-paper-vtask,pegrad-paper-adam,pcgrad-adam,pegrad-mean,pegrad-adam-mean --seeds "$s" -- --autotune; done
for s in 1 2 3; do sweep --root "$R/fixed" --methods "$CORE,$A,$B" --seeds "$s" -- --no-autotune; done
for s in 1 2 3; do sweep --root "$R/x100" --methods "$CORE,$A" --seeds "$s" -- --autotune --energy-weight 100; done
