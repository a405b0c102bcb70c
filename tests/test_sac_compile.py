"""Issue 12: the SAC update steps compile whole (no graph breaks), do not recompile as the buffer
fills or alpha moves, and compiled (inductor) gives eager's losses. Tiny networks (hidden 32):
inductor compiles on a CPU are slow, so the inductor test compiles one script's steps once."""

import numpy as np
import pytest
import torch

import run_harness
import sac_common
import sac_lambda
import sac_optim
import sac_pcgrad
import sac_pegrad
from tests.test_sac import TINY, scalars

SCRIPTS = {"sac_pegrad": sac_pegrad, "sac_pcgrad": sac_pcgrad, "sac_lambda": sac_lambda}


def built(module, arch, autotune, obs_dim=7, act_dim=3, n=200, **extra):
    """A Learner, a half-filled buffer (random rows) and normaliser statistics, as the loop has them."""
    torch.manual_seed(0)
    args = module.Args(arch=arch, hidden_dim=32, batch_size=16, autotune=autotune, cuda=False, **extra)
    L = module.Learner(args, obs_dim, act_dim, "cpu")
    rb = sac_common.ReplayBuffer(4 * n, obs_dim, act_dim, "cpu", args.batch_size)
    rng = np.random.default_rng(0)
    norm = sac_common.ObsNormalizer(obs_dim)
    for _ in range(n):
        o, o2 = rng.normal(size=obs_dim), rng.normal(size=obs_dim)
        rb.add(o, o2, rng.uniform(-1, 1, act_dim), rng.normal(), abs(rng.normal()), float(rng.random() < 0.05))
        norm.update(o)
    L.energy_scale.fill_(1.3)
    return args, L, rb, norm.torch_stats()


def update_steps(module, args, L, rb, stats, wrap):
    """The script's updates as its main wraps them (``wrap``: ``torch.compile(fullgraph=True)``):
    ``critic()`` samples the batch (outside the graph, as the loop does) and takes the critic
    update; ``actor(diagnose)`` the actor update on the same batch."""
    data = rb.batch
    critic_update = wrap(lambda: module.update_critics(L, data, stats))
    if module is sac_lambda:
        plain = wrap(lambda: module.update_actor(L, data, stats))
        diag = plain
    else:
        plain = wrap(lambda: module.update_actor(L, data, stats, diagnose=False))
        diag = wrap(lambda: module.update_actor(L, data, stats, diagnose=True))

    def critic():
        rb.sample(args.batch_size)
        return critic_update()

    return critic, lambda diagnose=False: diag() if diagnose else plain()


@pytest.mark.parametrize("autotune", [True, False])
@pytest.mark.parametrize("arch", ["mlp", "simba"])
@pytest.mark.parametrize("name", sorted(SCRIPTS))
def test_steps_trace_whole_without_graph_breaks(name, arch, autotune):
    module = SCRIPTS[name]
    # the non-default actor paths trace too: the Adam metric on SimBa, the mean-only energy path on MLP
    extra = ({"projection": "adam"} if arch == "simba" else {"energy_grad": "mean"}) if name != "sac_lambda" else {}
    if name == "sac_pegrad" and arch == "mlp":
        extra["task_ref"] = "minibatch"  # the paper's reference direction (the default is ema)
    if name == "sac_pegrad" and arch == "mlp" and not autotune:
        extra.update(projection="step", step_basis="ref+task")  # Algorithm 1 on Adam's steps traces too
    if name == "sac_pegrad" and arch == "mlp" and autotune:
        extra.update(projection="momentum", second_moment="task")  # the momentum's projection traces too
    if name == "sac_pegrad" and arch == "simba":  # the evaluated-action energy path and the ramp trace too
        extra.update(energy_action="mean", energy_warmup=3, energy_guard=0.05)  # the return guard's gate too
    if name == "sac_pegrad" and arch == "simba":  # the task cap and the g_R-only second moment trace too
        extra.update(energy_cap="task", second_moment="task")
    if name == "sac_pcgrad" and arch == "mlp":
        extra["second_moment"] = "task"
    args, L, rb, stats = built(module, arch, autotune, **extra)
    torch._dynamo.reset()
    torch._dynamo.config.trace_autograd_ops = True
    critic, actor = update_steps(module, args, L, rb, stats,
                                 wrap=lambda fn: torch.compile(fn, fullgraph=True, backend="eager"))
    before = [p.detach().clone() for p in L.actor_params]
    out = critic()  # fullgraph=True: a graph break would raise here
    assert all(torch.isfinite(v).all() for v in out.values())
    for diagnose in ((False, True) if name != "sac_lambda" else (False,)):
        out = actor(diagnose)
        assert all(torch.isfinite(v).all() for v in out.values())
    assert any(not torch.equal(a, b) for a, b in zip(before, L.actor_params))  # the step did step
    assert int(L.skipped) == 0


