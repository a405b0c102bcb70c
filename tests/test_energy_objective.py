"""The energy objective's options (issue 10): each --energy-loss is the gradient of its loss, the
Adam-preconditioned projection survives the optimiser (the plain one does not), and the modes
that claim unit invariance have it (the paper's raw form is shown not to)."""

import copy

import numpy as np
import pytest
import torch

import sac_common
import sac_lambda
import sac_optim
import sac_pcgrad
import sac_pegrad
from tests.test_sac import real_minibatch  # the same cheetah-run minibatch as the gradient tests

MODULES = {"pegrad": (sac_pegrad, sac_pegrad.pegrad_project), "pcgrad": (sac_pcgrad, sac_pcgrad.pcgrad_project)}


def agent(module, arch="mlp", seed=0):
    torch.manual_seed(seed)
    args = module.Args(arch=arch, hidden_dim=32)
    return module.Actor(17, 6, args).double(), module.Critics(17, 6, args).double()


def flat_grad(loss, params):
    grads = torch.autograd.grad(loss, params, retain_graph=True, allow_unused=True, materialize_grads=True)
    return torch.cat([g.reshape(-1) for g in grads])


@pytest.mark.parametrize("name", sorted(MODULES))
@pytest.mark.parametrize("energy_loss", ["paper", "critic"])
@pytest.mark.parametrize("energy_units", ["raw", "normalised"])
def test_energy_gradient_is_autograd_of_its_loss(name, energy_loss, energy_units):
    module, _ = MODULES[name]
    actor, qf = agent(module, "simba")
    x, params = real_minibatch(), list(actor.parameters())
    alpha, s = 0.2, 3.7
    torch.manual_seed(1)
    g_r, g_e, loss_r, loss_e, _ = module.actor_gradients(actor, qf, x, alpha, s, params, energy_loss, energy_units)
    torch.manual_seed(1)
    parts = {}
    g_r2, g_e2, *_ = module.actor_gradients(actor, qf, x, alpha, s, params, energy_loss, energy_units, parts)
    torch.manual_seed(1)  # the same sampled action
    a, logp = actor.sample(x)
    q = qf(x, a)
    c = s if energy_units == "raw" else 1.0
    l_e = c * torch.max(q[2], q[3]).mean() + (alpha * logp.mean() if energy_loss == "paper" else 0.0)
    l_r = (alpha * logp - torch.min(q[0], q[1])).mean()
    d_e, d_r = flat_grad(l_e, params), flat_grad(l_r, params)
    torch.testing.assert_close(g_e, d_e, rtol=1e-10, atol=1e-12)
    torch.testing.assert_close(g_r, d_r, rtol=1e-10, atol=1e-12)
    assert float(loss_e) == pytest.approx(float(l_e)) and float(loss_r) == pytest.approx(float(l_r))
    # the diagnostic split: same gradients, and parts that are the three separate products
    torch.testing.assert_close(g_e2, d_e, rtol=1e-10, atol=1e-12)
    torch.testing.assert_close(g_r2, d_r, rtol=1e-10, atol=1e-12)
    torch.testing.assert_close(parts["entropy"], flat_grad(alpha * logp.mean(), params), rtol=1e-10, atol=1e-12)
    torch.testing.assert_close(parts["energy_critic"], flat_grad(c * torch.max(q[2], q[3]).mean(), params),
                               rtol=1e-10, atol=1e-12)
    if energy_loss == "critic":  # no entropy term in L_E: a different gradient from the paper's
        assert float((d_e - parts["entropy"]).norm()) > 0 and float(parts["entropy"].norm()) > 1e-6


def _warmed(module, project, x, steps=500, projection="plain"):
    """An actor and its Adam after ``steps`` real updates. Adam's second moments then have history:
    the new gradient's weight in v_hat, (1 - beta2) / (1 - beta2^t), is 0.25 % at t = 500 (3 % at
    t = 30), and that weight bounds what the preconditioned projection leaves out of its metric."""
    actor, qf = agent(module)
    params = list(actor.parameters())
    opt = torch.optim.Adam(params, lr=3e-4)
    for i in range(steps):
        torch.manual_seed(100 + i)
        g_r, g_e, *_ = module.actor_gradients(actor, qf, x, 0.2, 3.7, params)
        pre = sac_optim.adam_precond(opt, params, g_r) if projection == "adam" else None
        sac_optim.assign_flat_grad(params, project(g_r, g_e, pre)[0])
        opt.step()
    return actor, qf, params, opt


def _applied_step(opt, params, grad):
    """What Adam's step() really does with ``grad`` (then state and parameters are put back)."""
    theta0 = torch.nn.utils.parameters_to_vector(params).detach().clone()
    saved = copy.deepcopy(opt.state_dict())
    sac_optim.assign_flat_grad(params, grad.clone())
    opt.step()
    step = torch.nn.utils.parameters_to_vector(params).detach() - theta0
    torch.nn.utils.vector_to_parameters(theta0, params)
    opt.load_state_dict(saved)
    return step


