"""How accurate are a SAC checkpoint's critics' action-gradients? Critic against finite differences.

    python scripts/critic_gradient_check.py runs/cpu_locomotion_300k/quadruped-walk/base/seed1
    python scripts/critic_gradient_check.py RUN_DIR_A RUN_DIR_B --states 16 --horizons 1 10 30 100 --out check.md

The actor's two gradients reach the policy through the critics' action-gradients, ``grad_a Q_r``
and ``grad_a Q_e`` at the policy's action. This measures them against the truth of the simulator:
at ``--states`` on-policy states (the deterministic policy run from a reset for a random number of
steps), each action coordinate is moved by ``±eps`` (one step), the policy then continues
deterministically from the same saved physics state, and the discounted reward and energy of
each branch over the first H steps (each of ``--horizons``, from one rollout) give a central
finite difference ``d_r``, ``d_e`` (per unit of action). The same with ``eps/2`` gives a second
estimate, whose cosine with the first is the finite differences' own noise floor: over long
horizons contacts make the rollouts chaotic and the floor falls towards 0, so only horizons with
a high floor measure the critic; the critic's gradient also holds the effects beyond H.

Per checkpoint and horizon (one table row each, medians over the states [25 %, 75 % quantiles]):

- ``cos(grad Q_r, d_r)``, ``cos(grad Q_e, d_e)``: does the critic point where the simulator does?
  (Q_r: the twin's min, Q_e: the twin combination the run trained with, as the actor reads them;
  Q_e in env units, the checkpoint's energy scale undone.)
- ``|grad Q| / |d|``: the critic's gradient norm against the simulator's.
- ``FD floor``: cos(d(eps), d(eps/2)) for reward and energy.
- ``return along the energy direction``: the action direction PEGrad moves along for energy,
  ``u_E`` = ``-grad Q_e`` made orthogonal to ``grad Q_r`` (unit norm), measured by the simulator:
  ``cos(u_E, d_r)``. 0 is what the projection promises (no first-order change of the return); a
  negative value is return lost, in units of the steepest true ascent (``cos(grad Q_r, d_r)`` is
  the task direction's own share on the same scale).
- ``energy along the energy direction``: ``-cos(u_E, d_e)``: positive where moving along it really
  lowers the energy-to-go.
- ``pooled``: the same cosines of the states' vectors stacked into one (the action-gradient field
  over all the states, as a minibatch's actor gradient sums them; larger gradients weigh more).

The critics were trained for the stochastic policy. With ``--continuation mean`` (the default) the
rollouts follow the deterministic one, so part of any gap is that difference, not the critic's
error; ``--continuation sample`` follows the stochastic policy instead, with the same noise
sequence on every branch of a state (common random numbers), so the branches differ only by
the perturbed first action and where it leads. Actions are clipped to [-1, 1]; a
coordinate at the bound gets a one-sided difference.

``--refit K``: would an ensemble of task critics point better? K fresh task critics (the run's
architecture, new random initialisations) are fitted by TD on the checkpoint's replay buffer for
its saved policy and entropy coefficient (policy evaluation: ``--refit-steps`` Adam steps, the
target's value the min of two members drawn at random per minibatch, as REDQ's), and the same
states get ``cos(grad Q, d_r)`` for the mean of the K members, for the min of two of them (a twin
fitted as long, the control), and per member (median over the K); the saved twin's and the refit's
values at the states (medians) show whether the refit reached the saved critic's scale. If the
ensemble's errors are independent, its mean points better than a twin; if they are shared (the
same data and targets), it does not.
"""
from __future__ import annotations

import argparse
import importlib
import os
import sys
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))


SAC_SCRIPTS = ("sac_pegrad", "sac_lambda", "sac_pcgrad")


