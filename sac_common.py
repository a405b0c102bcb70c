"""What the three SAC scripts share that is not their algorithm (CleanRL keeps the like in
``cleanrl_utils`` and in Gymnasium's wrappers): the running observation normaliser (on the
device), the replay buffer (one device tensor, a device-side size, a static sampled batch), the
checkpoint -> policy loader, the deterministic evaluation (episodes in lockstep; with the energy
critic's bias against the Monte-Carlo energy), the CUDA-graph wrapper of ``--cudagraphs``, the
log-interval scalars, the flag checks, and the checkpoint contents (what ``last.pt`` holds, the
evaluation and checkpoint schedule, the restore). The networks, the learner state, the updates,
the projection and the loop are each script's own; the Adam step they share is in sac_optim.py.
"""

from __future__ import annotations

import dataclasses
import os

import numpy as np
import torch

import run_harness


class ObsNormalizer:
    """Running mean/variance (parallel Welford, count starts at 1e-4); ``(x - mean) / sqrt(var + 1e-8)``.

    The statistics live on ``device`` (float64); :meth:`torch_stats` returns float32 ``(mean,
    1/std)`` tensors that every update rewrites in place (the same tensors all run long, so a
    captured step reads the current values). On a GPU the update is tensor ops, no host round
    trip. On a CPU it is numpy on views of the same tensors, the same arithmetic in the same
    order: 25 us an update instead of the 115 us that a dozen torch dispatches on a 17-element
    vector cost (one thread, timed alone; ``tests/test_sac_compile.py`` checks that both paths
    agree bit for bit). The count is a host float (it only grows by the
    batch size). The checkpoint format (numpy arrays, a float count) is the one the scripts
    always wrote.
    """

    def __init__(self, dim: int, enabled: bool = True, device="cpu"):
        self.enabled, self.device = enabled, torch.device(device)
        f = dict(dtype=torch.float64, device=self.device)
        self._mean, self._var, self.count = torch.zeros(dim, **f), torch.ones(dim, **f), 1e-4
        self._stats = (torch.zeros(dim, device=self.device), torch.ones(dim, device=self.device))
        on_cpu = self.device.type == "cpu"
        self._np = tuple(t.numpy() for t in (self._mean, self._var) + self._stats) if on_cpu else None
        self._refresh()

    @property
    def mean(self) -> np.ndarray:
        return self._mean.cpu().numpy()

    @property
    def var(self) -> np.ndarray:
        return self._var.cpu().numpy()

    def _refresh(self) -> None:
        if self._np is not None:
            mean, var, shift, scale = self._np
            shift[...] = mean
            scale[...] = 1.0 / np.sqrt(var + 1e-8)  # what rsqrt computes on a CPU: 1 / sqrt, both exact
            return
        self._stats[0].copy_(self._mean)
        self._stats[1].copy_((self._var + 1e-8).rsqrt())

    def update(self, x) -> None:
        if not self.enabled:
            return
        if self._np is not None:
            self._update_numpy(np.asarray(x).astype(np.float64).reshape(-1, self._mean.numel()))
            return
        x = torch.as_tensor(x, device=self.device).to(torch.float64).reshape(-1, self._mean.numel())
        b = x.shape[0]
        b_mean = x.mean(0)
        b_var = x.var(0, correction=0) if b > 1 else torch.zeros_like(b_mean)
        delta, tot = b_mean - self._mean, self.count + b
        self._var.mul_(self.count).add_(b_var * b + delta.square() * (self.count * b / tot)).div_(tot)
        self._mean.add_(delta * (b / tot))
        self.count = tot
        self._refresh()

    def _update_numpy(self, x: np.ndarray) -> None:
        """:meth:`update` on a CPU: the tensor path's operations, in its order, in numpy."""
        mean, var = self._np[0], self._np[1]
        b = x.shape[0]
        b_mean = x[0] if b == 1 else x.mean(0)
        b_var = x.var(0) if b > 1 else np.zeros_like(b_mean)
        delta, tot = b_mean - mean, self.count + b
        var *= self.count
        var += b_var * b + np.square(delta) * (self.count * b / tot)
        var /= tot
        mean += delta * (b / tot)
        self.count = tot
        self._refresh()

    def torch_stats(self, device=None):
        if not self.enabled:
            return None
        if device is not None and torch.device(device) != self.device:
            return tuple(t.to(device) for t in self._stats)
        return self._stats

    def state_dict(self):
        return {"mean": self.mean, "var": self.var, "count": self.count, "enabled": self.enabled}

    def load_state_dict(self, d):
        self._mean.copy_(torch.as_tensor(np.asarray(d["mean"], np.float64)))
        self._var.copy_(torch.as_tensor(np.asarray(d["var"], np.float64)))
        self.count, self.enabled = float(d["count"]), d["enabled"]
        self._refresh()


