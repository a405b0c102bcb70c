"""The timing loop the env benchmarks share (scripts/bench_envs.py, scripts/bench_h1.py)."""

from __future__ import annotations

import time

import numpy as np


def run_wrapped(env_id: str, actions: np.ndarray, seed: int = 0) -> float:
    """Steps/s of ``envs.make_env(env_id)`` replaying ``actions`` (resets included)."""
    import envs

    env = envs.make_env(env_id, seed=seed)
    env.reset()
    t0 = time.perf_counter()
    for a in actions:
        _, _, term, trunc, _ = env.step(a)
        if term or trunc:
            env.reset()
    return len(actions) / (time.perf_counter() - t0)
