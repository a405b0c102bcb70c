"""PEGrad environments: one entry point for every task, each reporting energy.

    import envs
    env = envs.make_env("dog-run", seed=0)            # dm_control suite task
    obs, info = env.reset()
    obs, r, terminated, truncated, info = env.step(env.action_space.sample())
    info["energy"], info["energy_abs_torque"], info["energy_mech_power"]

    venv = envs.make_vec_env(num_envs=64, seed=0, backend="rollout")   # the batched Go2 (PPO)

Env ids:
* every dm_control suite task as ``domain-task`` (``dog-run``, ``quadruped-walk``,
  ``cheetah-run``, ``point_mass-easy``, ...);
* the HumanoidBench-style Unitree H1 tasks ``h1-*`` (module :mod:`envs.h1`);
* the Unitree Go2 standing-and-walking task ``go2-*`` (module :mod:`envs.go2`).

All ids are also registered with Gymnasium as ``pegrad/<id>-v0`` so that
``gymnasium.make("pegrad/dog-run-v0")`` works.
"""

from __future__ import annotations

import difflib
import importlib

import gymnasium as gym

from envs.energy import ENERGY_MODES, EnergyError, EnergyMeter, check_energy_mode
from envs.errors import EnvError
from envs.snapshot import env_state, restore_env
from envs.wrappers import RecordEpisodeStatistics

__all__ = [
    "DMC_ENVS",
    "ENERGY_MODES",
    "PAPER_TASKS",
    "EnvError",
    "env_state",
    "restore_env",
    "EnergyMeter",
    "RecordEpisodeStatistics",
    "list_envs",
    "make_env",
    "make_vec_env",
]

#: the ten simulated tasks of the paper
PAPER_TASKS = (
    "quadruped-walk", "quadruped-run",
    "dog-stand", "dog-walk", "dog-trot", "dog-run",
    "h1-stand", "h1-walk", "h1-run", "h1-sit_simple",
)


# dm_control suite task names, without importing dm_control (fast, and listed for errors).
_DMC_TASKS = {
    "acrobot": ("swingup", "swingup_sparse"),
    "ball_in_cup": ("catch",),
    "cartpole": ("balance", "balance_sparse", "swingup", "swingup_sparse", "two_poles", "three_poles"),
    "cheetah": ("run",),
    "dog": ("stand", "walk", "trot", "run", "fetch"),
    "finger": ("spin", "turn_easy", "turn_hard"),
    "fish": ("upright", "swim"),
    "hopper": ("stand", "hop"),
    "humanoid": ("stand", "walk", "run", "run_pure_state"),
    "humanoid_CMU": ("stand", "walk", "run"),
    "lqr": ("lqr_2_1", "lqr_6_2"),
    "manipulator": ("bring_ball", "bring_peg", "insert_ball", "insert_peg"),
    "pendulum": ("swingup",),
    "point_mass": ("easy", "hard"),
    "quadruped": ("walk", "run", "escape", "fetch"),
    "reacher": ("easy", "hard"),
    "stacker": ("stack_2", "stack_4"),
    "swimmer": ("swimmer6", "swimmer15"),
    "walker": ("stand", "walk", "run"),
}
DMC_ENVS = tuple(f"{d}-{t}" for d, ts in _DMC_TASKS.items() for t in ts)

# Robot task families live in their own modules: prefix -> (module, task names).
_FAMILIES = {
    "h1": ("envs.h1", ("stand", "walk", "run", "sit_simple")),
    "go2": ("envs.go2", ("saw",)),
}


def _family_envs() -> tuple[str, ...]:
    return tuple(f"{p}-{t}" for p, (_, ts) in _FAMILIES.items() for t in ts)


def list_envs() -> tuple[str, ...]:
    """Every env id :func:`make_env` accepts."""
    return DMC_ENVS + _family_envs()


def _unknown(env_id: str) -> EnvError:
    valid = list_envs()
    close = difflib.get_close_matches(str(env_id), valid, n=3)
    hint = f" (did you mean {', '.join(close)}?)" if close else ""
    return EnvError(f"unknown env id {env_id!r}{hint}; valid choices: {', '.join(valid)}")


def make_env(env_id: str, seed: int | None = 0, energy: str = "abs_torque", energy_weights=None,
             record_stats: bool = True, **options) -> gym.Env:
    """Build the env ``env_id``.

    Args:
        env_id: one of :func:`list_envs`.
        seed: seed of the first ``reset()`` (later resets continue the stream).
        energy: ``"abs_torque"`` (sum |actuator force|, the paper's) or
            ``"mech_power"`` (sum |force * velocity|); selects ``info["energy"]``.
        energy_weights: per-actuator weights of the energy, default all ones.
        record_stats: wrap in :class:`RecordEpisodeStatistics` (``info["episode"]``).
        **options: env-specific options (e.g. ``render_mode="rgb_array"``).
    """
    check_energy_mode(energy)  # raises EnergyError (a ValueError) naming the modes
    if not isinstance(env_id, str) or "-" not in env_id:
        raise _unknown(env_id)
    prefix, task = env_id.split("-", 1)
    if prefix in _FAMILIES:
        module, tasks = _FAMILIES[prefix]
        if task not in tasks:
            raise _unknown(env_id)
        env = importlib.import_module(module).make(task, seed=seed, energy=energy,
                                                   energy_weights=energy_weights, **options)
    elif prefix in _DMC_TASKS and task in _DMC_TASKS[prefix]:
        from envs.dmc import DMCEnv
        try:
            env = DMCEnv(prefix, task, seed=seed, energy=energy, energy_weights=energy_weights, **options)
        except TypeError as e:
            raise EnvError(f"bad option for {env_id}: {e}") from None
    else:
        raise _unknown(env_id)
    return RecordEpisodeStatistics(env) if record_stats else env


def _register_all() -> None:
    for env_id in list_envs():
        gid = f"pegrad/{env_id}-v0"
        if gid not in gym.registry:
            gym.register(id=gid, entry_point="envs:make_env", kwargs={"env_id": env_id, "record_stats": False},
                         disable_env_checker=False)


def __getattr__(name: str):
    """``envs.make_vec_env`` is :func:`envs.go2.make_vec_env` (the batched Go2 on every backend),
    imported on first use so that ``import envs`` does not load MuJoCo."""
    if name == "make_vec_env":
        from envs.go2 import make_vec_env
        return make_vec_env
    raise AttributeError(f"module 'envs' has no attribute {name!r}")


_register_all()