class ReplayBuffer:
    """Uniform replay of raw observations (normalised at update time with current statistics).

    One ``(capacity, 2 obs + act + 3)`` tensor on the device, a row per transition ``[obs,
    next_obs, act, rew, energy, term]``. :meth:`add` fills one host row and sends it with one
    copy (pinned and asynchronous on CUDA; on a CPU the row is written in place).
    :meth:`sample` gathers rows with one index into a static batch (the same tensors every
    call, :attr:`batch`), from a size held as a 0-d device tensor: sampling has fixed shapes
    and no Python int that changes, so a captured update can read the batch as the buffer
    fills. The checkpoint format is per key, as the scripts always wrote it.
    """

    KEYS = ("obs", "next_obs", "act", "rew", "energy", "term")

    def __init__(self, capacity: int, obs_dim: int, act_dim: int, device, batch_size: int = 1):
        self.capacity, self.device, self.pos, self.size = capacity, torch.device(device), 0, 0
        widths = (obs_dim, obs_dim, act_dim, 1, 1, 1)
        starts = np.cumsum((0,) + widths[:-1]).tolist()
        self.slices = dict(zip(self.KEYS, (slice(a, a + w) for a, w in zip(starts, widths))))
        self.width = sum(widths)
        self.data = torch.empty(capacity, self.width, dtype=torch.float32, device=device)  # touched as it fills (CPU)
        self.size_t = torch.zeros((), dtype=torch.float64, device=device)
        cuda = self.device.type == "cuda"
        self._host = torch.zeros(self.width, pin_memory=cuda)  # the staging row (CPU: unused)
        self._sent = torch.cuda.Event() if cuda else None
        self._rows = self.data.numpy() if not cuda and self.device.type == "cpu" else None
        self._batch = torch.zeros(batch_size, self.width, device=device)
        self.batch = self._views(self._batch)
        self._u = torch.empty(batch_size, dtype=torch.float64, device=device)  # sample()'s uniforms and rows
        self._idx = torch.empty(batch_size, dtype=torch.long, device=device)

    def column(self, k: str) -> torch.Tensor:
        col = self.data[:, self.slices[k]]
        return col if k in ("obs", "next_obs", "act") else col[:, 0]

    def add(self, obs, next_obs, act, rew, energy, term) -> None:
        """One transition, written as one row (one host -> device copy on CUDA)."""
        if self._rows is not None:
            row = self._rows[self.pos]
        else:
            if self._sent is not None:
                self._sent.synchronize()  # the previous row has left the staging buffer
            row = self._host.numpy()
        s = self.slices
        row[s["obs"]], row[s["next_obs"]], row[s["act"]] = obs, next_obs, act
        row[s["rew"].start], row[s["energy"].start], row[s["term"].start] = rew, energy, term
        if self._rows is None:
            self.data[self.pos].copy_(self._host, non_blocking=True)
            if self._sent is not None:
                self._sent.record()
        self.pos = (self.pos + 1) % self.capacity
        if self.size < self.capacity:
            self.size += 1
            self.size_t.add_(1.0)  # a kernel, not a host -> device copy

    def sample(self, n: int) -> dict:
        """``n`` uniform rows of the filled part (float64 uniforms: no bias at a million rows),
        copied into the static batch; returns :attr:`batch` (the same dict, and the same views while
        ``n`` stays the size the buffer was made for). Every step writes into the same three tensors,
        so sampling allocates nothing (half the time of ``data[idx]`` at batch 256; the same rows)."""
        if self._batch.shape[0] != n:  # a new size: the same dict gets the new views
            self._batch = torch.zeros(n, self.width, device=self.device)
            self.batch.update(self._views(self._batch))
            self._u, self._idx = self._u.new_empty(n), self._idx.new_empty(n)
        torch.rand(n, dtype=torch.float64, device=self.device, out=self._u)
        self._idx.copy_(self._u.mul_(self.size_t))  # truncates toward 0, as .long() does
        torch.index_select(self.data, 0, self._idx.clamp_(max=self.capacity - 1), out=self._batch)
        return self.batch

    def _views(self, rows: torch.Tensor) -> dict:
        """``obs``, ``next_obs``, ``act`` (B, dim) and ``rew``, ``energy``, ``term`` (B,) of ``rows``."""
        return {k: rows[:, sl] if k in ("obs", "next_obs", "act") else rows[:, sl.start] for k, sl in self.slices.items()}

    def state_dict(self):
        return {"pos": self.pos, "size": self.size, **{k: self.column(k)[:self.size].cpu().clone() for k in self.KEYS}}

    def load_state_dict(self, d):
        for k in self.KEYS:
            v = d[k].to(self.device, torch.float32)
            self.data[:d["size"], self.slices[k]] = v.reshape(d["size"], -1)
        self.pos, self.size = d["pos"], d["size"]
        self.size_t.fill_(float(self.size))


