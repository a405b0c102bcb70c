"""Tests of ppo_pegrad_go2.py: GAE, style reward, discriminator, projections, end-to-end runs,
export, CLI errors and exact resume. Tiny settings everywhere (2 shared CPU cores)."""

from __future__ import annotations

import glob
import json
import math
import os
import subprocess
import sys

import numpy as np
import pytest
import torch
from hypothesis import given, settings, strategies as st

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
import ppo_pegrad_go2 as P  # noqa: E402  (importing must not train)

torch.set_num_threads(1)

TINY = ["--num-envs", "4", "--num-steps", "16", "--num-minibatches", "2", "--update-epochs", "2",
        "--actor-hidden", "32", "32", "--critic-hidden", "32", "--disc-hidden", "32", "16",
        "--disc-batch-size", "32", "--no-cuda", "--env-threads", "1", "--num-threads", "1"]


def scalars(run_dir: str) -> dict:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
    out = {}
    for f in sorted(glob.glob(os.path.join(run_dir, "events.*"))):
        ea = EventAccumulator(f, size_guidance={"scalars": 0})
        ea.Reload()
        for tag in ea.Tags()["scalars"]:
            for e in ea.Scalars(tag):
                out[(tag, e.step)] = e.value
    return out


def run(argv):
    return P.main(P.parse_args(argv))


# ------------------------------------------------------------------------------ GAE
def test_gae_truncation_and_termination_hand_computed():
    g, lam = 0.9, 0.8
    # env 0: truncated at t=1 (bootstrap from V(final_obs) = 5.0); env 1: terminated at t=0
    r = torch.tensor([[1.0, 1.0], [2.0, 1.0], [3.0, 1.0]])
    v = torch.tensor([[0.5, 1.0], [0.6, 2.0], [0.7, 3.0]])
    final_v = torch.tensor([[0.0, 9.0], [5.0, 0.0], [0.0, 0.0]])  # critic on final_obs where done
    last_v = torch.tensor([0.8, 4.0])
    term = torch.tensor([[False, True], [False, False], [False, False]])
    trunc = torch.tensor([[False, False], [True, False], [False, False]])
    nv = P.bootstrap_values(v, final_v, last_v, term | trunc)
    assert torch.equal(nv, torch.tensor([[0.6, 9.0], [5.0, 3.0], [0.8, 4.0]]))
    adv, ret = P.gae(r, v, nv, term, trunc, g, lam)
    # env 0 by hand: d2 = 3 + .9*.8 - .7; d1 = 2 + .9*5 - .6 (truncation: bootstrapped, recursion cut);
    # d0 = 1 + .9*.6 - .5, A0 = d0 + .9*.8*A1
    a2, a1 = 3 + 0.9 * 0.8 - 0.7, 2 + 0.9 * 5.0 - 0.6
    a0 = 1 + 0.9 * 0.6 - 0.5 + 0.72 * a1
    # env 1: termination at t=0 drops V(s1) (=9 would be wrong): A0 = 1 - 1 = 0
    b2 = 1 + 0.9 * 4.0 - 3.0
    b1 = 1 + 0.9 * 3.0 - 2.0 + 0.72 * b2
    b0 = 1 - 1.0
    expect = torch.tensor([[a0, b0], [a1, b1], [a2, b2]])
    assert torch.allclose(adv, expect, atol=1e-6)
    assert torch.allclose(ret, expect + v, atol=1e-6)
    # both objectives at once (K = 2): energy objective with its own numbers (2x reward, 3x values)
    r2 = torch.stack([r, 2 * r], -1)
    v2 = torch.stack([v, 3 * v], -1)
    nv2 = P.bootstrap_values(v2, torch.stack([final_v, 3 * final_v], -1), torch.stack([last_v, 3 * last_v], -1),
                             term | trunc)
    adv2, _ = P.gae(r2, v2, nv2, term, trunc, g, lam)
    assert torch.allclose(adv2[..., 0], expect, atol=1e-6)
    e_env0_a1 = 4 + 0.9 * 15.0 - 1.8
    e_env0_a0 = 2 + 0.9 * 1.8 - 1.5 + 0.72 * e_env0_a1
    assert math.isclose(adv2[1, 0, 1].item(), e_env0_a1, rel_tol=1e-6)
    assert math.isclose(adv2[0, 0, 1].item(), e_env0_a0, rel_tol=1e-6)
    assert math.isclose(adv2[0, 1, 1].item(), 2 - 3.0, abs_tol=1e-6)


def test_energy_terminal_bootstrap_treats_a_fall_as_a_truncation_for_energy_only():
    """--energy-terminal bootstrap: the energy column's GAE at a termination equals its GAE with that
    termination read as a truncation (bootstrapped from V_e(final_obs), recursion stopped); the task
    column is unchanged; at the terminal step, by hand: A_e = e + gamma V_e(final_obs) - V_e."""
    gen = torch.Generator().manual_seed(3)
    T, N, g, lam = 5, 3, 0.99, 0.95
    r, v, nv = (torch.randn(T, N, 2, generator=gen, dtype=torch.float64) for _ in range(3))
    term = torch.zeros(T, N, dtype=torch.bool); term[1, 0] = term[3, 2] = True
    trunc = torch.zeros(T, N, dtype=torch.bool); trunc[2, 1] = True
    keep = torch.tensor([False, True])
    cut, _ = P.gae(r, v, nv, term, trunc, g, lam)
    boot, _ = P.gae(r, v, nv, term, trunc, g, lam, keep_bootstrap=keep)
    as_trunc, _ = P.gae(r[..., 1], v[..., 1], nv[..., 1], torch.zeros_like(term), term | trunc, g, lam)
    assert torch.equal(boot[..., 0], cut[..., 0])
    assert torch.allclose(boot[..., 1], as_trunc, atol=1e-12)
    assert math.isclose(boot[1, 0, 1].item(), (r[1, 0, 1] + g * nv[1, 0, 1] - v[1, 0, 1]).item(), rel_tol=1e-12)
    assert math.isclose(cut[1, 0, 1].item(), (r[1, 0, 1] - v[1, 0, 1]).item(), rel_tol=1e-12)
    assert not torch.allclose(boot[..., 1], cut[..., 1])  # the flag changes the terminations' energy advantage
    assert torch.equal(boot[:, 1], cut[:, 1])  # an env without a termination is untouched


