"""Env steps/s: raw dm_control vs the wrapped env (same task, same random actions), side by side.

    python scripts/bench_envs.py                       # dog-run, quadruped-walk, the H1 tasks, go2-saw
    python scripts/bench_envs.py --envs cheetah-run --steps 3000 --rounds 5

Raw and wrapped runs alternate in rounds so machine noise hits both alike; the
ratio is the median over rounds of wrapped/raw. "Raw" is dm_control's own
``Environment.step`` for suite tasks and bare MuJoCo (10 ``mj_step`` per
control step, random torques) for the H1 tasks; go2-saw has no raw column
(``scripts/bench_go2.py`` compares it with ``mj_step`` and batches it).
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import envs  # noqa: E402
from bench_timing import run_wrapped  # noqa: E402,F401  (the one timing loop of the wrapped envs)


def run_raw(domain: str, task: str, actions: np.ndarray) -> float:
    from dm_control import suite

    env = suite.load(domain, task, task_kwargs={"random": 0})
    spec = env.action_spec()
    ctrls = spec.minimum + (actions + 1.0) / 2.0 * (spec.maximum - spec.minimum)
    env.reset()
    t0 = time.perf_counter()
    for a in ctrls:
        ts = env.step(a)
        if ts.last():
            env.reset()
    return len(ctrls) / (time.perf_counter() - t0)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--envs", nargs="+", default=["dog-run", "quadruped-walk", "h1-stand", "h1-walk", "h1-run",
                                                  "h1-sit_simple", "go2-saw"])
    p.add_argument("--steps", type=int, default=2000, help="env steps per measurement")
    p.add_argument("--rounds", type=int, default=3, help="alternating raw/wrapped rounds")
    a = p.parse_args()
    print(f"{'env':<18}{'raw steps/s':>14}{'wrapped steps/s':>18}{'ratio':>8}")
    for env_id in a.envs:
        probe = envs.make_env(env_id)
        acts = np.random.default_rng(0).uniform(-1, 1, (a.steps,) + probe.action_space.shape).astype(np.float32)
        if env_id in envs.DMC_ENVS:
            raw_fn = lambda: run_raw(*env_id.split("-", 1), acts)  # noqa: E731
        elif env_id.startswith("h1-"):
            from bench_h1 import bench_raw

            raw_fn = lambda: bench_raw(env_id.split("-", 1)[1], a.steps)  # noqa: E731
        else:
            raw_fn = None
        raws, wraps = [], []
        for _ in range(a.rounds):
            if raw_fn is not None:
                raws.append(raw_fn())
            wraps.append(run_wrapped(env_id, acts))
        w = float(np.median(wraps))
        if raw_fn is not None:
            r = float(np.median(raws))
            ratio = float(np.median(np.array(wraps) / np.array(raws)))
            print(f"{env_id:<18}{r:>14.0f}{w:>18.0f}{ratio:>8.3f}")
        else:
            print(f"{env_id:<18}{'-':>14}{w:>18.0f}{'-':>8}")


if __name__ == "__main__":
    main()
