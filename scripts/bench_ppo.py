"""Training steps/s of ppo_pegrad_go2.py: pegrad vs penalty side by side, vs the raw simulator.

    python scripts/bench_ppo.py                       # 512 envs x 24 steps, 3 iterations per method
    python scripts/bench_ppo.py --num-envs 1024 --iterations 4 --rounds 2
    python scripts/bench_ppo.py --env-backend warp --device cuda --num-envs 4096 --iterations 5   # MuJoCo Warp

Runs, in one process and on the same machine state: the raw batched simulator
(Go2VecEnv.step with random actions, no policy), then `pegrad` and `penalty` training runs with
identical settings (full-size networks, the script's defaults apart from the sizes given here),
alternating methods for ``--rounds`` rounds so that a change in machine load hits both. Each
training run's SPS is the script's own charts/SPS (env steps / training wall time, evaluation
excluded) of its last iteration; the first iteration of each run is warm-up. Prints a table
and the ratios. Numbers depend on the machine's load: say so when you report them.
``--env-backend warp --device DEV`` runs the simulator and the networks on DEV (MuJoCo Warp; the
whole rollout stays on the device); the table is labelled CPU or GPU accordingly.
"""

from __future__ import annotations

import argparse
import glob
import os
import sys
import tempfile
import time

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)


def raw_sim_sps(num_envs: int, steps: int, threads, backend: str = "rollout", device=None) -> float:
    from envs.go2 import make_vec_env
    kw = {"device": device} if backend == "warp" else {"num_threads": threads}
    venv = make_vec_env(num_envs=num_envs, seed=0, backend=backend, **kw)
    venv.reset()
    rng = np.random.default_rng(0)
    acts = rng.normal(size=(8, num_envs, 12))
    sync = lambda: None  # noqa: E731
    if backend == "warp":
        import torch
        acts = torch.as_tensor(acts, dtype=torch.float32, device=venv.device)
        if venv.device.type == "cuda":
            sync = torch.cuda.synchronize
    venv.step(acts[0])
    sync()
    t = time.perf_counter()
    for k in range(steps):
        venv.step(acts[k % 8])
    sync()
    return steps * num_envs / (time.perf_counter() - t)


def train_sps(method: str, a) -> float:
    import ppo_pegrad_go2 as P
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
    d = tempfile.mkdtemp(prefix=f"bench_{method}_")
    batch = a.num_envs * a.num_steps
    argv = ["--method", method, "--num-envs", str(a.num_envs), "--num-steps", str(a.num_steps),
            "--total-timesteps", str(batch * a.iterations), "--run-dir", d, "--eval-every", "0",
            "--checkpoint-every", str(10 ** 12)]
    argv += ["--env-backend", a.env_backend] + (["--device", a.device] if a.device else ["--no-cuda"])
    if a.env_threads:
        argv += ["--env-threads", str(a.env_threads)]
    argv += ["--num-threads", str(a.torch_threads)]
    P.main(P.parse_args(argv))
    ea = EventAccumulator(glob.glob(os.path.join(d, "events.*"))[0])
    ea.Reload()
    sps = [e.value for e in ea.Scalars("charts/SPS")]
    steps = [e.step for e in ea.Scalars("charts/SPS")]
    # SPS of iterations 2..n only: (steps_n - steps_1) / (time_n - time_1) from the cumulative SPS
    t = [s / v for s, v in zip(steps, sps)]
    rate = (steps[-1] - steps[0]) / (t[-1] - t[0]) if len(steps) > 1 else sps[-1]
    roll = float(np.mean([e.value for e in ea.Scalars("charts/rollout_seconds")][1:] or [np.nan]))
    upd = float(np.mean([e.value for e in ea.Scalars("charts/update_seconds")][1:] or [np.nan]))
    return rate, roll, upd


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--num-envs", type=int, default=512)
    p.add_argument("--num-steps", type=int, default=24)
    p.add_argument("--iterations", type=int, default=3)
    p.add_argument("--rounds", type=int, default=2)
    p.add_argument("--raw-steps", type=int, default=200)
    p.add_argument("--env-threads", type=int, default=None, help="simulator threads (default: the env's)")
    p.add_argument("--torch-threads", type=int, default=1,
                   help="torch threads of the training runs (1: best on a shared, oversubscribed machine)")
    p.add_argument("--env-backend", default="rollout", choices=("rollout", "loop", "warp"))
    p.add_argument("--device", default=None, help="networks + warp simulator device (default: CPU networks)")
    a = p.parse_args()
    import torch
    if a.env_backend == "warp" and a.device is None:
        from envs.go2_warp import default_device
        a.device = default_device()
    label = "GPU" if (a.device or "cpu").startswith("cuda") else "CPU"
    print(f"machine: {os.cpu_count()} CPUs, torch threads {a.torch_threads}, "
          f"load average {os.getloadavg()[0]:.2f} (shared machine: other jobs change the numbers)")
    print(f"simulator backend {a.env_backend}, device {a.device or 'cpu'} ({label})")
    res = {"raw": [], "pegrad": [], "penalty": []}
    phases = {"pegrad": [], "penalty": []}
    for r in range(a.rounds):
        res["raw"].append(raw_sim_sps(a.num_envs, a.raw_steps, a.env_threads, a.env_backend, a.device))
        order = ("pegrad", "penalty") if r % 2 == 0 else ("penalty", "pegrad")
        for m in order:
            rate, roll, upd = train_sps(m, a)
            res[m].append(rate)
            phases[m].append((roll, upd))
        print(f"round {r + 1}: raw {res['raw'][-1]:.0f}  pegrad {res['pegrad'][-1]:.0f}  penalty {res['penalty'][-1]:.0f}",
              flush=True)
    med = {k: float(np.median(v)) for k, v in res.items()}
    print(f"\n[{label}, {a.env_backend} backend] {a.num_envs} envs x {a.num_steps} steps, {a.iterations} iterations per run, "
          f"{a.rounds} rounds (median)")
    print(f"{'what':<28} | {'steps/s':>9} | {'vs raw sim':>10}")
    print("-" * 54)
    for k, name in (("raw", "raw simulator (random a)"), ("penalty", "train: penalty"), ("pegrad", "train: pegrad")):
        print(f"{name:<28} | {med[k]:>9.0f} | {med[k] / med['raw']:>10.3f}")
    print(f"\npegrad / penalty = {med['pegrad'] / med['penalty']:.3f}  (target >= 0.95)")
    print("per iteration (median over rounds): " + ", ".join(
        f"{m} rollout {np.median([p[0] for p in phases[m]]):.2f} s, update {np.median([p[1] for p in phases[m]]):.2f} s"
        for m in ("penalty", "pegrad")))


if __name__ == "__main__":
    main()