def test_lambda_scalarisation_is_the_penalised_reward_advantage():
    """A_r - lam A_e equals the GAE of r - lam * dt * e (GAE is linear in reward and value)."""
    gen = torch.Generator().manual_seed(1)
    T, N, lam, dt, scale = 6, 3, 0.05, 0.02, 1e-3
    r, e = torch.randn(T, N, generator=gen, dtype=torch.float64), 50 + torch.randn(T, N, generator=gen, dtype=torch.float64)
    vr, ve = torch.randn(T + 1, N, generator=gen, dtype=torch.float64), torch.randn(T + 1, N, generator=gen, dtype=torch.float64)
    term = torch.zeros(T, N, dtype=torch.bool); term[2, 0] = True
    trunc = torch.zeros(T, N, dtype=torch.bool); trunc[4, 1] = True
    adv, _ = P.gae(torch.stack([r, scale * e], -1), torch.stack([vr[:-1], ve[:-1]], -1),
                   torch.stack([vr[1:], ve[1:]], -1), term, trunc, 0.99, 0.95)
    pen, _ = P.gae(r - lam * dt * e, vr[:-1] - lam * dt * ve[:-1] / scale, vr[1:] - lam * dt * ve[1:] / scale,
                   term, trunc, 0.99, 0.95)
    assert torch.allclose(P.scalarised_advantage(adv, lam, dt, scale), pen, atol=1e-10)
    assert not torch.allclose(P.scalarised_advantage(adv, 2 * lam, dt, scale), pen, atol=1e-3)


# ------------------------------------------------------------------------------ AMP
def test_style_reward_formula():
    logits = torch.tensor([-30.0, -3.0, -0.5, 0.0, 0.7, 4.0, 12.0, 80.0], dtype=torch.float64)
    for eps in (1e-4, 1e-2):
        expect = -torch.log(torch.clamp(1 - torch.sigmoid(logits), min=eps))
        got = P.style_reward(logits, eps)
        assert torch.allclose(got, expect, rtol=1e-6, atol=1e-9), (eps, got, expect)
        assert got.max().item() == pytest.approx(-math.log(eps))  # capped by eps
    assert P.style_reward(torch.tensor([0.0])).item() == pytest.approx(math.log(2.0))


def test_discriminator_gradient_penalty_on_demo_data():
    from envs.go2 import load_demos
    torch.manual_seed(0)
    demos = load_demos()
    frames = torch.as_tensor(demos.frames)
    assert frames.shape[1] == 24
    mean, std = torch.cat([frames.mean(0)] * 2), torch.cat([frames.std(0).clamp_min(1e-3)] * 2)
    disc = P.Discriminator(24, (1024, 256), mean, std)
    rng = np.random.default_rng(0)
    ds, ds2 = (torch.as_tensor(x) for x in demos.sample_pairs(256, rng))
    ps, ps2 = ds + 0.3 * torch.randn_like(ds), ds2 + 0.3 * torch.randn_like(ds2)
    loss, d = P.discriminator_loss(disc, ds, ds2, ps, ps2, gp_coef=5.0)
    assert torch.isfinite(loss) and torch.isfinite(d["grad_penalty"]) and d["grad_penalty"] > 0
    assert loss.item() == pytest.approx(d["bce"].item() + 5.0 * d["grad_penalty"].item(), rel=1e-5)
    loss.backward()  # the penalty is differentiable w.r.t. the discriminator's weights
    assert all(torch.isfinite(p.grad).all() for p in disc.parameters())
    # a constant discriminator (last layer zeroed) has zero input gradient: the penalty sees it
    with torch.no_grad():
        disc.net[-1].weight.zero_()
    _, d0 = P.discriminator_loss(disc, ds, ds2, ps, ps2, gp_coef=5.0)
    assert d0["grad_penalty"].item() == 0.0
    # a few steps separate demo from policy pairs (accuracy above chance)
    disc = P.Discriminator(24, (64, 32), mean, std)
    opt = torch.optim.Adam(disc.parameters(), lr=1e-3)
    for _ in range(60):
        loss, d = P.discriminator_loss(disc, ds, ds2, ps, ps2, gp_coef=0.1)
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert 0.5 * (d["acc_demo"] + d["acc_policy"]).item() > 0.8


# ------------------------------------------------------------------------------ projections
def _pegrad_reference(g_r, g_e):
    """Algorithm 1 literally, with its if (reference for the branch-free version)."""
    perp = g_e - (g_r @ g_e) / (g_r @ g_r) * g_r
    if perp.norm() > g_r.norm():
        perp = perp * g_r.norm() / perp.norm()
    return g_r + perp


vec = st.lists(st.floats(-10, 10, allow_nan=False, width=64), min_size=6, max_size=6)