@pytest.mark.parametrize("name,target_every", [("sac_pegrad", 1), ("sac_pcgrad", 1), ("sac_lambda", 1), ("sac_pegrad", 2)])
def test_forty_training_steps_do_not_recompile(name, target_every, tmp_path, monkeypatch):
    """The buffer grows, alpha is tuned, the energy scale is set, diagnostics come and go: no
    guard of any compiled step ever fails. This is what lets ``sac_common.WarmGuards`` stop
    checking the guards once every step has compiled; here they stay on to catch a recompile.
    With ``target_network_frequency`` 2 the critic step without the targets' step compiles too."""
    real = torch.compile
    monkeypatch.setattr(torch, "compile", lambda fn, **kw: real(fn, fullgraph=kw["fullgraph"], backend="eager"))
    monkeypatch.setattr(sac_common.WarmGuards, "enabled", False)
    torch._dynamo.reset()
    torch._dynamo.config.trace_autograd_ops = True
    mod = SCRIPTS[name]
    cfg = {**TINY, "learning_starts": 100, "total_timesteps": 140, "log_every": 5, "target_network_frequency": target_every}
    cfg.update({"lam": 0.1} if mod is sac_lambda else {"diag_every": 3})
    with torch._dynamo.config.patch(error_on_recompile=True):  # (monkeypatch's undo deletes the option)
        mod.main(mod.Args(**cfg, compile=True, run_dir=str(tmp_path)))
    s = scalars(tmp_path)
    assert len(s["losses/qf1_loss"]) == 8 and len({v for _, v in s["losses/alpha"]}) > 1
    # the run's time estimate starts once every step has compiled: after step 102, the first with
    # diagnostics (102 % 3 == 0), where the first learning step is 100 (sac_lambda: no diagnostics)
    assert run_harness._RUN["progress"]._mark[1] == (100 if mod is sac_lambda else 102)


def test_warm_guards_switch_guard_checks_off_after_every_step_compiled_and_back_on():
    """Guards on until each wrapped step has run once, then off (a changed Python value is no
    longer seen by a step with one graph: the documented risk), and on again after ``end_compiled``."""
    torch._dynamo.reset()
    x, k = torch.ones(3), {"a": 2.0, "b": 2.0}
    try:
        warm = sac_common.WarmGuards(2)
        f, g = (warm.wrap(torch.compile(fn, fullgraph=True, backend="eager"))
                for fn in (lambda: x * k["a"], lambda: x * k["b"]))
        assert float(f()[0]) == 2.0
        k["a"] = 4.0
        assert float(f()[0]) == 4.0 and warm.pending == 1  # one step still to compile: guards on
        assert float(g()[0]) == 2.0 and warm.pending == 0  # every step has now compiled: guards off
        k["b"] = 5.0
        assert float(g()[0]) == 2.0  # its one graph, silently
    finally:
        sac_common.end_compiled()
    assert float(g()[0]) == 5.0
    torch._dynamo.reset()