@pytest.mark.parametrize("name", sorted(MODULES))
def test_adam_preconditioned_projection_survives_the_optimiser(name):
    """The energy part of the step Adam applies, d_E = step(update) - step(g_R), is orthogonal to g_R
    (to first order) with --projection adam, and clearly not with the plain projection."""
    module, project = MODULES[name]
    x = real_minibatch(256)
    actor, qf, params, opt = _warmed(module, project, x)
    torch.manual_seed(7)
    g_r, g_e, *_ = module.actor_gradients(actor, qf, x, 0.2, 3.7, params)
    if name == "pcgrad":  # make it a conflict, so that PCGrad+ projects at all
        g_e = g_e - 2.0 * (g_r @ g_e).abs() / (g_r @ g_r) * g_r
    cosines = {}
    for projection in ("plain", "adam"):
        pre = sac_optim.adam_precond(opt, params, g_r) if projection == "adam" else None
        update, stats = project(g_r, g_e, pre)
        full, task = _applied_step(opt, params, update), _applied_step(opt, params, g_r)
        # the diagnostic's model of the step is the step Adam takes
        torch.testing.assert_close(sac_optim.adam_step(opt, params, update), full, rtol=1e-6, atol=1e-12)
        d_e = full - task
        cosines[projection] = float(g_r @ d_e / (g_r.norm() * d_e.norm()))
        if projection == "plain":  # Euclidean orthogonality holds for the gradient handed over...
            assert abs(float(g_r @ (update - g_r))) <= 1e-8 * float(g_r.norm() * (update - g_r).norm())
    # ...but not for the step Adam applies (measured: plain ~0.027, adam ~0.0015; the adam residual
    # is the new gradient's own share of v_hat, left out of the metric, see _warmed)
    assert abs(cosines["plain"]) > 1e-2, cosines
    assert abs(cosines["adam"]) < 5e-3 and abs(cosines["adam"]) < 0.1 * abs(cosines["plain"]), cosines


def test_adam_precond_norm_cap_holds_in_the_metric():
    g_r = torch.tensor([1.0, 0.0, 0.0], dtype=torch.float64)
    g_e = torch.tensor([3.0, 40.0, -30.0], dtype=torch.float64)
    p = torch.tensor([1.0, 0.01, 4.0], dtype=torch.float64)
    update, st = sac_pegrad.pegrad_project(g_r, g_e, p)
    perp = update - g_r
    assert float(g_r @ (p * perp)) == pytest.approx(0.0, abs=1e-12)
    assert float(perp @ (p * perp)) == pytest.approx(float(g_r @ (p * g_r)), rel=1e-12)  # capped to ||g_R||_P
    assert float(st["rescaled"]) == 1.0
    z = torch.zeros(3, dtype=torch.float64)
    torch.testing.assert_close(sac_pegrad.pegrad_project(z, g_e, p)[0], z)  # g_R = 0: no energy step
    torch.testing.assert_close(sac_pegrad.pegrad_project(g_r, z, p)[0], g_r)
    assert torch.isfinite(sac_pegrad.pegrad_project(z, z, p)[0]).all()


def _update(module, project, energy_scale, energy_loss, energy_units, projection, x, opt_state):
    actor, qf, params, opt = opt_state
    torch.manual_seed(11)
    g_r, g_e, *_ = module.actor_gradients(actor, qf, x, 0.2, energy_scale, params, energy_loss, energy_units)
    pre = sac_optim.adam_precond(opt, params, g_r) if projection == "adam" else None
    return project(g_r, g_e, pre)[0]


@pytest.mark.parametrize("name", sorted(MODULES))
@pytest.mark.parametrize("energy_loss", ["paper", "critic"])
@pytest.mark.parametrize("projection", ["plain", "adam"])
def test_unit_invariance(name, energy_loss, projection):
    """Energies x1000 scale the warm-up energy scale s by 1000 and leave the critic's own targets
    e/s (so the critic) unchanged. Normalised units then give the same update; the paper's raw
    form does not (its direction depends on the energy's units through c / alpha)."""
    module, project = MODULES[name]
    x = real_minibatch(256)
    state = _warmed(module, project, x, steps=10)
    s = 3.7
    for units in ("normalised", "raw"):
        u1 = _update(module, project, s, energy_loss, units, projection, x, state)
        u2 = _update(module, project, 1000.0 * s, energy_loss, units, projection, x, state)
        if units == "normalised":
            torch.testing.assert_close(u1, u2, rtol=1e-10, atol=1e-14)
        elif energy_loss == "paper":  # claims nothing, and is shown to change
            assert float((u1 - u2).norm()) > 1e-3 * float(u1.norm())


@pytest.mark.parametrize("name", sorted(MODULES))
@pytest.mark.parametrize("energy_loss", ["paper", "critic"])
def test_energy_grad_mean_reaches_the_mean_only(name, energy_loss):
    """--energy-grad mean: g_E is autograd of L_E with the sample's noise scale detached, g_R is
    unchanged, and the energy critic's part leaves the log-std head alone (the sample path moves it)."""
    module, _ = MODULES[name]
    actor, qf = agent(module, "simba")
    x, params = real_minibatch(), list(actor.parameters())
    alpha, s = 0.2, 3.7
    out = {}
    for mode in ("sample", "mean"):
        torch.manual_seed(1)
        parts = {}
        out[mode] = module.actor_gradients(actor, qf, x, alpha, s, params, energy_loss, "raw", parts, mode), parts
    torch.manual_seed(1)
    a, logp, a_mu = actor.sample(x, mean_path=True)
    assert torch.equal(a, a_mu)
    q_e = qf(x, torch.stack([a_mu] * 4))
    l_e = s * torch.max(q_e[2], q_e[3]).mean() + (alpha * logp.mean() if energy_loss == "paper" else 0.0)
    (g_r, g_e, *_), parts = out["mean"]
    torch.testing.assert_close(g_e, flat_grad(l_e, params), rtol=1e-10, atol=1e-12)
    torch.testing.assert_close(g_r, out["sample"][0][0], rtol=1e-12, atol=1e-14)
    n_std = sum(p.numel() for p in actor.log_std.parameters())
    idx = {id(p): i for i, p in enumerate(params)}
    start = sum(p.numel() for p in params[:idx[id(next(actor.log_std.parameters()))]])
    std_part = slice(start, start + n_std)
    assert float(parts["energy_critic"][std_part].abs().max()) == 0.0
    assert float(out["sample"][1]["energy_critic"][std_part].abs().max()) > 1e-8