@settings(max_examples=150, deadline=None)
@given(vec, vec, st.floats(0.01, 100.0))
def test_pegrad_projection_properties(a, b, scale):
    g_r = torch.tensor(a, dtype=torch.float64)
    g_e = torch.tensor(b, dtype=torch.float64) * scale
    upd, d = P.pegrad_project(g_r, g_e)  # one contract in every script: (update, stats)
    perp = upd - g_r
    assert torch.isfinite(upd).all() and torch.isfinite(perp).all()
    assert all(torch.isfinite(v) for v in d.values())
    nr = g_r.norm()
    assert perp.norm() <= nr * (1 + 1e-9) + 1e-12                   # norm bound
    assert torch.allclose(upd, g_r + perp)
    if nr > 1e-3:
        assert abs(perp @ g_r) <= 1e-9 * nr * max(g_e.norm(), 1.0)  # orthogonality
        assert torch.allclose(upd, _pegrad_reference(g_r, g_e), atol=1e-9)
        upd_par, _ = P.pegrad_project(g_r, -2.5 * g_r)    # parallel (even opposed) => g_R
        perp_par = upd_par - g_r
        assert torch.allclose(upd_par, g_r, atol=1e-9) and perp_par.norm() <= 1e-9 * nr


def test_pegrad_projection_zero_gradients_are_safe():
    z = torch.zeros(5)
    g = torch.tensor([1.0, -2.0, 0.5, 3.0, 0.0])
    for g_r, g_e, expect in ((z, g, z), (g, z, g), (z, z, z)):
        upd, d = P.pegrad_project(g_r, g_e)
        assert torch.isfinite(upd).all() and all(torch.isfinite(v) for v in d.values())
        assert torch.equal(upd, expect)


def test_projections_are_branch_free_under_vmap():
    """vmap refuses .item() and Python branches on tensor values: both functions must vmap."""
    gen = torch.Generator().manual_seed(0)
    G = torch.randn(7, 3, 20, generator=gen)
    G[0, 0] = 0.0  # a zero top gradient inside the batch
    upd = torch.func.vmap(lambda g: P.pegrad_project(g[0], g[1])[0])(G)
    for i in range(7):
        assert torch.allclose(upd[i], P.pegrad_project(G[i, 0], G[i, 1])[0], atol=1e-6)
    updc = torch.func.vmap(lambda g: P.chain_project(g)[0])(G)
    for i in range(7):
        assert torch.allclose(updc[i], P.chain_project(G[i])[0], atol=1e-6)


mat = st.integers(2, 4).flatmap(lambda k: st.lists(
    st.lists(st.floats(-10, 10, allow_nan=False, width=64), min_size=7, max_size=7), min_size=k, max_size=k))


@settings(max_examples=150, deadline=None)
@given(mat, st.lists(st.floats(0.01, 100.0), min_size=4, max_size=4))
def test_chain_projection_properties(rows, scales):
    G = torch.tensor(rows, dtype=torch.float64) * torch.tensor(scales[:len(rows)], dtype=torch.float64)[:, None]
    upd, perps, d = P.chain_project(G)
    assert torch.isfinite(upd).all() and torch.isfinite(perps).all()
    n0 = G[0].norm()
    assert torch.allclose(upd, G[0] + perps[1:].sum(0))
    for k in range(1, G.shape[0]):
        assert perps[k].norm() <= n0 * (1 + 1e-9) + 1e-12             # norm bound by the top
        for j in range(k):                                            # orthogonal to every higher one
            # (a higher gradient within rel_tol = 1e-5 of the span above it adds no direction)
            assert abs(perps[k] @ G[j]) <= 2e-5 * G[j].norm() * max(G[k].norm(), 1.0) + 1e-9
    if n0 > 1e-3:  # K = 2 is Algorithm 1
        assert torch.allclose(P.chain_project(G[:2])[0], P.pegrad_project(G[0], G[1])[0], atol=1e-8)


def test_chain_projection_special_cases():
    g0 = torch.tensor([1.0, 0.0, 0.0, 0.0], dtype=torch.float64)
    g1 = torch.tensor([2.0, 3.0, 0.0, 0.0], dtype=torch.float64)
    g2 = torch.tensor([5.0, -4.0, 0.5, 0.0], dtype=torch.float64)
    upd, perps, d = P.chain_project(torch.stack([g0, g1, g2]))
    assert torch.allclose(perps[1], torch.tensor([0.0, 1.0, 0.0, 0.0], dtype=torch.float64))  # rescaled 3 -> 1
    assert torch.allclose(perps[2], torch.tensor([0.0, 0.0, 0.5, 0.0], dtype=torch.float64))  # not rescaled
    assert d["rescaled"].tolist() == [0.0, 1.0, 0.0]
    # parallel lower gradients contribute nothing; a zero top gradient gives a zero update
    upd, _, _ = P.chain_project(torch.stack([g0, -3 * g0, 7 * g0]))
    assert torch.allclose(upd, g0)
    upd, perps, _ = P.chain_project(torch.stack([torch.zeros(4, dtype=torch.float64), g1, g2]))
    assert torch.equal(upd, torch.zeros(4, dtype=torch.float64)) and torch.isfinite(perps).all()
    # a middle gradient in the span of the top adds no direction: g2 is still projected correctly
    upd, perps, _ = P.chain_project(torch.stack([g0, 2 * g0, g2]))
    assert torch.allclose(perps[2], torch.tensor([0.0, -4.0, 0.5, 0.0], dtype=torch.float64) / math.hypot(4, 0.5))


