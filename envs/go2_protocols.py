"""The Go2 evaluation protocols of the paper (Section 4.2), in simulation, for any policy.

    from envs.go2_protocols import ProtocolConfig, run_protocols, format_protocols
    metrics = run_protocols(policy, ProtocolConfig(robots=8), seed=0)   # policy(obs (N, 48)) -> (N, 12)

Every protocol runs on a :class:`envs.go2.Go2VecEnv` with domain randomisation and observation
noise **off** (the deterministic policy on the nominal robot), ``robots`` robots in parallel:

* standing: zero command; ``stand_burnin_s`` unmeasured, then ``stand_seconds`` measured: mean
  sum|tau| per step, mean mechanical power, success = no fall and the whole window measured (the
  episode clock is restarted after the burn-in, so 20 s fit in one episode);
* walking: command (walk_speed, 0, 0); ``walk_startup_s`` unmeasured, then measured until the base
  covered ``walk_distance`` in x (time limit 2 x distance / speed), then ``walk_slowdown_s`` at zero
  command, unmeasured. Success = no fall, distance covered in time, mean speed within 20 % of the
  command; speed error = |mean v_x - walk_speed| over the measured part;
* return: one full episode per robot with the task's own command sampling.

A robot that falls (its episode ends) is marked failed and no longer measured. Used by
``ppo_pegrad_go2.py`` during training and by ``scripts/evaluate.py`` on any Go2 checkpoint.
"""

from __future__ import annotations

import math
from typing import Optional
from dataclasses import dataclass, fields

import numpy as np

from envs.go2 import Go2VecEnv

#: env options of every evaluation: the nominal robot, no observation noise
EVAL_OPTIONS = {"domain_randomization": False, "obs_noise": False}


@dataclass
class ProtocolFlags:
    """The protocols' settings (``ppo_pegrad_go2.py``'s Args inherits them as flags)."""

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


@dataclass
class ProtocolConfig(ProtocolFlags):
    robots: int = 8
    energy: str = "abs_torque"
    model_options: Optional[dict] = None  # envs.go2.load_model options (e.g. the warp backend's GPU variant)

    @classmethod
    def of(cls, settings: dict, robots: int, energy: str) -> "ProtocolConfig":
        """From any mapping holding the protocol flags (a script's Args as a dict, stored args)."""
        names = {f.name for f in fields(ProtocolFlags)}
        return cls(robots=robots, energy=energy, **{k: v for k, v in settings.items() if k in names})


def eval_env(cfg: ProtocolConfig, seed: int, command) -> Go2VecEnv:
    return Go2VecEnv(num_envs=cfg.robots, seed=seed, energy=cfg.energy, fixed_command=command,
                     model_options=cfg.model_options, **EVAL_OPTIONS)


def standing(policy, cfg: ProtocolConfig, seed: int) -> dict:
    n = cfg.robots
    venv = eval_env(cfg, seed, (0.0, 0.0, 0.0))
    dt = float(venv.dt)
    obs, _ = venv.reset()
    fell = np.zeros(n, bool)        # terminated (fall / base contact) at any time: failure
    measuring = np.ones(n, bool)    # still inside its own episode (a reset ends the measurement)
    tau, powr, cnt = np.zeros(n), np.zeros(n), np.zeros(n)
    burn, meas = int(round(cfg.stand_burnin_s / dt)), int(round(cfg.stand_seconds / dt))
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
    venv.close()
    c = np.maximum(cnt, 1)
    return {"stand/torque": float(np.mean(tau / c)), "stand/power": float(np.mean(powr / c)),
            "stand/success": float(np.mean(~fell & (cnt >= meas)))}


def walking(policy, cfg: ProtocolConfig, seed: int) -> dict:
    n = cfg.robots
    venv = eval_env(cfg, seed, (cfg.walk_speed, 0.0, 0.0))
    dt = float(venv.dt)
    obs, _ = venv.reset()
    fell, measuring, reached = np.zeros(n, bool), np.ones(n, bool), np.zeros(n, bool)
    startup = int(round(cfg.walk_startup_s / dt))
    limit = int(math.ceil(2 * cfg.walk_distance / cfg.walk_speed / dt))
    tau, powr, cnt, x0, dist = np.zeros(n), np.zeros(n), np.zeros(n), np.zeros(n), np.zeros(n)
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
            reached |= m & (dist >= cfg.walk_distance)
        measuring &= ~ended
        if not (measuring & ~reached).any():
            break
    speed = dist / np.maximum(cnt, 1) / dt
    venv.set_command(np.zeros(3))
    for _ in range(int(round(cfg.walk_slowdown_s / dt))):  # slow-down: unmeasured, a fall still fails
        obs, _, term, trunc, info = venv.step(policy(obs))
        fell |= term & measuring
        measuring &= ~(term | trunc)
    venv.close()
    speed_err = np.abs(speed - cfg.walk_speed)
    success = ~fell & reached & (speed_err <= 0.2 * cfg.walk_speed)
    c = np.maximum(cnt, 1)
    return {"walk/torque": float(np.mean(tau / c)), "walk/power": float(np.mean(powr / c)),
            "walk/success": float(success.mean()), "walk/no_fall": float(np.mean(~fell)),
            "walk/distance": float(np.mean(np.clip(dist, 0.0, cfg.walk_distance))),
            "walk/speed_error": float(np.mean(speed_err))}


def episode_return(policy, cfg: ProtocolConfig, seed: int) -> dict:
    n = cfg.robots
    venv = eval_env(cfg, seed, None)
    obs, _ = venv.reset()
    got = np.zeros(n, bool)
    ret, length, energy = np.zeros(n), np.zeros(n), np.zeros(n)
    while not got.all():
        obs, _, _, _, info = venv.step(policy(obs))
        new = info["_episode"] & ~got
        ret[new] = info["episode"]["r"][new]
        length[new] = info["episode"]["l"][new]
        energy[new] = info["episode"]["e"][new]
        got |= new
    venv.close()
    return {"return": float(ret.mean()), "length": float(length.mean()), "energy": float(energy.mean()),
            "energy_per_step": float(np.mean(energy / np.maximum(length, 1)))}


def run_protocols(policy, cfg: ProtocolConfig, seed: int, with_return: bool = True) -> dict:
    """Standing (seed), walking (seed + 1) and, if asked, return (seed + 2): flat metrics."""
    out = {**standing(policy, cfg, seed), **walking(policy, cfg, seed + 1)}
    if with_return:
        out.update(episode_return(policy, cfg, seed + 2))
    return out


def format_protocols(m: dict, step: int | None = None) -> str:
    rows = [("standing", m["stand/torque"], m["stand/power"], f"{m['stand/success']:.2f}", "-", "-"),
            ("walking", m["walk/torque"], m["walk/power"], f"{m['walk/success']:.2f}",
             f"{m['walk/distance']:.2f}", f"{m['walk/speed_error']:.3f}")]
    s = []
    if "return" in m:
        at = f" at step {step}" if step is not None else ""
        s.append(f"evaluation{at}: return {m['return']:.2f}, length {m['length']:.0f}, "
                 f"energy/step {m['energy_per_step']:.2f}")
    s += [f"{'protocol':<9} | {'sum|tau| (Nm)':>13} | {'power (W)':>9} | {'success':>7} | {'dist (m)':>8} | "
          f"{'speed err':>9}", "-" * 72]
    s += [f"{r[0]:<9} | {r[1]:>13.3f} | {r[2]:>9.3f} | {r[3]:>7} | {r[4]:>8} | {r[5]:>9}" for r in rows]
    return "\n".join(s)