@pytest.mark.parametrize("energy_loss", ["paper", "critic"])
def test_energy_action_mean_reads_the_energy_critic_at_the_evaluated_action(energy_loss):
    """--energy-action mean: g_E is autograd of L_E with Q_e read at tanh(mean) (the action the
    evaluation runs), log pi still at the sample; g_R is unchanged; the energy critic's part
    leaves the log-std head alone; and it differs from the sampled action's g_E."""
    actor, qf = agent(sac_pegrad, "simba")
    x, params = real_minibatch(), list(actor.parameters())
    alpha, s = 0.2, 3.7
    out = {}
    for mode in ("sample", "mean"):
        torch.manual_seed(1)
        parts = {}
        out[mode] = sac_pegrad.actor_gradients(actor, qf, x, alpha, s, params, energy_loss, "raw", parts,
                                               energy_action=mode), parts
    torch.manual_seed(1)
    a, logp = actor.sample(x)
    q_e = qf(x, torch.stack([actor.act(x)] * 4))
    l_e = s * torch.max(q_e[2], q_e[3]).mean() + (alpha * logp.mean() if energy_loss == "paper" else 0.0)
    (g_r, g_e, _, loss_e, _), parts = out["mean"]
    torch.testing.assert_close(g_e, flat_grad(l_e, params), rtol=1e-10, atol=1e-12)
    assert float(loss_e) == pytest.approx(float(l_e))
    torch.testing.assert_close(g_r, out["sample"][0][0], rtol=1e-12, atol=1e-14)
    idx = {id(p): i for i, p in enumerate(params)}
    start = sum(p.numel() for p in params[:idx[id(next(actor.log_std.parameters()))]])
    std_part = slice(start, start + sum(p.numel() for p in actor.log_std.parameters()))
    assert float(parts["energy_critic"][std_part].abs().max()) == 0.0
    assert float((g_e - out["sample"][0][1]).norm()) > 1e-6 * float(g_e.norm())


def handed_to_adam(monkeypatch, n: int, gates=None, **flags) -> list:
    """n actor updates of a built Learner (``flags``: its Args); for each, (g_R, the projection's full
    update g_R + g_E_perp, the flat gradient update_actor handed Adam, its logs). ``gates``:
    --energy-guard's gate, set before each update."""
    from tests.test_sac_compile import built

    args, L, rb, stats = built(sac_pegrad, "mlp", True, task_ref="minibatch", **flags)
    seen, real = [], sac_optim.adam_apply

    def spy(opt, params, grads, ok, v_grads=None):
        if params is L.actor_params:
            seen.append(torch.cat([x.reshape(-1) for x in grads]).clone())
        return real(opt, params, grads, ok, v_grads)

    monkeypatch.setattr(sac_pegrad, "adam_apply", spy)
    out = []
    for k in range(n):
        if gates is not None:
            L.energy_gate.fill_(gates[k])
        batch = rb.sample(args.batch_size)
        torch.manual_seed(10 + k)
        g_r, g_e, *_ = sac_pegrad.actor_gradients(L.actor, L.qf, sac_common.normalize(batch["obs"], stats),
                                                  L.alpha_t, L.energy_scale, L.actor_params)
        full = sac_pegrad.pegrad_project(g_r, g_e, cap_by_task=True)[0]
        torch.manual_seed(10 + k)
        logs = sac_pegrad.update_actor(L, batch, stats, diagnose=False)
        out.append((g_r, full, seen[-1], logs))
    return out


def test_energy_warmup_ramps_the_energy_step_in(monkeypatch):
    """--energy-warmup W: the k-th actor update (k = 0, 1, ...) hands Adam g_R + min(1, k / W) g_E_perp,
    the projection's own update scaled back towards g_R; g_R itself is untouched."""
    steps = handed_to_adam(monkeypatch, 6, energy_warmup=4)
    for k, (g_r, full, handed, logs) in enumerate(steps):
        ramp = min(1.0, k / 4)
        assert float(logs["pegrad/energy_ramp"]) == pytest.approx(ramp)
        torch.testing.assert_close(handed, g_r + ramp * (full - g_r), rtol=1e-5, atol=1e-7)
    assert float((steps[0][2] - steps[-1][2]).norm()) > 0