def test_compile_steps_leaves_out_inductors_size_asserts():
    """``compile_steps``'s graphs carry no per-call size and stride checks (the 1.3x of the loop at
    hidden 64); the same step under plain ``torch.compile`` has them."""
    from torch._inductor.utils import run_and_get_code

    w, x = torch.randn(8, 8), torch.randn(4, 8)
    step = lambda: torch.relu(x @ w).sum()  # noqa: E731
    torch._dynamo.reset()
    try:
        _, plain = run_and_get_code(torch.compile(step, fullgraph=True))
        torch._dynamo.reset()
        warm, (fast,) = sac_common.compile_steps((step,), 1)
        out, ours = run_and_get_code(fast)
    finally:
        sac_common.end_compiled()
        torch._dynamo.reset()
    assert "assert_size_stride(" in "".join(plain) and "assert_size_stride(" not in "".join(ours)
    assert warm.pending == 0 and float(out) == pytest.approx(float(torch.relu(x @ w).sum()), rel=1e-5)


def test_compiled_inductor_losses_equal_eager(tmp_path):
    """36 updates of a tiny PEGrad run (MLP, hidden 32), eager against inductor with
    ``fallback_random`` (the same random numbers): every logged loss within rtol 1e-3 / atol 1e-5
    (inductor fuses and reorders float32 arithmetic; the runs drift apart only in the last bits)."""
    import torch._inductor.config as ic

    cfg = {**TINY, "learning_starts": 1000, "total_timesteps": 1036, "log_every": 5, "diag_every": 0}
    sac_pegrad.main(sac_pegrad.Args(**cfg, run_dir=str(tmp_path / "eager")))
    torch._dynamo.reset()
    old = ic.fallback_random
    ic.fallback_random = True
    try:
        sac_pegrad.main(sac_pegrad.Args(**cfg, compile=True, run_dir=str(tmp_path / "compiled")))
    finally:
        ic.fallback_random = old
        torch._dynamo.reset()
    a, b = scalars(tmp_path / "eager"), scalars(tmp_path / "compiled")
    for tag in ("losses/qf1_loss", "losses/qfe1_loss", "losses/actor_loss", "losses/actor_loss_energy",
                "losses/alpha", "pegrad/cos_gr_ge"):
        va, vb = np.array([v for _, v in a[tag]]), np.array([v for _, v in b[tag]])
        assert len(va) == len(vb) >= 7, tag
        np.testing.assert_allclose(vb, va, rtol=1e-3, atol=1e-5, err_msg=tag)


def test_cudagraphs_without_a_gpu_is_one_line():
    from tests.test_sac import run_cli

    if torch.cuda.is_available():
        pytest.skip("a GPU is here")
    p = run_cli("sac_pegrad.py", "--cudagraphs")
    err = [ln for ln in p.stderr.strip().splitlines() if "WARNING" not in ln and "GLFW" not in ln and "warnings.warn" not in ln]
    assert p.returncode != 0 and len(err) == 1 and err[0].startswith("error: --cudagraphs needs a CUDA GPU"), p.stderr


def test_masked_adam_is_torch_adam_and_skips_bit_for_bit():
    torch.manual_seed(0)
    ps = [torch.randn(5, 3, dtype=torch.float64), torch.randn(3, dtype=torch.float64)]
    ref = [p.clone().requires_grad_(True) for p in ps]
    mine = [p.clone().requires_grad_(True) for p in ps]
    o_ref, o_mine = torch.optim.Adam(ref, lr=1e-2), torch.optim.Adam(mine, lr=1e-2)
    sac_optim.adam_init(o_mine)
    for k in range(6):
        gs = [torch.randn_like(p) for p in ps]
        if k == 3:  # a NaN: the step is skipped, nothing changes
            gs[1] = gs[1].clone()
            gs[1][0] = float("nan")
            snap = [p.detach().clone() for p in mine] + [t.clone() for st in o_mine.state.values() for t in st.values()]
        else:
            for p, g in zip(ref, gs):
                p.grad = g
            o_ref.step()
        ok = sac_optim.all_finite(gs)
        assert bool(ok) == (k != 3)
        sac_optim.adam_apply(o_mine, mine, gs, ok)
        if k == 3:
            now = [p.detach() for p in mine] + [t for st in o_mine.state.values() for t in st.values()]
            assert all(torch.equal(a, b) for a, b in zip(snap, now))
        for a, b in zip(ref, mine):
            torch.testing.assert_close(b, a, rtol=1e-12, atol=1e-14)
    assert float(o_mine.state[mine[0]]["step"]) == 5.0