# ------------------------------------------------------------------------------ end to end
@pytest.mark.parametrize("method", ["pegrad", "lambda", "penalty", "pegrad-chain"])
def test_end_to_end_each_method(tmp_path, method):
    d = str(tmp_path / method)
    extra = ["--eval-every", "64", "--eval-episodes", "1", "--stand-burnin-s", "0.1", "--stand-seconds", "0.3",
             "--walk-distance", "0.05", "--walk-startup-s", "0.1", "--walk-slowdown-s", "0.1"] \
        if method == "pegrad" else ["--eval-every", "0"]
    extra += ["--energy-terminal", "bootstrap", "--energy-grad", "mean"] if method == "pegrad-chain" else []
    run(TINY + ["--method", method, "--total-timesteps", "128", "--run-dir", d, "--checkpoint-every", "64"] + extra)
    s = scalars(d)
    tags = {t for t, _ in s}
    steps = sorted({st_ for t, st_ in s if t == "losses/disc_loss"})
    assert steps == [64, 128]  # two PPO updates, logged at the env step
    need = {"charts/SPS", "losses/entropy", "losses/approx_kl", "losses/disc_loss", "losses/disc_grad_penalty",
            "disc/accuracy", "disc/acc_demo", "disc/acc_policy", "charts/style_reward", "charts/energy_per_step",
            "losses/value_loss_task", "step/dLR_task", "step/dLRavg_task", "step/clip_scale"}
    if method in ("pegrad", "pegrad-chain"):
        need |= {"step/dLR_energy", "step/dLRavg_energy", "step/energy_share"}
    if method in ("pegrad", "lambda", "pegrad-chain"):
        need |= {"losses/value_loss_energy"}
    if method in ("pegrad", "pegrad-chain"):
        need |= {"pegrad/cos_gr_ge", "pegrad/norm_gr", "pegrad/norm_ge", "pegrad/norm_ge_perp", "pegrad/rescale_frac"}
    else:
        assert not any(t.startswith("pegrad/") for t in tags)
    if method == "pegrad-chain":
        need |= {"losses/value_loss_style", "pegrad/cos_task_style", "pegrad/norm_style_perp"}
    if method == "pegrad":
        need |= {"eval/return", "eval/energy", "eval/energy_per_step", "eval/length", "eval/stand/torque",
                 "eval/stand/power", "eval/stand/success", "eval/walk/torque", "eval/walk/success",
                 "eval/walk/speed_error"}
        assert os.path.isfile(os.path.join(d, "checkpoints", "best.pt"))
    assert need <= tags, need - tags
    assert all(math.isfinite(v) for v in s.values())
    if method in ("pegrad", "pegrad-chain"):
        assert all(s[("pegrad/norm_ge_perp", k)] <= s[("pegrad/norm_gr", k)] * (1 + 1e-5) for k in (64, 128))
    assert os.path.isfile(os.path.join(d, "DONE"))
    ck = torch.load(os.path.join(d, "checkpoints", "last.pt"), weights_only=False)
    assert ck["script"] == "ppo_pegrad_go2" and ck["global_step"] == 128 and ck["env_id"] == "go2-saw"
    assert ck["args"]["method"] == method and isinstance(ck["env_options"], dict)
    pol = P.load_policy(ck)
    a = pol(np.zeros((3, 48), np.float32))
    assert a.shape == (3, 12) and np.isfinite(a).all()


def test_penalty_weight_enters_the_reward():
    """--torque-penalty w adds w * (-dt ||tau||^2): the env's torque term rescaled to weight w."""
    from envs.go2 import Go2VecEnv
    venv = Go2VecEnv(num_envs=2, seed=0, num_threads=1)
    venv.reset()
    _, r, _, _, info = venv.step(np.ones((2, 12)))
    tt = P.torque_term(info, venv)
    assert np.all(tt < 0)
    assert np.allclose(P.PAPER_TORQUE_WEIGHT * tt, info["reward_terms"]["torque"])
    args = P.Args(method="penalty", torque_penalty=0.001)
    task, style = torch.tensor([[1.0, 2.0]]), torch.tensor([[0.1, 0.2]])
    rew = P.objective_rewards("penalty", task, style, torch.tensor([[30.0, 40.0]]), torch.as_tensor(tt[None]).float(), args)
    assert torch.allclose(rew[..., 0], task + style + 0.001 * torch.as_tensor(tt[None]).float())
    rew = P.objective_rewards("pegrad", task, style, torch.tensor([[30.0, 40.0]]), torch.as_tensor(tt[None]).float(), args)
    assert torch.allclose(rew, torch.tensor([[[1.1, 30e-3], [2.2, 40e-3]]]))  # no torque penalty in pegrad


def test_export_round_trip(tmp_path):
    from envs.go2 import Go2VecEnv
    d = str(tmp_path / "exp")
    run(TINY + ["--method", "pegrad", "--total-timesteps", "64", "--run-dir", d, "--eval-every", "0", "--export"])
    meta = json.load(open(os.path.join(d, "export", "policy.json")))
    ts = torch.jit.load(os.path.join(d, "export", "policy.pt"))
    ck = torch.load(os.path.join(d, "checkpoints", "last.pt"), weights_only=False)
    pol = P.load_policy(ck)
    obs = np.random.default_rng(0).normal(size=(16, 48)).astype(np.float32) * 3
    with torch.no_grad():
        a_ts = ts(torch.as_tensor(obs)).numpy()
    np.testing.assert_allclose(a_ts, pol(obs), rtol=1e-5, atol=1e-6)
    # the normaliser is inside: the exported net differs from the raw actor on raw observations
    actor = P.Actor(48, 12, (32, 32))
    actor.load_state_dict(ck["actor"])
    with torch.no_grad():
        assert not np.allclose(actor.mean(torch.as_tensor(obs)).numpy(), a_ts, atol=1e-4)
    v = Go2VecEnv(num_envs=1, seed=0, num_threads=1)
    assert np.allclose(meta["default_dof_pos"], v.default_dof_pos)
    assert np.allclose(meta["kp"], v.kp) and np.allclose(meta["kd"], v.kd)
    assert np.allclose(meta["action_scale"], v.action_scale) and meta["dt"] == v.dt
    assert meta["obs_dim"] == 48 and meta["obs_layout"][-1]["slice"] == [36, 48]
    assert meta["files"]["torchscript"] == "policy.pt"  # relative to the export dir


