"""MuJoCo Warp backend of the Go2 SaW task: ``make_vec_env(num_envs=N, backend="warp", device="cuda")``.

    from envs.go2 import make_vec_env
    venv = make_vec_env(num_envs=4096, seed=0, backend="warp", device="cuda")   # or device="cpu"
    obs, info = venv.reset()                              # torch (N, 48) float32 on the device
    obs, reward, terminated, truncated, info = venv.step(actions)   # actions: (N, 12) tensor

Same task, constants and contract as the C backends of :mod:`envs.go2`: every constant and the
contract's base class are read from :mod:`envs.go2_task` (nothing is redefined here, and nothing
of :mod:`envs.go2` is imported). What runs where:

* **Warp (the device)**: the physics (``mujoco_warp.step``, 4 substeps per policy step), the PD
  law (the compiled model's affine servos, as on the C backends: ``tau = clip(Kp (q* - q) - Kd qd,
  +-limit)`` applied in every substep) and the per-substep energy accumulation (one small Warp
  kernel after every substep: sum w|tau|, sum w|tau qd|, sum tau^2, foot touch > 1 N, base-floor
  contact). The 4 substeps and the accumulation are captured once as a graph (a CUDA graph on
  the GPU; on the CPU Warp replays the recorded launches, 1.4-8x faster than launching them).
* **torch (the same device)**: observations, noise, commands and their resampling, the reward
  terms, terminations, auto-resets, pushes and domain randomisation, batched over the N envs on
  tensors that share memory with the Warp arrays (``warp.to_torch``); no per-env Python loop.
  Domain randomisation writes the batched model fields ``geom_friction``, ``body_mass`` and
  ``body_inertia`` (one row per world, no model copies) and recomputes the mass-dependent
  constants (``dof_invweight0``, ``body_invweight0``, ``body_subtreemass``) exactly as the C
  backends' ``mj_setConst`` does, in batched torch (:class:`InertiaConstants`).

**The difference from the C backends (the one place it is documented):** the values ``reset``
(``(obs, info)``, as on the C backends) and ``step`` return, ``info`` (``final_obs`` included),
``amp_obs()``, ``base_pos()``, ``base_lin_vel()`` and ``commands`` are **torch tensors on the
env's device** (float32; booleans for the flags; int64
episode lengths) instead of numpy arrays; ``step`` takes a tensor (or anything
``torch.as_tensor`` accepts). The physics runs in float32 (MuJoCo Warp's precision) instead of
float64. Random draws come from one ``torch.Generator`` on the device (seeded with ``seed``)
instead of one numpy stream per env, so for the same seed the two backends draw different
initial states, commands, pushes, noise and model parameters; ``sampler`` is the one object all
draws go through (tests swap in one that replays the C backend's streams). ``get_state`` returns
CPU numpy arrays (checkpoints are device-independent).

Model: the GPU-friendly variant :data:`envs.go2_task.GPU_MODEL_OPTIONS` by default (feet and base
contacts only, 10 Newton iterations, 20 line-search iterations, no IMU sensors) with
:data:`envs.go2_task.WARP_NCONMAX` contacts and :data:`envs.go2_task.WARP_NJMAX` constraint rows per world;
``model_options`` overrides it (``{}`` = go2_task.xml as written).

Kernel cache: Warp's own, ``$WARP_CACHE_PATH`` if set, else ``~/.cache/warp/<warp version>``
(see :func:`kernel_cache_dir`). The first step on a machine compiles MuJoCo Warp's kernels (about
a minute on a CPU); later processes load them from the cache in about a second.
"""

from __future__ import annotations

import math

import numpy as np
import torch

import warp as wp

wp.config.quiet = True
wp.config.log_level = getattr(wp, "LOG_WARNING", 30)  # no "Module ... load" line per kernel

import mujoco  # noqa: E402
import mujoco_warp as mjw  # noqa: E402

from envs import go2_task  # noqa: E402
from envs.energy import check_energy_mode, check_energy_weights  # noqa: E402
from envs.errors import EnvError  # noqa: E402

#: batched (one row per world) model fields: the randomised ones and the constants derived from them
DR_FIELDS = ("geom_friction", "body_mass", "body_inertia")
DERIVED_FIELDS = ("body_invweight0", "dof_invweight0", "body_subtreemass")


def kernel_cache_dir() -> str:
    """The directory Warp keeps its compiled kernels in (``$WARP_CACHE_PATH`` or Warp's default)."""
    wp.init()
    return str(wp.config.kernel_cache_dir)


