"""PEGrad's diagnostics per phase of training, Base against the PEGrad forms, from a sweep's run dirs.

    python scripts/phase_diagnostics.py runs/cpu_locomotion                      # -> stdout
    python scripts/phase_diagnostics.py runs/cpu_locomotion --phases 0 50000 100000 150000 \\
        --out docs/results/cpu_locomotion/phases.md

Runs are found as ``scripts/plot.py`` finds them (``TASK/METHOD/seedN`` dirs holding TensorBoard
event files; a resumed run's re-logged steps replaced by the resumed session's). The markdown has

  (i)  ``Runs``: per run, the last evaluation's step, return and energy per step and whether it
       has finished (DONE): the state of a sweep still running;
  (ii) ``Plateau``: per run with at least 2K evaluations (``--plateau K``, default 3), the mean
       return of its last K evaluations against the K before them, and the first evaluation
       at >= 90 % of the last K's mean: whether the budget has reached the plateau;
  (iii) per task, one row per diagnostic and method and one column per phase. A phase ``(a, b]``
       holds the points logged at steps a < step <= b (an evaluation at step b judges the policy
       trained up to b); a run's value is the mean of its points in the phase (non-finite ones
       left out), a cell the mean over seeds [min, max over seeds], with the seeds' count when
       some seeds have no point there.

The rows: the evaluation's return and energy per step, α (``losses/alpha``), the policy's entropy
(``losses/entropy``), the task critic's TD loss (``losses/qf1_loss``), the energy critic's
relative bias against the Monte-Carlo energy of the evaluated episodes (``eval/qe_rel_bias``), and
PEGrad's ``pegrad/*``: how often the cap binds (``rescale_frac``), the cosine of the minibatch g_R
with its running average (``cos_gr_ref``, ``--task-ref ema`` only), the norms, the applied energy
step's first-order effects on L_R and L_E (sac_optim.py's ``step_*``), and the ratio
``step_dLR_energy / |step_dLR_task|`` (and ``mom_dLR_energy / |mom_dLR_task|``, the same with Adam's
momentum included, along g_R and along its running average):
at each logged point, the energy step's first-order change of L_R over the size of the task step's
(positive: the energy step undoes that share of the task step's progress), and with
``--projection step`` each applied step's first-order change of the entropy (``dH_task``,
``dH_energy``). Base (``sac_lambda.py``)
logs no ``pegrad/*``: its rows show the same task's learning phase for comparison.

Defaults: ``--phases`` three equal phases of the longest run found; ``--base-phases``: per task,
phases from Base's learning (up to where the mean of its seeds first reaches 50 % of its last K
evaluations' mean, up to 90 %, and after), so the forms are compared with Base's learning phase. ``pegrad/*`` and the
evaluation's scalars need the run dirs (a ``runs.csv`` of plot.py holds return and energy only).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import plot  # noqa: E402

# (row name, tag or derived name, what it is)
ROWS = (
    ("return", "eval/return", "evaluation return (deterministic policy)"),
    ("energy/step", "eval/energy_per_step", "evaluation energy per step, Σ|τ|"),
    ("α", "losses/alpha", "entropy coefficient"),
    ("entropy", "losses/entropy", "the policy's entropy −E[log π] on the minibatch (autotuning holds it at −dim(A))"),
    ("Q_r loss", "losses/qf1_loss", "the first task critic's TD loss"),
    ("Q_e rel. bias", "eval/qe_rel_bias", "energy critic's bias against the Monte-Carlo discounted energy of the "
                                           "evaluated episodes, relative"),
    ("cap binds", "pegrad/rescale_frac", "share of updates whose projected g_E was cut to the cap"),
    ("energy gate open", "pegrad/energy_gate", "--energy-guard: share of actor updates whose energy step was applied (--guard-soft: the mean share of the step applied)"),
    ("cos(g_R, ref)", "pegrad/cos_gr_ref", "cosine of the minibatch g_R with its running average (--task-ref ema)"),
    ("cos(g_R, g_E)", "pegrad/cos_gr_ge", "cosine of g_R and g_E"),
    ("‖g_R‖", "pegrad/norm_gr", "norm of the task gradient"),
    ("‖g_E‖", "pegrad/norm_ge", "norm of the energy gradient"),
    ("‖g_E⊥‖", "pegrad/norm_ge_perp", "norm of the energy part of the update, after projection and cap"),
    ("E step moves L_R", "pegrad/step_energy_moves_LR", "share of updates whose applied energy step changes L_R by "
                                                         "> 10 % of the applied task step's change"),
    ("dL_R ratio, E/task", "derived/dLR_ratio", "first-order change of L_R by the applied energy step over the "
                                                    "size of the task step's change, per logged point"),
    ("dL_R ratio, E/task, momentum", "derived/mom_ratio", "the same with Adam's momentum included (pegrad/mom_*: the "
                                                          "step split exactly into its energy and task parts)"),
    ("the same along g_R's average", "derived/mom_ref_ratio", "the momentum-included ratio along g_R's running "
                                                              "average (--task-ref ema) instead of this minibatch's g_R"),
    ("momentum share removed", "pegrad/mom_removed", "--projection momentum: share of the energy moment's squared norm "
                                                     "(Adam's metric) its projection orthogonal to g_R and its average removed"),
    ("dL_R, E step", "pegrad/step_dLR_energy", "first-order change of L_R by the applied energy step"),
    ("dL_R, task step", "pegrad/step_dLR_task", "first-order change of L_R by the applied task step"),
    ("dL_E, E step", "pegrad/step_dLE_energy", "first-order change of L_E by the applied energy step"),
    ("dL_E, task step", "pegrad/step_dLE_task", "first-order change of L_E by the applied task step (Adam's "
                                                "momentum included)"),
    ("dH, task step", "pegrad/dH_task", "first-order change of the entropy by the applied task step (--projection step)"),
    ("dH, E step", "pegrad/dH_energy", "first-order change of the entropy by the applied energy step (--projection step)"),
    ("E step raises L_E", "pegrad/step_energy_raises_LE", "share of updates whose applied energy step raises L_E"),
)


def series(run: plot.Run, tag: str) -> tuple[np.ndarray, np.ndarray] | None:
    """(steps, values) of ``tag`` in ``run``, or of the derived ratio; None when not logged."""
    ratios = {"derived/dLR_ratio": "step_dLR", "derived/mom_ratio": "mom_dLR", "derived/mom_ref_ratio": "mom_dLRref"}
    if tag in ratios:
        e, t = run.scalars.get(f"pegrad/{ratios[tag]}_energy"), run.scalars.get(f"pegrad/{ratios[tag]}_task")
        if e is None or t is None or not len(e[0]) or not len(t[0]):
            return None
        steps, ie, it = np.intersect1d(e[0], t[0], return_indices=True)
        den = np.abs(t[1][it])
        with np.errstate(divide="ignore", invalid="ignore"):
            vals = np.where(den > 0, e[1][ie] / den, np.nan)
        return steps, vals
    s = run.scalars.get(tag)
    return s if s is not None and len(s[0]) else None


def phase_value(steps: np.ndarray, values: np.ndarray, lo: float, hi: float) -> float | None:
    """Mean of the finite values logged at lo < step <= hi; None when there is none."""
    sel = (steps > lo) & (steps <= hi) & np.isfinite(values)
    return float(values[sel].mean()) if sel.any() else None


def default_phases(runs: list[plot.Run]) -> list[float]:
    last = max((int(st[-1]) for r in runs for st, _ in r.scalars.values() if len(st)), default=0)
    if last <= 0:
        raise plot.PlotError("the runs have logged no scalars yet")
    return [0.0, last / 3, 2 * last / 3, float(last)]


_fmt = plot.readable  # 1646, not 1.65e+03


def _k(x: float) -> str:
    return f"{x / 1000:g}k" if x >= 1000 else f"{x:g}"


def runs_table(runs: list[plot.Run]) -> list[str]:
    lines = ["## Runs", "", "| task | method | seed | last evaluation at | return | energy/step | finished |",
             "| --- | --- | --- | --- | --- | --- | --- |"]
    for r in sorted(runs, key=lambda r: (r.task, plot.method_order({x.method for x in runs}).index(r.method), r.seed)):
        ret, en = series(r, "eval/return"), series(r, "eval/energy_per_step")
        if ret is None:
            lines.append(f"| {r.task} | {plot.method_label(r.method)} | {r.seed} | – | – | – | {'yes' if r.finished else 'no'} |")
            continue
        e = plot._at_steps(en[0], en[1], ret[0][-1:])[0] if en is not None else float("nan")
        lines.append(f"| {r.task} | {plot.method_label(r.method)} | {r.seed} | {int(ret[0][-1])} | {_fmt(ret[1][-1])} | "
                     f"{_fmt(e)} | {'yes' if r.finished else 'no'} |")
    return lines + [""]


def plateau_table(runs: list[plot.Run], k: int) -> list[str]:
    """Per run: the mean return of its last ``k`` evaluations, of the ``k`` before them, the rise
    between the two, and the first evaluation at >= 90 % of the last ``k``'s mean."""
    lines = ["## Plateau", "",
             f"Per run: the mean return of the last {k} evaluations, of the {k} before them, the rise from those to "
             f"these (relative to the earlier), and the first evaluation at ≥ 90 % of the last {k}'s mean.", "",
             f"| task | method | seed | last {k} | the {k} before | rise | ≥ 90 % from |", "| --- | --- | --- | --- | --- | --- | --- |"]
    order = plot.method_order({r.method for r in runs})
    for r in sorted(runs, key=lambda r: (r.task, order.index(r.method), r.seed)):
        ret = series(r, "eval/return")
        if ret is None or len(ret[1]) < 2 * k:
            continue
        steps, vals = ret
        last, before = float(vals[-k:].mean()), float(vals[-2 * k:-k].mean())
        rise = f"{100 * (last - before) / abs(before):+.0f} %" if before != 0 else "–"
        reach = int(steps[np.argmax(vals >= 0.9 * last)]) if last > 0 else None
        lines.append(f"| {r.task} | {plot.method_label(r.method)} | {r.seed} | {_fmt(last)} | {_fmt(before)} | {rise} | "
                     f"{reach if reach is not None else '–'} |")
    return lines + [""]


