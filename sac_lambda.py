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

import dataclasses
import os
import random
import sys
import time
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

SCRIPT = os.path.splitext(os.path.basename(__file__))[0]


@dataclass
class Args:
    exp_name: str = SCRIPT
    """the name of this experiment (part of the run directory name)"""
    seed: int = 1
    """seed of the experiment (python, numpy, torch and the environments)"""
    torch_deterministic: bool = True
    """if toggled, `torch.backends.cudnn.deterministic=True`"""
    cuda: bool = True
    """if toggled, cuda is used when available"""
    track: bool = False
    """if toggled, the run is also tracked with Weights and Biases (needs `pip install wandb`)"""
    wandb_project_name: str = "pegrad"
    """the wandb project name"""
    wandb_entity: str | None = None
    """the entity (team) of the wandb project"""

    # environment
    env: str = "dog-run"
    """env id of `envs.make_env` (dm_control `domain-task`, `h1-*`, ...)"""
    energy: str = "abs_torque"
    """energy per step: `abs_torque` (sum |actuator force|, the paper's) or `mech_power` (sum |force * velocity|)"""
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
    arch: str = "simba"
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
    run_dir: str | None = None
    """run directory (default `runs/{env}__{exp_name}__{seed}__{time}`)"""
    resume: str | None = None
    """run directory to resume from its `checkpoints/last.pt`"""


ARCHS = ("simba", "mlp")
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


class ReplayBuffer:
    """Uniform replay of raw observations (normalised at update time with current statistics)."""

    def __init__(self, capacity: int, obs_dim: int, act_dim: int, device):
        self.capacity, self.device, self.pos, self.size = capacity, device, 0, 0
        f = dict(dtype=torch.float32, device=device)
        self.obs = torch.empty(capacity, obs_dim, **f)
        self.next_obs = torch.empty(capacity, obs_dim, **f)
        self.act = torch.empty(capacity, act_dim, **f)
        self.rew = torch.empty(capacity, **f)
        self.energy = torch.empty(capacity, **f)
        self.term = torch.empty(capacity, **f)

    def add(self, obs, next_obs, act, rew, energy, term):
        i = self.pos
        self.obs[i] = torch.as_tensor(obs)
        self.next_obs[i] = torch.as_tensor(next_obs)
        self.act[i] = torch.as_tensor(act)
        self.rew[i], self.energy[i], self.term[i] = float(rew), float(energy), float(term)
        self.pos = (i + 1) % self.capacity
        self.size = min(self.size + 1, self.capacity)

    def sample(self, n: int):
        idx = torch.randint(0, self.size, (n,), device=self.device)
        return self.obs[idx], self.next_obs[idx], self.act[idx], self.rew[idx], self.energy[idx], self.term[idx]

    def state_dict(self):
        n = self.size
        keys = ("obs", "next_obs", "act", "rew", "energy", "term")
        return {"pos": self.pos, "size": n, **{k: getattr(self, k)[:n].cpu().clone() for k in keys}}

    def load_state_dict(self, d):
        n = d["size"]
        for k in ("obs", "next_obs", "act", "rew", "energy", "term"):
            getattr(self, k)[:n] = d[k].to(self.device)
        self.pos, self.size = d["pos"], n


# ----------------------------------------------------------------------------- helpers
def fail(msg: str):
    """A one-line error for bad input (no traceback)."""
    raise SystemExit(f"error: {msg}")


