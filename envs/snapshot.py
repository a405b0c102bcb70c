"""Save and restore a live environment exactly, for checkpoints that resume mid-episode.

``state = env_state(env)`` returns a picklable dict; ``env = restore_env(env, state)``
puts an env built by :func:`envs.make_env` with the same arguments back into that
state (physics integration state incl. the solver warm start, RNG streams, step
counters, episode statistics), so that stepping it continues the trajectory bit
for bit. Envs whose class has ``get_state``/``set_state`` (``DMCEnv``, and the
batched ``envs.go2.Go2VecEnv``) save only their state; any other env is pickled whole.
"""

from __future__ import annotations

import pickle

from envs.wrappers import RecordEpisodeStatistics


def env_state(env) -> dict:
    base = env.unwrapped
    if isinstance(env, RecordEpisodeStatistics) and env.env is base and hasattr(base, "get_state"):
        return {"kind": "state", "stats": env.get_stats_state(), "env": base.get_state()}
    if env is base and hasattr(env, "get_state"):  # an unwrapped env with its own state (Go2VecEnv)
        return {"kind": "state", "stats": None, "env": env.get_state()}
    return {"kind": "pickle", "bytes": pickle.dumps(env)}


def restore_env(env, state: dict):
    if "kind" not in state:  # a bare ``get_state()`` dict (PPO checkpoints before the shared harness)
        env.unwrapped.set_state(state)
        return env
    if state["kind"] == "state":
        if state["stats"] is not None:
            env.set_stats_state(state["stats"])
        env.unwrapped.set_state(state["env"])
        return env
    return pickle.loads(state["bytes"])