def base_edges(task_runs: list[plot.Run], k: int) -> tuple[list[float], str] | None:
    """Phase edges from the reference's (Base's) learning: 0, the first evaluation where the mean over
    its seeds (at the steps every seed evaluated) reaches 50 % of the mean of its last ``k``, the first
    at 90 %, and the task's last logged step; with the sentence saying so. None without a reference
    whose curve ends above 0."""
    ref = plot.reference_method({r.method for r in task_runs})
    curves = [series(r, "eval/return") for r in task_runs if r.method == ref]
    curves = [c for c in curves if c is not None]
    if ref is None or not curves:
        return None
    steps = curves[0][0]
    for st, _ in curves[1:]:
        steps = np.intersect1d(steps, st)
    if not len(steps):
        return None
    mean = np.mean([plot._at_steps(st, va, steps) for st, va in curves], axis=0)
    target = float(mean[-k:].mean())
    if target <= 0:
        return None
    s50, s90 = (float(steps[np.argmax(mean >= f * target)]) for f in (0.5, 0.9))
    last = float(max(int(st[-1]) for r in task_runs for st, _ in r.scalars.values() if len(st)))
    edges = sorted({0.0, s50, s90, max(last, s90)})
    why = (f"Phases from {plot.method_label(ref)}'s learning (the mean over its {len(curves)} seed(s)): it first reaches "
           f"50 % of its last {k} evaluations' mean ({_fmt(target)}) at {int(s50)} and 90 % at {int(s90)}.")
    return edges, why


