#!/usr/bin/env bash
# PEGrad sweeps: tasks x methods x lambda x seeds -> one training run each.
#
# Usage: scripts/sweep.sh [options] [-- ARGS passed to every run]
#
# What to run
#   -t, --tasks LIST        env ids, comma separated; groups: dmc (the paper's 6 DMC tasks),
#                           h1 (the 4 H1 tasks), paper (all 10), go2 (go2-saw)
#   -m, --methods LIST      pegrad, pcgrad, lambda, base, ppo-pegrad, ppo-lambda, ppo-penalty,
#                           ppo-pegrad-chain; group sac (= base,lambda,pcgrad,pegrad),
#                           ppo (= ppo-penalty,ppo-pegrad)
#   -l, --lams LIST         lambda values of lambda and ppo-lambda        (default 0.001,0.01,0.1,0.5)
#       --torque-penalties LIST  --torque-penalty values of ppo-penalty  (default 0,0.0002)
#   -s, --seeds LIST        seeds, e.g. 1,2,3 or 1-3                      (default 1,2,3)
#       --total-timesteps N passed to every run as --total-timesteps N
#       --variant "NAME SCRIPT [ARGS...]"  define a method NAME = SCRIPT (sac_pegrad.py, sac_pcgrad.py,
#                           sac_lambda.py or ppo_pegrad_go2.py) with ARGS, usable in --methods and
#                           run in ROOT/TASK/NAME/seedS (repeatable; in a config: one "variant =" line each)
#   -c, --config FILE       "key = value" lines with the long option names (tasks, methods, lams,
#                           torque_penalties, seeds, total_timesteps, root, jobs, python, script_dir,
#                           extra, base_args, variant, and the slurm_* options below); options on the
#                           command line win over the file
# Where
#   -r, --root DIR          sweep root; run dirs are ROOT/TASK/METHOD/seedN   (default runs/sweep)
#       --python PY         interpreter                     (default $PYTHON, else python3)
#       --script-dir DIR    folder of the training scripts  (default the repository root)
# How
#   -j, --jobs N            runs in parallel on this machine (default: nproc)
#   -n, --dry-run           print the command of every run (or why it is skipped), run nothing
#       --list              print "RUN_DIR<TAB>COMMAND" for every run, run nothing
#       --slurm             submit the runs as one Slurm job array instead (scripts/sweep_slurm.sh)
# Slurm (with --slurm)
#       --partition P  --time T  --cpus-per-task N  --mem M  --gres G  --account A
#       --max-parallel N        at most N array tasks at once (--array=0-K%N)
#       --sbatch-arg ARG        any further sbatch option (repeatable)
#       --no-submit             write the job script and print the sbatch line, do not submit
#
# Each run is one command, e.g.
#   python3 REPO/sac_lambda.py --env dog-run --seed 1 --exp-name lambda-0.01 --lam 0.01 --run-dir ROOT/dog-run/lambda-0.01/seed1
# A run whose dir has DONE is skipped; one with checkpoints/last.pt is resumed with
# "--resume RUN_DIR" in place of "--run-dir RUN_DIR"; the others start. A finished run is
# extended instead of skipped when its command asks for more --total-timesteps than its DONE
# records (DONE holds the final step), so rerunning a sweep with a larger --total-timesteps
# continues every finished run to the new budget. Each run's output is
# appended to RUN_DIR.log. Methods: pegrad -> sac_pegrad.py, pcgrad -> sac_pcgrad.py,
# lambda -> sac_lambda.py --lam X, base -> sac_lambda.py --lam 0 (see below),
# ppo-M -> ppo_pegrad_go2.py --method M (PPO runs pair with go2-* tasks only, SAC runs with any).
# base is the paper's Base: lambda 0, and on the h1-* tasks --small-control (HumanoidBench's own
# control term stays in the reward); base_args (config) adds further args to the base runs.
# Each run gets OMP_NUM_THREADS = (cores / --jobs), at least 1, unless OMP_NUM_THREADS is set
# (a Slurm task: its --cpus-per-task).
# Exit status: 0 when every run finished (or was skipped), 1 when a run failed, 2 on bad usage.
set -uo pipefail
shopt -s extglob