def test_resume_continues_exactly(tmp_path):
    a, b = str(tmp_path / "a"), str(tmp_path / "b")
    common = TINY + ["--method", "pegrad-chain", "--eval-every", "0", "--checkpoint-every", "64"]
    run(common + ["--total-timesteps", "192", "--run-dir", a])
    run(common + ["--total-timesteps", "128", "--run-dir", b])
    run(["--resume", b, "--total-timesteps", "192"])
    sa, sb = scalars(a), scalars(b)
    timing = ("charts/SPS", "charts/rollout_seconds", "charts/update_seconds")  # wall-clock, not state
    keys = [k for k in sa if k[1] == 192 and k[0] not in timing]
    assert len(keys) > 20 and ("losses/value_loss_energy", 192) in keys
    for k in keys:
        assert sa[k] == sb[k], (k, sa[k], sb[k])
    ca = torch.load(os.path.join(a, "checkpoints", "last.pt"), weights_only=False)
    cb = torch.load(os.path.join(b, "checkpoints", "last.pt"), weights_only=False)
    for name in ca["actor"]:
        assert torch.equal(ca["actor"][name], cb["actor"][name])


def test_checkpoint_from_before_the_energy_value_coef_rename_resumes(tmp_path):
    """A checkpoint whose stored args still say ``energy_scale`` (the flag's name before it became
    --energy-value-coef) resumes with that value, and continues exactly as an uninterrupted run."""
    a, b = str(tmp_path / "a"), str(tmp_path / "b")
    common = TINY + ["--method", "pegrad", "--eval-every", "0", "--checkpoint-every", "64", "--energy-value-coef", "2e-3",
                     "--task-ref", "ema"]  # (the EMA of g_R is part of the exact resume)
    run(common + ["--total-timesteps", "192", "--run-dir", a])
    run(common + ["--total-timesteps", "128", "--run-dir", b])
    last = os.path.join(b, "checkpoints", "last.pt")
    ck = torch.load(last, weights_only=False)
    ck["args"]["energy_scale"] = ck["args"].pop("energy_value_coef")  # the old layout
    torch.save(ck, last)
    resumed = P.parse_args(["--resume", b, "--total-timesteps", "192"])
    assert resumed.args.energy_value_coef == 2e-3
    P.main(resumed)
    sa, sb = scalars(a), scalars(b)
    timing = ("charts/SPS", "charts/rollout_seconds", "charts/update_seconds")
    keys = [k for k in sa if k[1] == 192 and k[0] not in timing]
    assert len(keys) > 20 and ("losses/value_loss_energy", 192) in keys and ("pegrad/cos_gr_ref", 192) in keys
    for k in keys:
        assert sa[k] == sb[k], (k, sa[k], sb[k])
    new_args = torch.load(last, weights_only=False)["args"]
    assert new_args["energy_value_coef"] == 2e-3 and "energy_scale" not in new_args


@pytest.mark.parametrize("method", ["pegrad", "pegrad-chain"])
def test_energy_grad_mean_zeroes_only_the_log_std_part_of_g_e(monkeypatch, method):
    """--energy-grad mean: the energy gradient handed to the projection has a zero log-std part and
    the same mean-network part as with --energy-grad all; the other gradients are untouched."""
    from envs.go2 import load_demos
    seen = {}

    def spy(name, real):
        def f(*a, **k):
            seen[name] = [x.clone() for x in a] if name == "pegrad" else a[0].clone()
            return real(*a, **k)
        return f
    monkeypatch.setattr(P, "pegrad_project", spy("pegrad", P.pegrad_project))
    monkeypatch.setattr(P, "chain_project", spy("chain", P.chain_project))
    objs = P.OBJECTIVES[method]
    g, B = torch.Generator().manual_seed(0), 64
    grads = {}
    for how in ("all", "mean"):
        torch.manual_seed(0)
        args = P.Args(method=method, energy_grad=how, actor_hidden=(16,), critic_hidden=(16,), disc_hidden=(16,))
        L = P.Learner(args, 48, 12, load_demos(None), len(objs), "cpu")
        with torch.no_grad():
            obs = torch.randn(B, 48, generator=g) if how == "all" else mb["obs"]
            d = L.actor.dist(obs)
            act = d.sample() if how == "all" else mb["act"]
        if how == "all":
            mb = {"obs": obs, "act": act, "logp": d.log_prob(act).sum(-1) - 0.05,
                  "adv": torch.randn(B, len(objs), generator=g)}
        P.update_actor(L, args, mb, objs, 0.02)
        grads[how] = torch.stack(seen["pegrad"]) if method == "pegrad" else seen["chain"]
    sl, e = L.log_std_slice, objs.index("energy")
    assert sl.stop - sl.start == 12
    assert torch.equal(grads["mean"][e, sl], torch.zeros(12)) and grads["all"][e, sl].abs().min() > 0
    keep = torch.ones(grads["all"].shape[1], dtype=torch.bool)
    keep[sl] = False
    assert torch.allclose(grads["mean"][e, keep], grads["all"][e, keep])
    others = [k for k in range(len(objs)) if k != e]
    assert torch.allclose(grads["mean"][others], grads["all"][others])


