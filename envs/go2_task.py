"""The Unitree Go2 standing-and-walking (SaW) velocity task, shared by every backend: its
constants, the model, the sensor layout and the batched env's contract (:class:`Go2VecEnvBase`).

The backends import this module and nothing of each other: :mod:`envs.go2` (C MuJoCo: the
single env, ``Go2VecEnv``, the factory :func:`envs.go2.make_vec_env`, the AMP demonstrations) and
:mod:`envs.go2_warp` (MuJoCo Warp). :mod:`envs.go2` re-exports every name defined here.

Model: ``envs/assets/go2/go2.xml`` (numbers from Unitree's go2.xml, BSD-3). Its 12 torque
motors (Unitree order FR, FL, RR, RL) are turned, in the compiled model, into MuJoCo affine
servos: gain ``Kp``, bias ``-Kp q - Kd qd``, force range = the motor's torque limit, so that
in every physics substep MuJoCo applies exactly ``tau = clip(Kp (q* - q) - Kd qd, -limit,
limit)`` with ``q* = q_default + 0.25 a`` (``data.ctrl`` holds ``q*``). ``data.actuator_force``
is therefore the clipped PD torque and energy is read from it as in every other env.

Task (legged_gym / IsaacLab Go2 velocity conventions, FACTS.md section 5):

* sim dt 0.005 s, decimation 4: policy step ``dt`` = 0.02 s (50 Hz); episodes of 20 s;
* Kp 20, Kd 0.5, action scale 0.25, actions clipped to ``[-ACTION_CLIP, ACTION_CLIP]``;
  actions, joint observations and AMP frames are in qpos order (FL, FR, RL, RR; hip, thigh,
  calf each);
* observation (48) = base lin vel (base frame) x2 | base ang vel x0.25 | projected gravity |
  command (vx, vy, wz) x(2, 2, 0.25) | q - q_default | qd x0.05 | last (clipped) action;
  uniform noise (physical units, before scaling) lin vel 0.1, ang vel 0.2, gravity 0.05,
  q 0.01, qd 1.5 when ``obs_noise``;
* commands vx, vy, wz ~ U(-1, 1), resampled every 10 s; with probability ``ZERO_COMMAND_PROB``
  the command is exactly (0, 0, 0) (standing); otherwise |v_xy| < 0.2 sets v_xy to 0;
  ``fixed_command=(vx, vy, wz)`` disables sampling (evaluation: (0.5, 0, 0) walking,
  (0, 0, 0) standing);
* termination: any base-floor contact, |roll| > 0.8, |pitch| > 1.0, base height < 0.15 m;
  truncation at 20 s (1000 steps);
* domain randomisation (``domain_randomization``), resampled at every reset: friction of all
  geoms U(0.5, 1.25), each link mass x U(0.9, 1.1) (inertia scaled alike), base mass
  +U(-1, 1) kg; pushes every 15 s set the base xy velocity to U(-1, 1) m/s.

Reward terms (``info["reward_terms"]``, each already weighted with the paper's weights and
multiplied by ``dt`` as IsaacLab's and legged_gym's reward managers do; ``REWARD_WEIGHTS``):
``lin_vel_xy`` 1.5 exp(-|v_cmd,xy - v_xy|^2 / 0.25), ``ang_vel_yaw`` 0.75 exp(-(w_cmd - w_z)^2
/ 0.25), ``feet_air_time`` 0.25 sum_feet (t_air - 0.5) [first contact] (only if |v_cmd,xy| >
0.1), ``lin_vel_z`` -2 v_z^2, ``ang_vel_xy`` -0.05 |w_xy|^2, ``orientation`` -2.5 (roll^2 +
pitch^2), ``torque`` -0.0002 |tau|^2 (mean over the substeps). ``reward`` is the sum of all
terms except ``torque`` (the PPO script adds it for the penalty baseline; the AMP style
reward, weight 0.4, comes from the discriminator and should be multiplied by ``dt`` as well).

Energy: ``info["energy"]`` etc. follow :class:`envs.energy.EnergyMeter` (sum |tau| of the
applied torques, averaged over the 4 substeps). The single env feeds an ``EnergyMeter`` from
``data.actuator_force`` after every ``mj_step``; the batched env computes the same formula
vectorised from ``actuatorfrc``/``actuatorvel`` sensors (equal; tested).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import gymnasium as gym
import mujoco
import numpy as np

from envs.errors import EnvError

ASSET_DIR = Path(__file__).resolve().parent / "assets" / "go2"
XML_PATH = ASSET_DIR / "go2.xml"

# ------------------------------------------------------------------ orders (the one mapping)
LEGS_QPOS = ("FL", "FR", "RL", "RR")      # qpos / qvel / observation / action / AMP order
LEGS_ACTUATOR = ("FR", "FL", "RR", "RL")  # the model's actuator order (Unitree's)
PARTS = ("hip", "thigh", "calf")
JOINT_NAMES = tuple(f"{leg}_{p}_joint" for leg in LEGS_QPOS for p in PARTS)
ACTUATOR_NAMES = tuple(f"{leg}_{p}" for leg in LEGS_ACTUATOR for p in PARTS)
FOOT_NAMES = LEGS_QPOS
#: ``x_act = x_qpos[QPOS_TO_ACT]``: for each actuator, the index of its joint in qpos order
QPOS_TO_ACT = np.array([JOINT_NAMES.index(a + "_joint") for a in ACTUATOR_NAMES], dtype=np.int64)
#: ``x_qpos = x_act[ACT_TO_QPOS]``
ACT_TO_QPOS = np.argsort(QPOS_TO_ACT)


def to_actuator_order(x: np.ndarray) -> np.ndarray:
    """Joint-indexed values (last axis, qpos order FL, FR, RL, RR) -> actuator order (FR, FL, RR, RL)."""
    return np.asarray(x)[..., QPOS_TO_ACT]


def to_qpos_order(x: np.ndarray) -> np.ndarray:
    """Actuator-indexed values (last axis, FR, FL, RR, RL) -> qpos order (FL, FR, RL, RR)."""
    return np.asarray(x)[..., ACT_TO_QPOS]


# ------------------------------------------------------------------ task constants
SIM_DT = 0.005
DECIMATION = 4
DT = SIM_DT * DECIMATION
KP = 20.0
KD = 0.5
ACTION_SCALE = 0.25
ACTION_CLIP = 10.0
EPISODE_SECONDS = 20.0
MAX_EPISODE_STEPS = int(round(EPISODE_SECONDS / DT))
#: default joint positions, qpos order (hip +-0.1 left +, thigh 0.8 front / 1.0 rear, calf -1.5)
DEFAULT_DOF_POS = np.array([0.1, 0.8, -1.5, -0.1, 0.8, -1.5, 0.1, 1.0, -1.5, -0.1, 1.0, -1.5])
#: torque limits (N m), qpos order: Unitree's motor ranges (hip, thigh 23.7; knee 45.43)
TORQUE_LIMITS = np.array([23.7, 23.7, 45.43] * 4)
OBS_DIM = 48
ACT_DIM = 12
AMP_OBS_DIM = 24
OBS_SCALES = {"lin_vel": 2.0, "ang_vel": 0.25, "gravity": 1.0, "commands": (2.0, 2.0, 0.25),
              "dof_pos": 1.0, "dof_vel": 0.05, "actions": 1.0}
#: uniform noise half-widths in physical units (scaled with the observation)
OBS_NOISE = {"lin_vel": 0.1, "ang_vel": 0.2, "gravity": 0.05, "dof_pos": 0.01, "dof_vel": 1.5}
OBS_SLICES = {"lin_vel": slice(0, 3), "ang_vel": slice(3, 6), "gravity": slice(6, 9),
              "commands": slice(9, 12), "dof_pos": slice(12, 24), "dof_vel": slice(24, 36),
              "actions": slice(36, 48)}
#: the observation as a deployment reads it: (name, slice, scale name in OBS_SCALES); written by
#: the policy export (``export_policy.py``) next to the exported network
OBS_LAYOUT = (("base_lin_vel", OBS_SLICES["lin_vel"], "lin_vel"), ("base_ang_vel", OBS_SLICES["ang_vel"], "ang_vel"),
              ("projected_gravity", OBS_SLICES["gravity"], "gravity"),
              ("command_vx_vy_wz", OBS_SLICES["commands"], "commands"),
              ("dof_pos_minus_default", OBS_SLICES["dof_pos"], "dof_pos"),
              ("dof_vel", OBS_SLICES["dof_vel"], "dof_vel"), ("last_action", OBS_SLICES["actions"], "actions"))
REWARD_WEIGHTS = {"lin_vel_xy": 1.5, "ang_vel_yaw": 0.75, "feet_air_time": 0.25, "lin_vel_z": -2.0,
                  "ang_vel_xy": -0.05, "orientation": -2.5, "torque": -0.0002}
TASK_REWARD_TERMS = tuple(k for k in REWARD_WEIGHTS if k != "torque")
TRACKING_SIGMA = 0.25
AIR_TIME_THRESHOLD = 0.5
AIR_TIME_COMMAND_MIN = 0.1
CONTACT_FORCE_MIN = 1.0
COMMAND_RANGES = {"vx": (-1.0, 1.0), "vy": (-1.0, 1.0), "wz": (-1.0, 1.0)}
COMMAND_RESAMPLE_STEPS = int(round(10.0 / DT))
ZERO_COMMAND_PROB = 0.2
SMALL_COMMAND = 0.2
MAX_ROLL = 0.8
MAX_PITCH = 1.0
MIN_BASE_HEIGHT = 0.15
FRICTION_RANGE = (0.5, 1.25)
LINK_MASS_SCALE = (0.9, 1.1)
BASE_MASS_ADD = (-1.0, 1.0)
PUSH_STEPS = int(round(15.0 / DT))
PUSH_VEL = 1.0
INIT_JOINT_NOISE = 0.1
INIT_VEL_NOISE = 0.1
INIT_CLEARANCE = 0.01


# ------------------------------------------------------------------ model
#: ``load_model(contacts=...)``: every geom collides (the default), or only the 4 feet and the 3
#: base geoms, each against the floor (fewer contact pairs and constraint rows for the GPU)
CONTACT_SETS = ("all", "feet_base")
BASE_GEOMS = ("base_box", "base_head", "base_chin")
#: the GPU-friendly model variant: the MuJoCo Warp backend's default, opt-in for the C backends
#: (``make_vec_env(model_options=GPU_MODEL_OPTIONS)``); checked to stand and replay the demos (tests)
GPU_MODEL_OPTIONS = {"contacts": "feet_base", "iterations": 10, "ls_iterations": 20, "imu_sensors": False}
#: MuJoCo Warp buffer sizes per world for the feet_base contact set: at most 4 foot + 3 x 4 base
#: contacts; rows: 12 joint friction losses + 12 joint limits + 4 feet x 6 (condim 6) + 12 base x 1
WARP_NCONMAX = 24
WARP_NJMAX = 96


def pd_kp(kp: float | None = None) -> float:
    """The PD servos' proportional gain (N m/rad): ``kp`` (:func:`load_model`'s option) or the task's ``KP``."""
    return KP if kp is None else float(kp)


