"""Unitree Go2 standing-and-walking (SaW) velocity task on C MuJoCo, single and batched, and the
factory of the batched env on every backend.

    from envs.go2 import make, make_vec_env, load_demos
    env = make("saw", seed=0)                          # one gymnasium.Env (make_env("go2-saw") wraps it)
    venv = make_vec_env(num_envs=64, seed=0)           # a gymnasium.vector.VectorEnv (PPO): Go2VecEnv
    venv = make_vec_env(num_envs=4096, seed=0, backend="warp", device="cuda")   # MuJoCo Warp
    obs, info = venv.reset()                           # (N, 48) float32
    obs, reward, terminated, truncated, info = venv.step(actions)   # actions (N, 12)

The task itself (model, observation, commands, rewards, terminations, randomisation, energy)
and its constants are in :mod:`envs.go2_task`, which every backend imports; this module
re-exports them (``go2.DT``, ``go2.load_model``, ...).

Simulation core: one compiled MjModel (one per env with domain randomisation), N states.
Two C backends step them, with identical results (tested bit-for-bit): ``"rollout"``
(``mujoco.rollout``, C loop over the substeps, threads across envs; the default) and
``"loop"`` (a Python loop of ``mj_step`` over N MjData; used by the single env). The
constraint solver's warm start is cleared at the start of each policy step in both
(``mujoco.rollout`` starts from a zero warm start; results differ from a carried warm start
only within the solver tolerance).
"""

from __future__ import annotations

import copy
import os

os.environ.setdefault("MUJOCO_GL", "egl")  # headless default; users can override

from pathlib import Path

import gymnasium as gym
import mujoco
from mujoco import rollout as mj_rollout
import numpy as np

from envs.energy import EnergyMeter, check_energy_mode, check_energy_weights
from envs.errors import EnvError
# the task, shared with the MuJoCo Warp backend; every name re-exported (envs.go2 is the Go2 module callers import)
from envs.go2_task import (  # noqa: F401
    ACT_DIM, ACT_TO_QPOS, ACTION_CLIP, ACTION_SCALE, ACTUATOR_NAMES, AIR_TIME_COMMAND_MIN, AIR_TIME_THRESHOLD,
    AMP_OBS_DIM, ASSET_DIR, BASE_GEOMS, BASE_MASS_ADD, check_fixed_command, check_num_envs, COMMAND_RANGES,
    COMMAND_RESAMPLE_STEPS, CONTACT_FORCE_MIN, CONTACT_SETS, DECIMATION, DEFAULT_DOF_POS, DT, EPISODE_SECONDS,
    FOOT_NAMES, FRICTION_RANGE, Go2VecEnvBase, GPU_MODEL_OPTIONS, INIT_CLEARANCE, INIT_JOINT_NOISE,
    INIT_VEL_NOISE, JOINT_NAMES, KD, KP, LEGS_ACTUATOR, LEGS_QPOS, LINK_MASS_SCALE, load_model,
    MAX_EPISODE_STEPS, MAX_PITCH, MAX_ROLL, MIN_BASE_HEIGHT, OBS_DIM, OBS_LAYOUT, OBS_NOISE, obs_noise_vector,
    OBS_SCALES, OBS_SLICES, PARTS, pd_kp, pd_torque, PUSH_STEPS, PUSH_VEL, QPOS_TO_ACT, REWARD_WEIGHTS,
    sensor_layout, SensorLayout, SIM_DT, SMALL_COMMAND, standing_height, TASK_REWARD_TERMS, to_actuator_order,
    to_qpos_order, TORQUE_LIMITS, TRACKING_SIGMA, WARP_NCONMAX, WARP_NJMAX, XML_PATH, ZERO_COMMAND_PROB,
)

DEMO_PATH = ASSET_DIR / "go2_demos.npz"

TASKS = ("saw",)

_SIG = mujoco.mjtState.mjSTATE_FULLPHYSICS


def _err(msg: str) -> Exception:
    return EnvError(msg)


# ------------------------------------------------------------------ math (batched)
def quat_to_mat(q: np.ndarray) -> np.ndarray:
    """(N, 4) unit quaternions (w, x, y, z) -> (N, 3, 3) rotation (body -> world)."""
    w, x, y, z = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    r = np.empty((q.shape[0], 3, 3))
    r[:, 0, 0] = 1 - 2 * (y * y + z * z)
    r[:, 0, 1] = 2 * (x * y - w * z)
    r[:, 0, 2] = 2 * (x * z + w * y)
    r[:, 1, 0] = 2 * (x * y + w * z)
    r[:, 1, 1] = 1 - 2 * (x * x + z * z)
    r[:, 1, 2] = 2 * (y * z - w * x)
    r[:, 2, 0] = 2 * (x * z - w * y)
    r[:, 2, 1] = 2 * (y * z + w * x)
    r[:, 2, 2] = 1 - 2 * (x * x + y * y)
    return r