def test_task_ref_ema_projects_against_the_running_average_and_caps_by_g_r():
    """--task-ref ema: g_E_perp is orthogonal to ref (not to g_R), its norm is at most ||g_R||, and
    ref = g_R is Algorithm 1 itself; Learner.task_ref is the bias-corrected beta1 average."""
    gen = torch.Generator().manual_seed(7)
    g_r, g_e, ref = (torch.randn(50, generator=gen, dtype=torch.float64) for _ in range(3))
    g_e = 5 * g_e  # large: the cap binds
    upd, st = P.pegrad_project(g_r, g_e, ref=ref)
    perp = upd - g_r
    assert abs(float(perp @ ref)) < 1e-9 * float(perp.norm() * ref.norm()) and abs(float(perp @ g_r)) > 1e-3
    assert float(perp.norm()) <= float(g_r.norm()) * (1 + 1e-12) and float(st["rescaled"]) == 1.0
    assert math.isclose(float(st["cos_gr_ref"]), float(g_r @ ref / (g_r.norm() * ref.norm())), rel_tol=1e-9)
    same, _ = P.pegrad_project(g_r, g_e, ref=g_r.clone())
    plain, _ = P.pegrad_project(g_r, g_e)
    assert torch.allclose(same, plain, rtol=0, atol=1e-12)
    from envs.go2 import load_demos
    L = P.Learner(P.Args(actor_hidden=(4,), critic_hidden=(4,), disc_hidden=(4,)), 48, 12, load_demos(None), 2, "cpu")
    n = L.gr_ema.numel()
    g1, g2 = torch.randn(n, generator=gen), torch.randn(n, generator=gen)
    assert torch.allclose(L.task_ref(g1), g1)  # one step: the bias-corrected average is g1 itself
    assert torch.allclose(L.task_ref(g2), (0.9 * 0.1 * g1 + 0.1 * g2) / (1 - 0.9 ** 2), atol=1e-6)
    assert L.state_dict()["gr_ema_n"] == 2
    bad = g1.clone()
    bad[0] = float("nan")  # a non-finite g_R (its Adam step is skipped) leaves the average as it was
    assert torch.allclose(L.task_ref(bad), (0.9 * 0.1 * g1 + 0.1 * g2) / (1 - 0.9 ** 2), atol=1e-6)
    assert L.state_dict()["gr_ema_n"] == 2


@pytest.mark.parametrize("method", ["pegrad", "lambda"])
def test_step_parts_split_the_applied_adam_step_exactly(monkeypatch, method):
    """Learner.step_parts: delta_task + delta_energy is the parameter change Adam applied, delta_energy
    is Adam's step of the clipped energy parts alone (their beta1 average, with the momentum of
    earlier updates), and the logged dLR_* are g . delta; the lambda control has no energy part."""
    from envs.go2 import load_demos
    seen = []
    real = P.pegrad_project

    def spy(*a, **k):
        update, stats = real(*a, **k)
        seen.append(update - a[0])  # the energy part, before the clip
        return update, stats
    monkeypatch.setattr(P, "pegrad_project", spy)
    torch.manual_seed(0)
    objs = P.OBJECTIVES[method]
    args = P.Args(method=method, lam=0.0, actor_hidden=(16,), critic_hidden=(16,), disc_hidden=(16,), max_grad_norm=0.05)
    L = P.Learner(args, 48, 12, load_demos(None), len(objs), "cpu")
    g, B = torch.Generator().manual_seed(1), 64
    m_e = torch.zeros(L.m_energy.numel(), dtype=torch.float64)
    for it in range(3):
        with torch.no_grad():
            obs = torch.randn(B, 48, generator=g)
            d = L.actor.dist(obs)
            act = d.sample()
        mb = {"obs": obs, "act": act, "logp": d.log_prob(act).sum(-1) - 0.05, "adv": torch.randn(B, len(objs), generator=g)}
        before = torch.cat([p.detach().reshape(-1) for p in L.actor_params]).double()
        out = P.update_actor(L, args, mb, objs, 0.02)
        after = torch.cat([p.detach().reshape(-1) for p in L.actor_params]).double()
        clip = float(out["step/clip_scale"])
        assert 0 < clip < 1  # the tiny max_grad_norm makes the clip bind, so the clipped energy part is what counts
        st = L.actor_opt.state[L.actor_params[0]]
        b1, b2 = L.actor_opt.param_groups[0]["betas"]
        t, lr, eps = float(st["step"]), L.lr, L.actor_opt.param_groups[0]["eps"]
        v = torch.cat([L.actor_opt.state[p]["exp_avg_sq"].reshape(-1) for p in L.actor_params]).double()
        den = (v / (1 - b2 ** t)).sqrt() + eps
        if method == "pegrad":
            m_e = b1 * m_e + (1 - b1) * clip * seen[-1].double()
            d_e = -lr * m_e / (1 - b1 ** t) / den
            assert torch.allclose(L.m_energy.double(), m_e, rtol=1e-5, atol=1e-9)
            d_t = (after - before) - d_e
            assert float(out["step/energy_share"]) == pytest.approx(float(d_e.norm() / (after - before).norm()), rel=1e-3)
            assert float(d_e.norm()) > 0.1 * float(d_t.norm())  # a real energy part, not a zero split
        else:
            assert "step/dLR_energy" not in out and float(L.m_energy.abs().max()) == 0.0
            d_t = after - before
        avg = (L.gr_ema / (1 - b1 ** L.gr_ema_n)).double()
        assert float(out["step/dLRavg_task"]) == pytest.approx(float(avg @ d_t), rel=1e-3, abs=1e-9)
        if method == "pegrad":
            assert float(out["step/dLRavg_energy"]) == pytest.approx(float(avg @ d_e), rel=1e-3, abs=1e-9)
    assert float(out["step/dLR_task"]) < 0  # the task part descends this minibatch's task loss


