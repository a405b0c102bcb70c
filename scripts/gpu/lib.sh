# Shared plumbing of the GPU session scripts (scripts/gpu_*.sh); sourced, not run.
#
#   gpu_init NAME DEFAULT_OUT_DIR   OUT_DIR, the deadline, the return folder, stages.tsv
#   gpu_need MODULE...              import them, installing the carried wheels first if need be
#   gpu_stage NAME EST_S CMD...     run CMD once: skipped when NAME.DONE exists (a rerun skips
#                                   what is done), when DRY_RUN=1 (printed only) or when less than
#                                   EST_S seconds of the budget are left; killed at the deadline
#                                   (a shell function as CMD keeps to the deadline itself)
#   gpu_left                        seconds left before the deadline (a large number if none)
#   gpu_collect                     pack OUT_DIR's small files into the return folder
#
# Knobs (environment):
#   OUT_DIR   where the script writes (default runs/gpu_<name>; runs/ is git-ignored). NOT `OUT`:
#             on the GPU machine $OUT is the device tool's return folder, emptied before each call.
#   OUT       if set (the device tool sets it), every stage ends by packing OUT_DIR's text files
#             (logs, summaries, DONE markers, TensorBoard events; no checkpoints) into
#             $OUT/<name>.tgz and its stage table into $OUT/<name>.tsv: 2 of the 8 files a call may
#             bring back.
#   BUDGET_S  seconds this script may run (default: no limit); DEADLINE (epoch seconds) instead,
#             shared by scripts run one after another (scripts/gpu/session.sh sets it).
#   DRY_RUN=1 print each stage's command instead of running it.
#   PYTHON    interpreter (default python).

gpu_init() {
  GPU_NAME="$1"
  OUT_DIR="${OUT_DIR:-$2}"
  PYTHON="${PYTHON:-python}"
  mkdir -p "$OUT_DIR"
  GPU_T0=$(date +%s)
  if [ -z "${DEADLINE:-}" ] && [ -n "${BUDGET_S:-}" ]; then DEADLINE=$((GPU_T0 + ${BUDGET_S%.*})); fi
  GPU_RET="${OUT:-}"
  [ -n "$GPU_RET" ] && mkdir -p "$GPU_RET"
  [ -f "$OUT_DIR/stages.tsv" ] || printf 'stage\tstatus\tseconds\tdate\n' > "$OUT_DIR/stages.tsv"
  export OUT_DIR PYTHON
}

gpu_left() {
  if [ -n "${DEADLINE:-}" ]; then echo $((DEADLINE - $(date +%s))); else echo 999999; fi
}

gpu_need() {  # gpu_need MODULE... : 0 when all import (after installing the carried wheels if needed)
  local mods; mods=$(IFS=,; echo "$*")
  [ "${DRY_RUN:-0}" = 1 ] && return 0
  "$PYTHON" -c "import $mods" 2>/dev/null && return 0
  if [ -f scripts/gpu/install_wheels.py ]; then
    local envline
    envline=$("$PYTHON" scripts/gpu/install_wheels.py --env)  # its report goes to stderr
    [ -n "$envline" ] && eval "$envline"
  fi
  local err
  if ! err=$("$PYTHON" -c "import $mods" 2>&1); then
    echo "$GPU_NAME: cannot import $mods ($(echo "$err" | tail -1)); carry the wheel parts (scripts/gpu/README.md)" >&2
    return 1
  fi
}

gpu_record() {  # gpu_record NAME STATUS SECONDS
  printf '%s\t%s\t%s\t%s\n' "$1" "$2" "$3" "$(date -u +%FT%TZ)" >> "$OUT_DIR/stages.tsv"
}

