"""dm_control suite tasks behind a Gymnasium interface, with energy accounting.

* observation: the task's observation dict flattened in dm_control's own order,
  ``float32`` (dog 223, quadruped 78);
* action: ``Box(-1, 1)`` mapped linearly onto the actuators' control range;
* reward: the task's own reward, unchanged;
* episode end: ``terminated`` when the task terminates (discount given by the
  task, stored in ``info["discount"]``), ``truncated`` at the task's time limit;
* ``info`` carries ``energy``, ``energy_abs_torque`` and ``energy_mech_power``
  (see :mod:`envs.energy`), averaged over the physics substeps of the step.

The step reproduces ``dm_control.rl.control.Environment.step`` exactly (same
MuJoCo calls in the same order, so trajectories are bit-identical to raw
dm_control), but runs the physics one substep at a time to read the actuator
force that was applied in each substep.
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")  # headless default; users can override

import gymnasium as gym
import mujoco
import numpy as np
from dm_control.rl.control import PhysicsError

from envs.energy import EnergyMeter


def _flat_dim(spec_or_obs) -> int:
    return int(sum(int(np.prod(v.shape)) for v in spec_or_obs.values()))


class DMCEnv(gym.Env):
    metadata = {"render_modes": ["rgb_array"], "render_fps": 60}

    def __init__(
        self,
        domain: str,
        task: str,
        seed: int | None = 0,
        energy: str = "abs_torque",
        energy_weights=None,
        render_mode: str | None = None,
        render_size: tuple[int, int] = (240, 320),
        camera_id: int = 0,
        task_kwargs: dict | None = None,
    ):
        from dm_control import suite

        task_kwargs = dict(task_kwargs or {})
        task_kwargs.setdefault("random", seed)
        self._env = suite.load(domain, task, task_kwargs=task_kwargs)
        self._physics = self._env.physics
        self._task = self._env.task
        self._model = self._physics.model.ptr
        self._data = self._physics.data.ptr
        self._n_sub = int(self._env._n_sub_steps)
        self._step_limit = self._env._step_limit
        self._rk4 = self._physics.model.opt.integrator == mujoco.mjtIntegrator.mjINT_RK4.value
        if self._physics.legacy_step is False:
            raise RuntimeError("DMCEnv expects dm_control's legacy stepping")

        aspec = self._env.action_spec()
        self._act_low = np.asarray(aspec.minimum, dtype=np.float64) * np.ones(aspec.shape)
        self._act_high = np.asarray(aspec.maximum, dtype=np.float64) * np.ones(aspec.shape)
        self._act_scale = (self._act_high - self._act_low) / 2.0
        self._act_mid = (self._act_high + self._act_low) / 2.0
        obs_dim = _flat_dim(self._env.observation_spec())
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (obs_dim,), np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, aspec.shape, np.float32)

        m_ = self._physics.model
        self.meter = EnergyMeter(m_.nu, energy, energy_weights, gear=np.array(m_.actuator_gear[:, 0]))
        self.render_mode = render_mode
        self._render_size = render_size
        self._camera_id = camera_id
        self._seed = seed
        self._steps = 0
        self.spec_id = f"{domain}-{task}"

    # ------------------------------------------------------------------ API
    @property
    def physics(self):
        return self._physics

    @property
    def control_dt(self) -> float:
        return self._env.control_timestep()

    def _obs(self) -> np.ndarray:
        obs = self._task.get_observation(self._physics)
        return np.concatenate([np.ravel(v) for v in obs.values()]).astype(np.float32)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        if seed is None and self._seed is not None:
            seed, self._seed = self._seed, None  # the constructor's seed governs the first episode
        super().reset(seed=seed)
        if seed is not None:
            self._task._random = np.random.RandomState(int(self.np_random.integers(2**31 - 1)))
        self._env.reset()
        # dm_control leaves some velocity-stage fields (actuator_velocity) stale after a reset;
        # recompute every derived quantity from the state so the first substep's power is right.
        mujoco.mj_forward(self._model, self._data)
        self._steps = 0
        self.meter.reset()
        return self._obs(), {}

    def step(self, action):
        a = np.asarray(action, dtype=np.float64)
        if not np.all(np.isfinite(a)):  # never handed to MuJoCo: the episode ends here
            return self._unstable_step()
        a = np.minimum(np.maximum(a, -1.0), 1.0)
        ctrl = self._act_mid + self._act_scale * a
        physics, model, data, meter = self._physics, self._model, self._data, self.meter
        self._task.before_step(ctrl, physics)
        # Same call sequence as dm_control's legacy Physics.step(n), one substep at a time.
        try:
            with physics.check_invalid_state():
                if self._rk4:
                    for _ in range(self._n_sub):
                        mujoco.mj_step(model, data)
                        meter.add(data.actuator_force, data.actuator_velocity)
                else:
                    mujoco.mj_step2(model, data)
                    meter.add(data.actuator_force, data.actuator_velocity)
                    for _ in range(self._n_sub - 1):
                        mujoco.mj_step(model, data)
                        meter.add(data.actuator_force, data.actuator_velocity)
                mujoco.mj_step1(model, data)
        except PhysicsError:  # a divergence ends the episode instead of the run
            return self._unstable_step()
        self._task.after_step(physics)
        reward = float(self._task.get_reward(physics) or 0.0)
        self._steps += 1
        info = meter.read()
        discount = self._task.get_termination(physics)
        terminated = discount is not None
        truncated = (not terminated) and self._steps >= self._step_limit
        if terminated:
            info["discount"] = float(discount)
        self._env._reset_next_step = terminated or truncated
        return self._obs(), reward, terminated, truncated, info

    def _unstable_step(self):
        """A step that could not be simulated (non-finite action, physics divergence): terminated,
        zero reward and energy, a finite observation, ``info["physics_unstable"] = True``."""
        self.meter.reset()
        info = self.meter.read()
        info["physics_unstable"] = True
        info["discount"] = 0.0
        self._steps += 1
        self._env._reset_next_step = True
        obs = np.nan_to_num(self._obs(), nan=0.0, posinf=0.0, neginf=0.0)
        return obs, 0.0, True, False, info

    # ------------------------------------------------------- checkpointing
    def get_state(self) -> dict:
        """Everything needed to continue this episode exactly (see :mod:`envs.snapshot`)."""
        spec = int(mujoco.mjtState.mjSTATE_INTEGRATION)
        buf = np.empty(mujoco.mj_stateSize(self._model, spec))
        mujoco.mj_getState(self._model, self._data, buf, spec)
        task_attrs = {k: v for k, v in vars(self._task).items()
                      if k != "_random" and isinstance(v, (bool, int, float, np.ndarray))}
        return {
            "mj_state": buf, "task_random": self._task.random.get_state(), "task_attrs": task_attrs,
            "np_random": None if self._np_random is None else self._np_random.bit_generator.state,
            "steps": self._steps, "seed": self._seed, "reset_next": self._env._reset_next_step,
        }

    def set_state(self, st: dict) -> None:
        mujoco.mj_setState(self._model, self._data, st["mj_state"], int(mujoco.mjtState.mjSTATE_INTEGRATION))
        mujoco.mj_step1(self._model, self._data)  # position/velocity stages, as after a step; keeps warm start
        self._task._random.set_state(st["task_random"])
        for k, v in st["task_attrs"].items():
            setattr(self._task, k, v)
        if st["np_random"] is not None:
            self.np_random.bit_generator.state = st["np_random"]
        self._steps, self._seed, self._env._reset_next_step = st["steps"], st["seed"], st["reset_next"]
        self.meter.reset()

    def render(self):
        h, w = self._render_size
        return self._physics.render(height=h, width=w, camera_id=self._camera_id)

    def close(self):
        self._env.close()