def normalize(x: torch.Tensor, obs_stats):
    return x if obs_stats is None else (x - obs_stats[0]) * obs_stats[1]


def log_episode(writer, progress, info: dict, step: int) -> None:
    """A finished episode's return, length and energy (``info["episode"]``) to TensorBoard and the progress line."""
    ep = info["episode"]
    for tag, key in (("episodic_return", "r"), ("episodic_length", "l"), ("episodic_energy", "e"),
                     ("episodic_energy_per_step", "e_mean")):
        writer.add_scalar(f"charts/{tag}", ep[key], step)
    progress.latest.update({"return": ep["r"], "energy": ep["e_mean"]})


def load_policy(ckpt: dict, args_cls, actor_cls, device="cpu"):
    """Deterministic policy ``obs (N, obs_dim) -> action (N, act_dim)`` from a checkpoint dict."""
    fields = {f.name for f in dataclasses.fields(args_cls)}
    args = args_cls(**{k: v for k, v in ckpt["args"].items() if k in fields})
    actor = actor_cls(ckpt["obs_dim"], ckpt["act_dim"], args).to(device)
    actor.load_state_dict(ckpt["actor"])
    actor.eval()
    norm = ObsNormalizer(ckpt["obs_dim"], device=device)
    norm.load_state_dict(ckpt["obs_rms"])
    obs_stats = norm.torch_stats()

    @torch.no_grad()
    def policy(obs: np.ndarray) -> np.ndarray:
        x = torch.as_tensor(np.asarray(obs, np.float32), device=device).reshape(-1, ckpt["obs_dim"])
        return actor.act(normalize(x, obs_stats)).cpu().numpy()

    return policy


def evaluate(actor, obs_stats, args, device, make_env, qf=None, energy_scale=None) -> dict:
    """Deterministic policy over ``eval_episodes`` episodes with fixed seeds (same starts every time).

    The episodes run in lockstep, one env each (episode ``k`` from ``reset(seed=seed + 100_000
    + k)``, as when they ran one after another): one actor forward pass per step for all
    still-running episodes, one copy back.

    With ``qf`` and ``energy_scale``, also the energy critic's bias: ``Q_e(s_t, a_t)`` at the
    evaluated states and actions against the Monte-Carlo discounted energy ``sum_k gamma^k
    e_{t+k}`` of the same episode, over the steps whose discounted tail beyond a time-limit
    truncation weighs < 1e-3 (all steps of a terminated episode). The critic's targets
    follow the stochastic policy, so part of the gap is the policy's noise, not critic error.
    """
    n = args.eval_episodes
    envs_ = [make_env(args, seed=args.seed + 100_000) for _ in range(n)]  # the script's make_env(args, seed)
    obs = [e.reset(seed=args.seed + 100_000 + k)[0] for k, e in enumerate(envs_)]
    xs, acts, es = [[] for _ in range(n)], [[] for _ in range(n)], [[] for _ in range(n)]
    ep_info, terms, live = [None] * n, [False] * n, list(range(n))
    while live:
        with torch.no_grad():
            x = normalize(torch.as_tensor(np.stack([obs[k] for k in live]), device=device), obs_stats)
            a = actor.act(x)
        a_np = a.cpu().numpy()
        still = []
        for j, k in enumerate(live):
            obs[k], _, term, trunc, info = envs_[k].step(a_np[j])
            xs[k].append(x[j]); acts[k].append(a[j]); es[k].append(info["energy"])
            if term or trunc:
                ep_info[k], terms[k] = info["episode"], bool(term)
            else:
                still.append(k)
        live = still
    for e in envs_:
        e.close()
    horizon = int(np.ceil(np.log(1e-3) / np.log(args.gamma))) if 0 < args.gamma < 1 else 0
    q_pred = q_mc = 0.0
    n_q = 0
    for k in range(n):
        n_valid = len(es[k]) if terms[k] else max(len(es[k]) - horizon, 0)
        if qf is not None and energy_scale is not None and n_valid > 0:
            g = np.zeros(len(es[k]))
            acc = 0.0
            for t in range(len(es[k]) - 1, -1, -1):
                acc = es[k][t] + args.gamma * acc
                g[t] = acc
            with torch.no_grad():
                q = qf(torch.stack(xs[k][:n_valid]), torch.stack(acts[k][:n_valid]))
                qe = energy_scale * torch.max(q[2], q[3])
            q_pred += float(qe.sum()); q_mc += float(g[:n_valid].sum()); n_q += n_valid
    rets = [i["r"] for i in ep_info]
    energies, lengths = [i["e"] for i in ep_info], [i["l"] for i in ep_info]
    out = {"return": float(np.mean(rets)), "energy": float(np.mean(energies)),
           "energy_per_step": float(np.sum(energies) / np.sum(lengths)), "length": float(np.mean(lengths))}
    if n_q:
        out.update(qe_pred=q_pred / n_q, qe_mc=q_mc / n_q, qe_bias=(q_pred - q_mc) / n_q,
                   qe_rel_bias=(q_pred - q_mc) / max(abs(q_mc), 1e-12))
    return out


