"""HumanoidBench-style Unitree H1 tasks with torque control: ``h1-stand``, ``h1-walk``,
``h1-run``, ``h1-sit_simple``.

    import envs
    env = envs.make_env("h1-walk", seed=0)                    # reward without small_control
    env = envs.make_env("h1-walk", seed=0, small_control=True)  # HumanoidBench's reward (Base)

The tasks, rewards and terminations are HumanoidBench's (Sferrazza et al. 2024, MIT);
the robot is Unitree's H1 model (BSD-3) driven by its 19 motors directly
(``envs/assets/h1/h1.xml``; ``h1_sit_simple.xml`` adds the chair).

Simulation
    timestep 0.002 s, Newton solver (100 iterations, 50 line-search iterations),
    frame skip 10, so one env step is 0.02 s (50 Hz); episodes are truncated
    after 1000 steps (20 s).

Reset
    the keyframe ``home`` (pelvis at z 0.98, knees bent 0.8, hips and ankles -0.4)
    plus uniform(-0.01, 0.01) noise on every qpos entry, drawn from the env's
    gymnasium ``np_random``; the pelvis quaternion is then renormalised; zero qvel.

Action (19,)
    ``Box(-1, 1)``, mapped linearly onto each motor's torque range (``ctrl =
    a * limit``, limits in :data:`TORQUE_LIMITS`, N m), clipped to [-1, 1] first.
    The actuator order is the joint order of :data:`JOINT_NAMES`.

Observation (51,) ``float32`` = qpos (26) ++ qvel (25):

    ========  ============================================  =================================
    index     content                                       constant
    ========  ============================================  =================================
    0, 1, 2   pelvis x, y, z (world, m)                     OBS_PELVIS_X/_Y/_Z, OBS_PELVIS_POS
    3:7       pelvis orientation quaternion (w, x, y, z)    OBS_PELVIS_QUAT
    7:26      the 19 joint angles, JOINT_NAMES order (rad)  OBS_JOINT_POS
    26:29     pelvis linear velocity (world frame, m/s)     OBS_PELVIS_LINVEL
    29:32     pelvis angular velocity (pelvis frame, rad/s) OBS_PELVIS_ANGVEL
    32:51     the 19 joint velocities (rad/s)               OBS_JOINT_VEL
    ========  ============================================  =================================

Reward (HumanoidBench's formulas, ``tol`` = ``dm_control.utils.rewards.tolerance``)
    * ``standing = tol(head_z, (1.65, inf), margin=1.65/4)`` (gaussian), head = site
      0.7 m above the torso link origin;
    * ``upright = tol(torso_zz, (0.9, inf), margin=1.9, sigmoid="linear", value_at_margin=0)``,
      ``torso_zz`` = world z component of the torso link's z axis;
    * ``dont_move = mean(tol(com_vel[x, y], margin=2))``; ``move = (5 tol(com_vel_x,
      (speed, inf), margin=speed, sigmoid="linear", value_at_margin=0) + 1) / 6``
      with speed 1 (walk) or 5 (run); ``com_vel`` = the pelvis ``subtreelinvel``
      sensor (whole-robot centre-of-mass velocity, world frame);
    * ``small_control = (4 + mean(tol(actuator_force, margin=10, sigmoid="quadratic",
      value_at_margin=0))) / 5`` in [0.8, 1];
    * sit_simple: ``sitting = tol(pelvis_z, (0.68, 0.72), margin=0.2)``, ``on_chair =
      tol(x - chair_x, (-0.19, 0.19), margin=0.2) * tol(y - chair_y, margin=0.1)``
      (pelvis x, y), ``seat = 0.5 sitting + 0.5 on_chair``, ``posture =
      tol(head_z - imu_z, (0.35, 0.45), margin=0.3)``, ``upright`` with bounds
      (0.95, inf) and margin 0.9.

    ============ ====================================================
    task         reward = product of
    ============ ====================================================
    stand        standing, upright, dont_move
    walk, run    standing, upright, move
    sit_simple   seat, upright, posture, dont_move
    ============ ====================================================

    times ``small_control`` only with ``small_control=True`` (HumanoidBench's own
    reward, the paper's ``Base``); by default it is left out because the
    multi-objective methods optimise the energy themselves. The factor names of the
    product are ``env.unwrapped.reward_factors``.

Termination
    pelvis z (``qpos[2]``) < 0.2 m (stand, walk, run) or < 0.5 m (sit_simple).

``info`` of every step
    * ``energy``, ``energy_abs_torque``, ``energy_mech_power``: :class:`envs.energy.EnergyMeter`
      read once per step, fed after every physics substep;
    * ``reward_terms``: dict of every factor above (``standing``, ``upright``,
      ``move`` or ``dont_move``, ``sitting``, ``on_chair``, ``seat``, ``posture``
      and always ``small_control``, whether or not it is in the reward);
    * ``reward_hb``: HumanoidBench's full reward (with ``small_control``) whatever
      the option, to compare returns with HumanoidBench's success bars
      (:data:`SUCCESS_BARS`);
    * ``physics_unstable`` (only when true): MuJoCo detected a divergence and reset
      the state, or the action was not finite (it is then not simulated); the step ends
      the episode (``terminated``) with reward 0, as in every env of the package.

Everything the reward reads (site positions, torso orientation, COM velocity) is
evaluated at the state the observation shows: the physics substeps are run with
dm_control's ``mj_step2 / mj_step / mj_step1`` pattern, which gives the same
trajectory as plain ``mj_step`` calls but leaves the kinematics and sensors
up to date after the last substep (HumanoidBench reads them one substep stale).
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")  # headless default; users can override

from pathlib import Path

import gymnasium as gym
import mujoco
import numpy as np
from dm_control.utils import rewards

from envs.energy import EnergyMeter
from envs.errors import EnvError

__all__ = [
    "ASSETS", "CONTROL_DT", "EPISODE_STEPS", "FRAME_SKIP", "JOINT_NAMES", "OBS_DIM", "SUCCESS_BARS",
    "TASKS", "TORQUE_LIMITS", "H1Env", "make", "reward_terms",
]

TASKS = ("stand", "walk", "run", "sit_simple")
ASSETS = Path(__file__).resolve().parent / "assets" / "h1"
_MODEL_FILES = {"stand": "h1.xml", "walk": "h1.xml", "run": "h1.xml", "sit_simple": "h1_sit_simple.xml"}

TIMESTEP = 0.002
FRAME_SKIP = 10
CONTROL_DT = TIMESTEP * FRAME_SKIP
EPISODE_STEPS = 1000
RESET_NOISE = 0.01

STAND_HEIGHT = 1.65
MOVE_SPEED = {"walk": 1.0, "run": 5.0}
TERMINATION_HEIGHT = {"stand": 0.2, "walk": 0.2, "run": 0.2, "sit_simple": 0.5}
SUCCESS_BARS = {"stand": 800.0, "walk": 700.0, "run": 700.0, "sit_simple": 750.0}
REWARD_FACTORS = {
    "stand": ("standing", "upright", "dont_move"),
    "walk": ("standing", "upright", "move"),
    "run": ("standing", "upright", "move"),
    "sit_simple": ("seat", "upright", "posture", "dont_move"),
}

#: actuated joints in qpos / qvel / actuator order
JOINT_NAMES = (
    "left_hip_yaw", "left_hip_roll", "left_hip_pitch", "left_knee", "left_ankle",
    "right_hip_yaw", "right_hip_roll", "right_hip_pitch", "right_knee", "right_ankle",
    "torso",
    "left_shoulder_pitch", "left_shoulder_roll", "left_shoulder_yaw", "left_elbow",
    "right_shoulder_pitch", "right_shoulder_roll", "right_shoulder_yaw", "right_elbow",
)
#: motor torque limits (N m), JOINT_NAMES order (Unitree's model)
TORQUE_LIMITS = np.array(
    [200, 200, 200, 300, 40] * 2 + [200] + [40, 40, 18, 18] * 2, dtype=np.float64)

NQ, NV, NU = 26, 25, 19
OBS_DIM = NQ + NV
OBS_PELVIS_X, OBS_PELVIS_Y, OBS_PELVIS_Z = 0, 1, 2
OBS_PELVIS_POS = slice(0, 3)
OBS_PELVIS_QUAT = slice(3, 7)
OBS_JOINT_POS = slice(7, 26)
OBS_PELVIS_LINVEL = slice(26, 29)
OBS_PELVIS_ANGVEL = slice(29, 32)
OBS_JOINT_VEL = slice(32, 51)

_OPTIONS = ("small_control", "render_mode", "render_size", "camera")


def _error(msg: str) -> Exception:
    return EnvError(msg)


# ---------------------------------------------------------------------------- reward
def _small_control(actuator_force) -> float:
    tol = rewards.tolerance(np.asarray(actuator_force, dtype=np.float64), margin=10,
                            value_at_margin=0, sigmoid="quadratic")
    return float((4.0 + tol.mean()) / 5.0)


def _dont_move(com_vel) -> float:
    return float(rewards.tolerance(np.asarray(com_vel[:2], dtype=np.float64), margin=2).mean())


def reward_terms(task: str, *, head_z: float, torso_zz: float, com_vel, actuator_force,
                 pelvis_pos=None, chair_xy=None, imu_z=None) -> dict:
    """Every reward factor of ``task`` from the quantities HumanoidBench reads.

    ``com_vel``: world-frame COM velocity (3,); ``actuator_force`` (19,);
    sit_simple also needs ``pelvis_pos`` (3,), ``chair_xy`` (2,) and ``imu_z``.
    Returns a dict of floats with ``small_control`` always included.
    """
    terms = {"small_control": _small_control(actuator_force)}
    if task == "sit_simple":
        x, y, z = (float(v) for v in pelvis_pos)
        terms["sitting"] = float(rewards.tolerance(z, bounds=(0.68, 0.72), margin=0.2))
        terms["on_chair"] = float(
            rewards.tolerance(x - chair_xy[0], bounds=(-0.19, 0.19), margin=0.2)
            * rewards.tolerance(y - chair_xy[1], margin=0.1))
        terms["seat"] = 0.5 * terms["sitting"] + 0.5 * terms["on_chair"]
        terms["posture"] = float(rewards.tolerance(head_z - imu_z, bounds=(0.35, 0.45), margin=0.3))
        terms["upright"] = float(rewards.tolerance(torso_zz, bounds=(0.95, float("inf")), sigmoid="linear",
                                                   margin=0.9, value_at_margin=0))
        terms["dont_move"] = _dont_move(com_vel)
        return terms
    terms["standing"] = float(rewards.tolerance(head_z, bounds=(STAND_HEIGHT, float("inf")),
                                                margin=STAND_HEIGHT / 4))
    terms["upright"] = float(rewards.tolerance(torso_zz, bounds=(0.9, float("inf")), sigmoid="linear",
                                               margin=1.9, value_at_margin=0))
    if task == "stand":
        terms["dont_move"] = _dont_move(com_vel)
    elif task in MOVE_SPEED:
        speed = MOVE_SPEED[task]
        move = rewards.tolerance(float(com_vel[0]), bounds=(speed, float("inf")), margin=speed,
                                 value_at_margin=0, sigmoid="linear")
        terms["move"] = float((5.0 * move + 1.0) / 6.0)
    else:
        raise _error(f"unknown H1 task {task!r}; valid choices: {', '.join(TASKS)}")
    return terms


# ---------------------------------------------------------------------------- env
class H1Env(gym.Env):
    """One H1 task; see the module docstring for spaces, reward and ``info``."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": int(round(1.0 / CONTROL_DT))}

    def __init__(self, task: str, seed: int | None = 0, energy: str = "abs_torque", energy_weights=None,
                 small_control: bool = False, render_mode: str | None = None,
                 render_size: tuple[int, int] = (240, 320), camera: str | int = "track"):
        if task not in TASKS:
            raise _error(f"unknown H1 task {task!r}; valid choices: {', '.join(TASKS)}")
        if render_mode not in (None, "rgb_array"):
            raise _error(f"unknown render_mode {render_mode!r}; valid choices: None, 'rgb_array'")
        if not isinstance(small_control, (bool, np.bool_)):
            raise _error(f"small_control must be True or False, got {small_control!r}")
        self.task = task
        self.spec_id = f"h1-{task}"
        self.small_control = bool(small_control)
        self.reward_factors = (("small_control",) if self.small_control else ()) + REWARD_FACTORS[task]
        self.model = mujoco.MjModel.from_xml_path(str(ASSETS / _MODEL_FILES[task]))
        self.data = mujoco.MjData(self.model)
        m = self.model
        assert (m.nq, m.nv, m.nu) == (NQ, NV, NU), (m.nq, m.nv, m.nu)

        self._key = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_KEY, "home")
        self._head = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "head")
        self._imu = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "imu")
        self._torso = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "torso_link")
        sid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SENSOR, "pelvis_subtreelinvel")
        self._com_vel = slice(int(m.sensor_adr[sid]), int(m.sensor_adr[sid]) + 3)
        self._chair = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "chair") if task == "sit_simple" else -1

        low, high = m.actuator_ctrlrange[:, 0].copy(), m.actuator_ctrlrange[:, 1].copy()
        self._act_mid = (high + low) / 2.0
        self._act_scale = (high - low) / 2.0
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (OBS_DIM,), np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (NU,), np.float32)

        self.meter = EnergyMeter(NU, energy, energy_weights, gear=m.actuator_gear[:, 0].copy())
        self.render_mode = render_mode
        self._render_size = tuple(render_size)
        self._camera = camera
        self._renderer = None
        self._seed = seed
        self._steps = 0
        self._warnings = 0
        self._term_height = TERMINATION_HEIGHT[task]
        self._move_speed = MOVE_SPEED.get(task, 0.0)
        mujoco.mj_resetDataKeyframe(m, self.data, self._key)
        mujoco.mj_forward(m, self.data)

    # ------------------------------------------------------------------ helpers
    @property
    def control_dt(self) -> float:
        return CONTROL_DT

    def _obs(self) -> np.ndarray:
        return np.concatenate([self.data.qpos, self.data.qvel]).astype(np.float32)

    def head_height(self) -> float:
        return float(self.data.site_xpos[self._head, 2])

    def torso_upright(self) -> float:
        return float(self.data.xmat[self._torso, 8])

    def com_velocity(self) -> np.ndarray:
        return self.data.sensordata[self._com_vel].copy()

    def reward_terms(self) -> dict:
        """All reward factors at the current (forward-computed) state."""
        d = self.data
        kw = {}
        if self.task == "sit_simple":
            kw = dict(pelvis_pos=d.qpos[:3], chair_xy=d.xpos[self._chair, :2], imu_z=float(d.site_xpos[self._imu, 2]))
        return reward_terms(self.task, head_z=self.head_height(), torso_zz=self.torso_upright(),
                            com_vel=self.com_velocity(), actuator_force=d.actuator_force, **kw)

    def _reward(self, terms: dict) -> tuple[float, float]:
        r = 1.0
        for name in REWARD_FACTORS[self.task]:
            r *= terms[name]
        full = r * terms["small_control"]
        return (full if self.small_control else r), full

    # ------------------------------------------------------------------ API
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        if seed is None and self._seed is not None:
            seed, self._seed = self._seed, None  # the constructor's seed governs the first episode
        super().reset(seed=seed)
        m, d = self.model, self.data
        mujoco.mj_resetDataKeyframe(m, d, self._key)
        d.qpos[:] = d.qpos + self.np_random.uniform(-RESET_NOISE, RESET_NOISE, size=m.nq)
        d.qpos[3:7] /= np.linalg.norm(d.qpos[3:7])
        d.qvel[:] = 0.0
        mujoco.mj_forward(m, d)
        self._steps = 0
        self._warnings = self._warning_count()
        self.meter.reset()
        return self._obs(), {}

    def _warning_count(self) -> int:
        return int(self.data.warning.number.sum())

    def step(self, action):
        a = np.asarray(action, dtype=np.float64)
        if a.shape != (NU,):
            raise _error(f"action must have shape ({NU},), got {a.shape}")
        m, d, meter = self.model, self.data, self.meter
        if not np.all(np.isfinite(a)):  # never handed to MuJoCo: the episode ends as on a divergence
            meter.reset()
            info = {**meter.read(), "physics_unstable": True}
            self._steps += 1
            return np.nan_to_num(self._obs(), nan=0.0, posinf=0.0, neginf=0.0), 0.0, True, False, info
        d.ctrl[:] = self._act_mid + self._act_scale * np.clip(a, -1.0, 1.0)
        # dm_control's pattern: the same trajectory as FRAME_SKIP mj_step calls, but the
        # final mj_step1 leaves positions, velocities and sensors computed for the new state.
        mujoco.mj_step2(m, d)
        meter.add(d.actuator_force, d.actuator_velocity)
        for _ in range(FRAME_SKIP - 1):
            mujoco.mj_step(m, d)
            meter.add(d.actuator_force, d.actuator_velocity)
        mujoco.mj_step1(m, d)
        self._steps += 1

        info = meter.read()
        terms = self.reward_terms()
        reward, full = self._reward(terms)
        info["reward_terms"] = terms
        info["reward_hb"] = full
        obs = self._obs()
        terminated = bool(d.qpos[2] < self._term_height)
        warnings = self._warning_count()
        if warnings != self._warnings or not np.all(np.isfinite(obs)):
            # MuJoCo detected a divergence (and reset the state) or the state is not finite.
            self._warnings = warnings
            info["physics_unstable"] = True
            terminated = True
            obs = np.nan_to_num(obs, nan=0.0, posinf=0.0, neginf=0.0)
            reward = info["reward_hb"] = 0.0  # no reward for a step that did not simulate
        truncated = (not terminated) and self._steps >= EPISODE_STEPS
        return obs, float(reward), terminated, truncated, info

    def render(self):
        if self.render_mode is None:
            gym.logger.warn("render() called with render_mode=None; pass render_mode='rgb_array' to make()")
            return None
        if self._renderer is None:
            h, w = self._render_size
            self._renderer = mujoco.Renderer(self.model, height=h, width=w)
        self._renderer.update_scene(self.data, camera=self._camera)
        return self._renderer.render()

    def close(self):
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None


def make(task: str, seed: int | None = 0, energy: str = "abs_torque", energy_weights=None,
         small_control: bool = False, render_mode: str | None = None, **kw) -> gym.Env:
    """Build the H1 task ``task`` (one of :data:`TASKS`).

    Options: ``small_control`` (keep HumanoidBench's control factor in the reward),
    ``render_mode`` (``None`` or ``"rgb_array"``), ``render_size`` ((h, w), default
    (240, 320)), ``camera`` (camera name or id, default the tracking camera ``"track"``).
    """
    unknown = sorted(set(kw) - set(_OPTIONS))
    if unknown:
        raise _error(f"unknown option(s) {', '.join(map(repr, unknown))} for h1-{task}; "
                     f"valid options: {', '.join(_OPTIONS)}")
    return H1Env(task, seed=seed, energy=energy, energy_weights=energy_weights,
                 small_control=small_control, render_mode=render_mode, **kw)