def test_cpu_normaliser_numpy_path_equals_the_tensor_path_bit_for_bit():
    """The CPU path (numpy on views of the statistics) and the device path (tensor ops) are
    the same arithmetic: equal to the last bit, single observations and batches alike."""
    rng = np.random.default_rng(3)
    fast, ref = sac_common.ObsNormalizer(17), sac_common.ObsNormalizer(17)
    assert fast._np is not None
    ref._np = None  # the tensor ops a GPU runs, here on the CPU
    scale = np.exp(rng.normal(size=17) * 3)  # magnitudes 1e-4 .. 1e4, as dm_control's are
    for i in range(2000):
        x = (rng.normal(size=17) * scale + scale).astype(np.float32)
        fast.update(torch.as_tensor(x))
        ref.update(torch.as_tensor(x))
        if i % 500 == 0:
            xb = (rng.normal(size=(7, 17)) * scale).astype(np.float32)
            fast.update(xb)
            ref.update(torch.as_tensor(xb))
            np.testing.assert_allclose(fast.var, ref.var, rtol=1e-12)  # batch reductions: numpy's order
            fast.load_state_dict(ref.state_dict())
    assert fast.count == ref.count
    assert np.array_equal(fast.mean, ref.mean) and np.array_equal(fast.var, ref.var)
    for a, b in zip(fast.torch_stats(), ref.torch_stats()):
        assert torch.equal(a, b)
    assert not np.array_equal(fast.mean, np.zeros(17))  # it did learn something


def test_device_normaliser_and_buffer_match_the_numpy_ones():
    rng = np.random.default_rng(1)
    xs = rng.normal(size=(50, 4)) * [1, 10, 0.1, 3] + [0, 5, -2, 1]
    norm = sac_common.ObsNormalizer(4)
    mean, var, count = np.zeros(4), np.ones(4), 1e-4
    for x in xs:  # the old numpy Welford, one observation at a time
        delta, tot = x - mean, count + 1
        mean = mean + delta / tot
        var = (var * count + delta**2 * count / tot) / tot
        count = tot
        norm.update(torch.as_tensor(x))
    np.testing.assert_allclose(norm.mean, mean, rtol=1e-12)
    np.testing.assert_allclose(norm.var, var, rtol=1e-12)
    st = norm.torch_stats()
    np.testing.assert_allclose(st[1].numpy(), 1 / np.sqrt(var + 1e-8), rtol=1e-6)
    rb = sac_common.ReplayBuffer(8, 4, 2, "cpu")
    for i in range(11):  # wraps around
        rb.add(xs[i], xs[i + 1], [i, -i], i, 2 * i, i % 2)
    assert rb.size == 8 and float(rb.size_t) == 8.0 and rb.pos == 3
    d = rb.state_dict()
    assert d["obs"].shape == (8, 4) and d["rew"].shape == (8,)
    rb2 = sac_common.ReplayBuffer(8, 4, 2, "cpu")
    rb2.load_state_dict(d)
    assert torch.equal(rb2.data, rb.data) and float(rb2.size_t) == 8.0
    held = rb.batch  # what an update holds on to: the same dict, refilled by every sample
    batch = rb.sample(1000)
    assert batch is held and held["obs"].shape == (1000, 4)
    assert set(batch["rew"].tolist()) == {3.0, 4.0, 5.0, 6.0, 7.0, 8.0, 9.0, 10.0}  # only filled rows, all of them
    torch.testing.assert_close(batch["energy"], 2 * batch["rew"])
    # the rows are data[floor(u * size)] for float64 uniforms u, drawn into preallocated tensors
    torch.manual_seed(3)
    want = rb.data[(torch.rand(1000, dtype=torch.float64) * rb.size_t).long().clamp(max=7)]
    ptrs = (rb._batch.data_ptr(), rb._u.data_ptr(), rb._idx.data_ptr())
    torch.manual_seed(3)
    assert torch.equal(rb.sample(1000)["obs"], want[:, :4]) and torch.equal(rb._batch, want)
    assert (rb._batch.data_ptr(), rb._u.data_ptr(), rb._idx.data_ptr()) == ptrs  # no new tensors


