"""What the three SAC scripts share that is not their algorithm (CleanRL keeps the like in
``cleanrl_utils`` and in Gymnasium's wrappers): the running observation normaliser, the
checkpoint -> policy loader, the deterministic evaluation (with the energy critic's bias
against the Monte-Carlo energy), what Adam does with a gradient (its next step, and its diagonal
preconditioner, the metric of ``--projection adam``), writing a flat gradient into the
parameters, and the log-interval scalars. The networks, the buffer, the projection, the update
steps and the loop stay in each script.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import torch


class ObsNormalizer:
    """Running mean/variance (parallel Welford, count starts at 1e-4); ``(x - mean) / sqrt(var + 1e-8)``."""

    def __init__(self, dim: int, enabled: bool = True):
        self.enabled = enabled
        self.mean = np.zeros(dim)
        self.var = np.ones(dim)
        self.count = 1e-4

    def update(self, x: np.ndarray) -> None:
        if not self.enabled:
            return
        x = np.asarray(x, np.float64).reshape(-1, self.mean.size)
        b_mean, b_var, b = x.mean(0), x.var(0), x.shape[0]
        delta, tot = b_mean - self.mean, self.count + b
        self.mean = self.mean + delta * b / tot
        self.var = (self.var * self.count + b_var * b + delta**2 * self.count * b / tot) / tot
        self.count = tot

    def torch_stats(self, device):
        if not self.enabled:
            return None
        inv = 1.0 / np.sqrt(self.var + 1e-8)
        return (torch.as_tensor(self.mean, dtype=torch.float32, device=device),
                torch.as_tensor(inv, dtype=torch.float32, device=device))

    def state_dict(self):
        return {"mean": self.mean, "var": self.var, "count": self.count, "enabled": self.enabled}

    def load_state_dict(self, d):
        self.mean, self.var, self.count, self.enabled = d["mean"], d["var"], d["count"], d["enabled"]


def normalize(x: torch.Tensor, stats):
    return x if stats is None else (x - stats[0]) * stats[1]


def load_policy(ckpt: dict, args_cls, actor_cls, device="cpu"):
    """Deterministic policy ``obs (N, obs_dim) -> action (N, act_dim)`` from a checkpoint dict."""
    fields = {f.name for f in dataclasses.fields(args_cls)}
    args = args_cls(**{k: v for k, v in ckpt["args"].items() if k in fields})
    actor = actor_cls(ckpt["obs_dim"], ckpt["act_dim"], args).to(device)
    actor.load_state_dict(ckpt["actor"])
    actor.eval()
    norm = ObsNormalizer(ckpt["obs_dim"])
    norm.load_state_dict(ckpt["obs_rms"])
    stats = norm.torch_stats(device)

    @torch.no_grad()
    def policy(obs: np.ndarray) -> np.ndarray:
        x = torch.as_tensor(np.asarray(obs, np.float32), device=device).reshape(-1, ckpt["obs_dim"])
        return actor.act(normalize(x, stats)).cpu().numpy()

    return policy


def evaluate(actor, stats, args, device, make_env, qf=None, energy_scale=None) -> dict:
    """Deterministic policy over ``eval_episodes`` episodes with fixed seeds (same starts every time).

    With ``qf`` and ``energy_scale``, also the energy critic's bias: ``Q_e(s_t, a_t)`` at the
    evaluated states and actions against the Monte-Carlo discounted energy ``sum_k gamma^k
    e_{t+k}`` of the same episode, over the steps whose discounted tail beyond a time-limit
    truncation weighs < 1e-3 (all steps of a terminated episode). The critic's targets
    follow the stochastic policy, so part of the gap is the policy's noise, not critic error.
    """
    env = make_env(args, seed=args.seed + 100_000)  # the script's make_env(args, seed)
    rets, energies, lengths = [], [], []
    q_pred = q_mc = 0.0
    n_q = 0
    horizon = int(np.ceil(np.log(1e-3) / np.log(args.gamma))) if 0 < args.gamma < 1 else 0
    for ep in range(args.eval_episodes):
        obs, _ = env.reset(seed=args.seed + 100_000 + ep)
        xs, acts, es = [], [], []
        while True:
            with torch.no_grad():
                x = normalize(torch.as_tensor(obs, device=device).unsqueeze(0), stats)
                a = actor.act(x)[0]
            obs, _, term, trunc, info = env.step(a.cpu().numpy())
            xs.append(x[0]); acts.append(a); es.append(info["energy"])
            if term or trunc:
                ep_info = info["episode"]
                rets.append(ep_info["r"]); energies.append(ep_info["e"]); lengths.append(ep_info["l"])
                break
        n_valid = len(es) if term else max(len(es) - horizon, 0)
        if qf is not None and energy_scale is not None and n_valid > 0:
            g = np.zeros(len(es))
            acc = 0.0
            for t in range(len(es) - 1, -1, -1):
                acc = es[t] + args.gamma * acc
                g[t] = acc
            with torch.no_grad():
                q = qf(torch.stack(xs[:n_valid]), torch.stack(acts[:n_valid]))
                qe = energy_scale * torch.max(q[2], q[3])
            q_pred += float(qe.sum()); q_mc += float(g[:n_valid].sum()); n_q += n_valid
    env.close()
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


def adam_step(opt: torch.optim.Adam, params, grad: torch.Tensor) -> torch.Tensor:
    """The flat parameter change Adam's next ``step()`` would apply for ``grad`` (nothing is applied)."""
    g = opt.param_groups[0]
    (beta1, beta2), eps, lr = g["betas"], g["eps"], g["lr"]
    m, v, step = adam_moments(opt, params)
    t = step + 1
    m = beta1 * m + (1 - beta1) * grad
    v = beta2 * v + (1 - beta2) * grad * grad
    return -lr * (m / (1 - beta1 ** t)) / ((v / (1 - beta2 ** t)).sqrt() + eps)


