"""Can the simulated Go2 walk through the policy's action interface, and what does walking score?

    python scripts/go2_replay_demo.py                       # the table: 8 robots, 20 s, DR off and on
    python scripts/go2_replay_demo.py --robots 4 --seconds 10 --json out.json
    python scripts/go2_replay_demo.py --joint-damping 0.1   # the same on a changed model (or --kp 80)
    python scripts/go2_replay_demo.py --policy RUN/checkpoints/policy_983040.pt --modes stand --blend ''

Plays the AMP demonstration trot (``envs/assets/go2/go2_demos.npz``, clip ``walk_0.50``, made by
``scripts/make_go2_demos.py``) through the env's *action interface*: PD targets = default pose +
0.25 a, a clipped to [-10, 10] as the env clips it, under the walking protocol's command
(0.5, 0, 0) m/s. Each controller below is a function of the step index and the observation only,
so each is something a policy could output:

* ``stand``      a = 0 (the default pose held by the PD): what the trained policies do;
* ``open_loop``  a = (q_demo[t] - q_default) / 0.25: the demo's joint positions as PD targets;
* ``demo_fb``    the generator's joint-target feedback around the demo: target = q_demo[t] +
                 K_FB (q_demo[t] - q), q read from the observation (K_FB = 3, make_go2_demos.py);
* ``generator``  make_go2_demos.py's own controller: q_ref of the trot generator (its IK of the
                 foot trajectories, its speed integrator fed by the observed base velocity) plus
                 the same feedback: the controller that recorded the demos;
* ``generator_nofb`` the generator's q_ref (and speed integrator) as PD targets, no feedback;
* ``policy``     with ``--policy CKPT``: a trained checkpoint's deterministic policy, scored alike.

The demo clip is 8 s with a 1 s ramp from standing; longer episodes loop its steady part (frames
50-400 = 20 gait periods of 0.35 s, so the phase is continuous). Per controller and setting
(domain randomisation + observation noise off / on, the training env's), for ``robots`` robots
over one episode of ``seconds``: falls, distance, mean forward speed after the ramp, the tracking
term exp(-|v_cmd - v|^2 / 0.25), the task reward per step and each reward term per step (weighted,
x dt: ``charts/reward_terms/<term>`` of ppo_pegrad_go2.py), the task return of the episode, sum|tau|
per step, the action's size and the fraction of steps each foot is on the floor (the env's
foot contact; a trot: about 0.5 each, a shuffle: two feet at 1); the path from standing to the generator (its actions scaled by
0 ... 1: does a half-learnt trot score above standing?); then the walking protocol (envs.go2_protocols.walking: nominal
robot, no noise) on each controller. The AMP style reward needs a trained discriminator and is not
scored here.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "scripts"))

from envs import go2  # noqa: E402
from envs.go2_protocols import ProtocolConfig, walking  # noqa: E402
import make_go2_demos as gen  # noqa: E402

MODES = ("stand", "open_loop", "demo_fb", "generator", "generator_nofb")
CLIP = "walk_0.50"
COMMAND = (0.5, 0.0, 0.0)
LOOP_START = int(round(gen.RAMP / go2.DT))           # 50: the end of the ramp
TERMS = tuple(go2.REWARD_WEIGHTS)                    # the task terms and "torque"


def demo_clip(demos=None, name: str = CLIP) -> np.ndarray:
    """The (T, 24) frames (12 q + 12 qd, qpos order) of clip ``name`` of the demonstration set."""
    demos = demos if demos is not None else go2.load_demos()
    names = [c["name"] for c in demos.meta["clips"]]
    a, b = demos.segments[names.index(name)]
    return demos.frames[a:b].astype(np.float64)


def demo_index(t: int, n_frames: int, loop_start: int = LOOP_START) -> int:
    """Frame of step ``t``: the clip, then its steady part [loop_start, n_frames) looped."""
    if t < n_frames:
        return t
    return loop_start + (t - loop_start) % (n_frames - loop_start)


def obs_q(obs: np.ndarray) -> np.ndarray:
    """Joint positions (N, 12) from observations (N, 48) (the observation's q - q_default, scale 1)."""
    sl = go2.OBS_SLICES["dof_pos"]
    return obs[:, sl] / go2.OBS_SCALES["dof_pos"] + go2.DEFAULT_DOF_POS


class Replay:
    """A controller ``policy(obs) -> actions (N, 12)`` of one of :data:`MODES`; it counts its calls
    (the step index t) and, with a zero command in the observation, holds the default pose."""

    def __init__(self, mode: str, frames: np.ndarray, n: int, k_fb: float = gen.K_FB, blend: float = 1.0):
        if mode not in MODES:
            raise ValueError(f"unknown mode {mode!r}; valid: {', '.join(MODES)}")
        self.mode, self.frames, self.n = mode, frames, n
        self.k_fb = 0.0 if mode in ("open_loop", "generator_nofb") else k_fb
        self.blend = float(blend)                    # actions x blend: the path from standing (0) to it (1)
        self.t = 0
        self.corr = np.zeros((n, 3))                 # the generator's speed integrator, per robot

    def targets(self, obs: np.ndarray) -> np.ndarray:
        """The PD targets (N, 12) this controller asks for at step ``self.t`` (before clipping)."""
        q = obs_q(obs)
        cmd = obs[:, go2.OBS_SLICES["commands"]] / np.asarray(go2.OBS_SCALES["commands"])
        moving = np.hypot(cmd[:, 0], cmd[:, 1]) > 0.1
        if self.mode == "stand":
            q_ref = np.broadcast_to(go2.DEFAULT_DOF_POS, (self.n, 12))
            return np.where(moving[:, None], q_ref, go2.DEFAULT_DOF_POS)
        if self.mode in ("open_loop", "demo_fb"):
            q_ref = np.broadcast_to(self.frames[demo_index(self.t, len(self.frames)), :12], (self.n, 12))
        else:                                        # generator(_nofb): make_go2_demos.replay's q_ref
            time = self.t * go2.DT
            amp = min(1.0, time / gen.RAMP)
            v = np.concatenate([obs[:, 0:2] / go2.OBS_SCALES["lin_vel"],
                                obs[:, 5:6] / go2.OBS_SCALES["ang_vel"]], axis=1)
            q_ref = np.stack([gen.joint_targets(gen.foot_targets(time, cmd[i] + self.corr[i], amp))
                              for i in range(self.n)])
            if amp == 1.0:
                self.corr = np.clip(self.corr + gen.K_SPEED * (cmd - v) * go2.DT, -1.0, 1.0)
        target = q_ref + self.k_fb * (q_ref - q)
        stand = go2.DEFAULT_DOF_POS + self.k_fb * (go2.DEFAULT_DOF_POS - q)
        return np.where(moving[:, None], target, stand)

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        a = self.blend * (self.targets(np.asarray(obs, np.float64)) - go2.DEFAULT_DOF_POS) / go2.ACTION_SCALE
        self.t += 1
        return a


def run_episode(mode: str, robots: int = 8, seconds: float = 20.0, seed: int = 0, randomize: bool = False,
                frames: np.ndarray | None = None, model_options: dict | None = None, record: bool = False,
                blend: float = 1.0, policy=None, command=COMMAND) -> dict:
    """One episode of ``robots`` robots under ``command`` (default (0.5, 0, 0)); a robot that falls is not
    measured after its fall. Returns the means over robots (per step: over the steps before a fall).
    ``mode="policy"`` runs ``policy(obs (N, 48) float32) -> actions (N, 12)`` (e.g. a checkpoint's)."""
    frames = demo_clip() if frames is None else frames
    venv = go2.Go2VecEnv(num_envs=robots, seed=seed, fixed_command=command, domain_randomization=randomize,
                         obs_noise=randomize, backend="rollout", num_threads=1, model_options=model_options)
    if mode == "policy":
        if policy is None:
            raise ValueError("mode 'policy' needs a policy")
        pol = lambda o: blend * np.asarray(policy(np.asarray(o, np.float32)), np.float64)  # noqa: E731
    else:
        pol = Replay(mode, frames, robots, blend=blend)
    obs, _ = venv.reset()
    steps = int(round(seconds / go2.DT))
    alive = np.ones(robots, bool)
    fell = np.zeros(robots, bool)
    n = np.zeros(robots)
    x0 = venv.base_pos()[:, 0].copy()
    x_end = x0.copy()
    sums = {k: np.zeros(robots) for k in TERMS + ("task", "track", "tau", "abs_a", "clipped", "wz2")}
    contact = np.zeros((robots, 4))                    # steps with each foot on the floor (FL FR RL RR)
    vx_sum, vx_n = np.zeros(robots), np.zeros(robots)
    a_max = 0.0
    trace = []
    for t in range(steps):
        a = pol(obs)
        if record:
            trace.append({"targets": go2.DEFAULT_DOF_POS + go2.ACTION_SCALE * np.clip(a, -go2.ACTION_CLIP, go2.ACTION_CLIP)})
        obs, rew, term, trunc, info = venv.step(a)
        m = alive & ~term                              # a step that ends in a fall is not measured
        for k in TERMS:
            sums[k] += np.where(m, info["reward_terms"][k], 0.0)
        sums["task"] += np.where(m, rew, 0.0)
        sums["track"] += np.where(m, info["reward_terms"]["lin_vel_xy"] / (go2.REWARD_WEIGHTS["lin_vel_xy"] * go2.DT), 0.0)
        sums["tau"] += np.where(m, info["energy_abs_torque"], 0.0)
        wz = obs[:, 5] / go2.OBS_SCALES["ang_vel"]      # after the step (a reset robot: not counted)
        sums["wz2"] += np.where(m & ~trunc, wz * wz, 0.0)
        contact += (m & ~trunc)[:, None] * venv.feet_contact()
        sums["abs_a"] += np.where(m, np.abs(a).mean(axis=1), 0.0)
        sums["clipped"] += np.where(m, (np.abs(a) > go2.ACTION_CLIP).mean(axis=1), 0.0)
        a_max = max(a_max, float(np.abs(a[m]).max()) if m.any() else 0.0)
        n += m
        pos = venv.base_pos()[:, 0]
        kept = m & ~trunc                              # an ended episode's robot is reset by now
        x_end = np.where(kept, pos, x_end)
        if t >= LOOP_START:
            vx_sum += np.where(kept, obs[:, 0] / go2.OBS_SCALES["lin_vel"], 0.0)
            vx_n += kept
        if record:
            trace[-1].update(x=pos.copy(), term=term.copy())
        fell |= term & alive
        alive &= ~(term | trunc)
        if not alive.any():
            break
    venv.close()
    c = np.maximum(n, 1)
    out = {"mode": mode, "blend": blend, "randomize": randomize, "robots": robots, "seconds": seconds,
           "falls": int(fell.sum()), "steps": float(n.mean()),
           "distance_m": float(np.mean(x_end - x0)),
           "speed_mps": float(np.mean(vx_sum / np.maximum(vx_n, 1))),
           "tracking": float(np.mean(sums["track"] / c)),
           "task_per_step": float(np.mean(sums["task"] / c)),
           "task_return": float(np.mean(sums["task"])),
           "torque_term_per_step": float(np.mean(sums["torque"] / c)),
           "sum_abs_tau": float(np.mean(sums["tau"] / c)),
           "mean_abs_action": float(np.mean(sums["abs_a"] / c)), "max_abs_action": a_max,
           "clipped_frac": float(np.mean(sums["clipped"] / c)),
           "yaw_rate_rms": float(np.sqrt(np.mean(sums["wz2"] / c))),
           "duty_factor": [float(x) for x in (contact / c[:, None]).mean(axis=0)],  # FL FR RL RR
           "terms": {k: float(np.mean(sums[k] / c)) for k in TERMS}}
    if record:
        out["trace"] = trace
    return out


def run_protocol(mode: str, robots: int = 8, seed: int = 1, frames: np.ndarray | None = None,
                 model_options: dict | None = None, policy=None) -> dict:
    """The walking protocol (envs.go2_protocols.walking, its seed as in run_protocols) on a controller."""
    frames = demo_clip() if frames is None else frames
    cfg = ProtocolConfig(robots=robots, model_options=model_options)
    return walking(policy if mode == "policy" else Replay(mode, frames, robots), cfg, seed)


def load_checkpoint_policy(path: str):
    """(policy, model_options) of a checkpoint of ppo_pegrad_go2.py (its deterministic policy and the
    model it was trained in), as scripts/evaluate.py loads it."""
    import run_harness
    from evaluate import load_policy  # scripts/evaluate.py's: the checkpoint's script's load_policy

    ckpt = run_harness.load_checkpoint(path)  # a one-line error for a missing or unreadable file
    policy = load_policy(ckpt, "cpu")
    return policy, (ckpt.get("env_options") or {}).get("model_options")


def fmt_table(rows: list[dict]) -> str:
    head = ("| controller | DR + noise | falls | dist (m) | speed (m/s) | tracking | task r/step | task return | "
            "Σ|τ|/step | mean \\|a\\| | max \\|a\\| | feet on floor (FL FR RL RR) | " + " | ".join(TERMS) + " |")
    lines = [head, "|" + "---|" * (13 + len(TERMS))]
    for r in rows:
        lines.append(f"| {r['mode']} | {'on' if r['randomize'] else 'off'} | {r['falls']}/{r['robots']} | "
                     f"{r['distance_m']:.2f} | {r['speed_mps']:.3f} | {r['tracking']:.3f} | {r['task_per_step']:.4f} | "
                     f"{r['task_return']:.2f} | {r['sum_abs_tau']:.1f} | {r['mean_abs_action']:.2f} | "
                     f"{r['max_abs_action']:.1f} | {' '.join(f'{x:.2f}' for x in r['duty_factor'])} | " + " | ".join(f"{r['terms'][k]:+.5f}" for k in TERMS) + " |")
    return "\n".join(lines)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--robots", type=int, default=8)
    ap.add_argument("--seconds", type=float, default=20.0, help="episode length (the training episode: 20 s)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--modes", default=",".join(MODES))
    ap.add_argument("--command", default=",".join(str(c) for c in COMMAND),
                    help="vx,vy,wz of the episodes (the walking protocol's 0.5,0,0; the protocol keeps its own)")
    ap.add_argument("--joint-damping", type=float, default=None, help="envs.go2.load_model joint_damping")
    ap.add_argument("--kp", type=float, default=None, help="envs.go2.load_model kp (the PD gain; task: 20)")
    ap.add_argument("--blend", default="0,0.25,0.5,0.75,1",
                    help="the path from standing to --blend-mode: its actions x each factor (DR off); '' skips it")
    ap.add_argument("--blend-mode", default="generator", choices=MODES)
    ap.add_argument("--policy", default=None, help="a ppo_pegrad_go2.py checkpoint (policy_STEP.pt, last.pt): "
                    "one more controller, 'policy', in its own model (its --kp/--joint-damping) unless given here")
    ap.add_argument("--no-protocol", action="store_true", help="skip the walking protocol")
    ap.add_argument("--json", default=None, help="write every number here")
    args = ap.parse_args(argv)
    modes = [m for m in args.modes.split(",") if m]
    opts = {k: v for k, v in (("joint_damping", args.joint_damping), ("kp", args.kp)) if v is not None} or None
    policy = None
    if args.policy:
        policy, ck_opts = load_checkpoint_policy(args.policy)
        opts = opts if opts is not None else ck_opts
        modes.append("policy")
    frames = demo_clip()
    command = tuple(float(c) for c in args.command.split(","))
    rows = [run_episode(m, args.robots, args.seconds, args.seed, dr, frames, opts, policy=policy, command=command)
            for dr in (False, True) for m in modes]
    print(f"command {command} m/s, {args.robots} robots, {args.seconds:g} s episodes, seed {args.seed}"
          + (f", model options {opts}" if opts else "") + (f", policy {args.policy}" if args.policy else ""))
    print(fmt_table(rows))
    path = []
    if args.blend:
        print(f"\nthe path from standing to {args.blend_mode}: its actions x blend (DR and noise off):")
        print("| blend | falls | speed (m/s) | tracking | task r/step | lin_vel_xy | ang_vel_yaw | yaw rate rms (rad/s) | "
              "other task terms | torque term | Σ|τ|/step | mean \\|a\\| |")
        print("|---|---|---|---|---|---|---|---|---|---|---|---|")
        for b in (float(x) for x in args.blend.split(",")):
            r = run_episode(args.blend_mode, args.robots, args.seconds, args.seed, False, frames, opts, blend=b)
            path.append(r)
            t = r["terms"]
            other = r["task_per_step"] - t["lin_vel_xy"] - t["ang_vel_yaw"]
            print(f"| {b:g} | {r['falls']}/{r['robots']} | {r['speed_mps']:.3f} | {r['tracking']:.3f} | "
                  f"{r['task_per_step']:.4f} | {t['lin_vel_xy']:.4f} | {t['ang_vel_yaw']:.4f} | {r['yaw_rate_rms']:.2f} | "
                  f"{other:+.5f} | {t['torque']:+.5f} | {r['sum_abs_tau']:.1f} | {r['mean_abs_action']:.2f} |")
    prot = {}
    if not args.no_protocol:
        print("\nwalking protocol (nominal robot, no noise):")
        print("| controller | success | no fall | dist (m) | speed err | Σ|τ|/step |")
        print("|---|---|---|---|---|---|")
        for m in modes:
            p = prot[m] = run_protocol(m, args.robots, args.seed + 1, frames, opts, policy)
            print(f"| {m} | {p['walk/success']:.2f} | {p['walk/no_fall']:.2f} | {p['walk/distance']:.2f} | "
                  f"{p['walk/speed_error']:.3f} | {p['walk/torque']:.1f} |")
    if args.json:
        Path(args.json).write_text(json.dumps({"episodes": rows, "protocol": prot, "path": path,
                                               "args": vars(args)}, indent=1))


if __name__ == "__main__":
    main()
