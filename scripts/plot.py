"""The paper's figures and tables from the TensorBoard logs of a sweep.

    python scripts/plot.py runs/sweep                       # -> runs/sweep/figures/
    python scripts/plot.py runs/sweep --tasks dog-run --select final --out figs

For every task found it draws
  (i)   ``pareto_<task>``: energy vs return of the selected policy of each run (one light
        marker per seed, one solid marker per method at the mean; PEGrad is a star);
  (ii)  ``return_<task>``: return vs env steps, mean over seeds with a 95 % bootstrap band;
  (iii) ``energy_<task>``: energy per step vs env steps, same bands;
as PNG and PDF (with several tasks also ``pareto_all``, all Pareto plots in one figure), and writes ``summary.csv`` and ``summary.md``: return and energy of the
selected policies per task x method (mean and 95 % bootstrap CI over seeds) with the relative
energy change against the reference run of the task (``base``, else ``lambda-0``; for the PPO
runs ``ppo-penalty-0``, else ``ppo-lambda-0``).

Runs are found under the given folders as dirs holding ``events.out.tfevents.*`` files. Task,
method and seed come from the sweep layout ``TASK/METHOD/seedN`` (``scripts/sweep.sh``), else
from CleanRL's run name ``TASK__METHOD__SEED__TIME``. Scalars (global step = env steps):
evaluation curves use ``eval/return`` and ``eval/energy_per_step`` when a run logs them (else
the training episodes' ``charts/episodic_return`` and ``charts/episodic_energy_per_step``).
The selected policy of a run (``--select``) is ``best``: the evaluation with the highest mean
return, whose energy is the energy measured in that same evaluation (the paper's checkpoint
choice, ``checkpoints/best.pt``), ``final``: the last evaluation, or ``tail``: the mean return
and mean energy of the evaluations in the second half of training (the last ceil(n/2) of n; less
noisy than one evaluation of a run that has not converged), or ``auc``: the normalised area under the
return curve and under the energy curve (a trapezoid over the run's evaluation steps, divided by
the steps it spans, the last evaluation's step less the first's: the curve's mean over training, in
the units of the return and the energy; a method that reaches Base's return later has a smaller
AUC at the same final return). Without ``eval/*`` scalars,
``final`` is the mean of the last ``--last-k`` training episodes, ``best`` the best such
window, ``tail`` the mean of the second half of the training episodes and ``auc`` the trapezoid
over the training episodes (those ending at one step averaged first). A resumed run may log again from its checkpoint's step: when a run's steps go back,
what it had logged from that step on is dropped (the resumed session's values win).

``--auc-min X`` (with ``--target``) adds the return AUC to the score card: a task meets the target
only where the return AUC is also >= X x the reference's (the locomotion target: ``--select final
--target 0.7 0.95 --auc-min 0.9``), and adds that ratio to summary.md and summary.csv.

Every call also writes ``runs.csv``: the points each run contributed (task, method, seed,
finished, tag, step, value; the return and energy series the tables and figures are made of, at
full precision). Commit it with the tables: a ``runs.csv`` given in place of a folder is read as
those runs, so the same command remakes the same tables without the run dirs, and
``plot.py docs/.../runs.csv runs/new_seeds`` adds new seeds to published ones. A run found in two
inputs (two published folders that both hold Base's seed 1) is read once when both hold the same
points; two different runs under one task, method and seed are an error.

``--diagnostics`` also writes ``diagnostics.md``: per task, one column per method and one row per
diagnostic the runs logged (PEGrad's ``pegrad/*`` and PCGrad+'s ``pcgrad/*``: cos(g_R, g_E), the
norms, the cap's rate, the applied Adam step's effects; alpha, training energy, the energy critic's
bias, SPS), each run's mean over the second half of training, then mean [min, max] over seeds.
It needs the run dirs: a runs.csv holds the return and energy series only.
"""

from __future__ import annotations

import argparse
import csv
import math
import os
import re
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from stats import bootstrap_ci  # noqa: E402

RETURN_TAGS = ("eval/return", "charts/episodic_return")
ENERGY_TAGS = {
    "per_step": ("eval/energy_per_step", "charts/episodic_energy_per_step"),
    "total": ("eval/energy", "charts/episodic_energy"),
}
SEED_DIR = re.compile(r"^seed(\d+)$")
CLEANRL_NAME = re.compile(r"^(?P<task>[^_]+(?:_[^_]+)*?)__(?P<method>.+?)__(?P<seed>\d+)(?:__\d+)?$")


class PlotError(Exception):
    """Bad input (no runs, unknown task, missing scalars); the message says what to do."""


@dataclass
class Run:
    path: Path
    task: str
    method: str
    seed: int
    scalars: dict = field(default_factory=dict)  # tag -> (steps, values), sorted by step
    finished: bool = False  # DONE in the run dir (or the runs.csv row says so)


# ----------------------------------------------------------------------------- reading
def _clean_series(events) -> tuple[np.ndarray, np.ndarray]:
    """Scalar events -> (steps, values) sorted by step, with restarts purged.

    Events are taken in wall-time order; when a step goes backwards (a resumed run re-logging
    from its checkpoint), the earlier points at or after that step are dropped.
    """
    pts: list[tuple[int, float]] = []
    for ev in sorted(events, key=lambda e: e.wall_time):
        if pts and ev.step < pts[-1][0]:  # a restart: forget what the crashed session logged from here on
            while pts and pts[-1][0] >= ev.step:
                pts.pop()
        pts.append((int(ev.step), float(ev.value)))
    if not pts:
        return np.zeros(0, dtype=np.int64), np.zeros(0)
    steps, values = zip(*pts)
    return np.asarray(steps, dtype=np.int64), np.asarray(values, dtype=np.float64)