def test_return_guard_opens_within_the_tolerance_of_its_best():
    """ReturnGuard(tol, n): shut until n episodes have ended; then open iff the mean of the last n
    returns is >= best - tol |best|, best the largest such mean so far (hand-computed)."""
    g = sac_pegrad.ReturnGuard(0.1, 2)
    got = [g.add(r) for r in (10, 30, 50, 20, 16, 40)]
    # means: -, 20, 40, 35, 18, 28; bests: -, 20, 40, 40, 40, 40; thresholds 36 from the third on
    assert got == [False, True, True, False, False, False]
    assert g.best == 40 and g.returns == [16, 40]
    g2 = sac_pegrad.ReturnGuard(0.1, 2, g.state())
    assert g2.add(42) is True and g2.best == 41  # mean 41, a new best: open
    assert g2.add(38) is True  # mean 40 >= 41 - 4.1
    neg = sac_pegrad.ReturnGuard(0.1, 1)
    assert [neg.add(r) for r in (-100, -105, -115)] == [True, True, False]  # threshold -110: |best| scales it
    assert sac_pegrad.ReturnGuard(0.0, 1).add(5.0) is True


def test_return_guard_plateau_waits_while_the_return_rises():
    """ReturnGuard(tol, n, plateau=P): also shut while the best mean has grown by more than tol |best_P|
    over the last P windows (best_P: the best P episodes earlier; shut until it exists). Hand-computed
    with tol 0.1, n 1, P 2: the same returns open the plain guard on every rise."""
    rets = (10, 20, 30, 31, 32, 20, 33, 40, 40, 40)
    plain, g = sac_pegrad.ReturnGuard(0.1, 1), sac_pegrad.ReturnGuard(0.1, 1, plateau=2)
    got_plain, got = [plain.add(r) for r in rets], [g.add(r) for r in rets]
    assert got_plain == [True, True, True, True, True, False, True, True, True, True]
    # bests 10 20 30 31 32 32 33 40 40 40; two earlier: - - 10 20 30 31 32 32 33 40; best <= 1.1 x that:
    #        -  -  F  F  T  T  T  F  F  T   (and the plain guard's m >= 0.9 best: the 6th is shut)
    assert got == [False, False, False, False, True, False, True, False, False, True]
    g2 = sac_pegrad.ReturnGuard(0.1, 1, g.state(), plateau=2)  # a resumed run keeps the bests it compares with
    assert g2.bests == [40, 40, 40] and g2.add(40) is True and g2.add(48) is False  # 48 > 1.1 x 40
    assert "bests" not in plain.state()


def test_return_guard_soft_lets_a_share_in_while_the_return_rises():
    """ReturnGuard(tol, n, plateau=P, soft=True): where the plateau guard is shut because the best grew
    by more than tol |best_P|, the gate is the share tol |best_P| / (best - best_P); 1 within the
    tolerance; 0 until best_P exists and while the return is below the plain guard's threshold.
    Hand-computed with tol 0.1, n 1, P 2 on the plateau test's returns."""
    rets = (10, 20, 30, 31, 32, 20, 33, 40, 40, 40)
    hard, g = sac_pegrad.ReturnGuard(0.1, 1, plateau=2), sac_pegrad.ReturnGuard(0.1, 1, plateau=2, soft=True)
    got_hard, got = [hard.add(r) for r in rets], [g.add(r) for r in rets]
    # bests 10 20 30 31 32 32 33 40 40 40, two earlier - - 10 20 30 31 32 32 33 40: growth - - 20 11 2 1 1 8 7 0,
    # tolerated 1 2 3 3.1 3.2 3.2 3.3 4: share 1/20, 2/11, 1, 1, (shut: 20 < 0.9 x 32), 1, 3.2/8, 3.3/7, 1
    want = [0.0, 0.0, 1 / 20, 2 / 11, 1.0, 0.0, 1.0, 3.2 / 8, 3.3 / 7, 1.0]
    assert got == pytest.approx(want)
    assert [w == 1.0 for w in want] == got_hard  # where it is 1 the plateau guard is open, and only there
    g2 = sac_pegrad.ReturnGuard(0.1, 1, g.state(), plateau=2, soft=True)  # resumed: the same bests
    assert g2.add(40) == 1.0 and g2.add(48) == pytest.approx(4 / 8)


def test_energy_guard_gates_the_energy_step(monkeypatch):
    """--energy-guard: with the gate shut the actor hands Adam g_R alone (Base's step); open, the
    projection's full update g_R + g_E_perp. The gate is logged as pegrad/energy_gate."""
    gates = (0.0, 1.0, 0.0)
    for gate, (g_r, full, handed, logs) in zip(gates, handed_to_adam(monkeypatch, 3, gates, energy_guard=0.05)):
        assert float(logs["pegrad/energy_gate"]) == gate
        torch.testing.assert_close(handed, full if gate else g_r, rtol=1e-5, atol=1e-7)
        assert float((full - g_r).norm()) > 1e-3 * float(g_r.norm())


