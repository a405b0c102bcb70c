#!/usr/bin/env bash
# Submit a PEGrad sweep to Slurm as one job array: one run per array index, requeued on
# preemption (the requeued task runs the same line again, which resumes from checkpoints/last.pt).
#
#   scripts/sweep_slurm.sh [sweep.sh options] [--partition P --time T --gres gpu:1 ...] [-- ARGS]
#
# Same options as scripts/sweep.sh (see scripts/sweep.sh --help); this is `sweep.sh --slurm`.
exec bash "$(dirname "${BASH_SOURCE[0]}")/sweep.sh" --slurm "$@"
