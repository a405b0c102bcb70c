"""Update-cost benchmark of the SAC family (figures, not a test).

    python scripts/bench_update.py                     # per-update ms, dog dims, MLP and SimBa
    python scripts/bench_update.py --sps --sps-env cheetah-run --sps-arch mlp

Part 1, ms per update (median of --repeats timings of --iters updates each, the
methods interleaved so machine noise hits all alike), observation 223 / action
38 (dog) by default:
* critic: one update of the 4-member critic ensemble (task twin + energy twin);
* actor, lambda: scalarised loss, one backward (``sac_lambda.actor_gradient``);
* actor, PCGrad+ / PEGrad: both gradients + projection + Adam step;
* ways to get the two actor gradients of one forward pass, all exact:
  ``two-backward`` (two ``autograd.grad`` through actor and critics,
  ``retain_graph``), ``batched`` (one ``autograd.grad`` of the stacked losses
  with ``is_grads_batched``), ``split`` (one critic backward on two detached
  action copies + two sequential actor VJPs), ``split+batched-vjp`` (the same,
  the two actor VJPs as one batched backward; what the scripts use).

Part 1b (``--modes``), the scripts' own steps as the loop runs them
(as each script's ``main`` builds and wraps them: buffer sampling, critic TD step, actor step
with Adam, alpha), ms per env step (one critic + one actor step), per script and mode:
``eager``, ``compile`` (``torch.compile``, inductor) and ``cudagraphs`` (compile +
CUDA-graph capture; CUDA only). ``--device cuda`` runs it all on the GPU, with
``torch.cuda.synchronize()`` around every timed region (else only the kernel
launches would be timed). The cudagraphs mode has not been run on a GPU yet.

Part 1c (``--table``), the CPU speed table: ``sac_lambda.py --lam 0`` and ``sac_pegrad.py``
(default flags) at ``--table-hidden`` widths (default 64, 256) and ``--table-threads`` torch
threads (default 1, 2), eager and ``--compile``, the scripts' own steps (one critic + one actor
step per env step, as the loop averages them) on the ``--obs-dim``/``--act-dim`` shapes: ms per
env step (process CPU time, which a shared machine's load disturbs less, and wall time; median of
``--repeats`` rounds, each mode timed right after its build: dynamo's cache is global),
updates/s, the compile time (first calls minus steady state), the update's FLOPs
(``FlopCounterMode``), the GFLOP/s it achieves, and the GFLOP/s this machine's matmuls reach at
exactly the update's matmul shapes (every mm/bmm/baddbmm/addmm of one step, recorded and
replayed alone, in the same run): the update's fraction of the compute bound.

Part 2 (``--sps``): full training-loop steps/s of the three scripts side by
side on one env (TensorBoard ``charts/SPS`` at the end of each run; the
warm-up steps are identical for all three), in alternating rounds, and the
ratios to ``sac_lambda.py``.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time

import numpy as np
import torch

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
import sac_common  # noqa: E402
import sac_lambda  # noqa: E402
import sac_pcgrad  # noqa: E402
import sac_optim  # noqa: E402
import sac_pegrad  # noqa: E402


DEVICE = torch.device("cpu")


def sync() -> None:
    if DEVICE.type == "cuda":
        torch.cuda.synchronize()


def timeit(fn, iters: int) -> float:
    sync()
    t0 = time.perf_counter()
    for _ in range(iters):
        fn()
    sync()
    return (time.perf_counter() - t0) / iters * 1e3


def script_updates(mod, args, L, rb, stats):
    """``critic()`` (sample a batch, then the critic update and the target networks' Polyak step)
    and ``actor()`` (the actor update, no diagnostics), wrapped as the script's ``main`` wraps them for ``--compile`` (``sac_common.compile_steps``: guards checked on the
    first calls, then off; the caller ends with ``sac_common.end_compiled()``)
    and ``--cudagraphs``."""
    import sac_common

    data = rb.batch

    def critic_update():  # the scripts' critic step at target_network_frequency 1 (their default)
        out = mod.update_critics(L, data, stats)
        with torch.no_grad():
            torch._foreach_lerp_(L.target_params, L.q_params, args.tau)
        return out

    actor_update = ((lambda: mod.update_actor(L, data, stats)) if mod is sac_lambda  # noqa: E731
                    else (lambda: mod.update_actor(L, data, stats, diagnose=False)))
    if args.compile:
        _, (critic_update, actor_update) = sac_common.compile_steps((critic_update, actor_update), 2)
    if args.cudagraphs:
        critic_update, actor_update = (sac_common.CudaGraphStep(f) for f in (critic_update, actor_update))

    def critic():
        rb.sample(args.batch_size)
        return critic_update()

    return critic, actor_update


def step_benchmarks(arch: str, obs_dim: int, act_dim: int, batch: int, hidden: int, iters: int, repeats: int,
                    modes) -> dict:
    """ms per env step (critic step + actor step, as the scripts' ``main`` wraps them) per script and mode."""
    out = {}
    for name, mod, extra in (("lambda", sac_lambda, {"lam": 0.01}), ("PCGrad+", sac_pcgrad, {}),
                             ("PEGrad", sac_pegrad, {"diag_every": 0})):
        for mode in modes:
            sac_common.end_compiled()  # the previous mode's steps turned the guards off
            torch._dynamo.reset()
            one = _learner_steps(mod, extra, arch, hidden, obs_dim, act_dim, batch, mode)
            for _ in range(5):  # warm-up: compiles, captures
                one()
            out[(name, mode)] = float(np.median([timeit(one, iters) for _ in range(repeats)]))
    return out


def _learner_steps(mod, extra, arch, hidden, obs_dim, act_dim, batch, mode):
    """One env step's updates of the script (a critic step, an actor step, as its ``main`` wraps
    them for ``mode``: eager, compile or cudagraphs) on a filled buffer of random rows."""
    import sac_common

    torch.manual_seed(0)
    args = mod.Args(arch=arch, hidden_dim=hidden, batch_size=batch, compile=mode != "eager",
                    cudagraphs=mode == "cudagraphs", cuda=DEVICE.type == "cuda", **extra)
    L = mod.Learner(args, obs_dim, act_dim, DEVICE)
    L.energy_scale.fill_(1.0)
    rb = sac_common.ReplayBuffer(10_000, obs_dim, act_dim, DEVICE, batch)
    rb.data.normal_()
    rb.data[:, -1] = 0.0  # not terminal
    rb.size, rb.pos = 10_000, 0
    rb.size_t.fill_(10_000.0)
    norm = sac_common.ObsNormalizer(obs_dim, device=DEVICE)
    critic, actor = script_updates(mod, args, L, rb, norm.torch_stats())

    def one():
        critic()
        actor()

    return one


def _strided_like(shape, stride) -> torch.Tensor:
    """Random values with these shape and strides (stride 0 too, as broadcast gradients have)."""
    n = 1 + sum((d - 1) * st for d, st in zip(shape, stride)) if all(shape) else 0
    return torch.randn(max(n, 1)).as_strided(shape, stride)


def _matmul_bound(fn) -> tuple[float, float]:
    """(FLOPs, seconds at this machine's own matmul speed) of the matmuls one call of ``fn`` runs:
    every aten mm/bmm/baddbmm/addmm is recorded with its shapes and strides, then replayed alone."""
    from torch.utils._python_dispatch import TorchDispatchMode
    from torch.utils.flop_counter import FlopCounterMode

    ops = {torch.ops.aten.mm.default, torch.ops.aten.bmm.default, torch.ops.aten.baddbmm.default,
           torch.ops.aten.addmm.default}
    seen = []

    class Record(TorchDispatchMode):
        def __torch_dispatch__(self, func, types, args=(), kwargs=None):
            if func in ops:
                seen.append((func, [(a.shape, a.stride()) if isinstance(a, torch.Tensor) else a for a in args]))
            return func(*args, **(kwargs or {}))

    fc = FlopCounterMode(display=False)
    with fc, Record():
        fn()
    flops = fc.get_total_flops()
    replay = []
    for func, spec in seen:
        args = [_strided_like(*x) if isinstance(x, tuple) and len(x) == 2 and isinstance(x[0], torch.Size) else x
                for x in spec]
        replay.append((func, args))

    def all_mm():
        for func, args in replay:
            func(*args)

    all_mm()
    best = min(timeit(all_mm, 5) for _ in range(3)) / 1e3
    return float(flops), best


def cpu_table(obs_dim: int, act_dim: int, batch: int, hiddens, threads, iters: int, repeats: int) -> None:
    """Part 1c: the CPU speed table (see the module docstring)."""
    scripts = (("lambda --lam 0", sac_lambda, {"lam": 0.0}), ("pegrad (default)", sac_pegrad, {"diag_every": 0}))
    print(f"\n[cpu table] obs {obs_dim}, act {act_dim}, batch {batch}, --arch mlp; one critic + one actor step "
          f"per env step; median of {repeats} rounds x {iters} steps, each timed right after its build")
    print(f"  {'script':<17}{'hidden':>6}{'thr':>4}{'mode':>9}{'cpu ms':>8}{'wall ms':>8}{'upd/s':>7}{'x eager':>8}"
          f"{'compile s':>10}{'GFLOP':>7}{'GF/s':>6}{'bound':>6}{'of bound':>9}")
    for hidden in hiddens:
        for nt in threads:
            torch.set_num_threads(nt)
            fns, ctime = {}, {}
            modes = ("eager", "compile")
            for name, mod, extra in scripts:
                for mode in modes:
                    sac_common.end_compiled()  # the previous mode's steps turned the guards off
                    torch._dynamo.reset()
                    fn = _learner_steps(mod, extra, "mlp", hidden, obs_dim, act_dim, batch, mode)
                    t0 = time.perf_counter()
                    fn()
                    first = time.perf_counter() - t0
                    for _ in range(5):  # the second graph (diagnostic steps are off) and warm caches
                        fn()
                    steady = timeit(fn, iters) / 1e3
                    ctime[(name, mode)] = first - steady
                    # dynamo's cache is global: recompile-free reuse needs each compiled fn kept alive,
                    # and a reset() would drop the others, so time each right after its build
                    cpu, wall = [], []
                    for _ in range(repeats):
                        c0, w0 = time.process_time(), time.perf_counter()
                        for _ in range(iters):
                            fn()
                        cpu.append((time.process_time() - c0) / iters * 1e3)
                        wall.append((time.perf_counter() - w0) / iters * 1e3)
                    fns[(name, mode)] = (float(np.median(cpu)), float(np.median(wall)))
                    if mode == "eager":
                        flops, t_mm = _matmul_bound(fn)
                        ctime[(name, "flops")], ctime[(name, "bound")] = flops, flops / t_mm / 1e9
            for name, _, _ in scripts:
                e_cpu = fns[(name, "eager")][0]
                flops, bound = ctime[(name, "flops")], ctime[(name, "bound")]
                for mode in modes:
                    c, w = fns[(name, mode)]
                    gfs = flops / (c / 1e3) / 1e9
                    comp = f"{ctime[(name, mode)]:10.1f}" if mode != "eager" else f"{'-':>10}"
                    print(f"  {name:<17}{hidden:>6}{nt:>4}{mode:>9}{c:8.2f}{w:8.2f}{1e3 / c:7.0f}{e_cpu / c:8.2f}"
                          f"{comp}{flops / 1e9:7.3f}{gfs:6.1f}{bound:6.1f}{gfs / bound:8.0%}")


def update_benchmarks(arch: str, obs_dim: int, act_dim: int, batch: int, hidden: int, iters: int, repeats: int):
    torch.manual_seed(0)
    args = sac_pegrad.Args(arch=arch, hidden_dim=hidden)
    actor = sac_pegrad.Actor(obs_dim, act_dim, args)
    qf = sac_pegrad.Critics(obs_dim, act_dim, args)
    qf_t = sac_pegrad.Critics(obs_dim, act_dim, args)
    params = list(actor.parameters())
    a_opt = torch.optim.Adam(params, lr=3e-4)
    q_opt = torch.optim.Adam(qf.parameters(), lr=1e-3)
    obs, nxt = torch.randn(batch, obs_dim), torch.randn(batch, obs_dim)
    act, rew, en, term = torch.rand(batch, act_dim) * 2 - 1, torch.rand(batch), torch.rand(batch), torch.zeros(batch)
    alpha, scale, lam = 0.2, 1.0, 0.01

    def critic():
        with torch.no_grad():
            a2, lp2 = actor.sample(nxt)
            qt = qf_t(nxt, a2)
            tr = rew + 0.99 * (1 - term) * (torch.min(qt[0], qt[1]) - alpha * lp2)
            te = en + 0.99 * (1 - term) * torch.max(qt[2], qt[3])
            tg = torch.stack([tr, tr, te, te])
        q_opt.zero_grad(set_to_none=True)
        ((qf(obs, act) - tg) ** 2).mean(1).sum().backward()
        q_opt.step()

    def step_with(flat):
        sac_optim.assign_flat_grad(params, flat)
        a_opt.step()

    def actor_lambda():
        g, *_ = sac_lambda.actor_gradient(actor, qf, obs, alpha, scale, lam, params)
        step_with(g)

    def actor_pcgrad():
        g_r, g_e, *_ = sac_pcgrad.actor_gradients(actor, qf, obs, alpha, scale, params)
        step_with(sac_pcgrad.pcgrad_project(g_r, g_e)[0])

    def actor_pegrad():
        g_r, g_e, *_ = sac_pegrad.actor_gradients(actor, qf, obs, alpha, scale, params)
        step_with(sac_pegrad.pegrad_project(g_r, g_e)[0])

    g_r0, g_e0, *_ = sac_pegrad.actor_gradients(actor, qf, obs, alpha, scale, params)

    def projection():
        sac_pegrad.pegrad_project(g_r0, g_e0)

    def losses():
        a, logp = actor.sample(obs)
        q = qf(obs, a)
        return (alpha * logp - torch.min(q[0], q[1])).mean(), (alpha * logp + scale * torch.max(q[2], q[3])).mean()

    def two_backward():
        l_r, l_e = losses()
        g_r = torch.autograd.grad(l_r, params, retain_graph=True)
        g_e = torch.autograd.grad(l_e, params)
        return torch.cat([g.reshape(-1) for g in g_r]), torch.cat([g.reshape(-1) for g in g_e])

    def batched():
        l_r, l_e = losses()
        gs = torch.autograd.grad(torch.stack([l_r, l_e]), params, grad_outputs=torch.eye(2), is_grads_batched=True)
        flat = torch.cat([g.reshape(2, -1) for g in gs], 1)
        return flat[0], flat[1]

    def split_batched():
        return sac_pegrad.actor_gradients(actor, qf, obs, alpha, scale, params)[:2]

    def split():
        """split_batched, but the two actor VJPs as two sequential backward passes."""
        a, logp = actor.sample(obs)
        a_r, a_e = a.detach().requires_grad_(True), a.detach().requires_grad_(True)
        q = qf(obs, torch.stack([a_r, a_r, a_e, a_e]))
        dq_r, dq_e = torch.autograd.grad(torch.min(q[0], q[1]).sum() + torch.max(q[2], q[3]).sum(), [a_r, a_e])
        b = obs.shape[0]
        d_logp = torch.full_like(logp, alpha / b)
        g_r = torch.autograd.grad([a, logp], params, grad_outputs=[-dq_r / b, d_logp], retain_graph=True)
        g_e = torch.autograd.grad([a, logp], params, grad_outputs=[scale * dq_e / b, d_logp])
        return torch.cat([g.reshape(-1) for g in g_r]), torch.cat([g.reshape(-1) for g in g_e])

    # exactness of the alternatives (same sampled action)
    ref = None
    exact = {}
    for name, fn in (("two-backward", two_backward), ("batched", batched), ("split", split),
                     ("split+batched-vjp", split_batched)):
        torch.manual_seed(1)
        try:
            g = fn()
        except Exception as e:  # noqa: BLE001 - report, do not crash the benchmark
            exact[name] = f"unavailable ({type(e).__name__})"
            continue
        if ref is None:
            ref = g
        err = max(float((a - b).abs().max() / b.abs().max().clamp_min(1e-30)) for a, b in zip(g, ref))
        exact[name] = f"max rel diff {err:.1e}"

    fns = {"critic update": critic, "actor: lambda": actor_lambda, "actor: PCGrad+": actor_pcgrad,
           "actor: PEGrad": actor_pegrad, "PEGrad projection only": projection}
    fns.update({f"grads: {k}": v for k, v in (("two-backward", two_backward), ("batched", batched),
                                               ("split", split), ("split+batched-vjp", split_batched))
                if not exact[k].startswith("unavail")})
    for fn in fns.values():
        fn()  # warm-up
    times = {k: [] for k in fns}
    for _ in range(repeats):
        for k, fn in fns.items():
            times[k].append(timeit(fn, iters))
    return {k: float(np.median(v)) for k, v in times.items()}, exact


def sps_benchmark(env: str, arch: str, hidden: int, steps: int, learning_starts: int, rounds: int):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    scripts = {"sac_lambda": (sac_lambda, {"lam": 0.01}), "sac_pcgrad": (sac_pcgrad, {}),
               "sac_pegrad": (sac_pegrad, {})}
    sps = {k: [] for k in scripts}
    for _ in range(rounds):
        for name, (mod, extra) in scripts.items():
            with tempfile.TemporaryDirectory() as d:
                args = mod.Args(env=env, arch=arch, hidden_dim=hidden, total_timesteps=learning_starts + steps,
                                learning_starts=learning_starts, eval_every=0, eval_episodes=1,
                                log_every=learning_starts + steps - 1, print_every=10**9, checkpoint_every=0,
                                run_dir=d, cuda=DEVICE.type == "cuda", **extra)
                mod.main(args)
                ea = EventAccumulator(d)
                ea.Reload()
                sps[name].append(ea.Scalars("charts/SPS")[-1].value)
    return sps


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--obs-dim", type=int, default=223)
    p.add_argument("--act-dim", type=int, default=38)
    p.add_argument("--batch-size", type=int, default=256)
    p.add_argument("--hidden-dim", type=int, default=256)
    p.add_argument("--archs", nargs="+", default=["mlp", "simba"])
    p.add_argument("--iters", type=int, default=10)
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    p.add_argument("--device", choices=["cpu", "cuda"], default="cpu")
    p.add_argument("--modes", nargs="*", default=[], choices=["eager", "compile", "cudagraphs"],
                   help="also time the scripts' own steps in these modes (part 1b)")
    p.add_argument("--table", action="store_true", help="the CPU speed table (part 1c) only")
    p.add_argument("--table-hidden", type=int, nargs="+", default=[64, 256])
    p.add_argument("--table-threads", type=int, nargs="+", default=[1, 2])
    p.add_argument("--sps", action="store_true", help="also measure full training-loop SPS of the three scripts")
    p.add_argument("--sps-env", default="cheetah-run")
    p.add_argument("--sps-arch", default="mlp")
    p.add_argument("--sps-hidden-dim", type=int, default=256)
    p.add_argument("--sps-steps", type=int, default=1000, help="training steps after learning starts")
    p.add_argument("--sps-learning-starts", type=int, default=500)
    p.add_argument("--sps-rounds", type=int, default=3)
    a = p.parse_args()
    global DEVICE
    DEVICE = torch.device(a.device)
    if "cudagraphs" in a.modes and DEVICE.type != "cuda":
        raise SystemExit("error: --modes cudagraphs needs --device cuda")
    if a.threads:
        torch.set_num_threads(a.threads)
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, obs {a.obs_dim}, act {a.act_dim}, "
          f"batch {a.batch_size}, hidden {a.hidden_dim}")
    if a.table:
        cpu_table(a.obs_dim, a.act_dim, a.batch_size, a.table_hidden, a.table_threads, a.iters, a.repeats)
        return
    for arch in a.archs:
        with DEVICE:  # part 1 on the chosen device
            t, exact = update_benchmarks(arch, a.obs_dim, a.act_dim, a.batch_size, a.hidden_dim, a.iters, a.repeats)
        print(f"\n[{arch}] ms per update (median of {a.repeats} x {a.iters})")
        for k, v in t.items():
            print(f"  {k:<24}{v:9.2f}")
        print(f"  PEGrad / lambda actor update: {t['actor: PEGrad'] / t['actor: lambda']:.3f}x")
        per_step = {m: t["critic update"] + t[f"actor: {m}"] for m in ("lambda", "PCGrad+", "PEGrad")}
        print("  per env step (1 critic + 1 actor update on average): "
              + ", ".join(f"{m} {v:.2f} ms" for m, v in per_step.items())
              + f"; PEGrad/lambda throughput {per_step['lambda'] / per_step['PEGrad']:.3f}x")
        print("  exactness vs two-backward: " + "; ".join(f"{k}: {v}" for k, v in exact.items()))
        if a.modes:
            st = step_benchmarks(arch, a.obs_dim, a.act_dim, a.batch_size, a.hidden_dim, a.iters, a.repeats, a.modes)
            print(f"  the scripts' steps on {DEVICE} (critic + actor step, ms per env step, median of {a.repeats} x {a.iters}):")
            for (name, mode), v in st.items():
                print(f"    {name:<8} {mode:<11}{v:9.2f}   x{st[(name, a.modes[0])] / v:.2f} vs {a.modes[0]}")
    if a.sps:
        sps = sps_benchmark(a.sps_env, a.sps_arch, a.sps_hidden_dim, a.sps_steps, a.sps_learning_starts,
                            a.sps_rounds)
        print(f"\ntraining SPS on {a.sps_env} ({a.sps_arch}, hidden {a.sps_hidden_dim}, {a.sps_learning_starts} "
              f"warm-up + {a.sps_steps} learning steps, {a.sps_rounds} alternating rounds)")
        base = np.array(sps["sac_lambda"])
        for name, v in sps.items():
            v = np.array(v)
            print(f"  {name:<12} median SPS {np.median(v):8.1f}   ratio to sac_lambda {np.median(v / base):.3f}"
                  f"   rounds {', '.join(f'{x:.0f}' for x in v)}")


if __name__ == "__main__":
    main()