def step_diagnostics(opt, params, g_r, g_e, update, parts: dict, eps: float = 1e-30) -> dict:
    """What the optimiser actually does with ``update``: first-order effects of its applied step.

    The energy part of the step is ``d_E = step(update) - step(g_R)`` from the same Adam state
    (momentum common to both cancels). ``dLR_energy = g_R . d_E`` and ``dLE_energy = g_E . d_E``
    are the first-order changes of L_R and L_E it causes; ``dLR_task = g_R . step(g_R)`` is the
    task step's own (negative) change of L_R, the scale to read them against. The shares:
    ``energy_raises_LE`` (``dLE_energy > 0``: the energy step does not descend L_E) and
    ``energy_moves_LR`` (``|dLR_energy| > 0.1 |dLR_task|``). Gradient parts (from
    ``actor_gradients(parts=...)``): ``norm_ge_entropy`` = ||alpha grad log pi||,
    ``norm_ge_critic`` = ||c grad Q_e||, ``cos_ge_parts`` their cosine.
    """
    d = lambda x, y: (x.double() @ y.double())  # noqa: E731
    d_task = adam_step(opt, params, g_r)
    d_e = adam_step(opt, params, update) - d_task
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


def assign_flat_grad(params, flat: torch.Tensor) -> None:
    i = 0
    for p in params:
        n = p.numel()
        p.grad = flat[i:i + n].view_as(p)  # views into the fresh flat update, no copy
        i += n


def log_scalars(writer, step: int, logs: dict, diag: dict, L, s: dict, sps: int) -> None:
    """The log-interval scalars: the latest losses, the projection's diagnostics averaged since the
    last interval, alpha, the energy scale, the fault counters and SPS."""
    for k, v in logs.items():
        writer.add_scalar(k, float(v), step)
    for k, vs in diag.items():
        writer.add_scalar(k, float(torch.stack([torch.as_tensor(v, dtype=torch.float64) for v in vs]).mean()), step)
    diag.clear()
    for tag, v in (("losses/alpha", L.alpha()), ("losses/energy_scale", s["energy_scale"]),
                   ("losses/skipped_updates", s["skipped_updates"]), ("charts/physics_resets", s["physics_resets"]),
                   ("charts/SPS", sps)):
        writer.add_scalar(tag, v, step)