class WarmGuards:
    """``--compile``: dynamo's guard checks, done while each step compiles, then switched off.

    On every call of a compiled step, dynamo evaluates its guards: about 250 checks of the
    Learner's tensors (dtype, shape, strides, aliasing) and of the Python values the step read.
    That costs about 0.1-0.2 ms a call at --arch mlp --hidden-dim 64 on one CPU thread, three calls
    a step. The loop's steps read the same tensors all run (fixed shapes, updated in place) and fixed
    flags. So once each of the ``n`` wrapped steps has been called once (compiled under its
    guards), :meth:`wrap`'s wrappers turn guard evaluation off for the process with
    ``torch.compiler.set_stance(skip_guard_eval_unsafe=True)``, and :func:`end_compiled` turns it
    back on when the run ends. The risk is the one the flag's name says: a step whose guards would
    have failed would run its old graph silently, and :func:`compile_steps` also leaves out
    inductor's size and stride asserts, so a changed shape would not be stopped either. Nothing in
    the loop changes one: every tensor a step reads is made before the loop and updated in place.
    ``tests/test_sac_compile.py`` runs each script's loop with guards on and ``error_on_recompile``
    (``WarmGuards.enabled = False``), showing that no guard ever fails, and compares the compiled
    losses (guards off) with eager's.
    """

    enabled = True  # the tests' switch: False keeps every guard (to catch a recompile)

    def __init__(self, n: int):
        self.pending = n

    def wrap(self, fn):
        first = True

        def step(*args):
            nonlocal first
            out = fn(*args)
            if first:
                first = False
                self.pending -= 1
                if self.pending == 0 and WarmGuards.enabled:
                    torch.compiler.set_stance("default", skip_guard_eval_unsafe=True)
            return out

        return step


def compile_steps(steps, called: int):
    """``--compile``: each step (a function of no arguments) compiled whole by inductor
    (``fullgraph=True``, ``autograd.grad`` traced into the graph), under :class:`WarmGuards` for
    the ``called`` steps the loop will call. Returns ``(warm, compiled steps)``.

    Inductor's size and stride asserts are left out (``size_asserts=False``). The generated code
    would otherwise check the shape and strides of every graph input and extern kernel output on
    every call. Left out, one env step's compiled updates of ``sac_pegrad.py`` at --arch mlp
    --hidden-dim 64 take 1.01-1.23x less time on one CPU thread (``docs/benchmarks.md``). The shapes
    cannot change within a run (see :class:`WarmGuards`), and the compiled losses still equal
    eager's (tested)."""
    torch._dynamo.config.trace_autograd_ops = True  # autograd.grad inside the graph
    warm = WarmGuards(called)
    return warm, [warm.wrap(torch.compile(f, fullgraph=True, options={"size_asserts": False})) for f in steps]


def end_compiled() -> None:
    """Guard evaluation back on (a no-op unless :class:`WarmGuards` turned it off)."""
    torch.compiler.set_stance("default", skip_guard_eval_unsafe=False)