def load_model(pd: bool = True, contacts: str = "all", iterations: int | None = None,
               ls_iterations: int | None = None, imu_sensors: bool = True,
               joint_damping: float | None = None, kp: float | None = None) -> mujoco.MjModel:
    """The Go2 MjModel; ``pd=True`` turns the torque motors into the task's clipped PD servos.

    Model options (defaults = go2.xml as written): ``contacts`` one of :data:`CONTACT_SETS`,
    ``iterations`` / ``ls_iterations`` of the constraint solver, ``imu_sensors=False`` drops the
    IMU sensors, which the task does not read (the accelerometer costs a post-constraint pass),
    ``joint_damping`` the passive viscous damping of the 12 leg joints in N m s/rad (go2.xml,
    from Unitree's model via MuJoCo Menagerie: 2.0, four times the PD's Kd of 0.5; legged_gym's
    URDF robot, whose PD gains the task uses, has none), ``kp`` the PD servos' proportional gain
    (N m/rad; None: ``KP`` = 20, the task's; Kd stays ``KD``). The applied torque the energy reads
    is the actuator's PD torque either way: passive damping is not actuator work."""
    if contacts not in CONTACT_SETS:
        raise EnvError(f"unknown contacts {contacts!r}; valid choices: {', '.join(CONTACT_SETS)}")
    if imu_sensors:
        m = mujoco.MjModel.from_xml_path(str(XML_PATH))
    else:
        spec = mujoco.MjSpec.from_file(str(XML_PATH))
        for s in list(spec.sensors):
            if s.name.startswith("imu"):
                spec.delete(s)
        m = spec.compile()
    if contacts == "feet_base":
        keep = {mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, g) for g in FOOT_NAMES + BASE_GEOMS}
        floor = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "floor")
        for g in range(m.ngeom):  # collide iff contype & conaffinity: floor 0/1, kept geoms 1/0
            m.geom_contype[g], m.geom_conaffinity[g] = (0, 1) if g == floor else ((1, 0) if g in keep else (0, 0))
    if joint_damping is not None:
        if not (np.isfinite(joint_damping) and joint_damping >= 0):
            raise EnvError(f"joint_damping must be a finite number >= 0, got {joint_damping}")
        m.dof_damping[6:] = float(joint_damping)  # the leg joints (dofs 0-5 are the free base)
    if kp is not None and not (np.isfinite(kp) and kp > 0):
        raise EnvError(f"kp must be a finite number > 0, got {kp}")
    if iterations is not None:
        m.opt.iterations = int(iterations)
    if ls_iterations is not None:
        m.opt.ls_iterations = int(ls_iterations)
    if pd:
        limits = to_actuator_order(TORQUE_LIMITS)
        if not np.allclose(m.actuator_ctrlrange[:, 1], limits):
            raise RuntimeError("go2.xml torque limits differ from TORQUE_LIMITS")
        m.actuator_gaintype[:] = mujoco.mjtGain.mjGAIN_FIXED
        m.actuator_gainprm[:] = 0.0
        gain = pd_kp(kp)
        m.actuator_gainprm[:, 0] = gain
        m.actuator_biastype[:] = mujoco.mjtBias.mjBIAS_AFFINE
        m.actuator_biasprm[:] = 0.0
        m.actuator_biasprm[:, 1] = -gain
        m.actuator_biasprm[:, 2] = -KD
        m.actuator_forcerange[:, 0] = -limits
        m.actuator_forcerange[:, 1] = limits
        m.actuator_forcelimited[:] = 1
        m.actuator_ctrllimited[:] = 0
    return m