def phase_tables(runs: list[plot.Run], edges: list[float] | None, plateau_k: int = 3) -> list[str]:
    """``edges`` None: per task, :func:`base_edges` (thirds of the task's longest run without a reference)."""
    lines: list[str] = []
    used: list[tuple[str, str, str]] = []
    for task in sorted({r.task for r in runs}):
        task_runs = [r for r in runs if r.task == task]
        methods = plot.method_order({r.method for r in task_runs})
        why = None
        if edges is not None:
            task_edges = edges
        else:
            got = base_edges(task_runs, plateau_k)
            task_edges, why = got if got is not None else (default_phases(task_runs), "No reference curve above 0: "
                                                           "phases are thirds of the task's longest run.")
        phases = list(zip(task_edges[:-1], task_edges[1:]))
        lines += [f"## {task}", ""] + ([why, ""] if why else [])
        lines += ["| diagnostic | method | " + " | ".join(f"({_k(a)}, {_k(b)}]" for a, b in phases) + " |",
                  "| --- | --- |" + " --- |" * len(phases)]
        for name, tag, help_ in ROWS:
            for m in methods:
                mruns = sorted((r for r in task_runs if r.method == m), key=lambda r: r.seed)
                per_run = []
                for r in mruns:
                    s = series(r, tag)
                    per_run.append(None if s is None else [phase_value(*s, a, b) for a, b in phases])
                if all(v is None for v in per_run):
                    continue
                cells = []
                for j in range(len(phases)):
                    xs = np.asarray([v[j] for v in per_run if v is not None and v[j] is not None])
                    if not len(xs):
                        cells.append("–")
                    elif len(xs) == 1:
                        cells.append(_fmt(xs[0]) + (f" (n=1 of {len(mruns)})" if len(mruns) > 1 else ""))
                    else:
                        c = f"{_fmt(xs.mean())} [{_fmt(xs.min())}, {_fmt(xs.max())}]"
                        cells.append(c + (f" (n={len(xs)} of {len(mruns)})" if len(xs) < len(mruns) else ""))
                lines.append(f"| {name} | {plot.method_label(m)} | " + " | ".join(cells) + " |")
                if (name, tag, help_) not in used:
                    used.append((name, tag, help_))
        lines.append("")
    lines += ["Rows:", ""] + [f"- {n} (`{t}`): {h}" for n, t, h in used]
    return lines + [""]