def test_second_moment_task_keeps_the_task_step():
    """--second-moment task: Adam's v comes from g_R alone, so after many updates g_R + g_E_perp
    the task step is the one an optimiser fed g_R alone would take; with the default (v from the
    whole update) an energy part as large as g_R shrinks it. adam_step predicts adam_apply."""
    torch.manual_seed(0)
    n, k = 40, 200
    p0 = torch.randn(n, dtype=torch.float64)
    gs = [torch.randn(n, dtype=torch.float64) for _ in range(k)]
    es = []
    for g in gs:  # an energy part orthogonal to g_R with ||g_E_perp|| = ||g_R|| (the cap binding)
        e = torch.randn(n, dtype=torch.float64)
        e -= (e @ g) / (g @ g) * g
        es.append(e * g.norm() / e.norm())

    def warmed(kind):
        p = p0.clone().requires_grad_(True)
        opt = torch.optim.Adam([p], lr=1e-3)
        sac_optim.adam_init(opt)
        ok = torch.tensor(True)
        for g, e in zip(gs, es):
            upd = g if kind == "task-only" else g + e
            sac_optim.adam_apply(opt, [p], [upd], ok, [g] if kind == "task" else None)
        return p, opt

    p_ref, o_ref = warmed("task-only")
    g, e = torch.randn(n, dtype=torch.float64), torch.randn(n, dtype=torch.float64)  # one probe for both
    steps = {}
    for kind in ("task", "update"):
        p, opt = warmed(kind)
        v = opt.state[p]["exp_avg_sq"]
        if kind == "task":
            torch.testing.assert_close(v, o_ref.state[p_ref]["exp_avg_sq"], rtol=1e-12, atol=0)
        vg = g if kind == "task" else None
        steps[kind] = sac_optim.adam_step(opt, [p], g, vg)  # the task step in this state
        # the diagnostics' model of the step is the step adam_apply takes (for a whole update g + e)
        predicted = sac_optim.adam_step(opt, [p], g + e, vg)
        before = p.detach().clone()
        sac_optim.adam_apply(opt, [p], [g + e], torch.tensor(True), None if vg is None else [vg])
        torch.testing.assert_close(p.detach() - before, predicted, rtol=1e-10, atol=1e-15)
    ratio = float(steps["update"].norm() / steps["task"].norm())
    assert ratio < 0.8, ratio  # measured ~0.71 = 1/sqrt(2): v doubled by the energy part


@pytest.mark.parametrize("module", [sac_pegrad, sac_pcgrad], ids=lambda m: m.__name__)
def test_second_moment_flag_reaches_the_optimiser(monkeypatch, module):
    """update_actor hands g_R to adam_apply as the second-moment gradient with --second-moment
    task, and nothing (the update itself) with update."""
    from tests.test_sac_compile import built

    seen = {}
    real = sac_optim.adam_apply

    def spy(opt, params, grads, ok, v_grads=None):
        if params is L.actor_params:
            seen["v"] = None if v_grads is None else torch.cat([x.reshape(-1) for x in v_grads]).clone()
            seen["update"] = torch.cat([x.reshape(-1) for x in grads]).clone()
        return real(opt, params, grads, ok, v_grads)

    monkeypatch.setattr(module, "adam_apply", spy)  # the name the script's update_actor calls
    for kind in ("update", "task"):
        extra = {"energy_cap": "task"} if module is sac_pegrad else {}
        args, L, rb, stats = built(module, "mlp", True, second_moment=kind, **extra)
        out = module.update_actor(L, rb.sample(args.batch_size), stats, diagnose=False)
        if kind == "update":
            assert seen["v"] is None
        else:  # g_R: its norm is the logged one, and it is not the update (which has an energy part)
            tag = "pegrad" if module is sac_pegrad else "pcgrad"
            assert float(seen["v"].norm()) == pytest.approx(float(out[f"{tag}/norm_gr"]), rel=1e-5)
            assert float((seen["update"] - seen["v"]).norm()) > 1e-3 * float(seen["v"].norm())


@pytest.mark.parametrize("twin", ["max", "mean"])
@pytest.mark.parametrize("target_action", ["sample", "mean"])
def test_energy_twin_and_target_action_set_the_energy_target(twin, target_action):
    """--energy-twin / --energy-target-action: the energy members' TD loss is against
    e/s + gamma (1 - term) twin(Q_e'(s', a')) with twin = max or mean and a' the sampled next action
    or tanh(mean(s')); the task members' target is untouched (SAC's, at the sampled a')."""
    from tests.test_sac_compile import built

    args, L, rb, stats = built(sac_pegrad, "mlp", True, energy_twin=twin, energy_target_action=target_action)
    batch = {k: v.clone() for k, v in rb.sample(args.batch_size).items()}
    n_obs, n_next = sac_common.normalize(batch["obs"], stats), sac_common.normalize(batch["next_obs"], stats)
    with torch.no_grad():
        q = L.qf(n_obs, batch["act"])
        torch.manual_seed(3)
        next_a, next_logp = L.actor.sample(n_next)
        qt_s = L.qf_target(n_next, next_a)
        qt_m = L.qf_target(n_next, L.actor.act(n_next))
    def bootstrap(w, t):  # the energy twin's value at s' for each setting
        qt = qt_m if t == "mean" else qt_s
        return torch.max(qt[2], qt[3]) if w == "max" else 0.5 * (qt[2] + qt[3])

    e_next = bootstrap(twin, target_action)
    nd, s = 1.0 - batch["term"], L.energy_scale
    target_e = batch["energy"] / s + args.gamma * nd * e_next
    target_r = batch["rew"] + args.gamma * nd * (torch.min(qt_s[0], qt_s[1]) - L.alpha_t * next_logp)
    torch.manual_seed(3)
    out = sac_pegrad.update_critics(L, batch, stats)
    assert float(out["losses/qfe1_loss"]) == pytest.approx(float(((q[2] - target_e) ** 2).mean()), rel=1e-5)
    assert float(out["losses/qfe2_loss"]) == pytest.approx(float(((q[3] - target_e) ** 2).mean()), rel=1e-5)
    assert float(out["losses/qf1_loss"]) == pytest.approx(float(((q[0] - target_r) ** 2).mean()), rel=1e-5)
    # the four settings give four different energy targets (a dead flag would pass the checks above)
    for w in ("max", "mean"):
        for t in ("sample", "mean"):
            if (w, t) != (twin, target_action):
                assert float((bootstrap(w, t) - e_next).abs().max()) > 1e-6


