"""The shipped Go2 policies (docs/results/go2/policies/: the penalty baseline and PEGrad, both at Kp 80):
each TorchScript export loads and acts as the snapshot it was exported from, and walks the walking
protocol at the gain its policy.json records (and stands at zero command)."""

import json
import os

import numpy as np
import pytest
import torch

import ppo_pegrad_go2 as P
from envs.go2 import Go2VecEnv
from envs.go2_protocols import ProtocolConfig, standing, walking

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
POLICIES = {"penalty-kp80": "penalty", "pegrad-kp80-tstep": "pegrad"}  # folder: the method that trained it
both = pytest.mark.parametrize("name", sorted(POLICIES))


def shipped(name):
    d = os.path.join(ROOT, "docs", "results", "go2", "policies", name)
    meta = json.load(open(os.path.join(d, "policy.json")))
    ts = torch.jit.load(os.path.join(d, meta["files"]["torchscript"]))
    return d, meta, ts, lambda o: ts(torch.as_tensor(np.asarray(o, np.float32))).detach().numpy()


@both
def test_the_export_acts_as_its_snapshot(name):
    d, meta, ts, policy = shipped(name)
    snap = torch.load(os.path.join(d, f"policy_{meta['global_step']}.pt"), weights_only=False)
    assert snap["args"]["kp"] == meta["kp"] == 80.0 and meta["method"] == POLICIES[name] == snap["args"]["method"]
    ref = P.load_policy(snap)
    v = Go2VecEnv(num_envs=2, seed=0, num_threads=1, domain_randomization=False, obs_noise=False,
                  fixed_command=(0.5, 0.0, 0.0), model_options={"kp": meta["kp"]})
    obs, _ = v.reset()
    for _ in range(20):
        act = policy(obs)
        assert act.shape == (2, meta["act_dim"]) and np.isfinite(act).all()
        np.testing.assert_allclose(act, ref(obs), rtol=1e-5, atol=1e-6)
        obs, *_ = v.step(act)
    v.close()


@both
def test_the_shipped_policy_walks_and_stands_on_the_protocols(name):
    _, meta, _, policy = shipped(name)
    cfg = ProtocolConfig(robots=2, model_options={"kp": meta["kp"]})
    w = walking(policy, cfg, seed=12345)
    assert w["walk/success"] == 1.0 and w["walk/distance"] >= 3.66 - 1e-9, w
    assert standing(policy, cfg, seed=12345)["stand/success"] == 1.0


@both
def test_the_gain_is_part_of_the_policy(name):
    """At the paper's Kp 20 the same policy does not walk (its robots fall): the gain in policy.json
    is what a deployment must use."""
    _, _, _, policy = shipped(name)
    w = walking(policy, ProtocolConfig(robots=2, model_options={"kp": 20.0}), seed=12345)
    assert w["walk/success"] == 0.0 and w["walk/no_fall"] < 1.0
