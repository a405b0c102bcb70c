"""Go2 simulation throughput: raw mj_step of one model vs go2-saw policy steps/s, side by side.

    python scripts/bench_go2.py                 # N = 1, 16, 64, both backends
    python scripts/bench_go2.py --seconds 3 --num-envs 1 16 64 256
    python scripts/bench_go2.py --backend warp --device cuda --num-envs 64 256 1024 4096   # MuJoCo Warp

Raw rate: ``mujoco.mj_step`` on one MjData of the task's model (PD servos), standing still and
with the benchmark's random actions (contacts then need more solver iterations); a policy step
is 4 substeps, so the ideal policy rate of one core is raw / 4. Env rows: the
batched :class:`envs.go2.Go2VecEnv` (domain randomisation and noise on, random actions, auto
reset) with the ``rollout`` backend (threads = min(cores, N)) and the ``loop`` backend; and the
single gymnasium env (``go2.make("saw")``). With ``--backend warp`` the rows are the rollout
backend next to the MuJoCo Warp backend on ``--device`` (same task, actions as torch tensors on the
device, the GPU model variant; the first Warp call compiles or loads kernels and is not timed).
Numbers depend on the machine and its load.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import mujoco
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from envs import go2  # noqa: E402


ACTION_STD = 0.5


def raw_rate(seconds: float, action_std: float) -> float:
    """mj_step/s of one MjData; PD targets q_default + 0.25 a, a ~ N(0, action_std) new every 4 substeps."""
    m = go2.load_model()
    d = mujoco.MjData(m)
    lay = go2.sensor_layout(m)
    d.qpos[2], d.qpos[3] = 0.3, 1.0
    d.qpos[lay.qpos_adr] = go2.DEFAULT_DOF_POS
    rng = np.random.default_rng(0)
    ctrls = go2.to_actuator_order(go2.DEFAULT_DOF_POS + go2.ACTION_SCALE * rng.normal(0, action_std, (64, 12)))
    d.ctrl[:] = go2.to_actuator_order(go2.DEFAULT_DOF_POS)
    for _ in range(200):
        mujoco.mj_step(m, d)
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        for k in range(64):
            d.ctrl[:] = ctrls[k]
            mujoco.mj_step(m, d)
            mujoco.mj_step(m, d)
            mujoco.mj_step(m, d)
            mujoco.mj_step(m, d)
        n += 256
    return n / (time.perf_counter() - t0)


def vec_rate(n_envs: int, backend: str, seconds: float, threads=None, device=None) -> float:
    kw = {"device": device} if backend == "warp" else {"num_threads": threads}
    venv = go2.make_vec_env(num_envs=n_envs, seed=0, backend=backend, **kw)
    venv.reset()
    rng = np.random.default_rng(0)
    acts = rng.normal(0, ACTION_STD, (64, n_envs, 12))
    sync = lambda: None  # noqa: E731
    if backend == "warp":
        import torch
        acts = torch.as_tensor(acts, dtype=torch.float32, device=venv.device)
        if venv.device.type == "cuda":
            sync = torch.cuda.synchronize
    for k in range(5):
        venv.step(acts[k])
    sync()
    steps, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        venv.step(acts[steps % 64])
        steps += 1
        if steps % 16 == 0:
            sync()
    sync()
    rate = steps * n_envs / (time.perf_counter() - t0)
    venv.close()
    return rate


def single_rate(seconds: float) -> float:
    env = go2.make("saw", seed=0)
    env.reset()
    rng = np.random.default_rng(0)
    steps, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        _, _, te, tr, _ = env.step(rng.normal(0, ACTION_STD, 12))
        if te or tr:
            env.reset()
        steps += 1
    return steps / (time.perf_counter() - t0)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seconds", type=float, default=2.0, help="time per measurement")
    ap.add_argument("--num-envs", type=int, nargs="+", default=[1, 16, 64])
    ap.add_argument("--backend", choices=("c", "warp"), default="c",
                    help="c: rollout and loop backends (default); warp: rollout next to MuJoCo Warp")
    ap.add_argument("--device", default=None, help="Warp device (cuda or cpu; default cuda if available)")
    ap.add_argument("--no-raw", action="store_true", help="skip the raw mj_step and single-env rows")
    args = ap.parse_args(argv)
    print(f"mujoco {mujoco.__version__}, {os.cpu_count()} CPU cores visible, load average "
          f"{' '.join(f'{x:.1f}' for x in os.getloadavg())}")
    raw = float("nan")
    if not args.no_raw:
        raw0 = raw_rate(args.seconds, 0.0)
        raw = raw_rate(args.seconds, ACTION_STD)
        print(f"raw mj_step, 1 MjData, standing still:  {raw0:8.0f} substeps/s = {raw0 / 4:6.0f} policy steps/s ideal")
        print(f"raw mj_step, 1 MjData, actions N(0,{ACTION_STD}): {raw:8.0f} substeps/s = {raw / 4:6.0f} policy steps/s ideal"
              f"  (the env rows below use these actions)")
        s = single_rate(args.seconds)
        print(f"single env go2.make('saw'):           {s:10.0f} policy steps/s  ({s / (raw / 4):.2f} of ideal)")
    if args.backend == "warp":
        from envs import go2_warp
        dev = args.device or go2_warp.default_device()
        label = "GPU" if dev.startswith("cuda") else "CPU"
        print(f"MuJoCo Warp device {dev} ({label}); kernel cache {go2_warp.kernel_cache_dir()}")
        vec_rate(1, "warp", 0.0, device=dev)  # compile / load the kernels (untimed)
        print(f"{'N':>5} | {'rollout (threads)':>22} | {'warp ' + label:>14} | ideal 1-core")
        for n in args.num_envs:
            nth = min(os.cpu_count() or 1, n)
            r = vec_rate(n, "rollout", args.seconds)
            wr = vec_rate(n, "warp", args.seconds, device=dev)
            print(f"{n:5d} | {r:14.0f} ({nth:2d} thr) | {wr:14.0f} | {raw / 4:8.0f}   policy steps/s", flush=True)
        return
    print(f"{'N':>5} | {'rollout (threads)':>22} | {'loop':>14} | ideal 1-core")
    for n in args.num_envs:
        nth = min(os.cpu_count() or 1, n)
        r = vec_rate(n, "rollout", args.seconds)
        lp = vec_rate(n, "loop", args.seconds)
        print(f"{n:5d} | {r:14.0f} ({nth:2d} thr) | {lp:14.0f} | {raw / 4:8.0f}   policy steps/s")


if __name__ == "__main__":
    main()