def validate(args: Args) -> None:
    import envs

    if args.env not in envs.list_envs():
        try:
            envs.make_env(args.env)
        except envs.EnvError as e:
            fail(str(e))
    if args.energy not in envs.ENERGY_MODES:
        fail(f"unknown --energy {args.energy!r}; valid choices: {', '.join(envs.ENERGY_MODES)}")
    if args.arch not in ARCHS:
        fail(f"unknown --arch {args.arch!r}; valid choices: {', '.join(ARCHS)}")
    for name in ("total_timesteps", "buffer_size", "batch_size", "hidden_dim", "policy_frequency",
                 "eval_episodes", "log_every", "print_every"):
        if getattr(args, name) <= 0:
            fail(f"--{name.replace('_', '-')} must be positive, got {getattr(args, name)}")
    for name in ("learning_starts", "eval_every", "checkpoint_every", "actor_blocks", "critic_blocks"):
        if getattr(args, name) < 0:
            fail(f"--{name.replace('_', '-')} must be >= 0, got {getattr(args, name)}")
    if not 0.0 <= args.gamma <= 1.0 or not 0.0 < args.tau <= 1.0 or args.alpha < 0:
        fail("need 0 <= --gamma <= 1, 0 < --tau <= 1 and --alpha >= 0")
    if args.autotune and args.alpha <= 0:
        fail("--autotune starts from --alpha, which must then be > 0 (or pass --no-autotune)")
    if not (np.isfinite(args.energy_weight) and args.energy_weight > 0):
        fail(f"--energy-weight must be a positive number, got {args.energy_weight}")
    if not np.isfinite(args.lam) or args.lam < 0:
        fail(f"--lam must be a finite number >= 0 (paper grid: 0, 0.001, 0.01, 0.1, 0.5), got {args.lam}")
    if args.small_control and not args.env.startswith("h1-"):
        fail("--small-control applies to the h1-* tasks only")


def env_options(args: Args) -> dict:
    return {"small_control": True} if args.small_control else {}


def make_env(args: Args, seed: int):
    import envs

    weights = None if args.energy_weight == 1.0 else args.energy_weight
    return envs.make_env(args.env, seed=seed, energy=args.energy, energy_weights=weights, **env_options(args))


def checkpoint_path(path: str) -> str:
    """``--resume`` takes a run directory (its ``checkpoints/last.pt``) or a checkpoint file."""
    return os.path.join(path, "checkpoints", "last.pt") if os.path.isdir(path) else path


def load_checkpoint(path: str) -> dict:
    path = checkpoint_path(path)
    if not os.path.isfile(path):
        fail(f"no checkpoint at {path}")
    try:
        return torch.load(path, map_location="cpu", weights_only=False)
    except Exception as e:  # corrupt or truncated file
        fail(f"cannot read checkpoint {path}: {type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}")


def save_atomic(obj, path: str) -> None:
    """Write then rename: a crash mid-write leaves the previous file intact."""
    os.makedirs(os.path.dirname(path), exist_ok=True)
    tmp = f"{path}.tmp.{os.getpid()}"
    torch.save(obj, tmp)
    os.replace(tmp, path)


def load_policy(ckpt: dict, device="cpu"):
    """Deterministic policy ``obs (N, obs_dim) -> action (N, act_dim)`` from a checkpoint dict."""
    fields = {f.name for f in dataclasses.fields(Args)}
    args = Args(**{k: v for k, v in ckpt["args"].items() if k in fields})
    actor = Actor(ckpt["obs_dim"], ckpt["act_dim"], args).to(device)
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


def evaluate(actor: Actor, stats, args: Args, device, qf: Critics | None = None, energy_scale=None) -> dict:
    """Deterministic policy over ``eval_episodes`` episodes with fixed seeds (same starts every time).

    With ``qf`` and ``energy_scale``, also the energy critic's bias: ``Q_e(s_t, a_t)`` at the
    evaluated states and actions against the Monte-Carlo discounted energy ``sum_k gamma^k
    e_{t+k}`` of the same episode, over the steps whose discounted tail beyond a time-limit
    truncation weighs < 1e-3 (all steps of a terminated episode). The critic's targets
    follow the stochastic policy, so part of the gap is the policy's noise, not critic error.
    """
    env = make_env(args, seed=args.seed + 100_000)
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


def assign_flat_grad(params, flat: torch.Tensor) -> None:
    i = 0
    for p in params:
        n = p.numel()
        p.grad = flat[i:i + n].view_as(p)  # views into the fresh flat update, no copy
        i += n