def report(runs: list[plot.Run], edges: list[float] | None, plateau_k: int = 3) -> str:
    head = ["# Diagnostics per phase of training", "",
            "A phase (a, b] holds the points logged at steps a < step ≤ b; a run's value is the mean of its "
            "points there, a cell the mean over seeds [min, max over seeds] (n = the seeds with a point in "
            "the phase, when fewer than all). Made by `scripts/phase_diagnostics.py`.", ""]
    return "\n".join(head + runs_table(runs) + plateau_table(runs, plateau_k) + phase_tables(runs, edges, plateau_k))


def parse_args(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter,
                                 epilog=__doc__.split("\n\n", 2)[2])
    ap.add_argument("roots", nargs="+", type=Path, help="sweep roots or run dirs (searched recursively)")
    ap.add_argument("--out", type=Path, default=None, help="markdown file to write (default: stdout only)")
    ap.add_argument("--phases", type=float, nargs="+", metavar="EDGE", default=None,
                    help="phase edges in env steps, ascending (default: thirds of the longest run)")
    ap.add_argument("--base-phases", action="store_true",
                    help="per task, phases from Base's learning instead: up to where its mean return first reaches "
                         "50 %% of its last K evaluations' mean (--plateau K), up to 90 %%, and after")
    ap.add_argument("--plateau", type=int, default=3, metavar="K",
                    help="the plateau table compares each run's last K evaluations with the K before (default 3)")
    ap.add_argument("--tasks", default=None, help="comma-separated tasks (default: all found)")
    ap.add_argument("--methods", default=None, help="comma-separated methods (default: all found)")
    ap.add_argument("--seeds", default=None, help="seeds to keep, e.g. 1-3 (default: all found)")
    args = ap.parse_args(argv)
    if args.phases is not None and (len(args.phases) < 2 or sorted(set(args.phases)) != args.phases):
        ap.error("--phases needs at least two strictly ascending edges")
    if args.phases is not None and args.base_phases:
        ap.error("--phases and --base-phases exclude each other")
    if args.plateau < 1:
        ap.error("--plateau must be >= 1")
    if args.seeds is not None:
        try:
            args.seeds = plot._seed_list(args.seeds)
        except ValueError:
            ap.error(f"--seeds {args.seeds!r}: expected seeds and ranges such as 1-3 or 1,2,5")
    return args


def main(argv=None) -> int:
    args = parse_args(argv)
    try:
        runs = plot.find_runs(args.roots)
        if args.tasks:
            runs = plot._keep(runs, "task", plot._names(args.tasks))
        if args.methods:
            runs = plot._keep(runs, "method", plot._names(args.methods))
        if args.seeds:
            runs = plot._keep(runs, "seed", args.seeds)
        for r in runs:
            if not r.scalars:
                r.scalars = plot.read_scalars(r.path)
        edges = None if args.base_phases else (args.phases or default_phases(runs))
    except plot.PlotError as e:
        print(f"phase_diagnostics.py: {e}", file=sys.stderr)
        return 1
    text = report(runs, edges, args.plateau)
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
