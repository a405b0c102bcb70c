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
from sac_common import ObsNormalizer, ReplayBuffer, log_scalars, make_env, normalize
from sac_optim import adam_apply, adam_init, all_finite, unflatten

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
class Learner:
    """What the updates change and a checkpoint holds: the actor, the four critics and their
    targets, the three Adam optimisers and the entropy coefficient alpha."""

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
        return {**{k: getattr(self, k).state_dict() for k in self.PARTS}, "log_alpha": self.log_alpha.detach().clone()}

    def load_state_dict(self, c: dict) -> None:
        for k in self.PARTS:
            getattr(self, k).load_state_dict(c[k])
        self.log_alpha.data.copy_(c["log_alpha"])
        self.refresh_alpha()
        for o in (self.q_optimizer, self.actor_optimizer, self.a_optimizer):
            adam_init(o)


def update_critics(agent: Learner, data: dict, obs_stats) -> dict:
    """One TD step of the four critics on the batch; returns the logged values."""
    args, alpha, energy_scale = agent.args, agent.alpha_t, agent.energy_scale
    n_obs, n_next = normalize(data["obs"], obs_stats), normalize(data["next_obs"], obs_stats)
    with torch.no_grad():
        next_a, next_logp = agent.actor.sample(n_next)
        qt = agent.qf_target(n_next, next_a)
        not_done = 1.0 - data["term"]
        not_done_e = not_done if args.energy_terminal == "cut" else torch.ones_like(not_done)
        target_r = data["rew"] + args.gamma * not_done * (torch.min(qt[0], qt[1]) - alpha * next_logp)
        target_e = data["energy"] / energy_scale + args.gamma * not_done_e * torch.max(qt[2], qt[3])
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


def update_actor(agent: Learner, data: dict, obs_stats) -> dict:
    """Scalarised loss, one gradient, handed to Adam; then alpha (--autotune)."""
    args, n_obs = agent.args, normalize(data["obs"], obs_stats)
    # ALGO LOGIC: the scalarised actor loss L_R + lambda (L_E - alpha log pi), one gradient, the step
    g, loss, loss_r, loss_e, logp = actor_gradient(agent.actor, agent.qf, n_obs, agent.alpha_t, agent.energy_scale,
                                                   args.lam, agent.actor_params)
    grads = unflatten(agent.actor_params, g)
    ok = all_finite(grads)
    adam_apply(agent.actor_optimizer, agent.actor_params, grads, ok)
    if args.autotune:
        alpha_loss = (-agent.log_alpha.exp() * (logp + agent.target_entropy)).mean()
        grad_alpha = torch.autograd.grad(alpha_loss, [agent.log_alpha])
        ok_alpha = all_finite(grad_alpha, alpha_loss)
        adam_apply(agent.a_optimizer, [agent.log_alpha], grad_alpha, ok_alpha)
        ok = ok & ok_alpha
        agent.refresh_alpha()
    agent.skipped.add_((~ok).long())
    return {"losses/actor_loss": loss, "losses/actor_loss_task": loss_r, "losses/actor_loss_energy": loss_e,
            "losses/entropy": -logp.detach().mean()}


def main(args: Args | run_harness.Cli) -> None:
    args, ckpt = run_harness.resume_args(args, SCRIPT)
    sac_common.validate(args, finite_non_negative=("lam",))
    run_harness.seed_everything(args.seed, args.torch_deterministic)
    device = run_harness.pick_device(args.cuda)
    env = make_env(args, seed=args.seed)
    obs_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]
    agent = Learner(args, obs_dim, act_dim, device)
    obs_rms = ObsNormalizer(obs_dim, args.obs_norm, device)
    rb = ReplayBuffer(args.buffer_size, obs_dim, act_dim, device, args.batch_size)  # memory touched as it fills (CPU)
    rng = np.random.default_rng(args.seed)  # warm-up actions
    run_state = {"global_step": 0, "energy_scale": None, "best_eval": -np.inf, "skipped_updates": 0,
                 "physics_resets": 0}
    obs, _ = env.reset(seed=args.seed)
    if ckpt is not None:
        env, obs, run_state = sac_common.restore(ckpt, agent, obs_rms, rb, rng, env, run_state)
        agent.energy_scale.fill_(run_state["energy_scale"] or 1.0)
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
    actor_update = lambda: update_actor(agent, data, obs_stats)  # noqa: E731
    if args.compile:  # each update one graph (losses, gradients, Adam), and acting
        # dynamo checks each step's guards until every step the loop calls has compiled once, then no more
        warm, (policy, critic_update, critic_update_only, actor_update) = sac_common.compile_steps(
            (policy, critic_update, critic_update_only, actor_update), 3 + (args.target_network_frequency > 1))
    if args.cudagraphs:  # captured once, then replayed (the outputs are the graph's static tensors)
        critic_update, critic_update_only, actor_update = (
            sac_common.CudaGraphStep(f) for f in (critic_update, critic_update_only, actor_update))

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
                for _ in range(args.policy_frequency):
                    logs.update(actor_update())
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