def _sequential_evaluate(actor, stats, args, device, make_env, qf, energy_scale):
    """The evaluation as it was before issue 12: one episode after another, one env, batch of one."""
    env = make_env(args, seed=args.seed + 100_000)
    rets, energies, lengths, q_pred, q_mc, n_q = [], [], [], 0.0, 0.0, 0
    horizon = int(np.ceil(np.log(1e-3) / np.log(args.gamma)))
    for ep in range(args.eval_episodes):
        obs, _ = env.reset(seed=args.seed + 100_000 + ep)
        xs, acts, es = [], [], []
        while True:
            with torch.no_grad():
                x = sac_common.normalize(torch.as_tensor(obs, device=device).unsqueeze(0), stats)
                a = actor.act(x)[0]
            obs, _, term, trunc, info = env.step(a.cpu().numpy())
            xs.append(x[0]); acts.append(a); es.append(info["energy"])
            if term or trunc:
                rets.append(info["episode"]["r"]); energies.append(info["episode"]["e"]); lengths.append(info["episode"]["l"])
                break
        n_valid = len(es) if term else max(len(es) - horizon, 0)
        if n_valid > 0:
            g, acc = np.zeros(len(es)), 0.0
            for t in range(len(es) - 1, -1, -1):
                acc = es[t] + args.gamma * acc
                g[t] = acc
            with torch.no_grad():
                q = qf(torch.stack(xs[:n_valid]), torch.stack(acts[:n_valid]))
            q_pred += float((energy_scale * torch.max(q[2], q[3])).sum()); q_mc += float(g[:n_valid].sum()); n_q += n_valid
    env.close()
    return {"return": float(np.mean(rets)), "energy": float(np.mean(energies)),
            "energy_per_step": float(np.sum(energies) / np.sum(lengths)), "length": float(np.mean(lengths)),
            "qe_pred": q_pred / n_q}


@pytest.mark.parametrize("env", ["cartpole-balance", "hopper-hop"])
def test_lockstep_evaluation_gives_the_sequential_numbers(env):
    args = sac_pegrad.Args(env=env, arch="mlp", hidden_dim=32, eval_episodes=3, gamma=0.9, cuda=False)
    e = sac_common.make_env(args, seed=0)
    obs_dim, act_dim = e.observation_space.shape[0], e.action_space.shape[0]
    e.close()
    torch.manual_seed(3)
    actor, qf = sac_pegrad.Actor(obs_dim, act_dim, args), sac_pegrad.Critics(obs_dim, act_dim, args)
    norm = sac_common.ObsNormalizer(obs_dim)
    norm.update(torch.randn(64, obs_dim) * 2 + 1)
    new = sac_common.evaluate(actor, norm.torch_stats(), args, "cpu", sac_common.make_env, qf, 1.7)
    old = _sequential_evaluate(actor, norm.torch_stats(), args, "cpu", sac_common.make_env, qf, 1.7)
    for k, v in old.items():
        assert new[k] == pytest.approx(v, rel=1e-6, abs=1e-9), k
