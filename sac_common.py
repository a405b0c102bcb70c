"""What the three SAC scripts share that is not their algorithm (CleanRL keeps the like in
``cleanrl_utils`` and in Gymnasium's wrappers): the running observation normaliser (on the
device), the replay buffer (one device tensor, a device-side size), the staging of each env
step's host <-> device traffic, the checkpoint -> policy loader, the deterministic evaluation
(episodes in lockstep; with the energy critic's bias against the Monte-Carlo energy), what Adam
does with a gradient (its next step, its diagonal preconditioner, the metric of ``--projection
adam``, and the branch-free masked step the scripts take), how the update steps run (eager,
``--compile``, ``--cudagraphs``: :func:`make_steps`), and the log-interval scalars. The
networks, the projection, the update steps and the loop stay in each script.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import torch

import run_harness


class ObsNormalizer:
    """Running mean/variance (parallel Welford, count starts at 1e-4); ``(x - mean) / sqrt(var + 1e-8)``.

    The statistics live on ``device`` (float64) and are updated there with tensor ops, no host
    round trip; :meth:`torch_stats` returns float32 ``(mean, 1/std)`` tensors that every update
    rewrites in place (the same tensors all run long, so a captured step reads the current
    values). The count is a host float (it only grows by the batch size). The checkpoint
    format (numpy arrays, a float count) is the one the scripts always wrote.
    """

    def __init__(self, dim: int, enabled: bool = True, device="cpu"):
        self.enabled, self.device = enabled, torch.device(device)
        f = dict(dtype=torch.float64, device=self.device)
        self._mean, self._var, self.count = torch.zeros(dim, **f), torch.ones(dim, **f), 1e-4
        self._stats = (torch.zeros(dim, device=self.device), torch.ones(dim, device=self.device))
        self._refresh()

    @property
    def mean(self) -> np.ndarray:
        return self._mean.cpu().numpy()

    @property
    def var(self) -> np.ndarray:
        return self._var.cpu().numpy()

    def _refresh(self) -> None:
        self._stats[0].copy_(self._mean)
        self._stats[1].copy_((self._var + 1e-8).rsqrt())

    def update(self, x) -> None:
        if not self.enabled:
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
    next_obs, act, rew, energy, term]``: :meth:`add` writes a row with one copy (from the
    :class:`Stager`'s device buffer), :meth:`sample` gathers rows with one index. The size the
    sampler reads is a 0-d device tensor, so sampling has fixed shapes and no Python int that
    changes (a captured step samples from the buffer as it fills). The checkpoint format is the
    scripts' old per-key one, so old checkpoints still load.
    """

    KEYS = ("obs", "next_obs", "act", "rew", "energy", "term")

    def __init__(self, capacity: int, obs_dim: int, act_dim: int, device):
        self.capacity, self.device, self.pos, self.size = capacity, torch.device(device), 0, 0
        widths = (obs_dim, obs_dim, act_dim, 1, 1, 1)
        starts = np.cumsum((0,) + widths[:-1]).tolist()
        self.slices = dict(zip(self.KEYS, (slice(a, a + w) for a, w in zip(starts, widths))))
        self.width = sum(widths)
        self.data = torch.empty(capacity, self.width, dtype=torch.float32, device=device)  # touched as it fills (CPU)
        self.size_t = torch.zeros((), dtype=torch.float64, device=device)
        self._batch = None

    def column(self, k: str) -> torch.Tensor:  # also as rb.obs, rb.energy, ... (the old attributes)
        col = self.data[:, self.slices[k]]
        return col if k in ("obs", "next_obs", "act") else col[:, 0]

    def add_row(self, row: torch.Tensor) -> None:
        """``row`` (width,), on the device: ``[obs, next_obs, act, rew, energy, term]``."""
        self.data[self.pos].copy_(row, non_blocking=True)
        self.pos = (self.pos + 1) % self.capacity
        if self.size < self.capacity:
            self.size += 1
            self.size_t.add_(1.0)  # a kernel, not a host -> device copy

    def add(self, obs, next_obs, act, rew, energy, term) -> None:
        row = torch.cat([torch.as_tensor(np.asarray(v, np.float32)).reshape(-1)
                         for v in (obs, next_obs, act, rew, energy, term)])
        self.add_row(row.to(self.device))

    def reserve(self, n: int) -> None:
        """Make the static batch :meth:`sample` fills (before a step is compiled or captured)."""
        if self._batch is None or self._batch.shape[0] != n:
            self._batch = torch.zeros(n, self.width, device=self.device)

    def sample(self, n: int) -> dict:
        """``n`` uniform rows of the filled part (float64 uniforms: no bias at a million rows),
        copied into the static batch (same tensors every call); returns :meth:`batch`."""
        idx = (torch.rand(n, dtype=torch.float64, device=self.device) * self.size_t).long()
        self.reserve(n)
        self._batch.copy_(self.data[idx.clamp_(max=self.capacity - 1)])
        return self.batch()

    def batch(self) -> dict:
        """The last sampled batch, as views ``obs``, ``next_obs``, ``act`` (B, dim) and ``rew``, ``energy``, ``term`` (B,)."""
        rows = self._batch
        return {k: rows[:, sl] if k in ("obs", "next_obs", "act") else rows[:, sl.start] for k, sl in self.slices.items()}

    def state_dict(self):
        return {"pos": self.pos, "size": self.size, **{k: getattr(self, k)[:self.size].cpu().clone() for k in self.KEYS}}

    def load_state_dict(self, d):
        for k in self.KEYS:
            v = d[k].to(self.device, torch.float32)
            self.data[:d["size"], self.slices[k]] = v.reshape(d["size"], -1)
        self.pos, self.size = d["pos"], d["size"]
        self.size_t.fill_(float(self.size))


