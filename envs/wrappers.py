"""Episode statistics with energy, in the shape of Gymnasium's RecordEpisodeStatistics."""

from __future__ import annotations

import time

import gymnasium as gym


class RecordEpisodeStatistics(gym.Wrapper):
    """Adds ``info["episode"]`` at the end of each episode.

    Keys, like Gymnasium's wrapper: ``r`` (return), ``l`` (length), ``t`` (wall
    time), plus ``e`` (total energy, ``sum`` of ``info["energy"]``), ``e_abs_torque``
    and ``e_mech_power`` (totals of both energy measures) and ``e_mean`` (energy
    per step, ``e / l``). Every env built by :func:`envs.make_env` carries it.
    """

    def __init__(self, env: gym.Env):
        super().__init__(env)
        self._start = time.perf_counter()
        self._ret = self._len = self._e = self._e_abs = self._e_mech = 0.0

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        self._start = time.perf_counter()
        self._ret = self._e = self._e_abs = self._e_mech = self._e_af = 0.0
        self._len = 0
        return obs, info

    def get_stats_state(self) -> dict:
        return {"ret": self._ret, "len": self._len, "e": self._e, "e_abs": self._e_abs, "e_mech": self._e_mech,
                "e_af": self._e_af}

    def set_stats_state(self, st: dict) -> None:
        self._ret, self._len, self._e, self._e_abs, self._e_mech = (
            st["ret"], st["len"], st["e"], st["e_abs"], st["e_mech"])
        self._e_af = st.get("e_af", self._e_abs)

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        self._ret += float(reward)
        self._len += 1
        self._e += info["energy"]
        self._e_abs += info["energy_abs_torque"]
        self._e_mech += info["energy_mech_power"]
        self._e_af += info.get("energy_abs_actuator_force", info["energy_abs_torque"])
        if terminated or truncated:
            info = dict(info)
            info["episode"] = {
                "r": self._ret,
                "l": self._len,
                "t": round(time.perf_counter() - self._start, 6),
                "e": self._e,
                "e_abs_torque": self._e_abs,
                "e_mech_power": self._e_mech,
                "e_abs_actuator_force": self._e_af,
                "e_mean": self._e / max(self._len, 1),
            }
        return obs, reward, terminated, truncated, info