def load(path: str):
    """(module, args, learner, obs_stats, energy_scale, step, deterministic policy, replay buffer or
    None) of a run dir or checkpoint file, read as a resume reads it (run_harness: one-line errors,
    today's Args)."""
    import run_harness
    import sac_common

    ckpt = run_harness.load_checkpoint(path)
    script = ckpt.get("script") if isinstance(ckpt, dict) else None
    if script not in SAC_SCRIPTS:
        run_harness.fail(f"{path} was written by {script!r}; this check reads SAC checkpoints ({', '.join(SAC_SCRIPTS)})")
    run_harness.check_full(ckpt, path, script)  # the critics are in full checkpoints only
    mod = importlib.import_module(script)
    args = mod.Args(**run_harness._stored_args(mod.Args, ckpt["args"]))
    args.cuda = False
    agent = mod.Learner(args, ckpt["obs_dim"], ckpt["act_dim"], "cpu")
    agent.load_state_dict(ckpt)
    norm = sac_common.ObsNormalizer(ckpt["obs_dim"])
    norm.load_state_dict(ckpt["obs_rms"])
    scale = float(ckpt.get("energy_scale") or 1.0)
    act = mod.load_policy(ckpt)
    policy = lambda obs: act(obs)[0].astype(np.float64)  # noqa: E731  (one observation -> one action)
    return mod, args, agent, norm.torch_stats(), scale, int(ckpt.get("global_step", 0)), policy, ckpt.get("buffer")


def one_input(stats, obs, act):
    """One state and action as the critics read them: the normalised observation (1, obs_dim) and
    the action (1, act_dim), a leaf that takes a gradient."""
    import sac_common

    o = sac_common.normalize(torch.as_tensor(obs, dtype=torch.float32).reshape(1, -1), stats)
    return o, torch.as_tensor(act, dtype=torch.float32).reshape(1, -1).requires_grad_(True)


def critic_grads(mod, args, agent, stats, scale, obs, act):
    """grad_a of Q_r (twin min) and Q_e (the run's twin combination, env units) at (obs, act)."""
    o, a = one_input(stats, obs, act)
    q = agent.qf(o, a)[:, 0]
    q_r = torch.minimum(q[0], q[1])
    twin = getattr(mod, "energy_twin_value", None)  # sac_pegrad's --energy-twin; the baselines take the max
    q_e = scale * (twin(q[2], q[3], args.energy_twin) if twin else torch.maximum(q[2], q[3]))
    g_r = torch.autograd.grad(q_r, a, retain_graph=True)[0][0]
    g_e = torch.autograd.grad(q_e, a)[0][0]
    return g_r.double().numpy(), g_e.double().numpy()


def refit_task_critics(mod, args, agent, stats, buffer: dict, k: int, steps: int, seed: int, batch: int = 256):
    """``k`` fresh task critics (``mod``'s Encoder and EnsembleLinear, the run's sizes) fitted by TD on
    the replay buffer ``buffer`` (a checkpoint's, per key) for the saved actor and alpha; returns the
    ensemble, ``(obs_normalised, act) -> (k, B)``. The target's value: the min of two distinct members
    of the Polyak-averaged target ensemble, drawn per minibatch, minus alpha log pi (SAC's soft value)."""
    import copy

    from torch import nn

    import sac_common

    class Ensemble(nn.Module):
        def __init__(self):
            super().__init__()
            obs_dim, act_dim = buffer["obs"].shape[1], buffer["act"].shape[1]
            self.enc = mod.Encoder(k, obs_dim + act_dim, args.hidden_dim, args.critic_blocks, args.arch)
            self.head = mod.EnsembleLinear(k, args.hidden_dim, 1, "orthogonal")

        def forward(self, obs, act):
            x = torch.cat([obs, act], -1).unsqueeze(0).expand(k, -1, -1)
            return self.head(self.enc(x)).squeeze(-1)

    torch.manual_seed(seed)
    qf = Ensemble()
    target = copy.deepcopy(qf).requires_grad_(False)
    opt = torch.optim.Adam(qf.parameters(), lr=args.q_lr)
    alpha = float(agent.alpha_t)
    cols = {c: torch.as_tensor(buffer[c], dtype=torch.float32) for c in ("obs", "next_obs", "act", "rew", "term")}
    n_obs_all = sac_common.normalize(cols["obs"], stats)
    n_next_all = sac_common.normalize(cols["next_obs"], stats)
    size, gen = cols["obs"].shape[0], torch.Generator().manual_seed(seed)
    for _ in range(steps):
        idx = torch.randint(size, (batch,), generator=gen)
        pair = torch.randperm(k, generator=gen)[:2]
        o, o2, a = n_obs_all[idx], n_next_all[idx], cols["act"][idx]
        with torch.no_grad():
            a2, logp2 = agent.actor.sample(o2)
            v = target(o2, a2)[pair].min(0).values - alpha * logp2
            y = cols["rew"][idx].reshape(-1) + args.gamma * (1.0 - cols["term"][idx].reshape(-1)) * v
        loss = ((qf(o, a) - y) ** 2).mean(1).sum()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        with torch.no_grad():
            for p, pt in zip(qf.parameters(), target.parameters()):
                pt.lerp_(p, args.tau)
    return qf.requires_grad_(False)


