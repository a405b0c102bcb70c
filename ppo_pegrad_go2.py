"""PPO + AMP + PEGrad for the Unitree Go2 standing-and-walking (SaW) task, CleanRL style.

The paper's Sim2Real setting (Section 4.2; Appendix "Multi-Objective PPO" and "AMP + PPO
Training") in simulation: a velocity-tracking Go2 controller trained with PPO on the batched
MuJoCo simulator ``envs.go2.Go2VecEnv``, an adversarial motion prior (AMP) for natural gaits,
and one of four ways of handling the energy objective (``--method``):

* ``pegrad``       two value functions (task return incl. style, discounted energy); the gradients of
                   the task surrogate g_R and of the energy surrogate g_E over the flattened
                   policy parameters are combined by Algorithm 1 (project g_E orthogonal to
                   g_R, rescale to at most ||g_R||, step along g_R + g_E_perp). No torque penalty.
* ``lambda``       two value functions, one scalarised advantage A_r - lam * A_e (Appendix "MO-PPO").
* ``penalty``      the paper's AMP+PPO baseline: one value function, torque penalty
                   -w ||tau||^2 in the reward (``--torque-penalty w``, paper 0.0002; 0 = lambda 0).
* ``pegrad-chain`` beyond the paper (its future work): ordered objectives task > style > energy,
                   each with its own value function; every lower gradient is Gram-Schmidt-projected
                   orthogonal to the span of all higher ones and rescaled to at most the norm
                   of the highest.

The actor and the critic are separate networks (the projection touches only the policy's
parameters); the critic is one MLP trunk with a value head per objective (``--separate-critics``:
one MLP per objective). Every objective gets its own GAE (truncation bootstraps from
``info["final_obs"]``, termination does not), its own advantage normalisation and its own
clipped surrogate.

    python ppo_pegrad_go2.py --method pegrad                      # train (paper's settings)
    python ppo_pegrad_go2.py --resume runs/<dir>                  # continue a run exactly
    python ppo_pegrad_go2.py --resume runs/<dir> --export --total-timesteps 0   # export only

Numbers: PPO hyperparameters from legged_gym / rsl_rl (Rudin et al. 2022, BSD-3): lr 1e-3 with
the adaptive KL schedule (desired KL 0.01), 24 steps x 4096 envs, 5 epochs x 4 minibatches,
clip 0.2, entropy 0.01, value coefficient 1, grad-norm 1, actor/critic MLPs 512-256-128 ELU,
initial action std 1. Reward weights and AMP numbers from the paper's Appendix table
(style x0.4, torque -0.0002). Discriminator recipe (BCE, demo = 1 / policy = 0, gradient
penalty 5 on demonstration samples) from IsaacGymEnvs' AMP (NVIDIA, BSD-3). Code written here.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import math
import os
import pickle
import random
import sys
import time
from dataclasses import asdict, dataclass, field, fields
from typing import Optional

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from envs.energy import ENERGY_MODES

SCRIPT = "ppo_pegrad_go2"
ENV_ID = "go2-saw"
METHODS = ("pegrad", "lambda", "penalty", "pegrad-chain")
ENV_BACKENDS = ("rollout", "loop", "warp")
PAPER_TORQUE_WEIGHT = 0.0002  # the paper's torque-penalty weight (Appendix table)


@dataclass
class Args:
    # ---- experiment -------------------------------------------------------------------------
    exp_name: str = SCRIPT
    """name of this experiment (part of the default run dir)"""
    seed: int = 1
    """seed of the experiment (torch, numpy, the simulator, the demonstration sampler)"""
    torch_deterministic: bool = True
    """set `torch.backends.cudnn.deterministic` (CleanRL; CPU runs are deterministic anyway)"""
    cuda: bool = True
    """use CUDA for the networks when it is available (the C simulator backends run on the CPU)"""
    device: Optional[str] = None
    """torch device of the networks and of the warp simulator backend (cuda, cpu; default: cuda if available and --cuda)"""
    env_backend: str = "rollout"
    """simulator backend: rollout | loop (C MuJoCo on the CPU, numpy) | warp (MuJoCo Warp on --device; the rollout stays on the device)"""
    run_dir: Optional[str] = None
    """run directory (default runs/{env}__{exp_name}__{seed}__{int(time)})"""
    resume: Optional[str] = None
    """a run directory: continue it from its checkpoints/last.pt (flags given on the command line override the stored ones)"""
    checkpoint_every: int = 5_000_000
    """write checkpoints/last.pt every this many env steps (and always at the end)"""
    eval_every: int = 20_000_000
    """run the evaluation protocols (standing, walking, return) every this many env steps and at the end (0: never)"""
    eval_episodes: int = 8
    """robots evaluated in parallel in each protocol (and episodes of the return evaluation)"""
    export: bool = False
    """at the end, export the policy (TorchScript, ONNX if available, JSON of the deployment constants) to {run_dir}/export"""
    num_threads: int = 0
    """torch CPU threads (0: leave torch's default)"""
    env_threads: Optional[int] = None
    """simulator threads (mujoco.rollout; default min(cpu count, num_envs))"""
    # ---- environment ------------------------------------------------------------------------
    energy: str = "abs_torque"
    """energy objective: abs_torque (sum |tau|, the paper's) or mech_power (sum |tau * qd|)"""
    domain_randomization: bool = True
    """friction / mass / push randomisation in the training simulator"""
    obs_noise: bool = True
    """uniform observation noise in the training simulator"""
    demo_path: Optional[str] = None
    """AMP demonstration .npz (default: the one shipped with envs.go2)"""
    # ---- method -----------------------------------------------------------------------------
    method: str = "pegrad"
    """pegrad | lambda | penalty | pegrad-chain"""
    lam: float = 0.01
    """lambda method only: A = A_r - lam * A_e, with A_e the advantage of dt * energy (energy weighted like the env's reward terms, as a penalty -lam * dt * energy would be)"""
    torque_penalty: float = PAPER_TORQUE_WEIGHT
    """penalty method only: weight w of the reward term -w * ||tau||^2 (paper 0.0002; 0 gives the lambda=0 baseline)"""
    energy_scale: float = 1e-3
    """energy is multiplied by this before it reaches the energy critic (keeps value targets O(1); advantages are normalised anyway)"""
    # ---- PPO (CleanRL flag names, legged_gym values) ----------------------------------------
    total_timesteps: int = 10_000 * 4096 * 24
    """total env steps (the paper: 10k iterations of 4096 envs x 24 steps)"""
    learning_rate: float = 1e-3
    """Adam learning rate of the actor and the critics"""
    anneal_lr: bool = False
    """linear learning-rate annealing (CleanRL); off in legged_gym, which adapts it to the KL"""
    desired_kl: float = 0.01
    """adaptive KL learning-rate schedule of legged_gym (lr / 1.5 if KL > 2x, x 1.5 if KL < 1/2 x); 0 disables"""
    num_envs: int = 4096
    """parallel simulated robots"""
    num_steps: int = 24
    """steps per env per rollout"""
    gamma: float = 0.99
    """discount factor (task, style and energy)"""
    gae_lambda: float = 0.95
    """lambda of generalised advantage estimation"""
    num_minibatches: int = 4
    """minibatches per epoch"""
    update_epochs: int = 5
    """epochs over each rollout"""
    norm_adv: bool = True
    """normalise each objective's advantages (per minibatch) before its surrogate"""
    clip_coef: float = 0.2
    """surrogate clipping coefficient"""
    clip_vloss: bool = True
    """clipped value loss (as in PPO's paper / rsl_rl)"""
    ent_coef: float = 0.01
    """entropy bonus (part of the task objective)"""
    vf_coef: float = 1.0
    """value-loss coefficient"""
    max_grad_norm: float = 1.0
    """global gradient-norm clip of the actor update and of the critics"""
    target_kl: Optional[float] = None
    """stop the epochs early above this approximate KL (CleanRL; None: never)"""
    actor_hidden: tuple[int, ...] = (512, 256, 128)
    """hidden sizes of the actor MLP (ELU)"""
    critic_hidden: tuple[int, ...] = (512, 256, 128)
    """hidden sizes of the critic MLP (ELU)"""
    separate_critics: bool = False
    """one independent critic MLP per objective instead of one trunk with a value head per objective"""
    init_noise_std: float = 1.0
    """initial action standard deviation (state-independent, learned)"""
    norm_obs: bool = True
    """running mean/std observation normaliser (part of the exported policy)"""
    # ---- AMP ----------------------------------------------------------------------------------
    style_coef: float = 0.4
    """weight of the AMP style reward (paper 0.4)"""
    style_eps: float = 1e-4
    """epsilon of the style reward -log(max(1 - sigmoid(logit), eps))"""
    disc_hidden: tuple[int, ...] = (1024, 256)
    """hidden sizes of the discriminator MLP (ELU; paper 1024, 256)"""
    disc_learning_rate: float = 1e-4
    """Adam learning rate of the discriminator"""
    disc_grad_penalty: float = 5.0
    """weight of the gradient penalty E||d logit / d x||^2 on demonstration samples"""
    disc_batch_size: int = 2048
    """policy transitions (and as many demonstration pairs) per discriminator step; one step per PPO minibatch"""
    # ---- evaluation protocols (Section 4.2) ---------------------------------------------------
    stand_burnin_s: float = 2.0
    """standing: seconds of zero command before the measurement"""
    stand_seconds: float = 20.0
    """standing: measured seconds at zero command"""
    walk_speed: float = 0.5
    """walking: forward command (m/s)"""
    walk_distance: float = 3.66
    """walking: distance to cover (m, 12 ft)"""
    walk_startup_s: float = 1.0
    """walking: start-up seconds after the command switches on, not measured"""
    walk_slowdown_s: float = 1.0
    """walking: slow-down seconds at zero command after the distance, not measured"""


# ============================================================================================
# Pure pieces: GAE, style reward, projections (no env needed; tested in tests/test_ppo_go2.py)
# ============================================================================================

def gae(rewards, values, next_values, terminated, truncated, gamma: float, lam: float):
    """Generalised advantage estimation with truncation handled by bootstrapping.

    rewards, values, next_values: (T, N) or (T, N, K) (K objectives at once).
    ``next_values[t]`` is V(s_{t+1}) of the SAME episode: the critic on ``info["final_obs"]``
    where the episode ended at t (truncation), else on the next observation.
    terminated, truncated: (T, N) bool.
    A termination cuts the bootstrap (the value of a terminal state is 0); a truncation keeps
    it; either stops the recursion (the next step belongs to a new episode).
    Returns (advantages, returns = advantages + values).
    """
    term = terminated.to(rewards.dtype)
    done = (terminated | truncated).to(rewards.dtype)
    if rewards.dim() == 3:
        term, done = term.unsqueeze(-1), done.unsqueeze(-1)
    adv = torch.zeros_like(rewards)
    last = torch.zeros_like(rewards[0])
    for t in range(rewards.shape[0] - 1, -1, -1):
        delta = rewards[t] + gamma * next_values[t] * (1.0 - term[t]) - values[t]
        last = delta + gamma * lam * (1.0 - done[t]) * last
        adv[t] = last
    return adv, adv + values


def bootstrap_values(values, final_values, last_values, dones):
    """next_values for :func:`gae`: next_values[t] = final_values[t] (the critic on
    ``info["final_obs"]``) where the episode ended at step t, else values[t + 1]; for the last
    step values[T] = last_values (the critic on the observation after the rollout).
    values, final_values: (T, N[, K]); last_values: (N[, K]); dones: (T, N) bool."""
    nxt = torch.cat([values[1:], last_values.unsqueeze(0)], 0)
    d = dones if values.dim() == 2 else dones.unsqueeze(-1)
    return torch.where(d, final_values, nxt)


def style_reward(logits: torch.Tensor, eps: float = 1e-4) -> torch.Tensor:
    """AMP style reward of the paper: -log(max(1 - sigmoid(logit), eps)) (unscaled).

    Computed as softplus(logit) = -log(1 - sigmoid(logit)) (exact and stable), capped at
    -log(eps), which is the same as taking max(1 - sigmoid, eps) inside the log.
    """
    return torch.minimum(F.softplus(logits), torch.full_like(logits, -math.log(eps)))


def pegrad_project(g_r: torch.Tensor, g_e: torch.Tensor, eps: float = 1e-300):
    """Algorithm 1 (PEGrad), branch-free: returns (update, g_e_perp, diagnostics).

    g_e_perp = g_e - (g_r.g_e / g_r.g_r) g_r, rescaled by min(1, ||g_r|| / ||g_e_perp||);
    update = g_r + g_e_perp. Written with clamp/addcmul only (no .item(), no Python branch on a
    tensor), so it runs under torch.compile / CUDA graphs. The arithmetic runs in float64, whose
    range holds the squares of any float32 gradient, so huge, tiny or very unequal norms neither
    overflow nor underflow; results come back in the input dtype (the same numerics as
    ``sac_pegrad.pegrad_project``, and the same shared tests in tests/test_projection.py).
    Zero gradients are safe and finite: g_r = 0 gives g_e_perp = 0 (its norm is bounded by
    ||g_r|| = 0) and update = 0; g_e = 0 gives update = g_r. ``eps`` only guards divisions.
    Diagnostics (0-dim tensors): cos_gr_ge, norm_gr, norm_ge, norm_ge_perp (after rescaling),
    rescaled (1.0 where the rescale was active).
    """
    r = g_r.to(torch.float64, copy=True)
    perp = g_e.to(torch.float64, copy=True)  # becomes g_e_perp in place
    rr, ee, re = r @ r, perp @ perp, r @ perp
    perp.addcmul_(r, -re / rr.clamp_min(eps))
    n_r, n_e, n_p = rr.sqrt(), ee.sqrt(), torch.linalg.vector_norm(perp)
    scale = torch.clamp(n_r / n_p.clamp_min(eps), max=1.0)
    perp.mul_(scale)
    update = r.add_(perp)
    diag = {
        "cos_gr_ge": re / (n_r * n_e).clamp_min(eps),
        "norm_gr": n_r,
        "norm_ge": n_e,
        "norm_ge_perp": scale * n_p,
        "rescaled": (n_p > n_r).double(),
    }
    dtype = g_r.dtype
    return update.to(dtype), perp.to(dtype), {k: v.to(dtype) for k, v in diag.items()}


def chain_project(grads: torch.Tensor, eps: float = 1e-12, rel_tol: float = 1e-5):
    """Ordered-objective PEGrad (``pegrad-chain``), branch-free: returns (update, perps, diag).

    grads: (K, P), row 0 the highest-priority objective. For k >= 1, g_k is projected (modified
    Gram-Schmidt, two passes) orthogonal to span(g_0, ..., g_{k-1}) and rescaled to norm at most
    ||g_0||; update = g_0 + sum_k perp_k. For K = 2 this is :func:`pegrad_project`.
    A higher gradient that is (numerically) in the span of the ones above it (residual below
    rel_tol * its norm) adds no new basis direction; a zero g_0 gives update = 0 (all perps are
    bounded by ||g_0|| = 0). The loop is over the static K, never over tensor values.
    diag: norms (K,), cos_to_top (K,), perp_norms (K,), rescaled (K,) (entry 0 unused = 0).
    """
    K = grads.shape[0]
    g0 = grads[0]
    n0 = g0.norm()
    zero = torch.zeros_like(g0)
    basis = [torch.where(n0 > eps, g0 / n0.clamp_min(eps), zero)]
    update = g0.clone()
    perps, perp_norms, rescaled = [zero], [torch.zeros_like(n0)], [torch.zeros_like(n0)]
    for k in range(1, K):
        g = grads[k]
        perp = g
        for _ in range(2):  # "twice is enough" re-orthogonalisation
            for u in basis:
                perp = perp - torch.dot(u, perp) * u
        npk = perp.norm()
        scale = (n0 / npk.clamp_min(eps)).clamp(max=1.0)
        update = update + scale * perp
        perps.append(scale * perp)
        perp_norms.append(npk * scale)
        rescaled.append((npk > n0).to(g0.dtype))
        keep = npk > (rel_tol * g.norm() + eps)
        basis.append(torch.where(keep, perp / npk.clamp_min(eps), zero))
    norms = grads.norm(dim=1)
    diag = {
        "norms": norms,
        "cos_to_top": (grads @ g0) / (norms * n0).clamp_min(eps * eps),
        "perp_norms": torch.stack(perp_norms),
        "rescaled": torch.stack(rescaled),
    }
    return update, torch.stack(perps), diag


# ============================================================================================
# Networks
# ============================================================================================

def mlp(inp: int, hidden, out: int, out_gain: float = 1.0) -> nn.Sequential:
    layers, d = [], inp
    for h in hidden:
        lin = nn.Linear(d, h)
        nn.init.orthogonal_(lin.weight, math.sqrt(2))
        nn.init.zeros_(lin.bias)
        layers += [lin, nn.ELU()]
        d = h
    last = nn.Linear(d, out)
    nn.init.orthogonal_(last.weight, out_gain)
    nn.init.zeros_(last.bias)
    layers.append(last)
    return nn.Sequential(*layers)


class RunningMeanStd(nn.Module):
    """Running mean/variance (parallel Welford; count starts at 1e-4), as buffers."""

    def __init__(self, dim: int, clip: float = 10.0):
        super().__init__()
        self.register_buffer("mean", torch.zeros(dim, dtype=torch.float64))
        self.register_buffer("var", torch.ones(dim, dtype=torch.float64))
        self.register_buffer("count", torch.tensor(1e-4, dtype=torch.float64))
        self.clip = clip

    @torch.no_grad()
    def update(self, x: torch.Tensor) -> None:
        x = x.to(torch.float64).reshape(-1, self.mean.shape[0])
        b_mean, b_var, b = x.mean(0), x.var(0, unbiased=False), x.shape[0]
        delta, tot = b_mean - self.mean, self.count + b
        m2 = self.var * self.count + b_var * b + delta.pow(2) * self.count * b / tot
        self.mean.add_(delta * b / tot)
        self.var.copy_(m2 / tot)
        self.count.copy_(tot)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = (x - self.mean.to(x.dtype)) / torch.sqrt(self.var.to(x.dtype) + 1e-8)
        return y.clamp(-self.clip, self.clip)


class Actor(nn.Module):
    """Gaussian policy: MLP mean, state-independent learned log-std."""

    def __init__(self, obs_dim: int, act_dim: int, hidden, init_std: float = 1.0):
        super().__init__()
        self.mean = mlp(obs_dim, hidden, act_dim, out_gain=0.01)
        self.log_std = nn.Parameter(torch.full((act_dim,), math.log(init_std)))

    def dist(self, obs: torch.Tensor) -> torch.distributions.Normal:
        mu = self.mean(obs)
        return torch.distributions.Normal(mu, self.log_std.exp().expand_as(mu))


class Critics(nn.Module):
    """Value functions of the K objectives: (B, obs) -> (B, K).

    Default: one MLP trunk with K linear value heads (a critic costs the same for one objective
    or three); ``separate=True``: K independent MLPs. Either way the critics share nothing with
    the actor, so the projection touches only the policy's parameters.
    """

    def __init__(self, obs_dim: int, hidden, k: int, separate: bool = False):
        super().__init__()
        self.nets = nn.ModuleList([mlp(obs_dim, hidden, 1) for _ in range(k)] if separate else [mlp(obs_dim, hidden, k)])

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return torch.cat([n(obs) for n in self.nets], dim=-1)


class Discriminator(nn.Module):
    """AMP discriminator on (s, s') transitions of the 24-dim proprioception; one logit (real)."""

    def __init__(self, amp_dim: int, hidden, mean: torch.Tensor, std: torch.Tensor):
        super().__init__()
        self.net = mlp(2 * amp_dim, hidden, 1)
        self.register_buffer("mean", mean.float())  # fixed normaliser, fitted on the demonstrations
        self.register_buffer("std", std.float())

    def forward(self, s: torch.Tensor, s_next: torch.Tensor) -> torch.Tensor:
        return self.net(self.normalize(torch.cat([s, s_next], -1))).squeeze(-1)

    def normalize(self, x: torch.Tensor) -> torch.Tensor:
        return (x - self.mean) / self.std

    def logits_normalized(self, xn: torch.Tensor) -> torch.Tensor:
        return self.net(xn).squeeze(-1)


def discriminator_loss(disc: Discriminator, demo_s, demo_s2, pol_s, pol_s2, gp_coef: float):
    """BCE (demo = 1, policy = 0) + gp_coef * E_demo ||d logit / d x||^2 (x = normalised input).

    Returns (loss, diagnostics dict of 0-dim tensors: bce, grad_penalty, acc_demo, acc_policy).
    """
    xd = disc.normalize(torch.cat([demo_s, demo_s2], -1)).detach().requires_grad_(True)
    ld = disc.logits_normalized(xd)
    lp = disc(pol_s, pol_s2)
    bce = F.binary_cross_entropy_with_logits(ld, torch.ones_like(ld)) + \
        F.binary_cross_entropy_with_logits(lp, torch.zeros_like(lp))
    (grad,) = torch.autograd.grad(ld.sum(), xd, create_graph=True)
    gp = grad.pow(2).sum(-1).mean()
    loss = bce + gp_coef * gp
    diag = {"bce": bce.detach(), "grad_penalty": gp.detach(),
            "acc_demo": (ld > 0).float().mean().detach(), "acc_policy": (lp < 0).float().mean().detach()}
    return loss, diag


# ============================================================================================
# Methods: objectives, signs, critics
# ============================================================================================

def objectives(method: str) -> tuple[str, ...]:
    """Objectives with a critic, in priority order (row 0 of the projection is the top)."""
    return {"pegrad": ("task", "energy"), "lambda": ("task", "energy"),
            "penalty": ("task",), "pegrad-chain": ("task", "style", "energy")}[method]


def objective_rewards(method: str, task_r, style_r, energy, torque_term, args) -> torch.Tensor:
    """(T, N, K) per-objective rewards. task_r: env reward (no torque penalty); style_r: scaled
    style reward; energy: per-step energy; torque_term: the env's -||tau||^2 at weight 1."""
    if method == "penalty":
        return (task_r + style_r + args.torque_penalty * torque_term).unsqueeze(-1)
    e = energy * args.energy_scale
    if method == "pegrad-chain":
        return torch.stack([task_r, style_r, e], -1)
    return torch.stack([task_r + style_r, e], -1)


def scalarised_advantage(adv: torch.Tensor, lam: float, reward_dt: float, energy_scale: float) -> torch.Tensor:
    """``lambda`` method: A_r - lam * A_e (Appendix "Multi-Objective PPO").

    adv (..., 2) = (task advantage, advantage of energy * energy_scale). The energy is weighted
    like every env reward term (x dt) and in its own units, so by the linearity of GAE this is
    exactly the advantage of the penalised reward r - lam * dt * e (tested)."""
    return adv[..., 0] - lam * reward_dt * adv[..., 1] / energy_scale


def validate(args: Args) -> None:
    """One-line errors for bad command-line input (raised after parsing)."""
    def bad(msg):
        raise SystemExit(f"error: {msg}")
    if args.method not in METHODS:
        bad(f"unknown --method {args.method!r}; valid choices: {', '.join(METHODS)}")
    if args.energy not in ENERGY_MODES:
        bad(f"unknown --energy {args.energy!r}; valid choices: {', '.join(ENERGY_MODES)}")
    if args.env_backend not in ENV_BACKENDS:
        bad(f"unknown --env-backend {args.env_backend!r}; valid choices: {', '.join(ENV_BACKENDS)}")
    if args.device is not None and args.device.split(":")[0] not in ("cuda", "cpu"):
        bad(f"unknown --device {args.device!r}; valid choices: cuda, cpu")
    if not (args.lam >= 0 and math.isfinite(args.lam)):
        bad(f"--lam must be a finite number >= 0, got {args.lam}")
    if not (args.torque_penalty >= 0 and math.isfinite(args.torque_penalty)):
        bad(f"--torque-penalty must be a finite number >= 0, got {args.torque_penalty}")
    for name in ("num_envs", "num_steps", "num_minibatches", "update_epochs", "eval_episodes", "disc_batch_size"):
        if getattr(args, name) < 1:
            bad(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    if args.total_timesteps < 0:
        bad(f"--total-timesteps must be >= 0, got {args.total_timesteps}")
    if (args.num_envs * args.num_steps) % args.num_minibatches:
        bad(f"--num-envs x --num-steps ({args.num_envs * args.num_steps}) must be divisible by --num-minibatches ({args.num_minibatches})")
    for name in ("learning_rate", "disc_learning_rate", "energy_scale", "init_noise_std"):
        if not getattr(args, name) > 0:
            bad(f"--{name.replace('_', '-')} must be > 0, got {getattr(args, name)}")
    for name in ("gamma", "gae_lambda"):
        if not 0 <= getattr(args, name) <= 1:
            bad(f"--{name.replace('_', '-')} must be in [0, 1], got {getattr(args, name)}")
    for name in ("clip_coef", "ent_coef", "vf_coef", "max_grad_norm", "desired_kl", "disc_grad_penalty",
                 "style_coef", "checkpoint_every", "eval_every", "stand_burnin_s", "walk_startup_s", "walk_slowdown_s"):
        if getattr(args, name) < 0:
            bad(f"--{name.replace('_', '-')} must be >= 0, got {getattr(args, name)}")
    if not 0 < args.style_eps < 1:
        bad(f"--style-eps must be in (0, 1), got {args.style_eps}")
    if not (args.stand_seconds > 0 and args.walk_speed > 0 and args.walk_distance > 0):
        bad("--stand-seconds, --walk-speed and --walk-distance must be > 0")
    if not args.actor_hidden or not args.critic_hidden or not args.disc_hidden or \
            min(args.actor_hidden + args.critic_hidden + args.disc_hidden) < 1:
        bad("--actor-hidden, --critic-hidden and --disc-hidden need at least one positive size")
    if args.resume is not None and not os.path.isfile(os.path.join(args.resume, "checkpoints", "last.pt")):
        bad(f"--resume {args.resume!r}: no checkpoints/last.pt in that directory")


def parse_args(argv=None) -> Args:
    """tyro parsing; with --resume the stored Args are the defaults (the CLI overrides them)."""
    import tyro
    argv = list(sys.argv[1:] if argv is None else argv)
    pre = argparse.ArgumentParser(add_help=False)
    pre.add_argument("--resume", default=None)
    known, _ = pre.parse_known_args(argv)
    default = Args()
    if known.resume is not None:
        path = os.path.join(known.resume, "checkpoints", "last.pt")
        if not os.path.isfile(path):
            raise SystemExit(f"error: --resume {known.resume!r}: no checkpoints/last.pt in that directory")
        stored = torch.load(path, map_location="cpu", weights_only=False)["args"]
        names = {f.name for f in fields(Args)}
        stored = {k: (tuple(v) if isinstance(v, list) else v) for k, v in stored.items() if k in names}
        default = Args(**{**asdict(default), **stored, "resume": known.resume})
    buf = io.StringIO()
    try:
        with contextlib.redirect_stderr(buf), contextlib.redirect_stdout(buf):
            args = tyro.cli(Args, args=argv, default=default)
    except SystemExit as e:
        text = buf.getvalue()
        if not e.code:  # --help: show tyro's text as is
            sys.stdout.write(text)
            raise
        raise SystemExit(f"error: {_one_line(text)}") from None
    sys.stdout.write(buf.getvalue())
    validate(args)
    return args


def _one_line(text: str) -> str:
    """tyro's boxed parse error -> its first informative line (one-line CLI errors)."""
    lines = [ln.strip(" │╭╮╰╯─\t") for ln in text.splitlines()]
    lines = [ln for ln in lines if ln and not ln.startswith(("For full helptext", "Argument helptext"))]
    head = [ln for ln in lines if not set(ln) <= set("─-")]
    msg = head[1] if len(head) > 1 and head[0].endswith(("error", "options", "arguments")) else (head[0] if head else "bad arguments")
    return f"{msg} (run with --help for the options)"


# ============================================================================================
# Checkpoints and the deployable policy
# ============================================================================================

def env_options(args: Args) -> dict:
    """Extra ``envs.make_env("go2-saw", energy=args.energy, **options)`` kwargs of the training env."""
    opts = {"domain_randomization": args.domain_randomization, "obs_noise": args.obs_noise}
    if args.env_backend == "warp":  # evaluation (C backend) in the model variant the policy was trained in
        from envs.go2 import GPU_MODEL_OPTIONS
        opts["model_options"] = dict(GPU_MODEL_OPTIONS)
    return opts


def save_atomic(obj, path: str) -> None:
    """torch.save to path + '.tmp', then os.replace (a reader never sees a partial file)."""
    os.makedirs(os.path.dirname(path), exist_ok=True)
    tmp = path + ".tmp"
    torch.save(obj, tmp)
    os.replace(tmp, path)


def _build_actor(cfg: dict, obs_dim: int, act_dim: int) -> tuple[Actor, RunningMeanStd]:
    actor = Actor(obs_dim, act_dim, tuple(cfg["actor_hidden"]), cfg["init_noise_std"])
    return actor, RunningMeanStd(obs_dim)


class DeployPolicy(nn.Module):
    """Deterministic deployable policy: raw 48-dim observation -> action (normaliser included)."""

    def __init__(self, actor: Actor, obs_rms: RunningMeanStd, norm_obs: bool):
        super().__init__()
        self.net = actor.mean
        d = obs_rms.mean.shape[0]
        mean = obs_rms.mean.float() if norm_obs else torch.zeros(d)
        std = torch.sqrt(obs_rms.var.float() + 1e-8) if norm_obs else torch.ones(d)
        self.register_buffer("obs_mean", mean.clone())
        self.register_buffer("obs_std", std.clone())
        self.clip = float(obs_rms.clip) if norm_obs else 1e30

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        x = ((obs - self.obs_mean) / self.obs_std).clamp(-self.clip, self.clip)
        return self.net(x)


def load_policy(ckpt: dict, device="cpu"):
    """Contract: checkpoint dict -> policy(obs (N, 48) float32 ndarray) -> action (N, 12) ndarray."""
    cfg = ckpt["args"]
    obs_dim, act_dim = ckpt["obs_dim"], ckpt["act_dim"]
    actor, rms = _build_actor(cfg, obs_dim, act_dim)
    actor.load_state_dict(ckpt["actor"])
    rms.load_state_dict(ckpt["obs_rms"])
    pol = DeployPolicy(actor, rms, cfg["norm_obs"]).to(device).eval()

    @torch.no_grad()
    def policy(obs: np.ndarray) -> np.ndarray:
        x = torch.as_tensor(np.asarray(obs, dtype=np.float32), device=device).reshape(-1, obs_dim)
        return pol(x).cpu().numpy()

    policy.module = pol
    return policy


def export_policy(ckpt: dict, venv, out_dir: str) -> dict:
    """TorchScript (+ ONNX when torch's exporter and `onnx` are installed) and a deployment JSON."""
    os.makedirs(out_dir, exist_ok=True)
    pol = load_policy(ckpt).module.cpu().eval()
    example = torch.zeros(1, ckpt["obs_dim"])
    ts_path = os.path.join(out_dir, "policy.pt")
    torch.jit.save(torch.jit.trace(pol, example), ts_path)
    written = {"torchscript": ts_path}
    try:
        import onnx  # noqa: F401  (the exporter needs it; not a project dependency)
        onnx_path = os.path.join(out_dir, "policy.onnx")
        torch.onnx.export(pol, (example,), onnx_path, input_names=["obs"], output_names=["action"],
                          dynamic_axes={"obs": {0: "batch"}, "action": {0: "batch"}})
        written["onnx"] = onnx_path
    except Exception as exc:  # missing package or exporter: say so, keep the TorchScript
        written["onnx"] = None
        written["onnx_skipped"] = f"{type(exc).__name__}: {exc}".splitlines()[0]

    def arr(x):
        return np.asarray(x, dtype=np.float64).tolist()

    scales = {k: (arr(v) if np.ndim(v) else float(v)) for k, v in dict(venv.obs_scales).items()}
    meta = {
        "script": SCRIPT, "env_id": ENV_ID, "global_step": int(ckpt["global_step"]),
        "method": ckpt["args"]["method"],
        "obs_dim": int(venv.obs_dim), "act_dim": int(venv.act_dim),
        "obs_layout": [
            {"name": "base_lin_vel", "slice": [0, 3], "scale": "obs_scales.lin_vel"},
            {"name": "base_ang_vel", "slice": [3, 6], "scale": "obs_scales.ang_vel"},
            {"name": "projected_gravity", "slice": [6, 9], "scale": 1.0},
            {"name": "command_vx_vy_wz", "slice": [9, 12], "scale": "obs_scales.command"},
            {"name": "dof_pos_minus_default", "slice": [12, 24], "scale": "obs_scales.dof_pos"},
            {"name": "dof_vel", "slice": [24, 36], "scale": "obs_scales.dof_vel"},
            {"name": "last_action", "slice": [36, 48], "scale": 1.0},
        ],
        "joint_order": list(getattr(venv, "joint_names", ["FL_hip", "FL_thigh", "FL_calf", "FR_hip", "FR_thigh", "FR_calf",
                                                       "RL_hip", "RL_thigh", "RL_calf", "RR_hip", "RR_thigh", "RR_calf"])),
        "obs_scales": scales,
        "default_dof_pos": arr(venv.default_dof_pos),
        "kp": arr(venv.kp), "kd": arr(venv.kd), "action_scale": arr(venv.action_scale),
        "torque_limits": arr(venv.torque_limits), "dt": float(venv.dt),
        "control": "q_target = default_dof_pos + action_scale * action; tau = clip(kp (q_target - q) - kd qd, +-torque_limits)",
        "normaliser_included": True,
        "files": {k: (os.path.basename(v) if isinstance(v, str) and k != "onnx_skipped" else v) for k, v in written.items()},
    }
    with open(os.path.join(out_dir, "policy.json"), "w") as f:
        json.dump(meta, f, indent=2)
    return meta


# ============================================================================================
# Evaluation protocols (Section 4.2, in simulation)
# ============================================================================================

def _eval_env(args: Args, n: int, seed: int, command):
    from envs.go2 import Go2VecEnv
    return Go2VecEnv(num_envs=n, seed=seed, energy=args.energy, fixed_command=command,
                     domain_randomization=False, obs_noise=False, model_options=env_options(args).get("model_options"))


def evaluate(policy, args: Args, seed: int) -> dict:
    """Standing, walking and return protocols with the deterministic policy; returns flat metrics.

    * standing: zero command; ``stand_burnin_s`` unmeasured, then ``stand_seconds`` measured:
      mean sum|tau| per step, mean mechanical power, success = no fall and the whole window
      measured (the env's episode clock is restarted after the burn-in, so 20 s fit);
    * walking: command (walk_speed, 0, 0); ``walk_startup_s`` unmeasured, then measured until
      the base covered ``walk_distance`` in x from where the measurement began (time limit
      2 x distance / speed), then ``walk_slowdown_s`` at zero command, unmeasured. Success =
      no fall, distance covered in time, mean speed within 20 % of the command; speed error =
      |mean v_x - walk_speed| over the measured part;
    * return: one full episode per robot with the env's own SaW command sampling.
    A robot that falls (episode ends) is marked failed and no longer measured.
    """
    n = args.eval_episodes
    out = {}
    # ---- standing ----
    venv = _eval_env(args, n, seed, (0.0, 0.0, 0.0))
    dt = float(venv.dt)
    obs = venv.reset()
    fell = np.zeros(n, bool)        # terminated (fall / base contact) at any time: failure
    measuring = np.ones(n, bool)    # still inside its own episode (a reset ends the measurement)
    tau, powr, cnt = np.zeros(n), np.zeros(n), np.zeros(n)
    burn, meas = int(round(args.stand_burnin_s / dt)), int(round(args.stand_seconds / dt))
    for t in range(burn + meas):
        if t == burn:
            venv.restart_episode_clock()
        obs, _, term, trunc, info = venv.step(policy(obs))
        fell |= term & measuring
        if t >= burn:
            m = measuring & ~term
            tau += np.where(m, info["energy_abs_torque"], 0.0)
            powr += np.where(m, info["energy_mech_power"], 0.0)
            cnt += m
        measuring &= ~(term | trunc)
    c = np.maximum(cnt, 1)
    out.update({"stand/torque": float(np.mean(tau / c)), "stand/power": float(np.mean(powr / c)),
                "stand/success": float(np.mean(~fell & (cnt >= meas)))})
    # ---- walking ----
    venv = _eval_env(args, n, seed + 1, (args.walk_speed, 0.0, 0.0))
    obs = venv.reset()
    fell = np.zeros(n, bool)
    measuring = np.ones(n, bool)
    startup = int(round(args.walk_startup_s / dt))
    limit = int(math.ceil(2 * args.walk_distance / args.walk_speed / dt))
    tau, powr, cnt = np.zeros(n), np.zeros(n), np.zeros(n)
    x0 = np.zeros(n)
    dist = np.zeros(n)
    reached = np.zeros(n, bool)
    for t in range(startup + limit):
        if t == startup:
            x0 = venv.base_pos()[:, 0].copy()
        obs, _, term, trunc, info = venv.step(policy(obs))
        fell |= term & measuring
        ended = term | trunc
        if t >= startup:
            m = measuring & ~ended & ~reached
            tau += np.where(m, info["energy_abs_torque"], 0.0)
            powr += np.where(m, info["energy_mech_power"], 0.0)
            cnt += m
            dist = np.where(m, venv.base_pos()[:, 0] - x0, dist)
            reached |= m & (dist >= args.walk_distance)
        measuring &= ~ended
        if not (measuring & ~reached).any():
            break
    speed = dist / np.maximum(cnt, 1) / dt
    venv.set_command(np.zeros(3))
    for _ in range(int(round(args.walk_slowdown_s / dt))):  # slow-down: unmeasured, a fall still fails
        obs, _, term, trunc, info = venv.step(policy(obs))
        fell |= term & measuring
        measuring &= ~(term | trunc)
    speed_err = np.abs(speed - args.walk_speed)
    success = ~fell & reached & (speed_err <= 0.2 * args.walk_speed)
    c = np.maximum(cnt, 1)
    out.update({"walk/torque": float(np.mean(tau / c)), "walk/power": float(np.mean(powr / c)),
                "walk/success": float(success.mean()), "walk/no_fall": float(np.mean(~fell)),
                "walk/distance": float(np.mean(np.clip(dist, 0.0, args.walk_distance))),
                "walk/speed_error": float(np.mean(speed_err))})
    # ---- return: one full episode per robot, the env's own commands ----
    from envs.go2 import Go2VecEnv
    venv = Go2VecEnv(num_envs=n, seed=seed + 2, energy=args.energy, fixed_command=None,
                     domain_randomization=False, obs_noise=False, model_options=env_options(args).get("model_options"))
    obs = venv.reset()
    got = np.zeros(n, bool)
    ret, length, energy = np.zeros(n), np.zeros(n), np.zeros(n)
    while not got.all():
        obs, _, _, _, info = venv.step(policy(obs))
        new = info["_episode"] & ~got
        ret[new] = info["episode"]["r"][new]
        length[new] = info["episode"]["l"][new]
        energy[new] = info["episode"]["e"][new]
        got |= new
    out.update({"return": float(ret.mean()), "length": float(length.mean()), "energy": float(energy.mean()),
                "energy_per_step": float(np.mean(energy / np.maximum(length, 1)))})
    return out


def format_eval(m: dict, step: int) -> str:
    rows = [("standing", m["stand/torque"], m["stand/power"], f"{m['stand/success']:.2f}", "-", "-"),
            ("walking", m["walk/torque"], m["walk/power"], f"{m['walk/success']:.2f}",
             f"{m['walk/distance']:.2f}", f"{m['walk/speed_error']:.3f}")]
    s = [f"evaluation at step {step}: return {m['return']:.2f}, length {m['length']:.0f}, energy/step {m['energy_per_step']:.2f}",
         f"{'protocol':<9} | {'sum|tau| (Nm)':>13} | {'power (W)':>9} | {'success':>7} | {'dist (m)':>8} | {'speed err':>9}",
         "-" * 72]
    s += [f"{r[0]:<9} | {r[1]:>13.3f} | {r[2]:>9.3f} | {r[3]:>7} | {r[4]:>8} | {r[5]:>9}" for r in rows]
    return "\n".join(s)


# ============================================================================================
# Training
# ============================================================================================

def env_state(venv) -> dict:
    """Full simulator state for an exact resume (``Go2VecEnv.get_state``)."""
    return venv.get_state()


def restore_env(venv, st: dict) -> None:
    """Inverse of :func:`env_state` on a freshly built env of the same size and options."""
    try:
        venv.set_state(st)
    except ValueError as e:
        raise SystemExit(f"error: {e}") from None


def torque_term(info, venv) -> np.ndarray:
    """-||tau||^2 (times the env's dt reward scaling) at weight 1: the env reports the torque
    term at its own weight (``reward_weights["torque"]``, the paper's -0.0002)."""
    w = abs(float(venv.reward_weights["torque"]))
    x = info["reward_terms"]["torque"]
    return (x.double() if torch.is_tensor(x) else np.asarray(x, dtype=np.float64)) / w  # warp: on its device


def main(args: Args) -> str:
    from torch.utils.tensorboard import SummaryWriter
    from envs.go2 import Go2VecEnv, load_demos

    if args.num_threads > 0:
        torch.set_num_threads(args.num_threads)
    resume_ckpt = None
    if args.resume is not None:
        resume_ckpt = torch.load(os.path.join(args.resume, "checkpoints", "last.pt"), map_location="cpu",
                                 weights_only=False)
        run_dir = args.resume
    else:
        run_dir = args.run_dir or f"runs/{ENV_ID}__{args.exp_name}__{args.seed}__{int(time.time())}"
    os.makedirs(os.path.join(run_dir, "checkpoints"), exist_ok=True)

    random.seed(args.seed)
    np.random.seed(args.seed)
    torch.manual_seed(args.seed)
    torch.backends.cudnn.deterministic = args.torch_deterministic
    device = torch.device(args.device if args.device else ("cuda" if torch.cuda.is_available() and args.cuda else "cpu"))

    # ---- env, demonstrations, networks ----
    on_device = args.env_backend == "warp"  # tensors in and out on `device`: no host copies per step
    venv = Go2VecEnv(num_envs=args.num_envs, seed=args.seed, energy=args.energy, fixed_command=None,
                     domain_randomization=args.domain_randomization, obs_noise=args.obs_noise,
                     backend=args.env_backend,
                     **({"device": str(device)} if on_device else {"num_threads": args.env_threads}))
    # the style reward is scaled like every env reward term (the env multiplies them by dt)
    reward_dt = float(getattr(venv, "reward_dt_scale", 1.0))
    demos = load_demos(args.demo_path)
    demo_rng = np.random.default_rng(args.seed + 12345)
    shuffle_rng = np.random.default_rng(args.seed + 54321)
    N, T, obs_dim, act_dim = args.num_envs, args.num_steps, int(venv.obs_dim), int(venv.act_dim)
    amp_dim = int(np.asarray(demos.frames).shape[1])
    objs = objectives(args.method)
    K = len(objs)
    signs = torch.tensor([-1.0 if o == "energy" else 1.0 for o in objs], device=device)

    frames = torch.as_tensor(np.asarray(demos.frames), dtype=torch.float32)
    amp_mean = torch.cat([frames.mean(0)] * 2)
    amp_std = torch.cat([frames.std(0).clamp_min(1e-3)] * 2)
    actor = Actor(obs_dim, act_dim, args.actor_hidden, args.init_noise_std).to(device)
    critics = Critics(obs_dim, args.critic_hidden, K, args.separate_critics).to(device)
    disc = Discriminator(amp_dim, args.disc_hidden, amp_mean, amp_std).to(device)
    obs_rms = RunningMeanStd(obs_dim).to(device)
    actor_opt = torch.optim.Adam(actor.parameters(), lr=args.learning_rate, eps=1e-5)
    critic_opt = torch.optim.Adam(critics.parameters(), lr=args.learning_rate, eps=1e-5)
    disc_opt = torch.optim.Adam(disc.parameters(), lr=args.disc_learning_rate, eps=1e-5)
    actor_params = [p for p in actor.parameters()]
    lr = args.learning_rate

    batch_size = N * T
    minibatch_size = batch_size // args.num_minibatches
    num_iterations = args.total_timesteps // batch_size
    global_step, iteration, last_eval_step, best_return = 0, 0, 0, -float("inf")

    def dev(x, dtype=torch.float32):
        """An env output as a tensor on `device` (a no-op for the warp backend's tensors)."""
        return torch.as_tensor(x, dtype=dtype, device=device)

    next_obs = venv.reset()
    amp_prev = dev(venv.amp_obs())
    if resume_ckpt is not None:
        c = resume_ckpt
        actor.load_state_dict(c["actor"]); critics.load_state_dict(c["critics"]); disc.load_state_dict(c["disc"])
        obs_rms.load_state_dict(c["obs_rms"])
        actor_opt.load_state_dict(c["actor_opt"]); critic_opt.load_state_dict(c["critic_opt"])
        disc_opt.load_state_dict(c["disc_opt"])
        lr = c["lr"]
        global_step, iteration, last_eval_step, best_return = c["global_step"], c["iteration"], c["last_eval_step"], c["best_return"]
        restore_env(venv, c["env_state"])
        next_obs, amp_prev = c["next_obs"], dev(c["amp_prev"])
        demo_rng.bit_generator.state = c["demo_rng"]
        shuffle_rng.bit_generator.state = c["shuffle_rng"]
        random.setstate(c["py_rng"]); np.random.set_state(c["np_rng"]); torch.set_rng_state(c["torch_rng"])
        if device.type == "cuda" and c.get("cuda_rng") is not None:
            torch.cuda.set_rng_state_all(c["cuda_rng"])
        print(f"resumed {run_dir} at step {global_step} (iteration {iteration})")

    # on resume, drop what a crashed session logged past the checkpoint (everything logged at the
    # checkpoint's own step came before the checkpoint was written, so it stays)
    writer = SummaryWriter(run_dir, purge_step=global_step + 1 if resume_ckpt is not None else None)
    writer.add_text("hyperparameters", "|param|value|\n|-|-|\n" + "\n".join(f"|{k}|{v}|" for k, v in asdict(args).items()))

    def checkpoint(path: str) -> dict:
        ck = {"script": SCRIPT, "args": asdict(args), "global_step": global_step, "iteration": iteration,
              "env_id": ENV_ID, "env_options": env_options(args), "obs_dim": obs_dim, "act_dim": act_dim,
              "objectives": objs, "actor": actor.state_dict(), "critics": critics.state_dict(),
              "disc": disc.state_dict(), "obs_rms": obs_rms.state_dict(), "actor_opt": actor_opt.state_dict(),
              "critic_opt": critic_opt.state_dict(), "disc_opt": disc_opt.state_dict(), "lr": lr,
              "last_eval_step": last_eval_step, "best_return": best_return,
              "env_state": env_state(venv), "next_obs": next_obs, "amp_prev": amp_prev,
              "demo_rng": demo_rng.bit_generator.state, "shuffle_rng": shuffle_rng.bit_generator.state,
              "py_rng": random.getstate(), "np_rng": np.random.get_state(), "torch_rng": torch.get_rng_state(),
              "cuda_rng": torch.cuda.get_rng_state_all() if device.type == "cuda" else None}
        save_atomic(ck, path)
        return ck

    eval_time = 0.0

    def run_eval(step: int) -> None:
        nonlocal best_return, eval_time
        t0 = time.time()
        pol = load_policy({"args": asdict(args), "obs_dim": obs_dim, "act_dim": act_dim,
                           "actor": actor.state_dict(), "obs_rms": obs_rms.state_dict()}, device)
        m = evaluate(pol, args, seed=args.seed + 1000)
        print(format_eval(m, step), flush=True)
        for k in ("return", "energy", "energy_per_step", "length"):
            writer.add_scalar(f"eval/{k}", m[k], step)
        for k, v in m.items():
            if "/" in k:
                writer.add_scalar(f"eval/{k}", v, step)
        if m["return"] > best_return:
            best_return = m["return"]
            checkpoint(os.path.join(run_dir, "checkpoints", "best.pt"))
        eval_time += time.time() - t0

    # rollout storage
    obs_buf = torch.zeros(T, N, obs_dim, device=device)
    act_buf = torch.zeros(T, N, act_dim, device=device)
    logp_buf = torch.zeros(T, N, device=device)
    val_buf = torch.zeros(T, N, K, device=device)
    finalval_buf = torch.zeros(T, N, K, device=device)
    term_buf = torch.zeros(T, N, dtype=torch.bool, device=device)
    trunc_buf = torch.zeros(T, N, dtype=torch.bool, device=device)
    task_buf = torch.zeros(T, N, device=device)
    energy_buf = torch.zeros(T, N, device=device)
    torque_buf = torch.zeros(T, N, device=device)
    amp_s_buf = torch.zeros(T, N, amp_dim, device=device)
    amp_s2_buf = torch.zeros(T, N, amp_dim, device=device)

    start_time, start_step = time.time(), global_step
    ck_every = max(args.checkpoint_every, 1)
    while iteration < num_iterations:
        iteration += 1
        if args.anneal_lr:
            lr = (1.0 - (iteration - 1.0) / num_iterations) * args.learning_rate
        for opt in (actor_opt, critic_opt):
            for g in opt.param_groups:
                g["lr"] = lr
        ep_n, ep_r, ep_l, ep_e, ep_epl = (torch.zeros((), dtype=torch.float64, device=device) for _ in range(5))

        # ---------------- rollout ----------------
        t_roll = time.time()
        for step in range(T):
            global_step += N
            raw = dev(next_obs)
            if args.norm_obs:
                obs_rms.update(raw)
            o = obs_rms(raw) if args.norm_obs else raw
            with torch.no_grad():
                d = actor.dist(o)
                a = d.sample()
                logp_buf[step] = d.log_prob(a).sum(-1)
                val_buf[step] = critics(o)
            obs_buf[step], act_buf[step] = o, a
            next_obs, rew, term, trunc, info = venv.step(a if on_device else a.cpu().numpy())
            amp_s_buf[step] = amp_prev
            amp_s2_buf[step] = dev(info["amp_obs"])
            amp_prev = dev(venv.amp_obs())
            task_buf[step] = dev(rew)
            energy_buf[step] = dev(info["energy"])
            if args.method == "penalty":
                torque_buf[step] = dev(torque_term(info, venv))
            term_t, trunc_t = dev(term, torch.bool), dev(trunc, torch.bool)
            term_buf[step], trunc_buf[step] = term_t, trunc_t
            done_t = term_t | trunc_t
            # truncation bootstraps from the old episode's last observation (torch.where: no host sync)
            fo = dev(info["final_obs"])
            with torch.no_grad():
                finalval_buf[step] = torch.where(done_t[:, None], critics(obs_rms(fo) if args.norm_obs else fo), 0.0)
            if "_episode" in info:  # episode statistics summed on the device, averaged per iteration
                msk = dev(info["_episode"], torch.bool)
                r_, l_, e_ = (torch.where(msk, dev(info["episode"][k], torch.float64), 0.0) for k in ("r", "l", "e"))
                ep_n += msk.sum(); ep_r += r_.sum(); ep_l += l_.sum(); ep_e += e_.sum()
                ep_epl += (e_ / l_.clamp_min(1.0)).sum()
        with torch.no_grad():
            raw = dev(next_obs)
            last_v = critics(obs_rms(raw) if args.norm_obs else raw)
        nextval_buf = bootstrap_values(val_buf, finalval_buf, last_v, term_buf | trunc_buf)

        t_roll = time.time() - t_roll
        t_upd = time.time()
        # ---------------- style reward, objectives, GAE ----------------
        with torch.no_grad():
            logits = disc(amp_s_buf.reshape(-1, amp_dim), amp_s2_buf.reshape(-1, amp_dim)).reshape(T, N)
            style_buf = args.style_coef * reward_dt * style_reward(logits, args.style_eps)
        rewards = objective_rewards(args.method, task_buf, style_buf, energy_buf, torque_buf, args)
        adv, ret = gae(rewards, val_buf, nextval_buf, term_buf, trunc_buf, args.gamma, args.gae_lambda)

        b_obs, b_act, b_logp = obs_buf.reshape(-1, obs_dim), act_buf.reshape(-1, act_dim), logp_buf.reshape(-1)
        b_adv, b_ret, b_val = adv.reshape(-1, K), ret.reshape(-1, K), val_buf.reshape(-1, K)
        b_amp_s, b_amp_s2 = amp_s_buf.reshape(-1, amp_dim), amp_s2_buf.reshape(-1, amp_dim)

        # ---------------- PPO update ----------------
        stats = {}

        def acc(name, v):
            stats.setdefault(name, []).append(v.detach() if torch.is_tensor(v) else torch.tensor(float(v)))

        for epoch in range(args.update_epochs):
            perm = torch.as_tensor(shuffle_rng.permutation(batch_size), device=device)
            for start in range(0, batch_size, minibatch_size):
                mb = perm[start:start + minibatch_size]
                d = actor.dist(b_obs[mb])
                newlogp = d.log_prob(b_act[mb]).sum(-1)
                entropy = d.entropy().sum(-1).mean()
                logratio = newlogp - b_logp[mb]
                ratio = logratio.exp()
                with torch.no_grad():
                    approx_kl = ((ratio - 1) - logratio).mean()
                    acc("approx_kl", approx_kl)
                    acc("clipfrac", ((ratio - 1.0).abs() > args.clip_coef).float().mean())
                a_mb = b_adv[mb]
                if args.method == "lambda":
                    a_mb = scalarised_advantage(a_mb, args.lam, reward_dt, args.energy_scale).unsqueeze(-1)
                    sg = torch.ones(1, device=device)
                else:
                    sg = signs
                if args.norm_adv:
                    a_mb = (a_mb - a_mb.mean(0)) / (a_mb.std(0) + 1e-8)
                a_mb = a_mb * sg  # every surrogate is maximised (energy's advantage enters negated)
                r_ = ratio.unsqueeze(-1)
                pg_losses = torch.max(-a_mb * r_, -a_mb * r_.clamp(1 - args.clip_coef, 1 + args.clip_coef)).mean(0)
                top_loss = pg_losses[0] - args.ent_coef * entropy
                for k in range(pg_losses.shape[0]):
                    acc(f"policy_loss_{objs[k] if pg_losses.shape[0] == K else 'scalarised'}", pg_losses[k])
                acc("entropy", entropy)

                actor_opt.zero_grad(set_to_none=False)
                if args.method in ("pegrad", "pegrad-chain"):
                    losses = [top_loss] + [pg_losses[k] for k in range(1, K)]
                    flat = []
                    for k, lk in enumerate(losses):
                        gk = torch.autograd.grad(lk, actor_params, retain_graph=k < K - 1, allow_unused=True)
                        flat.append(torch.cat([(g if g is not None else torch.zeros_like(p)).reshape(-1)
                                               for g, p in zip(gk, actor_params)]))
                    if K == 2:
                        update, _, dg = pegrad_project(flat[0], flat[1])
                        for name in ("cos_gr_ge", "norm_gr", "norm_ge", "norm_ge_perp"):
                            acc(f"pegrad/{name}", dg[name])
                        acc("pegrad/rescale_frac", dg["rescaled"])
                    else:
                        update, _, dg = chain_project(torch.stack(flat))
                        acc("pegrad/norm_gr", dg["norms"][0])
                        for k in range(1, K):
                            acc(f"pegrad/cos_{objs[0]}_{objs[k]}", dg["cos_to_top"][k])
                            acc(f"pegrad/norm_{objs[k]}", dg["norms"][k])
                            acc(f"pegrad/norm_{objs[k]}_perp", dg["perp_norms"][k])
                            acc(f"pegrad/rescale_frac_{objs[k]}", dg["rescaled"][k])
                        acc("pegrad/cos_gr_ge", dg["cos_to_top"][K - 1])
                        acc("pegrad/norm_ge", dg["norms"][K - 1])
                        acc("pegrad/norm_ge_perp", dg["perp_norms"][K - 1])
                        acc("pegrad/rescale_frac", dg["rescaled"][K - 1])
                    off = 0
                    for p in actor_params:
                        n_ = p.numel()
                        p.grad = update[off:off + n_].view_as(p).clone()
                        off += n_
                else:
                    top_loss.backward()
                nn.utils.clip_grad_norm_(actor_params, args.max_grad_norm)
                actor_opt.step()

                # critics: clipped value loss per objective
                newv = critics(b_obs[mb])
                if args.clip_vloss:
                    v_clip = b_val[mb] + (newv - b_val[mb]).clamp(-args.clip_coef, args.clip_coef)
                    v_loss = 0.5 * torch.max((newv - b_ret[mb]) ** 2, (v_clip - b_ret[mb]) ** 2).mean(0)
                else:
                    v_loss = 0.5 * ((newv - b_ret[mb]) ** 2).mean(0)
                critic_opt.zero_grad()
                (args.vf_coef * v_loss.sum()).backward()
                nn.utils.clip_grad_norm_(critics.parameters(), args.max_grad_norm)
                critic_opt.step()
                for k in range(K):
                    acc(f"value_loss_{objs[k]}", v_loss[k])

                # discriminator: one step per learning step
                pi = torch.as_tensor(shuffle_rng.integers(0, batch_size, args.disc_batch_size), device=device)
                ds, ds2 = demos.sample_pairs(args.disc_batch_size, demo_rng)
                d_loss, dd = discriminator_loss(
                    disc, torch.as_tensor(ds, dtype=torch.float32, device=device),
                    torch.as_tensor(ds2, dtype=torch.float32, device=device), b_amp_s[pi], b_amp_s2[pi],
                    args.disc_grad_penalty)
                disc_opt.zero_grad()
                d_loss.backward()
                disc_opt.step()
                acc("disc_loss", d_loss)
                for k_, v_ in dd.items():
                    acc(f"disc_{k_}", v_)

                if args.desired_kl > 0:  # legged_gym's adaptive schedule
                    kl = approx_kl.item()
                    if kl > 2.0 * args.desired_kl:
                        lr = max(1e-5, lr / 1.5)
                    elif 0.0 < kl < 0.5 * args.desired_kl:
                        lr = min(1e-2, lr * 1.5)
                    for opt in (actor_opt, critic_opt):
                        for g in opt.param_groups:
                            g["lr"] = lr
            if args.target_kl is not None and approx_kl.item() > args.target_kl:
                break

        t_upd = time.time() - t_upd
        # ---------------- logging ----------------
        writer.add_scalar("charts/rollout_seconds", t_roll, global_step)
        writer.add_scalar("charts/update_seconds", t_upd, global_step)
        means = {k: torch.stack(v).float().mean().item() for k, v in stats.items()}
        for k, v in means.items():
            if k.startswith("pegrad/"):
                writer.add_scalar(k, v, global_step)
            elif k.startswith("disc_acc"):
                writer.add_scalar(f"disc/{k[5:]}", v, global_step)
            else:
                writer.add_scalar(f"losses/{k}", v, global_step)
        writer.add_scalar("disc/accuracy", 0.5 * (means["disc_acc_demo"] + means["disc_acc_policy"]), global_step)
        writer.add_scalar("charts/learning_rate", lr, global_step)
        writer.add_scalar("charts/action_std", actor.log_std.exp().mean().item(), global_step)
        writer.add_scalar("charts/style_reward", style_buf.mean().item(), global_step)
        writer.add_scalar("charts/task_reward", task_buf.mean().item(), global_step)
        writer.add_scalar("charts/energy_per_step", energy_buf.mean().item(), global_step)
        n_ep = int(ep_n.item())  # one host sync per iteration
        ep_means = {k: (v / max(n_ep, 1)).item() for k, v in (("r", ep_r), ("l", ep_l), ("e", ep_e), ("epl", ep_epl))}
        if n_ep:
            writer.add_scalar("charts/episodic_return", ep_means["r"], global_step)
            writer.add_scalar("charts/episodic_length", ep_means["l"], global_step)
            writer.add_scalar("charts/episodic_energy", ep_means["e"], global_step)
            writer.add_scalar("charts/episodic_energy_per_step", ep_means["epl"], global_step)
        sps = int((global_step - start_step) / max(time.time() - start_time - eval_time, 1e-9))  # training only
        writer.add_scalar("charts/SPS", sps, global_step)
        print(f"iter {iteration}/{num_iterations} step {global_step} SPS {sps} (rollout {t_roll:.1f}s update {t_upd:.1f}s) "
              f"task_r/step {task_buf.mean().item():.4f} style/step {style_buf.mean().item():.4f} "
              f"energy/step {energy_buf.mean().item():.2f} disc_acc {0.5 * (means['disc_acc_demo'] + means['disc_acc_policy']):.2f}"
              + (f" ep_return {ep_means['r']:.2f} ep_len {ep_means['l']:.0f}" if n_ep else ""), flush=True)

        if args.eval_every > 0 and global_step - last_eval_step >= args.eval_every:
            last_eval_step = global_step
            run_eval(global_step)
        if global_step // ck_every > (global_step - batch_size) // ck_every:
            checkpoint(os.path.join(run_dir, "checkpoints", "last.pt"))

    if args.eval_every > 0 and last_eval_step != global_step and global_step > 0:
        last_eval_step = global_step
        run_eval(global_step)
    final = checkpoint(os.path.join(run_dir, "checkpoints", "last.pt"))
    if args.export:
        meta = export_policy(final, venv, os.path.join(run_dir, "export"))
        print(f"exported: {json.dumps(meta['files'])}")
    writer.close()
    with open(os.path.join(run_dir, "DONE"), "w") as f:
        f.write(f"{global_step}\n")
    return run_dir


if __name__ == "__main__":
    main(parse_args())
