"""Speed and sanity anchors of the H1 tasks (envs/h1.py).

    python scripts/bench_h1.py                       # all four tasks
    python scripts/bench_h1.py --steps 5000 --episodes 10 --tasks walk run

Prints, per task: env steps/s under uniform random actions (auto-reset
included, as in training) next to bare MuJoCo on the same model in the same
run (the machine's load moves both), and the mean return (+- std), length and energy
per step of a uniform-random policy and of a zero-torque policy, for the
default reward (no small_control) and HumanoidBench's (``reward_hb``).
``bench_env(env_id, steps)`` and ``bench_raw(task, steps)`` are importable (scripts/bench_envs.py uses ``bench_raw``).
"""

from __future__ import annotations

import argparse
import os
import sys
import time

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import numpy as np  # noqa: E402

import envs  # noqa: E402

TASKS = ("stand", "walk", "run", "sit_simple")


def bench_env(env_id: str, steps: int = 5000, seed: int = 0) -> float:
    """Env steps per second of ``envs.make_env(env_id)`` under random actions (resets included)."""
    from bench_timing import run_wrapped

    rng = np.random.default_rng(seed)
    actions = rng.uniform(-1, 1, (steps,) + envs.make_env(env_id).action_space.shape).astype(np.float32)
    return run_wrapped(env_id, actions, seed=seed)


def bench_raw(task: str, steps: int = 5000, seed: int = 0) -> float:
    """Control steps per second of bare MuJoCo on the same model (10 mj_step, random torques, no resets)."""
    import mujoco

    from envs import h1

    m = mujoco.MjModel.from_xml_path(str(h1.ASSETS / h1._MODEL_FILES[task]))
    d = mujoco.MjData(m)
    mujoco.mj_resetDataKeyframe(m, d, 0)
    rng = np.random.default_rng(seed)
    ctrls = rng.uniform(-1, 1, (steps, m.nu)) * m.actuator_ctrlrange[:, 1]
    t0 = time.perf_counter()
    for c in ctrls:
        d.ctrl[:] = c
        for _ in range(h1.FRAME_SKIP):
            mujoco.mj_step(m, d)
        if d.qpos[2] < h1.TERMINATION_HEIGHT[task]:
            mujoco.mj_resetDataKeyframe(m, d, 0)
    return steps / (time.perf_counter() - t0)


def policy_returns(env_id: str, policy: str, episodes: int, seed: int = 0) -> dict:
    """Mean/std of the return (default reward and HumanoidBench's), length and energy per step."""
    env = envs.make_env(env_id, seed=seed)
    env.action_space.seed(seed)
    rets, hb, lens, eps = [], [], [], []
    for _ in range(episodes):
        env.reset()
        r_hb, done = 0.0, False
        while not done:
            a = env.action_space.sample() if policy == "random" else np.zeros(env.action_space.shape, np.float32)
            _, _, terminated, truncated, info = env.step(a)
            r_hb += info["reward_hb"]
            done = terminated or truncated
        ep = info["episode"]
        rets.append(ep["r"]); hb.append(r_hb); lens.append(ep["l"]); eps.append(ep["e_mean"])
    return {"return": (float(np.mean(rets)), float(np.std(rets))), "return_hb": (float(np.mean(hb)), float(np.std(hb))),
            "length": float(np.mean(lens)), "energy_per_step": float(np.mean(eps))}


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--tasks", nargs="+", default=list(TASKS), choices=TASKS)
    p.add_argument("--steps", type=int, default=5000, help="env steps timed per task")
    p.add_argument("--episodes", type=int, default=10, help="episodes per policy for the returns")
    p.add_argument("--seed", type=int, default=0)
    a = p.parse_args()
    print(f"# {a.steps} timed steps per task, {a.episodes} episodes per policy, seed {a.seed}, "
          f"load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} CPUs")
    print("| env | steps/s (random actions) | bare MuJoCo steps/s | policy | return (no small_control) | return (HumanoidBench, with small_control) | length | energy/step (sum abs torque, N m) |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- |")
    for task in a.tasks:
        env_id = f"h1-{task}"
        sps = bench_env(env_id, a.steps, a.seed)
        raw = bench_raw(task, a.steps, a.seed)
        for pol in ("random", "zero"):
            s = policy_returns(env_id, pol, a.episodes, a.seed)
            print(f"| {env_id} | {sps:.0f} | {raw:.0f} | {pol} | {s['return'][0]:.2f} ± {s['return'][1]:.2f} | "
                  f"{s['return_hb'][0]:.2f} ± {s['return_hb'][1]:.2f} | {s['length']:.1f} | {s['energy_per_step']:.1f} |",
                  flush=True)


if __name__ == "__main__":
    main()
