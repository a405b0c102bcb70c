"""PPO + AMP + PEGrad for the Unitree Go2 standing-and-walking (SaW) task, CleanRL style.

The paper's Sim2Real setting (Section 4.2; Appendix "Multi-Objective PPO" and "AMP + PPO
Training") in simulation: a velocity-tracking Go2 controller trained with PPO on the batched
MuJoCo simulator ``envs.go2.Go2VecEnv``, an adversarial motion prior (AMP) for natural gaits,
and one of four ways of handling the energy objective (``--method``):

* ``pegrad``       two value functions (task return incl. style, discounted energy); the gradients of
                   the task surrogate g_R and of the energy surrogate g_E over the flattened
                   policy parameters are combined by Algorithm 1 (project g_E orthogonal to
                   g_R, rescale to at most ||g_R||, step along g_R + g_E_perp). No torque penalty.
                   ``--projection step`` projects Adam's steps instead of the gradients.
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
``info["final_obs"]``, termination does not, except for the energy objective with
``--energy-terminal bootstrap``), its own advantage normalisation and its own clipped surrogate.
Every actor update logs ``step/*``: the applied Adam step split exactly into its task and energy
parts (momentum included) and each part's first-order change of the task loss (``Learner.step_parts``).

    python ppo_pegrad_go2.py --method pegrad                      # train (paper's settings)
    python ppo_pegrad_go2.py --resume runs/<dir>                  # continue a run exactly
    python export_policy.py runs/<dir>                            # TorchScript + ONNX + JSON

Where the numbers come from (legged_gym / rsl_rl, the paper's Appendix table, IsaacGymEnvs' AMP):
docs/ppo_go2.md. Code written here.
"""

from __future__ import annotations

import math
import os
import time
from dataclasses import asdict, dataclass
from typing import ClassVar, Literal, Optional, get_args

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

import run_harness
from sac_optim import adam_moments, momentum_split
from envs.energy import ENERGY_MODES
from envs.go2_protocols import ProtocolConfig, ProtocolFlags, format_protocols, run_protocols

SCRIPT = "ppo_pegrad_go2"
ENV_ID = "go2-saw"
PAPER_TORQUE_WEIGHT = 0.0002  # the paper's torque-penalty weight (Appendix table)
Method = Literal["pegrad", "lambda", "penalty", "pegrad-chain"]
METHODS = get_args(Method)


@dataclass
class Args(ProtocolFlags, run_harness.RunArgs):  # + seed, cuda, track, run_dir, resume, the protocols' flags
    #: flags renamed since checkpoints were written (old name -> new name): a resumed run keeps the
    #: stored value under the new name (run_harness.renamed_args)
    RENAMED_ARGS: ClassVar[dict] = {"energy_scale": "energy_value_coef"}
    # ---- experiment -------------------------------------------------------------------------
    exp_name: str = SCRIPT
    """name of this experiment (part of the default run dir)"""
    checkpoint_every: int = 5_000_000
    """write checkpoints/last.pt every this many env steps (and always at the end)"""
    eval_every: int = 20_000_000
    """run the evaluation protocols (standing, walking, return) every this many env steps and at the end (0: never)"""
    eval_episodes: int = 8
    """robots evaluated in parallel in each protocol (and episodes of the return evaluation)"""
    export: bool = False
    """at the end, export the policy (export_policy.py: TorchScript, ONNX, JSON of the deployment constants) to {run_dir}/export"""
    num_threads: int = 0
    """torch CPU threads (0: leave torch's default)"""
    env_threads: Optional[int] = None
    """simulator threads (mujoco.rollout; default min(cpu count, num_envs))"""
    env_backend: Literal["rollout", "loop", "warp"] = "rollout"
    """simulator backend: rollout, loop (C MuJoCo on the CPU, numpy) or warp (MuJoCo Warp on --device: the rollout stays on the device)"""
    device: Optional[Literal["cuda", "cpu"]] = None
    """torch device of the networks and of the warp backend (default: cuda if available and --cuda)"""
    # ---- environment ------------------------------------------------------------------------
    energy: Literal[ENERGY_MODES] = "abs_torque"
    """energy objective: abs_torque (sum |tau|, the paper's; = abs_actuator_force on the Go2, gear 1) or mech_power (sum |tau * qd|)"""
    domain_randomization: bool = True
    """friction / mass / push randomisation in the training simulator"""
    obs_noise: bool = True
    """uniform observation noise in the training simulator"""
    joint_damping: Optional[float] = None
    """passive damping of the 12 leg joints (N m s/rad) in the training simulator and the evaluations
    (None: go2.xml's 2.0; envs.go2.load_model)"""
    kp: Optional[float] = None
    """the PD servos' proportional gain (N m/rad) in the training simulator and the evaluations
    (None: the task's 20, legged_gym's; Kd stays 0.5; envs.go2.load_model)"""
    demo_path: Optional[str] = None
    """AMP demonstration .npz (default: the one shipped with envs.go2)"""
    # ---- method -----------------------------------------------------------------------------
    method: Method = "pegrad"
    """pegrad | lambda | penalty | pegrad-chain (see the module docstring)"""
    lam: float = 0.01
    """lambda method only: A = A_r - lam * A_e, with A_e the advantage of dt * energy (energy weighted like the env's reward terms, as a penalty -lam * dt * energy would be)"""
    torque_penalty: float = PAPER_TORQUE_WEIGHT
    """penalty method only: weight w of the reward term -w * ||tau||^2 (paper 0.0002; 0 gives the lambda=0 baseline)"""
    energy_terminal: Literal["cut", "bootstrap"] = "cut"
    """how the energy objective's GAE treats a termination (a fall): cut (the paper's, read literally: the terminal state's energy value is 0, so a fall ends the energy bill and the energy gradient rewards falling) or bootstrap (from the energy critic on info["final_obs"], as at a truncation: a fall saves no energy); the task objective's bootstrap is always cut"""
    energy_grad: Literal["all", "mean"] = "all"
    """pegrad / pegrad-chain: g_E over every policy parameter (all, the paper's) or over the mean network only (mean: its log-std entries zeroed before the projection); the deployed policy is the mean, so the energy its exploration noise costs is not energy the robot spends"""
    task_ref: Literal["minibatch", "ema"] = "minibatch"
    """pegrad: what g_E is projected against: this minibatch's g_R (the paper) or `ema`, g_R averaged over the actor steps with Adam's beta1 (bias-corrected), a less noisy task direction (sac_pegrad.py's default); the cap stays this minibatch's ||g_R||"""
    projection: Literal["gradient", "step"] = "gradient"
    """pegrad: where Algorithm 1 projects: on the gradients handed to Adam (gradient, the paper's) or on the steps Adam takes (step: Adam steps on g_R alone, as the lambda-0 control does, and an Adam step of g_E with its own moments is projected orthogonal to the task direction and capped at the task step's norm, so the applied energy step leaves the task loss unchanged to first order, momentum included; under plain SGD the two are the same)"""
    step_basis: Literal["ref", "ref+task"] = "ref"
    """--projection step: what the energy step is projected orthogonal to: ref (the task direction, --task-ref's g_R or its average) or ref+task (that and the task step itself: Adam's step is not along g_R, so an energy step orthogonal to g_R can still point against the task step and take back its displacement)"""
    kl_source: Literal["step", "task"] = "step"
    """what the adaptive-KL learning rate reads: the KL of the policy as stepped (step, the paper's and legged_gym's), or, with --method pegrad --projection step, the KL of the policy with this iteration's energy steps taken out (task: the task steps alone set the learning rate, so the energy step does not spend their KL budget; it stays capped at the task step's norm)"""
    energy_value_coef: float = 1e-3
    """the energy critic learns the value of energy x this (a fixed change of units keeping its targets O(1); not a loss weight: each objective's advantage is normalised, and the lambda method divides it out again); called --energy-scale before"""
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
    # ---- command curriculum (off by default: the paper's full command range from the start) ------
    cmd_curriculum: bool = False
    """start the training commands in --cmd-start-vx/vy/wz and widen them towards the task's full ranges (envs.go2.COMMAND_RANGES) each iteration whose velocity tracking beats --cmd-curriculum-threshold"""
    cmd_start_vx: tuple[float, float] = (0.4, 0.6)
    """curriculum: the forward-velocity command range at level 0 (m/s)"""
    cmd_start_vy: tuple[float, float] = (0.0, 0.0)
    """curriculum: the lateral-velocity command range at level 0 (m/s)"""
    cmd_start_wz: tuple[float, float] = (0.0, 0.0)
    """curriculum: the yaw-rate command range at level 0 (rad/s)"""
    cmd_curriculum_threshold: float = 0.8
    """curriculum: widen when the rollout's mean tracking term exp(-|v_cmd - v|^2 / 0.25) over its steps with a moving command exceeds this"""
    cmd_curriculum_step: float = 0.05
    """curriculum: level increment per iteration that beats the threshold (level 0: the start ranges, 1: the full ranges)"""