for _k in ReplayBuffer.KEYS:
    setattr(ReplayBuffer, _k, property(lambda self, k=_k: self.column(k)))


class Stager:
    """The loop's host <-> device traffic: ONE pinned staging buffer per env step for the
    transition (plus the observation to act on next) and one copy back for the action.

    ``put(obs, next_obs, act, rew, energy, term, obs_next_step)`` fills the host buffer and
    sends it with one (asynchronous, on CUDA) copy; :attr:`row` is then the replay row on the
    device and :attr:`obs` the observation to act on. On a CPU the host buffer is the device
    buffer (no copy at all). Before the host buffer is refilled, the previous copy is waited
    for (an event, not a device-wide sync).
    """

    def __init__(self, obs_dim: int, act_dim: int, device):
        self.device, cuda = torch.device(device), torch.device(device).type == "cuda"
        self.width = 2 * obs_dim + act_dim + 3
        self.host = torch.zeros(self.width + obs_dim, pin_memory=cuda)
        self.np = self.host.numpy()
        self.dev = torch.empty_like(self.host, device=self.device) if cuda else self.host
        self.act_host = torch.zeros(act_dim, pin_memory=cuda)
        self.event = torch.cuda.Event() if cuda else None
        self.obs_dim, self.act_dim = obs_dim, act_dim

    def _send(self) -> None:
        if self.event is not None:
            self.dev.copy_(self.host, non_blocking=True)
            self.event.record()

    def _wait(self) -> None:
        if self.event is not None:
            self.event.synchronize()

    def put_obs(self, obs) -> None:
        """Only the observation to act on (the first one, after a reset or a resume)."""
        self._wait()
        self.np[self.width:] = obs
        self._send()

    def put(self, obs, next_obs, act, rew, energy, term, obs_next_step) -> None:
        self._wait()
        o, a, n = self.obs_dim, self.act_dim, self.np
        n[:o], n[o:2 * o], n[2 * o:2 * o + a] = obs, next_obs, act
        n[2 * o + a:self.width] = (rew, energy, term)
        n[self.width:] = obs_next_step
        self._send()

    @property
    def row(self) -> torch.Tensor:
        return self.dev[:self.width]

    @property
    def obs(self) -> torch.Tensor:
        return self.dev[self.width:]

    def action(self, a: torch.Tensor) -> np.ndarray:
        """The one copy back per step (device -> pinned host); a numpy view of the host buffer."""
        self.act_host.copy_(a.reshape(-1))
        return self.act_host.numpy().copy()