def roll_pitch(q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Roll and pitch (ZYX Euler angles) of (N, 4) quaternions (w, x, y, z)."""
    w, x, y, z = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    roll = np.arctan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = np.arcsin(np.clip(2 * (w * y - z * x), -1.0, 1.0))
    return roll, pitch


# ------------------------------------------------------------------ simulation core
class Go2Sim:
    """N Go2 states of one model (or N models) stepped one policy step (4 substeps) at a time.

    ``step(ctrl)`` takes PD targets ``ctrl`` (N, 12) in actuator order and returns the sensor
    data of every substep (N, 4, nsensordata); ``qpos``/``qvel`` (N, 19)/(N, 18) hold the state.
    """

    BACKENDS = ("rollout", "loop")

    def __init__(self, num_envs: int, backend: str = "rollout", num_threads: int | None = None,
                 meters: list | None = None, model_options: dict | None = None):
        if backend not in self.BACKENDS:
            raise _err(f"unknown backend {backend!r}; valid choices: {', '.join(self.BACKENDS)}")
        self.n = int(num_envs)
        self.backend = backend
        self.base_model = load_model(pd=True, **(model_options or {}))
        self.layout = sensor_layout(self.base_model)
        self.models = [self.base_model]          # one shared model until randomised
        self._per_env_models = False
        self.meters = meters
        m = self.base_model
        self.nq, self.nv, self.nu = m.nq, m.nv, m.nu
        self.nstate = mujoco.mj_stateSize(m, _SIG)
        self.state = np.zeros((self.n, self.nstate))
        self._sens = np.zeros((self.n, DECIMATION, self.layout.nsens))
        self._states_out = np.zeros((self.n, DECIMATION, self.nstate))
        self._ctrl = np.zeros((self.n, DECIMATION, self.nu))
        self._scratch = mujoco.MjData(m)
        if backend == "loop":
            self.datas = [mujoco.MjData(m) for _ in range(self.n)]
        else:
            nth = num_threads if num_threads is not None else min(os.cpu_count() or 1, self.n)
            self.num_threads = max(1, min(int(nth), self.n))
            self.datas = [mujoco.MjData(m) for _ in range(self.num_threads)]
            self._pool = mj_rollout.Rollout(nthread=self.num_threads if self.num_threads > 1 else 0)
        self._model_list = [m] * self.n
        self.version = 0  # bumped on every state change (observation caches key on it)
        # state vector layout: [time, qpos, qvel, act(0)]
        self._qpos_sl = slice(1, 1 + self.nq)
        self._qvel_sl = slice(1 + self.nq, 1 + self.nq + self.nv)

    # ---- per-env model (domain randomisation)
    def model(self, i: int) -> mujoco.MjModel:
        return self.models[i] if self._per_env_models else self.base_model

    def use_per_env_models(self) -> None:
        if not self._per_env_models:
            self.models = [copy.deepcopy(self.base_model) for _ in range(self.n)]
            self._model_list = self.models
            self._per_env_models = True

    def set_const(self, i: int) -> None:
        mujoco.mj_setConst(self.model(i), self._scratch)

    # ---- state access
    @property
    def qpos(self) -> np.ndarray:
        return self.state[:, self._qpos_sl]

    @property
    def qvel(self) -> np.ndarray:
        return self.state[:, self._qvel_sl]

    def set_state(self, i: int, qpos: np.ndarray, qvel: np.ndarray) -> None:
        self.version += 1
        self.state[i] = 0.0
        self.state[i, self._qpos_sl] = qpos
        self.state[i, self._qvel_sl] = qvel
        if self.backend == "loop":
            d = self.datas[i]
            mujoco.mj_resetData(self.model(i), d)
            mujoco.mj_setState(self.model(i), d, self.state[i], _SIG)
            mujoco.mj_forward(self.model(i), d)

    def set_qvel(self, i: int, qvel: np.ndarray) -> None:
        self.version += 1
        self.state[i, self._qvel_sl] = qvel
        if self.backend == "loop":
            self.datas[i].qvel[:] = qvel

    # ---- stepping
    def step(self, ctrl: np.ndarray) -> np.ndarray:
        """One policy step with PD targets ``ctrl`` (N, 12, actuator order); returns sensors (N, 4, ns)."""
        self.version += 1
        if self.backend == "loop":
            sens = self._sens
            for i, d in enumerate(self.datas):
                m = self.model(i)
                d.ctrl[:] = ctrl[i]
                d.qacc_warmstart[:] = 0.0
                meter = self.meters[i] if self.meters is not None else None
                for k in range(DECIMATION):
                    mujoco.mj_step(m, d)
                    sens[i, k] = d.sensordata
                    if meter is not None:
                        meter.add(d.actuator_force, d.actuator_velocity)
                mujoco.mj_getState(m, d, self.state[i], _SIG)
            return sens
        self._ctrl[:] = ctrl[:, None, :]
        # shapes and dtypes are fixed at construction, so the wrapper's checks are skipped
        self._pool.rollout(self._model_list, self.datas, self.state, self._ctrl,
                           control_spec=mujoco.mjtState.mjSTATE_CTRL.value, skip_checks=True,
                           nstep=DECIMATION, initial_warmstart=None, state=self._states_out,
                           sensordata=self._sens, chunk_size=max(1, self.n // (self.num_threads * 10)))
        self.state[:] = self._states_out[:, -1]
        return self._sens

    def data(self, i: int = 0) -> mujoco.MjData:
        """An MjData holding env ``i``'s current state (forward-computed), e.g. for rendering."""
        if self.backend == "loop":
            return self.datas[i]
        d = self._scratch
        mujoco.mj_setState(self.model(i), d, self.state[i], _SIG)
        mujoco.mj_forward(self.model(i), d)
        return d

    def close(self) -> None:
        pool = getattr(self, "_pool", None)
        if pool is not None:
            pool.close()
            self._pool = None


# ------------------------------------------------------------------ the task (batched)
class _SaWTask:
    """The SaW task over a :class:`Go2Sim`, with one random stream per env (env i: seed + i)."""

    def __init__(self, num_envs, seed, energy, energy_weights, fixed_command, domain_randomization,
                 obs_noise, backend, num_threads, meters=None, model_options=None):
        self.energy_mode = check_energy_mode(energy)
        self.energy_weights = check_energy_weights(energy_weights, 12)
        self.fixed_command = check_fixed_command(fixed_command)
        self.n = check_num_envs(num_envs)
        self.domain_randomization = bool(domain_randomization)
        self.obs_noise = bool(obs_noise)
        self.sim = Go2Sim(self.n, backend=backend, num_threads=num_threads, meters=meters,
                          model_options=model_options)
        if self.domain_randomization:
            self.sim.use_per_env_models()
        self.lay = self.sim.layout
        self.h0 = standing_height(self.sim.base_model, self.lay) + INIT_CLEARANCE
        self._base_mass = self.sim.base_model.body_mass.copy()
        self._base_inertia = self.sim.base_model.body_inertia.copy()
        self._base_friction = self.sim.base_model.geom_friction.copy()
        self._base_body = mujoco.mj_name2id(self.sim.base_model, mujoco.mjtObj.mjOBJ_BODY, "base")
        self.seed(seed)
        n = self.n
        self.commands = np.zeros((n, 3))
        self.command_ranges = {k: tuple(float(x) for x in v) for k, v in COMMAND_RANGES.items()}
        self.last_actions = np.zeros((n, 12))
        self.air_time = np.zeros((n, 4))
        self.last_contact = np.zeros((n, 4), dtype=bool)
        self.episode_step = np.zeros(n, dtype=np.int64)
        self.ep_return = np.zeros(n)
        self.ep_energy = np.zeros(n)
        self._noise_vec = obs_noise_vector()
        self._cmd_scale = np.asarray(OBS_SCALES["commands"])
        self._bq, self._bq_version = None, -1

    def seed(self, seed) -> None:
        base = 0 if seed is None else int(seed)
        if seed is None:
            self.rngs = [np.random.default_rng() for _ in range(self.n)]
        else:
            self.rngs = [np.random.default_rng(base + i) for i in range(self.n)]

    # ---- resets
    def _sample_command(self, i: int) -> np.ndarray:
        if self.fixed_command is not None:
            return self.fixed_command.copy()
        rng = self.rngs[i]
        if rng.random() < ZERO_COMMAND_PROB:
            return np.zeros(3)
        r = self.command_ranges  # COMMAND_RANGES unless narrowed (Go2VecEnv.set_command_ranges)
        c = np.array([rng.uniform(*r["vx"]), rng.uniform(*r["vy"]), rng.uniform(*r["wz"])])
        if np.hypot(c[0], c[1]) < SMALL_COMMAND:
            c[:2] = 0.0
        return c

    def _randomise(self, i: int) -> None:
        rng = self.rngs[i]
        m = self.sim.model(i)
        m.geom_friction[:] = self._base_friction
        m.geom_friction[:, 0] = rng.uniform(*FRICTION_RANGE)
        scale = rng.uniform(*LINK_MASS_SCALE, size=m.nbody)
        scale[0] = 1.0
        b = self._base_body
        scale[b] = (self._base_mass[b] + rng.uniform(*BASE_MASS_ADD)) / self._base_mass[b]
        m.body_mass[:] = self._base_mass * scale
        m.body_inertia[:] = self._base_inertia * scale[:, None]
        self.sim.set_const(i)

    def reset_env(self, i: int) -> None:
        rng = self.rngs[i]
        if self.domain_randomization:
            self._randomise(i)
        qpos = np.zeros(self.sim.nq)
        qvel = np.zeros(self.sim.nv)
        qpos[2] = self.h0
        qpos[3] = 1.0
        qpos[self.lay.qpos_adr] = DEFAULT_DOF_POS + rng.uniform(-INIT_JOINT_NOISE, INIT_JOINT_NOISE, 12)
        qvel[:6] = rng.uniform(-INIT_VEL_NOISE, INIT_VEL_NOISE, 6)
        self.sim.set_state(i, qpos, qvel)
        self.commands[i] = self._sample_command(i)
        self.last_actions[i] = 0.0
        self.air_time[i] = 0.0
        self.last_contact[i] = False
        self.episode_step[i] = 0
        self.ep_return[i] = 0.0
        self.ep_energy[i] = 0.0

    # ---- observation pieces
    def _base_quantities(self):
        if self._bq_version == self.sim.version:
            return self._bq
        qpos, qvel = self.sim.qpos, self.sim.qvel
        rot = quat_to_mat(qpos[:, 3:7])
        lin_b = np.einsum("nji,nj->ni", rot, qvel[:, 0:3])   # R^T v
        ang_b = qvel[:, 3:6]                                  # free joint: body frame already
        grav_b = -rot[:, 2, :]                                # R^T (0, 0, -1)
        self._bq, self._bq_version = (rot, lin_b, ang_b, grav_b), self.sim.version
        return self._bq

    def observe(self, idx=None) -> np.ndarray:
        """Observations (len(idx), 48) float64 of envs ``idx`` (all if None), with noise."""
        idx = np.arange(self.n) if idx is None else np.asarray(idx)
        _, lin_b, ang_b, grav_b = self._base_quantities()
        q = self.sim.qpos[:, self.lay.qpos_adr]
        qd = self.sim.qvel[:, self.lay.dof_adr]
        obs = np.concatenate([
            lin_b[idx] * OBS_SCALES["lin_vel"], ang_b[idx] * OBS_SCALES["ang_vel"],
            grav_b[idx] * OBS_SCALES["gravity"], self.commands[idx] * self._cmd_scale,
            (q[idx] - DEFAULT_DOF_POS) * OBS_SCALES["dof_pos"], qd[idx] * OBS_SCALES["dof_vel"],
            self.last_actions[idx] * OBS_SCALES["actions"]], axis=1)
        if self.obs_noise:
            for r, i in enumerate(idx):
                obs[r] += self.rngs[i].uniform(-1.0, 1.0, OBS_DIM) * self._noise_vec
        return obs

    def amp_obs(self) -> np.ndarray:
        return np.concatenate([self.sim.qpos[:, self.lay.qpos_adr], self.sim.qvel[:, self.lay.dof_adr]],
                              axis=1).astype(np.float32)

    # ---- the step
    def step(self, actions):
        a = np.asarray(actions, dtype=np.float64)
        if a.shape != (self.n, 12):
            raise _err(f"actions must have shape ({self.n}, 12), got {a.shape}")
        bad_action = ~np.isfinite(a).all(axis=1)  # simulated with a zero action, then ended
        a = np.clip(np.where(bad_action[:, None], 0.0, a), -ACTION_CLIP, ACTION_CLIP)
        targets = DEFAULT_DOF_POS + ACTION_SCALE * a
        sens = self.sim.step(to_actuator_order(targets))
        self.last_actions[:] = a
        self.episode_step += 1

        # energy, EnergyMeter's formula vectorised over envs and substeps
        frc = sens[:, :, self.lay.s_frc]
        vel = sens[:, :, self.lay.s_vel]
        w = self.energy_weights  # one weight per actuator, actuator order (as EnergyMeter)
        e_abs = (np.abs(frc) @ w).mean(axis=1)
        e_mech = (np.abs(frc * vel) @ w).mean(axis=1)
        tau_sq = (frc * frc).sum(axis=2).mean(axis=1)

        rot, lin_b, ang_b, grav_b = self._base_quantities()
        roll, pitch = roll_pitch(self.sim.qpos[:, 3:7])
        height = self.sim.qpos[:, 2]

        # feet contact and air time (legged_gym's filtered first-contact rule)
        contact = (sens[:, :, self.lay.s_touch] > CONTACT_FORCE_MIN).any(axis=1)
        contact_filt = contact | self.last_contact
        self.last_contact = contact
        first_contact = (self.air_time > 0.0) & contact_filt
        self.air_time += DT
        cmd = self.commands
        moving = np.hypot(cmd[:, 0], cmd[:, 1]) > AIR_TIME_COMMAND_MIN
        air = ((self.air_time - AIR_TIME_THRESHOLD) * first_contact).sum(axis=1) * moving
        self.air_time *= ~contact_filt

        terms = {
            "lin_vel_xy": np.exp(-((cmd[:, :2] - lin_b[:, :2]) ** 2).sum(axis=1) / TRACKING_SIGMA),
            "ang_vel_yaw": np.exp(-((cmd[:, 2] - ang_b[:, 2]) ** 2) / TRACKING_SIGMA),
            "feet_air_time": air,
            "lin_vel_z": lin_b[:, 2] ** 2,
            "ang_vel_xy": (ang_b[:, :2] ** 2).sum(axis=1),
            "orientation": roll ** 2 + pitch ** 2,
            "torque": tau_sq,
        }
        terms = {k: v * (REWARD_WEIGHTS[k] * DT) for k, v in terms.items()}
        reward = sum(terms[k] for k in TASK_REWARD_TERMS)

        base_contact = (sens[:, :, self.lay.s_base] > 0.5).any(axis=1)
        terminated = base_contact | (np.abs(roll) > MAX_ROLL) | (np.abs(pitch) > MAX_PITCH) | \
            (height < MIN_BASE_HEIGHT)
        # faults end the episode (terminated, info["physics_unstable"]) as in every env of the package
        unstable = bad_action | ~np.isfinite(self.sim.state).all(axis=1) | ~np.isfinite(sens).all(axis=(1, 2))
        if unstable.any():
            terminated = terminated | unstable
            for k in terms:
                terms[k] = np.where(unstable, 0.0, np.nan_to_num(terms[k]))
            reward = np.where(unstable, 0.0, reward)
            e_abs, e_mech, tau_sq = (np.where(unstable, 0.0, x) for x in (e_abs, e_mech, tau_sq))
        truncated = (self.episode_step >= MAX_EPISODE_STEPS) & ~terminated

        energy = e_mech if self.energy_mode == "mech_power" else e_abs  # gear 1: abs_torque == abs_actuator_force
        self.ep_return += reward
        self.ep_energy += energy
        amp = self.amp_obs()

        # command resampling and pushes for the envs that go on
        alive = ~(terminated | truncated)
        for i in np.flatnonzero(alive & (self.episode_step % COMMAND_RESAMPLE_STEPS == 0)):
            self.commands[i] = self._sample_command(i)
        if self.domain_randomization:
            for i in np.flatnonzero(alive & (self.episode_step % PUSH_STEPS == 0)):
                qv = self.sim.qvel[i].copy()
                qv[0:2] = self.rngs[i].uniform(-PUSH_VEL, PUSH_VEL, 2)
                self.sim.set_qvel(i, qv)

        info = {
            "reward_terms": terms,
            "energy": energy, "energy_abs_torque": e_abs, "energy_abs_actuator_force": e_abs,
            "energy_mech_power": e_mech,
            "amp_obs": amp, "command": self.commands.copy(), "torque_sq": tau_sq,
            "base_contact": base_contact, "physics_unstable": unstable,
        }
        return reward, terminated, truncated, info


# ------------------------------------------------------------------ batched env (the PPO contract)
#: the batched env's backends (:func:`make_vec_env`): the C ones (numpy in and out) and MuJoCo Warp
#: (torch tensors on its device)
C_BACKENDS = ("rollout", "loop")
VEC_BACKENDS = C_BACKENDS + ("warp",)


class Go2VecEnv(Go2VecEnvBase):
    """The batched Go2 SaW env on C MuJoCo (the contract: :class:`envs.go2_task.Go2VecEnvBase`;
    the task: :mod:`envs.go2_task`); numpy in and out.

    ``backend`` "rollout" (default) or "loop" (:class:`Go2Sim`), ``num_threads`` (rollout threads,
    default min(cpu count, N)), ``model_options``: :func:`load_model` options, e.g.
    :data:`GPU_MODEL_OPTIONS`; ``reset(seed=None)`` reseeds env i with seed + i. The MuJoCo Warp
    backend is another class (:class:`envs.go2_warp.Go2WarpVecEnv`); :func:`make_vec_env` builds
    either.
    """

    def __init__(self, num_envs: int = 1, seed: int | None = 0, energy: str = "abs_torque",
                 fixed_command=None, domain_randomization: bool = True, obs_noise: bool = True,
                 energy_weights=None, backend: str = "rollout", num_threads: int | None = None,
                 model_options: dict | None = None, device: str | None = None):
        if backend == "warp":
            raise _err("Go2VecEnv runs the C backends (rollout, loop); build the warp backend with "
                       "envs.go2.make_vec_env(backend='warp', ...)")
        if backend not in C_BACKENDS:
            raise _err(f"unknown backend {backend!r}; valid choices: {', '.join(VEC_BACKENDS)} "
                       "(warp through envs.go2.make_vec_env)")
        if device not in (None, "cpu"):
            raise _err(f"the {backend} backend runs on the CPU (device None or 'cpu', got {device!r}); "
                       "device='cuda' needs backend='warp' (envs.go2.make_vec_env)")
        self._task = _SaWTask(num_envs, seed, energy, energy_weights, fixed_command, domain_randomization,
                              obs_noise, backend, num_threads, model_options=model_options)
        super().__init__(self._task.n, self._task.energy_mode, backend)
        self.kp = float(self._task.sim.base_model.actuator_gainprm[0, 0])  # KP unless model_options' kp

    @property
    def commands(self) -> np.ndarray:
        return self._task.commands

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """Reset every env (``seed`` reseeds env i with ``seed + i``); returns ``(obs (N, 48) float32,
        {"command": (N, 3)})``."""
        if seed is not None:
            self._task.seed(seed)
        for i in range(self.num_envs):
            self._task.reset_env(i)
        return self._task.observe().astype(np.float32), {"command": self.commands.copy()}

    def step(self, actions):
        t = self._task
        actions = np.asarray(actions, dtype=np.float64).reshape(self.num_envs, ACT_DIM)
        reward, terminated, truncated, info = t.step(actions)
        obs = t.observe()
        done = terminated | truncated
        info["_episode"] = done.copy()
        info["episode"] = {"r": np.where(done, t.ep_return, 0.0), "l": np.where(done, t.episode_step, 0),
                           "e": np.where(done, t.ep_energy, 0.0)}
        final = np.zeros_like(obs, dtype=np.float32)
        idx = np.flatnonzero(done)
        if idx.size:
            final[idx] = np.nan_to_num(obs[idx], nan=0.0, posinf=0.0, neginf=0.0)
            for i in idx:
                t.reset_env(i)
            obs[idx] = t.observe(idx)
        info["final_obs"], info["_final_obs"] = final, done.copy()
        return obs.astype(np.float32), reward, terminated, truncated, info

    def amp_obs(self) -> np.ndarray:
        """(N, 24) joint positions + velocities (qpos order) of the current states."""
        return self._task.amp_obs()

    def base_pos(self) -> np.ndarray:
        return self._task.sim.qpos[:, 0:3].copy()

    def base_lin_vel(self) -> np.ndarray:
        """World-frame base linear velocity (N, 3)."""
        return self._task.sim.qvel[:, 0:3].copy()

    def feet_contact(self) -> np.ndarray:
        """(N, 4) bool: which feet (FL FR RL RR) touched the floor in the last step (unfiltered)."""
        return self._task.last_contact.copy()

    def set_command(self, cmd) -> None:
        """Set the command (N, 3) or (3,) of every env now; with ``fixed_command`` it stays fixed
        (also across resets), otherwise resampling overwrites it at the next resample/reset."""
        c = np.broadcast_to(np.asarray(cmd, dtype=np.float64), (self.num_envs, 3)).copy()
        self._task.commands[:] = c
        if self._task.fixed_command is not None:
            if not np.all(c == c[0]):
                self._task.fixed_command = None  # per-env commands: keep them until resampled
            else:
                self._task.fixed_command = c[0].copy()

    @property
    def command_ranges(self) -> dict:
        """The ranges commands are sampled from now: {"vx": (lo, hi), "vy": ..., "wz": ...}."""
        return dict(self._task.command_ranges)

    def set_command_ranges(self, ranges: dict) -> None:
        """Sample the commands of the coming resets and resamples from ``ranges`` (keys vx, vy, wz,
        each (lo, hi), lo <= hi; a missing key keeps its range): a command curriculum, e.g. the PPO
        script's ``--cmd-curriculum``. The zero-command probability and the small-command rule stay;
        commands already drawn are kept until their next resample. Part of the env state."""
        new = dict(self._task.command_ranges)
        for k, v in ranges.items():
            if k not in COMMAND_RANGES:
                raise _err(f"unknown command {k!r}; valid: {', '.join(COMMAND_RANGES)}")
            lo, hi = (float(x) for x in v)
            if not (np.isfinite(lo) and np.isfinite(hi) and lo <= hi):
                raise _err(f"command range {k} must be finite with lo <= hi, got {tuple(v)!r}")
            new[k] = (lo, hi)
        self._task.command_ranges = new

    def restart_episode_clock(self) -> None:
        """Restart every env's episode step counter (the 20 s truncation clock) without a reset,
        so an evaluation window after a burn-in fits in one episode (PPO's standing protocol)."""
        self._task.episode_step[:] = 0

    # ------------------------------------------------------- checkpointing
    _TASK_ARRAYS = ("commands", "last_actions", "air_time", "last_contact", "episode_step", "ep_return",
                    "ep_energy")

    def get_state(self) -> dict:
        """Everything needed to continue exactly: physics state vectors, the task's per-env
        arrays, the per-env random streams and the randomised model parameters."""
        t = self._task
        st = {"sim_state": t.sim.state.copy(), "rngs": [r.bit_generator.state for r in t.rngs],
              "fixed_command": None if t.fixed_command is None else np.array(t.fixed_command),
              "command_ranges": dict(t.command_ranges)}
        st.update({k: np.array(getattr(t, k)) for k in self._TASK_ARRAYS})
        if t.sim._per_env_models:
            st["models"] = [(m.geom_friction.copy(), m.body_mass.copy(), m.body_inertia.copy())
                            for m in t.sim.models]
        return st

    def set_state(self, st: dict) -> None:
        """Inverse of :meth:`get_state` on an env built with the same size and options."""
        t = self._task
        if st["sim_state"].shape != t.sim.state.shape:
            raise _err(f"saved state holds {st['sim_state'].shape[0]} envs, this env has {t.sim.state.shape[0]}")
        for k in self._TASK_ARRAYS:
            getattr(t, k)[...] = st[k]
        t.fixed_command = st["fixed_command"]
        if "command_ranges" in st:  # states saved before the ranges could change hold the full ones
            t.command_ranges = dict(st["command_ranges"])
        else:
            t.command_ranges = {k: tuple(float(x) for x in v) for k, v in COMMAND_RANGES.items()}
        for r, s_ in zip(t.rngs, st["rngs"]):
            r.bit_generator.state = s_
        if "models" in st:
            for i, (fr, ms, inn) in enumerate(st["models"]):
                m = t.sim.models[i]
                m.geom_friction[:], m.body_mass[:], m.body_inertia[:] = fr, ms, inn
                t.sim.set_const(i)
        for i in range(t.n):
            t.sim.set_state(i, st["sim_state"][i, t.sim._qpos_sl], st["sim_state"][i, t.sim._qvel_sl])
        t.sim.state[:] = st["sim_state"]

    def close(self) -> None:
        self._task.sim.close()


def make_vec_env(num_envs: int = 1, seed: int | None = 0, backend: str = "rollout", **options):
    """The batched Go2 SaW env on ``backend``, one of :data:`VEC_BACKENDS`: ``"rollout"`` or
    ``"loop"`` (C MuJoCo, numpy in and out: :class:`Go2VecEnv`) or ``"warp"`` (MuJoCo Warp on
    ``device``, torch tensors in and out: :class:`envs.go2_warp.Go2WarpVecEnv`). ``options``: the
    other keyword arguments of that class (``energy``, ``fixed_command``, ``model_options``, ...)."""
    if backend not in VEC_BACKENDS:
        raise _err(f"unknown backend {backend!r}; valid choices: {', '.join(VEC_BACKENDS)}")
    if backend == "warp":
        from envs.go2_warp import Go2WarpVecEnv  # Warp is imported only when its backend is asked for
        return Go2WarpVecEnv(num_envs, seed, **options)
    return Go2VecEnv(num_envs, seed, backend=backend, **options)


# ------------------------------------------------------------------ single env (gymnasium)
class Go2SaWEnv(gym.Env):
    """One Go2 SaW env (the ``go2-saw`` id). Same dynamics and random streams as env 0 of a
    :class:`Go2VecEnv` with the same seed; energy read by an :class:`EnergyMeter` per substep."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": int(round(1 / DT))}

    def __init__(self, seed: int | None = 0, energy: str = "abs_torque", energy_weights=None,
                 fixed_command=None, domain_randomization: bool = True, obs_noise: bool = True,
                 render_mode: str | None = None, render_size: tuple[int, int] = (240, 320),
                 model_options: dict | None = None):
        if render_mode not in (None, "rgb_array"):
            raise _err(f"unknown render_mode {render_mode!r}; valid choices: None, rgb_array")
        self.meter = EnergyMeter(12, energy, check_energy_weights(energy_weights, 12))
        self._task = _SaWTask(1, seed, energy, energy_weights, fixed_command, domain_randomization,
                              obs_noise, "loop", None, meters=[self.meter], model_options=model_options)
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (OBS_DIM,), np.float32)
        self.action_space = gym.spaces.Box(-ACTION_CLIP, ACTION_CLIP, (ACT_DIM,), np.float32)
        self.render_mode = render_mode
        self._render_size = render_size
        self._renderer = None
        self._seed = seed
        self._needs_reset = True
        self.spec_id = "go2-saw"
        self.dt = DT
        self.kp, self.kd, self.action_scale = float(self.sim.base_model.actuator_gainprm[0, 0]), KD, ACTION_SCALE
        self.default_dof_pos = DEFAULT_DOF_POS.copy()
        self.torque_limits = TORQUE_LIMITS.copy()
        self.obs_scales = dict(OBS_SCALES)

    @property
    def sim(self) -> Go2Sim:
        return self._task.sim

    @property
    def command(self) -> np.ndarray:
        return self._task.commands[0].copy()

    def set_command(self, cmd) -> None:
        c = np.asarray(cmd, dtype=np.float64).reshape(3)
        self._task.commands[0] = c
        if self._task.fixed_command is not None:
            self._task.fixed_command = c.copy()

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        if seed is None and self._seed is not None:
            seed, self._seed = self._seed, None  # the constructor's seed governs the first episode
        super().reset(seed=seed)
        if seed is not None:
            self._task.seed(seed)
        self._task.reset_env(0)
        self.meter.reset()
        self._needs_reset = False
        return self._task.observe()[0].astype(np.float32), {"command": self.command}

    def step(self, action):
        if self._needs_reset:
            raise RuntimeError("call reset() before step() (and after an episode ends)")
        self.meter.reset()
        a = np.asarray(action, dtype=np.float64).reshape(1, ACT_DIM)
        reward, terminated, truncated, tinfo = self._task.step(a)
        obs = self._task.observe()[0].astype(np.float32)
        info = self.meter.read()
        info["reward_terms"] = {k: float(v[0]) for k, v in tinfo["reward_terms"].items()}
        info["amp_obs"] = tinfo["amp_obs"][0]
        info["command"] = tinfo["command"][0]
        info["base_contact"] = bool(tinfo["base_contact"][0])
        info["torque_sq"] = float(tinfo["torque_sq"][0])
        if tinfo["physics_unstable"][0]:  # as in every env of the package: only when true
            info = {**info, **{k: 0.0 for k in info if k.startswith("energy")}, "physics_unstable": True}
            obs = np.nan_to_num(obs, nan=0.0, posinf=0.0, neginf=0.0)
        term, trunc = bool(terminated[0]), bool(truncated[0])
        self._needs_reset = term or trunc
        return obs, float(reward[0]), term, trunc, info

    def render(self):
        if self._renderer is None:
            h, w = self._render_size
            self._renderer = mujoco.Renderer(self.sim.model(0), height=h, width=w)
        d = self.sim.data(0)
        cam = mujoco.MjvCamera()
        cam.type = mujoco.mjtCamera.mjCAMERA_TRACKING
        cam.trackbodyid = 1
        cam.distance, cam.azimuth, cam.elevation = 1.2, 135.0, -20.0
        self._renderer.update_scene(d, camera=cam)
        return self._renderer.render()

    def close(self):
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        self.sim.close()


def make(task: str = "saw", seed: int | None = 0, energy: str = "abs_torque", energy_weights=None,
         fixed_command=None, domain_randomization: bool = True, obs_noise: bool = True,
         render_mode: str | None = None, **kwargs) -> Go2SaWEnv:
    """Build the single Go2 env of ``task`` (only ``"saw"``)."""
    if task not in TASKS:
        raise _err(f"unknown go2 task {task!r}; valid choices: {', '.join(TASKS)}")
    try:
        return Go2SaWEnv(seed=seed, energy=energy, energy_weights=energy_weights, fixed_command=fixed_command,
                         domain_randomization=domain_randomization, obs_noise=obs_noise,
                         render_mode=render_mode, **kwargs)
    except TypeError as e:
        raise _err(f"bad option for go2-{task}: {e}") from None


# ------------------------------------------------------------------ AMP demonstrations
class Go2Demos:
    """Demonstration frames for the AMP discriminator.

    ``frames`` (T, 24) float32 (12 q + 12 qd, qpos order), ``rate`` (Hz), ``joint_order``,
    ``segments`` (list of (start, stop) frame ranges of contiguous clips), ``meta`` (dict).
    """

    def __init__(self, frames, rate, joint_order, segments, meta):
        self.frames = np.asarray(frames, dtype=np.float32)
        self.rate = int(rate)
        self.joint_order = tuple(joint_order)
        self.segments = [(int(a), int(b)) for a, b in segments]
        self.meta = dict(meta)
        # indices t with (t, t+1) inside one clip
        self._pair_idx = np.concatenate([np.arange(a, b - 1) for a, b in self.segments])

    def __len__(self) -> int:
        return len(self.frames)

    def sample_pairs(self, n: int, rng: np.random.Generator | None = None):
        """``n`` random transitions (s, s_next), each (n, 24) float32, never across clips."""
        rng = np.random.default_rng() if rng is None else rng
        t = self._pair_idx[rng.integers(0, len(self._pair_idx), size=int(n))]
        return self.frames[t], self.frames[t + 1]

    def windows(self, length: int = 10) -> np.ndarray:
        """All sliding windows of ``length`` frames (0.2 s at 50 Hz by default): (W, length, 24)."""
        out = [np.lib.stride_tricks.sliding_window_view(self.frames[a:b], length, axis=0).transpose(0, 2, 1)
               for a, b in self.segments if b - a >= length]
        return np.concatenate(out).astype(np.float32)


def load_demos(path=None) -> Go2Demos:
    """Load the shipped demonstration set (``envs/assets/go2/go2_demos.npz``) or ``path``."""
    p = Path(path) if path is not None else DEMO_PATH
    if not p.exists():
        raise FileNotFoundError(f"no Go2 demo file at {p}; make one with `python scripts/make_go2_demos.py`")
    import json
    with np.load(p, allow_pickle=False) as z:
        meta = json.loads(str(z["meta"]))
        return Go2Demos(z["frames"], int(z["rate"]), [str(s) for s in z["joint_order"]],
                        z["segments"].tolist(), meta)