# ---------- Pure pieces: GAE, style reward, projections (no env needed; tested in tests/test_ppo_go2.py)

def gae(rewards, values, next_values, terminated, truncated, gamma: float, lam: float, keep_bootstrap=None):
    """Generalised advantage estimation with truncation handled by bootstrapping.

    rewards, values, next_values: (T, N) or (T, N, K) (K objectives at once); terminated,
    truncated: (T, N) bool. ``next_values[t]`` is V(s_{t+1}) of the SAME episode: the critic on
    ``info["final_obs"]`` where the episode ended at t, else on the next observation. A
    termination cuts the bootstrap (a terminal state's value is 0); a truncation keeps it; either
    stops the recursion (the next step belongs to a new episode). ``keep_bootstrap``: optional (K,)
    bool, the objectives whose bootstrap a termination does NOT cut (``--energy-terminal
    bootstrap``: a fall does not end the energy bill). Returns (advantages, returns).
    """
    term = terminated.to(rewards.dtype)
    done = (terminated | truncated).to(rewards.dtype)
    if rewards.dim() == 3:
        term, done = term.unsqueeze(-1), done.unsqueeze(-1)
        if keep_bootstrap is not None:
            term = term * (~keep_bootstrap.to(term.device)).to(rewards.dtype)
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


def pegrad_project(g_r: torch.Tensor, g_e: torch.Tensor, eps: float = 1e-300, ref: Optional[torch.Tensor] = None):
    """Algorithm 1 (PEGrad) on two flat gradients, branch-free; returns ``(update, proj_stats)``.

    The same contract, numerics and stats keys as ``sac_pegrad.pegrad_project`` (and the same
    shared tests in tests/test_projection.py): g_E_perp = g_E - (g_R.g_E / g_R.g_R) g_R, rescaled
    by min(1, ||g_R|| / ||g_E_perp||); update = g_R + g_E_perp (so ``update - g_r`` is the
    rescaled g_E_perp). float64 arithmetic, results in the input dtype; g_R = 0 gives update = 0,
    g_E = 0 gives update = g_R, never NaN. ``proj_stats`` (0-dim): cos, norm_gr, norm_ge,
    norm_ge_perp (after the rescale), rescaled (1.0 where the rescale fired). ``ref`` (``--task-ref
    ema``): g_E is projected orthogonal to ``ref`` instead of g_R; the cap is still ||g_R||
    (+ stat cos_gr_ref).
    """
    r = g_r.to(torch.float64, copy=True)
    perp = g_e.to(torch.float64, copy=True)  # becomes g_E_perp in place
    rr, ee, re = r @ r, perp @ perp, r @ perp
    d = r if ref is None else ref.to(torch.float64)  # the direction g_E is projected against
    dd, de = (rr, re) if ref is None else (d @ d, d @ perp)
    perp.addcmul_(d, -de / dd.clamp_min(eps))
    n_r, n_e, n_p = rr.sqrt(), ee.sqrt(), torch.linalg.vector_norm(perp)
    scale = torch.clamp(n_r / n_p.clamp_min(eps), max=1.0)
    update = r.addcmul_(perp, scale)
    proj_stats = {"cos": re / (n_r * n_e).clamp_min(eps), "norm_gr": n_r, "norm_ge": n_e,
             "norm_ge_perp": scale * n_p, "rescaled": (n_p > n_r).double()}
    if ref is not None:
        proj_stats["cos_gr_ref"] = (d @ g_r.to(torch.float64)) / (dd.sqrt() * n_r).clamp_min(eps)
    return update.to(g_r.dtype), {k: v.to(g_r.dtype) for k, v in proj_stats.items()}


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
    diag = {"norms": norms, "cos_to_top": (grads @ g0) / (norms * n0).clamp_min(eps * eps),
            "perp_norms": torch.stack(perp_norms), "rescaled": torch.stack(rescaled)}
    return update, torch.stack(perps), diag


def command_ranges_at(level: float, start: dict, full: dict) -> dict:
    """Command curriculum: each bound moves linearly from ``start`` (level 0) to ``full`` (level 1);
    ``level`` is clipped to [0, 1]. start, full: {"vx": (lo, hi), "vy": ..., "wz": ...}."""
    a = min(max(float(level), 0.0), 1.0)
    return {k: tuple(float((1.0 - a) * s0 + a * f0) for s0, f0 in zip(start[k], full[k])) for k in full}


def next_cmd_level(level: float, tracking: float, threshold: float, step: float) -> float:
    """Command curriculum: ``level + step`` (at most 1) when ``tracking`` (the mean velocity-tracking
    term of the rollout's moving-command steps) exceeds ``threshold``, else ``level``; a rollout
    without moving commands (tracking NaN) leaves it."""
    return min(1.0, level + step) if math.isfinite(tracking) and tracking > threshold else level


def curriculum_ranges(args: "Args", level: float) -> dict:
    from envs.go2 import COMMAND_RANGES
    start = {"vx": args.cmd_start_vx, "vy": args.cmd_start_vy, "wz": args.cmd_start_wz}
    return command_ranges_at(level, start, COMMAND_RANGES)


# ---------- Networks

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
    """Running mean/variance (parallel Welford; count starts at 1e-4), as buffers; identity when disabled."""

    def __init__(self, dim: int, clip: float = 10.0, enabled: bool = True):
        super().__init__()
        self.enabled = enabled
        self.register_buffer("mean", torch.zeros(dim, dtype=torch.float64))
        self.register_buffer("var", torch.ones(dim, dtype=torch.float64))
        self.register_buffer("count", torch.tensor(1e-4, dtype=torch.float64))
        self.clip = clip

    @torch.no_grad()
    def update(self, x: torch.Tensor) -> None:
        if not self.enabled:
            return
        x = x.to(torch.float64).reshape(-1, self.mean.shape[0])
        b_mean, b_var, b = x.mean(0), x.var(0, unbiased=False), x.shape[0]
        delta, tot = b_mean - self.mean, self.count + b
        m2 = self.var * self.count + b_var * b + delta.pow(2) * self.count * b / tot
        self.mean.add_(delta * b / tot)
        self.var.copy_(m2 / tot)
        self.count.copy_(tot)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not self.enabled:
            return x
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
    """BCE (demo = 1, policy = 0) + gp_coef * E_demo ||d logit / d x||^2 (x = normalised input);
    returns (loss, diagnostics dict of 0-dim tensors: bce, grad_penalty, acc_demo, acc_policy)."""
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


