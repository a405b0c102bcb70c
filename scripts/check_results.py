#!/usr/bin/env python3
"""Remake every committed results table from the ``runs.csv`` beside it and compare.

    python scripts/check_results.py                 # every folder under docs/results/
    python scripts/check_results.py docs/results/cpu_locomotion/by_task

A results folder written by ``scripts/plot.py`` holds ``summary.md``, ``summary.csv`` and
``runs.csv`` (the points its tables are made of). For each such folder this runs ``plot.py`` on
that ``runs.csv`` alone, with the selection, energy and target that ``summary.md``'s own header
states, and requires the same ``summary.md`` and ``summary.csv``, byte for byte. It checks that a
published table is what ``plot.py`` makes of the published points today; it does not read run
dirs, so it runs without them. Folders without a ``runs.csv`` (their run dirs were not kept) are
listed and skipped. Exit status 1 with one line per folder that differs, 0 when all agree.
"""
from __future__ import annotations

import argparse
import re
import subprocess
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
SELECT = re.compile(r"Selected policy: \*\*(\w+)\*\*; energy: \*\*([\w ]+)\*\*")
AUC = re.compile(r"Area under the curves \(\*\*auc\*\*\): each run's return and energy \(\*\*([\w ]+)\*\*")
TARGET = re.compile(r"Target: energy ≤ ([\d.]+)× and return ≥ ([\d.]+)×(?: and return AUC ≥ ([\d.]+)×)?")
COMPARED = ("summary.md", "summary.csv")


def plot_args(summary_md: Path) -> list[str]:
    """The plot.py options that made a summary.md, read from the header plot.py writes."""
    text = summary_md.read_text(encoding="utf-8")
    first = text.splitlines()[0] if text else ""
    if m := SELECT.match(first):
        select, energy = m.group(1), m.group(2)
    elif m := AUC.match(first):
        select, energy = "auc", m.group(1)
    else:
        raise ValueError(f"{summary_md}: the first line is no plot.py summary header")
    args = ["--select", select, "--energy", energy.replace(" ", "_")]
    if t := TARGET.search(text):
        args += ["--target", t.group(1), t.group(2)] + (["--auc-min", t.group(3)] if t.group(3) else [])
    return args


def check_folder(folder: Path, scratch: Path) -> str | None:
    """None when plot.py on folder/runs.csv writes the folder's tables again, else why not."""
    try:
        args = plot_args(folder / "summary.md")
    except ValueError as e:
        return str(e)
    out = scratch / "out"
    p = subprocess.run([sys.executable, str(REPO / "scripts" / "plot.py"), str(folder / "runs.csv"), *args,
                        "--no-figures", "--out", str(out)], capture_output=True, text=True)
    if p.returncode != 0:
        last = (p.stderr.strip().splitlines() or ["(no message)"])[-1]
        return f"plot.py {' '.join(args)} failed: {last}"
    differ = [n for n in COMPARED if (folder / n).read_bytes() != (out / n).read_bytes()]
    return f"{', '.join(differ)} differ from plot.py {' '.join(args)} on its runs.csv" if differ else None


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("roots", nargs="*", type=Path, default=[REPO / "docs" / "results"],
                    help="folders searched for summary.md (default docs/results)")
    a = ap.parse_args(argv)
    folders = sorted({md.parent for r in a.roots for md in r.resolve().rglob("summary.md")})
    errors, skipped, checked = [], [], 0
    for folder in folders:
        if not (folder / "runs.csv").is_file():
            skipped.append(folder)
            continue
        with tempfile.TemporaryDirectory() as tmp:
            why = check_folder(folder, Path(tmp))
        checked += 1
        if why:
            errors.append(f"{folder}: {why}")
    for e in errors:
        print(e)
    rel = lambda p: p.relative_to(REPO) if p.is_relative_to(REPO) else p  # noqa: E731
    if skipped:
        print(f"no runs.csv, not remade ({len(skipped)}): " + ", ".join(str(rel(f)) for f in skipped))
    print(f"check_results: {len(errors)} of {checked} folder(s) differ" if errors
          else f"check_results: all {checked} folder(s) remade from their runs.csv")
    return 1 if errors else 0


if __name__ == "__main__":
    sys.exit(main())