def read_scalars(run_dir: Path) -> dict:
    """All scalars of the event files in ``run_dir`` (not its subfolders)."""
    import logging

    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    # its "out of order event.step ... purging" notice on resumed runs: expected here (handled below)
    logging.getLogger("tensorboard").setLevel(logging.ERROR)

    acc = EventAccumulator(str(run_dir), size_guidance={"scalars": 0, "tensors": 0, "histograms": 1,
                                                        "images": 1, "audio": 1, "compressedHistograms": 1})
    acc.Reload()
    return {tag: _clean_series(acc.Scalars(tag)) for tag in acc.Tags().get("scalars", [])}


def _identify(run_dir: Path, root: Path) -> tuple[str, str, int] | None:
    # the path as found under root (not resolved: a symlinked run dir is named by its link)
    parts = run_dir.relative_to(root).parts if run_dir != root else ()
    if len(parts) >= 3 and SEED_DIR.match(parts[-1]):
        return parts[-3], parts[-2], int(SEED_DIR.match(parts[-1]).group(1))
    m = CLEANRL_NAME.match(run_dir.name)
    if m:
        return m.group("task"), m.group("method"), int(m.group("seed"))
    return None


RUNS_CSV_FIELDS = ("task", "method", "seed", "finished", "tag", "step", "value")


def read_runs_csv(path: Path) -> list[Run]:
    """The runs a ``runs.csv`` (written by :func:`write_runs_csv`) holds, scalars included."""
    runs: dict[tuple, Run] = {}
    points: dict[tuple, dict[str, list]] = {}
    try:
        with open(path, newline="") as f:
            reader = csv.DictReader(f)
            if tuple(reader.fieldnames or ()) != RUNS_CSV_FIELDS:
                raise PlotError(f"{path}: not a runs.csv of plot.py (expected the columns {','.join(RUNS_CSV_FIELDS)})")
            for row in reader:
                key = (row["task"], row["method"], int(row["seed"]))
                if key not in runs:
                    runs[key] = Run(Path(f"{path}#{key[0]}/{key[1]}/seed{key[2]}"), *key, finished=row["finished"] == "1")
                    points[key] = {}
                points[key].setdefault(row["tag"], []).append((int(row["step"]), float(row["value"])))
    except (OSError, UnicodeDecodeError, ValueError, KeyError, csv.Error) as e:
        raise PlotError(f"{path}: unreadable runs.csv ({e})") from None
    for key, run in runs.items():
        run.scalars = {tag: (np.asarray([s for s, _ in pts], dtype=np.int64), np.asarray([v for _, v in pts]))
                       for tag, pts in points[key].items()}
    return list(runs.values())


def _same_run(a: Run, b: Run) -> bool:
    """Whether two sources hold the same run: the same finished flag and, on every tag both hold
    (a return series among them), the same steps and values."""
    shared = set(a.scalars) & set(b.scalars)
    if a.finished != b.finished or not shared & set(RETURN_TAGS):
        return False
    return all(np.array_equal(a.scalars[t][0], b.scalars[t][0]) and np.array_equal(a.scalars[t][1], b.scalars[t][1])
               for t in shared)


def write_runs_csv(runs: list[Run], path: Path):
    """One row per point of the series the tables and figures use: the first tag of each of
    RETURN_TAGS and ENERGY_TAGS that the run logs (what :func:`_series` picks)."""
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(RUNS_CSV_FIELDS)
        for run in sorted(runs, key=lambda r: (r.task, r.method, r.seed)):
            for tags in (RETURN_TAGS, *ENERGY_TAGS.values()):
                s = _series(run, tags)
                if s is None:
                    continue
                tag, steps, values = s
                for st, v in zip(steps, values):
                    w.writerow((run.task, run.method, run.seed, int(run.finished), tag, int(st), repr(float(v))))


def find_runs(roots: list[Path]) -> list[Run]:
    runs = []
    for root in roots:
        if root.is_file() and root.suffix == ".csv":
            runs += read_runs_csv(root)
            continue
        if not root.exists():
            raise PlotError(f"{root}: no such folder")
        # os.walk(followlinks=True): a sweep assembled from symlinked run dirs is found too
        dirs = {Path(d) for d, _, files in os.walk(root, followlinks=True)
                if any(f.startswith("events.out.tfevents.") for f in files)}
        for d in sorted(dirs):
            ident = _identify(d, root)
            if ident is None:
                print(f"plot.py: skipping {d}: not TASK/METHOD/seedN nor TASK__METHOD__SEED__TIME", file=sys.stderr)
                continue
            runs.append(Run(d, *ident, finished=(d / "DONE").exists()))
    if not runs:
        raise PlotError(f"no TensorBoard event files under {', '.join(map(str, roots))}")
    return runs


# ----------------------------------------------------------------------------- selection
def _series(run: Run, tags) -> tuple[str, np.ndarray, np.ndarray] | None:
    for t in tags:
        if t in run.scalars and len(run.scalars[t][0]):
            return (t, *run.scalars[t])
    return None


def _at_steps(steps_src, values_src, steps) -> np.ndarray:
    """Value logged at each of ``steps`` (the last one logged at or before it)."""
    idx = np.searchsorted(steps_src, steps, side="right") - 1
    return values_src[np.clip(idx, 0, len(values_src) - 1)]


