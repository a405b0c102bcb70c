#!/usr/bin/env python3
"""Host syncs of sac_pegrad.py's captured loop (``--compile --cudagraphs``) on a GPU: torch warns
on every synchronising CUDA call under ``torch.cuda.set_sync_debug_mode("warn")``; this counts
them per call site over a short run past learning_starts (logging and evaluation off, so what
remains is the per-step traffic: the action copied back and anything hidden).

    python scripts/gpu/sync_census.py --env dog-run --learning-starts 1000 --steps 300
"""

from __future__ import annotations

import argparse
import collections
import os
import sys
import warnings

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
sys.path.insert(0, ROOT)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--env", default="dog-run")
    ap.add_argument("--learning-starts", type=int, default=1000)
    ap.add_argument("--steps", type=int, default=300, help="learning steps counted")
    ap.add_argument("--run-dir", default="runs/gpu_sac_speed/sync_census_run")
    ap.add_argument("--extra", nargs="*", default=[], help="further Args fields as name=value (ints/floats/str)")
    a = ap.parse_args(argv)

    import torch

    import sac_pegrad

    if not torch.cuda.is_available():
        raise SystemExit("error: the sync census needs a CUDA GPU")
    extra = {}
    for kv in a.extra:
        k, v = kv.split("=", 1)
        for cast in (int, float):
            try:
                v = cast(v)
                break
            except ValueError:
                pass
        extra[k] = v
    ls, n = a.learning_starts, a.steps
    args = sac_pegrad.Args(env=a.env, total_timesteps=ls + n, learning_starts=ls, compile=True, cudagraphs=True,
                           eval_every=0, checkpoint_every=0, log_every=10**9, print_every=10**9, run_dir=a.run_dir,
                           **extra)
    torch.cuda.set_sync_debug_mode("warn")
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        sac_pegrad.main(args)
    torch.cuda.set_sync_debug_mode(0)
    where = collections.Counter()
    for x in w:
        if "synchroniz" in str(x.message):
            where[f"{os.path.relpath(x.filename, ROOT) if x.filename.startswith(ROOT) else x.filename}:{x.lineno}"] += 1
    total = sum(where.values())
    print(f"synchronising calls: {total} in {ls + n} env steps ({n} of them learning), "
          f"{total / (ls + n):.2f} per env step")
    for k, v in where.most_common(15):
        print(f"  {v:7d}  {k}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
