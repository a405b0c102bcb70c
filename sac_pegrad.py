"""PEGrad-SAC: Soft Actor-Critic with Projected Energy Gradients (Peri et al., Algorithm 1).

One self-contained file, CleanRL style. The agent has a twin task critic Q_r
(clipped double-Q) and a twin energy critic Q_e that predicts the discounted
energy cost. The actor gets two gradients from ONE forward pass (one sampled
action, one log-prob):

    g_R = grad L_R,   L_R = E[alpha log pi - min(Q_r1, Q_r2)]
    g_E = grad L_E,   L_E = E[alpha log pi + max(Q_e1, Q_e2)]   (--energy-loss paper)
                      L_E = E[max(Q_e1, Q_e2)]                  (--energy-loss critic)

g_E is projected onto the orthogonal complement of g_R, rescaled to norm at
most ||g_R||, and g_R + g_E_perp is handed to Adam as the gradient
(``pegrad_project``). There is no trade-off weight. With ``--projection adam``
the orthogonality and the norm cap hold in the metric of Adam's diagonal
preconditioner P (``g_R . P g_E_perp = 0``), so the step Adam applies has an
energy part that leaves L_R unchanged to first order (the plain projection's
does not: Adam rescales each coordinate); ``--projection step`` projects Adam's steps instead of
the gradients (``energy_step``: momentum included); ``--projection momentum`` keeps the plain
projection and makes the energy part of Adam's momentum orthogonal to g_R and its average
(``momentum_projection``). ``--energy-units normalised`` puts
Q_e / s in L_E (s: the warm-up mean energy per step), which makes the update
independent of the units energy is measured in. ``--energy-grad mean`` lets the
energy critic move the policy's mean action only; ``--task-ref ema`` projects g_E
against, and caps it by, a running average of g_R instead of one minibatch's (``--energy-cap task``
keeps Algorithm 1's cap, ||g_R||); ``--second-moment task`` estimates Adam's per-coordinate step
size from g_R alone, so that the energy part does not shrink the task's step.
docs/cpu_fidelity.md has the measurements behind the defaults; ``--energy-loss
paper --energy-units raw --projection plain --energy-grad sample --task-ref
minibatch --second-moment update`` is the paper's exact form.

    python sac_pegrad.py --env dog-run
    python sac_pegrad.py --env h1-walk --hidden-dim 512
    python sac_pegrad.py --env cartpole-balance --arch mlp --total-timesteps 20000

Design decisions the paper is silent on (docs/sac.md gives the reasons): the pessimistic MAX
of the energy twin, in the actor and the target; an energy target ``e/s + gamma (1 -
terminated) max Q_e'(s', a')`` without entropy term (the bonus lives in the soft Q_r and in
both actor losses), ``s`` the warm-up mean energy per step and Q_e = s * Q_net (every loss in
the env's energy units); bootstrapping through truncation, not termination; CleanRL/LeanRL's
delayed actor updates (``policy_frequency`` of them every ``policy_frequency`` steps).
``--energy-twin mean``, ``--energy-target-action mean`` and ``--energy-terminal bootstrap`` (the
energy target bootstraps through a termination too, so a fall saves no energy) are the energy
critic's alternatives.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass
from typing import ClassVar, Literal

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

import run_harness
import sac_common
from envs.energy import ENERGY_MODES
from sac_common import ObsNormalizer, ReplayBuffer, log_scalars, make_env, normalize
from sac_optim import adam_apply, adam_init, adam_moments, adam_precond, all_finite, momentum_split, step_diagnostics, unflatten

SCRIPT = os.path.splitext(os.path.basename(__file__))[0]


@dataclass
class Args(sac_common.SacRunArgs):  # + seed, cuda, track, resume, compile, ...: run_harness.RunArgs, SacRunArgs
    """PEGrad-SAC. The energy defaults (--task-ref ema --energy-cap task --second-moment task, the
    paper's loss, units and projection) meet the CPU fidelity target on 3 of its 4 small tasks with
    5 seeds (final evaluation and 60k-100k), more than any other form, with less energy than Base on
    every task. On locomotion (docs/cpu_fidelity.md, "Locomotion") no form meets the target on every
    task: the default stops the quadruped on quadruped-walk and loses return on quadruped-run (0.75x
    Base's, seeds 1-2). The closest there, --energy-guard 0.05 --guard-plateau 20 (the energy step
    waits until the training return stops rising), meets it on quadruped-run and keeps >= 0.94x
    Base's return AUC on all four tasks, but uses more energy than Base on 3 of the 4 small tasks,
    so it is not the default. The return guard alone, the plateau guard's soft form (--guard-soft)
    and the momentum projections (--projection momentum, momentum-conflict) keep more of
    quadruped-walk's return than the default and meet the small tasks' target on 1 or 2 of 4.
    Algorithm 1 as written: --task-ref minibatch --energy-cap ref --second-moment update."""

    #: what a checkpoint written before a flag existed ran with (run_harness: resumed runs keep it)
    FORMER_DEFAULTS: ClassVar[dict] = {"task_ref": "minibatch", "energy_cap": "ref", "second_moment": "update"}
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
    energy_terminal: Literal["cut", "bootstrap"] = "cut"
    """how the energy target treats a termination (an H1 fall; dm_control tasks never terminate): cut (the paper's, read literally: e + 0, so a fall ends the energy bill and minimising energy rewards falling) or bootstrap (e + gamma Q_e'(s', a') as at a truncation: a fall saves no energy); the task target always cuts"""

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
    alpha: float = 0.2
    """entropy coefficient: fixed with --no-autotune, else the initial value of the tuned one"""
    autotune: bool = True
    """automatic entropy tuning towards entropy -act_dim (LeanRL's default, which the paper built on)"""
    # the energy options' defaults and the evidence behind them: the class docstring (printed by --help)
    energy_loss: Literal["paper", "critic"] = "paper"
    """actor energy loss: `paper` E[alpha log pi + Q_e] (the paper's L_E) or `critic` E[Q_e]"""
    energy_units: Literal["raw", "normalised"] = "raw"
    """Q_e in the actor's energy loss: `raw` (env energy units, the paper's) or `normalised` (Q_e / s)"""
    energy_grad: Literal["sample", "mean"] = "sample"
    """where the energy critic's gradient reaches the policy: `sample` (the paper: mean and noise scale
    through the reparameterised action) or `mean` (noise scale detached; docs/cpu_fidelity.md)"""
    energy_action: Literal["sample", "mean"] = "sample"
    """the action the energy critic is read at in L_E: `sample` (the paper: the sampled action) or `mean`,
    the deterministic action tanh(mean) that evaluation runs (its gradient reaches the mean only)"""
    energy_twin: Literal["max", "mean"] = "max"
    """how the energy twin's two values are combined, in L_E and in the energy target: `max` (pessimistic,
    as the task twin's min) or `mean` (less overestimation bias when the policy's energy falls)"""
    energy_target_action: Literal["sample", "mean"] = "sample"
    """the next action in the energy target: `sample` (SAC's a' ~ pi) or `mean`, tanh(mean(s')), so Q_e
    predicts the energy of the deterministic policy that evaluation runs"""
    energy_warmup: int = 0
    """ramp the projected energy step in linearly over this many actor updates (0: full size from the first)"""
    energy_guard: float = 0.0
    """return guard (0: off): apply the energy step only while the mean return of the last --guard-episodes
    training episodes is within this fraction of its best so far (e.g. 0.05: at least 0.95x the best);
    otherwise the actor steps on g_R alone, as Base. A constraint on the measured return, not a weight"""
    guard_episodes: int = 5
    """--energy-guard: how many recent training episodes the guarded return is averaged over"""
    guard_plateau: int = 0
    """--energy-guard: also hold the energy step back while the return still rises (0: off): the gate
    opens only once the best guarded return has grown by at most --energy-guard's fraction over the last
    this many episodes, so the learning phase steps as Base does and the energy step comes at the plateau"""
    guard_soft: bool = False
    """--guard-plateau: while the return still rises, apply the share tol |best_P| / (best - best_P) of the
    energy step (the growth the plateau test tolerates over the growth measured; at most 1) instead of none"""
    projection: Literal["plain", "adam", "step", "momentum", "momentum-conflict"] = "plain"
    """`plain` (Algorithm 1), `adam` (orthogonal to g_R and norm-capped in Adam's preconditioned metric), `step` (Algorithm 1 on Adam's steps: Adam steps on g_R alone, and an Adam step of g_E with its own moments is projected orthogonal to the task direction and capped at the task step's norm) or `momentum` (plain, then the energy part of Adam's first moment, this and every earlier energy part, is projected orthogonal to this minibatch's g_R and to --task-ref's direction in Adam's metric, so the step Adam applies has an energy part that leaves L_R unchanged to first order; needs --second-moment task) or `momentum-conflict` (the same, one-sided as PCGrad+: a component is removed only where the energy step would raise L_R along that direction, so energy steps that also help the task are kept)"""
    step_basis: Literal["ref", "ref+task"] = "ref"
    """--projection step: what the energy step is projected orthogonal to: `ref` (the task direction,
    --task-ref's g_R or its average) or `ref+task` (that and Adam's task step itself: Adam's step is not
    along g_R, so an energy step orthogonal to g_R can still point against the task step)"""
    task_ref: Literal["minibatch", "ema"] = "ema"
    """what g_E is projected against and capped by: `minibatch` g_R (the paper) or `ema`, g_R averaged
    over updates with Adam's beta1 (bias-corrected), a less noisy task direction (docs/cpu_fidelity.md)"""
    energy_cap: Literal["ref", "task"] = "task"
    """what ||g_E_perp|| is capped by: `ref`, the norm of the direction it is projected against (--task-ref),
    or `task`, this minibatch's ||g_R|| (Algorithm 1's bound whatever --task-ref); equal with minibatch"""
    second_moment: Literal["update", "task"] = "task"
    """what Adam's second moment (its per-coordinate step size) is estimated from: `update`, g_R + g_E_perp
    (the paper: Adam sees one gradient), or `task`, g_R alone, so the energy part does not shrink the task step"""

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
    """log losses and projection diagnostics every this many env steps"""
    diag_every: int = 100
    """every this many env steps, also log the gradient parts and the applied Adam step's effects (0: never)"""
    print_every: int = 10_000
    """console status line every this many env steps"""
    checkpoint_every: int = 100_000
    """write `checkpoints/last.pt` (full training state) every this many env steps (0: only at the end)"""
    checkpoint_buffer: bool = True
    """store the replay buffer in `last.pt` (needed for an exact resume)"""


LOG_STD_MIN, LOG_STD_MAX = -5.0, 2.0


# ----------------------------------------------------------------------------- projection
def pegrad_project(g_r: torch.Tensor, g_e: torch.Tensor, precond: torch.Tensor | None = None,
                   ref: torch.Tensor | None = None, cap_by_task: bool = False, eps: float = 1e-300):
    """PEGrad (Algorithm 1) on two flat gradients; returns ``(update, stats)``.

    ``g_E_perp = g_E - (g_R.g_E / g_R.g_R) g_R``; if ``||g_E_perp|| > ||g_R||`` it is
    rescaled to ``||g_R||``; ``update = g_R + g_E_perp``. Branch-free (no ``.item()``,
    no Python ``if`` on values) so ``torch.compile``/CUDA graphs can capture it.
    The arithmetic runs in float64, whose range holds the squares of any float32
    (or bf16) gradient, so huge, tiny or very unequal norms neither overflow nor
    underflow; the update comes back in the input dtype.

    ``precond`` (flat, positive; ``adam_precond``): the same construction in the
    metric ``<x, y>_P = x . P y`` -- ``g_R . P g_E_perp = 0`` and ``||g_E_perp||_P <=
    ||g_R||_P`` -- so that the step a diagonal preconditioner applies, ``P (g_R +
    g_E_perp)``, has an energy part orthogonal to g_R. ``None``: Euclidean (the paper's).

    ``ref`` (flat; ``--task-ref ema``): the task direction g_E is projected against and
    capped by, in place of g_R itself: ``g_E_perp`` is orthogonal to ``ref`` and
    ``||g_E_perp|| <= ||ref||``; ``update = g_R + g_E_perp``. ``None``: g_R (the paper's).
    ``cap_by_task`` (``--energy-cap task``): the cap is ``||g_R||`` (in the metric) even when
    ``ref`` is given, so ``ref`` sets only the direction.

    Zero gradients: ``g_R = 0`` gives ``update = 0`` (the norm bound
    ``||g_E_perp|| <= ||g_R|| = 0`` leaves no room for an energy step); ``g_E = 0``
    gives ``update = g_R``; never NaN.

    ``stats`` (0-dim tensors): ``cos`` (Euclidean cosine of g_R, g_E), ``norm_gr``,
    ``norm_ge``, ``norm_ge_perp`` (Euclidean, after the rescale), ``rescaled`` (1.0
    where the rescale fired). ``update - g_r`` is the rescaled ``g_E_perp``.
    """
    r = g_r.to(torch.float64, copy=True)
    perp = g_e.to(torch.float64, copy=True)  # becomes g_E_perp in place (fewest passes over the vector)
    rr, ee, re = r @ r, perp @ perp, r @ perp
    d = r if ref is None else ref.to(torch.float64)  # the direction projected against and capped by
    dd, de = (rr, re) if ref is None else (d @ d, d @ perp)
    if precond is None:
        m_dd, m_de = dd, de
    else:
        p = precond.to(torch.float64)
        pd = p * d
        m_dd, m_de = pd @ d, pd @ perp
    perp.addcmul_(d, -m_de / m_dd.clamp_min(eps))  # zero coefficient when the direction is 0
    n_p_euc = torch.linalg.vector_norm(perp)
    n_r, n_p = (dd.sqrt(), n_p_euc) if precond is None else (m_dd.sqrt(), (perp * p @ perp).sqrt())
    if cap_by_task and ref is not None:  # the cap is ||g_R|| (in the metric), not ||ref||
        n_r = rr.sqrt() if precond is None else (p * r @ r).sqrt()
    scale = torch.clamp(n_r / n_p.clamp_min(eps), max=1.0)
    update = r.addcmul_(perp, scale)
    proj_stats = {
        "cos": re / (rr.sqrt() * ee.sqrt()).clamp_min(eps),
        "norm_gr": rr.sqrt(),
        "norm_ge": ee.sqrt(),
        "norm_ge_perp": scale * n_p_euc,
        "rescaled": (n_p > n_r).double(),
    }
    if ref is not None:
        proj_stats.update(norm_ref=dd.sqrt(),
                          cos_gr_ref=(d @ g_r.to(torch.float64)) / (dd.sqrt() * rr.sqrt()).clamp_min(eps))
    return update.to(g_r.dtype), {k: v.to(g_r.dtype) for k, v in proj_stats.items()}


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

    def sample(self, obs, mean_path: bool = False):
        """``(a, log pi)``; with ``mean_path`` also ``a`` again, its gradient through the mean only."""
        mean, log_std = self(obs)
        std = log_std.exp()
        noise = torch.randn_like(mean)
        x = mean + std * noise
        y = torch.tanh(x)
        log_prob = (-0.5 * ((x - mean) / std).pow(2) - log_std - 0.5 * np.log(2 * np.pi)).sum(-1)
        log_prob = log_prob - torch.log(1 - y.pow(2) + 1e-6).sum(-1)
        if mean_path:  # the same value as y; std detached, so no gradient reaches the noise scale
            return y, log_prob, torch.tanh(mean + std.detach() * noise)
        return y, log_prob

    def act(self, obs):
        return torch.tanh(self(obs)[0])


def load_policy(ckpt: dict, device="cpu"):
    """Deterministic policy ``obs (N, obs_dim) -> action (N, act_dim)`` from a checkpoint dict."""
    return sac_common.load_policy(ckpt, Args, Actor, device)


def energy_twin_value(q1: torch.Tensor, q2: torch.Tensor, how: str) -> torch.Tensor:
    """The energy twin's value: the pessimistic max (default) or the mean (``--energy-twin``)."""
    return torch.max(q1, q2) if how == "max" else 0.5 * (q1 + q2)


def actor_gradients(actor: Actor, qf: Critics, n_obs: torch.Tensor, alpha, energy_scale, params,
                    energy_loss: str = "paper", energy_units: str = "raw", parts: dict | None = None,
                    energy_grad: str = "sample", energy_action: str = "sample", energy_twin: str = "max"):
    """Exact flat ``g_R = grad L_R`` and ``g_E = grad L_E`` from one actor forward pass.

    One sampled action ``a`` and one ``log pi``. The critics see two detached copies
    of ``a`` (task members get ``a_r``, energy members ``a_e``), so ONE backward
    through the critic ensemble yields ``dQ_r/da`` and ``dQ_e/da`` separately; the
    chain rule then needs only two vector-Jacobian products through the (small)
    actor, ``g_R = J^T [-dQ_r/da, alpha] / B`` and ``g_E = J^T [c dQ_e/da, k alpha] / B``
    (``c = s`` for raw units, 1 for normalised; ``k = 1`` for the paper's L_E, 0 for
    ``critic``), taken together as one batched backward (``is_grads_batched``).
    scripts/bench_update.py measures this against two full backward passes and
    batched gradients of the two losses (all exact; this one is the fastest);
    tests check it equals autograd on L_R and L_E directly.

    ``parts`` (a dict, diagnostics only): filled with the three separate products
    ``task_critic`` (-grad Q_r), ``energy_critic`` (c grad Q_e) and ``entropy``
    (alpha grad log pi), one third more work; g_R and g_E are then their sums.

    ``energy_grad="mean"``: ``c dQ_e/da`` reaches the actor through a copy of ``a`` whose
    noise scale is detached (same value), so the energy critic moves the policy's mean
    action and leaves its exploration noise to L_R's entropy term.

    ``energy_action="mean"``: the energy members read Q_e at the deterministic action
    ``tanh(mean)`` (what evaluation runs) instead of the sampled one; ``c dQ_e/da`` reaches the
    actor through it, so through the mean only. The task members and log pi keep the sample.

    ``energy_twin="mean"``: L_E reads the mean of the two energy members instead of their max.
    """
    if energy_action == "mean":
        a, logp = actor.sample(n_obs)
        a_mu = actor.act(n_obs)  # tanh(mean): the evaluated action
    elif energy_grad == "mean":
        a, logp, a_mu = actor.sample(n_obs, mean_path=True)
    else:
        a, logp = actor.sample(n_obs)
    a_r = a.detach().requires_grad_(True)
    a_e = (a_mu if energy_action == "mean" else a).detach().requires_grad_(True)
    q = qf(n_obs, torch.stack([a_r, a_r, a_e, a_e]))
    q_r, q_e = torch.min(q[0], q[1]), energy_twin_value(q[2], q[3], energy_twin)
    dq_r, dq_e = torch.autograd.grad(q_r.sum() + q_e.sum(), [a_r, a_e])
    b = n_obs.shape[0]
    c = energy_scale if energy_units == "raw" else 1.0
    k = 1.0 if energy_loss == "paper" else 0.0
    ent = torch.ones_like(logp) * (alpha / b)  # alpha may be a float or a 0-d tensor
    if parts is None:
        d_a = torch.stack([-dq_r / b, c * dq_e / b])
        d_logp = torch.stack([ent, k * ent])
    else:
        d_a = torch.stack([-dq_r / b, c * dq_e / b, torch.zeros_like(dq_r)])
        d_logp = torch.stack([torch.zeros_like(ent), torch.zeros_like(ent), ent])
    if energy_grad == "mean" or energy_action == "mean":  # the energy critic's row moves from a to a_mu
        d_mu = torch.zeros_like(d_a)
        d_mu[1], d_a[1] = d_a[1], 0.0
        grads = torch.autograd.grad([a, logp, a_mu], params, grad_outputs=[d_a, d_logp, d_mu], is_grads_batched=True)
    else:
        grads = torch.autograd.grad([a, logp], params, grad_outputs=[d_a, d_logp], is_grads_batched=True)
    flat = torch.cat([g.reshape(d_a.shape[0], -1) for g in grads], 1)
    if parts is None:
        g_r, g_e = flat[0], flat[1]
    else:
        parts.update(task_critic=flat[0], energy_critic=flat[1], entropy=flat[2])
        g_r, g_e = flat[0] + flat[2], flat[1] + k * flat[2]
    with torch.no_grad():
        loss_r = (alpha * logp - q_r).mean()
        loss_e = (k * alpha * logp + c * q_e).mean()
    return g_r, g_e, loss_r, loss_e, logp.detach()


# ----------------------------------------------------------------------------- training
class Learner:
    """What the updates change and a checkpoint holds: the actor, the four critics and their
    targets, the three Adam optimisers, the entropy coefficient alpha, and the running average
    of g_R that ``--task-ref ema`` projects against."""

    PARTS = ("actor", "qf", "qf_target", "actor_optimizer", "q_optimizer", "a_optimizer")

    def __init__(self, args: Args, obs_dim: int, act_dim: int, device):
        self.args, self.device = args, device
        self.actor = Actor(obs_dim, act_dim, args).to(device)
        self.qf = Critics(obs_dim, act_dim, args).to(device)
        self.qf_target = Critics(obs_dim, act_dim, args).to(device)
        self.qf_target.load_state_dict(self.qf.state_dict())
        self.actor_params, self.q_params = list(self.actor.parameters()), list(self.qf.parameters())
        self.target_params = list(self.qf_target.parameters())
        self.q_optimizer = torch.optim.Adam(self.q_params, lr=args.q_lr)
        self.actor_optimizer = torch.optim.Adam(self.actor_params, lr=args.policy_lr)
        # alpha = exp(log_alpha) from --alpha; with --autotune tuned towards entropy -act_dim
        self.target_entropy = -float(act_dim)
        self.log_alpha = torch.tensor([np.log(args.alpha)] if args.alpha > 0 else [-30.0], device=device,
                                      requires_grad=True)
        self.a_optimizer = torch.optim.Adam([self.log_alpha], lr=args.q_lr)
        # 0-d device tensors updated in place: a compiled or captured update reads the current values
        self.alpha_t = torch.zeros((), device=device)
        self.energy_scale = torch.ones((), device=device)  # s, the warm-up's mean energy per step
        self.skipped = torch.zeros((), dtype=torch.long, device=device)  # updates skipped for a NaN/inf
        self.gr_ema = torch.zeros(sum(p.numel() for p in self.actor_params), device=device)
        self.gr_ema_n = torch.zeros((), device=device)  # its count, for the bias correction
        self.m_energy = torch.zeros_like(self.gr_ema)  # the energy parts' share of Adam's first moment (pegrad/mom_*)
        self.v_energy = torch.zeros_like(self.gr_ema)  # --projection step: g_E's own second moment
        self.energy_gate = torch.zeros((), device=device)  # --energy-guard: 1 while the energy step may apply (--guard-soft: its share)
        self.refresh_alpha()
        for o in (self.q_optimizer, self.actor_optimizer, self.a_optimizer):
            adam_init(o)  # Adam's state made up front: the updates change it in place

    def refresh_alpha(self) -> None:
        with torch.no_grad():
            a = self.log_alpha[0].exp() if self.args.autotune else torch.full_like(self.alpha_t, self.args.alpha)
            self.alpha_t.copy_(a)

    def alpha(self) -> float:
        return float(self.alpha_t)

    def state_dict(self) -> dict:
        return {**{k: getattr(self, k).state_dict() for k in self.PARTS}, "log_alpha": self.log_alpha.detach().clone(),
                "gr_ema": self.gr_ema.clone(), "gr_ema_n": self.gr_ema_n.clone(), "m_energy": self.m_energy.clone(),
                "v_energy": self.v_energy.clone()}

    def load_state_dict(self, c: dict) -> None:
        for k in self.PARTS:
            getattr(self, k).load_state_dict(c[k])
        self.log_alpha.data.copy_(c["log_alpha"])
        if "gr_ema" in c:  # checkpoints from before --task-ref have none (and ran with minibatch)
            self.gr_ema.copy_(c["gr_ema"])
            self.gr_ema_n.copy_(c["gr_ema_n"])
        if "m_energy" in c:  # older checkpoints: restarts at 0 (a diagnostic; ~20 actor updates to forget)
            self.m_energy.copy_(c["m_energy"])
        if "v_energy" in c:
            self.v_energy.copy_(c["v_energy"])
        self.refresh_alpha()
        for o in (self.q_optimizer, self.actor_optimizer, self.a_optimizer):
            adam_init(o)


def update_critics(agent: Learner, data: dict, obs_stats) -> dict:
    """One TD step of the four critics on the batch; returns the logged values."""
    args, alpha, energy_scale = agent.args, agent.alpha_t, agent.energy_scale
    n_obs, n_next = normalize(data["obs"], obs_stats), normalize(data["next_obs"], obs_stats)
    with torch.no_grad():
        next_a, next_logp = agent.actor.sample(n_next)
        if args.energy_target_action == "mean":  # the energy members bootstrap at tanh(mean(s'))
            a_mu = agent.actor.act(n_next)
            qt = agent.qf_target(n_next, torch.stack([next_a, next_a, a_mu, a_mu]))
        else:
            qt = agent.qf_target(n_next, next_a)
        not_done = 1.0 - data["term"]
        not_done_e = not_done if args.energy_terminal == "cut" else torch.ones_like(not_done)
        target_r = data["rew"] + args.gamma * not_done * (torch.min(qt[0], qt[1]) - alpha * next_logp)
        target_e = data["energy"] / energy_scale + args.gamma * not_done_e * energy_twin_value(qt[2], qt[3], args.energy_twin)
        targets = torch.stack([target_r, target_r, target_e, target_e])
    q = agent.qf(n_obs, data["act"])
    per_member = ((q - targets) ** 2).mean(1)
    loss = per_member.sum()
    grads = torch.autograd.grad(loss, agent.q_params)
    ok = all_finite(grads, loss)  # a NaN/inf loss or gradient skips the step (no host sync)
    adam_apply(agent.q_optimizer, agent.q_params, grads, ok)
    agent.skipped.add_((~ok).long())
    q_vals = q.detach().mean(1)
    return {**{f"losses/{n}": per_member[i].detach() for i, n in enumerate(("qf1_loss", "qf2_loss", "qfe1_loss", "qfe2_loss"))},
            "losses/qf_r_values": q_vals[:2].mean(), "losses/qf_e_values": energy_scale * q_vals[2:].mean()}


@torch.no_grad()
def task_ref_ema(agent: Learner, g_r: torch.Tensor) -> torch.Tensor:
    """``--task-ref ema``: fold g_R into its running average (Adam's beta1; a non-finite g_R is
    left out) and return the bias-corrected average ``m / (1 - beta1^n)``."""
    b1 = agent.actor_optimizer.param_groups[0]["betas"][0]
    ok = torch.isfinite(g_r).all()
    agent.gr_ema.copy_(torch.where(ok, b1 * agent.gr_ema + (1 - b1) * g_r, agent.gr_ema))
    agent.gr_ema_n.add_(ok.to(agent.gr_ema_n.dtype))
    return agent.gr_ema / (1 - b1 ** agent.gr_ema_n).clamp_min(1 - b1)


def energy_step(agent: Learner, g_r: torch.Tensor, g_e: torch.Tensor, ref: torch.Tensor | None, ok: torch.Tensor,
                scale: torch.Tensor | None, g_logp: torch.Tensor | None = None) -> tuple[torch.Tensor, dict]:
    """``--projection step``: Algorithm 1 on the steps Adam takes, not on the gradients it is handed.

    Adam steps on g_R alone (its second moment from g_R, as ``--second-moment task``): ``delta_task``.
    The energy step is an Adam step of g_E with its own moments (``m_energy``, ``v_energy``: g_E's
    beta1 and beta2 averages), so each coordinate moves by at most about lr, as in any Adam step.
    It is projected orthogonal to the task direction (``ref``, ``--task-ref ema``, else g_R) and
    rescaled to at most ``||delta_task||``, so it leaves L_R unchanged to first order, momentum and
    per-coordinate scaling included (which the plain projection's energy part does not:
    ``pegrad/mom_*``). ``--step-basis ref+task`` projects it orthogonal to ``delta_task`` as well, so
    it takes back none of the task step (``cos_task_energy`` is logged either way). ``g_logp``
    (diagnostics): grad E[log pi] of this minibatch; then ``dH_task`` and ``dH_energy``, each step's
    first-order change of the policy's entropy -E[log pi], are logged too. Returns ``(delta_energy, stats)``; the caller takes Adam's step on g_R and
    adds ``delta_energy`` where ``ok``. Under plain SGD this is Algorithm 1. Branch-free, as the
    rest of the update. (Dividing g_E's average by the task's denominator instead, as a first
    version did, concentrates the energy step on the coordinates g_R leaves still.) Both versions
    diverge on quadruped-walk (docs/cpu_fidelity.md, open questions): an experiment, not a default.
    """
    opt = agent.actor_optimizer
    g = opt.param_groups[0]
    (b1, b2), eps, lr = g["betas"], g["eps"], g["lr"]
    m, v, step = adam_moments(opt, agent.actor_params)
    t = step + 1
    den = ((b2 * v + (1 - b2) * g_r * g_r).double() / (1 - b2 ** t)).sqrt() + eps
    d_t = -lr * (b1 * m + (1 - b1) * g_r).double() / (1 - b1 ** t) / den
    ok_e = ok & torch.isfinite(g_e).all()
    agent.m_energy.copy_(torch.where(ok_e, b1 * agent.m_energy + (1 - b1) * g_e, agent.m_energy))
    agent.v_energy.copy_(torch.where(ok_e, b2 * agent.v_energy + (1 - b2) * g_e * g_e, agent.v_energy))
    den_e = (agent.v_energy.double() / (1 - b2 ** t)).sqrt() + eps
    d_e = -lr * agent.m_energy.double() / (1 - b1 ** t) / den_e
    r = (g_r if ref is None else ref).double()
    d_e = d_e - (r @ d_e) / (r @ r).clamp_min(1e-300) * r
    if agent.args.step_basis == "ref+task":  # and the task step's part orthogonal to r (Gram-Schmidt)
        q = d_t - (r @ d_t) / (r @ r).clamp_min(1e-300) * r
        d_e = d_e - (q @ d_e) / (q @ q).clamp_min(1e-300) * q
    n_t, n_e = torch.linalg.vector_norm(d_t), torch.linalg.vector_norm(d_e)
    d_e = d_e * (n_t / n_e.clamp_min(1e-300)).clamp(max=1.0)
    if scale is not None:  # --energy-warmup's ramp, --energy-guard's gate
        d_e = d_e * scale
    d_e = torch.where(ok_e, d_e, 0.0)
    gr, n_applied = g_r.double(), torch.linalg.vector_norm(d_e)  # the energy step as applied (capped, scaled, masked)
    st = {"rescaled": (n_e > n_t).double(), "mom_dLR_task": gr @ d_t, "mom_dLR_energy": gr @ d_e,
          "mom_energy_share": n_applied / torch.linalg.vector_norm(d_t + d_e).clamp_min(1e-30),
          "cos_task_energy": (d_t @ d_e) / (n_t * n_applied).clamp_min(1e-300)}
    if ref is not None:
        st.update(mom_dLRref_task=r @ d_t, mom_dLRref_energy=r @ d_e)
    if g_logp is not None:
        st.update(dH_task=-(g_logp.double() @ d_t), dH_energy=-(g_logp.double() @ d_e))
    return d_e.to(g_r.dtype), {k: x.float() for k, x in st.items()}


@torch.no_grad()
def momentum_projection(agent: Learner, g_r: torch.Tensor, update: torch.Tensor,
                        ref: torch.Tensor | None, conflict_only: bool = False) -> tuple[torch.Tensor, dict]:
    """``--projection momentum``: the gradient to hand Adam so that its step's energy part is orthogonal,
    in Adam's metric and momentum included, to this minibatch's g_R and to ``ref`` (``--task-ref ema``).

    Adam's first moment splits exactly into a task part (the beta1 average of g_R) and an energy part
    ``m_E`` (of the energy parts ``update - g_R``; ``agent.m_energy``), and its step into ``-lr P m_hat``
    with ``P = 1 / (sqrt(v_hat) + eps)``. With ``v`` from g_R alone (``--second-moment task``) P is known
    before the step (``adam_precond``). The plain projection makes this update's energy part orthogonal
    to the task direction, but ``P`` and the earlier energy parts in ``m_E`` turn the applied energy
    step ``-lr P m_E_hat`` against the task (``pegrad/mom_dLR*``). Here the new ``m_E = b1 m_E + (1 -
    b1)(update - g_R)`` loses its components along g_R and ``ref`` in the metric P (Gram-Schmidt:
    ``m_E' = m_E - sum_i c_i u_i``, ``c_i = u_i.P m_E / u_i.P u_i``), so ``g_R . P m_E' = ref . P m_E' =
    0``; handing Adam ``update - sum_i c_i u_i / (1 - b1)`` gives it exactly ``m_task + m_E'``, the task
    part untouched, and ``agent.m_energy`` (the caller's ``b1 m_E + (1 - b1)(update' - g_R)``) becomes
    ``m_E'``. ``conflict_only`` (``--projection momentum-conflict``, PCGrad+'s rule on the moment): a
    direction's component is removed only where ``d . P m_E < 0`` (``d`` = g_R, then ``ref``), i.e. where the
    energy step would raise L_R along it, and only down to ``d . P m_E' = 0``; as ``u_2`` is P-orthogonal to
    g_R, the second removal keeps ``g_R . P m_E' >= 0``. Branch-free; logs ``mom_removed``, the share of
    m_E's P-norm squared removed.
    """
    opt = agent.actor_optimizer
    b1 = opt.param_groups[0]["betas"][0]
    p = adam_precond(opt, agent.actor_params, g_r).double()
    m_e = b1 * agent.m_energy.double() + (1 - b1) * (update - g_r).double()
    mm = p * m_e @ m_e
    g = g_r.double()
    basis = [g]  # P-orthogonal directions: g_R, then the running average's part P-orthogonal to it
    targets = [g]  # the directions L_R must not rise along (conflict_only)
    if ref is not None:
        r = ref.double()
        basis.append(r - (p * g @ r) / (p * g @ g).clamp_min(1e-300) * g)
        targets.append(r)
    shift, removed = torch.zeros_like(m_e), torch.zeros_like(mm)
    for u, d in zip(basis, targets):
        pu = p * u
        uu = pu @ u
        if conflict_only:  # d . P u = u . P u (d - u is along g_R, P-orthogonal to u): removes just the conflict
            c = (p * d @ m_e).clamp(max=0.0) / uu.clamp_min(1e-300)
        else:
            c = (pu @ m_e) / uu.clamp_min(1e-300)  # 0 when u = 0
        shift += c * u
        removed += c * c * uu
        m_e = m_e - c * u
    out = update.double() - shift / (1 - b1)
    return out.to(update.dtype), {"mom_removed": (removed / mm.clamp_min(1e-300)).to(update.dtype)}


class ReturnGuard:
    """``--energy-guard tol``: the energy step is applied only while the policy keeps its return.

    After each training episode: ``m`` = the mean return of the last ``episodes`` episodes (once
    that many have ended), ``best`` = the largest ``m`` so far, and the gate is open iff ``m >=
    best - tol |best|``. With ``plateau`` = P > 0 (``--guard-plateau``) it also stays shut while the
    return still rises: open only if ``best <= best_P + tol |best_P|``, ``best_P`` the best of P
    episodes earlier (shut until it exists); with ``soft`` (``--guard-soft``) the gate is instead the
    share ``min(1, tol |best_P| / (best - best_P))``, so a slowly rising return lets part of the energy
    step in. The random warm-up's episodes count, so no energy step
    comes before the policy is at least as good as uniform random actions. Its state (``state()``) is
    a plain dict that rides in the checkpoint's run state, so a resumed run keeps its window and best."""

    def __init__(self, tolerance: float, episodes: int, state: dict | None = None, plateau: int = 0,
                 soft: bool = False):
        self.tolerance, self.episodes, self.plateau, self.soft = tolerance, episodes, plateau, soft
        state = state or {}
        self.returns = list(state.get("returns", []))[-episodes:]
        self.best = float(state.get("best", -np.inf))
        self.bests = list(state.get("bests", []))[-(plateau + 1):] if plateau else []  # best after each of the last P+1
        self.open = state.get("open", False)  # bool; with soft, the share in [0, 1]

    def add(self, episodic_return: float) -> bool | float:
        self.returns = (self.returns + [float(episodic_return)])[-self.episodes:]
        if len(self.returns) == self.episodes:
            m = sum(self.returns) / self.episodes
            self.best = max(self.best, m)
            self.open = m >= self.best - self.tolerance * abs(self.best)
            if self.plateau:
                self.bests = (self.bests + [self.best])[-(self.plateau + 1):]
                then, allowed = self.bests[0], self.tolerance * abs(self.bests[0])
                if len(self.bests) <= self.plateau:
                    self.open = 0.0 if self.soft else False
                elif self.soft:  # the tolerated growth over the measured one (best >= then: the best only grows)
                    grown = self.best - then
                    self.open = float(self.open) * (1.0 if grown <= allowed else allowed / grown)
                else:
                    self.open &= self.best <= then + allowed
        return self.open

    def state(self) -> dict:
        return {"returns": list(self.returns), "best": self.best, "open": self.open} | (
            {"bests": list(self.bests)} if self.plateau else {})


def update_actor(agent: Learner, data: dict, obs_stats, diagnose: bool) -> dict:
    """PEGrad: g_R and g_E from one forward pass, projected, handed to Adam; then alpha (--autotune)."""
    args, n_obs = agent.args, normalize(data["obs"], obs_stats)
    parts = {} if diagnose else None
    # ALGO LOGIC: the two actor gradients, Algorithm 1's projection, the step
    g_r, g_e, loss_r, loss_e, logp = actor_gradients(agent.actor, agent.qf, n_obs, agent.alpha_t, agent.energy_scale,
                                                     agent.actor_params, args.energy_loss, args.energy_units, parts, args.energy_grad,
                                                     args.energy_action, args.energy_twin)
    precond = adam_precond(agent.actor_optimizer, agent.actor_params, g_r) if args.projection == "adam" else None
    ref = task_ref_ema(agent, g_r) if args.task_ref == "ema" else None
    update, st = pegrad_project(g_r, g_e, precond, ref, cap_by_task=args.energy_cap == "task")
    scale = None  # how much of the energy step is applied: --energy-warmup's ramp times --energy-guard's gate
    if args.energy_warmup:  # the energy step grows in linearly over the first --energy-warmup actor updates
        scale = st["energy_ramp"] = (agent.actor_optimizer.state[agent.actor_params[0]]["step"] / args.energy_warmup).clamp(max=1.0)
    if args.energy_guard:  # 0 or 1 (--guard-soft: a share in [0, 1]), set on the host at each episode's end (ReturnGuard)
        st["energy_gate"] = agent.energy_gate.clone()  # (the logs must not alias the live gate)
        scale = agent.energy_gate if scale is None else scale * agent.energy_gate
    if scale is not None:
        update = g_r + scale * (update - g_r)
    v_grad = g_r if args.second_moment == "task" else None  # what Adam's per-coordinate step size comes from
    if args.projection == "step":  # Adam steps on g_R; its step of g_E is projected after it (energy_step)
        ok = all_finite(unflatten(agent.actor_params, g_r))
        g_logp = parts["entropy"] / agent.alpha_t.clamp_min(1e-30) if diagnose else None  # parts: alpha grad E[log pi]
        d_e, step_st = energy_step(agent, g_r, g_e, ref, ok, scale, g_logp)
        st = {k: v for k, v in st.items() if k not in ("norm_ge_perp", "rescaled")} | step_st
        adam_apply(agent.actor_optimizer, agent.actor_params, unflatten(agent.actor_params, g_r), ok)
        with torch.no_grad():
            torch._foreach_add_(agent.actor_params, unflatten(agent.actor_params, d_e))
    else:
        if args.projection.startswith("momentum"):  # the energy part of Adam's momentum made orthogonal to the task direction
            update, mom_st = momentum_projection(agent, g_r, update, ref, conflict_only=args.projection == "momentum-conflict")
            st.update(mom_st)
        grads = unflatten(agent.actor_params, update)
        ok = all_finite(grads)
        b1 = agent.actor_optimizer.param_groups[0]["betas"][0]
        m_energy = torch.where(ok, b1 * agent.m_energy + (1 - b1) * (update - g_r), agent.m_energy)
        if diagnose:
            st.update(step_diagnostics(agent.actor_optimizer, agent.actor_params, g_r, g_e, update, parts, v_grad))
            st.update(momentum_split(agent.actor_optimizer, agent.actor_params, g_r, update, m_energy, v_grad, ref))
        agent.m_energy.copy_(m_energy)
        adam_apply(agent.actor_optimizer, agent.actor_params, grads, ok,
                   None if v_grad is None else unflatten(agent.actor_params, v_grad))
    if args.autotune:
        alpha_loss = (-agent.log_alpha.exp() * (logp + agent.target_entropy)).mean()
        grad_alpha = torch.autograd.grad(alpha_loss, [agent.log_alpha])
        ok_alpha = all_finite(grad_alpha, alpha_loss)
        adam_apply(agent.a_optimizer, [agent.log_alpha], grad_alpha, ok_alpha)
        ok = ok & ok_alpha
        agent.refresh_alpha()
    agent.skipped.add_((~ok).long())
    tags = {"rescaled": "rescale_frac", "cos": "cos_gr_ge"}
    return {"losses/actor_loss": loss_r, "losses/actor_loss_energy": loss_e, "losses/entropy": -logp.detach().mean(),
            **{f"pegrad/{tags.get(k, k)}": v for k, v in st.items()}}


def main(args: Args | run_harness.Cli) -> None:
    args, ckpt = run_harness.resume_args(args, SCRIPT)
    sac_common.validate(args, ("diag_every", "energy_warmup", "energy_guard"))
    run_harness.check_ranges(args, at_least_1=("guard_episodes",), non_negative=("guard_plateau",))
    if not args.energy_guard < 1:
        run_harness.fail(f"need --energy-guard in [0, 1) (a fraction of the best return), got {args.energy_guard}")
    if args.guard_plateau and not args.energy_guard:
        run_harness.fail("--guard-plateau needs the return guard on (--energy-guard > 0, e.g. 0.05)")
    if args.guard_soft and not args.guard_plateau:
        run_harness.fail("--guard-soft needs --guard-plateau (e.g. --energy-guard 0.05 --guard-plateau 20)")
    if args.projection.startswith("momentum") and args.second_moment != "task":
        run_harness.fail(f"--projection {args.projection} needs --second-moment task (Adam's metric must not depend on the energy part it projects)")
    if args.step_basis != "ref" and args.projection != "step":
        run_harness.fail(f"--step-basis {args.step_basis} needs --projection step (it projects Adam's energy step)")
    if args.energy_action == "mean" and args.energy_grad == "mean":
        run_harness.fail("--energy-action mean already reads the energy critic through the mean; keep --energy-grad sample")
    run_harness.seed_everything(args.seed, args.torch_deterministic)
    device = run_harness.pick_device(args.cuda)
    env = make_env(args, seed=args.seed)
    obs_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]
    agent = Learner(args, obs_dim, act_dim, device)
    obs_rms = ObsNormalizer(obs_dim, args.obs_norm, device)
    rb = ReplayBuffer(args.buffer_size, obs_dim, act_dim, device, args.batch_size)  # memory touched as it fills (CPU)
    rng = np.random.default_rng(args.seed)  # warm-up actions
    run_state = {"global_step": 0, "energy_scale": None, "best_eval": -np.inf, "skipped_updates": 0,
                 "physics_resets": 0, "guard": {}}
    obs, _ = env.reset(seed=args.seed)
    if ckpt is not None:
        env, obs, run_state = sac_common.restore(ckpt, agent, obs_rms, rb, rng, env, run_state)
        agent.energy_scale.fill_(run_state["energy_scale"] or 1.0)
    guard = ReturnGuard(args.energy_guard, args.guard_episodes, run_state["guard"], args.guard_plateau, args.guard_soft)
    agent.energy_gate.fill_(float(guard.open))
    writer = run_harness.open_run(args, f"runs/{args.env}__{args.exp_name}__{args.seed}__{int(time.time())}",
                                  run_state["global_step"], ckpt is not None, device)
    progress = sac_common.make_progress(args, run_state["global_step"], device)

    # the updates read the normaliser's statistics and the sampled batch, tensors both rewritten in place
    obs_stats, data = obs_rms.torch_stats(), rb.batch
    policy = lambda o: agent.actor.sample(normalize(o.unsqueeze(0), obs_stats))[0][0]  # noqa: E731  (acting)

    def critic_step(polyak: bool) -> dict:
        """The critics' TD step, then (``polyak``) the target networks' Polyak step: one graph with
        --compile. No actor update reads the targets, so their step may come before the actor's."""
        out = update_critics(agent, data, obs_stats)
        if polyak:
            with torch.no_grad():
                torch._foreach_lerp_(agent.target_params, agent.q_params, args.tau)
        return out

    critic_update = lambda: critic_step(True)  # noqa: E731  (every target_network_frequency steps)
    critic_update_only = lambda: critic_step(False)  # noqa: E731  (the steps between)
    actor_update = lambda: update_actor(agent, data, obs_stats, diagnose=False)  # noqa: E731
    actor_update_diag = lambda: update_actor(agent, data, obs_stats, diagnose=True)  # noqa: E731
    if args.compile:  # each update one graph (losses, gradients, projection, Adam), and acting
        # dynamo checks each step's guards until every step the loop calls has compiled once, then no more
        warm, (policy, critic_update, critic_update_only, actor_update, actor_update_diag) = sac_common.compile_steps(
            (policy, critic_update, critic_update_only, actor_update, actor_update_diag), 3 + bool(args.diag_every) + (args.target_network_frequency > 1))
    if args.cudagraphs:  # captured once, then replayed (the outputs are the graph's static tensors)
        critic_update, critic_update_only, actor_update, actor_update_diag = (
            sac_common.CudaGraphStep(f) for f in (critic_update, critic_update_only, actor_update, actor_update_diag))

    start_time, logs, diag = time.time(), {}, {}
    for global_step in range(run_state["global_step"], args.total_timesteps):
        # ALGO LOGIC: act (uniform random actions during the warm-up), step the env, store the transition
        obs_t = torch.as_tensor(np.asarray(obs, np.float32), device=device)
        obs_rms.update(obs_t)
        if global_step < args.learning_starts:
            action = rng.uniform(-1.0, 1.0, act_dim).astype(np.float32)
        else:
            with torch.no_grad():
                action = policy(obs_t).cpu().numpy()
        next_obs, reward, terminated, truncated, info = env.step(action)
        run_state["physics_resets"] += int(bool(info.get("physics_unstable", False)))
        if "episode" in info:
            sac_common.log_episode(writer, progress, info, global_step)
            if args.energy_guard:
                agent.energy_gate.fill_(float(guard.add(info["episode"]["r"])))
                run_state["guard"] = guard.state()
                writer.add_scalar("charts/guard_best_return", guard.best, global_step)
        rb.add(obs, next_obs, action, reward, info["energy"], float(terminated))
        obs = env.reset()[0] if terminated or truncated else next_obs

        # ALGO LOGIC: a critic update (and the target networks' step) every env step, delayed actor updates
        if global_step >= args.learning_starts:
            if run_state["energy_scale"] is None:  # s, fixed once: the warm-up's mean energy per step
                run_state["energy_scale"] = max(float(rb.column("energy")[:rb.size].mean()), 1e-6)
                agent.energy_scale.fill_(run_state["energy_scale"])
            rb.sample(args.batch_size)  # into `data`
            polyak = global_step % args.target_network_frequency == 0  # the targets step with the critics
            logs.update((critic_update if polyak else critic_update_only)())
            if global_step % args.policy_frequency == 0:
                diagnose = bool(args.diag_every) and global_step % args.diag_every == 0
                for _ in range(args.policy_frequency):
                    for k, v in (actor_update_diag if diagnose else actor_update)().items():
                        if k.startswith("pegrad/"):
                            diag.setdefault(k, []).append(v.clone())  # a captured update reuses v
                        else:
                            logs[k] = v
            if progress.phase != "learning" and (not args.compile or warm.pending <= 0):
                progress.mark("learning")  # once every compiled step has compiled: the estimate leaves the compile out
            if global_step % args.log_every == 0:
                sps = int((global_step + 1 - progress.start) / (time.time() - start_time))
                log_scalars(writer, global_step, logs, diag, agent, run_state, sps)

        run_state["global_step"] = global_step + 1
        progress.update(run_state["global_step"])
        sac_common.evaluate_and_checkpoint(SCRIPT, args, run_state, agent, obs_rms, rb, rng, env, obs, writer, progress)

    env.close()
    progress.close()
    writer.close()
    sac_common.end_compiled()
    run_harness.mark_done(args.run_dir, args.total_timesteps)
    print(f"done: {args.run_dir}")


if __name__ == "__main__":
    run_harness.run_script(main, Args)