def default_device() -> str:
    """"cuda" where both Warp and torch can use a GPU (they share its memory), else "cpu"."""
    return "cuda" if wp.is_cuda_available() and torch.cuda.is_available() else "cpu"


@wp.kernel
def _accumulate(frc: wp.array2d(dtype=float), vel: wp.array2d(dtype=float), sens: wp.array2d(dtype=float),
                w: wp.array(dtype=float), touch0: int, base_adr: int, contact_min: float, scale: float,
                e_abs: wp.array(dtype=float), e_mech: wp.array(dtype=float), tau_sq: wp.array(dtype=float),
                contact: wp.array2d(dtype=int), base: wp.array(dtype=int)):
    """After one substep: add the substep's energies (x 1/DECIMATION: the mean over substeps), OR
    the foot-contact and base-contact flags."""
    i = wp.tid()
    a = float(0.0)
    mech = float(0.0)
    sq = float(0.0)
    for j in range(frc.shape[1]):
        f = frc[i, j]
        a += w[j] * wp.abs(f)
        mech += w[j] * wp.abs(f * vel[i, j])
        sq += f * f
    e_abs[i] += a * scale
    e_mech[i] += mech * scale
    tau_sq[i] += sq * scale
    for k in range(4):
        if sens[i, touch0 + k] > contact_min:
            contact[i, k] = 1
    if sens[i, base_adr] > 0.5:
        base[i] = 1