def refit_grads(qf, stats, obs, act):
    """grad_a of each of the refit members at (obs, act): (k, act_dim), and the members' mean value."""
    o, a = one_input(stats, obs, act)
    with torch.enable_grad():
        q = qf(o, a)[:, 0]
        g = torch.stack([torch.autograd.grad(q[i], a, retain_graph=True)[0][0] for i in range(q.shape[0])])
    return g.double().numpy(), float(q.detach().mean())


@torch.no_grad()
def saved_task_value(agent, stats, obs, act) -> float:
    """The checkpoint's task twin's min at (obs, act) (the refit's values are read against it)."""
    q = agent.qf(*one_input(stats, obs, act))[:, 0]
    return float(torch.minimum(q[0], q[1]))


def twin_min_grad(qf, stats, obs, act):
    """grad_a of min(Q_0, Q_1) of the refit members at (obs, act), as SAC's actor reads a twin."""
    o, a = one_input(stats, obs, act)
    with torch.enable_grad():
        q = qf(o, a)[:2, 0].min()
        return torch.autograd.grad(q, a)[0][0].double().numpy()


def branch(env, state, first_action, policy, horizons, gamma: float):
    """Discounted reward and energy of ``first_action`` then ``policy``, from ``state``, over the
    first H steps for each H of ``horizons``: two arrays (an episode's end stops the sums). A
    policy with a ``reset()`` (a stochastic continuation) restarts its noise sequence first."""
    import envs

    env = envs.restore_env(env, state)
    if hasattr(policy, "reset"):
        policy.reset()
    hs = sorted(set(int(h) for h in horizons))
    rets, ens = [], []
    ret = en = 0.0
    disc, a, done = 1.0, first_action, False
    for t in range(1, hs[-1] + 1):
        if not done:
            obs, r, term, trunc, info = env.step(a)
            ret += disc * r
            en += disc * info["energy"]
            disc *= gamma
            done = term or trunc
            a = None if done else policy(obs)
        if t in hs:
            rets.append(ret)
            ens.append(en)
    order = [hs.index(int(h)) for h in horizons]
    return np.asarray(rets)[order], np.asarray(ens)[order]


def finite_differences(env, state, act, policy, eps, horizons, gamma):
    """Central differences of the discounted reward and energy in each action coordinate:
    two arrays (len(horizons), act_dim)."""
    d_r, d_e = np.zeros((len(horizons), act.size)), np.zeros((len(horizons), act.size))
    for j in range(act.size):
        hi, lo = act.copy(), act.copy()
        hi[j], lo[j] = min(act[j] + eps, 1.0), max(act[j] - eps, -1.0)
        (r1, e1), (r0, e0) = (branch(env, state, x, policy, horizons, gamma) for x in (hi, lo))
        d_r[:, j], d_e[:, j] = (r1 - r0) / (hi[j] - lo[j]), (e1 - e0) / (hi[j] - lo[j])
    return d_r, d_e


def cos(x, y) -> float:
    n = np.linalg.norm(x) * np.linalg.norm(y)
    return float(x @ y / n) if n > 0 else float("nan")


def ratio(x, y) -> float:
    n = np.linalg.norm(y)
    return float(np.linalg.norm(x) / n) if n > 0 else float("nan")


class SampledContinuation:
    """The stochastic policy, tanh(mean + std * noise), its noise from a generator that ``reset()``
    restarts at ``seed``: every branch of a state sees the same noise sequence."""

    def __init__(self, actor, stats, seed: int):
        self.actor, self.stats, self.seed = actor, stats, seed
        self.reset()

    def reset(self) -> None:
        self.rng = np.random.default_rng(self.seed)

    @torch.no_grad()
    def __call__(self, obs):
        import sac_common

        o = sac_common.normalize(torch.as_tensor(np.asarray(obs, np.float32)).reshape(1, -1), self.stats)
        mean, log_std = self.actor(o)
        x = mean[0].double().numpy() + log_std[0].exp().double().numpy() * self.rng.standard_normal(mean.shape[-1])
        return np.tanh(x)


