"""The Go2 comparison's progress, from the runs' TensorBoard scalars (nothing is re-evaluated).

    python scripts/go2_progress.py runs/go2_cpu                      # every Go2 run dir under a root
    python scripts/go2_progress.py RUN_DIR [RUN_DIR ...] --csv progress.csv

For each evaluation of each run (``ppo_pegrad_go2.py --eval-every``; the protocols of
``envs/go2_protocols.py`` on the nominal robot, deterministic policy): the env step, the training
hours up to it (the sum of ``charts/rollout_seconds`` + ``charts/update_seconds``: evaluations,
restarts and waits excluded, so a run resumed across sessions counts only its compute), standing
success, Σ|τ| per step and mechanical power, walking success, no-fall rate, distance, speed error,
Σ|τ| and power, and the return episode's mean. Then per run: the first evaluation with walking
success > 0 and the first with all robots walking (step and training hours), or "not yet".
``--csv`` writes the rows. Each evaluation's policy is ``RUN_DIR/checkpoints/policy_STEP.pt``
(``scripts/evaluate.py`` and ``export_policy.py`` take it).
"""

from __future__ import annotations

import argparse
import csv
import logging
import sys
from pathlib import Path

import numpy as np

COLUMNS = (("step", None), ("train_h", None), ("stand_success", "eval/stand/success"),
           ("stand_torque", "eval/stand/torque"), ("stand_power", "eval/stand/power"),
           ("walk_success", "eval/walk/success"), ("walk_no_fall", "eval/walk/no_fall"),
           ("walk_distance", "eval/walk/distance"), ("walk_speed_error", "eval/walk/speed_error"),
           ("walk_torque", "eval/walk/torque"), ("walk_power", "eval/walk/power"), ("return", "eval/return"))


def read_scalars(run_dir: Path) -> dict:
    """{tag: {step: value}} of every event file in ``run_dir`` (a resumed run's later files win)."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    logging.getLogger("tensorboard").setLevel(logging.ERROR)
    out: dict = {}
    for f in sorted(run_dir.glob("events.out.tfevents.*")):
        acc = EventAccumulator(str(f), size_guidance={"scalars": 0})
        acc.Reload()
        for tag in acc.Tags().get("scalars", []):
            out.setdefault(tag, {}).update({e.step: e.value for e in acc.Scalars(tag)})
    return out


def progress_rows(run_dir: Path) -> list[dict]:
    """One row per evaluation (see the module docstring), in step order."""
    sc = read_scalars(run_dir)
    if "eval/walk/success" not in sc:
        return []
    it_steps = sorted(set(sc.get("charts/rollout_seconds", {})) & set(sc.get("charts/update_seconds", {})))
    secs = np.cumsum([sc["charts/rollout_seconds"][s] + sc["charts/update_seconds"][s] for s in it_steps])
    rows = []
    for step in sorted(sc["eval/walk/success"]):
        k = int(np.searchsorted(it_steps, step, side="right"))  # iterations up to this step
        row = {"step": int(step), "train_h": float(secs[k - 1]) / 3600 if k else 0.0}
        for name, tag in COLUMNS[2:]:
            row[name] = float(sc.get(tag, {}).get(step, float("nan")))
        rows.append(row)
    return rows


def first(rows: list[dict], ok) -> dict | None:
    return next((r for r in rows if ok(r)), None)


def find_runs(paths) -> list[Path]:
    runs = []
    for p in map(Path, paths):
        if any(p.glob("events.out.tfevents.*")):
            runs.append(p)
        else:
            runs += sorted({f.parent for f in p.rglob("events.out.tfevents.*")})
    return runs


def fmt(v: float, nd: int = 2) -> str:
    return "–" if v != v else f"{v:.{nd}f}"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("paths", nargs="+", help="run dirs, or roots to search for them")
    ap.add_argument("--csv", type=Path, default=None, help="also write every row here")
    a = ap.parse_args(argv)
    runs = find_runs(a.paths)
    if not runs:
        print(f"go2_progress.py: no TensorBoard event files under {' '.join(a.paths)}", file=sys.stderr)
        return 1
    all_rows = []
    for run in runs:
        rows = progress_rows(run)
        print(f"\n{run}: {len(rows)} evaluation(s)")
        if not rows:
            continue
        print("| step | train h | stand ok | stand Σ|τ| | stand W | walk ok | no fall | dist m | speed err | walk Σ|τ| | walk W | return |")
        print("|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
        for r in rows:
            print(f"| {r['step']} | {r['train_h']:.2f} | {fmt(r['stand_success'])} | {fmt(r['stand_torque'], 1)} | "
                  f"{fmt(r['stand_power'])} | {fmt(r['walk_success'])} | {fmt(r['walk_no_fall'])} | {fmt(r['walk_distance'])} | "
                  f"{fmt(r['walk_speed_error'], 3)} | {fmt(r['walk_torque'], 1)} | {fmt(r['walk_power'])} | {fmt(r['return'])} |")
        for what, ok in (("first walking success", lambda r: r["walk_success"] > 0),
                         ("first evaluation with every robot walking", lambda r: r["walk_success"] >= 1.0)):
            r = first(rows, ok)
            print(f"{what}: " + (f"step {r['step']}, {r['train_h']:.2f} training hours" if r else "not yet"))
        all_rows += [{"run": str(run), **r} for r in rows]
    if a.csv is not None:
        a.csv.parent.mkdir(parents=True, exist_ok=True)
        with open(a.csv, "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=["run"] + [c for c, _ in COLUMNS])
            w.writeheader()
            w.writerows(all_rows)
        print(f"\nwrote {a.csv}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