# ------------------------------------------------------------------ math (torch, batched)
def quat_to_mat(q: torch.Tensor) -> torch.Tensor:
    """(N, 4) unit quaternions (w, x, y, z) -> (N, 3, 3) rotation (body -> world)."""
    w, x, y, z = q.unbind(-1)
    return torch.stack([
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1).reshape(-1, 3, 3)


def roll_pitch(q: torch.Tensor):
    w, x, y, z = q.unbind(-1)
    roll = torch.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = torch.asin(torch.clamp(2 * (w * y - z * x), -1.0, 1.0))
    return roll, pitch


# ------------------------------------------------------------------ random draws
class TorchSampler:
    """Every random draw of the Warp backend, batched over the N envs from one torch.Generator.

    Each method draws for all N envs and returns full-size tensors; the caller keeps the rows of
    ``mask`` (so no host synchronisation is needed to find them)."""

    def __init__(self, n: int, device: torch.device, seed: int | None, nbody: int):
        self.n, self.device, self.nbody = n, device, nbody
        self.gen = torch.Generator(device=device)
        if seed is None:
            self.gen.seed()
        else:
            self.gen.manual_seed(int(seed))

    def _u(self, shape, lo, hi):
        return torch.rand(shape, generator=self.gen, device=self.device) * (hi - lo) + lo

    def command(self, mask):
        n = self.n
        zero = self._u((n,), 0.0, 1.0) < go2_task.ZERO_COMMAND_PROB
        c = torch.stack([self._u((n,), *go2_task.COMMAND_RANGES[k]) for k in ("vx", "vy", "wz")], -1)
        small = torch.hypot(c[:, 0], c[:, 1]) < go2_task.SMALL_COMMAND
        c = torch.cat([torch.where(small[:, None], 0.0, c[:, :2]), c[:, 2:]], -1)
        return torch.where(zero[:, None], 0.0, c)

    def reset(self, mask, randomize: bool, command: bool) -> dict:
        n, out = self.n, {}
        if randomize:
            out["friction"] = self._u((n,), *go2_task.FRICTION_RANGE)
            out["mass_scale"] = self._u((n, self.nbody), *go2_task.LINK_MASS_SCALE)
            out["base_mass_add"] = self._u((n,), *go2_task.BASE_MASS_ADD)
        out["joint"] = self._u((n, 12), -go2_task.INIT_JOINT_NOISE, go2_task.INIT_JOINT_NOISE)
        out["vel"] = self._u((n, 6), -go2_task.INIT_VEL_NOISE, go2_task.INIT_VEL_NOISE)
        if command:
            out["command"] = self.command(mask)
        return out

    def push(self, mask):
        return self._u((self.n, 2), -go2_task.PUSH_VEL, go2_task.PUSH_VEL)

    def obs_noise(self, mask):
        return self._u((self.n, go2_task.OBS_DIM), -1.0, 1.0)

    def get_state(self):
        return self.gen.get_state()

    def set_state(self, s):
        self.gen.set_state(s)


# ------------------------------------------------------------------ mass-dependent model constants
class InertiaConstants:
    """``dof_invweight0``, ``body_invweight0`` and ``body_subtreemass`` of N randomised models, in
    batched torch: what ``mj_setConst`` computes (the C backends call it after randomising).

    At qpos0 the joint-space inertia is affine in the per-body masses and principal inertias:
    ``M = diag(armature) + sum_b m_b Jp_b' Jp_b + sum_b,l I_bl (Jr_b' r_bl)(r_bl' Jr_b)`` with the
    body Jacobians at the body's centre of mass (``Jp``, ``Jr``) and its principal axes ``r_bl``
    (none of which depend on the masses). They are computed once with C MuJoCo; each call then
    inverts N 18x18 matrices (float64) and takes MuJoCo's averages: diag(M^-1) per dof (a free
    joint's 3 translations and 3 rotations averaged), mean diag(J M^-1 J') per body for translation
    and rotation (one falling back on the other below mjMINVAL, zero for the world and welded bodies).
    Equal to mj_setConst to float64 round-off (tested) and far cheaper on the GPU than
    ``mujoco_warp.set_const`` (a few batched ops instead of ~100 kernel launches)."""

    def __init__(self, m: mujoco.MjModel, device: torch.device):
        d = mujoco.MjData(m)
        d.qpos[:] = m.qpos0
        mujoco.mj_kinematics(m, d)
        mujoco.mj_comPos(m, d)
        nv, nb = m.nv, m.nbody
        jp, jr = np.zeros((nb, 3, nv)), np.zeros((nb, 3, nv))
        for b in range(1, nb):
            mujoco.mj_jacBodyCom(m, d, jp[b], jr[b], b)
        rot = d.ximat.reshape(nb, 3, 3)
        jr_axes = np.einsum("bkl,bki->bli", rot, jr)                    # r_bl' Jr_b
        avg = np.zeros((nv, nv))                                        # dof averaging of MuJoCo
        for j in range(m.njnt):
            adr, t = m.jnt_dofadr[j], m.jnt_type[j]
            groups = {int(mujoco.mjtJoint.mjJNT_FREE): ((0, 3), (3, 6)),
                      int(mujoco.mjtJoint.mjJNT_BALL): ((0, 3),)}.get(int(t), ((0, 1),))
            for a, b in groups:
                avg[adr + a:adr + b, adr + a:adr + b] = 1.0 / (b - a)
        sub = np.zeros((nb, nb))                                        # sub[b, c] = c in subtree(b)
        for c in range(nb):
            b = c
            while True:
                sub[b, c] = 1.0
                if b == 0:
                    break
                b = m.body_parentid[b]
        f64 = dict(dtype=torch.float64, device=device)
        self.arm = torch.as_tensor(np.diag(m.dof_armature), **f64)
        self.P = torch.as_tensor(np.einsum("bki,bkj->bij", jp, jp), **f64)
        self.Q = torch.as_tensor(np.einsum("bli,blj->blij", jr_axes, jr_axes), **f64)
        self.jp, self.jr = torch.as_tensor(jp, **f64), torch.as_tensor(jr, **f64)
        self.avg = torch.as_tensor(avg, **f64)
        self.sub = torch.as_tensor(sub, **f64)
        self.moving = torch.as_tensor((m.body_weldid != 0) & (np.arange(nb) != 0), device=device)

    def __call__(self, mass: torch.Tensor, inertia: torch.Tensor):
        """(N, nbody) masses, (N, nbody, 3) inertias -> dof_invweight0 (N, nv), body_invweight0
        (N, nbody, 2), body_subtreemass (N, nbody), float64."""
        mass, inertia = mass.double(), inertia.double()
        M = self.arm + torch.einsum("nb,bij->nij", mass, self.P) + torch.einsum("nbl,blij->nij", inertia, self.Q)
        minv = torch.linalg.inv_ex(M).inverse  # _ex: no error check, so no host sync on the GPU
        dof = minv.diagonal(dim1=1, dim2=2) @ self.avg.T
        tr = torch.einsum("bki,nij,bkj->nb", self.jp, minv, self.jp) / 3.0
        rt = torch.einsum("bki,nij,bkj->nb", self.jr, minv, self.jr) / 3.0
        tiny = mujoco.mjMINVAL
        tr, rt = torch.where((tr < tiny) & (rt > tiny), rt, tr), torch.where((rt < tiny) & (tr > tiny), tr, rt)
        body = torch.where(self.moving[:, None], torch.stack([tr, rt], -1), 0.0)
        return dof, body, mass @ self.sub.T


# ------------------------------------------------------------------ simulation core
class WarpSim:
    """N Go2 worlds of one MuJoCo Warp model (batched randomised fields), stepped one policy step
    (DECIMATION substeps) at a time. ``qpos``/``qvel``/``ctrl`` are torch views of the Warp arrays."""

    def __init__(self, num_envs: int, device: str, model_options: dict | None, batched_model: bool,
                 energy_weights: np.ndarray, graph: bool | None = None):
        self.n = int(num_envs)
        opts = dict(go2_task.GPU_MODEL_OPTIONS) if model_options is None else dict(model_options)
        self.model_options = opts
        self.mjm = go2_task.load_model(pd=True, **opts)
        self.layout = go2_task.sensor_layout(self.mjm)
        self.wp_device = wp.get_device(device)
        self.device = torch.device(wp.device_to_torch(self.wp_device))
        m = self.mjm
        self.nq, self.nv, self.nu, self.nbody = m.nq, m.nv, m.nu, m.nbody
        d0 = mujoco.MjData(m)  # qpos0: the model's standing-height pose (a placeholder until reset)
        mujoco.mj_forward(m, d0)
        batch = {f: self.n for f in DR_FIELDS + DERIVED_FIELDS} if batched_model else {}
        with wp.ScopedDevice(self.wp_device):
            self.m = mjw.put_model(m, batch_sizes=batch)
            # hitting the solver's iteration limit is silent in C MuJoCo too; keep the buffer warnings
            if hasattr(mjw, "OverflowType"):
                self.m.opt.warn_overflow &= ~int(mjw.OverflowType.ITERATIONS | mjw.OverflowType.LS_ITERATIONS)
            self.d = mjw.put_data(m, d0, nworld=self.n, nconmax=go2_task.WARP_NCONMAX, njmax=go2_task.WARP_NJMAX)
            self._w = wp.array(np.asarray(energy_weights, np.float32), dtype=float)
            self._e_abs = wp.zeros(self.n, dtype=float)
            self._e_mech = wp.zeros(self.n, dtype=float)
            self._tau_sq = wp.zeros(self.n, dtype=float)
            self._contact = wp.zeros((self.n, 4), dtype=int)
            self._base = wp.zeros(self.n, dtype=int)
        t = wp.to_torch
        self.qpos, self.qvel, self.ctrl = t(self.d.qpos), t(self.d.qvel), t(self.d.ctrl)
        self.e_abs, self.e_mech, self.tau_sq = t(self._e_abs), t(self._e_mech), t(self._tau_sq)
        self.contact, self.base_contact = t(self._contact), t(self._base)
        if batched_model:
            self.geom_friction = t(self.m.geom_friction)     # (N, ngeom, 3)
            self.body_mass = t(self.m.body_mass)             # (N, nbody)
            self.body_inertia = t(self.m.body_inertia)       # (N, nbody, 3)
            self._derived = [t(getattr(self.m, f)) for f in DERIVED_FIELDS]
            self._inertia_constants = InertiaConstants(m, self.device)
        self._graph = None
        if graph is None or graph:  # a captured graph per policy step (Warp replays graphs on a CPU too)
            # one policy step as a graph (CUDA graph, or Warp's CPU replay: no Python launch overhead);
            # the warm-up run loads every module before the capture (it steps the placeholder state,
            # which reset() overwrites)
            with wp.ScopedDevice(self.wp_device):
                self._substeps()
                with wp.ScopedCapture(self.wp_device) as cap:
                    self._substeps()
                wp.synchronize_device(self.wp_device)  # the warm-up ran on Warp's stream; torch writes next
            self._graph = cap.graph
        self.qpos.copy_(torch.as_tensor(m.qpos0, dtype=torch.float32, device=self.device))
        self.qvel.zero_()

    # ---- stepping
    def _substeps(self) -> None:
        lay = self.layout
        self.d.qacc_warmstart.zero_()   # as mujoco.rollout: every policy step starts cold
        for a in (self._e_abs, self._e_mech, self._tau_sq, self._contact, self._base):
            a.zero_()
        for _ in range(go2_task.DECIMATION):
            mjw.step(self.m, self.d)
            wp.launch(_accumulate, dim=self.n,
                      inputs=[self.d.actuator_force, self.d.actuator_velocity, self.d.sensordata, self._w,
                              lay.s_touch.start, lay.s_base, go2_task.CONTACT_FORCE_MIN, 1.0 / go2_task.DECIMATION],
                      outputs=[self._e_abs, self._e_mech, self._tau_sq, self._contact, self._base])

    def _streams(self):
        """(warp stream, torch stream) of the device, or (None, None) on the CPU."""
        if not self.wp_device.is_cuda:
            return None, None
        return wp.get_stream(self.wp_device), wp.stream_from_torch(torch.cuda.current_stream(self.device))

    def step(self, ctrl: torch.Tensor) -> None:
        """One policy step with PD targets ``ctrl`` (N, 12, actuator order); results in the views."""
        self.ctrl.copy_(ctrl)
        ws, ts = self._streams()
        if ws is not None:
            ws.wait_stream(ts)          # Warp waits for torch's writes (GPU-side, no host sync)
        with wp.ScopedDevice(self.wp_device):
            if self._graph is not None:
                wp.capture_launch(self._graph)
            else:
                self._substeps()
        if ts is not None:
            ts.wait_stream(ws)          # torch waits for Warp's results

    def set_const(self) -> None:
        """Recompute the mass-dependent model constants of every world (after randomisation), as
        the C backends' ``mj_setConst`` (see :class:`InertiaConstants`)."""
        dof, body, sub = self._inertia_constants(self.body_mass, self.body_inertia)
        for dst, x in zip(self._derived, (body, dof, sub)):
            dst.copy_(x.reshape(dst.shape))

    def close(self) -> None:
        self._graph = None


# ------------------------------------------------------------------ the batched env
class Go2WarpVecEnv(go2_task.Go2VecEnvBase):
    """The Go2 SaW task on MuJoCo Warp; build it as ``make_vec_env(..., backend="warp", device=...)``.

    Same constructor and methods as :class:`envs.go2.Go2VecEnv` (the contract:
    :class:`envs.go2_task.Go2VecEnvBase`); ``num_threads`` is ignored;
    ``device`` "cuda" (default when available) or "cpu" (Warp's CPU device); ``model_options``
    (default :data:`envs.go2_task.GPU_MODEL_OPTIONS`); ``graph`` (replay a captured graph of the policy
    step, default True; False launches the kernels one by one, same results). Tensors in and out:
    see the module docstring."""

    def __init__(self, num_envs: int = 1, seed: int | None = 0, energy: str = "abs_torque",
                 fixed_command=None, domain_randomization: bool = True, obs_noise: bool = True,
                 energy_weights=None, backend: str = "warp", num_threads: int | None = None,
                 model_options: dict | None = None, device: str | None = None, graph: bool | None = None):
        if backend != "warp":
            raise EnvError(f"Go2WarpVecEnv is the warp backend, got backend={backend!r}")
        energy = check_energy_mode(energy)
        w = check_energy_weights(energy_weights, 12)
        fc = go2_task.check_fixed_command(fixed_command)
        n = go2_task.check_num_envs(num_envs)
        device = default_device() if device is None else str(device)
        if device.split(":")[0] not in ("cuda", "cpu"):
            raise EnvError(f"unknown device {device!r} for the warp backend; valid choices: cuda, cpu")
        super().__init__(n, energy, "warp")  # the contract attributes, as on the C backends
        self.domain_randomization = bool(domain_randomization)
        self.obs_noise = bool(obs_noise)
        self.sim = WarpSim(n, device, model_options, self.domain_randomization, w, graph=graph)
        self.kp = float(self.sim.mjm.actuator_gainprm[0, 0])  # KP unless model_options' kp
        self.device = dev = self.sim.device
        f32 = dict(dtype=torch.float32, device=dev)
        self.fixed_command = None if fc is None else torch.as_tensor(fc, **f32)
        # task constants on the device
        lay = self.sim.layout
        self._qpos_adr = torch.as_tensor(lay.qpos_adr, device=dev)
        self._dof_adr = torch.as_tensor(lay.dof_adr, device=dev)
        self._q_to_act = torch.as_tensor(go2_task.QPOS_TO_ACT, device=dev)
        self._default = torch.as_tensor(go2_task.DEFAULT_DOF_POS, **f32)
        self._noise_vec = torch.as_tensor(go2_task.obs_noise_vector(), **f32)
        self._cmd_scale = torch.as_tensor(go2_task.OBS_SCALES["commands"], **f32)
        self._weights_dt = {k: v * go2_task.DT for k, v in go2_task.REWARD_WEIGHTS.items()}
        self.h0 = go2_task.standing_height(self.sim.mjm, lay) + go2_task.INIT_CLEARANCE
        mjm = self.sim.mjm
        self._base_body = mujoco.mj_name2id(mjm, mujoco.mjtObj.mjOBJ_BODY, "base")
        self._base_mass = torch.as_tensor(mjm.body_mass, **f32)
        self._base_inertia = torch.as_tensor(mjm.body_inertia, **f32)
        self._base_friction = torch.as_tensor(mjm.geom_friction, **f32)
        # per-env task state
        self.commands_t = torch.zeros(n, 3, **f32)
        self.last_actions = torch.zeros(n, 12, **f32)
        self.air_time = torch.zeros(n, 4, **f32)
        self.last_contact = torch.zeros(n, 4, dtype=torch.bool, device=dev)
        self.episode_step = torch.zeros(n, dtype=torch.int64, device=dev)
        self.ep_return = torch.zeros(n, dtype=torch.float64, device=dev)
        self.ep_energy = torch.zeros(n, dtype=torch.float64, device=dev)
        self._all = torch.ones(n, dtype=torch.bool, device=dev)
        # on CUDA the reset path runs every step (masked, no host sync); on the CPU only when needed
        self._masked_resets = dev.type == "cuda"
        self.sampler = TorchSampler(n, dev, seed, self.nbody)

    @property
    def nbody(self) -> int:
        return self.sim.nbody

    @property
    def commands(self) -> torch.Tensor:
        return self.commands_t

    # ---- resets
    def seed(self, seed) -> None:
        self.sampler = TorchSampler(self.num_envs, self.device, seed, self.nbody)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """Reset every env (``seed`` reseeds the generator); returns ``(obs (N, 48) float32 on the
        device, {"command": (N, 3)})``."""
        if seed is not None:
            self.seed(seed)
        self._reset(self._all)
        return self._observe(self._all), {"command": self.commands_t.clone()}

    def _reset(self, mask: torch.Tensor) -> None:
        s = self.sim
        draws = self.sampler.reset(mask, self.domain_randomization, self.fixed_command is None)
        m1 = mask[:, None]
        if self.domain_randomization:
            fr = self._base_friction.expand(self.num_envs, -1, -1).clone()
            fr[:, :, 0] = draws["friction"][:, None]
            s.geom_friction.copy_(torch.where(mask[:, None, None], fr, s.geom_friction))
            scale = draws["mass_scale"].clone()
            scale[:, 0] = 1.0
            b = self._base_body
            scale[:, b] = (self._base_mass[b] + draws["base_mass_add"]) / self._base_mass[b]
            s.body_mass.copy_(torch.where(m1, self._base_mass * scale, s.body_mass))
            s.body_inertia.copy_(torch.where(mask[:, None, None], self._base_inertia * scale[:, :, None], s.body_inertia))
            s.set_const()
        qpos = torch.zeros(self.num_envs, s.nq, dtype=torch.float32, device=self.device)
        qpos[:, 2] = self.h0
        qpos[:, 3] = 1.0
        qpos[:, self._qpos_adr] = self._default + draws["joint"]
        qvel = torch.zeros(self.num_envs, s.nv, dtype=torch.float32, device=self.device)
        qvel[:, :6] = draws["vel"]
        s.qpos.copy_(torch.where(m1, qpos, s.qpos))
        s.qvel.copy_(torch.where(m1, qvel, s.qvel))
        cmd = draws["command"] if self.fixed_command is None else self.fixed_command.expand(self.num_envs, 3)
        self.commands_t.copy_(torch.where(m1, cmd, self.commands_t))
        self.last_actions.masked_fill_(m1, 0.0)
        self.air_time.masked_fill_(m1, 0.0)
        self.last_contact.masked_fill_(m1, False)
        self.episode_step.masked_fill_(mask, 0)
        self.ep_return.masked_fill_(mask, 0.0)
        self.ep_energy.masked_fill_(mask, 0.0)

    # ---- observations
    def _base_quantities(self):
        s = self.sim
        rot = quat_to_mat(s.qpos[:, 3:7])
        lin_b = torch.einsum("nji,nj->ni", rot, s.qvel[:, 0:3])
        return rot, lin_b, s.qvel[:, 3:6], -rot[:, 2, :]

    def _observe(self, mask: torch.Tensor) -> torch.Tensor:
        """Observations (N, 48) of every env; noise drawn for the envs of ``mask``."""
        s, sc = self.sim, go2_task.OBS_SCALES
        _, lin_b, ang_b, grav_b = self._base_quantities()
        obs = torch.cat([lin_b * sc["lin_vel"], ang_b * sc["ang_vel"], grav_b * sc["gravity"],
                         self.commands_t * self._cmd_scale, (s.qpos[:, self._qpos_adr] - self._default) * sc["dof_pos"],
                         s.qvel[:, self._dof_adr] * sc["dof_vel"], self.last_actions * sc["actions"]], -1)
        if self.obs_noise:
            obs = obs + self.sampler.obs_noise(mask) * self._noise_vec
        return obs

    def amp_obs(self) -> torch.Tensor:
        """(N, 24) joint positions + velocities (qpos order) of the current states."""
        return torch.cat([self.sim.qpos[:, self._qpos_adr], self.sim.qvel[:, self._dof_adr]], -1)

    def base_pos(self) -> torch.Tensor:
        return self.sim.qpos[:, 0:3].clone()

    def base_lin_vel(self) -> torch.Tensor:
        """World-frame base linear velocity (N, 3)."""
        return self.sim.qvel[:, 0:3].clone()

    def feet_contact(self) -> torch.Tensor:
        """(N, 4) bool: which feet (FL FR RL RR) touched the floor in the last step (unfiltered)."""
        return self.last_contact.clone()

    # ---- the step
    def step(self, actions):
        n, s, W = self.num_envs, self.sim, self._weights_dt
        a = torch.as_tensor(actions, dtype=torch.float32, device=self.device).reshape(n, go2_task.ACT_DIM)
        bad_action = ~torch.isfinite(a).all(-1)  # simulated with a zero action, then ended (as the C backends)
        a = torch.where(bad_action[:, None], 0.0, a).clamp(-go2_task.ACTION_CLIP, go2_task.ACTION_CLIP)
        targets = self._default + go2_task.ACTION_SCALE * a
        s.step(targets[:, self._q_to_act])
        self.last_actions.copy_(a)
        self.episode_step += 1

        e_abs, e_mech, tau_sq = s.e_abs.clone(), s.e_mech.clone(), s.tau_sq.clone()
        _, lin_b, ang_b, _ = self._base_quantities()
        roll, pitch = roll_pitch(s.qpos[:, 3:7])
        height = s.qpos[:, 2]

        contact = s.contact.bool()
        contact_filt = contact | self.last_contact
        self.last_contact = contact
        first_contact = (self.air_time > 0.0) & contact_filt
        self.air_time += go2_task.DT
        cmd = self.commands_t
        moving = torch.hypot(cmd[:, 0], cmd[:, 1]) > go2_task.AIR_TIME_COMMAND_MIN
        air = ((self.air_time - go2_task.AIR_TIME_THRESHOLD) * first_contact).sum(-1) * moving
        self.air_time *= ~contact_filt

        sig = go2_task.TRACKING_SIGMA
        terms = {
            "lin_vel_xy": torch.exp(-((cmd[:, :2] - lin_b[:, :2]) ** 2).sum(-1) / sig),
            "ang_vel_yaw": torch.exp(-((cmd[:, 2] - ang_b[:, 2]) ** 2) / sig),
            "feet_air_time": air,
            "lin_vel_z": lin_b[:, 2] ** 2,
            "ang_vel_xy": (ang_b[:, :2] ** 2).sum(-1),
            "orientation": roll ** 2 + pitch ** 2,
            "torque": tau_sq,
        }
        terms = {k: v * W[k] for k, v in terms.items()}
        reward = sum(terms[k] for k in go2_task.TASK_REWARD_TERMS)

        base_contact = s.base_contact.bool()
        terminated = base_contact | (roll.abs() > go2_task.MAX_ROLL) | (pitch.abs() > go2_task.MAX_PITCH) | \
            (height < go2_task.MIN_BASE_HEIGHT)
        # faults end the episode (terminated, info["physics_unstable"]) as on the C backends; no host sync
        unstable = bad_action | ~torch.isfinite(s.qpos).all(-1) | ~torch.isfinite(s.qvel).all(-1) | \
            ~(torch.isfinite(e_abs) & torch.isfinite(e_mech) & torch.isfinite(tau_sq))
        terminated = terminated | unstable
        terms = {k: torch.where(unstable, 0.0, torch.nan_to_num(v)) for k, v in terms.items()}
        reward = torch.where(unstable, 0.0, reward)
        e_abs, e_mech, tau_sq = (torch.where(unstable, 0.0, x) for x in (e_abs, e_mech, tau_sq))
        truncated = (self.episode_step >= go2_task.MAX_EPISODE_STEPS) & ~terminated
        energy = e_mech if self.energy == "mech_power" else e_abs  # gear 1: abs_torque == abs_actuator_force
        self.ep_return += reward
        self.ep_energy += energy
        amp = self.amp_obs()

        alive = ~(terminated | truncated)
        if self.fixed_command is None:
            res = alive & (self.episode_step % go2_task.COMMAND_RESAMPLE_STEPS == 0)
            self.commands_t.copy_(torch.where(res[:, None], self.sampler.command(res), self.commands_t))
        if self.domain_randomization:
            push = alive & (self.episode_step % go2_task.PUSH_STEPS == 0)
            s.qvel[:, 0:2] = torch.where(push[:, None], self.sampler.push(push), s.qvel[:, 0:2])

        obs = self._observe(self._all)
        done = terminated | truncated
        info = {"reward_terms": terms, "energy": energy, "energy_abs_torque": e_abs,
                "energy_abs_actuator_force": e_abs, "energy_mech_power": e_mech,
                "amp_obs": amp, "command": self.commands_t.clone(), "torque_sq": tau_sq,
                "base_contact": base_contact, "physics_unstable": unstable, "_episode": done, "_final_obs": done,
                "episode": {"r": torch.where(done, self.ep_return, 0.0), "l": torch.where(done, self.episode_step, 0),
                            "e": torch.where(done, self.ep_energy, 0.0)}}
        info["final_obs"] = torch.where(done[:, None], torch.nan_to_num(obs, nan=0.0, posinf=0.0, neginf=0.0), 0.0)
        if self._masked_resets or bool(done.any()):
            self._reset(done)
            obs = torch.where(done[:, None], self._observe(done), obs)
        return obs, reward, terminated, truncated, info

    # ---- commands, clocks
    def set_command(self, cmd) -> None:
        """As :meth:`envs.go2.Go2VecEnv.set_command` (N, 3) or (3,)."""
        c = torch.as_tensor(np.asarray(cmd, dtype=np.float32) if not torch.is_tensor(cmd) else cmd,
                            dtype=torch.float32, device=self.device).broadcast_to(self.num_envs, 3)
        self.commands_t.copy_(c)
        if self.fixed_command is not None:
            self.fixed_command = None if not bool((c == c[0]).all()) else c[0].clone()

    def restart_episode_clock(self) -> None:
        self.episode_step.zero_()

    # ---- explicit state (tests, checkpoints)
    def set_env_state(self, qpos=None, qvel=None, mask=None) -> None:
        """Overwrite the physics state (rows of ``mask``, all if None) with (N, 19) / (N, 18) values."""
        m = self._all if mask is None else torch.as_tensor(mask, device=self.device)
        for name, x in (("qpos", qpos), ("qvel", qvel)):
            if x is not None:
                dst = getattr(self.sim, name)
                dst.copy_(torch.where(m[:, None], torch.as_tensor(x, dtype=torch.float32, device=self.device), dst))

    def set_model_params(self, friction=None, body_mass=None, body_inertia=None) -> None:
        """Set the randomised model fields of every world: geom friction (N, ngeom, 3), body mass
        (N, nbody), body inertia (N, nbody, 3); then recompute the derived constants."""
        if not self.domain_randomization:
            raise EnvError("set_model_params needs domain_randomization=True (batched model fields)")
        s = self.sim
        for dst, x in ((s.geom_friction, friction), (s.body_mass, body_mass), (s.body_inertia, body_inertia)):
            if x is not None:
                dst.copy_(torch.as_tensor(np.asarray(x), dtype=torch.float32, device=self.device))
        s.set_const()

    _TASK_TENSORS = ("commands_t", "last_actions", "air_time", "last_contact", "episode_step", "ep_return",
                     "ep_energy")

    def get_state(self) -> dict:
        """Everything needed to continue exactly (CPU numpy arrays; the generator state)."""
        s = self.sim

        def host(x):  # a copy (on the CPU device .cpu().numpy() would share the live memory)
            return x.detach().cpu().numpy().copy()
        st = {"backend": "warp", "qpos": host(s.qpos), "qvel": host(s.qvel), "rng": self.sampler.get_state().cpu(),
              "fixed_command": None if self.fixed_command is None else host(self.fixed_command)}
        st.update({k: host(getattr(self, k)) for k in self._TASK_TENSORS})
        if self.domain_randomization:
            st["models"] = (host(s.geom_friction), host(s.body_mass), host(s.body_inertia))
        return st

    def set_state(self, st: dict) -> None:
        if st.get("backend") != "warp":
            raise EnvError("this state is not from the warp backend (backends keep different states)")
        if st["qpos"].shape[0] != self.num_envs:
            raise EnvError(f"saved state holds {st['qpos'].shape[0]} envs, this env has {self.num_envs}")
        for k in self._TASK_TENSORS:
            getattr(self, k).copy_(torch.as_tensor(st[k], device=self.device))
        self.fixed_command = None if st["fixed_command"] is None else \
            torch.as_tensor(st["fixed_command"], dtype=torch.float32, device=self.device)
        self.sampler.set_state(st["rng"])
        if "models" in st:
            self.set_model_params(*st["models"])
        self.set_env_state(st["qpos"], st["qvel"])

    def close(self) -> None:
        self.sim.close()
