#!/usr/bin/env python3
"""Steps/s of the SPS runs of scripts/gpu_sac_speed.sh (OUT_DIR/sps_<script>_<mode>/), two ways:

* steady: env steps over wall-clock seconds between the logged points of the last half of the
  learning phase (TensorBoard's wall times of ``charts/SPS``), so start-up, the random warm-up
  steps and the compile + capture of the first updates are not in it;
* whole run: the scripts' own ``charts/SPS`` at the end (steps since start over time since
  start: compile time and warm-up included).

    python scripts/gpu/sps_table.py runs/gpu_sac_speed --learning-starts 1000
"""

from __future__ import annotations

import argparse
import glob
import os
import sys


def read(run_dir: str):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    ea = EventAccumulator(run_dir, size_guidance={"scalars": 0})
    ea.Reload()
    if "charts/SPS" not in ea.Tags()["scalars"]:
        return []
    return [(e.step, e.wall_time, e.value) for e in ea.Scalars("charts/SPS")]


def steady(points, learning_starts: int) -> float:
    pts = [p for p in points if p[0] > learning_starts]
    if len(pts) < 2:
        return float("nan")
    half = pts[(len(pts) - 1) // 2:]  # the last half, at least two points
    (s0, t0, _), (s1, t1, _) = half[0], half[-1]
    return (s1 - s0) / (t1 - t0) if t1 > t0 else float("nan")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("out_dir")
    ap.add_argument("--learning-starts", type=int, required=True)
    a = ap.parse_args(argv)
    rows = {}
    for d in sorted(glob.glob(os.path.join(a.out_dir, "sps_*_*"))):
        if not os.path.isdir(d):
            continue
        pts = read(d)
        name = os.path.basename(d)[4:]
        rows[name] = (steady(pts, a.learning_starts), pts[-1][2] if pts else float("nan"), len(pts))
    if not rows:
        print(f"no sps_* run dirs with charts/SPS under {a.out_dir}")
        return 1
    print(f"{'run':<20}{'steady SPS':>11}{'whole-run SPS':>15}{'points':>8}")
    for k, (st, whole, n) in rows.items():
        print(f"{k:<20}{st:11.1f}{whole:15.1f}{n:8d}")
    for mode in ("eager", "fast"):
        p, l = rows.get(f"sac_pegrad_{mode}"), rows.get(f"sac_lambda_{mode}")
        if p and l:
            print(f"{mode}: PEGrad / lambda-0 steady {p[0] / l[0]:.3f}, whole run {p[1] / l[1]:.3f}")
    for s in ("sac_pegrad", "sac_lambda"):
        f, e = rows.get(f"{s}_fast"), rows.get(f"{s}_eager")
        if f and e:
            print(f"{s}: fast / eager steady {f[0] / e[0]:.2f}x, whole run {f[1] / e[1]:.2f}x")
    return 0


if __name__ == "__main__":
    sys.exit(main())
