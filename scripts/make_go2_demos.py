"""Make the Go2 AMP demonstration set without the robot: a trotting-gait generator replayed in MuJoCo.

    python scripts/make_go2_demos.py                      # writes envs/assets/go2/go2_demos.npz
    python scripts/make_go2_demos.py --out /tmp/demos.npz --seconds 8

Reference motion: diagonal leg pairs (FL+RR, FR+RL) in antiphase (trot), gait period 0.35 s,
duty factor 0.5; each foot follows, in its hip frame, a straight stance line against the walking
direction and a swing arc (smooth cycloid-like profile) 0.12 m high in the reference, which the
soft PD turns into a realised swing clearance of about 0.08 m above the floor (recorded per clip
in the metadata, tested); the step length is
the commanded speed (plus a slow speed integrator, ``K_SPEED``, so that the replay reaches the
commanded speed) times the stance time; analytic leg IK with the Go2 link lengths (hip offset
0.0955, thigh 0.213, calf 0.213) turns foot positions into reference joint angles ``q_ref``.

Replay: through the SaW task's own PD controller (Kp 20, Kd 0.5, clipped torques, 0.005 s x 4
substeps) in ``envs.go2``, domain randomisation and observation noise off. Kp 20 alone sags far
from ``q_ref`` under the robot's weight (the feet would never leave the ground), so the generator
acts like a policy would: each 50 Hz step it sends the target ``q_ref + K_FB (q_ref - q)`` from the
measured joint angles ``q``. The reached joint positions and velocities are recorded at 50 Hz, so
the frames are physically consistent and reachable by a policy with the task's action space.
Standing = the default pose held the same way. Walking clips start from standing and ramp the step
length up over the first second; one clip ramps back down to standing. Turning: each stance foot
moves against ``v + wz x r`` (``r`` its position from the base centre).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from envs import go2  # noqa: E402

HIP_OFFSET = 0.0955   # hip (abduction) axis -> thigh joint, lateral
THIGH = 0.213
CALF = 0.213
PERIOD = 0.35         # s, one gait cycle (about 2.9 Hz)
DUTY = 0.5
CLEARANCE = 0.12      # m, swing height of the reference; the PD lags it: realised foot clearance ~0.08 m
K_FB = 3.0            # joint-space feedback of the replay (target = q_ref + K_FB (q_ref - q))
K_SPEED = 3.0         # 1/s, integrator on the speed error that lengthens/shortens the steps
RAMP = 1.0            # s, step length ramp-up at the start of a walking clip
SIDE = np.array([1.0, -1.0, 1.0, -1.0])          # FL, FR, RL, RR: left legs +y
HIP_XY = np.array([[0.1934, 0.0465], [0.1934, -0.0465], [-0.1934, 0.0465], [-0.1934, -0.0465]])  # in the base
PHASE = np.array([0.0, 0.5, 0.5, 0.0])           # FL+RR together, FR+RL half a cycle later
#: (name, (vx, vy, wz), stop_at) clips: standing, walking at several speeds and directions, turning,
#: and walking that comes back to standing at ``stop_at`` seconds
CLIPS = (("stand", (0.0, 0.0, 0.0), None),
         ("walk_0.50", (0.5, 0.0, 0.0), None), ("walk_0.25", (0.25, 0.0, 0.0), None),
         ("walk_0.75", (0.75, 0.0, 0.0), None), ("walk_back_0.30", (-0.3, 0.0, 0.0), None),
         ("walk_left_0.30", (0.0, 0.3, 0.0), None), ("walk_right_0.30", (0.0, -0.3, 0.0), None),
         ("turn_left_0.50", (0.0, 0.0, 0.5), None), ("turn_right_0.50", (0.0, 0.0, -0.5), None),
         ("walk_0.50_turn_0.30", (0.5, 0.0, 0.3), None), ("walk_0.50_then_stand", (0.5, 0.0, 0.0), 4.0))


# ------------------------------------------------------------------ leg kinematics (hip frame)
def leg_fk(q: np.ndarray, side: float) -> np.ndarray:
    """Foot position in the hip body frame for joints q = (abduction, thigh, calf) (..., 3)."""
    q1, q2, q3 = q[..., 0], q[..., 1], q[..., 2]
    x = -THIGH * np.sin(q2) - CALF * np.sin(q2 + q3)
    zs = -THIGH * np.cos(q2) - CALF * np.cos(q2 + q3)
    d = side * HIP_OFFSET
    y = d * np.cos(q1) - zs * np.sin(q1)
    z = d * np.sin(q1) + zs * np.cos(q1)
    return np.stack([x, y, z], axis=-1)


def leg_ik(p: np.ndarray, side: float) -> np.ndarray:
    """Joint angles (abduction, thigh, calf) putting the foot at ``p`` (hip frame); knee bent back."""
    x, y, z = p[..., 0], p[..., 1], p[..., 2]
    d = side * HIP_OFFSET
    zs = -np.sqrt(np.maximum(y * y + z * z - d * d, 1e-9))
    q1 = np.arctan2(z, y) - np.arctan2(zs, d)
    q1 = (q1 + np.pi) % (2 * np.pi) - np.pi
    u, w = -x, -zs
    c3 = np.clip((u * u + w * w - THIGH**2 - CALF**2) / (2 * THIGH * CALF), -1.0, 1.0)
    q3 = -np.arccos(c3)
    q2 = np.arctan2(u, w) - np.arctan2(CALF * np.sin(q3), THIGH + CALF * np.cos(q3))
    return np.stack([q1, q2, q3], axis=-1)


NEUTRAL = np.stack([leg_fk(go2.DEFAULT_DOF_POS[3 * k:3 * k + 3], SIDE[k]) for k in range(4)])  # (4, 3)


def foot_targets(t: float, cmd, amp: float) -> np.ndarray:
    """Foot positions (4, 3) in the hip frames at time ``t`` for command (vx, vy, wz), amplitude ``amp``.

    During stance a foot moves against the base motion, ``-(v + wz x r)`` with ``r`` its nominal
    position from the base centre, for the stance time; the swing brings it forward again."""
    vx, vy, wz = cmd
    t_stance = DUTY * PERIOD
    feet = NEUTRAL.copy()
    for k in range(4):
        r = HIP_XY[k] + NEUTRAL[k, :2]
        step = amp * np.array([vx - wz * r[1], vy + wz * r[0]]) * t_stance   # travel during stance
        s = ((t / PERIOD) + PHASE[k]) % 1.0
        if s < DUTY:                                     # stance: +step/2 -> -step/2
            f = s / DUTY
            xy = step * (0.5 - f)
            dz = 0.0
        else:                                            # swing: -step/2 -> +step/2, lifted
            f = (s - DUTY) / (1.0 - DUTY)
            g = f - np.sin(2 * np.pi * f) / (2 * np.pi)  # smooth 0 -> 1, zero velocity at both ends
            xy = step * (g - 0.5)
            dz = CLEARANCE * amp * 0.5 * (1 - np.cos(2 * np.pi * f))
        feet[k, 0] += xy[0]
        feet[k, 1] += xy[1]
        feet[k, 2] += dz
    return feet


def joint_targets(feet: np.ndarray) -> np.ndarray:
    """(4, 3) hip-frame foot positions -> (12,) joint targets, qpos order."""
    return np.concatenate([leg_ik(feet[k], SIDE[k]) for k in range(4)])


# ------------------------------------------------------------------ replay through the task's PD
def replay(cmd, seconds: float, seed: int = 0, env=None, stop_at: float | None = None):
    """Replay the generator for ``cmd`` in the SaW env (from standing; with ``stop_at``, back to
    standing from that time on); returns (frames (T, 24), base-frame velocities (T, 3) = vx, vy, wz,
    terminated flag, reward terms summed over the clip, foot sphere bottom heights (T, 4))."""
    cmd = np.asarray(cmd, dtype=np.float64)
    env = env or go2.make("saw", seed=seed, fixed_command=cmd, domain_randomization=False, obs_noise=False)
    env.reset(seed=seed)
    walking = bool(np.any(cmd != 0))
    frames, vels, feet_z = [], [], []
    terms_sum: dict = {}
    foot_geoms = env.unwrapped.sim.layout.foot_geoms
    n = int(round(seconds / go2.DT))
    corr = np.zeros(3)
    terminated = False
    q = env.unwrapped._task.amp_obs()[0, :12].astype(np.float64)
    for i in range(n):
        t = i * go2.DT
        stop = 1.0 if stop_at is None else float(np.clip(1.0 - (t - stop_at) / RAMP, 0.0, 1.0))
        if walking and stop > 0:
            amp = min(1.0, t / RAMP) * stop
            q_ref = joint_targets(foot_targets(t, (cmd + corr) * stop, amp))
        else:
            q_ref = go2.DEFAULT_DOF_POS
        if stop_at is not None:
            env.unwrapped.set_command(cmd * stop)
        target = q_ref + K_FB * (q_ref - q)
        action = (target - go2.DEFAULT_DOF_POS) / go2.ACTION_SCALE
        _, _, term, trunc, info = env.step(action)
        frames.append(info["amp_obs"])
        q = info["amp_obs"][:12].astype(np.float64)
        sim = env.unwrapped.sim
        rot = go2.quat_to_mat(sim.qpos[:, 3:7])[0]
        v = np.array([*(rot.T @ sim.qvel[0, :3])[:2], sim.qvel[0, 5]])
        vels.append(v)
        d = sim.data(0)
        feet_z.append(d.geom_xpos[foot_geoms, 2] - sim.model(0).geom_size[foot_geoms, 0])
        if walking and stop == 1.0:
            corr = np.clip(corr + K_SPEED * (cmd - v) * go2.DT, -1.0, 1.0)
        for k, val in info["reward_terms"].items():
            terms_sum[k] = terms_sum.get(k, 0.0) + val
        if term or trunc:
            terminated = bool(term)
            break
    return np.asarray(frames, np.float32), np.asarray(vels), terminated, terms_sum, np.asarray(feet_z)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", default=str(go2.DEMO_PATH))
    ap.add_argument("--seconds", type=float, default=8.0, help="length of each clip")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)

    frames, segments, clips = [], [], []
    start = 0
    for name, cmd, stop_at in CLIPS:
        f, v, term, _, fz = replay(cmd, args.seconds, seed=args.seed, stop_at=stop_at)
        if term:
            raise RuntimeError(f"clip {name}: the robot fell during the replay")
        settle = int(round(RAMP / go2.DT)) + 25          # speed after the ramp and half a second
        vmean = v[settle:].mean(axis=0) if len(v) > settle else v.mean(axis=0)
        frames.append(f)
        segments.append((start, start + len(f)))
        if stop_at is not None:
            vmean = v[settle:int(stop_at / go2.DT)].mean(axis=0)
        clips.append({"name": name, "command": list(cmd), "stop_at_s": stop_at, "frames": len(f),
                      "mean_base_vel_xy_yaw": [round(float(x), 4) for x in vmean],
                      "foot_clearance_m": round(float(fz[settle:].max(axis=0).mean()), 4)})
        start += len(f)
        print(f"{name:22s} cmd={cmd} frames={len(f)} mean (vx, vy, wz) after ramp={vmean.round(3)} "
              f"foot clearance {fz[settle:].max(axis=0).mean():.3f} m")
    frames = np.concatenate(frames)
    meta = {
        "rate": 50, "joint_order": list(go2.JOINT_NAMES), "layout": "12 joint positions (rad) + 12 joint velocities (rad/s)",
        "how": ("trotting-gait generator (diagonal pairs in antiphase, period %.2f s, duty %.2f, reference swing "
                "height %.2f m (realised clearance in 'clips'), speed integrator %.1f 1/s, analytic IK hip offset %.4f thigh %.3f calf %.3f) replayed through "
                "the go2-saw PD controller (Kp %g, Kd %g, action scale %g, sim dt %g x %d) in MuJoCo with 50 Hz "
                "targets q_ref + %.1f (q_ref - q), domain randomisation and noise off; standing = default pose held "
                "the same way; clips: see 'clips'") % (PERIOD, DUTY, CLEARANCE, K_SPEED, HIP_OFFSET, THIGH, CALF, go2.KP, go2.KD,
                                   go2.ACTION_SCALE, go2.SIM_DT, go2.DECIMATION, K_FB),
        "script": "scripts/make_go2_demos.py", "seed": args.seed, "seconds_per_clip": args.seconds,
        "clips": clips,
    }
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(out, frames=frames.astype(np.float32), rate=np.int64(50),
                        joint_order=np.array(go2.JOINT_NAMES), segments=np.array(segments, dtype=np.int64),
                        meta=np.array(json.dumps(meta)))
    print(f"wrote {out}: {frames.shape[0]} frames x {frames.shape[1]} ({out.stat().st_size / 1024:.0f} KiB)")


if __name__ == "__main__":
    main()
