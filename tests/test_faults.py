"""Faults never kill a run and never poison weights: env faults end the episode the same way in
every env family; non-finite gradients skip the optimiser step; a run killed at random points
and resumed ends bit-equal to an uninterrupted one."""

from __future__ import annotations

import numpy as np
import pytest

import envs
from envs import go2, h1


def _nan_action(space):
    a = np.zeros(space.shape, np.float32)
    a[0] = np.nan
    return a


@pytest.mark.parametrize("env_id", ["cartpole-balance", "h1-stand", "go2-saw"])
def test_nan_action_ends_the_episode_in_every_family(env_id, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # MuJoCo may write MUJOCO_LOG.TXT
    env = envs.make_env(env_id, seed=0)
    env.reset()
    _, _, term, _, info = env.step(np.zeros(env.action_space.shape, np.float32))
    assert not term and "physics_unstable" not in info
    obs, r, term, trunc, info = env.step(_nan_action(env.action_space))
    assert term and not trunc and info["physics_unstable"] is True
    assert np.all(np.isfinite(obs)) and r == 0.0 and np.isfinite(info["energy"])
    assert "episode" in info and np.isfinite(info["episode"]["e"])  # the statistics stay finite
    obs, _ = env.reset()  # and the env goes on
    _, _, term, _, info = env.step(np.zeros(env.action_space.shape, np.float32))
    assert not term and "physics_unstable" not in info and np.all(np.isfinite(obs))


def test_dm_control_divergence_ends_the_episode_instead_of_raising(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    env = envs.make_env("cartpole-balance", seed=0)
    env.reset()
    env.unwrapped.physics.data.qvel[:] = 1e30  # dm_control raises PhysicsError on the next step
    obs, r, term, trunc, info = env.step(np.zeros(1, np.float32))
    assert term and not trunc and info["physics_unstable"] is True
    assert np.all(np.isfinite(obs)) and r == 0.0
    env.reset()
    _, _, term, _, info = env.step(np.zeros(1, np.float32))
    assert not term and "physics_unstable" not in info


def test_h1_divergence_and_nan_end_alike(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    env = h1.make("stand", seed=0)
    env.reset()
    env.data.qvel[:] = 1e20
    a = env.step(np.zeros(19))
    env.reset()
    b = env.step(np.full(19, np.nan))
    for out in (a, b):
        assert out[2] and not out[3] and out[4]["physics_unstable"] is True and out[1] == 0.0


def test_go2_vec_env_nan_action_ends_only_that_env():
    venv = go2.Go2VecEnv(num_envs=3, seed=0, num_threads=1)
    venv.reset()
    a = np.zeros((3, 12), np.float32)
    a[1, 4] = np.inf
    obs, r, term, trunc, info = venv.step(a)
    assert term.tolist() == [False, True, False] and not trunc.any()
    assert info["physics_unstable"].tolist() == [False, True, False]
    assert info["_final_obs"].tolist() == [False, True, False] and np.isfinite(info["final_obs"]).all()
    assert r[1] == 0.0 and np.isfinite(obs).all() and np.isfinite(info["energy"]).all()
    assert info["_episode"][1] and info["episode"]["l"][1] == 1
    obs, r, term, *_ = venv.step(np.zeros((3, 12)))
    assert not term.any()


def test_go2_vec_env_is_a_gymnasium_vector_env():
    import gymnasium as gym

    venv = go2.Go2VecEnv(num_envs=2, seed=0, num_threads=1)
    assert isinstance(venv, gym.vector.VectorEnv)
    assert venv.metadata["autoreset_mode"] == gym.vector.AutoresetMode.SAME_STEP
    assert venv.single_observation_space.shape == (48,) and venv.observation_space.shape == (2, 48)
    assert venv.single_action_space.shape == (12,) and venv.action_space.shape == (2, 12)
    obs, info = venv.reset(seed=3)
    assert obs.shape == (2, 48) and obs.dtype == np.float32 and isinstance(info, dict)
    assert venv.observation_space.contains(obs)
    out = venv.step(venv.action_space.sample())
    assert len(out) == 5 and out[0].shape == (2, 48)
    # Gymnasium's vector wrappers work on it unchanged
    wrapped = gym.wrappers.vector.RecordEpisodeStatistics(go2.Go2VecEnv(num_envs=2, seed=0, num_threads=1))
    wrapped.reset(seed=0)
    for _ in range(3):
        wrapped.step(np.zeros((2, 12), np.float32))
    obs2, _ = go2.Go2VecEnv(num_envs=2, seed=3, num_threads=1).reset(seed=3)
    np.testing.assert_array_equal(obs, obs2)


# ------------------------------------------------------------------------------ SIGKILL + resume
import os  # noqa: E402
import signal  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402

import torch  # noqa: E402

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
ENV = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1", PYTHONDONTWRITEBYTECODE="1")
KILL_RUNS = {
    "ppo_pegrad_go2": ["--num-envs", "4", "--num-steps", "16", "--num-minibatches", "2", "--update-epochs", "2",
                       "--actor-hidden", "32", "32", "--critic-hidden", "32", "--disc-hidden", "32", "16",
                       "--disc-batch-size", "32", "--no-cuda", "--env-threads", "1", "--num-threads", "1",
                       "--eval-every", "0", "--total-timesteps", "1280", "--checkpoint-every", "128"],
    "sac_pegrad": ["--env", "cartpole-balance", "--arch", "mlp", "--hidden-dim", "32", "--batch-size", "32",
                   "--buffer-size", "2000", "--total-timesteps", "1600", "--learning-starts", "400",
                   "--eval-every", "0", "--eval-episodes", "1", "--checkpoint-every", "200",
                   "--print-every", "100", "--log-every", "50", "--no-cuda"],
}


def _tensors_equal(a, b, path="") -> list[str]:
    """Paths where two checkpoint trees differ (tensors and arrays compared bit for bit)."""
    if isinstance(a, dict):
        if set(a) != set(b):
            return [f"{path}: keys {sorted(set(a) ^ set(b))}"]
        return [p for k in a for p in _tensors_equal(a[k], b[k], f"{path}/{k}")]
    if isinstance(a, (list, tuple)):
        if len(a) != len(b):
            return [f"{path}: lengths"]
        return [p for i, (x, y) in enumerate(zip(a, b)) for p in _tensors_equal(x, y, f"{path}/{i}")]
    if torch.is_tensor(a):
        return [] if a.dtype == b.dtype and a.shape == b.shape and torch.equal(a, b) else [path]
    if isinstance(a, np.ndarray):
        return [] if np.array_equal(a, b) else [path]
    if isinstance(a, float) and np.isnan(a):
        return [] if np.isnan(b) else [path]
    return [] if a == b else [path]


def _run(script, argv):
    return subprocess.Popen([sys.executable, os.path.join(ROOT, f"{script}.py"), *argv], cwd=ROOT, env=ENV,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def _kill_after(p, lines: int, delay: float) -> bool:
    """SIGKILL ``p`` ``delay`` s after its ``lines``-th progress line; False if it ended first."""
    seen = 0
    for line in p.stdout:
        seen += line.startswith(("iter ", "step="))
        if seen >= lines:
            time.sleep(delay)
            p.send_signal(signal.SIGKILL)
            p.wait()
            return True
    p.wait()
    return False


@pytest.mark.parametrize("script", sorted(KILL_RUNS))
def test_sigkill_at_random_points_then_resume_is_bit_equal(tmp_path, script):
    flags = KILL_RUNS[script]
    ref, d = str(tmp_path / "ref"), str(tmp_path / "killed")
    p = _run(script, flags + ["--run-dir", ref])
    out = p.communicate(timeout=600)[0]
    assert p.returncode == 0, out
    rng = np.random.default_rng(0)
    kills = 0
    for attempt in range(12):
        resume = os.path.isfile(os.path.join(d, "checkpoints", "last.pt"))
        # what scripts/sweep.sh does: the same line, --resume in place of --run-dir once a checkpoint
        # exists; the budget is not repeated on resume (the stored one holds)
        p = _run(script, ["--resume", d] if resume else flags + ["--run-dir", d])
        if kills < 3 and _kill_after(p, int(rng.integers(1, 6)), float(rng.uniform(0.0, 0.2))):
            kills += 1
            continue
        out = p.communicate(timeout=600)[0] if p.returncode is None else ""
        assert p.returncode == 0, out
        if os.path.exists(os.path.join(d, "DONE")):
            break
    assert kills == 3 and os.path.exists(os.path.join(d, "DONE"))
    a = torch.load(os.path.join(ref, "checkpoints", "last.pt"), weights_only=False)
    b = torch.load(os.path.join(d, "checkpoints", "last.pt"), weights_only=False)
    for c in (a, b):  # where the run lives and how it was started differ by construction
        c["args"] = {k: v for k, v in c["args"].items() if k not in ("run_dir", "resume")}
    diff = [p for k in a for p in _tensors_equal(a[k], b[k], k)]
    assert not diff, diff
    assert a["global_step"] == b["global_step"]


# ------------------------------------------------------------------------------ SAC: NaN gradient, physics resets
from tests.test_sac import scalars  # noqa: E402
SAC_TINY = dict(env="cartpole-balance", arch="mlp", hidden_dim=32, batch_size=32, total_timesteps=700,
                learning_starts=400, eval_every=0, eval_episodes=1, log_every=50, print_every=10_000,
                checkpoint_every=0, cuda=False)


@pytest.mark.parametrize("name", ["sac_pegrad", "sac_pcgrad"])
def test_sac_injected_nan_gradient_skips_the_step_and_the_run_goes_on(tmp_path, monkeypatch, name):
    import importlib
    module = importlib.import_module(name)
    real, calls = module.actor_gradients, {"n": 0}

    def poisoned(*a, **k):
        g_r, g_e, *rest = real(*a, **k)
        calls["n"] += 1
        if calls["n"] == 5:
            g_e = g_e.clone()
            g_e[0] = float("nan")
        return (g_r, g_e, *rest)

    monkeypatch.setattr(module, "actor_gradients", poisoned)
    module.main(module.Args(**SAC_TINY, run_dir=str(tmp_path)))
    ck = torch.load(tmp_path / "checkpoints" / "last.pt", weights_only=False)
    assert calls["n"] > 5 and all(torch.isfinite(v).all() for v in ck["actor"].values())
    assert ck["skipped_updates"] == 1
    s = scalars(tmp_path)
    assert s["losses/skipped_updates"][-1][1] == 1.0 and (tmp_path / "DONE").exists()


def test_sac_counts_physics_resets_and_goes_on(tmp_path, monkeypatch):
    import sac_pegrad
    real = sac_pegrad.make_env

    def with_a_nan_action(args, seed):
        env = real(args, seed)
        step, n = env.step, {"k": 0}

        def faulty(action):
            n["k"] += 1
            return step(np.full_like(action, np.nan) if n["k"] in (450, 600) else action)

        env.step = faulty
        return env

    monkeypatch.setattr(sac_pegrad, "make_env", with_a_nan_action)
    sac_pegrad.main(sac_pegrad.Args(**SAC_TINY, run_dir=str(tmp_path)))
    s = scalars(tmp_path)
    assert s["charts/physics_resets"][-1][1] == 2.0 and (tmp_path / "DONE").exists()
    assert torch.load(tmp_path / "checkpoints" / "last.pt", weights_only=False)["physics_resets"] == 2