@pytest.mark.parametrize("module", [sac_pegrad, sac_pcgrad, sac_lambda], ids=lambda m: m.__name__)
def test_energy_terminal_bootstrap_charges_energy_after_a_fall(module):
    """--energy-terminal: at a terminal transition the energy target is e/s alone (cut, the paper's
    literal form) or e/s + gamma max Q_e'(s', a') (bootstrap); non-terminal rows and the task
    members' target are the same under both."""
    from tests.test_sac_compile import built

    losses = {}
    for how in ("cut", "bootstrap"):
        args, L, rb, stats = built(module, "mlp", True, energy_terminal=how)
        torch.manual_seed(5)
        batch = {k: v.clone() for k, v in rb.sample(args.batch_size).items()}
        batch["term"][:4] = 1.0  # some falls in the batch
        n_obs, n_next = sac_common.normalize(batch["obs"], stats), sac_common.normalize(batch["next_obs"], stats)
        with torch.no_grad():
            q = L.qf(n_obs, batch["act"])
            torch.manual_seed(3)
            next_a, next_logp = L.actor.sample(n_next)
            qt = L.qf_target(n_next, next_a)
        nd = 1.0 - batch["term"]
        nd_e = nd if how == "cut" else torch.ones_like(nd)
        target_e = batch["energy"] / L.energy_scale + args.gamma * nd_e * torch.max(qt[2], qt[3])
        target_r = batch["rew"] + args.gamma * nd * (torch.min(qt[0], qt[1]) - L.alpha_t * next_logp)
        torch.manual_seed(3)
        out = module.update_critics(L, batch, stats)
        assert float(out["losses/qfe1_loss"]) == pytest.approx(float(((q[2] - target_e) ** 2).mean()), rel=1e-5)
        assert float(out["losses/qf1_loss"]) == pytest.approx(float(((q[0] - target_r) ** 2).mean()), rel=1e-5)
        losses[how] = (float(out["losses/qfe1_loss"]), float(out["losses/qf1_loss"]))
    assert losses["cut"][0] != pytest.approx(losses["bootstrap"][0], rel=1e-4)  # the flag reaches the target
    assert losses["cut"][1] == pytest.approx(losses["bootstrap"][1], rel=1e-6)


def test_energy_twin_mean_is_autograd_of_its_loss():
    """--energy-twin mean: g_E is autograd of L_E = E[alpha log pi + s (Q_e1 + Q_e2) / 2], not of the max."""
    actor, qf = agent(sac_pegrad, "simba")
    x, params = real_minibatch(), list(actor.parameters())
    alpha, s = 0.2, 3.7
    torch.manual_seed(1)
    g_r, g_e, *_ = sac_pegrad.actor_gradients(actor, qf, x, alpha, s, params, "paper", "raw", energy_twin="mean")
    torch.manual_seed(1)
    g_e_max = sac_pegrad.actor_gradients(actor, qf, x, alpha, s, params, "paper", "raw")[1]
    torch.manual_seed(1)
    a, logp = actor.sample(x)
    q = qf(x, a)
    l_e = s * (0.5 * (q[2] + q[3])).mean() + alpha * logp.mean()
    torch.testing.assert_close(g_e, flat_grad(l_e, params), rtol=1e-10, atol=1e-12)
    assert float((g_e - g_e_max).norm()) > 1e-6 * float(g_e.norm())