def check(path: str, n_states: int, horizons, eps: float, seed: int, continuation: str = "mean",
          refit: int = 0, refit_steps: int = 50_000) -> dict:
    import envs
    import run_harness
    import sac_common

    mod, args, agent, stats, scale, step, policy, buffer = load(path)
    ens = None
    if refit:
        if not buffer:
            run_harness.fail(f"{path} holds no replay buffer (written with --no-checkpoint-buffer); --refit fits on it")
        ens = refit_task_critics(mod, args, agent, stats, buffer, refit, refit_steps, seed)
    del buffer
    env = sac_common.make_env(args, seed=seed)
    rng = np.random.default_rng(seed)

    rows = []
    for k in range(n_states):
        obs, _ = env.reset(seed=seed + k)
        for _ in range(int(rng.integers(100, 1000 - max(horizons)))):  # dm_control episodes: 1000 steps
            obs, _, term, trunc, _ = env.step(policy(obs))
            if term or trunc:
                obs, _ = env.reset()
        state, act = envs.env_state(env), policy(obs)
        g_r, g_e = critic_grads(mod, args, agent, stats, scale, obs, act)
        q_saved = saved_task_value(agent, stats, obs, act) if ens is not None else None
        cont = policy if continuation == "mean" else SampledContinuation(agent.actor, stats, seed + 7919 * k)
        fd_r, fd_e = finite_differences(env, state, act, cont, eps, horizons, args.gamma)
        fd_r2, fd_e2 = finite_differences(env, state, act, cont, eps / 2, horizons, args.gamma)
        env = envs.restore_env(env, state)
        u_r = g_r / max(np.linalg.norm(g_r), 1e-300)
        u_e = -(g_e - (g_e @ u_r) * u_r)
        u_e /= max(np.linalg.norm(u_e), 1e-300)
        g_k, q_k = refit_grads(ens, stats, obs, act) if ens is not None else (None, None)
        for i, h in enumerate(horizons):
            d_r, d_e = fd_r[i], fd_e[i]
            row = {"horizon": h, "cos_r": cos(g_r, d_r), "cos_e": cos(g_e, d_e),
                   "ratio_r": ratio(g_r, d_r), "ratio_e": ratio(g_e, d_e),
                   "floor_r": cos(d_r, fd_r2[i]), "floor_e": cos(d_e, fd_e2[i]),
                   "cost": cos(u_e, d_r), "energy_gain": -cos(u_e, d_e),
                   "vec": (g_r, g_e, d_r, d_e, u_e)}
            if g_k is not None:  # the refit ensemble: its mean, a twin (min of members 0, 1) and each member
                twin = twin_min_grad(ens, stats, obs, act)
                row.update(refit_mean=cos(g_k.mean(0), d_r), refit_twin=cos(twin, d_r), refit_q=q_k, saved_q=q_saved,
                           refit_member=float(np.median([cos(g, d_r) for g in g_k])),
                           refit_vec=(g_k.mean(0), twin, d_r))
            rows.append(row)
    env.close()
    return {"path": path, "env": args.env, "step": step, "horizons": list(horizons), "rows": rows,
            "continuation": continuation, "refit": (refit, refit_steps) if refit else None}


def q(vals) -> str:
    v = np.asarray([x for x in vals if np.isfinite(x)], float)
    if v.size == 0:
        return "–"
    a, b, c = np.quantile(v, [0.25, 0.5, 0.75])
    return f"{b:.2f} [{a:.2f}, {c:.2f}]"


def f2(x: float) -> str:
    return f"{x:.2f}" if np.isfinite(x) else "–"


def pooled(rows, i: int, j: int) -> float:
    """cos of the states' vectors ``i`` and ``j`` stacked (one action field over all states, as a
    batch's actor gradient sums them; states with larger gradients weigh more); nan-free rows only."""
    ok = [r["vec"] for r in rows if np.all(np.isfinite(r["vec"][i])) and np.all(np.isfinite(r["vec"][j]))]
    return cos(np.concatenate([v[i] for v in ok]), np.concatenate([v[j] for v in ok])) if ok else float("nan")