def normalize(x: torch.Tensor, stats):
    return x if stats is None else (x - stats[0]) * stats[1]


def env_step(env, action: np.ndarray, obs, stager: Stager, rb: ReplayBuffer, writer, progress, s: dict,
             global_step: int):
    """One env step of the loop: step, log a finished episode, reset, stage the transition (one
    host -> device copy), add it to the buffer. Returns the observation to act on next (numpy;
    :attr:`Stager.obs` holds it on the device)."""
    next_obs, reward, terminated, truncated, info = env.step(action)
    s["physics_resets"] += int(bool(info.get("physics_unstable", False)))
    if "episode" in info:
        ep = info["episode"]
        for tag, key in (("episodic_return", "r"), ("episodic_length", "l"), ("episodic_energy", "e"),
                         ("episodic_energy_per_step", "e_mean")):
            writer.add_scalar(f"charts/{tag}", ep[key], global_step)
        progress.latest.update({"return": ep["r"], "energy": ep["e_mean"]})
    new_obs = env.reset()[0] if terminated or truncated else next_obs
    stager.put(obs, next_obs, action, reward, info["energy"], float(terminated), new_obs)
    rb.add_row(stager.row)
    return new_obs


def load_policy(ckpt: dict, args_cls, actor_cls, device="cpu"):
    """Deterministic policy ``obs (N, obs_dim) -> action (N, act_dim)`` from a checkpoint dict."""
    fields = {f.name for f in dataclasses.fields(args_cls)}
    args = args_cls(**{k: v for k, v in ckpt["args"].items() if k in fields})
    actor = actor_cls(ckpt["obs_dim"], ckpt["act_dim"], args).to(device)
    actor.load_state_dict(ckpt["actor"])
    actor.eval()
    norm = ObsNormalizer(ckpt["obs_dim"], device=device)
    norm.load_state_dict(ckpt["obs_rms"])
    stats = norm.torch_stats()

    @torch.no_grad()
    def policy(obs: np.ndarray) -> np.ndarray:
        x = torch.as_tensor(np.asarray(obs, np.float32), device=device).reshape(-1, ckpt["obs_dim"])
        return actor.act(normalize(x, stats)).cpu().numpy()

    return policy


def evaluate(actor, stats, args, device, make_env, qf=None, energy_scale=None) -> dict:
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
            x = normalize(torch.as_tensor(np.stack([obs[k] for k in live]), device=device), stats)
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


def adam_moments(opt: torch.optim.Adam, params):
    """Flat ``exp_avg``, ``exp_avg_sq`` and the step count of a single-group Adam (zeros before its first step)."""
    st = [opt.state.get(p, {}) for p in params]
    m = torch.cat([s["exp_avg"].reshape(-1) if s else torch.zeros_like(p).reshape(-1) for s, p in zip(st, params)])
    v = torch.cat([s["exp_avg_sq"].reshape(-1) if s else torch.zeros_like(p).reshape(-1) for s, p in zip(st, params)])
    step = st[0]["step"].to(torch.float64) if st[0] else torch.zeros((), dtype=torch.float64, device=m.device)
    return m, v, step  # float64 step: beta ** t in float32 would be off by ~1e-7, visible in 1 - beta2 ** t


def adam_step(opt: torch.optim.Adam, params, grad: torch.Tensor, v_grad: torch.Tensor | None = None) -> torch.Tensor:
    """The flat parameter change Adam's next ``step()`` would apply for ``grad`` (nothing is applied);
    ``v_grad``: the gradient whose square enters the second moment (default ``grad``; see :func:`adam_apply`)."""
    g = opt.param_groups[0]
    (beta1, beta2), eps, lr = g["betas"], g["eps"], g["lr"]
    m, v, step = adam_moments(opt, params)
    t = step + 1
    vg = grad if v_grad is None else v_grad
    m = beta1 * m + (1 - beta1) * grad
    v = beta2 * v + (1 - beta2) * vg * vg
    return -lr * (m / (1 - beta1 ** t)) / ((v / (1 - beta2 ** t)).sqrt() + eps)


