#!/usr/bin/env bash
# One call of a GPU loan: install what the carried parts complete, then the next stages of the
# three GPU scripts that fit in BUDGET_S seconds, speed numbers first, training last. The same
# command serves every call of the plan (scripts/gpu/README.md): each call carries the next part.
#
#   bash scripts/gpu/session.sh BUDGET_S [all|sac|go2]     # default all
#   SKIP_SPEED=1 bash scripts/gpu/session.sh BUDGET_S      # a later loan: training only
#
#   1. python3 scripts/gpu/install_wheels.py: stash the arrived part, install complete bundles
#   2. scripts/gpu_sac_speed.sh             (sac, all; needs the sim bundle)
#   3. scripts/gpu_go2_warp.sh, not training (go2, all; needs the warp bundle too; skipped, and
#      the call ends early, while its parts are still on their way)
#   4. training, once the speed stages have had their turn: scripts/gpu_go2_warp.sh's training
#      pair (go2, all) and scripts/gpu_pegrad_learning.sh (sac, all), side by side on the GPU,
#      sharing what is left of the budget
# Every script skips what is done (DONE markers in its OUT_DIR under runs/), so a rerun on the same
# warm machine goes on where the last call stopped. $OUT (the device tool's return folder) gets
# each script's <name>.tgz and <name>.tsv, and the training's <name>-resume.tar where it fits.
set -uo pipefail
cd "$(dirname "$0")/../.."
BUDGET_S="${1:?usage: session.sh BUDGET_S [all|sac|go2]}"
WHAT="${2:-all}"
case "$WHAT" in all|sac|go2) ;; *) echo "session.sh: $WHAT: valid choices: all, sac, go2" >&2; exit 2 ;; esac
export DEADLINE=$(( $(date +%s) + ${BUDGET_S%.*} ))
export PYTHONUNBUFFERED=1 PYTHON="${PYTHON:-python}"
left() { echo $((DEADLINE - $(date +%s))); }

# 1. the carried parts (a bad part is named and the call goes on with what is installed)
if [ -f .whl/MANIFEST.json ] || [ -f "${PEGRAD_STASH:-/tmp/pegrad-parts}/MANIFEST.json" ]; then
  envline=$("$PYTHON" scripts/gpu/install_wheels.py --env)
  [ -n "$envline" ] && eval "$envline"
fi
have() { "$PYTHON" -c "import $1" 2>/dev/null; }
export PYTHONPATH="${PYTHONPATH:-}"

# 2-3. speed
if [ "$WHAT" != go2 ]; then
  have "mujoco, dm_control, gymnasium, tyro" || { echo "session.sh: the sim bundle is not installed yet"; exit 3; }
  [ "${SKIP_SPEED:-0}" = 1 ] || bash scripts/gpu_sac_speed.sh
fi
warp_ready=0
if [ "$WHAT" != sac ]; then
  if have "mujoco, warp, mujoco_warp, tyro, gymnasium"; then
    warp_ready=1
    [ "${SKIP_SPEED:-0}" = 1 ] || SKIP="train" bash scripts/gpu_go2_warp.sh
  else
    echo "session.sh: the warp bundle is not complete yet: the Go2 stages and the training wait for its parts ($(left) s unused)"
  fi
fi

# 4. training, side by side, once every speed stage has had its turn (with SKIP_SPEED=1, the SAC
#    runs start as soon as the sim bundle is in, and the Go2 pair once the warp bundle is)
go2_train=0 sac_train=0
[ "$WHAT" != sac ] && [ "$warp_ready" = 1 ] && go2_train=1
[ "$WHAT" != go2 ] && { [ "$WHAT" = sac ] || [ "$warp_ready" = 1 ] || [ "${SKIP_SPEED:-0}" = 1 ]; } && sac_train=1
if [ "$go2_train$sac_train" != 00 ]; then
  if [ "$(left)" -gt 120 ]; then
    pids=()
    [ "$go2_train" = 1 ] && { SKIP="bench_go2 bench_ppo tests" bash scripts/gpu_go2_warp.sh & pids+=($!); }
    [ "$sac_train" = 1 ] && { bash scripts/gpu_pegrad_learning.sh & pids+=($!); }
    for p in "${pids[@]}"; do wait "$p"; done
  else
    echo "session.sh: $(left) s left: no training in this call"
  fi
fi

# the stage tables, last (the device tool's reply shows the end of the output)
for f in runs/gpu_sac_speed/stages.tsv runs/gpu_go2_warp/stages.tsv runs/gpu_pegrad_learning/stages.tsv; do
  [ -f "$f" ] && { echo "== $f"; column -t -s $'\t' "$f" 2>/dev/null || cat "$f"; }
done
echo "session.sh: $(left) s of the budget left"