def pd_torque(q_target, q, qd, kp=KP, kd=KD, limits=TORQUE_LIMITS) -> np.ndarray:
    """``clip(Kp (q_target - q) - Kd qd, -limits, limits)`` (any consistent joint order)."""
    return np.clip(kp * (np.asarray(q_target) - q) - kd * np.asarray(qd), -limits, limits)


@dataclass(frozen=True)
class SensorLayout:
    qpos_adr: np.ndarray   # (12,) qpos address of each joint, qpos order
    dof_adr: np.ndarray    # (12,) qvel address of each joint, qpos order
    s_touch: slice         # touch sensors (4 feet, FOOT_NAMES order)
    s_base: int            # base contact count sensor
    s_frc: slice           # actuatorfrc (actuator order)
    s_vel: slice           # actuatorvel (actuator order)
    foot_geoms: np.ndarray
    nsens: int


def sensor_layout(m: mujoco.MjModel) -> SensorLayout:
    def sadr(name):
        return int(m.sensor_adr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SENSOR, name)])
    jids = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, n) for n in JOINT_NAMES]
    t0 = sadr("FL_touch")
    assert [sadr(f"{f}_touch") for f in FOOT_NAMES] == list(range(t0, t0 + 4))
    f0 = sadr(ACTUATOR_NAMES[0] + "_frc")
    assert [sadr(a + "_frc") for a in ACTUATOR_NAMES] == list(range(f0, f0 + 12))
    v0 = sadr(ACTUATOR_NAMES[0] + "_vel")
    assert [sadr(a + "_vel") for a in ACTUATOR_NAMES] == list(range(v0, v0 + 12))
    return SensorLayout(
        qpos_adr=np.array([m.jnt_qposadr[j] for j in jids]),
        dof_adr=np.array([m.jnt_dofadr[j] for j in jids]),
        s_touch=slice(t0, t0 + 4), s_base=sadr("base_contact"),
        s_frc=slice(f0, f0 + 12), s_vel=slice(v0, v0 + 12),
        foot_geoms=np.array([mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, f) for f in FOOT_NAMES]),
        nsens=int(m.nsensordata),
    )