@pytest.mark.parametrize("task_ref, basis", [("minibatch", "ref"), ("ema", "ref"), ("ema", "ref+task")])
def test_projection_step_projects_adams_energy_step_after_the_task_step(monkeypatch, task_ref, basis):
    """--projection step: the parameters move by Adam's step on the clipped g_R alone (what torch's Adam
    does with it) plus an energy step orthogonal to the task direction (g_R, or its running average)
    and no longer than the task step; each update's logged dLR_energy is that step's g_R . delta.
    --step-basis ref+task: orthogonal to the task step too."""
    import copy
    from envs.go2 import load_demos
    seen = []
    real = P.pegrad_project

    def spy(*a, **k):
        seen.append((a[0].clone(), a[1].clone()))
        return real(*a, **k)
    monkeypatch.setattr(P, "pegrad_project", spy)
    torch.manual_seed(0)
    objs = P.OBJECTIVES["pegrad"]
    args = P.Args(method="pegrad", projection="step", task_ref=task_ref, step_basis=basis, actor_hidden=(16,),
                  critic_hidden=(16,), disc_hidden=(16,), max_grad_norm=0.05)
    L = P.Learner(args, 48, 12, load_demos(None), 2, "cpu")
    g, B, rescaled = torch.Generator().manual_seed(1), 64, []
    flat = lambda m: torch.cat([p.detach().reshape(-1) for p in m.actor_params]).double()  # noqa: E731
    m_e = v_e = torch.zeros(L.m_energy.numel(), dtype=torch.float64)
    for it in range(4):
        with torch.no_grad():
            obs = torch.randn(B, 48, generator=g)
            d = L.actor.dist(obs)
            act = d.sample()
        mb = {"obs": obs, "act": act, "logp": d.log_prob(act).sum(-1) - 0.05, "adv": torch.randn(B, 2, generator=g)}
        twin = copy.deepcopy(L)  # takes Adam's step on the clipped g_R alone
        out = P.update_actor(L, args, mb, objs, 0.02)
        g_r, g_e = seen[-1]
        for p, x in zip(twin.actor_params, (g_r * (0.05 / (g_r.norm() + 1e-6)).clamp(max=1)).split([p.numel() for p in twin.actor_params])):
            p.grad = x.view_as(p).clone()
        before = flat(twin)
        twin.actor_opt.step()
        d_t, d_e = flat(twin) - before, flat(L) - flat(twin)
        ref = (L.gr_ema / (1 - 0.9 ** L.gr_ema_n)).double() if task_ref == "ema" else g_r.double()
        assert abs(float(ref @ d_e)) < 1e-4 * float(ref.norm() * d_e.norm())
        assert float(d_e.norm()) <= float(d_t.norm()) * (1 + 1e-5) and float(d_e.norm()) > 0.05 * float(d_t.norm())
        assert float(out["step/dLR_energy"]) == pytest.approx(float(g_r.double() @ d_e), rel=1e-3, abs=1e-9)
        rescaled.append(float(out["step/rescale_frac"]))
        ge = g_e.double() * min(1.0, 0.05 / (float(g_e.norm()) + 1e-6))  # the clipped g_E, Adam-stepped with its own moments
        m_e, v_e = 0.9 * m_e + 0.1 * ge, 0.999 * v_e + 0.001 * ge * ge
        t = it + 1
        raw = -L.lr * m_e / (1 - 0.9 ** t) / ((v_e / (1 - 0.999 ** t)).sqrt() + 1e-5)
        proj = raw - (ref @ raw) / (ref @ ref) * ref
        if basis == "ref+task":
            q = d_t - (ref @ d_t) / (ref @ ref) * ref
            proj = proj - (q @ proj) / (q @ q) * q
            assert abs(float(d_t @ d_e)) < 1e-4 * float(d_t.norm() * d_e.norm())
        assert float(torch.nn.functional.cosine_similarity(proj, d_e, dim=0)) > 0.999
        assert float(out["step/cos_task_energy"]) == pytest.approx(
            float(torch.nn.functional.cosine_similarity(d_t, d_e, dim=0)), abs=2e-3)
        assert "pegrad/rescale_frac" not in out and "pegrad/cos_gr_ge" in out
    assert max(rescaled) == 1.0  # the cap was exercised


def test_kl_source_task_is_the_kl_with_this_iterations_energy_steps_taken_out(monkeypatch, tmp_path):
    """--kl-source task: each minibatch's approx_kl_task is the KL from the rollout's policy to the actor
    with every energy step of this iteration subtracted (recorded here around Learner.energy_step);
    at the iteration's first minibatch it is approx_kl; the parameters come back bit-identical."""
    import copy
    from envs.go2 import load_demos
    torch.manual_seed(0)
    objs = P.OBJECTIVES["pegrad"]
    args = P.Args(method="pegrad", projection="step", task_ref="ema", kl_source="task", actor_hidden=(16,),
                  critic_hidden=(16,), disc_hidden=(16,), max_grad_norm=0.05)
    L = P.Learner(args, 48, 12, load_demos(None), 2, "cpu")
    flat = lambda: torch.cat([p.detach().reshape(-1) for p in L.actor_params]).clone()  # noqa: E731
    steps, real = [], L.energy_step

    def spy(*a, **k):
        before = flat()
        out = real(*a, **k)
        steps.append(flat() - before)
        return out
    monkeypatch.setattr(L, "energy_step", spy)
    g, B = torch.Generator().manual_seed(1), 64
    with torch.no_grad():
        obs = torch.randn(B, 48, generator=g)
        d = L.actor.dist(obs)
        act = d.sample()
        logp = d.log_prob(act).sum(-1)
    L.energy_disp.zero_()
    for i in range(4):  # one iteration: four minibatch steps from the same rollout policy
        mb = {"obs": obs, "act": act, "logp": logp, "adv": torch.randn(B, 2, generator=g)}
        theta = flat()
        out = P.update_actor(L, args, mb, objs, 0.02)
        if i == 0:
            assert float(out["approx_kl_task"]) == float(out["approx_kl"])
        else:
            twin = copy.deepcopy(L.actor)  # the actor as it was before this step, less the energy steps so far
            with torch.no_grad():
                off = 0
                for p, t in zip(twin.parameters(), theta.split([p.numel() for p in L.actor_params])):
                    p.copy_(t.view_as(p) - sum(steps[:i])[off:off + p.numel()].view_as(p))
                    off += p.numel()
                lr_ = twin.dist(obs).log_prob(act).sum(-1) - logp
                kl = ((lr_.exp() - 1) - lr_).mean()
            assert float(out["approx_kl_task"]) == pytest.approx(float(kl), rel=1e-4, abs=1e-9)
            assert float(out["approx_kl_task"]) != pytest.approx(float(out["approx_kl"]), rel=1e-3)
        assert torch.allclose(L.energy_disp, sum(steps), rtol=1e-4, atol=1e-6)  # summed over the iteration (steps ~1e-3)
    assert len(steps) == 4 and all(float(s.norm()) > 0 for s in steps)
    # the learning-rate rule reads approx_kl_task
    seen = []
    monkeypatch.setattr(P, "adapt_lr", lambda L_, a, kl: seen.append(kl))
    monkeypatch.setattr(P, "update_actor", lambda *a, **k: {"approx_kl": torch.tensor(1.0), "approx_kl_task": torch.tensor(0.25),
                                                             "skipped_updates": 0.0})
    run(TINY + ["--method", "pegrad", "--projection", "step", "--kl-source", "task", "--total-timesteps", "64", "--run-dir", str(tmp_path / "r"),
                "--eval-every", "0", "--checkpoint-every", "0"])
    assert seen == [0.25] * 4