def step_diagnostics(opt, params, g_r, g_e, update, parts: dict, v_grad: torch.Tensor | None = None,
                     eps: float = 1e-30) -> dict:
    """What the optimiser actually does with ``update``: first-order effects of its applied step.

    The energy part of the step is ``d_E = step(update) - step(g_R)`` from the same Adam state
    (momentum common to both cancels). ``dLR_energy = g_R . d_E`` and ``dLE_energy = g_E . d_E``
    are the first-order changes of L_R and L_E it causes; ``dLR_task = g_R . step(g_R)`` is the
    task step's own (negative) change of L_R, the scale to read them against. The shares:
    ``energy_raises_LE`` (``dLE_energy > 0``: the energy step does not descend L_E) and
    ``energy_moves_LR`` (``|dLR_energy| > 0.1 |dLR_task|``). Gradient parts (from
    ``actor_gradients(parts=...)``): ``norm_ge_entropy`` = ||alpha grad log pi||,
    ``norm_ge_critic`` = ||c grad Q_e||, ``cos_ge_parts`` their cosine. ``v_grad``: what the
    optimiser's second moment is updated with (``--second-moment task``: g_R; default ``update``).
    """
    d = lambda x, y: (x.double() @ y.double())  # noqa: E731
    d_task = adam_step(opt, params, g_r)
    d_e = adam_step(opt, params, update, v_grad) - d_task
    dlr_e, dle_e, dlr_t = d(g_r, d_e), d(g_e, d_e), d(g_r, d_task)
    h, c = parts["entropy"], parts["energy_critic"]
    nh, nc = d(h, h).sqrt(), d(c, c).sqrt()
    out = {
        "step_dLR_task": dlr_t, "step_dLR_energy": dlr_e, "step_dLE_energy": dle_e,
        "step_cos_gr_denergy": dlr_e / (d(g_r, g_r).sqrt() * d(d_e, d_e).sqrt()).clamp_min(eps),
        "step_energy_raises_LE": (dle_e > 0).double(),
        "step_energy_moves_LR": (dlr_e.abs() > 0.1 * dlr_t.abs()).double(),
        "norm_ge_entropy": nh, "norm_ge_critic": nc, "cos_ge_parts": d(h, c) / (nh * nc).clamp_min(eps),
    }
    return {k: v.float() for k, v in out.items()}


def adam_precond(opt: torch.optim.Adam, params, g_r: torch.Tensor) -> torch.Tensor:
    """Diagonal ``P = 1 / (sqrt(v_hat) + eps)`` of Adam's next step, with ``v`` as a step on g_R alone leaves it.

    Adam applies ``-lr m_hat / (sqrt(v_hat) + eps)``: the new gradient's own share of the step
    is ``-lr (1 - beta1) / (1 - beta1^t) * P g``. Taking ``v`` after g_R (not after the final
    update, which depends on P) leaves only the ``(1 - beta2)`` share of ``g_E_perp`` in ``v``
    out of the metric, a second-order effect once ``v`` has history.
    """
    g = opt.param_groups[0]
    beta2, eps = g["betas"][1], g["eps"]
    _, v, step = adam_moments(opt, params)
    v_hat = (beta2 * v + (1 - beta2) * g_r * g_r) / (1 - beta2 ** (step + 1))
    return 1.0 / (v_hat.sqrt() + eps)