# ---------- Methods: their objectives with a critic, in priority order (row 0 of the projection is the top)
OBJECTIVES = {"pegrad": ("task", "energy"), "lambda": ("task", "energy"), "penalty": ("task",),
              "pegrad-chain": ("task", "style", "energy")}


def objective_rewards(method: str, task_r, style_r, energy, torque_term, args) -> torch.Tensor:
    """(T, N, K) per-objective rewards. task_r: env reward (no torque penalty); style_r: scaled
    style reward; energy: per-step energy; torque_term: the env's -||tau||^2 at weight 1."""
    if method == "penalty":
        return (task_r + style_r + args.torque_penalty * torque_term).unsqueeze(-1)
    e = energy * args.energy_value_coef
    if method == "pegrad-chain":
        return torch.stack([task_r, style_r, e], -1)
    return torch.stack([task_r + style_r, e], -1)


def scalarised_advantage(adv: torch.Tensor, lam: float, reward_dt: float, energy_value_coef: float) -> torch.Tensor:
    """``lambda`` method: A_r - lam * A_e (Appendix "Multi-Objective PPO").

    adv (..., 2) = (task advantage, advantage of energy * energy_value_coef). The energy is weighted
    like every env reward term (x dt) and in its own units, so by the linearity of GAE this is
    exactly the advantage of the penalised reward r - lam * dt * e (tested)."""
    return adv[..., 0] - lam * reward_dt * adv[..., 1] / energy_value_coef


def validate(args: Args) -> None:
    """One-line errors for bad values (tyro already checked the types and the choices)."""
    run_harness.check_ranges(
        args, at_least_1=("num_envs", "num_steps", "num_minibatches", "update_epochs", "eval_episodes", "disc_batch_size"),
        positive=("learning_rate", "disc_learning_rate", "energy_value_coef", "init_noise_std", "stand_seconds", "walk_speed",
                  "walk_distance"), unit_interval=("gamma", "gae_lambda"), finite_non_negative=("lam", "torque_penalty"),
        non_negative=("total_timesteps", "clip_coef", "ent_coef", "vf_coef", "max_grad_norm", "desired_kl",
                      "disc_grad_penalty", "style_coef", "checkpoint_every", "eval_every", "stand_burnin_s",
                      "walk_startup_s", "walk_slowdown_s"))
    if (args.num_envs * args.num_steps) % args.num_minibatches:
        run_harness.fail(f"--num-envs x --num-steps ({args.num_envs * args.num_steps}) must be divisible by "
                         f"--num-minibatches ({args.num_minibatches})")
    if args.cmd_curriculum:
        if args.env_backend == "warp":
            run_harness.fail("--cmd-curriculum needs a C backend (--env-backend rollout or loop); the warp backend samples the full ranges")
        if not (0 <= args.cmd_curriculum_threshold <= 1 and 0 < args.cmd_curriculum_step <= 1):
            run_harness.fail(f"--cmd-curriculum-threshold must be in [0, 1] and --cmd-curriculum-step in (0, 1], got "
                             f"{args.cmd_curriculum_threshold} and {args.cmd_curriculum_step}")
        for k in ("vx", "vy", "wz"):
            lo, hi = getattr(args, f"cmd_start_{k}")
            if not (math.isfinite(lo) and math.isfinite(hi) and lo <= hi):
                run_harness.fail(f"--cmd-start-{k} must be two finite numbers LO HI with LO <= HI, got {lo} {hi}")
    if args.joint_damping is not None and not (math.isfinite(args.joint_damping) and args.joint_damping >= 0):
        run_harness.fail(f"--joint-damping must be a finite number >= 0 (N m s/rad), got {args.joint_damping}")
    if args.kp is not None and not (math.isfinite(args.kp) and args.kp > 0):
        run_harness.fail(f"--kp must be a finite number > 0 (N m/rad), got {args.kp}")
    if args.task_ref != "minibatch" and args.method != "pegrad":
        run_harness.fail(f"--task-ref {args.task_ref} needs --method pegrad, got --method {args.method}")
    if args.projection != "gradient" and args.method != "pegrad":
        run_harness.fail(f"--projection {args.projection} needs --method pegrad, got --method {args.method}")
    if args.step_basis != "ref" and (args.method != "pegrad" or args.projection != "step"):
        run_harness.fail(f"--step-basis {args.step_basis} needs --method pegrad --projection step, "
                         f"got --method {args.method} --projection {args.projection}")
    if args.kl_source == "task" and (args.method != "pegrad" or args.projection != "step"):
        run_harness.fail(f"--kl-source task needs --method pegrad --projection step (a separate energy step to take out), "
                         f"got --method {args.method} --projection {args.projection}")
    if args.energy_grad != "all" and args.method not in ("pegrad", "pegrad-chain"):
        run_harness.fail(f"--energy-grad {args.energy_grad} needs --method pegrad or pegrad-chain (a separate energy gradient), "
                         f"got --method {args.method}")
    if not 0 < args.style_eps < 1:
        run_harness.fail(f"--style-eps must be in (0, 1), got {args.style_eps}")
    if min(args.actor_hidden + args.critic_hidden + args.disc_hidden + (1,)) < 1 or \
            not (args.actor_hidden and args.critic_hidden and args.disc_hidden):
        run_harness.fail("--actor-hidden, --critic-hidden and --disc-hidden need at least one positive size")


def parse_args(argv=None) -> run_harness.Cli:
    """tyro (run_harness.parse_cli): one-line errors; with --resume the stored Args are the defaults."""
    return run_harness.parse_cli(Args, argv, validate)


# ---------- The deployable policy (the evaluation protocols: envs/go2_protocols.py)

def env_options(args: Args) -> dict:
    """The training env's ``envs.make_env("go2-saw", **options)`` kwargs (evaluations: EVAL_OPTIONS)."""
    opts = {"domain_randomization": args.domain_randomization, "obs_noise": args.obs_noise}
    if args.env_backend == "warp":  # the model variant of the warp backend; evaluations use it too
        from envs.go2 import GPU_MODEL_OPTIONS
        opts["model_options"] = dict(GPU_MODEL_OPTIONS)
    if args.joint_damping is not None:
        opts["model_options"] = {**opts.get("model_options", {}), "joint_damping": args.joint_damping}
    if args.kp is not None:
        opts["model_options"] = {**opts.get("model_options", {}), "kp": args.kp}
    return opts