# ------------------------------------------------------------------------------ CLI
@pytest.mark.parametrize("argv, needle", [
    (["--method", "sgd"], "valid choices: pegrad, lambda, penalty, pegrad-chain"),
    (["--lam", "-0.5"], "--lam must be"),
    (["--torque-penalty", "-1"], "--torque-penalty must be"),
    (["--num-envs", "0"], "--num-envs must be"),
    (["--energy", "joules"], "abs_torque, abs_actuator_force, mech_power"),
    (["--num-envs", "6", "--num-steps", "1", "--num-minibatches", "4"], "divisible"),
    (["--method", "penalty", "--energy-grad", "mean"], "--energy-grad mean needs --method pegrad or pegrad-chain"),
    (["--method", "lambda", "--task-ref", "ema"], "--task-ref ema needs --method pegrad"),
    (["--method", "pegrad-chain", "--projection", "step"], "--projection step needs --method pegrad"),
    (["--kl-source", "task"], "--kl-source task needs --method pegrad --projection step"),
    (["--step-basis", "ref+task"], "--step-basis ref+task needs --method pegrad --projection step"),
])
def test_bad_cli_in_process(argv, needle):
    with pytest.raises(SystemExit) as e:
        P.parse_args(argv)
    msg = str(e.value.code)
    assert msg.startswith("error: ") and needle in msg and "\n" not in msg


@pytest.mark.parametrize("argv", [["--method", "nope"], ["--num-envs", "abc"], ["--resume", "/no/such/dir"]])
def test_bad_cli_one_line_no_traceback(argv):
    p = subprocess.run([sys.executable, os.path.join(ROOT, "ppo_pegrad_go2.py"), *argv], capture_output=True,
                       text=True, cwd=ROOT, timeout=120)
    assert p.returncode != 0
    lines = [ln for ln in (p.stdout + p.stderr).splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: "), p.stdout + p.stderr
    assert "Traceback" not in p.stderr


def test_warp_backend_run_writes_the_same_scalars(tmp_path):
    """A tiny run on the MuJoCo Warp backend (Warp's cpu device) logs the same scalar tags at the
    same steps as the C backend, all finite, and resumes from its own checkpoint."""
    try:
        from envs.go2 import make_vec_env
        import torch as _t
        v = make_vec_env(num_envs=1, seed=0, backend="warp", device="cpu")
        v.reset()
        v.step(_t.zeros(1, 12))
    except Exception as e:  # noqa: BLE001
        pytest.skip(f"MuJoCo Warp cannot run on this machine: {type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}")
    c, w = str(tmp_path / "c"), str(tmp_path / "w")
    evals = ["--eval-every", "128", "--eval-episodes", "1", "--stand-burnin-s", "0.1", "--stand-seconds", "0.3",
             "--walk-distance", "0.05", "--walk-startup-s", "0.1", "--walk-slowdown-s", "0.1"]
    common = TINY + ["--method", "pegrad", "--total-timesteps", "128", "--checkpoint-every", "64"] + evals
    run(common + ["--run-dir", c])
    run(common + ["--run-dir", w, "--env-backend", "warp", "--device", "cpu"])
    sc, sw = scalars(c), scalars(w)
    assert set(sw) == set(sc) and len(sw) > 20 and ("eval/walk/success", 128) in sw
    assert all(math.isfinite(v) for v in sw.values())
    ck = torch.load(os.path.join(w, "checkpoints", "last.pt"), weights_only=False)
    env_st = ck["env_state"].get("env", ck["env_state"])  # envs.env_state may wrap the env's own state
    assert ck["args"]["env_backend"] == "warp" and env_st["backend"] == "warp"
    # evaluation (C backend) uses the model variant the policy was trained in; evaluate.py rebuilds it
    import envs
    from envs.go2 import GPU_MODEL_OPTIONS
    assert ck["env_options"]["model_options"] == GPU_MODEL_OPTIONS
    e = envs.make_env(ck["env_id"], seed=0, energy=ck["args"]["energy"], **ck["env_options"])
    assert e.unwrapped.sim.model(0).opt.iterations == GPU_MODEL_OPTIONS["iterations"]
    run(["--resume", w, "--total-timesteps", "192"])
    assert ("losses/disc_loss", 192) in scalars(w)