def adam_init(opt: torch.optim.Adam) -> None:
    """Adam's state made up front (zeros, step 0, all on the parameters' device), as its first
    ``step()`` would make it: :func:`adam_apply` then only updates tensors in place (what a
    captured step needs), and a state loaded from a checkpoint (step on the CPU) moves over."""
    for g in opt.param_groups:
        for p in g["params"]:
            st = opt.state[p]
            if not st:
                st.update(step=torch.zeros((), device=p.device), exp_avg=torch.zeros_like(p),
                          exp_avg_sq=torch.zeros_like(p))
            else:
                st["step"] = st["step"].to(device=p.device, dtype=torch.float32)


def all_finite(tensors, loss=None) -> torch.Tensor:
    """0-d bool: every tensor (and ``loss``) finite. No host sync."""
    ok = torch.isfinite(torch.stack(torch._foreach_norm(list(tensors))).sum())
    return ok if loss is None else ok & torch.isfinite(loss).all()


@torch.no_grad()
def adam_apply(opt: torch.optim.Adam, params, grads, ok: torch.Tensor, v_grads=None) -> None:
    """``opt``'s Adam step (single group, no weight decay / amsgrad) for ``grads``, taken only
    where ``ok`` (0-d bool): otherwise weights, moments and step count stay bit for bit (what
    :func:`run_harness.step_if_finite` does, without its host sync: a NaN/inf loss or gradient
    skips the step). Branch-free foreach ops on the state :func:`adam_init` made, so it traces
    with ``torch.compile(fullgraph=True)`` and can be captured; the state is ``opt``'s own, so
    its ``state_dict`` and :func:`adam_step` see every step. The arithmetic is Adam's
    (``m = b1 m + (1 - b1) g``, ``v = b2 v + (1 - b2) g^2``, ``p -= lr m_hat / (sqrt(v_hat) +
    eps)``), rounded in a different order than ``torch.optim.Adam`` (last-bit differences).
    ``v_grads`` (default ``grads``): the gradients whose squares update ``v``, i.e. set the
    per-coordinate step size (sac_pegrad's ``--second-moment task`` passes g_R alone)."""
    g = opt.param_groups[0]
    (b1, b2), eps, lr = g["betas"], g["eps"], g["lr"]
    st = [opt.state[p] for p in params]
    m, v, steps = [s["exp_avg"] for s in st], [s["exp_avg_sq"] for s in st], [s["step"] for s in st]
    okf = ok.to(m[0].dtype)
    grads = [torch.where(ok, x, 0.0) for x in grads]  # zero where skipped: then (1 - b) g = 0 exactly
    v_grads = grads if v_grads is None else [torch.where(ok, x, 0.0) for x in v_grads]
    torch._foreach_add_(steps, okf)
    t = steps[0].to(torch.float64).clamp_min(1.0)  # bias corrections in float64, as Adam's Python floats
    torch._foreach_mul_(m, 1 - (1 - b1) * okf)  # b1 where stepping, 1 where skipped
    torch._foreach_add_(m, grads, alpha=1 - b1)
    torch._foreach_mul_(v, 1 - (1 - b2) * okf)
    torch._foreach_addcmul_(v, v_grads, v_grads, value=1 - b2)
    denom = torch._foreach_sqrt(v)
    torch._foreach_div_(denom, (1 - b2 ** t).sqrt().to(okf.dtype))
    torch._foreach_add_(denom, eps)
    # as Adam(capturable=True): p += m / (denom / -step_size); skipped: step_size 0, m / inf = 0
    torch._foreach_div_(denom, (-lr * okf / (1 - b1 ** t)).to(okf.dtype))
    torch._foreach_addcdiv_(params, m, denom)


def unflatten(params, flat: torch.Tensor) -> list:
    """Views of a flat vector shaped like ``params`` (no copy)."""
    out, i = [], 0
    for p in params:
        out.append(flat[i:i + p.numel()].view_as(p))
        i += p.numel()
    return out


def assign_flat_grad(params, flat: torch.Tensor) -> None:
    i = 0
    for p in params:
        n = p.numel()
        p.grad = flat[i:i + n].view_as(p)  # views into the fresh flat update, no copy
        i += n