def load_policy(ckpt: dict, device="cpu"):
    """Contract: checkpoint dict -> policy(obs (N, 48) float32 ndarray) -> action (N, 12) ndarray;
    ``policy.module`` is the deployable ``nn.Module`` (normaliser inside; ``export_policy.py``)."""
    from export_policy import DeployPolicy, numpy_policy
    cfg = ckpt["args"]
    actor = Actor(ckpt["obs_dim"], ckpt["act_dim"], tuple(cfg["actor_hidden"]), cfg["init_noise_std"])
    rms = RunningMeanStd(ckpt["obs_dim"])
    actor.load_state_dict(ckpt["actor"])
    rms.load_state_dict(ckpt["obs_rms"])
    std = torch.sqrt(rms.var + 1e-8)
    pol = DeployPolicy(actor.mean, rms.mean, std, rms.clip) if cfg["norm_obs"] else DeployPolicy(actor.mean)
    return numpy_policy(pol, ckpt["obs_dim"], device)


# ---------- Training: learner, rollout, update steps, the loop

def torque_term(info, venv) -> np.ndarray:
    """-dt ||tau||^2 at weight 1 (the env reports the torque term at the paper's -0.0002)."""
    x = info["torque_sq"]  # the warp backend's tensors stay on their device
    return -float(venv.reward_dt_scale) * (x.double() if torch.is_tensor(x) else np.asarray(x, dtype=np.float64))


class Learner:
    """The networks and their optimisers (what a checkpoint holds besides the env and the RNGs)."""

    PARTS = ("actor", "critics", "disc", "obs_rms", "actor_opt", "critic_opt", "disc_opt")

    def __init__(self, args: Args, obs_dim: int, act_dim: int, demos, k: int, device):
        frames = torch.as_tensor(np.asarray(demos.frames), dtype=torch.float32)
        amp_mean, amp_std = torch.cat([frames.mean(0)] * 2), torch.cat([frames.std(0).clamp_min(1e-3)] * 2)
        self.actor = Actor(obs_dim, act_dim, args.actor_hidden, args.init_noise_std).to(device)
        self.critics = Critics(obs_dim, args.critic_hidden, k, args.separate_critics).to(device)
        self.disc = Discriminator(frames.shape[1], args.disc_hidden, amp_mean, amp_std).to(device)
        self.obs_rms = RunningMeanStd(obs_dim, enabled=args.norm_obs).to(device)
        self.actor_opt = torch.optim.Adam(self.actor.parameters(), lr=args.learning_rate, eps=1e-5)
        self.critic_opt = torch.optim.Adam(self.critics.parameters(), lr=args.learning_rate, eps=1e-5)
        self.disc_opt = torch.optim.Adam(self.disc.parameters(), lr=args.disc_learning_rate, eps=1e-5)
        self.actor_params = list(self.actor.parameters())
        offsets = np.cumsum([0] + [p.numel() for p in self.actor_params])
        i = next(i for i, p in enumerate(self.actor_params) if p is self.actor.log_std)
        self.log_std_slice = slice(int(offsets[i]), int(offsets[i + 1]))  # its entries in a flat actor gradient
        self.gr_ema = torch.zeros(int(offsets[-1]), device=device)  # g_R's running average (--task-ref ema; step diagnostics)
        self.gr_ema_n = 0  # and its count (bias correction)
        self.m_energy = torch.zeros(int(offsets[-1]), device=device)  # the energy parts' share of Adam's first moment
        self.v_energy = torch.zeros(int(offsets[-1]), device=device)  # --projection step: g_E's own second moment
        self.energy_disp = torch.zeros(int(offsets[-1]), device=device)  # --projection step: this iteration's energy steps, summed

    lr = property(lambda self: self.actor_opt.param_groups[0]["lr"])

    def set_lr(self, lr: float) -> None:
        for g in self.actor_opt.param_groups + self.critic_opt.param_groups:
            g["lr"] = lr

    def state_dict(self) -> dict:
        return {**{k: getattr(self, k).state_dict() for k in self.PARTS}, "gr_ema": self.gr_ema.clone(), "gr_ema_n": self.gr_ema_n,
                "m_energy": self.m_energy.clone(), "v_energy": self.v_energy.clone()}

    def load_state_dict(self, d: dict) -> None:
        for k in self.PARTS:
            getattr(self, k).load_state_dict(d[k])
        if "gr_ema" in d:  # checkpoints from before --task-ref have none (and ran with minibatch)
            self.gr_ema.copy_(d["gr_ema"])
            self.gr_ema_n = int(d["gr_ema_n"])
        if "m_energy" in d:  # older checkpoints: the energy share of the momentum restarts at 0 (diagnostics only)
            self.m_energy.copy_(d["m_energy"])
        if "v_energy" in d:
            self.v_energy.copy_(d["v_energy"])

    def gr_avg(self) -> torch.Tensor:
        """g_R's bias-corrected running average m / (1 - beta1^n)."""
        b1 = self.actor_opt.param_groups[0]["betas"][0]
        return self.gr_ema / max(1 - b1 ** self.gr_ema_n, 1 - b1)

    def task_ref(self, g_r: torch.Tensor) -> torch.Tensor:
        """``--task-ref ema``: fold g_R into its running average (Adam's beta1; a non-finite g_R, whose
        step is skipped, is left out) and return :meth:`gr_avg`."""
        b1 = self.actor_opt.param_groups[0]["betas"][0]
        if bool(torch.isfinite(g_r).all()):
            self.gr_ema.mul_(b1).add_(g_r, alpha=1 - b1)
            self.gr_ema_n += 1
        return self.gr_avg()

    def step_parts(self, g_top: torch.Tensor, applied: torch.Tensor, clipped_energy: Optional[torch.Tensor]):
        """Before the actor's Adam step on ``applied`` (the clipped update): that step split exactly into
        its task and energy parts, momentum included (``sac_optim.momentum_split``: Adam's first moment
        is linear in what it is handed, so the energy parts' own beta1 average, ``m_energy``, gives
        the energy part of the step). Returns ``(stats, m_energy_next)``; the caller stores
        ``m_energy_next`` and logs the stats only if the step is taken. Stats: each part's
        first-order change of the task loss along this minibatch's ``g_top`` (``dLR_*``) and along
        g_R's running average (``dLRavg_*``), and the energy part's share of the step's norm.
        ``clipped_energy`` None (the methods without an energy part): ``dLR_task`` is the whole step's,
        so the lambda-0 control reads like PEGrad's task part.
        """
        b1 = self.actor_opt.param_groups[0]["betas"][0]
        m_next = self.m_energy if clipped_energy is None else b1 * self.m_energy + (1 - b1) * clipped_energy
        st = momentum_split(self.actor_opt, self.actor_params, g_top, applied, m_next, ref=self.gr_avg())
        names = {"mom_dLR_task": "dLR_task", "mom_dLRref_task": "dLRavg_task"}
        if clipped_energy is not None:
            names.update(mom_dLR_energy="dLR_energy", mom_dLRref_energy="dLRavg_energy", mom_energy_share="energy_share")
        return {f"step/{v}": st[k] for k, v in names.items()}, m_next

    def energy_step(self, g_e: torch.Tensor, g_top: torch.Tensor, ref: torch.Tensor, delta_task: torch.Tensor,
                    max_norm: float, basis: str = "ref") -> dict:
        """``--projection step``, after Adam's step on g_R alone (``delta_task``): Algorithm 1 on the steps.

        The energy step is an Adam step of the clipped g_E with its own moments (``m_energy``,
        ``v_energy``), so each coordinate moves by at most about lr, as in any Adam step. It is
        projected orthogonal to ``ref`` (g_R or its running average, ``--task-ref``), rescaled to at
        most ``||delta_task||`` and added to the parameters: ``ref . delta_energy = 0``, so it leaves
        the task loss unchanged to first order. ``basis`` "ref+task" (``--step-basis``) projects it
        orthogonal to ``delta_task`` as well (Gram-Schmidt on the two), so it takes back none of the
        task step. A non-finite g_E adds no energy step (and leaves the moments as they were).
        Returns the step diagnostics of :meth:`step_parts`, and ``cos_task_energy``, the cosine of the
        task and energy steps. (Dividing g_E's
        average by the task step's denominator instead, as a first version did, concentrates the
        energy step on the coordinates g_R leaves still.)
        """
        if not torch.isfinite(g_e).all():
            return {}
        g = self.actor_opt.param_groups[0]
        (b1, beta2), eps, lr = g["betas"], g["eps"], g["lr"]
        g_e = g_e * (max_norm / (g_e.norm() + 1e-6)).clamp(max=1.0)
        self.m_energy.mul_(b1).add_(g_e, alpha=1 - b1)
        self.v_energy.mul_(beta2).addcmul_(g_e, g_e, value=1 - beta2)
        t = adam_moments(self.actor_opt, self.actor_params)[2]
        den = (self.v_energy.double() / (1 - beta2 ** t)).sqrt() + eps
        d_e = -lr * (self.m_energy.double() / (1 - b1 ** t)) / den
        r, d_t = ref.double(), delta_task.double()
        d_e -= (r @ d_e) / (r @ r).clamp_min(1e-300) * r
        if basis == "ref+task":  # and the task step's part orthogonal to ref
            q = d_t - (r @ d_t) / (r @ r).clamp_min(1e-300) * r
            d_e -= (q @ d_e) / (q @ q).clamp_min(1e-300) * q
        n_t, n_e = d_t.norm(), d_e.norm()
        d_e *= (n_t / n_e.clamp_min(1e-300)).clamp(max=1.0)
        with torch.no_grad():
            step = d_e.to(delta_task.dtype)
            for p, x in zip(self.actor_params, step.split([p.numel() for p in self.actor_params])):
                p.add_(x.view_as(p))
            self.energy_disp.add_(step)
        gt, avg = g_top.double(), self.gr_avg().double()
        out = {"dLR_task": gt @ d_t, "dLRavg_task": avg @ d_t, "dLR_energy": gt @ d_e,
               "dLRavg_energy": avg @ d_e, "energy_share": d_e.norm() / (d_t + d_e).norm().clamp_min(1e-30),
               "rescale_frac": (n_e > n_t).double(), "cos_task_energy": (d_t @ d_e) / (n_t * d_e.norm()).clamp_min(1e-300)}
        return {f"step/{k}": x.float() for k, x in out.items()}

    @torch.no_grad()
    def task_kl(self, obs: torch.Tensor, act: torch.Tensor, old_logp: torch.Tensor) -> torch.Tensor:
        """``--kl-source task``: the approximate KL from the rollout's policy to this one with this
        iteration's energy steps (``energy_disp``) taken out, i.e. to where the task steps alone
        have moved it. The parameters are swapped for ``p - d`` and the very same tensors put back,
        so nothing is rounded."""
        kept = [p.data for p in self.actor_params]
        try:
            for p, d in zip(self.actor_params, self.energy_disp.split([p.numel() for p in self.actor_params])):
                p.data = p.data - d.view_as(p)
            logratio = self.actor.dist(obs).log_prob(act).sum(-1) - old_logp
        finally:
            for p, x in zip(self.actor_params, kept):
                p.data = x
        return ((logratio.exp() - 1) - logratio).mean()


