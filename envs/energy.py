"""Energy accounting shared by every environment in this package.

The paper's energy per control step is ``e = sum_m w_m |tau_m|`` over the
actuators, with ``tau_m`` the physical torque (or force) the motor applies at its
joint or tendon: ``tau_m = gear_m * f_m``, where ``f_m`` is MuJoCo's
``data.actuator_force`` (actuator space, before the transmission) and ``gear_m``
the transmission's first gear entry (``model.actuator_gear[m, 0]``). Modes:

* ``abs_torque`` (default): ``sum_m w_m |gear_m f_m|``, the generalised force at the joint;
* ``abs_actuator_force``: ``sum_m w_m |f_m|``, the actuator-space force (identical to
  ``abs_torque`` when every gear is 1, as on dog, quadruped, H1 and Go2; it differs
  on e.g. cheetah or cartpole, whose actuators have gears);
* ``mech_power``: ``sum_m w_m |f_m v_m|`` with ``v_m`` MuJoCo's ``data.actuator_velocity``
  (actuator space, ``v_m = gear_m * qdot``), so ``f_m v_m`` is the mechanical power the
  actuator delivers to its joint or tendon (gear-independent by construction).

A control step spans several physics substeps and the force can change inside
it (filtered actuators, PD loops), so both quantities are averaged over the
substeps of the control step: call :meth:`EnergyMeter.add` once after every
``mj_step`` (when ``actuator_force`` holds the force that was applied during
that substep) and :meth:`EnergyMeter.read` once per control step.
"""

from __future__ import annotations

import numpy as np

ENERGY_MODES = ("abs_torque", "abs_actuator_force", "mech_power")


class EnergyError(ValueError):
    """Bad energy configuration (unknown mode, weight vector of the wrong size)."""


def check_energy_mode(mode: str) -> str:
    if mode not in ENERGY_MODES:
        raise EnergyError(f"unknown energy mode {mode!r}; valid choices: {', '.join(ENERGY_MODES)}")
    return mode


def check_energy_weights(weights, nu: int) -> np.ndarray:
    """Per-actuator weights (heterogeneous motors); ``None`` means all ones, a number weighs every actuator alike."""
    if weights is None:
        return np.ones(nu, dtype=np.float64)
    w = np.asarray(weights, dtype=np.float64)
    w = np.full(nu, float(w)) if w.ndim == 0 else w.reshape(-1)
    if w.shape != (nu,):
        raise EnergyError(f"energy_weights has {w.size} entries but the model has {nu} actuators; pass {nu} weights or None")
    if not np.all(np.isfinite(w)) or np.any(w < 0):
        raise EnergyError("energy_weights must be finite and non-negative")
    return w


def check_gear(gear, nu: int) -> np.ndarray:
    """Per-actuator gear (``model.actuator_gear[:, 0]``); ``None`` means all ones."""
    if gear is None:
        return np.ones(nu, dtype=np.float64)
    g = np.asarray(gear, dtype=np.float64).reshape(-1)
    if g.shape != (nu,):
        raise EnergyError(f"gear has {g.size} entries but the model has {nu} actuators")
    return g


class EnergyMeter:
    """Averages ``sum w|g f|``, ``sum w|f|`` and ``sum w|f v|`` over the substeps of one control step.

    ``add`` only copies the two vectors into a small buffer (it runs once per
    physics substep, the hot path); the reductions happen once per control step
    in ``read``.
    """

    def __init__(self, nu: int, mode: str = "abs_torque", weights=None, max_substeps: int = 64, gear=None):
        self.mode = check_energy_mode(mode)
        self.weights = check_energy_weights(weights, nu)
        self._uniform = bool(np.all(self.weights == 1.0))
        gear = np.abs(check_gear(gear, nu))
        self._unit_gear = bool(np.all(gear == 1.0))  # then abs_torque is abs_actuator_force, exactly
        self._wg = self.weights * gear  # weights of |f| in abs_torque
        self._f = np.zeros((max_substeps, nu))
        self._v = np.zeros((max_substeps, nu))
        self._n = 0

    def reset(self) -> None:
        self._n = 0

    def add(self, force: np.ndarray, velocity: np.ndarray) -> None:
        """Record one substep: ``force`` and ``velocity`` in actuator space, shape (nu,)."""
        n = self._n
        if n == len(self._f):  # more substeps than foreseen: grow the buffers
            self._f = np.concatenate([self._f, np.zeros_like(self._f)])
            self._v = np.concatenate([self._v, np.zeros_like(self._v)])
        self._f[n] = force
        self._v[n] = velocity
        self._n = n + 1

    def add_data(self, data) -> None:
        """Record from a ``mujoco.MjData`` right after ``mj_step``."""
        self.add(data.actuator_force, data.actuator_velocity)

    def read(self) -> dict:
        """Per-control-step averages over the recorded substeps, then reset."""
        n = self._n
        if n == 0:
            abs_f = abs_t = mech = 0.0
        else:
            f, v = self._f[:n], self._v[:n]
            if self._uniform:
                abs_f = float(np.abs(f).sum()) / n
                mech = float(np.abs(f * v).sum()) / n
            else:
                abs_f = float(np.abs(f).sum(axis=0) @ self.weights) / n
                mech = float(np.abs(f * v).sum(axis=0) @ self.weights) / n
            abs_t = abs_f if self._unit_gear else float(np.abs(f).sum(axis=0) @ self._wg) / n
        self._n = 0
        out = {"energy_abs_torque": abs_t, "energy_abs_actuator_force": abs_f, "energy_mech_power": mech}
        out["energy"] = out[f"energy_{self.mode}"]
        return out