class SacLearner:
    """The networks, optimisers and entropy coefficient of a SAC script (what its update steps
    change), built from the script's own ``Actor`` and ``Critics``; its checkpoint contents."""

    PARTS = ("actor", "qf", "qf_target", "actor_optimizer", "q_optimizer", "a_optimizer")

    def __init__(self, args, obs_dim: int, act_dim: int, device, actor_cls, critics_cls):
        self.args, self.device = args, device
        self.actor = actor_cls(obs_dim, act_dim, args).to(device)
        self.qf = critics_cls(obs_dim, act_dim, args).to(device)
        self.qf_target = critics_cls(obs_dim, act_dim, args).to(device)
        self.qf_target.load_state_dict(self.qf.state_dict())
        self.actor_params = list(self.actor.parameters())
        self.q_optimizer = torch.optim.Adam(self.qf.parameters(), lr=args.q_lr)
        self.actor_optimizer = torch.optim.Adam(self.actor_params, lr=args.policy_lr)
        self.target_entropy = -float(act_dim)
        self.log_alpha = torch.tensor([np.log(args.alpha)] if args.alpha > 0 else [-30.0], device=device,
                                      requires_grad=True)
        self.a_optimizer = torch.optim.Adam([self.log_alpha], lr=args.q_lr)
        self.q_params, self.target_params = list(self.qf.parameters()), list(self.qf_target.parameters())
        # 0-d device tensors updated in place: a captured step reads the current values
        self.alpha_t = torch.zeros((), device=device)
        self.energy_scale = torch.ones((), device=device)  # s, set once when learning starts
        self.skipped = torch.zeros((), dtype=torch.long, device=device)  # updates skipped for a NaN/inf
        self.refresh_alpha()
        for o in (self.q_optimizer, self.actor_optimizer, self.a_optimizer):
            adam_init(o)  # the state in place from the start (captured steps update it)

    def refresh_alpha(self) -> None:
        with torch.no_grad():
            a = self.log_alpha[0].exp() if self.args.autotune else torch.full_like(self.alpha_t, self.args.alpha)
            self.alpha_t.copy_(a)

    def alpha(self) -> float:
        return float(self.alpha_t)

    def state_dict(self) -> dict:
        return {**{k: getattr(self, k).state_dict() for k in self.PARTS}, "log_alpha": self.log_alpha.detach().clone()}

    def load_state_dict(self, c: dict) -> None:
        for k in self.PARTS:
            getattr(self, k).load_state_dict(c[k])
        self.log_alpha.data.copy_(c["log_alpha"])
        self.refresh_alpha()
        for o in (self.q_optimizer, self.actor_optimizer, self.a_optimizer):
            adam_init(o)


@dataclasses.dataclass
class SacRunArgs(run_harness.RunArgs):
    """The flags every SAC script shares beyond :class:`run_harness.RunArgs`: how the update steps run."""

    compile: bool = False
    """torch.compile the critic step and the actor step, each whole (losses, gradients, projection, Adam)"""
    cudagraphs: bool = False
    """CUDA only: capture the (compiled) steps in CUDA graphs and replay them. NOT YET RUN ON A GPU (written
    blind, issue 12): check the losses against a run without it before relying on it"""


def compile_step(fn, args):
    """``fn`` (no arguments) as the run executes it: eager, ``torch.compile``d (``--compile``; one
    graph, no breaks), and/or captured in a CUDA graph (``--cudagraphs``)."""
    if args.compile:
        torch._dynamo.config.trace_autograd_ops = True  # autograd.grad inside the graph
        fn = torch.compile(fn, fullgraph=True)
    return CudaGraphStep(fn) if args.cudagraphs else fn


class CudaGraphStep:
    """A step (no arguments, fixed shapes, no host syncs) captured once into a CUDA graph after
    ``warmup`` eager calls on a side stream, then replayed. The outputs are the graph's static
    tensors: each replay overwrites them (clone what must outlive the next call). Every call
    performs one real update: the capturing call replays right after the capture.
    NOT YET RUN ON A GPU (issue 12)."""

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