@dataclasses.dataclass
class SacRunArgs(run_harness.RunArgs):
    """The flags every SAC script shares beyond :class:`run_harness.RunArgs`: how the update steps run."""

    compile: bool = False
    """torch.compile the critic update, the actor update (each whole: losses, gradients, projection, Adam) and
    acting. On a 2-core CPU at --arch mlp --hidden-dim 64: 1.9x (sac_lambda) and 2.4x (sac_pegrad) faster updates,
    2.0x less CPU time per learning step for sac_pegrad's whole loop, after 10-60 s of compiling (a first, cold
    compile up to ~2.5 min): worth it from ~50k steps (docs/benchmarks.md)"""
    cudagraphs: bool = False
    """CUDA only: capture the (compiled) steps in CUDA graphs and replay them. NOT YET RUN ON A GPU:
    check the losses against a run without it before relying on it"""


class CudaGraphStep:
    """A step (no arguments, fixed shapes, no host syncs) captured once into a CUDA graph after
    ``warmup`` eager calls on a side stream, then replayed. The outputs are the graph's static
    tensors: each replay overwrites them (clone what must outlive the next call). Every call
    performs one real update: the capturing call replays right after the capture.
    NOT YET RUN ON A GPU."""

    def __init__(self, fn, warmup: int = 3):
        self.fn, self.warmup, self.graph, self.out, self.n = fn, warmup, None, None, 0

    def __call__(self):
        if self.graph is not None:
            self.graph.replay()
            return self.out
        if self.n < self.warmup:
            self.n += 1
            side = torch.cuda.Stream()
            side.wait_stream(torch.cuda.current_stream())
            with torch.cuda.stream(side):
                out = self.fn()
            torch.cuda.current_stream().wait_stream(side)
            return out
        self.graph = torch.cuda.CUDAGraph()
        with torch.cuda.graph(self.graph):
            self.out = self.fn()
        self.graph.replay()
        return self.out


def log_scalars(writer, step: int, logs: dict, diag: dict, agent, run_state: dict, sps: int) -> None:
    """The log-interval scalars: the latest losses, the projection's diagnostics averaged since the
    last interval, alpha, the energy scale, the fault counters and SPS."""
    run_state["skipped_updates"] = int(agent.skipped)  # the device counter (one sync per log interval)
    for k, v in logs.items():
        writer.add_scalar(k, float(v), step)
    for k, vs in diag.items():
        writer.add_scalar(k, float(torch.stack([torch.as_tensor(v, dtype=torch.float64) for v in vs]).mean()), step)
    diag.clear()
    for tag, v in (("losses/alpha", agent.alpha()), ("losses/energy_scale", run_state["energy_scale"]),
                   ("losses/skipped_updates", run_state["skipped_updates"]),
                   ("charts/physics_resets", run_state["physics_resets"]),
                   ("charts/SPS", sps)):
        writer.add_scalar(tag, v, step)


def validate(args, non_negative=(), finite_non_negative=()) -> None:
    """One-line errors for bad values of a SAC script's Args (tyro already checked the types and
    the choices); each script adds its own flags' names."""
    import envs

    if args.env not in envs.list_envs():
        try:
            envs.make_env(args.env)
        except envs.EnvError as e:
            run_harness.fail(str(e))
    run_harness.check_ranges(
        args, at_least_1=("total_timesteps", "buffer_size", "batch_size", "hidden_dim", "policy_frequency",
                          "eval_episodes", "log_every", "print_every"), unit_interval=("gamma",),
        non_negative=("learning_starts", "eval_every", "checkpoint_every", "actor_blocks", "critic_blocks",
                      "alpha", *non_negative), positive=("tau", "energy_weight"),
        finite_non_negative=finite_non_negative)
    if args.tau > 1 or not np.isfinite(args.energy_weight):
        run_harness.fail("need --tau <= 1 and a finite --energy-weight")
    if args.autotune and args.alpha <= 0:
        run_harness.fail("--autotune starts from --alpha, which must then be > 0 (or pass --no-autotune)")
    if args.cudagraphs and not (args.cuda and torch.cuda.is_available()):
        run_harness.fail("--cudagraphs needs a CUDA GPU (none here, or --no-cuda); use --compile alone on a CPU")
    if args.small_control and not args.env.startswith("h1-"):
        run_harness.fail("--small-control applies to the h1-* tasks only")