class Rollout:
    """One rollout's storage, (T, N, ...) tensors."""

    def __init__(self, args: Args, obs_dim: int, act_dim: int, k: int, amp_dim: int, device):
        def z(*shape, dtype=torch.float32):
            return torch.zeros(args.num_steps, args.num_envs, *shape, dtype=dtype, device=device)
        self.obs, self.act, self.logp, self.val, self.final_val = z(obs_dim), z(act_dim), z(), z(k), z(k)
        self.term, self.trunc = z(dtype=torch.bool), z(dtype=torch.bool)
        self.task, self.energy, self.torque, self.amp_s, self.amp_s2 = z(), z(), z(), z(amp_dim), z(amp_dim)


def collect_rollout(venv, L: Learner, args: Args, buf: Rollout, obs, amp_prev, global_step: int, progress):
    """``num_steps`` steps of every env with the stochastic policy into ``buf``.
    Returns (obs, amp_prev, V(last obs), episode statistics of the episodes that ended).

    Env outputs go through ``dev`` (a no-op for the warp backend's tensors, which stay on the device);
    ``final_obs`` bootstrapping uses ``torch.where`` and the episode statistics are gathered on the
    device and read once per rollout, so the warp backend's rollout makes no host copy per step."""
    dev_, on_device = buf.obs.device, args.env_backend == "warp"

    def dev(x, dtype=torch.float32):
        return torch.as_tensor(x, dtype=dtype, device=dev_)
    ended, unstable = [], torch.zeros((), dtype=torch.int64, device=dev_)
    terms, track = {}, torch.zeros(2, dtype=torch.float64, device=dev_)  # tracking: (sum, count) over moving commands
    w_track = float(venv.reward_weights["lin_vel_xy"]) * float(venv.reward_dt_scale)
    for t in range(args.num_steps):
        raw = dev(obs)
        L.obs_rms.update(raw)
        o = L.obs_rms(raw)
        with torch.no_grad():
            d = L.actor.dist(o)
            a = d.sample()
            buf.logp[t], buf.val[t] = d.log_prob(a).sum(-1), L.critics(o)
        buf.obs[t], buf.act[t] = o, a
        cmd = dev(venv.commands, torch.float64).clone()  # the command this step tracks (before any resample)
        obs, rew, term, trunc, info = venv.step(a if on_device else a.cpu().numpy())
        for k, v in info["reward_terms"].items():  # weighted, x dt (as the env reports them)
            terms[k] = terms.get(k, 0.0) + dev(v, torch.float64).sum()
        moving = torch.hypot(cmd[:, 0], cmd[:, 1]) > 0.1
        trk = dev(info["reward_terms"]["lin_vel_xy"], torch.float64) / w_track  # exp(-|v_cmd - v|^2 / 0.25)
        track += torch.stack([torch.where(moving, trk, 0.0).sum(), moving.sum().double()])
        buf.amp_s[t] = amp_prev
        buf.amp_s2[t] = dev(info["amp_obs"])
        amp_prev = dev(venv.amp_obs())
        buf.task[t] = dev(rew)
        buf.energy[t] = dev(info["energy"])
        if args.method == "penalty":
            buf.torque[t] = dev(torque_term(info, venv))
        buf.term[t], buf.trunc[t] = dev(term, torch.bool), dev(trunc, torch.bool)
        done = buf.term[t] | buf.trunc[t]
        fo = dev(info["final_obs"])  # truncation bootstraps from the old episode's last observation
        with torch.no_grad():
            buf.final_val[t] = torch.where(done[:, None], L.critics(L.obs_rms(fo)), 0.0)
        ended.append(torch.stack([dev(info["_episode"], torch.float64)] +
                                 [dev(info["episode"][k], torch.float64) for k in ("r", "l", "e")], -1))
        unstable += dev(info["physics_unstable"], torch.bool).sum()
        global_step += args.num_envs
        progress.update(global_step)
    ep = torch.cat(ended)  # one host copy per rollout
    ep = ep[ep[:, 0] > 0].cpu().numpy()
    episodes = {"r": list(ep[:, 1]), "l": list(ep[:, 2]), "e": list(ep[:, 3]), "physics_resets": int(unstable.item())}
    n_steps = args.num_steps * args.num_envs
    episodes["terms"] = {k: float(v) / n_steps for k, v in terms.items()}  # mean per env step
    tr = track.cpu().numpy()
    episodes["tracking"] = float(tr[0] / tr[1]) if tr[1] > 0 else float("nan")
    if episodes["r"]:
        progress.update(global_step, **{"return": float(np.mean(episodes["r"])),
                                        "energy": float(np.sum(episodes["e"]) / max(np.sum(episodes["l"]), 1))})
    with torch.no_grad():
        last_v = L.critics(L.obs_rms(dev(obs)))
    return obs, amp_prev, last_v, episodes


