"""Forms first run at 100k (alpha autotuned) in the twelfth session, against Base's seeds 1-3.

Base's run dirs are gone, so its 3-seed means come from ../summary.csv (final evaluation) and
../tail/summary.csv (mean of the evaluations at 60k-100k, as plot.py --select tail); the forms'
per-seed values come from runs.csv here. Target (issue 10): <= 0.6x Base's energy per step at
>= 0.95x its return. Prints the markdown table of docs/cpu_fidelity.md. Run from anywhere:
python docs/results/cpu_fidelity/100k/autotune/more_forms/compare.py [RUNS_CSV ...]
With RUNS_CSV files (plot.py's runs.csv of later sessions' tables) their runs join this table's:
a form's seeds may then come from several sessions (each (form, task, seed) from one file only).
"""
import collections
import csv
import os
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[6] / "scripts"))
import plot  # noqa: E402  scripts/plot.py: its runs.csv reader and its final/tail selection

HERE = os.path.dirname(os.path.abspath(__file__))
TASKS = ("cartpole-swingup", "ball_in_cup-catch", "point_mass-easy", "cartpole-balance")


def base_means(path):
    return {r["task"]: (float(r["return_mean"]), float(r["energy_mean"]))
            for r in csv.DictReader(open(path)) if r["method"] == "base"}


def per_seed(paths, tail):
    """{(method, task): {seed: {"eval/return": R, "eval/energy_per_step": E}}}, selected as plot.py's --select."""
    out = collections.defaultdict(dict)
    for path in paths:
        for run in plot.read_runs_csv(Path(path)):
            seeds = out[(run.method, run.task)]
            if str(run.seed) in seeds:
                sys.exit(f"compare.py: {run.method} {run.task} seed {run.seed} is in two of {paths}")
            r, e, _ = plot.select_point(run, "tail" if tail else "final", "per_step", last_k=10)
            seeds[str(run.seed)] = {"eval/return": r, "eval/energy_per_step": e}
    return out


def ratios(runs, base, method, task):
    seeds = runs[(method, task)]
    R = sum(v["eval/return"] for v in seeds.values()) / len(seeds)
    E = sum(v["eval/energy_per_step"] for v in seeds.values()) / len(seeds)
    br, be = base[task]
    return R / br, E / be, R >= 0.95 * br and E <= 0.6 * be, E > be


paths = [os.path.join(HERE, "runs.csv")] + sys.argv[1:]
final = per_seed(paths, tail=False)
tail = per_seed(paths, tail=True)
bfinal = base_means(os.path.join(HERE, "..", "summary.csv"))
btail = base_means(os.path.join(HERE, "..", "tail", "summary.csv"))
print("| form | task | per seed, final (R / E per step) | final: R, E vs Base | 60k–100k: R, E vs Base |")
print("| --- | --- | --- | --- | --- |")
for method in sorted({m for m, _ in final}):
    count = {"final": [0, 0], "tail": [0, 0]}
    for task in TASKS:
        if (method, task) not in final:
            continue
        cells = []
        for sel, runs, base in (("final", final, bfinal), ("tail", tail, btail)):
            r, e, ok, hi = ratios(runs, base, method, task)
            count[sel][0] += ok
            count[sel][1] += hi
            cell = f"{r:.2f}×, {e:.2f}×"
            cells.append(f"**{cell}**" if ok else cell + (" (more energy)" if hi else ""))
        per = ", ".join(f"s{s} {v['eval/return']:.0f} / {v['eval/energy_per_step']:.3g}"
                        for s, v in sorted(final[(method, task)].items()))
        print(f"| `{method}` | {task} | {per} | {cells[0]} | {cells[1]} |")
    print(f"| `{method}` | target met / more energy | | {count['final'][0]} / {count['final'][1]} | {count['tail'][0]} / {count['tail'][1]} |")
