"""Full-loop speed of a SAC script, code against code and mode against mode (figures, not a test).

    git worktree add --detach /tmp/pegrad-ref 83dab9c   # the code to compare against ("today's")
    python scripts/bench_loop.py --ref /tmp/pegrad-ref --rounds 3

Each program is a whole ``python SCRIPT ...`` process on one torch thread (``OMP_NUM_THREADS=1``),
the programs alternated within every round, so a shared machine's load hits all alike. Programs:
``ref`` and ``ref-compile`` (the ``--ref`` checkout, without and with ``--compile``), ``eager`` and
``compile`` (this checkout, without and with ``--compile``). Each run is ``--learning-starts`` random steps, then ``--steps`` learning steps,
with no evaluation, checkpoint or progress line. Reported per program and round:

* **learning steps/s**: from the TensorBoard wall times of ``losses/qf1_loss``, between the
  first log at or after ``learning_starts + --skip`` (compile and warm-up excluded) and the last;
* the whole process's wall time and CPU time (compile, imports and the random steps included);
* with ``--cpu``, **learning CPU ms per step**: each program also runs a second, shorter time
  (``learning_starts + --skip`` steps), and the difference of the two processes' CPU times,
  divided by ``--steps - --skip``, is the CPU time of the learning steps alone (imports, random
  steps and compile cancel). CPU time is what a shared machine's load disturbs least.

The last lines give each program's median over rounds and, per round, its ratio to ``ref`` (the
median of those ratios is the figure to quote: a ratio inside one round is what the load leaves
comparable).
"""

from __future__ import annotations

import argparse
import os
import resource
import shutil
import sys
import tempfile
from pathlib import Path

import numpy as np

from bench_cleanrl import run as run_process  # scripts/ is this script's sys.path[0]

ROOT = Path(__file__).resolve().parents[1]


def learning_sps(run_dir: Path, first: int) -> float:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    ea = EventAccumulator(str(run_dir))
    ea.Reload()
    q = ea.Scalars("losses/qf1_loss")
    lo = next(x for x in q if x.step >= first)
    hi = q[-1]
    if hi.step <= lo.step:
        raise SystemExit(f"error: {run_dir}: too few logged steps after {first}; raise --steps")
    return (hi.step - lo.step) / (hi.wall_time - lo.wall_time)


def run_once(code: Path, script: str, extra: list[str], a, run_dir: Path, steps: int | None = None) -> dict:
    steps = a.steps if steps is None else steps
    cmd = [sys.executable, str(code / script), "--env", a.env, "--arch", "mlp", "--hidden-dim", str(a.hidden_dim),
           "--total-timesteps", str(a.learning_starts + steps), "--learning-starts", str(a.learning_starts),
           "--eval-every", "0", "--eval-episodes", "1", "--checkpoint-every", "0", "--no-checkpoint-buffer",
           "--log-every", str(a.log_every), "--print-every", "1000000000", "--no-cuda", "--run-dir", str(run_dir),
           *a.script_args, *extra]
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(code)}
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    wall = run_process(cmd, env, f"{run_dir}.log")  # bench_cleanrl's: a one-line error naming the log
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    sps = learning_sps(run_dir, a.learning_starts + a.skip) if steps == a.steps else float("nan")
    return {"sps": sps, "wall": wall, "cpu": cpu}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--ref", required=True, help="a checkout (e.g. a git worktree) of the code to compare against")
    p.add_argument("--script", default="sac_pegrad.py")
    p.add_argument("--env", default="cheetah-run")
    p.add_argument("--hidden-dim", type=int, default=64)
    p.add_argument("--learning-starts", type=int, default=5000)
    p.add_argument("--steps", type=int, default=5000, help="learning steps after learning_starts")
    p.add_argument("--skip", type=int, default=1000, help="learning steps left out of the rate (compile, warm-up)")
    p.add_argument("--log-every", type=int, default=500)
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--programs", nargs="+", default=["ref", "eager", "compile"], choices=["ref", "ref-compile", "eager", "compile"])
    p.add_argument("--cpu", action="store_true",
                   help="also the learning steps' CPU ms per step, from a second, shorter run of each program")
    p.add_argument("--script-args", nargs=argparse.REMAINDER, default=[],
                   help="more flags for every program's script (last on the line)")
    a = p.parse_args()
    ref = Path(a.ref).resolve()
    if not (ref / a.script).is_file():
        raise SystemExit(f"error: --ref {ref} has no {a.script}; give a checkout of this repository")
    progs = {"ref": (ref, []), "ref-compile": (ref, ["--compile"]),
             "eager": (ROOT, []), "compile": (ROOT, ["--compile"])}
    res = {k: [] for k in a.programs}
    tmp = Path(tempfile.mkdtemp(prefix="bench_loop_"))
    print(f"{a.script} --env {a.env} --arch mlp --hidden-dim {a.hidden_dim}, {a.learning_starts} random + "
          f"{a.steps} learning steps, 1 thread; ref = {ref}")
    # a program that fails stops the benchmark with a one-line error naming its log, which is kept
    for r in range(1, a.rounds + 1):
        for name in a.programs:
            code, extra = progs[name]
            out = run_once(code, a.script, extra, a, tmp / f"{name}-{r}")
            line = (f"round {r} {name:<11} learning steps/s {out['sps']:7.1f}   wall {out['wall']:7.1f} s   "
                    f"cpu {out['cpu']:7.1f} s")
            if a.cpu:
                short = run_once(code, a.script, extra, a, tmp / f"{name}-{r}-short", steps=a.skip)
                out["cpu_ms"] = (out["cpu"] - short["cpu"]) / (a.steps - a.skip) * 1e3
                line += f"   learning cpu {out['cpu_ms']:6.2f} ms/step"
            res[name].append(out)
            print(line, flush=True)
    shutil.rmtree(tmp, ignore_errors=True)
    print("\nmedian over rounds, and the median of the per-round ratios to ref:")
    for name in a.programs:
        sps = [o["sps"] for o in res[name]]
        line = f"  {name:<11} learning steps/s {np.median(sps):7.1f}   wall {np.median([o['wall'] for o in res[name]]):7.1f} s"
        if "ref" in res and name != "ref":
            ratios = [o["sps"] / b["sps"] for o, b in zip(res[name], res["ref"])]
            wr = [o["wall"] / b["wall"] for o, b in zip(res[name], res["ref"])]
            line += (f"   steps/s x{np.median(ratios):.2f} of ref ({', '.join(f'{x:.2f}' for x in ratios)})"
                     f"   wall x{np.median(wr):.2f}")
        if a.cpu:
            line += f"\n  {'':<11} learning cpu {np.median([o['cpu_ms'] for o in res[name]]):6.2f} ms/step"
            if "ref" in res and name != "ref":
                cr = [b["cpu_ms"] / o["cpu_ms"] for o, b in zip(res[name], res["ref"])]
                line += f"   x{np.median(cr):.2f} faster than ref ({', '.join(f'{x:.2f}' for x in cr)})"
        print(line)


if __name__ == "__main__":
    main()
