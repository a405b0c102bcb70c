"""Multi-objective SAC with a scalarised actor loss (the lambda baselines of Peri et al.).

One self-contained file, CleanRL style. Same agent as ``sac_pegrad.py``: a twin
task critic Q_r (clipped double-Q) and a twin energy critic Q_e predicting the
discounted energy cost. The actor minimises one scalarised loss

    L = E[alpha log pi - min(Q_r1, Q_r2) + lambda max(Q_e1, Q_e2)]

with a fixed trade-off ``--lam`` (the paper's grid: 0, 0.001, 0.01, 0.1, 0.5).
``--lam 0`` is the energy-unconstrained Base on dm_control (the energy critic
is still trained, so its value is logged). On the H1 tasks the paper's Base
also keeps HumanoidBench's own control penalty: ``--lam 0 --small-control``.

    python sac_lambda.py --env dog-run --lam 0.01

Design decisions as in ``sac_pegrad.py``: pessimistic max over the energy twin,
no entropy term in the energy target, energy critic in units of a constant
warm-up energy scale (Q_e = s * Q_net, so lambda multiplies energy in the env's
own units), bootstrapping through truncation, CleanRL's delayed actor updates.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass
from typing import Literal

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

import run_harness
import sac_common
from envs.energy import ENERGY_MODES
from sac_common import ObsNormalizer, ReplayBuffer, log_scalars, make_env, normalize, unflatten  # noqa: F401

SCRIPT = os.path.splitext(os.path.basename(__file__))[0]


@dataclass
class Args(sac_common.SacRunArgs):  # + seed, cuda, track, resume, compile, ...: run_harness.RunArgs, SacRunArgs
    exp_name: str = SCRIPT
    """the name of this experiment (part of the run directory name)"""

    # environment
    env: str = "dog-run"
    """env id of `envs.make_env` (dm_control `domain-task`, `h1-*`, ...)"""
    energy: Literal[ENERGY_MODES] = "abs_torque"
    """energy per step: `abs_torque` (sum |gear * actuator force|, the joint torque; the paper's), `abs_actuator_force` or `mech_power`"""
    small_control: bool = False
    """H1 tasks only: keep HumanoidBench's own `small_control` factor in the reward (the paper's Base)"""
    energy_weight: float = 1.0
    """uniform weight on every actuator's energy (e x weight); e.g. 100 for the energy-dominated regime check"""

    # algorithm (defaults: the paper's hyperparameter table)
    total_timesteps: int = 2_000_000
    """total environment steps"""
    buffer_size: int = 1_000_000
    """replay buffer capacity"""
    gamma: float = 0.99
    """discount factor"""
    tau: float = 0.005
    """target network smoothing coefficient"""
    batch_size: int = 256
    """minibatch size, sampled uniformly from the replay buffer"""
    learning_starts: int = 5_000
    """environment steps with uniform random actions before learning starts"""
    policy_lr: float = 3e-4
    """Adam learning rate of the actor"""
    q_lr: float = 1e-3
    """Adam learning rate of the critics (and of alpha with --autotune)"""
    policy_frequency: int = 2
    """actor update frequency (delayed: `policy_frequency` actor updates every `policy_frequency` steps)"""
    target_network_frequency: int = 1
    """target network update frequency (in critic updates)"""
    lam: float = 0.01
    """energy trade-off weight lambda >= 0 in the actor loss (paper grid: 0, 0.001, 0.01, 0.1, 0.5)"""
    alpha: float = 0.2
    """entropy coefficient: fixed with --no-autotune, else the initial value of the tuned one"""
    autotune: bool = True
    """automatic entropy tuning towards entropy -act_dim (LeanRL's default, which the paper built on)"""

    # networks
    arch: Literal["simba", "mlp"] = "simba"
    """network architecture: `simba` (pre-LN residual blocks, the paper's) or `mlp` (CleanRL's two ReLU layers)"""
    hidden_dim: int = 256
    """hidden width (the paper: 256 for DMC, 512 for HumanoidBench)"""
    actor_blocks: int = 1
    """SimBa residual blocks in the actor"""
    critic_blocks: int = 2
    """SimBa residual blocks in each critic"""
    obs_norm: bool = True
    """running observation normalisation (statistics updated while acting)"""

    # evaluation, logging, checkpoints
    eval_every: int = 100_000
    """evaluate the deterministic policy every this many env steps (0: never; always once at the end)"""
    eval_episodes: int = 50
    """episodes per evaluation (the paper: 50)"""
    log_every: int = 1_000
    """log losses every this many env steps"""
    print_every: int = 10_000
    """console status line every this many env steps"""
    checkpoint_every: int = 100_000
    """write `checkpoints/last.pt` (full training state) every this many env steps (0: only at the end)"""
    checkpoint_buffer: bool = True
    """store the replay buffer in `last.pt` (needed for an exact resume)"""


LOG_STD_MIN, LOG_STD_MAX = -5.0, 2.0


# ----------------------------------------------------------------------------- networks
class EnsembleLinear(nn.Module):
    """``n`` independent linear layers applied to ``(n, B, in)`` with one batched matmul."""

    def __init__(self, n: int, fin: int, fout: int, init: str):
        super().__init__()
        self.weight = nn.Parameter(torch.empty(n, fin, fout))
        self.bias = nn.Parameter(torch.zeros(n, 1, fout))
        for w in self.weight.data:  # per member, on (out, in) like nn.Linear
            wt = torch.empty(fout, fin)
            if init == "orthogonal":
                nn.init.orthogonal_(wt)
            else:  # He-normal for ReLU layers
                nn.init.kaiming_normal_(wt, nonlinearity="relu")
            w.copy_(wt.t())

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.baddbmm(self.bias, x, self.weight)


class EnsembleLayerNorm(nn.Module):
    def __init__(self, n: int, dim: int):
        super().__init__()
        self.weight = nn.Parameter(torch.ones(n, 1, dim))
        self.bias = nn.Parameter(torch.zeros(n, 1, dim))
        self.dim = dim

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.layer_norm(x, (self.dim,)) * self.weight + self.bias


class ResidualBlock(nn.Module):
    """SimBa block: ``x + Linear(4h->h)(ReLU(Linear(h->4h)(LayerNorm(x))))``."""

    def __init__(self, n: int, h: int):
        super().__init__()
        self.ln = EnsembleLayerNorm(n, h)
        self.fc1 = EnsembleLinear(n, h, 4 * h, "he")
        self.fc2 = EnsembleLinear(n, 4 * h, h, "he")

    def forward(self, x):
        return x + self.fc2(F.relu(self.fc1(self.ln(x))))


class Encoder(nn.Module):
    """``n`` encoders side by side: SimBa (Linear -> blocks -> LayerNorm) or CleanRL's MLP."""

    def __init__(self, n: int, fin: int, h: int, blocks: int, arch: str):
        super().__init__()
        if arch == "simba":
            layers = [EnsembleLinear(n, fin, h, "orthogonal")]
            layers += [ResidualBlock(n, h) for _ in range(blocks)]
            layers += [EnsembleLayerNorm(n, h)]
        else:
            layers = [EnsembleLinear(n, fin, h, "he"), nn.ReLU(), EnsembleLinear(n, h, h, "he"), nn.ReLU()]
        self.net = nn.Sequential(*layers)

    def forward(self, x):
        return self.net(x)


class Critics(nn.Module):
    """Four Q networks in one ensemble: members 0, 1 = task Q_r twin; 2, 3 = energy Q_e twin."""

    def __init__(self, obs_dim: int, act_dim: int, args: Args):
        super().__init__()
        self.enc = Encoder(4, obs_dim + act_dim, args.hidden_dim, args.critic_blocks, args.arch)
        self.head = EnsembleLinear(4, args.hidden_dim, 1, "orthogonal")

    def forward(self, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        """``obs`` (B, obs_dim); ``act`` (B, act_dim) or one per member (4, B, act_dim). Returns (4, B)."""
        if act.dim() == 2:
            act = act.unsqueeze(0).expand(4, -1, -1)
        x = torch.cat([obs.unsqueeze(0).expand(4, -1, -1), act], -1)
        return self.head(self.enc(x)).squeeze(-1)


class Actor(nn.Module):
    """Tanh-squashed Gaussian policy; actions in [-1, 1] (the envs' action space)."""

    def __init__(self, obs_dim: int, act_dim: int, args: Args):
        super().__init__()
        self.enc = Encoder(1, obs_dim, args.hidden_dim, args.actor_blocks, args.arch)
        self.mean = EnsembleLinear(1, args.hidden_dim, act_dim, "orthogonal")
        self.log_std = EnsembleLinear(1, args.hidden_dim, act_dim, "orthogonal")

    def forward(self, obs):
        x = self.enc(obs.unsqueeze(0))
        mean = self.mean(x)[0]
        log_std = torch.tanh(self.log_std(x)[0])
        log_std = LOG_STD_MIN + 0.5 * (LOG_STD_MAX - LOG_STD_MIN) * (log_std + 1)
        return mean, log_std

    def sample(self, obs):
        mean, log_std = self(obs)
        std = log_std.exp()
        x = mean + std * torch.randn_like(mean)
        y = torch.tanh(x)
        log_prob = (-0.5 * ((x - mean) / std).pow(2) - log_std - 0.5 * np.log(2 * np.pi)).sum(-1)
        log_prob = log_prob - torch.log(1 - y.pow(2) + 1e-6).sum(-1)
        return y, log_prob

    def act(self, obs):
        return torch.tanh(self(obs)[0])


def load_policy(ckpt: dict, device="cpu"):
    """Deterministic policy ``obs (N, obs_dim) -> action (N, act_dim)`` from a checkpoint dict."""
    return sac_common.load_policy(ckpt, Args, Actor, device)


def actor_gradient(actor: Actor, qf: Critics, n_obs: torch.Tensor, alpha: float, energy_scale: float,
                   lam: float, params):
    """Flat gradient of ``L = E[alpha log pi - min Q_r + lam * max Q_e]`` (critic weights get none)."""
    a, logp = actor.sample(n_obs)
    q = qf(n_obs, a)
    q_r, q_e = torch.min(q[0], q[1]), torch.max(q[2], q[3])
    loss = (alpha * logp - q_r + lam * energy_scale * q_e).mean()
    grads = torch.autograd.grad(loss, params)
    with torch.no_grad():
        loss_r = (alpha * logp - q_r).mean()
        loss_e = (alpha * logp + energy_scale * q_e).mean()
    return torch.cat([g.reshape(-1) for g in grads]), loss.detach(), loss_r, loss_e, logp.detach()


# ----------------------------------------------------------------------------- training
class Learner(sac_common.SacLearner):
    """The networks, optimisers and entropy coefficient (sac_common.SacLearner) with this file's nets."""

    def __init__(self, args: Args, obs_dim: int, act_dim: int, device):
        super().__init__(args, obs_dim, act_dim, device, Actor, Critics)


def update_critics(L: Learner, data: dict, stats) -> dict:
    """One TD step of the four critics on the batch; returns the logged values."""
    args, alpha, energy_scale = L.args, L.alpha_t, L.energy_scale
    n_obs, n_next = normalize(data["obs"], stats), normalize(data["next_obs"], stats)
    with torch.no_grad():
        next_a, next_logp = L.actor.sample(n_next)
        qt = L.qf_target(n_next, next_a)
        not_done = 1.0 - data["term"]
        target_r = data["rew"] + args.gamma * not_done * (torch.min(qt[0], qt[1]) - alpha * next_logp)
        target_e = data["energy"] / energy_scale + args.gamma * not_done * torch.max(qt[2], qt[3])
        targets = torch.stack([target_r, target_r, target_e, target_e])
    q = L.qf(n_obs, data["act"])
    per_member = ((q - targets) ** 2).mean(1)
    loss = per_member.sum()
    grads = torch.autograd.grad(loss, L.q_params)
    ok = sac_common.all_finite(grads, loss)  # a NaN/inf loss or gradient skips the step (no host sync)
    sac_common.adam_apply(L.q_optimizer, L.q_params, grads, ok)
    L.skipped.add_((~ok).long())
    q_vals = q.detach().mean(1)
    return {**{f"losses/{n}": per_member[i].detach() for i, n in enumerate(("qf1_loss", "qf2_loss", "qfe1_loss", "qfe2_loss"))},
            "losses/qf_r_values": q_vals[:2].mean(), "losses/qf_e_values": energy_scale * q_vals[2:].mean()}


def update_actor(L: Learner, data: dict, stats) -> dict:
    """Scalarised loss, one gradient, handed to Adam; then alpha (--autotune)."""
    args, n_obs = L.args, normalize(data["obs"], stats)
    # ALGO LOGIC: the scalarised actor loss L_R + lambda (L_E - alpha log pi), one gradient, the step
    g, loss, loss_r, loss_e, logp = actor_gradient(L.actor, L.qf, n_obs, L.alpha_t, L.energy_scale, args.lam,
                                                   L.actor_params)
    grads = unflatten(L.actor_params, g)
    ok = sac_common.all_finite(grads)
    sac_common.adam_apply(L.actor_optimizer, L.actor_params, grads, ok)
    if args.autotune:
        alpha_loss = (-L.log_alpha.exp() * (logp + L.target_entropy)).mean()
        grad_alpha = torch.autograd.grad(alpha_loss, [L.log_alpha])
        ok_alpha = sac_common.all_finite(grad_alpha, alpha_loss)
        sac_common.adam_apply(L.a_optimizer, [L.log_alpha], grad_alpha, ok_alpha)
        ok = ok & ok_alpha
        L.refresh_alpha()
    L.skipped.add_((~ok).long())
    return {"losses/actor_loss": loss, "losses/actor_loss_task": loss_r, "losses/actor_loss_energy": loss_e}


def main(args: Args) -> None:
    args, ckpt = run_harness.resume_args(args, SCRIPT)
    sac_common.validate(args, finite_non_negative=("lam",))
    run_harness.seed_everything(args.seed, args.torch_deterministic)
    device = run_harness.pick_device(args.cuda)
    env = make_env(args, seed=args.seed)
    obs_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]
    L = Learner(args, obs_dim, act_dim, device)
    obs_rms = ObsNormalizer(obs_dim, args.obs_norm, device)
    rb = ReplayBuffer(args.buffer_size, obs_dim, act_dim, device)  # memory is touched only as it fills (CPU)
    rng = np.random.default_rng(args.seed)  # warm-up actions
    s = {"global_step": 0, "energy_scale": None, "best_eval": -np.inf, "skipped_updates": 0, "physics_resets": 0}
    obs, _ = env.reset(seed=args.seed)
    if ckpt is not None:
        env, obs, s = sac_common.restore(ckpt, L, obs_rms, rb, rng, env, s)
    writer = run_harness.open_run(args, f"runs/{args.env}__{args.exp_name}__{args.seed}__{int(time.time())}",
                                  s["global_step"], ckpt is not None, device)
    progress = sac_common.make_progress(args, s["global_step"], device)
    stager, stats = sac_common.Stager(obs_dim, act_dim, device), obs_rms.torch_stats()
    stager.put_obs(obs)
    critic_step, actor_step = sac_common.make_steps(args, L, rb, stats, update_critics, update_actor)
    if s["energy_scale"] is not None:
        L.energy_scale.fill_(s["energy_scale"])

    def checkpoint(path: str, full: bool, obs) -> None:  # the loop's state comes in as arguments
        sac_common.save_checkpoint(path, full, SCRIPT, args, s, L, obs_rms, rb, rng, env, obs)

    start_time, logs, diag = time.time(), {}, {}
    if s["global_step"] >= args.learning_starts:
        progress.mark("learning")
    for global_step in range(s["global_step"], args.total_timesteps):
        obs_rms.update(stager.obs)
        if global_step < args.learning_starts:
            action = rng.uniform(-1.0, 1.0, act_dim).astype(np.float32)
        else:
            with torch.no_grad():
                action = stager.action(L.actor.sample(normalize(stager.obs.unsqueeze(0), stats))[0])
        obs = sac_common.env_step(env, action, obs, stager, rb, writer, progress, s, global_step)

        # ALGO LOGIC: critic step every env step, delayed actor steps, target networks
        if global_step >= args.learning_starts:
            if s["energy_scale"] is None:
                s["energy_scale"] = max(float(rb.energy[:rb.size].mean()), 1e-6)
                L.energy_scale.fill_(s["energy_scale"])
                progress.mark("learning")
            logs.update(critic_step())
            if global_step % args.policy_frequency == 0:
                for _ in range(args.policy_frequency):
                    logs.update(actor_step())
            if global_step % args.target_network_frequency == 0:
                with torch.no_grad():
                    torch._foreach_lerp_(L.target_params, L.q_params, args.tau)
            if global_step % args.log_every == 0:
                sps = int((global_step + 1 - progress.start) / (time.time() - start_time))
                log_scalars(writer, global_step, logs, diag, L, s, sps)

        step = s["global_step"] = global_step + 1
        progress.update(step)
        if (args.eval_every and step % args.eval_every == 0) or step == args.total_timesteps:
            ev = sac_common.evaluate(L.actor, stats, args, device, make_env, L.qf, s["energy_scale"])
            for k, v in ev.items():
                writer.add_scalar(f"eval/{k}", v, step)
            progress.write(f"eval step={step} return={ev['return']:.2f} energy/step={ev['energy_per_step']:.3f}")
            if ev["return"] > s["best_eval"]:
                s["best_eval"] = ev["return"]
                checkpoint(os.path.join(args.run_dir, "checkpoints", "best.pt"), False, obs)
        if (args.checkpoint_every and step % args.checkpoint_every == 0) or step == args.total_timesteps:
            checkpoint(os.path.join(args.run_dir, "checkpoints", "last.pt"), True, obs)

    env.close()
    progress.close()
    writer.close()
    run_harness.mark_done(args.run_dir, args.total_timesteps)
    print(f"done: {args.run_dir}")


if __name__ == "__main__":
    run_harness.run_script(main, Args)