def standing_height(m: mujoco.MjModel, lay: SensorLayout) -> float:
    """Base height at which the feet (default pose, level base) touch the floor."""
    d = mujoco.MjData(m)
    d.qpos[2] = 1.0
    d.qpos[3] = 1.0
    d.qpos[lay.qpos_adr] = DEFAULT_DOF_POS
    mujoco.mj_kinematics(m, d)
    low = (d.geom_xpos[lay.foot_geoms, 2] - m.geom_size[lay.foot_geoms, 0]).min()
    return float(1.0 - low)


def obs_noise_vector() -> np.ndarray:
    """(48,) half-widths of the uniform observation noise in observation units (OBS_NOISE x scale)."""
    return np.concatenate([
        np.full(3, OBS_NOISE["lin_vel"] * OBS_SCALES["lin_vel"]),
        np.full(3, OBS_NOISE["ang_vel"] * OBS_SCALES["ang_vel"]),
        np.full(3, OBS_NOISE["gravity"] * OBS_SCALES["gravity"]),
        np.zeros(3),
        np.full(12, OBS_NOISE["dof_pos"] * OBS_SCALES["dof_pos"]),
        np.full(12, OBS_NOISE["dof_vel"] * OBS_SCALES["dof_vel"]),
        np.zeros(12)])