def table(results: list[dict], eps: float, continuation: str = "mean") -> str:
    head = ("| run | env | step | H | states | cos(∇Q_r, d_r) | cos(∇Q_e, d_e) | ‖∇Q_r‖/‖d_r‖ | ‖∇Q_e‖/‖d_e‖ "
            "| FD floor r | FD floor e | return along the energy direction | energy along the energy direction "
            "| pooled: cos(∇Q_r, d_r) | cos(∇Q_e, d_e) | return along the energy direction |")
    lines = [f"Critic action-gradients against finite differences of H-step discounted rollouts "
             f"(eps {eps}, {'deterministic' if continuation == 'mean' else 'stochastic'} continuation); "
             "medians over states [25 %, 75 %].", "", head,
             "|" + " --- |" * 16]
    for r in results:
        for h in r["horizons"]:
            rs = [x for x in r["rows"] if x["horizon"] == h]
            col = lambda k: [x[k] for x in rs]  # noqa: E731, B023
            lines.append(f"| {r['path']} | {r['env']} | {r['step']} | {h} | {len(rs)} | {q(col('cos_r'))} "
                         f"| {q(col('cos_e'))} | {q(col('ratio_r'))} | {q(col('ratio_e'))} | {q(col('floor_r'))} "
                         f"| {q(col('floor_e'))} | {q(col('cost'))} | {q(col('energy_gain'))} "
                         f"| {f2(pooled(rs, 0, 2))} | {f2(pooled(rs, 1, 3))} | {f2(pooled(rs, 4, 2))} |")
    refits = [r for r in results if r.get("refit")]
    if refits:
        lines += ["", "Refit task critics (`--refit`): K fresh members fitted on the checkpoint's buffer for its policy; "
                  "cos(∇Q, d_r), medians over states [25 %, 75 %], and pooled.", "",
                  "| run | env | H | K, steps | Q_r: saved twin, refit mean | saved twin | refit twin (min of 2) | refit mean of K "
                  "| refit member (median of K) | pooled: saved twin | refit twin | refit mean |", "|" + " --- |" * 12]
        for r in refits:
            for h in r["horizons"]:
                rs = [x for x in r["rows"] if x["horizon"] == h]
                col = lambda k: [x[k] for x in rs]  # noqa: E731, B023
                pool = lambda i: f2(cos(np.concatenate([x["refit_vec"][i] for x in rs]),  # noqa: E731, B023
                                        np.concatenate([x["refit_vec"][2] for x in rs])))
                vals = f"{np.median(col('saved_q')):.1f}, {np.median(col('refit_q')):.1f}"
                lines.append(f"| {r['path']} | {r['env']} | {h} | {r['refit'][0]}, {r['refit'][1]} | {vals} | {q(col('cos_r'))} "
                             f"| {q(col('refit_twin'))} | {q(col('refit_mean'))} | {q(col('refit_member'))} "
                             f"| {f2(pooled(rs, 0, 2))} | {pool(1)} | {pool(0)} |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("runs", nargs="+", help="run dirs (checkpoints/last.pt) or checkpoint files")
    p.add_argument("--states", type=int, default=16, help="on-policy states per checkpoint")
    p.add_argument("--horizons", type=int, nargs="+", default=[1, 10, 30, 100],
                   help="steps of each branch's discounted sums (one rollout of the longest gives all)")
    p.add_argument("--eps", type=float, default=0.05, help="action perturbation of the finite differences")
    p.add_argument("--continuation", choices=("mean", "sample"), default="mean",
                   help="how the policy continues after the perturbed action: deterministic, or sampled "
                        "with the same noise on every branch of a state")
    p.add_argument("--refit", type=int, default=0, metavar="K",
                   help="also fit K >= 2 fresh task critics on the checkpoint's replay buffer and compare their "
                        "mean's and a twin's gradients (0: no)")
    p.add_argument("--refit-steps", type=int, default=50_000, help="TD steps of the refit")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", help="also write the markdown table here")
    a = p.parse_args(argv)
    if a.states < 1 or not all(1 <= h <= 800 for h in a.horizons) or not 0 < a.eps <= 0.5:
        p.error("need --states >= 1, every --horizons in 1..800 (the state is drawn in a 1000-step episode), 0 < --eps <= 0.5")
    if a.refit == 1 or a.refit < 0 or a.refit_steps < 1:
        p.error("need --refit 0 (no refit) or K >= 2 (a twin is two of them), and --refit-steps >= 1")
    torch.set_num_threads(1)
    md = table([check(r, a.states, a.horizons, a.eps, a.seed, a.continuation, a.refit, a.refit_steps) for r in a.runs],
               a.eps, a.continuation)
    print(md)
    if a.out:
        os.makedirs(os.path.dirname(os.path.abspath(a.out)), exist_ok=True)
        Path(a.out).write_text(md)


if __name__ == "__main__":
    main()