def flat_grads(losses, params) -> list[torch.Tensor]:
    """The flat gradient of each loss over ``params`` (zeros where a loss does not reach one)."""
    gs = [torch.autograd.grad(lk, params, retain_graph=k < len(losses) - 1, allow_unused=True) for k, lk in enumerate(losses)]
    return [torch.cat([(g if g is not None else torch.zeros_like(p)).reshape(-1) for g, p in zip(gk, params)]) for gk in gs]


def update_actor(L: Learner, args: Args, mb: dict, objs, reward_dt: float) -> dict:
    """One clipped-surrogate step of the policy on minibatch ``mb``; returns its logged values.
    PEGrad/pegrad-chain hand the projected combination of the objectives' gradients to Adam."""
    d = L.actor.dist(mb["obs"])
    newlogp = d.log_prob(mb["act"]).sum(-1)
    entropy = d.entropy().sum(-1).mean()
    logratio = newlogp - mb["logp"]
    ratio = logratio.exp()
    with torch.no_grad():
        out = {"approx_kl": ((ratio - 1) - logratio).mean(), "clipfrac": ((ratio - 1.0).abs() > args.clip_coef).float().mean()}
    if args.kl_source == "task":
        out["approx_kl_task"] = L.task_kl(mb["obs"], mb["act"], mb["logp"])
    adv, signs = mb["adv"], torch.tensor([-1.0 if o == "energy" else 1.0 for o in objs], device=ratio.device)
    if args.method == "lambda":
        adv, signs = scalarised_advantage(adv, args.lam, reward_dt, args.energy_value_coef).unsqueeze(-1), signs[:1]
    if args.norm_adv:
        adv = (adv - adv.mean(0)) / (adv.std(0) + 1e-8)
    adv = adv * signs  # every surrogate is maximised (energy's advantage enters negated)
    r_ = ratio.unsqueeze(-1)
    pg = torch.max(-adv * r_, -adv * r_.clamp(1 - args.clip_coef, 1 + args.clip_coef)).mean(0)
    top_loss = pg[0] - args.ent_coef * entropy
    K = len(objs)
    out.update({f"policy_loss_{objs[k] if pg.shape[0] == K else 'scalarised'}": pg[k].detach() for k in range(pg.shape[0])})
    out["entropy"] = entropy.detach()

    # ALGO LOGIC: the objectives' gradients over the policy parameters, projected (Algorithm 1)
    L.actor_opt.zero_grad(set_to_none=False)
    if args.method in ("pegrad", "pegrad-chain"):
        flat = flat_grads([top_loss] + [pg[k] for k in range(1, K)], L.actor_params)
        if args.energy_grad == "mean":  # the energy gradient shapes the deployed (mean) policy, not the exploration noise
            flat[objs.index("energy")][L.log_std_slice] = 0.0
        avg = L.task_ref(flat[0])  # g_R's running average: the step diagnostics' task direction
        if K == 2:
            ref = avg if args.task_ref == "ema" else None
            update, st = pegrad_project(flat[0], flat[1], ref=ref)
            out.update({"pegrad/cos_gr_ge": st["cos"], "pegrad/norm_gr": st["norm_gr"], "pegrad/norm_ge": st["norm_ge"]})
            if args.projection == "step":  # Adam steps on g_R; the energy step is projected after it (Learner.energy_step)
                update = flat[0]
            else:
                out.update({"pegrad/norm_ge_perp": st["norm_ge_perp"], "pegrad/rescale_frac": st["rescaled"]})
            if ref is not None:
                out["pegrad/cos_gr_ref"] = st["cos_gr_ref"]
        else:
            update, _, dg = chain_project(torch.stack(flat))
            for k in range(1, K):  # per lower objective; the pegrad/*_ge ones are the lowest's (energy)
                out.update({f"pegrad/cos_{objs[0]}_{objs[k]}": dg["cos_to_top"][k], f"pegrad/norm_{objs[k]}": dg["norms"][k],
                            f"pegrad/norm_{objs[k]}_perp": dg["perp_norms"][k], f"pegrad/rescale_frac_{objs[k]}": dg["rescaled"][k]})
            out.update({"pegrad/norm_gr": dg["norms"][0], "pegrad/cos_gr_ge": dg["cos_to_top"][-1], "pegrad/norm_ge": dg["norms"][-1],
                        "pegrad/norm_ge_perp": dg["perp_norms"][-1], "pegrad/rescale_frac": dg["rescaled"][-1]})
        for p, g in zip(L.actor_params, update.split([p.numel() for p in L.actor_params])):
            p.grad = g.view_as(p).clone()
        g_top, energy_part = flat[0], update - flat[0]
    else:
        top_loss.backward()
        g_top = torch.cat([p.grad.reshape(-1) for p in L.actor_params])
        L.task_ref(g_top)
        energy_part = None
    norm = nn.utils.clip_grad_norm_(L.actor_params, args.max_grad_norm)
    clip = (args.max_grad_norm / (norm + 1e-6)).clamp(max=1.0)  # the factor clip_grad_norm_ applied
    if args.projection == "step":  # the task step is read off the parameters, the energy step added after it
        before = torch.cat([p.detach().reshape(-1) for p in L.actor_params])
    else:
        parts, m_next = L.step_parts(g_top, torch.cat([p.grad.reshape(-1) for p in L.actor_params]),
                                     None if energy_part is None else clip * energy_part)
    stepped = run_harness.step_if_finite(L.actor_opt, L.actor_params)
    out["skipped_updates"] = float(not stepped)
    out["step/clip_scale"] = clip.detach()
    if stepped and args.projection == "step":
        delta_task = torch.cat([p.detach().reshape(-1) for p in L.actor_params]) - before
        out.update(L.energy_step(flat[1], g_top, avg if args.task_ref == "ema" else g_top, delta_task, args.max_grad_norm,
                                 args.step_basis))
    elif stepped:
        L.m_energy.copy_(m_next)
        out.update(parts)
    return out


def update_critics(L: Learner, args: Args, mb: dict, objs) -> dict:
    """Clipped value loss of every objective on minibatch ``mb``; returns the losses."""
    newv = L.critics(mb["obs"])
    if args.clip_vloss:
        v_clip = mb["val"] + (newv - mb["val"]).clamp(-args.clip_coef, args.clip_coef)
        v_loss = 0.5 * torch.max((newv - mb["ret"]) ** 2, (v_clip - mb["ret"]) ** 2).mean(0)
    else:
        v_loss = 0.5 * ((newv - mb["ret"]) ** 2).mean(0)
    L.critic_opt.zero_grad()
    loss = args.vf_coef * v_loss.sum()
    loss.backward()
    nn.utils.clip_grad_norm_(L.critics.parameters(), args.max_grad_norm)
    skipped = not run_harness.step_if_finite(L.critic_opt, loss=loss)
    return {**{f"value_loss_{o}": v_loss[k].detach() for k, o in enumerate(objs)}, "skipped_updates": float(skipped)}