def env_options(args) -> dict:
    return {"small_control": True} if args.small_control else {}


def make_env(args, seed: int):
    import envs

    weights = None if args.energy_weight == 1.0 else args.energy_weight
    return envs.make_env(args.env, seed=seed, energy=args.energy, energy_weights=weights, **env_options(args))


def make_progress(args, start: int, device):
    """The run's progress bar / status lines; on a CPU with the paper's SimBa settings the
    duration estimate points to ``--arch mlp``."""
    slow = torch.device(device).type == "cpu" and args.arch == "simba" and args.total_timesteps >= 1_000_000
    return run_harness.Progress(args.total_timesteps, start, args.print_every, estimate_after=15.0,
                                phase=f"random warm-up to step {args.learning_starts:,}", phase_until=args.learning_starts,
                                hint="; the paper's SimBa settings on a CPU: try `--arch mlp --total-timesteps "
                                "100000` for a quick look" if slow else "")


def save_checkpoint(path: str, full: bool, script: str, args, run_state: dict, agent, obs_rms, rb, rng, env,
                    obs) -> None:
    """``best.pt`` (``full=False``: the policy) or ``last.pt`` (everything an exact resume needs)."""
    import envs

    run_state["skipped_updates"] = int(agent.skipped)
    c = {"script": script, "args": dataclasses.asdict(args), **run_state, "env_id": args.env,
         "env_options": env_options(args),
         "obs_dim": obs_rms.mean.size, "act_dim": env.action_space.shape[0], "actor": agent.actor.state_dict(),
         "obs_rms": obs_rms.state_dict()}
    if full:
        c.update(agent.state_dict(), resumable=True, buffer=rb.state_dict() if args.checkpoint_buffer else None,
                 rng=run_harness.rng_state(agent.device, warmup=rng), env_state=envs.env_state(env), obs=obs)
    run_harness.save_atomic(c, path)


def evaluate_and_checkpoint(script: str, args, run_state: dict, agent, obs_rms, rb, rng, env, obs, writer,
                            progress) -> None:
    """After env step ``s["global_step"]``: the evaluation every ``--eval-every`` steps and at the end
    (a new best return writes ``checkpoints/best.pt``), and ``checkpoints/last.pt`` (everything a
    resume needs) every ``--checkpoint-every`` steps and at the end."""
    step, last = run_state["global_step"], run_state["global_step"] == args.total_timesteps
    where = os.path.join(args.run_dir, "checkpoints")
    if (args.eval_every and step % args.eval_every == 0) or last:
        ev = evaluate(agent.actor, obs_rms.torch_stats(), args, agent.device, make_env, agent.qf,
                      run_state["energy_scale"])
        for k, v in ev.items():
            writer.add_scalar(f"eval/{k}", v, step)
        progress.write(f"eval step={step} return={ev['return']:.2f} energy/step={ev['energy_per_step']:.3f}")
        if ev["return"] > run_state["best_eval"]:
            run_state["best_eval"] = ev["return"]
            save_checkpoint(os.path.join(where, "best.pt"), False, script, args, run_state, agent, obs_rms, rb, rng,
                            env, obs)
    if (args.checkpoint_every and step % args.checkpoint_every == 0) or last:
        save_checkpoint(os.path.join(where, "last.pt"), True, script, args, run_state, agent, obs_rms, rb, rng, env,
                        obs)


def restore(ckpt: dict, agent, obs_rms, rb, rng, env, run_state: dict):
    """Put a fresh run's pieces into the state of ``ckpt`` (a full ``last.pt``); returns (env, obs, s)."""
    import envs

    agent.load_state_dict(ckpt)
    obs_rms.load_state_dict(ckpt["obs_rms"])
    if ckpt.get("buffer") is None:
        print("warning: checkpoint has no replay buffer (--no-checkpoint-buffer); resume is not exact")
    else:
        rb.load_state_dict(ckpt["buffer"])
    st = ckpt["rng"] if "py_random" not in ckpt else run_harness.legacy_rng_state(  # written before run_harness
        ckpt, "py_random", "np_random", "torch_rng", "cuda_rng", warmup="rng")
    run_harness.set_rng_state(st, agent.device, warmup=rng)
    run_state = {k: ckpt.get(k, v) for k, v in run_state.items()}
    agent.skipped.fill_(run_state["skipped_updates"])
    return envs.restore_env(env, ckpt["env_state"]), ckpt["obs"], run_state