gpu_stage() {  # gpu_stage NAME EST_S CMD... (CMD's output goes to OUT_DIR/NAME.log and the terminal)
  local name="$1" est="$2"; shift 2
  if [ -f "$OUT_DIR/$name.DONE" ]; then
    echo "[$GPU_NAME] $name: done earlier ($(cat "$OUT_DIR/$name.DONE")), skipped"
    return 0
  fi
  if [ "${DRY_RUN:-0}" = 1 ]; then
    echo "[$GPU_NAME] $name (~${est} s): $*"
    return 0
  fi
  local left; left=$(gpu_left)
  if [ "$left" -lt "$est" ]; then
    echo "[$GPU_NAME] $name: not started, needs ~${est} s and ${left} s are left (a later call runs it)"
    gpu_record "$name" "no-time" 0
    return 0
  fi
  echo "[$GPU_NAME] $name: started (~${est} s, ${left} s left)"
  local t0 rc; t0=$(date +%s)
  if [ -n "${DEADLINE:-}" ] && [ "$(type -t "$1")" != function ]; then  # a function keeps its own time
    timeout -k 15 "$left" "$@" 2>&1 | tee "$OUT_DIR/$name.log"
  else
    "$@" 2>&1 | tee "$OUT_DIR/$name.log"
  fi
  rc=${PIPESTATUS[0]}
  local dt=$(( $(date +%s) - t0 ))
  if [ "$rc" = 0 ]; then
    echo "${dt} s, $(date -u +%FT%TZ)" > "$OUT_DIR/$name.DONE"
    gpu_record "$name" ok "$dt"
    echo "[$GPU_NAME] $name: ok in ${dt} s"
  else
    gpu_record "$name" "rc=$rc" "$dt"
    echo "[$GPU_NAME] $name: FAILED (exit $rc$([ "$rc" = 124 ] && echo ', out of time')) after ${dt} s; see $OUT_DIR/$name.log"
  fi
  gpu_collect
  return 0
}

gpu_collect() {  # the small files of OUT_DIR -> $OUT/<name>.tgz (+ the stage table), when $OUT is set
  [ -n "$GPU_RET" ] || return 0
  (cd "$OUT_DIR" && find . -type f -size -4M ! -name '*.pt' ! -name '*.tar' -print0 \
    | tar --null -czf "$GPU_RET/$GPU_NAME.tgz.tmp" -T - 2>/dev/null) \
    && mv "$GPU_RET/$GPU_NAME.tgz.tmp" "$GPU_RET/$GPU_NAME.tgz"
  cp "$OUT_DIR/stages.tsv" "$GPU_RET/$GPU_NAME.tsv" 2>/dev/null
  return 0
}

# Training runs between loans: a loan's machine keeps nothing, so the runs' resume state
# (checkpoints/last.pt, the TensorBoard events, DONE) comes back as $OUT/<name>-resume.tar when
# it fits RESUME_MAX_MIB (15; a returned file may hold 16 MiB), and a later loan that carries it
# as .whl/<name>-resume.tar continues the runs (--resume) instead of starting them again.
gpu_pack_resume() {  # gpu_pack_resume RUNDIR... (relative to OUT_DIR)
  [ -n "$GPU_RET" ] || return 0
  local list=() d f
  for d in "$@"; do
    [ -d "$OUT_DIR/$d" ] || continue
    while IFS= read -r -d '' f; do list+=("$f"); done < <(cd "$OUT_DIR" && find "$d" -type f \
      \( -path '*/checkpoints/last.pt' -o -name 'events.*' -o -name DONE -o -name '*.json' -o -name '*.log' \) -print0)
  done
  [ "${#list[@]}" -gt 0 ] || return 0
  local tarf="$GPU_RET/$GPU_NAME-resume.tar" max=$(( ${RESUME_MAX_MIB:-15} * 1048576 ))
  (cd "$OUT_DIR" && tar -cf "$tarf" "${list[@]}")
  local size; size=$(stat -c %s "$tarf")
  if [ "$size" -gt "$max" ]; then
    rm -f "$tarf"
    echo "[$GPU_NAME] resume state is $((size / 1048576)) MiB, over RESUME_MAX_MIB=${RESUME_MAX_MIB:-15}: not returned (a later loan starts these runs again)"
  else
    echo "[$GPU_NAME] resume state: $tarf ($((size / 1048576)) MiB; carry it as .whl/$GPU_NAME-resume.tar in a later loan)"
  fi
}

gpu_unpack_resume() {  # the carried .whl/<name>-resume.tar, unpacked into OUT_DIR unless already there
  local tarf=".whl/$GPU_NAME-resume.tar"
  [ -f "$tarf" ] || return 0
  [ -f "$OUT_DIR/.resume-unpacked" ] && return 0
  tar -xf "$tarf" -C "$OUT_DIR" && touch "$OUT_DIR/.resume-unpacked" \
    && echo "[$GPU_NAME] unpacked the carried resume state $tarf into $OUT_DIR"
}