def make_steps(args, L, rb, stats, update_critics, update_actor, wrap=None):
    """The loop's two steps, built once: ``critic_step()`` samples a batch (into the buffer's
    static batch) and takes the critics' TD step; ``actor_step(diagnose)`` takes the actor's
    (and alpha's) step on that same batch. Each runs as :func:`compile_step` says (or as
    ``wrap(fn)`` says: the tests trace them with ``fullgraph=True``)."""
    import inspect

    rb.reserve(args.batch_size)
    has_diag = "diagnose" in inspect.signature(update_actor).parameters

    def critic_step():
        return update_critics(L, rb.sample(args.batch_size), stats)

    def actor_step():
        return update_actor(L, rb.batch(), stats, False) if has_diag else update_actor(L, rb.batch(), stats)

    def actor_step_diag():
        return update_actor(L, rb.batch(), stats, True)

    wrap = wrap or (lambda fn: compile_step(fn, args))
    critic, actor = wrap(critic_step), wrap(actor_step)
    actor_diag = wrap(actor_step_diag) if has_diag else None
    return critic, lambda diagnose=False: actor_diag() if diagnose else actor()


def log_scalars(writer, step: int, logs: dict, diag: dict, L, s: dict, sps: int) -> None:
    """The log-interval scalars: the latest losses, the projection's diagnostics averaged since the
    last interval, alpha, the energy scale, the fault counters and SPS."""
    s["skipped_updates"] = int(L.skipped)  # the device counter (one sync per log interval)
    for k, v in logs.items():
        writer.add_scalar(k, float(v), step)
    for k, vs in diag.items():
        writer.add_scalar(k, float(torch.stack([torch.as_tensor(v, dtype=torch.float64) for v in vs]).mean()), step)
    diag.clear()
    for tag, v in (("losses/alpha", L.alpha()), ("losses/energy_scale", s["energy_scale"]),
                   ("losses/skipped_updates", s["skipped_updates"]), ("charts/physics_resets", s["physics_resets"]),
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


def save_checkpoint(path: str, full: bool, script: str, args, s: dict, L, obs_rms, rb, rng, env, obs) -> None:
    """``best.pt`` (``full=False``: the policy) or ``last.pt`` (everything an exact resume needs)."""
    import envs

    s["skipped_updates"] = int(L.skipped)
    c = {"script": script, "args": dataclasses.asdict(args), **s, "env_id": args.env, "env_options": env_options(args),
         "obs_dim": obs_rms.mean.size, "act_dim": env.action_space.shape[0], "actor": L.actor.state_dict(),
         "obs_rms": obs_rms.state_dict()}
    if full:
        c.update(L.state_dict(), resumable=True, buffer=rb.state_dict() if args.checkpoint_buffer else None,
                 rng=run_harness.rng_state(L.device, warmup=rng), env_state=envs.env_state(env), obs=obs)
    run_harness.save_atomic(c, path)


def restore(ckpt: dict, L, obs_rms, rb, rng, env, s: dict):
    """Put a fresh run's pieces into the state of ``ckpt`` (a full ``last.pt``); returns (env, obs, s)."""
    import envs

    L.load_state_dict(ckpt)
    obs_rms.load_state_dict(ckpt["obs_rms"])
    if ckpt.get("buffer") is None:
        print("warning: checkpoint has no replay buffer (--no-checkpoint-buffer); resume is not exact")
    else:
        rb.load_state_dict(ckpt["buffer"])
    st = ckpt["rng"] if "py_random" not in ckpt else run_harness.legacy_rng_state(  # written before run_harness
        ckpt, "py_random", "np_random", "torch_rng", "cuda_rng", warmup="rng")
    run_harness.set_rng_state(st, L.device, warmup=rng)
    s = {k: ckpt.get(k, v) for k, v in s.items()}
    L.skipped.fill_(s["skipped_updates"])
    return envs.restore_env(env, ckpt["env_state"]), ckpt["obs"], s