@pytest.mark.parametrize("task_ref,basis", [("minibatch", "ref"), ("ema", "ref"), ("ema", "ref+task")])
def test_projection_step_adds_a_projected_capped_energy_step_to_adams_task_step(monkeypatch, task_ref, basis):
    """--projection step: the actor moves by Adam's step on g_R alone (its moments saw g_R alone) plus
    an Adam step of g_E with g_E's own moments, projected orthogonal to the task direction (g_R, or
    its running average with --task-ref ema), with --step-basis ref+task orthogonal to the task step
    too, and no longer than the task step; the logged mom_dLR_energy is g_R . that energy step (0 for
    minibatch) and cos_task_energy the cosine of the two steps (0 with ref+task)."""
    from tests.test_sac_compile import built

    seen = []
    real = sac_pegrad.pegrad_project

    def spy(g_r, g_e, precond=None, ref=None, **k):
        seen.append((g_r.clone(), g_e.clone(), None if ref is None else ref.clone()))
        return real(g_r, g_e, precond, ref, **k)

    monkeypatch.setattr(sac_pegrad, "pegrad_project", spy)
    parts_seen, real_grads = [], sac_pegrad.actor_gradients

    def spy_grads(*a, **k):  # the gradient parts of a diagnosing update (a dict filled in place)
        out = real_grads(*a, **k)
        parts_seen.append(a[8] if len(a) > 8 else k.get("parts"))
        return out

    monkeypatch.setattr(sac_pegrad, "actor_gradients", spy_grads)
    args, L, rb, stats = built(sac_pegrad, "mlp", False, projection="step", task_ref=task_ref, step_basis=basis)
    flat = lambda: torch.cat([p.detach().reshape(-1) for p in L.actor_params]).double()  # noqa: E731
    m_e, fired = torch.zeros(L.m_energy.numel(), dtype=torch.float64), []
    m_r, v_e = torch.zeros_like(m_e), torch.zeros_like(m_e)
    for k in range(5):
        batch = rb.sample(args.batch_size)
        if k == 3:  # a large task second moment shrinks the task step below the energy step's: the cap must fire
            for p in L.actor_params:
                L.actor_optimizer.state[p]["exp_avg_sq"].mul_(1e6)
        before = flat()
        out = sac_pegrad.update_actor(L, batch, stats, diagnose=k == 4)
        g_r, g_e, ref = seen[-1]
        # Adam's task step, from its moments after the step (they saw g_R alone)
        m_e = 0.9 * m_e + 0.1 * g_e.double()
        v_e = 0.999 * v_e + 0.001 * g_e.double() ** 2
        st = L.actor_optimizer.state[L.actor_params[0]]
        t = float(st["step"])
        v = torch.cat([L.actor_optimizer.state[p]["exp_avg_sq"].reshape(-1) for p in L.actor_params]).double()
        m = torch.cat([L.actor_optimizer.state[p]["exp_avg"].reshape(-1) for p in L.actor_params]).double()
        m_r = 0.9 * m_r + 0.1 * g_r.double()
        torch.testing.assert_close(m, m_r, rtol=1e-5, atol=1e-9)  # Adam's moments saw g_R alone
        den = (v / (1 - 0.999 ** t)).sqrt() + 1e-8
        d_t = -3e-4 * m / (1 - 0.9 ** t) / den
        d_e = flat() - before - d_t
        r = (g_r if ref is None else ref).double()
        assert abs(float(r @ d_e)) < 1e-3 * float(r.norm() * d_e.norm())  # d_e: a float32 difference of parameters
        assert float(d_e.norm()) <= float(d_t.norm()) * (1 + 1e-4) and float(d_e.norm()) > 0.05 * float(d_t.norm())
        raw = -3e-4 * m_e / (1 - 0.9 ** t) / ((v_e / (1 - 0.999 ** t)).sqrt() + 1e-8)  # g_E's own Adam step
        want = raw - (r @ raw) / (r @ r) * r
        cos_te = float(torch.nn.functional.cosine_similarity(d_t, d_e, dim=0))
        if basis == "ref+task":  # Gram-Schmidt: orthogonal to r and to the task step's part orthogonal to r
            q = d_t - (r @ d_t) / (r @ r) * r
            want = want - (q @ want) / (q @ q) * q
            assert abs(cos_te) < 1e-3 and abs(float(out["pegrad/cos_task_energy"])) < 1e-6
        else:
            assert float(out["pegrad/cos_task_energy"]) == pytest.approx(cos_te, abs=1e-3)
        if not out["pegrad/rescale_frac"]:  # uncapped: the projected Adam step of g_E itself
            torch.testing.assert_close(d_e, want, rtol=1e-3, atol=1e-7)
        assert float(torch.nn.functional.cosine_similarity(want, d_e, dim=0)) > 0.999
        tol = 1e-4 * float(g_r.norm() * d_e.norm())  # d_e is a float32 difference of parameters
        assert float(out["pegrad/mom_dLR_energy"]) == pytest.approx(float(g_r.double() @ d_e), rel=1e-3, abs=tol)
        if k == 4:  # each step's first-order change of the entropy -E[log pi]: -grad E[log pi] . step
            g_logp = parts_seen[-1]["entropy"].double() / float(L.alpha_t)
            assert float(out["pegrad/dH_task"]) == pytest.approx(float(-(g_logp @ d_t)), rel=1e-3)
            assert float(out["pegrad/dH_energy"]) == pytest.approx(float(-(g_logp @ d_e)), rel=1e-2, abs=1e-4 * float(g_logp.norm() * d_e.norm()))
        else:
            assert "pegrad/dH_task" not in out
        fired.append(float(out["pegrad/rescale_frac"]))
        assert "pegrad/norm_ge_perp" not in out
    assert min(fired) == 0.0 and max(fired) == 1.0  # both branches of the cap


