#!/usr/bin/env python3
"""Eager against captured: the logged losses of a short sac_pegrad.py run, eager and then with
``--compile --cudagraphs`` (``--compile`` alone on a CPU), from the same seed, with inductor's
``fallback_random`` so both draw the same random numbers (tests/test_sac_compile.py does the
same on a CPU). Every logged loss must agree within rtol 1e-3 / atol 1e-5 (inductor fuses and
reorders float32 arithmetic; the runs drift apart only in the last bits).

    python scripts/gpu/sac_parity.py --device cuda --out runs/gpu_sac_speed/parity
    python scripts/gpu/sac_parity.py --device cpu --updates 12      # compile only (no graphs on a CPU)

Prints one row per loss (max relative difference) and a last line ``parity: MATCH`` or
``parity: MISMATCH``; exits 0 either way once both runs finished (the verdict is the result),
1 if a run failed. The defaults are the paper's networks (SimBa, hidden 256, batch 256) on a
cheap env, so the captured graph is the one dog-run uses, apart from the observation width.
"""

from __future__ import annotations

import argparse
import os
import sys

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
sys.path.insert(0, ROOT)

TAGS = ("losses/qf1_loss", "losses/qfe1_loss", "losses/actor_loss", "losses/actor_loss_energy", "losses/alpha",
        "pegrad/cos_gr_ge")


def scalars(run_dir: str) -> dict:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    ea = EventAccumulator(run_dir, size_guidance={"scalars": 0})
    ea.Reload()
    return {t: [(e.step, e.value) for e in ea.Scalars(t)] for t in ea.Tags()["scalars"]}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", choices=("cuda", "cpu"), default="cuda")
    ap.add_argument("--env", default="cartpole-balance")
    ap.add_argument("--arch", default="simba")
    ap.add_argument("--hidden-dim", type=int, default=256)
    ap.add_argument("--batch-size", type=int, default=256)
    ap.add_argument("--learning-starts", type=int, default=1000)
    ap.add_argument("--updates", type=int, default=60, help="env steps (one update each) after learning starts")
    ap.add_argument("--log-every", type=int, default=5)
    ap.add_argument("--rtol", type=float, default=1e-3)
    ap.add_argument("--atol", type=float, default=1e-5)
    ap.add_argument("--out", default="runs/gpu_sac_parity")
    a = ap.parse_args(argv)

    import torch
    import torch._inductor.config as ic

    import sac_pegrad

    cuda = a.device == "cuda"
    if cuda and not torch.cuda.is_available():
        raise SystemExit("error: --device cuda and torch sees no GPU")
    cfg = dict(env=a.env, arch=a.arch, hidden_dim=a.hidden_dim, batch_size=a.batch_size,
               learning_starts=a.learning_starts, total_timesteps=a.learning_starts + a.updates,
               eval_every=0, eval_episodes=1, log_every=a.log_every, print_every=10**9, checkpoint_every=0,
               diag_every=0, cuda=cuda, seed=1)
    runs = {"eager": {}, "captured": {"compile": True, **({"cudagraphs": True} if cuda else {})}}
    out = {}
    for name, extra in runs.items():
        d = os.path.join(a.out, name)
        if os.path.isdir(d):
            import shutil

            shutil.rmtree(d)
        torch._dynamo.reset()
        old = ic.fallback_random
        ic.fallback_random = True
        try:
            sac_pegrad.main(sac_pegrad.Args(**cfg, **extra, run_dir=d))
        finally:
            ic.fallback_random = old
        out[name] = scalars(d)
    a_, b_ = out["eager"], out["captured"]
    ok = True
    mode = "--compile --cudagraphs" if cuda else "--compile"
    print(f"eager vs {mode} on {a.device}, {a.env}, {a.arch} hidden {a.hidden_dim} batch {a.batch_size}, "
          f"{a.updates} updates, losses every {a.log_every}; tolerance rtol {a.rtol:g} atol {a.atol:g}")
    for tag in TAGS:
        if tag not in a_ or tag not in b_:
            print(f"  {tag:<28} not logged")
            continue
        va, vb = np.array([v for _, v in a_[tag]]), np.array([v for _, v in b_[tag]])
        if len(va) != len(vb) or len(va) == 0:
            print(f"  {tag:<28} {len(va)} eager values, {len(vb)} captured: MISMATCH")
            ok = False
            continue
        rel = float(np.max(np.abs(vb - va) / np.maximum(np.abs(va), 1e-30)))
        good = bool(np.all(np.abs(vb - va) <= a.atol + a.rtol * np.abs(va)) and np.all(np.isfinite(vb)))
        ok &= good
        print(f"  {tag:<28} {len(va):3d} values  max rel diff {rel:9.2e}  {'ok' if good else 'MISMATCH'}")
    print(f"parity: {'MATCH' if ok else 'MISMATCH'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