def update_disc(L: Learner, args: Args, pol_s, pol_s2, demo_s, demo_s2) -> dict:
    """One discriminator step: demonstration pairs against the policy's transitions."""
    f = lambda x: torch.as_tensor(x, dtype=torch.float32, device=pol_s.device)  # noqa: E731
    d_loss, dd = discriminator_loss(L.disc, f(demo_s), f(demo_s2), pol_s, pol_s2, args.disc_grad_penalty)
    L.disc_opt.zero_grad()
    d_loss.backward()
    skipped = not run_harness.step_if_finite(L.disc_opt, loss=d_loss)
    return {"disc_loss": d_loss.detach(), **{f"disc_{k}": v for k, v in dd.items()}, "skipped_updates": float(skipped)}


def adapt_lr(L: Learner, args: Args, approx_kl: float) -> None:
    """legged_gym's adaptive schedule: lr / 1.5 above 2x the desired KL, x 1.5 below half of it."""
    if args.desired_kl > 0 and approx_kl > 2.0 * args.desired_kl:
        L.set_lr(max(1e-5, L.lr / 1.5))
    elif args.desired_kl > 0 and 0.0 < approx_kl < 0.5 * args.desired_kl:
        L.set_lr(min(1e-2, L.lr * 1.5))


def log_iteration(writer, step: int, update_logs: dict, buf: Rollout, style, L: Learner, episodes: dict, totals: dict,
                  times) -> str:
    """TensorBoard scalars of one iteration (``update_logs``: name -> the values of every minibatch
    update; ``episodes``: the ended episodes); returns the console line."""
    means = {k: torch.stack([torch.as_tensor(x, dtype=torch.float32) for x in v]).mean().item()
             for k, v in update_logs.items()}
    for k, v in means.items():
        writer.add_scalar(k if k.startswith(("pegrad/", "step/")) else (f"disc/{k[5:]}" if k.startswith("disc_acc") else f"losses/{k}"), v, step)
    acc = 0.5 * (means["disc_acc_demo"] + means["disc_acc_policy"])
    sps = int(times["steps"] / max(times["train"], 1e-9))  # training only (evaluations excluded)
    for tag, v in (("losses/skipped_updates", totals["skipped_updates"]), ("charts/physics_resets", totals["physics_resets"]),
                   ("disc/accuracy", acc), ("charts/learning_rate", L.lr), ("charts/action_std", L.actor.log_std.exp().mean().item()),
                   ("charts/style_reward", style.mean().item()), ("charts/task_reward", buf.task.mean().item()),
                   ("charts/energy_per_step", buf.energy.mean().item()), ("charts/rollout_seconds", times["rollout"]),
                   ("charts/update_seconds", times["update"]), ("charts/SPS", sps)):
        writer.add_scalar(tag, v, step)
    for k, v in episodes.get("terms", {}).items():
        writer.add_scalar(f"charts/reward_terms/{k}", v, step)
    if math.isfinite(episodes.get("tracking", float("nan"))):
        writer.add_scalar("charts/cmd_tracking", episodes["tracking"], step)
    if episodes["r"]:
        for tag, v in (("episodic_return", np.mean(episodes["r"])), ("episodic_length", np.mean(episodes["l"])),
                       ("episodic_energy", np.mean(episodes["e"])),
                       ("episodic_energy_per_step", np.mean(np.asarray(episodes["e"]) / np.maximum(episodes["l"], 1)))):
            writer.add_scalar(f"charts/{tag}", float(v), step)
    return (f"step {step} SPS {sps} (rollout {times['rollout']:.1f}s update {times['update']:.1f}s) task_r/step "
            f"{buf.task.mean().item():.4f} style/step {style.mean().item():.4f} energy/step {buf.energy.mean().item():.2f} "
            f"disc_acc {acc:.2f} track {episodes.get('tracking', float('nan')):.2f}" + (f" ep_return {np.mean(episodes['r']):.2f} ep_len {np.mean(episodes['l']):.0f}" if episodes["r"] else ""))