@pytest.mark.parametrize("task_ref,guard", [("minibatch", False), ("ema", False), ("ema", True)])
def test_projection_momentum_makes_adams_energy_step_orthogonal_to_the_task_direction(monkeypatch, task_ref, guard):
    """--projection momentum: after every update the energy part of Adam's first moment (agent.m_energy)
    is orthogonal, in Adam's metric P, to this minibatch's g_R and (--task-ref ema) to its running
    average, so the step's energy part -lr P m_E_hat leaves L_R unchanged to first order along both (the
    logged mom_dLR_energy and mom_dLRref_energy are 0); the task part of the moment (exp_avg - m_E) is
    the beta1 average of g_R alone, as with plain. Under the plain projection the same cosines are not 0
    (the check can fail). With the return guard (--energy-guard) shut after three updates no new energy
    part comes in, yet the moment's lingering energy part stays orthogonal while it decays."""
    from tests.test_sac_compile import built

    seen, real = [], sac_pegrad.pegrad_project

    def spy(g_r, g_e, precond=None, ref=None, **k):
        seen.append((g_r.clone(), None if ref is None else ref.clone()))
        return real(g_r, g_e, precond, ref, **k)

    monkeypatch.setattr(sac_pegrad, "pegrad_project", spy)
    cos = {}
    for projection in ("momentum", "plain"):
        args, L, rb, stats = built(sac_pegrad, "mlp", False, projection=projection, task_ref=task_ref,
                                   energy_guard=0.05 if guard else 0.0)
        flat = lambda key: torch.cat([L.actor_optimizer.state[p][key].reshape(-1) for p in L.actor_params]).double()  # noqa: E731
        m_r, cos[projection], m_e_norms = None, [], []
        for k in range(6):
            if guard:  # the gate as ReturnGuard sets it between updates: open, then shut
                L.energy_gate.fill_(1.0 if k < 3 else 0.0)
            out = sac_pegrad.update_actor(L, rb.sample(args.batch_size), stats, diagnose=k == 5)
            g_r, ref = seen[-1]
            m_r = 0.1 * g_r.double() if m_r is None else 0.9 * m_r + 0.1 * g_r.double()
            m, v, t = flat("exp_avg"), flat("exp_avg_sq"), float(L.actor_optimizer.state[L.actor_params[0]]["step"])
            m_e = L.m_energy.double()
            m_e_norms.append(float(m_e.norm()))
            torch.testing.assert_close(m - m_e, m_r, rtol=1e-4, atol=1e-8)  # the task part: g_R's average alone
            p = 1.0 / ((v / (1 - 0.999 ** t)).sqrt() + 1e-8)
            for d in [g_r] + ([] if ref is None else [ref]):
                d = d.double()
                cos[projection].append(float((p * d @ m_e) / ((p * d @ d).sqrt() * (p * m_e @ m_e).sqrt())))
        if projection == "momentum":
            assert max(abs(c) for c in cos[projection]) < 1e-4
            keys = [("pegrad/mom_dLR_energy", "pegrad/mom_dLR_task")]
            if task_ref == "ema":
                keys.append(("pegrad/mom_dLRref_energy", "pegrad/mom_dLRref_task"))
            for energy, task in keys:
                assert abs(float(out[energy])) < 1e-4 * abs(float(out[task]))
            assert 0.0 < float(out["pegrad/mom_removed"]) <= 1.0
            if guard:  # shut: the energy moment only decays (and loses its task components), it never grows
                assert m_e_norms[2] > 0 and all(b <= a * 0.9 + 1e-12 for a, b in zip(m_e_norms[2:], m_e_norms[3:]))
                assert float(out["pegrad/energy_gate"]) == 0.0
        else:
            assert "pegrad/mom_removed" not in out
    assert max(abs(c) for c in cos["plain"][2:]) > 1e-2  # the plain projection's momentum is not orthogonal in P


@pytest.mark.parametrize("task_ref", ["minibatch", "ema"])
def test_projection_momentum_conflict_removes_only_the_part_that_raises_the_task_loss(monkeypatch, task_ref):
    """--projection momentum-conflict (PCGrad+'s rule on Adam's energy moment): after every update
    d . P m_E >= 0 for d = this minibatch's g_R and (--task-ref ema) its running average, so the step's
    energy part never raises L_R along them to first order; where the moment built from the plain
    projection's update already has d . P m_E >= 0 for every d it is kept as it is (nothing removed),
    and where it conflicts the conflicting components end at 0. Both cases must occur (the check can fail)."""
    from tests.test_sac_compile import built

    seen, real = [], sac_pegrad.pegrad_project

    def spy(g_r, g_e, precond=None, ref=None, **k):
        out = real(g_r, g_e, precond, ref, **k)
        seen.append((g_r.clone(), None if ref is None else ref.clone(), out[0].clone()))
        return out

    monkeypatch.setattr(sac_pegrad, "pegrad_project", spy)
    args, L, rb, stats = built(sac_pegrad, "mlp", False, projection="momentum-conflict", task_ref=task_ref)
    flat = lambda key: torch.cat([L.actor_optimizer.state[p][key].reshape(-1) for p in L.actor_params]).double()  # noqa: E731
    kept, cut = 0, 0
    for k in range(10):
        m_e_prev = L.m_energy.double().clone()
        v_prev, t_prev = flat("exp_avg_sq") if k else None, k
        out = sac_pegrad.update_actor(L, rb.sample(args.batch_size), stats, diagnose=False)
        g_r, ref, update = seen[-1]
        g = g_r.double()
        v, t = flat("exp_avg_sq"), float(L.actor_optimizer.state[L.actor_params[0]]["step"])
        assert t == t_prev + 1 and (v_prev is None or not torch.equal(v, v_prev))
        p = 1.0 / ((v / (1 - 0.999 ** t)).sqrt() + 1e-8)  # Adam's metric of this step (v from g_R alone)
        m_e = L.m_energy.double()
        pre = 0.9 * m_e_prev + 0.1 * (update.double() - g)  # the moment the plain projection would leave
        dirs = [g] + ([] if ref is None else [ref.double()])
        cos = lambda d, x: float((p * d @ x) / ((p * d @ d).sqrt() * (p * x @ x).sqrt()))  # noqa: E731
        for d in dirs:
            assert cos(d, m_e) > -1e-5  # never against the task
        if all(cos(d, pre) >= 0 for d in dirs):
            torch.testing.assert_close(m_e, pre, rtol=1e-4, atol=1e-9)
            assert float(out["pegrad/mom_removed"]) < 1e-6
            kept += 1
        else:
            assert any(abs(cos(d, m_e)) < 1e-5 for d in dirs if cos(d, pre) < 0)
            assert 0.0 < float(out["pegrad/mom_removed"]) <= 1.0
            cut += 1
    assert kept and cut, (kept, cut)