# ----------------------------------------------------------------------------- training
def main(args: Args) -> None:
    import envs  # noqa: F401  (validates and builds envs)
    from torch.utils.tensorboard import SummaryWriter

    resume_ckpt = None
    if args.resume:
        resume_ckpt = load_checkpoint(args.resume)
        if resume_ckpt.get("script") != SCRIPT or "actor_optimizer" not in resume_ckpt:
            fail(f"{checkpoint_path(args.resume)} is not a full {SCRIPT} checkpoint (use checkpoints/last.pt)")
        # continue with the saved settings; only the step budget may be extended
        run_dir = args.resume if os.path.isdir(args.resume) else resume_ckpt["args"]["run_dir"]
        args = Args(**{**resume_ckpt["args"], "resume": args.resume, "total_timesteps": args.total_timesteps,
                       "run_dir": run_dir})
    validate(args)
    run_dir = args.run_dir or f"runs/{args.env}__{args.exp_name}__{args.seed}__{int(time.time())}"
    args.run_dir = run_dir
    os.makedirs(run_dir, exist_ok=True)

    random.seed(args.seed)
    np.random.seed(args.seed)
    torch.manual_seed(args.seed)
    torch.backends.cudnn.deterministic = args.torch_deterministic
    device = torch.device("cuda" if torch.cuda.is_available() and args.cuda else "cpu")

    env = make_env(args, seed=args.seed)
    obs_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]
    actor = Actor(obs_dim, act_dim, args).to(device)
    qf = Critics(obs_dim, act_dim, args).to(device)
    qf_target = Critics(obs_dim, act_dim, args).to(device)
    qf_target.load_state_dict(qf.state_dict())
    actor_params = list(actor.parameters())
    q_optimizer = torch.optim.Adam(qf.parameters(), lr=args.q_lr)
    actor_optimizer = torch.optim.Adam(actor_params, lr=args.policy_lr)
    target_entropy = -float(act_dim)
    log_alpha = torch.tensor([np.log(args.alpha)] if args.alpha > 0 else [-30.0], device=device,
                             requires_grad=True)
    a_optimizer = torch.optim.Adam([log_alpha], lr=args.q_lr)
    alpha = float(log_alpha.detach().exp()) if args.autotune else args.alpha
    obs_rms = ObsNormalizer(obs_dim, args.obs_norm)
    rb = ReplayBuffer(args.buffer_size, obs_dim, act_dim, device)  # memory is touched only as it fills (CPU)
    rng = np.random.default_rng(args.seed)  # warm-up actions
    energy_scale = None  # set when learning starts
    start_step, best_eval = 0, -np.inf
    obs, _ = env.reset(seed=args.seed)

    if resume_ckpt is not None:
        c = resume_ckpt
        actor.load_state_dict(c["actor"]); qf.load_state_dict(c["qf"]); qf_target.load_state_dict(c["qf_target"])
        actor_optimizer.load_state_dict(c["actor_optimizer"]); q_optimizer.load_state_dict(c["q_optimizer"])
        a_optimizer.load_state_dict(c["a_optimizer"])
        with torch.no_grad():
            log_alpha.copy_(c["log_alpha"])
        alpha = float(log_alpha.detach().exp()) if args.autotune else args.alpha
        obs_rms.load_state_dict(c["obs_rms"])
        if c.get("buffer") is None:
            print("warning: checkpoint has no replay buffer (--no-checkpoint-buffer); resume is not exact")
        else:
            rb.load_state_dict(c["buffer"])
        rng.bit_generator.state = c["rng"]
        random.setstate(c["py_random"]); np.random.set_state(c["np_random"]); torch.set_rng_state(c["torch_rng"])
        if device.type == "cuda" and c.get("cuda_rng") is not None:
            torch.cuda.set_rng_state(c["cuda_rng"])
        env = envs.restore_env(env, c["env_state"])
        obs, energy_scale, best_eval = c["obs"], c["energy_scale"], c["best_eval"]
        start_step = c["global_step"]
        done_file = os.path.join(run_dir, "DONE")
        if start_step < args.total_timesteps and os.path.exists(done_file):
            os.remove(done_file)  # the run is being extended: not done until it reaches the new budget
        print(f"resumed {run_dir} at step {start_step}")

    # on resume, drop what a crashed session logged past the checkpoint (its evaluation at the
    # checkpoint step itself was logged before the checkpoint was written, so it stays)
    writer = SummaryWriter(run_dir, purge_step=start_step + 1 if resume_ckpt is not None else None)
    if resume_ckpt is None:
        writer.add_text("hyperparameters", "|param|value|\n|-|-|\n" + "\n".join(
            f"|{k}|{v}|" for k, v in vars(args).items()))
    if args.track:
        try:
            import wandb
        except ImportError:
            fail("--track needs wandb: pip install wandb")
        wandb.init(project=args.wandb_project_name, entity=args.wandb_entity, sync_tensorboard=True,
                   config=vars(args), name=os.path.basename(run_dir), save_code=True)

    def checkpoint(step: int, path: str, full: bool) -> None:
        c = {"script": SCRIPT, "args": vars(args), "global_step": step, "env_id": args.env,
             "env_options": env_options(args), "obs_dim": obs_dim, "act_dim": act_dim,
             "actor": actor.state_dict(), "obs_rms": obs_rms.state_dict(), "energy_scale": energy_scale,
             "best_eval": best_eval}
        if full:
            c.update(qf=qf.state_dict(), qf_target=qf_target.state_dict(),
                     actor_optimizer=actor_optimizer.state_dict(), q_optimizer=q_optimizer.state_dict(),
                     a_optimizer=a_optimizer.state_dict(), log_alpha=log_alpha.detach().clone(),
                     buffer=rb.state_dict() if args.checkpoint_buffer else None, rng=rng.bit_generator.state,
                     py_random=random.getstate(), np_random=np.random.get_state(), torch_rng=torch.get_rng_state(),
                     cuda_rng=torch.cuda.get_rng_state() if device.type == "cuda" else None,
                     env_state=envs.env_state(env), obs=obs)
        save_atomic(c, path)

    def update_critics(stats):
        b_obs, b_next, b_act, b_rew, b_en, b_term = rb.sample(args.batch_size)
        n_obs, n_next = normalize(b_obs, stats), normalize(b_next, stats)
        with torch.no_grad():
            next_a, next_logp = actor.sample(n_next)
            qt = qf_target(n_next, next_a)
            not_done = 1.0 - b_term
            target_r = b_rew + args.gamma * not_done * (torch.min(qt[0], qt[1]) - alpha * next_logp)
            target_e = b_en / energy_scale + args.gamma * not_done * torch.max(qt[2], qt[3])
            targets = torch.stack([target_r, target_r, target_e, target_e])
        q = qf(n_obs, b_act)
        per_member = ((q - targets) ** 2).mean(1)
        q_optimizer.zero_grad(set_to_none=True)
        per_member.sum().backward()
        q_optimizer.step()
        return n_obs, per_member.detach(), q.detach().mean(1)

    def update_actor(n_obs):
        """Scalarised loss, one gradient, handed to Adam."""
        g, loss, loss_r, loss_e, logp = actor_gradient(actor, qf, n_obs, alpha, energy_scale, args.lam, actor_params)
        assign_flat_grad(actor_params, g)
        actor_optimizer.step()
        return loss, loss_r, loss_e, logp

    start_time = time.time()
    last_ep = {}
    loss = loss_r = loss_e = torch.tensor(float("nan"))
    for global_step in range(start_step, args.total_timesteps):
        obs_rms.update(obs)
        if global_step < args.learning_starts:
            action = rng.uniform(-1.0, 1.0, act_dim).astype(np.float32)
        else:
            with torch.no_grad():
                stats = obs_rms.torch_stats(device)
                x = normalize(torch.as_tensor(obs, device=device).unsqueeze(0), stats)
                action = actor.sample(x)[0][0].cpu().numpy()
        next_obs, reward, terminated, truncated, info = env.step(action)
        if "episode" in info:
            ep = info["episode"]
            last_ep = ep
            writer.add_scalar("charts/episodic_return", ep["r"], global_step)
            writer.add_scalar("charts/episodic_length", ep["l"], global_step)
            writer.add_scalar("charts/episodic_energy", ep["e"], global_step)
            writer.add_scalar("charts/episodic_energy_per_step", ep["e_mean"], global_step)
        rb.add(obs, next_obs, action, reward, info["energy"], terminated)
        obs = next_obs
        if terminated or truncated:
            obs, _ = env.reset()

        if global_step >= args.learning_starts:
            if energy_scale is None:
                energy_scale = max(float(rb.energy[:rb.size].mean()), 1e-6)
            stats = obs_rms.torch_stats(device)
            n_obs, q_losses, q_vals = update_critics(stats)
            if global_step % args.policy_frequency == 0:
                for _ in range(args.policy_frequency):
                    loss, loss_r, loss_e, logp = update_actor(n_obs)
                    if args.autotune:
                        alpha_loss = (-log_alpha.exp() * (logp + target_entropy)).mean()
                        a_optimizer.zero_grad()
                        alpha_loss.backward()
                        a_optimizer.step()
                        alpha = float(log_alpha.detach().exp())
            if global_step % args.target_network_frequency == 0:
                with torch.no_grad():
                    for p, tp in zip(qf.parameters(), qf_target.parameters()):
                        tp.lerp_(p, args.tau)
            if global_step % args.log_every == 0:
                for i, name in enumerate(("qf1_loss", "qf2_loss", "qfe1_loss", "qfe2_loss")):
                    writer.add_scalar(f"losses/{name}", q_losses[i].item(), global_step)
                writer.add_scalar("losses/qf_r_values", q_vals[:2].mean().item(), global_step)
                writer.add_scalar("losses/qf_e_values", energy_scale * q_vals[2:].mean().item(), global_step)
                writer.add_scalar("losses/actor_loss", loss.item(), global_step)
                writer.add_scalar("losses/actor_loss_task", loss_r.item(), global_step)
                writer.add_scalar("losses/actor_loss_energy", loss_e.item(), global_step)
                writer.add_scalar("losses/alpha", alpha, global_step)
                writer.add_scalar("losses/energy_scale", energy_scale, global_step)
                sps = int((global_step + 1 - start_step) / (time.time() - start_time))
                writer.add_scalar("charts/SPS", sps, global_step)

        step = global_step + 1
        if step % args.print_every == 0:
            sps = int((step - start_step) / (time.time() - start_time))
            print(f"step={step} return={last_ep.get('r', float('nan')):.2f} "
                  f"energy/step={last_ep.get('e_mean', float('nan')):.3f} SPS={sps}", flush=True)
        if (args.eval_every and step % args.eval_every == 0) or step == args.total_timesteps:
            ev = evaluate(actor, obs_rms.torch_stats(device), args, device, qf, energy_scale)
            for k, v in ev.items():
                writer.add_scalar(f"eval/{k}", v, step)
            print(f"eval step={step} return={ev['return']:.2f} energy/step={ev['energy_per_step']:.3f}", flush=True)
            if ev["return"] > best_eval:
                best_eval = ev["return"]
                checkpoint(step, os.path.join(run_dir, "checkpoints", "best.pt"), full=False)
        if (args.checkpoint_every and step % args.checkpoint_every == 0) or step == args.total_timesteps:
            checkpoint(step, os.path.join(run_dir, "checkpoints", "last.pt"), full=True)

    env.close()
    writer.close()
    with open(os.path.join(run_dir, "DONE"), "w") as f:
        f.write(f"{args.total_timesteps}\n")
    print(f"done: {run_dir}")


def parse_cli(argv=None) -> Args:
    """tyro, with its boxed parse errors folded into one line."""
    import contextlib
    import io

    import tyro

    err = io.StringIO()
    try:
        with contextlib.redirect_stderr(err):
            return tyro.cli(Args, args=argv)
    except SystemExit as e:
        if not e.code:  # --help
            sys.stderr.write(err.getvalue())
            raise
        body = []
        for line in err.getvalue().splitlines()[1:]:
            line = line.strip(" \u2502\u256d\u256e\u2570\u256f")
            if line.startswith("\u2500"):
                break
            body.append(line)
        fail(" ".join(b for b in body if b) + " (see --help)")


if __name__ == "__main__":
    main(parse_cli())