def _unique_steps(steps: np.ndarray, values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(steps, values) with the values logged at one step averaged (training episodes ending at
    the same step)."""
    if len(steps) > 1 and np.any(np.diff(steps) == 0):
        steps, inv = np.unique(steps, return_inverse=True)
        values = np.bincount(inv, weights=values) / np.bincount(inv)
    return steps, values


def normalised_auc(steps: np.ndarray, values: np.ndarray) -> float:
    """The trapezoid area under (steps, values) divided by the steps it spans (last less first):
    the curve's mean over that span, in the values' units. One point: its value."""
    steps, values = _unique_steps(np.asarray(steps, dtype=np.int64), np.asarray(values, dtype=np.float64))
    if len(steps) == 1:
        return float(values[0])
    dx = np.diff(steps).astype(np.float64)
    return float(np.sum(dx * (values[1:] + values[:-1]) / 2.0) / (steps[-1] - steps[0]))


def select_point(run: Run, select: str, energy: str, last_k: int) -> tuple[float, float, int]:
    """(return, energy, step) of the selected policy of ``run`` (``auc``: the normalised areas
    under its return and energy curves, and its last step)."""
    r = _series(run, RETURN_TAGS)
    e = _series(run, ENERGY_TAGS[energy])
    if r is None or e is None:
        raise PlotError(f"{run.path}: needs {' or '.join(RETURN_TAGS)} and {' or '.join(ENERGY_TAGS[energy])} scalars")
    rtag, rs, rv = r
    etag, es, ev = e
    if select == "auc":
        return normalised_auc(rs, rv), normalised_auc(es, ev), int(rs[-1])
    if select == "tail":
        j = len(rv) - (len(rv) + 1) // 2 if rtag.startswith("eval/") else len(rv) // 2
        return float(rv[j:].mean()), float(_at_steps(es, ev, rs[j:]).mean()), int(rs[-1])
    if rtag.startswith("eval/"):
        i = int(np.argmax(rv)) if select == "best" else len(rv) - 1  # argmax: first best on ties
        return float(rv[i]), float(_at_steps(es, ev, rs[i:i + 1])[0]), int(rs[i])
    # training episodes: windows of last_k episodes (energy of the same episodes)
    k = max(1, min(last_k, len(rv)))
    e_on_r = _at_steps(es, ev, rs)
    kern = np.ones(k) / k
    rw, ew = np.convolve(rv, kern, "valid"), np.convolve(e_on_r, kern, "valid")
    i = int(np.argmax(rw)) if select == "best" else len(rw) - 1
    return float(rw[i]), float(ew[i]), int(rs[i + k - 1])


def curves(runs: list[Run], tags, n_points: int, smooth: int):
    """Seeds' curves on a common step grid: (grid, (n_seeds, n_points)) or None."""
    series = []
    for run in runs:
        s = _series(run, tags)
        if s is None:
            continue
        _, st, va = s
        st, va = _unique_steps(st, va)  # several episodes ending at one step: their mean
        if smooth > 1 and len(va) > 1:
            k = min(smooth, len(va))
            va = np.convolve(np.pad(va, (k - 1, 0), mode="edge"), np.ones(k) / k, "valid")
        series.append((st, va))
    if not series:
        return None
    lo = max(st[0] for st, _ in series)
    hi = min(st[-1] for st, _ in series)
    if hi <= lo:
        grid = np.asarray([hi], dtype=np.float64)
    else:
        grid = np.linspace(lo, hi, n_points)
    ys = np.stack([np.interp(grid, st, va) for st, va in series])
    return grid, ys


# ----------------------------------------------------------------------------- labels, styles
def method_label(m: str) -> str:
    if m == "pegrad":
        return "PEGrad"
    if m == "pcgrad":
        return "PCGrad+"
    if m == "base":
        return "Base"
    mm = re.match(r"^(ppo-)?(lambda|penalty)-(.+)$", m)
    if mm:
        pre = "AMP+PPO " if mm.group(1) else ""
        return f"{pre}{'λ' if mm.group(2) == 'lambda' else 'penalty'}={mm.group(3)}"
    if m == "ppo-pegrad":
        return "PEGrad (PPO)"
    if m == "ppo-pegrad-chain":
        return "PEGrad-chain (PPO)"
    mm = re.match(r"^(pegrad|pcgrad)-(.+)$", m)  # named sweep variants (sweep.sh --variant)
    if mm:
        return f"{'PEGrad' if mm.group(1) == 'pegrad' else 'PCGrad+'} ({mm.group(2)})"
    return m


def _lam(m: str) -> float | None:
    mm = re.match(r"^(?:ppo-)?(?:lambda|penalty)-(.+)$", m)
    try:
        return float(mm.group(1)) if mm else None
    except ValueError:
        return None


def method_order(methods) -> list[str]:
    def key(m):
        if m == "base":
            return (0, 0.0, m)
        lam = _lam(m)
        if lam is not None:
            return (1, lam, m)
        return {"pcgrad": (2, 0.0, m), "pegrad": (4, 0.0, m)}.get(m, (3, 0.0, m))
    return sorted(set(methods), key=key)


def reference_method(methods) -> str | None:
    for m in ("base", "lambda-0", "ppo-penalty-0", "ppo-lambda-0"):
        if m in methods:
            return m
    for m in methods:  # lambda-0.0 and the like
        if _lam(m) == 0.0:
            return m
    return None


def style(m: str, methods: list[str]):
    import matplotlib

    order = method_order(methods)
    lam_methods = [x for x in order if _lam(x) is not None and x != "base"]
    if m in ("pegrad", "ppo-pegrad"):
        return dict(color="#D4853B", marker="*", size=16)  # the paper's orange star
    if m == "ppo-pegrad-chain":
        return dict(color="#9C4A1A", marker="P", size=11)
    if m == "pcgrad":
        return dict(color="#2E7D32", marker="^", size=10)
    if m == "base":
        return dict(color="#444444", marker="s", size=9)
    if m in lam_methods:
        cmap = matplotlib.colormaps["Blues"]
        f = 0.35 + 0.6 * (lam_methods.index(m) + 1) / max(len(lam_methods), 1)
        return dict(color=cmap(f), marker="o", size=9)
    others = [x for x in order if x not in lam_methods and x not in ("pegrad", "pcgrad", "base")]
    cmap = matplotlib.colormaps["tab10"]
    marker, size = {"pegrad-": ("*", 14), "pcgrad-": ("^", 10)}.get(m[:7], ("D", 8))  # variants keep their family's marker
    return dict(color=cmap(others.index(m) % 10 if m in others else 0), marker=marker, size=size)


# ----------------------------------------------------------------------------- drawing
def _save(fig, out: Path, name: str, written: list[Path]):
    for ext in ("png", "pdf"):
        p = out / f"{name}.{ext}"
        fig.savefig(p, dpi=150, bbox_inches="tight")
        written.append(p)


def _safe(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", name)


def _elabel(args) -> str:
    return "energy per step (Σ|τ|)" if args.energy == "per_step" else "energy per episode (Σ|τ|)"


def pareto_axes(ax, task: str, task_runs: list[Run], points: dict, args, palette: list[str] | None = None):
    """``palette``: the methods whose order fixes the colours (all panels' methods in a grid, so
    one method has one colour everywhere); default the task's own."""
    methods = method_order({r.method for r in task_runs})
    for m in methods:
        pts = [points[id(r)] for r in task_runs if r.method == m]
        st = style(m, palette or methods)
        xs = [p[1] for p in pts]
        ys = [p[0] for p in pts]
        ax.scatter(xs, ys, s=st["size"] ** 2 * 0.6, marker=st["marker"], color=st["color"], alpha=0.3,
                   edgecolors="none")
        ax.scatter([np.mean(xs)], [np.mean(ys)], s=st["size"] ** 2 * 1.4, marker=st["marker"], color=st["color"],
                   edgecolors="black", linewidths=0.6, label=f"{method_label(m)} (n={len(pts)})", zorder=3)
    ax.set_xlabel(_elabel(args))
    ax.set_ylabel("return")
    ax.set_title(f"{task}: area under the curves" if args.select == "auc" else f"{task}: {args.select} policies",
                 fontsize=10)
    ax.grid(alpha=0.3)


def draw_pareto_grid(runs: list[Run], points: dict, args, out: Path, written: list[Path]):
    """All tasks' Pareto plots side by side (like the paper's result figures), one legend."""
    import matplotlib.pyplot as plt

    tasks = sorted({r.task for r in runs})
    cols = min(3, len(tasks))
    rows = math.ceil(len(tasks) / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(4.4 * cols, 3.6 * rows), squeeze=False)
    handles = {}
    palette = method_order({r.method for r in runs})
    for ax, task in zip(axes.flat, tasks):
        pareto_axes(ax, task, [r for r in runs if r.task == task], points, args, palette)
        for h, lab in zip(*ax.get_legend_handles_labels()):
            handles.setdefault(lab.split(" (n=")[0], h)
    for ax in list(axes.flat)[len(tasks):]:
        ax.axis("off")
    fig.legend(list(handles.values()), list(handles), loc="lower center", ncol=min(len(handles), 7), fontsize=8,
               bbox_to_anchor=(0.5, -0.02))
    fig.tight_layout(rect=(0, 0.05, 1, 1))
    _save(fig, out, "pareto_all", written)
    plt.close(fig)


def draw_task(task: str, task_runs: list[Run], points: dict, args, out: Path, written: list[Path]):
    import matplotlib.pyplot as plt

    methods = method_order({r.method for r in task_runs})
    elabel = _elabel(args)

    # (i) Pareto: energy vs return
    fig, ax = plt.subplots(figsize=(5.2, 4.2))
    pareto_axes(ax, task, task_runs, points, args)
    ax.legend(fontsize=7, loc="best")
    _save(fig, out, f"pareto_{_safe(task)}", written)
    plt.close(fig)

    # (ii) return and (iii) energy vs env steps
    for kind, tags, ylabel in (("return", RETURN_TAGS, "return"), ("energy", ENERGY_TAGS[args.energy], elabel)):
        fig, ax = plt.subplots(figsize=(5.6, 4.0))
        drew = False
        for m in methods:
            c = curves([r for r in task_runs if r.method == m], tags, args.points, args.smooth)
            if c is None:
                continue
            grid, ys = c
            mean, lo, hi = bootstrap_ci(ys, axis=0, n_boot=args.n_boot)
            st = style(m, methods)
            ax.plot(grid, mean, color=st["color"], label=f"{method_label(m)} (n={len(ys)})",
                    lw=2.2 if m in ("pegrad", "ppo-pegrad") else 1.4)
            ax.fill_between(grid, lo, hi, color=st["color"], alpha=0.2, linewidth=0)
            drew = True
        if not drew:
            plt.close(fig)
            continue
        ax.set_xlabel("env steps")
        ax.set_ylabel(ylabel)
        ax.set_title(f"{task}: {'sample' if kind == 'return' else 'energy'} efficiency (95% bootstrap CI)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, loc="best")
        _save(fig, out, f"{kind}_{_safe(task)}", written)
        plt.close(fig)


# ----------------------------------------------------------------------------- table
def summary_rows(runs: list[Run], points: dict, n_boot: int) -> list[dict]:
    rows = []
    for task in sorted({r.task for r in runs}):
        task_runs = [r for r in runs if r.task == task]
        methods = method_order({r.method for r in task_runs})
        ref = reference_method(methods)
        stats = {}
        for m in methods:
            pts = [points[id(r)] for r in sorted(task_runs, key=lambda r: r.seed) if r.method == m]
            rm, rlo, rhi = bootstrap_ci([p[0] for p in pts], n_boot=n_boot)
            em, elo, ehi = bootstrap_ci([p[1] for p in pts], n_boot=n_boot)
            stats[m] = dict(task=task, method=m, label=method_label(m), n_seeds=len(pts),
                            seeds=" ".join(str(r.seed) for r in sorted(task_runs, key=lambda r: r.seed) if r.method == m),
                            return_mean=rm, return_ci_low=rlo, return_ci_high=rhi,
                            energy_mean=em, energy_ci_low=elo, energy_ci_high=ehi,
                            steps_mean=float(np.mean([p[2] for p in pts])))
        for m in methods:
            s = stats[m]
            if ref is not None and stats[ref]["energy_mean"] != 0:
                s["reference"] = ref
                s["energy_change_pct"] = 100.0 * (s["energy_mean"] - stats[ref]["energy_mean"]) / stats[ref]["energy_mean"]
                s["energy_rel"] = s["energy_mean"] / stats[ref]["energy_mean"]
            else:
                s["reference"] = ""
                s["energy_change_pct"] = s["energy_rel"] = float("nan")
            r_ref = stats[ref]["return_mean"] if ref is not None else 0.0
            s["return_rel"] = s["return_mean"] / r_ref if r_ref > 0 else float("nan")
            rows.append(s)
    return rows


CSV_FIELDS = ("task", "method", "label", "n_seeds", "seeds", "return_mean", "return_ci_low", "return_ci_high",
              "energy_mean", "energy_ci_low", "energy_ci_high", "energy_change_pct", "energy_rel", "return_rel",
              "reference", "steps_mean")


def scorecard(rows: list[dict], energy_max: float, return_min: float, auc_min: float | None = None) -> list[str]:
    """Per method: on how many tasks it uses <= energy_max x the reference's energy at >= return_min x
    its return (and, with ``auc_min``, >= auc_min x its return AUC: the rows' ``return_auc_rel``), and
    on how many it uses more energy than the reference."""
    auc = "" if auc_min is None else f" and return AUC ≥ {auc_min:g}×"
    lines = ["", f"Target: energy ≤ {energy_max:g}× and return ≥ {return_min:g}×{auc} the reference's (means over seeds).", "",
             "| method | tasks meeting the target | tasks using more energy than the reference | tasks |",
             "| --- | --- | --- | --- |"]
    for m in method_order({r["method"] for r in rows}):
        rs = [r for r in rows if r["method"] == m and r["reference"] and r["method"] != r["reference"]]
        if not rs:
            continue
        ok = [r["task"] for r in rs if r["energy_rel"] <= energy_max and r["return_rel"] >= return_min
              and (auc_min is None or r["return_auc_rel"] >= auc_min)]
        more = [r["task"] for r in rs if r["energy_rel"] > 1.0]
        lines.append(f"| {rs[0]['label']} | {len(ok)} {('(' + ', '.join(ok) + ')') if ok else ''} | "
                     f"{len(more)} {('(' + ', '.join(more) + ')') if more else ''} | {len(rs)} |")
    return lines


def readable(x: float | None) -> str:
    """A table cell's number as a page can quote it: 3 significant digits, whole numbers from 1000
    to a million (1646, not 1.65e+03), "–" for none. The matched-return table and
    phase_diagnostics.py print with it."""
    if x is None or not math.isfinite(x):
        return "–"
    return f"{x:.0f}" if 999.5 <= abs(x) < 1e6 else f"{x:.3g}"


def energy_by_return(runs: list[Run], edges: list[float], energy: str) -> list[str]:
    """Per task and method, the mean energy of every evaluation (all runs, all steps) whose return
    falls in each bin of ``edges``: energy at matched return, which a comparison of selected
    policies confounds with how far each run has learned."""
    lines = [f"Energy ({energy.replace('_', ' ')}) at matched return: mean over every evaluation of every run "
             "whose return falls in the bin (number of evaluations in brackets).", ""]
    bins = list(zip(edges[:-1], edges[1:]))
    for task in sorted({r.task for r in runs}):
        lines += [f"**{task}**", "", "| method | " + " | ".join(f"[{a:g}, {b:g})" for a, b in bins) + " |",
                  "| --- |" + " --- |" * len(bins)]
        for m in method_order({r.method for r in runs if r.task == task}):
            rv, ev = [], []
            for r in runs:
                if r.task != task or r.method != m:
                    continue
                ret, en = _series(r, ("eval/return",)), _series(r, ENERGY_TAGS[energy][:1])
                if ret is None or en is None:
                    continue
                rv.append(ret[2])
                ev.append(_at_steps(en[1], en[2], ret[1]))
            if not rv:
                continue
            rv, ev = np.concatenate(rv), np.concatenate(ev)
            cells = []
            for a, b in bins:
                sel = (rv >= a) & (rv < b)
                cells.append(f"{readable(ev[sel].mean())} ({int(sel.sum())})" if sel.any() else "–")
            lines.append(f"| {method_label(m)} | " + " | ".join(cells) + " |")
        lines.append("")
    return lines


def write_tables(rows: list[dict], out: Path, args, written: list[Path], runs: list[Run]):
    fields = CSV_FIELDS + (("return_auc_mean", "return_auc_rel") if args.auc_min is not None else ())
    p = out / "summary.csv"
    with open(p, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=fields)
        w.writeheader()
        for r in rows:
            w.writerow({k: (repr(v) if isinstance(v, float) else v) for k, v in r.items() if k in fields})
    written.append(p)

    def fmt(x):
        return "–" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.4g}" if abs(x) < 1e4 else f"{x:.0f}"

    if args.select == "auc":
        head = ("Area under the curves (**auc**): each run's return and energy "
                f"(**{args.energy.replace('_', ' ')}**, Σ|τ|) curves, trapezoid over its evaluation steps "
                "divided by the steps they span (the curve's mean over training); mean over seeds "
                "[95 % bootstrap CI]; Δenergy and return relative to the task's reference run.")
    else:
        head = (f"Selected policy: **{args.select}**; energy: **{args.energy.replace('_', ' ')}** (Σ|τ|); "
                "mean over seeds [95 % bootstrap CI]; Δenergy relative to the task's reference run.")
    with_auc = args.auc_min is not None  # one more column: the return AUC's ratio to the reference's
    lines = [head, "",
             "| task | method | seeds | return | energy | Δenergy vs ref | return vs ref |" + (" return AUC vs ref |" if with_auc else ""),
             "| --- | --- | --- | --- | --- | --- | --- |" + (" --- |" if with_auc else "")]
    for r in rows:
        d = "–" if math.isnan(r["energy_change_pct"]) else (
            "ref" if r["method"] == r["reference"] else f"{r['energy_change_pct']:+.1f} %")
        rr = "–" if math.isnan(r["return_rel"]) or r["method"] == r["reference"] else f"{r['return_rel']:.2f}×"
        ra = "" if not with_auc else (" – |" if math.isnan(r["return_auc_rel"]) or r["method"] == r["reference"]
                                      else f" {r['return_auc_rel']:.2f}× |")
        lines.append(f"| {r['task']} | {r['label']} | {r['n_seeds']} | {fmt(r['return_mean'])} "
                     f"[{fmt(r['return_ci_low'])}, {fmt(r['return_ci_high'])}] | {fmt(r['energy_mean'])} "
                     f"[{fmt(r['energy_ci_low'])}, {fmt(r['energy_ci_high'])}] | {d} | {rr} |{ra}")
    if args.target:
        lines += scorecard(rows, *args.target, args.auc_min)
    p = out / "summary.md"
    p.write_text("\n".join(lines) + "\n")
    written.append(p)
    if args.return_bins:
        p = out / "energy_by_return.md"
        p.write_text("\n".join(energy_by_return(runs, args.return_bins, args.energy)))
        written.append(p)
    return "\n".join(lines)


# ----------------------------------------------------------------------------- diagnostics
# what diagnostics.md shows, in this order: a few run-level scalars, then the projection's own
# (``pegrad/X`` of sac_pegrad.py and ``pcgrad/X`` of sac_pcgrad.py share the row X), then SPS
DIAG_HEAD = ("charts/episodic_energy_per_step", "losses/alpha", "eval/qe_rel_bias")
DIAG_PREFIXES = ("pegrad/", "pcgrad/")
DIAG_ORDER = ("cos_gr_ge", "norm_gr", "norm_ge", "norm_ge_perp", "rescale_frac", "conflict_frac", "norm_ref",
              "cos_gr_ref", "norm_ge_entropy", "norm_ge_critic", "cos_ge_parts", "step_cos_gr_denergy",
              "step_energy_raises_LE", "step_energy_moves_LR", "step_dLE_energy", "step_dLE_task", "step_dLR_energy",
              "step_dLR_task", "mom_energy_share", "mom_dLR_energy", "mom_dLR_task", "mom_dLRref_energy", "mom_dLRref_task")
DIAG_TAIL = ("charts/SPS",)
DIAG_HELP = {
    "charts/episodic_energy_per_step": "energy per step of the training episodes (exploration noise included)",
    "losses/alpha": "entropy coefficient α",
    "eval/qe_rel_bias": "energy critic's bias against the Monte-Carlo discounted energy of the evaluated episodes, relative",
    "cos_gr_ge": "cosine of g_R and g_E",
    "norm_gr": "‖g_R‖", "norm_ge": "‖g_E‖", "norm_ge_perp": "‖energy part of the update‖ (after projection and cap)",
    "rescale_frac": "share of updates whose projected g_E was cut to the cap",
    "conflict_frac": "share of updates with g_R·g_E < 0 (PCGrad+ projects only these)",
    "norm_ref": "‖running average of g_R‖ (--task-ref ema)", "cos_gr_ref": "cosine of g_R and its running average",
    "norm_ge_entropy": "‖α ∇log π‖, the entropy part of g_E", "norm_ge_critic": "‖c ∇Q̂_e‖, the energy-critic part of g_E",
    "cos_ge_parts": "cosine of those two parts",
    "step_cos_gr_denergy": "cosine of g_R and the energy part of the step Adam applies",
    "step_energy_raises_LE": "share of updates whose applied energy step raises L_E (first order)",
    "step_energy_moves_LR": "share of updates whose applied energy step changes L_R by > 10 % of the task step's change",
    "step_dLE_energy": "first-order change of L_E by the applied energy step",
    "step_dLE_task": "first-order change of L_E by the applied task step (Adam's momentum included)",
    "step_dLR_energy": "first-order change of L_R by the applied energy step",
    "step_dLR_task": "first-order change of L_R by the applied task step",
    "mom_energy_share": "‖energy part of Adam's step, momentum included‖ / ‖step‖ (the first moment split exactly)",
    "mom_dLR_energy": "first-order change of L_R by that energy part (this and every earlier update's energy part)",
    "mom_dLR_task": "first-order change of L_R by the rest of the step (the task parts' momentum)",
    "mom_dLRref_energy": "the energy part's change of L_R along g_R's running average (--task-ref ema)",
    "mom_dLRref_task": "the task part's change of L_R along g_R's running average (--task-ref ema)",
    "charts/SPS": "env steps per second",
}


def diagnostic_values(run: Run) -> dict[str, float]:
    """Row name -> the mean of that scalar over the second half of ``run``: the points logged at
    steps >= half of the run's last logged step (over all its scalars); NaNs are left out."""
    last = max((int(st[-1]) for st, _ in run.scalars.values() if len(st)), default=0)
    out = {}
    for tag, (st, va) in run.scalars.items():
        name = tag
        for pre in DIAG_PREFIXES:
            if tag.startswith(pre):
                name = tag[len(pre):]
        if name == tag and tag not in DIAG_HEAD + DIAG_TAIL:
            continue
        v = va[st >= last / 2]
        v = v[np.isfinite(v)]
        if len(v):
            out[name] = float(v.mean())
    return out


def diagnostics_table(runs: list[Run]) -> list[str]:
    """Markdown lines: per task, one row per diagnostic and one column per method, each cell the
    mean over seeds of the runs' second-half means with [min, max] over seeds."""
    lines = ["# Diagnostics over the second half of training",
             "",
             "Each run's value is the mean of the scalar over the points logged at steps >= half of the "
             "run's last step; a cell is the mean over seeds [min, max over seeds]. Rows without a prefix "
             "are `pegrad/X` (sac_pegrad.py) or `pcgrad/X` (sac_pcgrad.py). Runs read from a runs.csv "
             "carry only their return and energy series, so they have no diagnostics here; the seeds row "
             "lists the runs that logged any.", ""]
    seen: list[str] = []
    for task in sorted({r.task for r in runs}):
        task_runs = [r for r in runs if r.task == task]
        methods = method_order({r.method for r in task_runs})
        vals = {m: [(r.seed, diagnostic_values(r)) for r in sorted(task_runs, key=lambda r: r.seed) if r.method == m]
                for m in methods}
        found = {name for m in methods for _, d in vals[m] for name in d}
        proj = [n for n in DIAG_ORDER if n in found] + sorted(found - set(DIAG_ORDER) - set(DIAG_HEAD + DIAG_TAIL))
        rows = [n for n in DIAG_HEAD if n in found] + proj + [n for n in DIAG_TAIL if n in found]
        lines += [f"## {task}", "", "| diagnostic | " + " | ".join(method_label(m) for m in methods) + " |",
                  "|---|" + "---|" * len(methods)]
        lines.append("| seeds | " + " | ".join(",".join(str(s) for s, d in vals[m] if d) or "–" for m in methods) + " |")
        for name in rows:
            cells = []
            for m in methods:
                xs = np.asarray([d[name] for _, d in vals[m] if name in d])
                if not len(xs):
                    cells.append("–")
                elif len(xs) == 1:
                    cells.append(f"{xs[0]:.4g}")
                else:
                    cells.append(f"{xs.mean():.4g} [{xs.min():.4g}, {xs.max():.4g}]")
            lines.append(f"| {name} | " + " | ".join(cells) + " |")
            seen += [name] if name not in seen else []
        lines.append("")
    lines += ["## Rows", ""] + [f"- `{n}`: {DIAG_HELP[n]}" for n in seen if n in DIAG_HELP]
    return lines + [""]


# ----------------------------------------------------------------------------- main
def parse_args(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter,
                                 epilog=__doc__.split("\n\n", 2)[2])
    ap.add_argument("roots", nargs="+", type=Path,
                    help="sweep roots or run dirs (searched recursively), or runs.csv files written by plot.py")
    ap.add_argument("--out", type=Path, default=None, help="output folder (default: FIRST_ROOT/figures)")
    ap.add_argument("--tasks", default=None, help="comma-separated tasks to plot (default: all found)")
    ap.add_argument("--methods", default=None, help="comma-separated methods to keep (default: all found)")
    ap.add_argument("--seeds", default=None,
                    help="seeds to keep, e.g. 1-3 or 1,2,5 (default: all found): the same seeds for every "
                         "method, when some methods have more")
    ap.add_argument("--select", choices=("best", "final", "tail", "auc"), default="best",
                    help="policy of each run for the Pareto plot and the table (default: best); auc: the "
                         "normalised areas under the return and energy curves instead")
    ap.add_argument("--energy", choices=tuple(ENERGY_TAGS), default="per_step",
                    help="energy per step (default) or per episode")
    ap.add_argument("--last-k", type=int, default=10, help="training episodes per window without eval/* (default 10)")
    ap.add_argument("--points", type=int, default=200, help="points per curve (default 200)")
    ap.add_argument("--smooth", type=int, default=1, help="moving average over this many logged points (default 1)")
    ap.add_argument("--n-boot", type=int, default=10_000, help="bootstrap resamples (default 10000)")
    ap.add_argument("--no-figures", action="store_true", help="tables only")
    ap.add_argument("--finished", action="store_true",
                    help="only runs that have finished (DONE in the run dir): a summary of a sweep still running")
    ap.add_argument("--target", type=float, nargs=2, metavar=("ENERGY_MAX", "RETURN_MIN"), default=None,
                    help="add a score card: tasks where a method uses <= ENERGY_MAX x the reference's energy "
                         "at >= RETURN_MIN x its return (e.g. --target 0.6 0.95)")
    ap.add_argument("--auc-min", type=float, default=None, metavar="AUC_MIN",
                    help="also require, in the score card, >= AUC_MIN x the reference's return AUC (--select auc's "
                         "value), and add that ratio to the tables (e.g. --select final --target 0.7 0.95 --auc-min 0.9)")
    ap.add_argument("--diagnostics", action="store_true",
                    help="also write diagnostics.md: per task and method, the PEGrad/PCGrad+ diagnostics, alpha, "
                         "training energy, the energy critic's bias and SPS over the second half of training")
    ap.add_argument("--return-bins", type=float, nargs="+", metavar="EDGE", default=None,
                    help="also write energy_by_return.md: the mean energy of all evaluations whose return "
                         "falls in each bin (edges ascending, e.g. 0 300 500 700 1001)")
    args = ap.parse_args(argv)
    if args.seeds is not None:
        try:
            args.seeds = _seed_list(args.seeds)
        except ValueError:
            ap.error(f"--seeds {args.seeds!r}: expected seeds and ranges such as 1-3 or 1,2,5")
    if args.return_bins is not None and (len(args.return_bins) < 2 or sorted(args.return_bins) != args.return_bins):
        ap.error("--return-bins needs at least two ascending edges")
    for name in ("last_k", "points", "smooth", "n_boot"):
        if getattr(args, name) < 1:
            ap.error(f"--{name.replace('_', '-')} must be >= 1")
    return args


def _seed_list(spec: str) -> list[int]:
    """``"1-3,5"`` -> ``[1, 2, 3, 5]`` (ValueError on anything else)."""
    seeds = []
    for part in (p.strip() for p in spec.split(",")):
        lo, _, hi = part.partition("-")
        lo, hi = int(lo), int(hi or lo)
        if hi < lo:
            raise ValueError(part)
        seeds += range(lo, hi + 1)
    if not seeds:
        raise ValueError(spec)
    return seeds


def _names(spec: str) -> list[str]:
    return [w.strip() for w in spec.split(",") if w.strip()]


def _keep(runs, field: str, want: list):
    """Runs whose ``field`` (task, method or seed) is in ``want``; a value not found is an error."""
    found = sorted({getattr(r, field) for r in runs})
    bad = [w for w in want if w not in found]
    if bad:
        raise PlotError(f"{field}(s) {', '.join(map(str, bad))} not found; found: {', '.join(map(str, found))}")
    return [r for r in runs if getattr(r, field) in want]


def _check_runs_csv_kept(target: Path, roots: list[Path], runs: list[Run]):
    """Writing ``target`` may replace a runs.csv that is an input: only with all of its runs."""
    for root in roots:
        if root.is_file() and target.exists() and target.resolve() == root.resolve():
            have = {(r.task, r.method, r.seed) for r in runs}
            lost = [r for r in read_runs_csv(root) if (r.task, r.method, r.seed) not in have]
            if lost:
                raise PlotError(f"--out would replace {root}, an input, without {len(lost)} of its runs "
                                f"(left out by --tasks/--methods/--seeds/--finished): choose another --out")


def main(argv=None) -> int:
    args = parse_args(argv)
    try:
        runs = find_runs(args.roots)
        if args.tasks:
            runs = _keep(runs, "task", _names(args.tasks))
        if args.methods:
            runs = _keep(runs, "method", _names(args.methods))
        if args.seeds:
            runs = _keep(runs, "seed", args.seeds)
        if args.finished:
            runs = [r for r in runs if r.finished]
            if not runs:
                raise PlotError("no finished run (a DONE file in its dir) under the given roots")
        keys, unique = {}, []
        for r in runs:
            if not r.scalars:  # a run dir (those of a runs.csv come with theirs)
                r.scalars = read_scalars(r.path)
            k = (r.task, r.method, r.seed)
            if k in keys:  # published folders each carry their Base: the same run twice is read once
                if not _same_run(keys[k], r):
                    raise PlotError(f"two runs for task {r.task}, method {r.method}, seed {r.seed} that differ: "
                                    f"{keys[k].path} and {r.path}")
                continue
            keys[k] = r
            unique.append(r)
        runs = unique
        points = {}
        for r in runs:
            points[id(r)] = select_point(r, args.select, args.energy, args.last_k)
        if args.select == "auc":  # areas over different spans are not comparable: say so
            for task in sorted({r.task for r in runs}):
                ends = sorted({points[id(r)][2] for r in runs if r.task == task})
                if len(ends) > 1:
                    print(f"plot.py: warning: {task}: the runs end at different steps ({', '.join(map(str, ends))}); "
                          "their AUCs span different parts of training (--finished keeps finished runs only)",
                          file=sys.stderr)
    except PlotError as e:
        print(f"plot.py: {e}", file=sys.stderr)
        return 1

    out = args.out or ((args.roots[0].parent if args.roots[0].is_file() else args.roots[0]) / "figures")
    try:
        _check_runs_csv_kept(out / "runs.csv", args.roots, runs)
    except PlotError as e:
        print(f"plot.py: {e}", file=sys.stderr)
        return 1
    out.mkdir(parents=True, exist_ok=True)
    written: list[Path] = []
    rows = summary_rows(runs, points, args.n_boot)
    if args.auc_min is not None:  # each row's return AUC, and its ratio to the reference's
        auc_points = {id(r): select_point(r, "auc", args.energy, args.last_k) for r in runs}
        auc_rows = {(a["task"], a["method"]): a for a in summary_rows(runs, auc_points, args.n_boot)}
        for r in rows:
            r["return_auc_mean"] = auc_rows[(r["task"], r["method"])]["return_mean"]
            r["return_auc_rel"] = auc_rows[(r["task"], r["method"])]["return_rel"]
    table = write_tables(rows, out, args, written, runs)
    write_runs_csv(runs, out / "runs.csv")
    written.append(out / "runs.csv")
    if args.diagnostics:
        (out / "diagnostics.md").write_text("\n".join(diagnostics_table(runs)))
        written.append(out / "diagnostics.md")
    if not args.no_figures:
        os.environ.setdefault("MPLBACKEND", "Agg")
        import matplotlib

        matplotlib.use("Agg")
        for task in sorted({r.task for r in runs}):
            draw_task(task, [r for r in runs if r.task == task], points, args, out, written)
        if len({r.task for r in runs}) > 1:
            draw_pareto_grid(runs, points, args, out, written)
    print(table)
    print(f"\nplot.py: {len(runs)} runs, {len({r.task for r in runs})} task(s); wrote {len(written)} files to {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
