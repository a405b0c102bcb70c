"""scripts/go2_replay_demo.py: the AMP demonstration trot played through the Go2 env's action
interface (issue 38). A few steps each, 2 robots (2 shared CPU cores)."""

from __future__ import annotations

import os
import sys

import numpy as np
import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
sys.path.insert(0, os.path.join(ROOT, "scripts"))
import go2_replay_demo as R  # noqa: E402
from envs import go2  # noqa: E402


@pytest.fixture(scope="module")
def frames():
    return R.demo_clip()


def test_open_loop_targets_are_the_demo_positions(frames):
    """Open loop: the PD targets the env applies (default + 0.25 clip(a)) are the demo's joints."""
    out = R.run_episode("open_loop", robots=2, seconds=0.1, frames=frames, record=True)
    for t in (0, 3):
        np.testing.assert_allclose(out["trace"][t]["targets"], np.broadcast_to(frames[t, :12], (2, 12)),
                                   rtol=0, atol=1e-12)
    assert frames.shape == (400, 24)  # clip walk_0.50: 8 s at 50 Hz


def test_feedback_targets_and_loop():
    """demo_fb: target = q_demo + 3 (q_demo - q) from the observation's q; zero command: default
    pose; the clip's steady part loops with a whole number of gait periods."""
    fr = np.zeros((60, 24))
    fr[:, :12] = go2.DEFAULT_DOF_POS + 0.1
    pol = R.Replay("demo_fb", fr, 1)
    obs = np.zeros((1, 48))
    obs[0, 9] = 0.5 * 2.0  # the command vx 0.5 (observation scale 2)
    obs[0, 12:24] = 0.05   # q - q_default
    q = go2.DEFAULT_DOF_POS + 0.05
    np.testing.assert_allclose(pol.targets(obs)[0], fr[0, :12] + 3.0 * (fr[0, :12] - q), atol=1e-12)
    obs[0, 9] = 0.0
    np.testing.assert_allclose(pol.targets(obs)[0], go2.DEFAULT_DOF_POS + 3.0 * (go2.DEFAULT_DOF_POS - q), atol=1e-12)
    assert R.demo_index(399, 400) == 399 and R.demo_index(400, 400) == R.LOOP_START
    assert ((400 - R.LOOP_START) * go2.DT / 0.35) % 1 == pytest.approx(0.0, abs=1e-9)


def test_standing_stays_put_and_scores_the_standing_tracking(frames):
    out = R.run_episode("stand", robots=2, seconds=0.6, frames=frames)
    assert out["falls"] == 0 and abs(out["distance_m"]) < 0.05
    assert out["mean_abs_action"] == 0.0
    # standing still under 0.5 m/s: exp(-0.25 / 0.25) = 0.37 (a little drift either way)
    assert 0.3 < out["tracking"] < 0.45
    assert out["task_per_step"] == pytest.approx(sum(out["terms"][k] for k in go2.TASK_REWARD_TERMS), rel=1e-9)


def test_generator_controller_moves_forward(frames):
    """The generator's controller (the one that recorded the demos) walks off within 1.6 s."""
    out = R.run_episode("generator", robots=1, seconds=1.6, frames=frames)
    assert out["falls"] == 0 and out["distance_m"] > 0.2 and out["speed_mps"] > 0.2


def test_a_policy_is_scored_like_a_controller(frames):
    """mode "policy": a callable on float32 observations; the zero policy is the standing controller,
    and standing keeps all four feet on the floor."""
    seen = []

    def zero(obs):
        seen.append(obs.dtype)
        return np.zeros((obs.shape[0], 12), np.float32)

    a = R.run_episode("policy", robots=2, seconds=1.0, frames=frames, policy=zero)
    b = R.run_episode("stand", robots=2, seconds=1.0, frames=frames)
    assert seen and all(d == np.float32 for d in seen)
    for k in ("distance_m", "tracking", "task_per_step", "sum_abs_tau"):
        assert a[k] == pytest.approx(b[k], rel=1e-9, abs=1e-12)
    assert min(b["duty_factor"]) > 0.9  # on the floor from the landing on (the start drops it 2 cm)
    with pytest.raises(ValueError, match="needs a policy"):
        R.run_episode("policy", robots=1, seconds=0.04, frames=frames)