def main(args: Args | run_harness.Cli) -> str:
    import envs
    from envs.go2 import load_demos, make_vec_env

    args, ckpt = run_harness.resume_args(args, SCRIPT)
    if args.num_threads > 0:
        torch.set_num_threads(args.num_threads)
    run_harness.seed_everything(args.seed, args.torch_deterministic)
    device = torch.device(args.device) if args.device else run_harness.pick_device(args.cuda)
    on_device = args.env_backend == "warp"  # the warp backend takes and returns tensors on `device`
    venv = make_vec_env(num_envs=args.num_envs, seed=args.seed, energy=args.energy, backend=args.env_backend,
                        **({"device": str(device)} if on_device else {"num_threads": args.env_threads}), **env_options(args))
    reward_dt = float(venv.reward_dt_scale)  # the style reward is scaled like every env reward term
    demos = load_demos(args.demo_path)
    demo_rng, shuffle_rng = np.random.default_rng(args.seed + 12345), np.random.default_rng(args.seed + 54321)
    obs_dim, act_dim, amp_dim = venv.obs_dim, venv.act_dim, int(np.asarray(demos.frames).shape[1])
    objs = OBJECTIVES[args.method]
    L = Learner(args, obs_dim, act_dim, demos, len(objs), device)
    keep_bootstrap = torch.tensor([o == "energy" and args.energy_terminal == "bootstrap" for o in objs])
    buf = Rollout(args, obs_dim, act_dim, len(objs), amp_dim, device)
    batch_size = args.num_envs * args.num_steps
    minibatch_size, num_iterations = batch_size // args.num_minibatches, args.total_timesteps // batch_size
    s = {"global_step": 0, "iteration": 0, "last_eval_step": 0, "best_return": -float("inf"),
         "totals": {"skipped_updates": 0, "physics_resets": 0}, "cmd_level": 0.0}
    if args.cmd_curriculum:  # the first commands already come from the curriculum's start ranges
        venv.set_command_ranges(curriculum_ranges(args, 0.0))
    next_obs, _ = venv.reset()
    amp_prev = torch.as_tensor(venv.amp_obs(), dtype=torch.float32, device=device)
    if ckpt is not None:
        L.load_state_dict(ckpt)
        s = {k: ckpt.get(k, v) for k, v in s.items()}
        venv, next_obs, amp_prev = envs.restore_env(venv, ckpt["env_state"]), ckpt["next_obs"], ckpt["amp_prev"]
        if args.cmd_curriculum:
            venv.set_command_ranges(curriculum_ranges(args, s["cmd_level"]))
        amp_prev = torch.as_tensor(amp_prev, dtype=torch.float32, device=device)
        run_harness.set_rng_state(ckpt["rng"] if "py_rng" not in ckpt else run_harness.legacy_rng_state(  # older
            ckpt, "py_rng", "np_rng", "torch_rng", "cuda_rng", demo="demo_rng", shuffle="shuffle_rng"), device,
            demo=demo_rng, shuffle=shuffle_rng)
    writer = run_harness.open_run(args, f"runs/{ENV_ID}__{args.exp_name}__{args.seed}__{int(time.time())}",
                                  s["global_step"], ckpt is not None, device)
    progress = run_harness.Progress(num_iterations * batch_size, s["global_step"], print_every=10 ** 18)

    def checkpoint(path: str, next_obs, amp_prev) -> dict:  # the loop's state comes in as arguments
        ck = {"script": SCRIPT, "resumable": True, "args": asdict(args), **s, "env_id": ENV_ID,
              "env_options": env_options(args), "obs_dim": obs_dim, "act_dim": act_dim, "objectives": objs,
              **L.state_dict(), "env_state": envs.env_state(venv), "next_obs": next_obs, "amp_prev": amp_prev,
              "rng": run_harness.rng_state(device, demo=demo_rng, shuffle=shuffle_rng)}
        run_harness.save_atomic(ck, path)
        return ck

    times = {"steps": 0, "train": 0.0}

    def run_eval(step: int, carry) -> None:
        pol = load_policy({"args": asdict(args), "obs_dim": obs_dim, "act_dim": act_dim, **L.state_dict()}, device)
        cfg = ProtocolConfig.of(asdict(args), args.eval_episodes, args.energy)
        cfg.model_options = env_options(args).get("model_options")  # the dynamics the policy was trained in
        m = run_protocols(pol, cfg, seed=args.seed + 1000)
        progress.write(format_protocols(m, step))
        for k in ("return", "energy", "energy_per_step", "length", *(k for k in m if "/" in k)):
            writer.add_scalar(f"eval/{k}", m[k], step)
        # the evaluated policy alone (~1 MB; scripts/evaluate.py and export_policy.py read it), with
        # its protocol numbers, so a later look can pick the first / best walking step without retraining
        run_harness.save_atomic({"script": SCRIPT, "args": asdict(args), "global_step": step, "env_id": ENV_ID,
                                 "env_options": env_options(args), "obs_dim": obs_dim, "act_dim": act_dim,
                                 "objectives": objs, "actor": L.actor.state_dict(), "obs_rms": L.obs_rms.state_dict(),
                                 "eval": m, "wall_time": time.time()},
                                os.path.join(args.run_dir, "checkpoints", f"policy_{step}.pt"))
        if m["return"] > s["best_return"]:
            s["best_return"] = m["return"]
            checkpoint(os.path.join(args.run_dir, "checkpoints", "best.pt"), *carry)

    ck_every = max(args.checkpoint_every, 1)
    while s["iteration"] < num_iterations:
        s["iteration"] += 1
        if args.anneal_lr:
            L.set_lr((1.0 - (s["iteration"] - 1.0) / num_iterations) * args.learning_rate)
        t0 = time.time()
        next_obs, amp_prev, last_v, episodes = collect_rollout(venv, L, args, buf, next_obs, amp_prev, s["global_step"], progress)
        s["global_step"] += batch_size
        t1 = time.time()
        # ALGO LOGIC: style reward, per-objective rewards, GAE, then PPO epochs over minibatches
        with torch.no_grad():
            logits = L.disc(buf.amp_s.reshape(-1, amp_dim), buf.amp_s2.reshape(-1, amp_dim)).reshape(buf.task.shape)
            style = args.style_coef * reward_dt * style_reward(logits, args.style_eps)
        rewards = objective_rewards(args.method, buf.task, style, buf.energy, buf.torque, args)
        nextval = bootstrap_values(buf.val, buf.final_val, last_v, buf.term | buf.trunc)
        adv, ret = gae(rewards, buf.val, nextval, buf.term, buf.trunc, args.gamma, args.gae_lambda, keep_bootstrap)
        b = {"obs": buf.obs.reshape(batch_size, -1), "act": buf.act.reshape(batch_size, -1), "logp": buf.logp.reshape(-1),
             "adv": adv.reshape(batch_size, -1), "ret": ret.reshape(batch_size, -1), "val": buf.val.reshape(batch_size, -1)}
        amp_s, amp_s2 = buf.amp_s.reshape(-1, amp_dim), buf.amp_s2.reshape(-1, amp_dim)
        update_logs = {}
        L.energy_disp.zero_()  # the rollout's policy is where this iteration's steps start
        for epoch in range(args.update_epochs):
            perm = torch.as_tensor(shuffle_rng.permutation(batch_size), device=device)
            for start in range(0, batch_size, minibatch_size):
                mb = {k: v[perm[start:start + minibatch_size]] for k, v in b.items()}
                a_out = update_actor(L, args, mb, objs, reward_dt)
                c_out = update_critics(L, args, mb, objs)
                pi = torch.as_tensor(shuffle_rng.integers(0, batch_size, args.disc_batch_size), device=device)
                d_out = update_disc(L, args, amp_s[pi], amp_s2[pi], *demos.sample_pairs(args.disc_batch_size, demo_rng))
                s["totals"]["skipped_updates"] += sum(int(o.pop("skipped_updates")) for o in (a_out, c_out, d_out))
                for k, v in {**a_out, **c_out, **d_out}.items():
                    update_logs.setdefault(k, []).append(v)
                adapt_lr(L, args, a_out["approx_kl_task" if args.kl_source == "task" else "approx_kl"].item())
            if args.target_kl is not None and a_out["approx_kl"].item() > args.target_kl:
                break
        s["totals"]["physics_resets"] += episodes["physics_resets"]
        times.update(rollout=t1 - t0, update=time.time() - t1, steps=times["steps"] + batch_size,
                     train=times["train"] + time.time() - t0)
        line = log_iteration(writer, s["global_step"], update_logs, buf, style, L, episodes, s["totals"], times)
        if args.cmd_curriculum:  # widen the commands after an iteration that tracked them well
            s["cmd_level"] = next_cmd_level(s["cmd_level"], episodes["tracking"], args.cmd_curriculum_threshold,
                                            args.cmd_curriculum_step)
            venv.set_command_ranges(curriculum_ranges(args, s["cmd_level"]))
            writer.add_scalar("charts/cmd_level", s["cmd_level"], s["global_step"])
            line += f" cmd_level {s['cmd_level']:.2f}"
        progress.write(f"iter {s['iteration']}/{num_iterations} {line}")
        if args.eval_every > 0 and s["global_step"] - s["last_eval_step"] >= args.eval_every:
            s["last_eval_step"] = s["global_step"]
            run_eval(s["global_step"], (next_obs, amp_prev))
        if s["global_step"] // ck_every > (s["global_step"] - batch_size) // ck_every:
            checkpoint(os.path.join(args.run_dir, "checkpoints", "last.pt"), next_obs, amp_prev)

    if args.eval_every > 0 and s["last_eval_step"] != s["global_step"] and s["global_step"] > 0:
        s["last_eval_step"] = s["global_step"]
        run_eval(s["global_step"], (next_obs, amp_prev))
    final = checkpoint(os.path.join(args.run_dir, "checkpoints", "last.pt"), next_obs, amp_prev)
    if args.export:
        from export_policy import export_policy
        progress.write(f"exported: {export_policy(final, os.path.join(args.run_dir, 'export'))['files']}")
    progress.close()
    writer.close()
    run_harness.mark_done(args.run_dir, s["global_step"])
    return args.run_dir


if __name__ == "__main__":
    run_harness.run_script(main, Args, validate)