# ------------------------------------------------------------------ argument checks (every backend)
def check_num_envs(num_envs) -> int:
    n = int(num_envs)
    if n < 1:
        raise EnvError(f"num_envs must be >= 1, got {num_envs!r}")
    return n


def check_fixed_command(fixed_command) -> np.ndarray | None:
    """None (commands are sampled) or the command (vx, vy, wz) as a float64 array."""
    if fixed_command is None:
        return None
    fc = np.asarray(fixed_command, dtype=np.float64).reshape(-1)
    if fc.shape != (3,) or not np.all(np.isfinite(fc)):
        raise EnvError(f"fixed_command must be None or 3 finite numbers (vx, vy, wz), got {fixed_command!r}")
    return fc


# ------------------------------------------------------------------ the batched env's contract
class Go2VecEnvBase(gym.vector.VectorEnv):
    """N Go2 SaW envs stepped together, a ``gymnasium.vector.VectorEnv``; the contract every
    backend keeps (built by :func:`envs.go2.make_vec_env`; the C backends' class is
    :class:`envs.go2.Go2VecEnv`, MuJoCo Warp's :class:`envs.go2_warp.Go2WarpVecEnv`).

    ``reset(seed=None, options=None) -> (obs (N, 48), info)``, ``step(actions (N, 12)) -> (obs,
    reward, terminated, truncated, info)``, spaces ``single_observation_space``/
    ``single_action_space`` and their batched ``observation_space``/``action_space``.

    Autoreset: ``metadata["autoreset_mode"]`` is Gymnasium's ``SAME_STEP``. An env whose episode
    ends in a step is reset inside that step: the returned observation is the new episode's first,
    and ``info["final_obs"]`` (N, 48) holds the ended episode's last observation where
    ``info["_final_obs"]`` is true (zeros elsewhere); ``info["episode"]`` / ``info["_episode"]``
    give the ended episodes' return ``r``, length ``l`` and energy ``e``. A fault (a non-finite
    action, a non-finite simulator state) ends that env's episode: ``terminated`` and
    ``info["physics_unstable"]`` (N,) bool.

    Contract additions: ``energy_weights`` (per actuator, as :func:`envs.make_env`);
    ``info["command"]`` (N, 3), ``info["base_contact"]`` (N,) and ``info["torque_sq"]`` (N,)
    (unweighted sum tau^2, mean over the substeps, so that ``reward_terms["torque"] = -0.0002 * dt
    * torque_sq``); methods ``amp_obs()``, ``base_pos()``, ``base_lin_vel()``, ``set_command(cmd)``,
    ``restart_episode_clock()``, ``get_state()``/``set_state(st)``, ``close()``; attribute
    ``commands`` and the constants this initialiser sets (``reward_weights``, ``reward_dt_scale``
    (= dt, already applied to every term), ``action_clip``, ``max_episode_steps``,
    ``joint_names``, ``backend``, ``energy``, ...).
    """

    def __init__(self, num_envs: int, energy: str, backend: str):
        """Set the contract attributes, once for every backend (``energy``: the checked mode)."""
        self.num_envs = num_envs
        self.energy = energy
        self.backend = backend
        self.metadata = {"autoreset_mode": gym.vector.AutoresetMode.SAME_STEP, "render_modes": []}
        self.single_observation_space = gym.spaces.Box(-np.inf, np.inf, (OBS_DIM,), np.float32)
        self.single_action_space = gym.spaces.Box(-ACTION_CLIP, ACTION_CLIP, (ACT_DIM,), np.float32)
        self.observation_space = gym.vector.utils.batch_space(self.single_observation_space, num_envs)
        self.action_space = gym.vector.utils.batch_space(self.single_action_space, num_envs)
        self.obs_dim = OBS_DIM
        self.act_dim = ACT_DIM
        self.amp_obs_dim = AMP_OBS_DIM
        self.dt = DT
        self.sim_dt = SIM_DT
        self.decimation = DECIMATION
        self.kp = KP
        self.kd = KD
        self.action_scale = ACTION_SCALE
        self.action_clip = ACTION_CLIP
        self.default_dof_pos = DEFAULT_DOF_POS.copy()
        self.torque_limits = TORQUE_LIMITS.copy()
        self.obs_scales = dict(OBS_SCALES)
        self.reward_weights = dict(REWARD_WEIGHTS)
        self.reward_dt_scale = DT
        self.max_episode_steps = MAX_EPISODE_STEPS
        self.joint_names = JOINT_NAMES
