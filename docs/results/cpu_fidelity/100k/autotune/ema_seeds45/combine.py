"""5-seed means of pegrad-ema (alpha autotuned, 100k) against Base's and the default's, from committed files.

Seeds 1-3: the 3-seed means in ../summary.csv (and ../tail/); seed 4 on swingup and ball_in_cup: the
values in docs/cpu_fidelity.md (final evaluation only; its run dirs are gone and its tail was never
tabulated); seeds 4-5 elsewhere: runs.csv here. Base and the default: ../5seeds/. The tail is the mean
of the evaluations at 60k-100k, as plot.py --select tail. Run from the repository root.
"""
import collections
import csv
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[6] / "scripts"))
import plot  # noqa: E402  scripts/plot.py: its runs.csv reader and its final/tail selection

D = "docs/results/cpu_fidelity/100k/autotune"


def means(path, method):
    return {r["task"]: (float(r["return_mean"]), float(r["energy_mean"]), int(r["n_seeds"]))
            for r in csv.DictReader(open(path)) if r["method"] == method}


def per_seed(path, tail):
    """{(task, seed): {"eval/return": R, "eval/energy_per_step": E}}, selected as plot.py's --select."""
    out = collections.defaultdict(dict)
    for run in plot.read_runs_csv(Path(path)):
        r, e, _ = plot.select_point(run, "tail" if tail else "final", "per_step", last_k=10)
        out[(run.task, str(run.seed))] = {"eval/return": r, "eval/energy_per_step": e}
    return out


for sel, tail in (("final", False), ("tail", True)):
    sub = "tail/" if tail else ""
    ema3 = means(f"{D}/{sub}summary.csv", "pegrad-ema")
    base5 = means(f"{D}/5seeds/{sub}summary.csv", "base")
    dflt5 = means(f"{D}/5seeds/{sub}summary.csv", "pegrad-ema-taskcap-vtask")
    new = per_seed(f"{D}/ema_seeds45/runs.csv", tail)
    if not tail:
        new[("cartpole-swingup", "4")] = {"eval/return": 793, "eval/energy_per_step": 1.26}
        new[("ball_in_cup-catch", "4")] = {"eval/return": 968, "eval/energy_per_step": 2.55}
    print(f"== {sel}")
    for task in ("cartpole-swingup", "ball_in_cup-catch", "point_mass-easy", "cartpole-balance"):
        r3, e3, n3 = ema3[task]
        seeds = sorted(s for (t, s) in new if t == task)
        R = (n3 * r3 + sum(new[(task, s)]["eval/return"] for s in seeds)) / (n3 + len(seeds))
        E = (n3 * e3 + sum(new[(task, s)]["eval/energy_per_step"] for s in seeds)) / (n3 + len(seeds))
        br, be, _ = base5[task]; dr, de, _ = dflt5[task]
        per = " ".join(f"s{s} {new[(task, s)]['eval/return']:.0f}/{new[(task, s)]['eval/energy_per_step']:.3g}" for s in seeds)
        ok = R >= 0.95 * br and E <= 0.6 * be
        print(f"{task:18s} ema seeds 1-3,{','.join(seeds)}: {R:.1f}/{E:.4g} -> {R/br:.2f}x R, {E/be:.2f}x E ({100*(E/be-1):+.0f} %) {'MEETS' if ok else ''}{' MORE' if E > be else ''} | default {dr/br:.2f}x, {de/be:.2f}x | new: {per}")