SWEEP_SH="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)/$(basename "${BASH_SOURCE[0]}")"
REPO_ROOT="$(cd "$(dirname "$SWEEP_SH")/.." && pwd)"

# shellcheck disable=SC2034  # the groups are read through ${!name}
{
TASK_GROUP_dmc="quadruped-walk,quadruped-run,dog-stand,dog-walk,dog-trot,dog-run"
TASK_GROUP_h1="h1-stand,h1-walk,h1-run,h1-sit_simple"
TASK_GROUP_go2="go2-saw"
TASK_GROUP_paper="$TASK_GROUP_dmc,$TASK_GROUP_h1"
METHODS_VALID="pegrad pcgrad lambda base ppo-pegrad ppo-lambda ppo-penalty ppo-pegrad-chain"
METHOD_GROUP_sac="base,lambda,pcgrad,pegrad"
METHOD_GROUP_ppo="ppo-penalty,ppo-pegrad"
}

abspath() {  # absolute, normalised path; the path need not exist
  local p="$1"; [[ "$p" == /* ]] || p="$PWD/$p"
  if command -v realpath >/dev/null; then realpath -m "$p"; else printf '%s\n' "$p"; fi
}
die() { echo "sweep.sh: $*" >&2; exit 2; }
usage() { sed -n '2,/^set -uo/p' "$SWEEP_SH" | sed -e '$d' -e 's/^# \{0,1\}//'; }

# ----------------------------------------------------------------------------- arguments
declare -A OPT=()          # option name (config key spelling) -> value
EXTRA=()                   # args after --
SBATCH_ARGS=()
VARIANT_SPECS=()           # "NAME SCRIPT ARGS..." of --variant / config "variant =" lines
MODE=run                   # run | dry | list | slurm | exec
EXEC_LIST="" EXEC_INDEX=""
NO_SUBMIT=0
CONFIG=""

need() { [[ $# -ge 2 && -n "$2" ]] || die "option $1 needs a value"; }
while [[ $# -gt 0 ]]; do
  case "$1" in
    -t|--tasks) need "$@"; OPT[tasks]="$2"; shift 2 ;;
    -m|--methods) need "$@"; OPT[methods]="$2"; shift 2 ;;
    -l|--lams) need "$@"; OPT[lams]="$2"; shift 2 ;;
    --torque-penalties) need "$@"; OPT[torque_penalties]="$2"; shift 2 ;;
    -s|--seeds) need "$@"; OPT[seeds]="$2"; shift 2 ;;
    --variant) need "$@"; VARIANT_SPECS+=("$2"); shift 2 ;;
    --total-timesteps) need "$@"; OPT[total_timesteps]="$2"; shift 2 ;;
    -c|--config) need "$@"; CONFIG="$2"; shift 2 ;;
    -r|--root) need "$@"; OPT[root]="$2"; shift 2 ;;
    --python) need "$@"; OPT[python]="$2"; shift 2 ;;
    --script-dir) need "$@"; OPT[script_dir]="$2"; shift 2 ;;
    -j|--jobs) need "$@"; OPT[jobs]="$2"; shift 2 ;;
    -n|--dry-run) MODE=dry; shift ;;
    --list) MODE=list; shift ;;
    --slurm) MODE=slurm; shift ;;
    --no-submit) NO_SUBMIT=1; shift ;;
    --partition|--time|--cpus-per-task|--mem|--gres|--account|--max-parallel)
      need "$@"; k="${1#--}"; OPT[slurm_${k//-/_}]="$2"; shift 2 ;;
    --sbatch-arg) need "$@"; SBATCH_ARGS+=("$2"); shift 2 ;;
    --exec-list) need "$@"; MODE="exec"; EXEC_LIST="$2"; shift 2 ;;
    --index) need "$@"; EXEC_INDEX="$2"; shift 2 ;;
    -h|--help) usage; exit 0 ;;
    --) shift; EXTRA+=("$@"); break ;;
    *) die "unknown option '$1' (see --help)" ;;
  esac
done

# Split a string into words with shell quoting rules, without evaluating anything.
split_words() {  # split_words STRING -> WORDS array
  WORDS=()
  [[ -z "${1//[[:space:]]/}" ]] && return 0
  printf '%s' "$1" | xargs printf '' 2>/dev/null || die "cannot split '$1' into words (unbalanced quotes?)"
  mapfile -d '' -t WORDS < <(printf '%s' "$1" | xargs printf '%s\0')
}

CFG_EXTRA=() BASE_ARGS=()
if [[ -n "$CONFIG" ]]; then
  [[ -f "$CONFIG" ]] || die "config file '$CONFIG' not found"
  valid_keys=" tasks methods lams torque_penalties seeds total_timesteps root jobs python script_dir extra base_args variant slurm_partition slurm_time slurm_cpus_per_task slurm_mem slurm_gres slurm_account slurm_max_parallel slurm_sbatch_args "
  n=0
  while IFS= read -r line || [[ -n "$line" ]]; do
    n=$((n + 1))
    line="${line%%#*}"
    [[ -z "${line//[[:space:]]/}" ]] && continue
    [[ "$line" =~ ^[[:space:]]*([A-Za-z_][A-Za-z0-9_-]*)[[:space:]]*[=:][[:space:]]*(.*[^[:space:]])?[[:space:]]*$ ]] ||
      die "$CONFIG:$n: expected 'key = value', got '$line'"
    key="${BASH_REMATCH[1]//-/_}" val="${BASH_REMATCH[2]}"
    [[ "$valid_keys" == *" $key "* ]] || die "$CONFIG:$n: unknown key '$key'; valid keys:$valid_keys"
    case "$key" in
      extra) split_words "$val"; CFG_EXTRA+=("${WORDS[@]}") ;;
      base_args) split_words "$val"; BASE_ARGS+=("${WORDS[@]}") ;;
      variant) VARIANT_SPECS+=("$val") ;;
      slurm_sbatch_args) split_words "$val"; SBATCH_ARGS=("${WORDS[@]}" "${SBATCH_ARGS[@]}") ;;
      *) [[ -v "OPT[$key]" ]] || OPT[$key]="$val" ;;
    esac
  done <"$CONFIG"
fi
EXTRA=("${CFG_EXTRA[@]}" "${EXTRA[@]}")

# named variants: NAME -> "script|args joined by \x1f"
declare -A VARIANT=()
VARIANT_SCRIPTS=" sac_pegrad.py sac_pcgrad.py sac_lambda.py ppo_pegrad_go2.py "
for spec in "${VARIANT_SPECS[@]}"; do
  split_words "$spec"
  (( ${#WORDS[@]} >= 2 )) || die "bad variant '$spec' (expected: NAME SCRIPT [ARGS...])"
  vname="${WORDS[0]}" vscript="${WORDS[1]}"
  [[ "$vname" =~ ^[A-Za-z0-9][A-Za-z0-9._-]*$ ]] || die "bad variant name '$vname' (letters, digits, '.', '_', '-')"
  [[ " $METHODS_VALID sac ppo " != *" $vname "* ]] || die "variant name '$vname' is a built-in method; choose another"
  [[ "$VARIANT_SCRIPTS" == *" $vscript "* ]] || die "variant '$vname': unknown script '$vscript'; valid choices:${VARIANT_SCRIPTS% }"
  [[ -z "${VARIANT[$vname]:-}" ]] || die "variant '$vname' is defined twice"
  vargs=""; for w in "${WORDS[@]:2}"; do vargs+="${vargs:+$'\x1f'}$w"; done
  VARIANT[$vname]="$vscript|$vargs"
done

TASKS_RAW="${OPT[tasks]:-}"
METHODS_RAW="${OPT[methods]:-}"
LAMS_RAW="${OPT[lams]:-0.001,0.01,0.1,0.5}"
TP_RAW="${OPT[torque_penalties]:-0,0.0002}"
SEEDS_RAW="${OPT[seeds]:-1,2,3}"
TOTAL="${OPT[total_timesteps]:-}"
ROOT="${OPT[root]:-runs/sweep}"
PY="${OPT[python]:-${PYTHON:-python3}}"
SCRIPT_DIR="$(abspath "${OPT[script_dir]:-$REPO_ROOT}")"
JOBS="${OPT[jobs]:-$(nproc 2>/dev/null || echo 1)}"

is_number() { [[ "$1" =~ ^[0-9]*\.?[0-9]+([eE][-+]?[0-9]+)?$ ]]; }
csv() { local IFS=','; read -ra CSV <<<"${1//[[:space:]]/}"; }

# ----------------------------------------------------------------------------- expansion
expand_runs() {
  [[ -n "$TASKS_RAW" ]] || die "no tasks given (--tasks, e.g. dog-run or paper)"
  [[ -n "$METHODS_RAW" ]] || die "no methods given (--methods, valid: ${METHODS_VALID// /, })"
  [[ "$JOBS" =~ ^[1-9][0-9]*$ ]] || die "--jobs must be a positive integer, got '$JOBS'"
  [[ -z "$TOTAL" || "$TOTAL" =~ ^[1-9][0-9]*$ ]] || die "--total-timesteps must be a positive integer, got '$TOTAL'"
  local t m s v g tasks=() methods=() lams=() tps=() seeds=()
  csv "$TASKS_RAW"
  for t in "${CSV[@]}"; do
    [[ -z "$t" ]] && continue
    g="TASK_GROUP_$t"
    if [[ "$t" =~ ^[a-z0-9]+$ && -v "$g" ]]; then IFS=',' read -ra grp <<<"${!g}"; tasks+=("${grp[@]}")
    elif [[ "$t" =~ ^[A-Za-z0-9_]+-[A-Za-z0-9_]+$ ]]; then tasks+=("$t")
    else die "bad task '$t' (an env id like dog-run, or a group: dmc, h1, paper, go2)"; fi
  done
  csv "$METHODS_RAW"
  for m in "${CSV[@]}"; do
    [[ -z "$m" ]] && continue
    g="METHOD_GROUP_${m//-/_}"
    if [[ "$m" =~ ^[a-z0-9-]+$ && -v "$g" ]]; then IFS=',' read -ra grp <<<"${!g}"; methods+=("${grp[@]}")
    elif [[ " $METHODS_VALID " == *" $m "* || -n "${VARIANT[$m]:-}" ]]; then methods+=("$m")
    else die "unknown method '$m'; valid choices: ${METHODS_VALID// /, } (groups: sac, ppo)${VARIANT[*]:+, or a --variant: ${!VARIANT[*]}}"; fi
  done
  csv "$LAMS_RAW"; for v in "${CSV[@]}"; do is_number "$v" || die "bad lambda '$v' (a number >= 0)"; lams+=("$v"); done
  csv "$TP_RAW"; for v in "${CSV[@]}"; do is_number "$v" || die "bad torque penalty '$v' (a number >= 0)"; tps+=("$v"); done
  csv "$SEEDS_RAW"
  for v in "${CSV[@]}"; do
    if [[ "$v" =~ ^([0-9]+)-([0-9]+)$ ]]; then
      (( BASH_REMATCH[1] <= BASH_REMATCH[2] )) || die "bad seed range '$v'"
      for ((s = BASH_REMATCH[1]; s <= BASH_REMATCH[2]; s++)); do seeds+=("$s"); done
    elif [[ "$v" =~ ^[0-9]+$ ]]; then seeds+=("$v")
    else die "bad seed '$v' (integers, or a range like 1-3)"; fi
  done
  (( ${#seeds[@]} )) || die "no seeds given"
  for m in "${methods[@]}"; do
    if [[ "$m" == lambda || "$m" == ppo-lambda ]]; then (( ${#lams[@]} )) || die "method $m needs --lams"; fi
    if [[ "$m" == ppo-penalty ]]; then (( ${#tps[@]} )) || die "method ppo-penalty needs --torque-penalties"; fi
  done

  RUN_DIRS=() RUN_CMDS=()
  local root_abs variants spec tag script margs grp
  root_abs="$(abspath "$ROOT")"
  declare -A seen=()
  for t in "${tasks[@]}"; do
    for m in "${methods[@]}"; do
      [[ -n "${seen[$t/$m]:-}" ]] && continue; seen[$t/$m]=1
      # variants: "tag|script|args..." (args separated by \x1f)
      variants=()
      case "$m" in
        pegrad) variants=("pegrad|sac_pegrad.py|") ;;
        pcgrad) variants=("pcgrad|sac_pcgrad.py|") ;;
        lambda) for v in "${lams[@]}"; do variants+=("lambda-$v|sac_lambda.py|--lam"$'\x1f'"$v"); done ;;
        base) spec="--lam"$'\x1f'"0"; [[ "$t" == h1-* ]] && spec+=$'\x1f'"--small-control"
              for v in "${BASE_ARGS[@]}"; do spec+=$'\x1f'"$v"; done
              variants=("base|sac_lambda.py|$spec") ;;
        ppo-pegrad) variants=("ppo-pegrad|ppo_pegrad_go2.py|--method"$'\x1f'"pegrad") ;;
        ppo-pegrad-chain) variants=("ppo-pegrad-chain|ppo_pegrad_go2.py|--method"$'\x1f'"pegrad-chain") ;;
        ppo-lambda) for v in "${lams[@]}"; do variants+=("ppo-lambda-$v|ppo_pegrad_go2.py|--method"$'\x1f'"lambda"$'\x1f'"--lam"$'\x1f'"$v"); done ;;
        ppo-penalty) for v in "${tps[@]}"; do variants+=("ppo-penalty-$v|ppo_pegrad_go2.py|--method"$'\x1f'"penalty"$'\x1f'"--torque-penalty"$'\x1f'"$v"); done ;;
        *) variants=("$m|${VARIANT[$m]}") ;;
      esac
      is_ppo=0; [[ "${variants[0]}" == *"|ppo_pegrad_go2.py|"* ]] && is_ppo=1
      if (( is_ppo )) && [[ "$t" != go2-* ]]; then continue; fi
      for spec in "${variants[@]}"; do
        tag="${spec%%|*}"; spec="${spec#*|}"; script="${spec%%|*}"; spec="${spec#*|}"
        margs=(); [[ -n "$spec" ]] && IFS=$'\x1f' read -ra margs <<<"$spec"
        for s in "${seeds[@]}"; do
          local cmd=("$PY" "$SCRIPT_DIR/$script")
          (( is_ppo )) || cmd+=(--env "$t")
          cmd+=(--seed "$s" --exp-name "$tag" "${margs[@]}")
          [[ -n "$TOTAL" ]] && cmd+=(--total-timesteps "$TOTAL")
          cmd+=("${EXTRA[@]}")
          RUN_DIRS+=("$root_abs/$t/$tag/seed$s")
          RUN_CMDS+=("$(printf '%q ' "${cmd[@]}")")
        done
      done
    done
  done
  (( ${#RUN_DIRS[@]} )) || die "the sweep is empty (PPO methods run only with go2-* tasks)"
}

# ----------------------------------------------------------------------------- one run
# budget_of CMD -> the last --total-timesteps value in the command line CMD (digits), or nothing
budget_of() {
  local w prev="" out=""
  eval "local -a words=($1)"
  for w in "${words[@]}"; do
    if [[ "$prev" == --total-timesteps ]]; then out="$w"; elif [[ "$w" == --total-timesteps=* ]]; then out="${w#*=}"; fi
    prev="$w"
  done
  out="${out//_/}"
  [[ "$out" =~ ^[0-9]+$ ]] && echo "$out"
}

# run_state DIR [CMD] -> done | extend | resume | start. A finished run is extended (resumed from
# last.pt) when CMD asks for more --total-timesteps than the step its DONE records.
run_state() {
  if [[ -e "$1/DONE" ]]; then
    local want done_at
    want="$(budget_of "${2:-}")"; done_at="$(head -n 1 "$1/DONE" 2>/dev/null | tr -d '[:space:]')"
    if [[ -n "$want" && "$done_at" =~ ^[0-9]+$ && -f "$1/checkpoints/last.pt" ]] && (( want > done_at )); then
      echo extend
    else echo "done"; fi
  elif [[ -f "$1/checkpoints/last.pt" ]]; then echo resume
  else echo start; fi
}

# full_cmd BASE DIR -> CMD array: the command this run executes now
full_cmd() {
  eval "CMD=($1)"
  case "$(run_state "$2" "$1")" in
    resume|extend) CMD+=(--resume "$2") ;;
    *) CMD+=(--run-dir "$2") ;;
  esac
}

# exec_run BASE DIR [exec]: run it (output appended to DIR.log), return its exit status;
# with "exec", replace this shell by the run (the Slurm array task: signals reach it directly).
exec_run() {
  local base="$1" dir="$2" how="${3:-}" state
  state="$(run_state "$dir" "$base")"
  if [[ "$state" == "done" ]]; then echo "sweep.sh: skip (DONE) $dir"; return 0; fi
  full_cmd "$base" "$dir"
  mkdir -p "$(dirname "$dir")"
  { echo "# $(date -u +%FT%TZ) sweep.sh: $state on $(hostname -s)${SLURM_JOB_ID:+ (slurm job $SLURM_JOB_ID, restart ${SLURM_RESTART_COUNT:-0})}"
    printf '# %s\n' "$(printf '%q ' "${CMD[@]}")"; } >>"$dir.log"
  if [[ "$how" == exec ]]; then  # a Slurm array task: its own allocation's cores
    export OMP_NUM_THREADS="${OMP_NUM_THREADS:-${SLURM_CPUS_PER_TASK:-1}}" MKL_NUM_THREADS="${OMP_NUM_THREADS:-${SLURM_CPUS_PER_TASK:-1}}"
    exec "${CMD[@]}" >>"$dir.log" 2>&1 </dev/null
  fi
  OMP_NUM_THREADS="$(run_threads)" MKL_NUM_THREADS="$(run_threads)" "${CMD[@]}" >>"$dir.log" 2>&1 </dev/null
}

# run_threads: the torch/OpenMP threads of one run: $OMP_NUM_THREADS where set, else the cores
# shared out among the --jobs parallel runs (at least 1). torch's own default, every core in
# each process, oversubscribes the machine when runs share it: on the 2-core build machine under
# load, two threads per run made the SAC update 10-20x slower than one (scripts/bench_update.py --table).
run_threads() {
  if [[ -n "${OMP_NUM_THREADS:-}" ]]; then echo "$OMP_NUM_THREADS"; return; fi
  local n; n=$(( $(nproc 2>/dev/null || echo 1) / JOBS )); echo $(( n > 0 ? n : 1 ))
}

# ----------------------------------------------------------------------------- modes
if [[ "$MODE" == exec ]]; then
  # One array task: the line EXEC_INDEX of the list written at submission.
  [[ -f "$EXEC_LIST" ]] || die "run list '$EXEC_LIST' not found"
  [[ "$EXEC_INDEX" =~ ^[0-9]+$ ]] || die "--index needs the array index (got '${EXEC_INDEX}')"
  line="$(sed -n "$((EXEC_INDEX + 1))p" "$EXEC_LIST")"
  [[ -n "$line" ]] || die "no run $EXEC_INDEX in $EXEC_LIST"
  dir="${line%%$'\t'*}" base="${line#*$'\t'}"
  echo "sweep.sh: array task $EXEC_INDEX -> $dir ($(run_state "$dir" "$base"))"
  exec_run "$base" "$dir" exec
fi

expand_runs
N=${#RUN_DIRS[@]}

case "$MODE" in
  list)
    for ((i = 0; i < N; i++)); do printf '%s\t%s\n' "${RUN_DIRS[i]}" "${RUN_CMDS[i]% }"; done
    exit 0 ;;
  dry)
    for ((i = 0; i < N; i++)); do
      if [[ "$(run_state "${RUN_DIRS[i]}" "${RUN_CMDS[i]}")" == "done" ]]; then echo "# skip (DONE): ${RUN_DIRS[i]}"; continue; fi
      full_cmd "${RUN_CMDS[i]}" "${RUN_DIRS[i]}"
      printf '%s\n' "$(printf '%q ' "${CMD[@]}" | sed 's/ $//')"
    done
    exit 0 ;;
  slurm)
    command -v sbatch >/dev/null || (( NO_SUBMIT )) || { echo "sweep.sh: sbatch not found (is Slurm installed and SLURM_CONF set?)" >&2; exit 1; }
    stamp="$(date -u +%Y%m%dT%H%M%SZ)-$$"
    jobdir="$(abspath "$ROOT")/slurm/$stamp"
    mkdir -p "$jobdir" || die "cannot create $jobdir"
    : >"$jobdir/runs.tsv"
    k=0
    for ((i = 0; i < N; i++)); do
      if [[ "$(run_state "${RUN_DIRS[i]}" "${RUN_CMDS[i]}")" == "done" ]]; then echo "# skip (DONE): ${RUN_DIRS[i]}"; continue; fi
      printf '%s\t%s\n' "${RUN_DIRS[i]}" "${RUN_CMDS[i]% }" >>"$jobdir/runs.tsv"; k=$((k + 1))
    done
    if (( k == 0 )); then echo "sweep.sh: every run is DONE, nothing to submit"; rm -rf "$jobdir"; exit 0; fi
    array="0-$((k - 1))${OPT[slurm_max_parallel]:+%${OPT[slurm_max_parallel]}}"
    {
      echo "#!/usr/bin/env bash"
      echo "# PEGrad sweep, $k runs (written by scripts/sweep.sh). Each array task runs line"
      echo "# SLURM_ARRAY_TASK_ID of runs.tsv; a requeued task (preemption, node failure, or the"
      echo "# time limit when --time is set) runs the same line again, which resumes from last.pt."
      echo "#SBATCH --job-name=pegrad-sweep"
      echo "#SBATCH --array=$array"
      echo "#SBATCH --requeue"
      echo "#SBATCH --open-mode=append"
      echo "#SBATCH --output=$jobdir/%A_%a.out"
      echo "#SBATCH --chdir=$SCRIPT_DIR"
      [[ -n "${OPT[slurm_partition]:-}" ]] && echo "#SBATCH --partition=${OPT[slurm_partition]}"
      [[ -n "${OPT[slurm_time]:-}" ]] && { echo "#SBATCH --time=${OPT[slurm_time]}"; echo "#SBATCH --signal=B:USR1@120"; }
      [[ -n "${OPT[slurm_cpus_per_task]:-}" ]] && echo "#SBATCH --cpus-per-task=${OPT[slurm_cpus_per_task]}"
      [[ -n "${OPT[slurm_mem]:-}" ]] && echo "#SBATCH --mem=${OPT[slurm_mem]}"
      [[ -n "${OPT[slurm_gres]:-}" ]] && echo "#SBATCH --gres=${OPT[slurm_gres]}"
      [[ -n "${OPT[slurm_account]:-}" ]] && echo "#SBATCH --account=${OPT[slurm_account]}"
      for a in "${SBATCH_ARGS[@]}"; do echo "#SBATCH $a"; done
      echo 'task="${SLURM_ARRAY_JOB_ID}_${SLURM_ARRAY_TASK_ID}"'
      # The run goes in the background so that this shell can handle signals while it runs:
      # near the time limit (--time) Slurm sends USR1 here: requeue the task, it resumes later;
      # TERM (preemption, scancel, requeue) is passed on to the run, which may save a checkpoint.
      echo 'trap '"'"'echo "sweep.sh: time limit near, requeueing $task"; scontrol requeue "$task"'"'"' USR1'
      echo 'trap '"'"'kill -TERM "$pid" 2>/dev/null'"'"' TERM'
      printf 'bash %q --exec-list %q --index "$SLURM_ARRAY_TASK_ID" &\n' "$SWEEP_SH" "$jobdir/runs.tsv"
      echo 'pid=$!'
      echo 'while :; do wait "$pid"; rc=$?; kill -0 "$pid" 2>/dev/null || break; done'
      echo 'echo "sweep.sh: array task $SLURM_ARRAY_TASK_ID exit $rc"'
      echo 'exit $rc'
    } >"$jobdir/job.sbatch"
    echo "sweep.sh: $k runs -> $jobdir/job.sbatch (run list $jobdir/runs.tsv)"
    if (( NO_SUBMIT )); then echo "sbatch $jobdir/job.sbatch"; exit 0; fi
    out="$(sbatch --parsable "$jobdir/job.sbatch" 2>&1)" || { echo "sweep.sh: sbatch failed: $out" >&2; exit 1; }
    jobid="${out%%;*}"
    echo "$jobid" >"$jobdir/jobid"
    echo "sweep.sh: submitted array job $jobid ($k tasks); logs $jobdir/${jobid}_<index>.out"
    exit 0 ;;
esac

# ----------------------------------------------------------------------------- local pool
FAILED=() ran=0 skipped=0
declare -A PID_DIR=()
STATUS_DIR="$(mktemp -d "${TMPDIR:-/tmp}/pegrad-sweep.XXXXXX")" || die "cannot create a temporary folder"
cleanup() {
  trap - INT TERM
  echo "sweep.sh: interrupted, stopping ${#PID_DIR[@]} run(s)" >&2
  for p in "${!PID_DIR[@]}"; do pkill -TERM -P "$p" 2>/dev/null; kill -TERM "$p" 2>/dev/null; done
  wait
  rm -rf "$STATUS_DIR"
  exit 130
}
trap cleanup INT TERM

reap() {  # wait until at least one run has ended, and record the ones that have
  local p rc found=0
  while (( !found )); do
    wait -n 2>/dev/null || sleep 0.2
    for p in "${!PID_DIR[@]}"; do
      kill -0 "$p" 2>/dev/null && continue
      wait "$p" 2>/dev/null
      rc="$(cat "$STATUS_DIR/$p" 2>/dev/null || echo 1)"
      if (( rc != 0 )); then FAILED+=("${PID_DIR[$p]} (exit $rc, log ${PID_DIR[$p]}.log)"); echo "sweep.sh: FAILED (exit $rc) ${PID_DIR[$p]}"
      else echo "sweep.sh: finished ${PID_DIR[$p]}"; fi
      unset "PID_DIR[$p]"; found=1
    done
  done
}

for ((i = 0; i < N; i++)); do
  dir="${RUN_DIRS[i]}"
  state="$(run_state "$dir" "${RUN_CMDS[i]}")"
  if [[ "$state" == "done" ]]; then echo "sweep.sh: skip (DONE) $dir"; skipped=$((skipped + 1)); continue; fi
  while (( ${#PID_DIR[@]} >= JOBS )); do reap; done
  echo "sweep.sh: $state $dir"
  { exec_run "${RUN_CMDS[i]}" "$dir"; echo $? >"$STATUS_DIR/$BASHPID"; } &
  PID_DIR[$!]="$dir"; ran=$((ran + 1))
done
while (( ${#PID_DIR[@]} )); do reap; done
rm -rf "$STATUS_DIR"

echo "sweep.sh: $ran run(s) executed, $skipped skipped (DONE), ${#FAILED[@]} failed"
if (( ${#FAILED[@]} )); then printf 'sweep.sh: failed: %s\n' "${FAILED[@]}" >&2; exit 1; fi
exit 0
