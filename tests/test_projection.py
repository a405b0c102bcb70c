"""Projection identities of PEGrad (Algorithm 1) and PCGrad+, property-based.

Every script that carries its own copy of a projection is checked here:
``sac_pegrad.pegrad_project``, ``sac_pcgrad.pcgrad_project`` and, once it
exists, ``ppo_pegrad_go2.pegrad_project``.
"""

import importlib

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

import sac_pcgrad
import sac_pegrad


def _pegrad_impls():
    impls = [sac_pegrad.pegrad_project]
    try:  # every script's pegrad_project has the same contract: (update, stats)
        impls.append(importlib.import_module("ppo_pegrad_go2").pegrad_project)
    except (ImportError, AttributeError):
        pass
    return impls


PEGRAD = _pegrad_impls()
PEGRAD_IDS = [f"{f.__module__}.{f.__name__}" for f in PEGRAD]

DIM = st.integers(1, 300)
SCALE = st.sampled_from([1e-30, 1e-12, 1e-6, 1.0, 1e6, 1e12, 1e30])


@st.composite
def grad_pair(draw):
    n = draw(DIM)
    elems = st.floats(-1.0, 1.0, width=32, allow_nan=False)
    r = draw(arrays(np.float32, n, elements=elems))
    e = draw(arrays(np.float32, n, elements=elems))
    sr, se = draw(SCALE), draw(SCALE)
    r = (r.astype(np.float64) * sr).astype(np.float32)
    e = (e.astype(np.float64) * se).astype(np.float32)
    return torch.from_numpy(r), torch.from_numpy(e)


def norm64(x):
    return float(np.linalg.norm(x.double().numpy()))


def dot64(x, y):
    return float(x.double().numpy() @ y.double().numpy())


@pytest.mark.parametrize("project", PEGRAD, ids=PEGRAD_IDS)
@settings(max_examples=300, deadline=None)
@given(grad_pair())
def test_pegrad_orthogonal_and_bounded(project, pair):
    g_r, g_e = pair
    update, stats = project(g_r, g_e)
    assert update.dtype == g_r.dtype and update.shape == g_r.shape
    assert torch.isfinite(update).all()
    ge_perp = update.double() - g_r.double()
    n_r, n_e, n_p = norm64(g_r), norm64(g_e), float(np.linalg.norm(ge_perp.numpy()))
    # g_R . g_E_perp = 0 (relative to the natural scale of the product)
    assert abs(float(g_r.double() @ ge_perp)) <= 1e-5 * n_r * max(n_e, n_r) + 1e-300
    # ||g_E_perp|| <= ||g_R|| (1 + 1e-6)   (+ float32's subnormal spacing, for outputs below 1e-38)
    tiny = 1.5e-45 * np.sqrt(g_r.numel())
    assert n_p <= n_r * (1 + 1e-6) + tiny
    # diagnostics are finite and agree with the vectors
    for k, v in stats.items():
        assert torch.isfinite(v).all(), k
    assert float(stats["norm_gr"]) == pytest.approx(n_r, rel=1e-4, abs=1e-35)
    assert float(stats["norm_ge"]) == pytest.approx(n_e, rel=1e-4, abs=1e-35)
    assert float(stats["norm_ge_perp"]) == pytest.approx(n_p, rel=1e-3, abs=1e-4 * n_r + 1e-35 + tiny)
    assert -1.0 - 1e-5 <= float(stats["cos"]) <= 1.0 + 1e-5


@pytest.mark.parametrize("project", PEGRAD, ids=PEGRAD_IDS)
@settings(max_examples=200, deadline=None)
@given(arrays(np.float32, st.integers(2, 200), elements=st.floats(-1, 1, width=32)),
       st.floats(-100, 100).filter(lambda c: abs(c) > 1e-3), SCALE)
def test_pegrad_parallel_energy_gradient_leaves_g_r(project, r, c, scale):
    g_r = torch.from_numpy((r.astype(np.float64) * scale).astype(np.float32))
    if norm64(g_r) == 0:
        return
    g_e = (g_r.double() * c).float()
    update, _ = project(g_r, g_e)
    assert norm64(update.double() - g_r.double()) <= 1e-4 * norm64(g_r)


@pytest.mark.parametrize("project", PEGRAD, ids=PEGRAD_IDS)
@settings(max_examples=200, deadline=None)
@given(grad_pair(), st.floats(0.01, 0.99))
def test_pegrad_small_orthogonal_energy_gradient_passes_unchanged(project, pair, frac):
    g_r, g_e = pair
    r64, e64 = g_r.double(), g_e.double()
    if norm64(g_r) == 0 or g_r.numel() < 2:
        return
    e_norm = float(e64.norm())
    e64 = e64 - (e64 @ r64) / (r64 @ r64) * r64
    e64 = e64 - (e64 @ r64) / (r64 @ r64) * r64
    if float(e64.norm()) <= 1e-6 * e_norm:  # g_E (numerically) parallel to g_R: no orthogonal part to keep
        return
    e64 = e64 / e64.norm() * frac * r64.norm()  # orthogonal and smaller than g_R
    g_e = e64.float()
    update, stats = project(g_r, g_e)
    expected = g_r.double() + g_e.double()
    assert norm64(update.double() - expected) <= 1e-5 * norm64(g_r)
    assert float(stats["rescaled"]) == 0.0


@pytest.mark.parametrize("project", PEGRAD, ids=PEGRAD_IDS)
def test_pegrad_rescale_fires_for_large_orthogonal_gradient(project):
    g_r = torch.tensor([1.0, 0.0, 0.0])
    g_e = torch.tensor([5.0, 3.0, 4.0])  # perp = (0, 3, 4), norm 5 > 1
    update, stats = project(g_r, g_e)
    torch.testing.assert_close(update, torch.tensor([1.0, 0.6, 0.8]))
    assert float(stats["rescaled"]) == 1.0 and float(stats["norm_ge_perp"]) == pytest.approx(1.0)
    assert float(stats["cos"]) == pytest.approx(5 / np.sqrt(50))


@pytest.mark.parametrize("project", PEGRAD, ids=PEGRAD_IDS)
def test_pegrad_zero_gradients_are_safe(project):
    z, v = torch.zeros(7), torch.arange(1.0, 8.0)
    for g_r, g_e, expected in [(z, v, z), (v, z, v), (z, z, z)]:
        update, stats = project(g_r, g_e)
        torch.testing.assert_close(update, expected)
        assert all(torch.isfinite(x).all() for x in stats.values())


@pytest.mark.parametrize("project", PEGRAD + [sac_pcgrad.pcgrad_project],
                         ids=PEGRAD_IDS + ["sac_pcgrad.pcgrad_project"])
@pytest.mark.filterwarnings("ignore:There is a performance drop")
def test_projection_is_branch_free(project):
    """vmap refuses data-dependent Python control flow and .item(): a batched call must
    work and agree with per-sample calls."""
    torch.manual_seed(0)
    g_r, g_e = torch.randn(16, 50), torch.randn(16, 50)
    g_e[:4] = -g_r[:4] * 3.0  # conflicts; some rescales
    g_r[4] = 0.0
    batched, bstats = torch.func.vmap(project)(g_r, g_e)
    for i in range(16):
        single, sstats = project(g_r[i], g_e[i])
        torch.testing.assert_close(batched[i], single, rtol=1e-5, atol=1e-6)
        for k in sstats:
            torch.testing.assert_close(bstats[k][i], sstats[k], rtol=1e-5, atol=1e-6)


# ----------------------------------------------------------------------------- PCGrad+
@settings(max_examples=300, deadline=None)
@given(grad_pair())
def test_pcgrad_sum_without_conflict_projection_with_conflict(pair):
    g_r, g_e = pair
    update, stats = sac_pcgrad.pcgrad_project(g_r, g_e)
    assert torch.isfinite(update).all()
    d = dot64(g_r, g_e)
    n_r, n_e = norm64(g_r), norm64(g_e)
    if float(stats["conflict"]) == 0.0:
        assert d >= -1e-6 * n_r * n_e  # float32 dot may round a tiny negative to 0
        expected = g_r.double() + g_e.double()
        assert norm64(update.double() - expected) <= 1e-6 * (n_r + n_e)
    else:
        assert d < 1e-6 * n_r * n_e
        ge = update.double() - g_r.double()
        assert abs(float(g_r.double() @ ge)) <= 1e-5 * n_r * max(n_e, n_r)
        # the projection only removes the g_R component: the remainder is g_E's perp part
        e_perp = g_e.double() - (g_e.double() @ g_r.double()) / (g_r.double() @ g_r.double()) * g_r.double()
        # (float32 output: a g_E part far below g_R's precision is rounded away)
        assert float((ge - e_perp).norm()) <= 1e-4 * n_e + 1e-6 * n_r


def test_pcgrad_examples_and_zeros():
    g_r = torch.tensor([1.0, 0.0])
    up, st_ = sac_pcgrad.pcgrad_project(g_r, torch.tensor([-2.0, 3.0]))  # conflict
    torch.testing.assert_close(up, torch.tensor([1.0, 3.0]))
    assert float(st_["conflict"]) == 1.0
    up, st_ = sac_pcgrad.pcgrad_project(g_r, torch.tensor([2.0, 3.0]))  # no conflict: plain sum
    torch.testing.assert_close(up, torch.tensor([3.0, 3.0]))
    assert float(st_["conflict"]) == 0.0
    z, v = torch.zeros(3), torch.tensor([1.0, -2.0, 3.0])
    torch.testing.assert_close(sac_pcgrad.pcgrad_project(z, v)[0], v)
    torch.testing.assert_close(sac_pcgrad.pcgrad_project(v, z)[0], v)
    torch.testing.assert_close(sac_pcgrad.pcgrad_project(z, z)[0], z)


@pytest.mark.parametrize("project", PEGRAD + [sac_pcgrad.pcgrad_project],
                         ids=PEGRAD_IDS + ["sac_pcgrad.pcgrad_project"])
@pytest.mark.parametrize("sr,se", [(1e-30, 1e6), (1e6, 1e-30), (1e-30, 1e30), (1e30, 1e-30)])
def test_very_unequal_norms(project, sr, se):
    g_r = torch.tensor([0.6, 0.8, 0.0]) * sr
    g_e = torch.tensor([-1.0, 0.5, 2.0]) * se  # conflicting, with an orthogonal part
    update, stats = project(g_r, g_e)
    ge = update.double() - g_r.double()
    n_r, n_e = norm64(g_r), norm64(g_e)
    assert torch.isfinite(update).all()
    assert abs(float(g_r.double() @ ge)) <= 1e-5 * n_r * max(n_e, n_r)
    if project is not sac_pcgrad.pcgrad_project:
        assert float(ge.norm()) <= n_r * (1 + 1e-6)
        assert float(stats["rescaled"]) == float(se > sr)


def as_length(x: torch.Tensor, n: int) -> torch.Tensor:
    """``x`` cut or zero-padded to ``n`` entries (a reference direction drawn for another g_R)."""
    return x[:n] if x.numel() >= n else torch.cat([x, torch.zeros(n - x.numel(), dtype=x.dtype)])


@settings(max_examples=300, deadline=None)
@given(grad_pair(), grad_pair())
def test_pegrad_against_a_reference_direction(pair, pair2):
    """--task-ref ema: g_E_perp is orthogonal to and capped by the reference direction, the
    update is g_R + g_E_perp, and ref = g_R is Algorithm 1 itself."""
    g_r, g_e = pair
    n = g_r.numel()
    ref = as_length(pair2[0], n)
    update, stats = sac_pegrad.pegrad_project(g_r, g_e, ref=ref)
    assert torch.isfinite(update).all() and all(torch.isfinite(v).all() for v in stats.values())
    ge_perp = update.double() - g_r.double()
    n_d, n_e, n_p = norm64(ref), norm64(g_e), float(np.linalg.norm(ge_perp.numpy()))
    # float32 rounding of g_R + g_E_perp limits how exactly the difference recovers g_E_perp
    slack = 1e-6 * norm64(g_r) + 1.5e-45 * np.sqrt(n)
    assert abs(float(ref.double() @ ge_perp)) <= 1e-5 * n_d * max(n_e, n_d) + slack * n_d + 1e-300
    assert n_p <= n_d * (1 + 1e-6) + slack
    same, _ = sac_pegrad.pegrad_project(g_r, g_e, ref=g_r.clone())
    assert torch.equal(same, sac_pegrad.pegrad_project(g_r, g_e)[0])


def test_pegrad_reference_special_cases():
    g_r, g_e = torch.tensor([1.0, 0.0, 0.0]), torch.tensor([0.0, 3.0, 4.0])
    # a zero reference leaves no room for an energy step
    update, stats = sac_pegrad.pegrad_project(g_r, g_e, ref=torch.zeros(3))
    assert torch.equal(update, g_r) and all(torch.isfinite(v).all() for v in stats.values())
    # a reference orthogonal to g_E keeps g_E, capped at ||ref|| (not at ||g_R||)
    update, stats = sac_pegrad.pegrad_project(g_r, g_e, ref=torch.tensor([0.5, 0.0, 0.0]))
    torch.testing.assert_close(update, torch.tensor([1.0, 0.3, 0.4]))
    assert float(stats["norm_ref"]) == pytest.approx(0.5) and float(stats["cos_gr_ref"]) == pytest.approx(1.0)
    # a reference along g_E removes it entirely
    update, _ = sac_pegrad.pegrad_project(g_r, g_e, ref=torch.tensor([0.0, 0.6, 0.8]))
    torch.testing.assert_close(update, g_r)


@settings(max_examples=200, deadline=None)
@given(grad_pair(), grad_pair(), st.booleans())
def test_energy_cap_task_keeps_the_reference_direction_with_the_task_norm(pair, pair2, adam):
    """--energy-cap task: g_E_perp is the ref projection (same direction as with the ref cap),
    its norm capped by ||g_R|| (in Adam's metric with --projection adam), not by ||ref||."""
    g_r, g_e = pair
    n = g_r.numel()
    ref = as_length(pair2[0], n)
    p = (torch.rand(n, generator=torch.Generator().manual_seed(n)) + 0.1).to(g_r.dtype) if adam else None
    up_t, st_t = sac_pegrad.pegrad_project(g_r, g_e, p, ref, cap_by_task=True)
    up_r, _ = sac_pegrad.pegrad_project(g_r, g_e, p, ref)
    assert torch.isfinite(up_t).all() and all(torch.isfinite(v).all() for v in st_t.values())
    perp_t, perp_r = up_t.double() - g_r.double(), up_r.double() - g_r.double()
    w = torch.ones(n, dtype=torch.float64) if p is None else p.double()
    norm_w = lambda x: float((x * w @ x).sqrt())
    slack = 1e-6 * norm64(g_r) * float(w.max().sqrt()) + 1e-30
    assert norm_w(perp_t) <= norm_w(g_r.double()) * (1 + 1e-5) + slack  # the task cap
    # the same direction as the ref-capped step: parallel, and never shorter
    nt, nr = norm64(perp_t.float()), norm64(perp_r.float())
    if nt > 1e3 * slack and nr > 1e3 * slack:
        assert float(perp_t @ perp_r) >= (1 - 1e-4) * nt * nr
    # without a reference the flag changes nothing (Algorithm 1)
    assert torch.equal(sac_pegrad.pegrad_project(g_r, g_e, p, cap_by_task=True)[0], sac_pegrad.pegrad_project(g_r, g_e, p)[0])


def test_energy_cap_task_special_case():
    """Hand-computed: ref orthogonal to g_E keeps g_E whole; capped at ||g_R|| = 1 it becomes
    (0.6, 0.8), where the ref cap (||ref|| = 0.5) gives (0.3, 0.4)."""
    g_r, g_e, ref = torch.tensor([1.0, 0.0, 0.0]), torch.tensor([0.0, 3.0, 4.0]), torch.tensor([0.5, 0.0, 0.0])
    update, stats = sac_pegrad.pegrad_project(g_r, g_e, ref=ref, cap_by_task=True)
    torch.testing.assert_close(update, torch.tensor([1.0, 0.6, 0.8]))
    assert float(stats["rescaled"]) == 1.0 and float(stats["norm_ge_perp"]) == pytest.approx(1.0)
    # a g_E shorter than ||g_R|| but longer than ||ref|| is left whole by the task cap
    update, stats = sac_pegrad.pegrad_project(g_r, 0.15 * g_e, ref=ref, cap_by_task=True)
    torch.testing.assert_close(update, torch.tensor([1.0, 0.45, 0.6]))
    assert float(stats["rescaled"]) == 0.0


def test_task_ref_ema_is_the_bias_corrected_average():
    args = sac_pegrad.Args(arch="mlp", hidden_dim=8, task_ref="ema", cuda=False)
    L = sac_pegrad.Learner(args, 3, 2, "cpu")
    n = L.gr_ema.numel()
    g1, g2 = torch.full((n,), 2.0), torch.full((n,), -1.0)
    torch.testing.assert_close(sac_pegrad.task_ref_ema(L, g1), g1)  # one sample: itself
    # two: (b1 (1 - b1) g1 + (1 - b1) g2) / (1 - b1^2)
    b1 = L.actor_optimizer.param_groups[0]["betas"][0]
    expect = (b1 * (1 - b1) * g1 + (1 - b1) * g2) / (1 - b1 ** 2)
    torch.testing.assert_close(sac_pegrad.task_ref_ema(L, g2), expect)
    # a non-finite g_R is left out of the average
    bad = g1.clone()
    bad[0] = float("nan")
    torch.testing.assert_close(sac_pegrad.task_ref_ema(L, bad), expect)
    assert float(L.gr_ema_n) == 2.0


def test_step_diagnostics_split_the_update_into_task_and_energy_steps():
    """``dLE_task + dLE_energy`` is the whole applied step's first-order change of L_E (and the
    same for L_R), from an Adam state with history: the split loses nothing."""
    import sac_optim

    torch.manual_seed(0)
    p = torch.nn.Parameter(torch.randn(7, dtype=torch.float64))
    opt = torch.optim.Adam([p], lr=1e-3)
    sac_optim.adam_init(opt)
    for _ in range(3):  # momentum and second moment with history
        p.grad = torch.randn(7, dtype=torch.float64)
        opt.step()
    g_r, g_e = torch.randn(7, dtype=torch.float64), 50 * torch.randn(7, dtype=torch.float64)
    update = g_r + 0.3 * torch.randn(7, dtype=torch.float64)
    parts = {"entropy": torch.randn(7, dtype=torch.float64), "energy_critic": g_e}
    st = sac_optim.step_diagnostics(opt, [p], g_r, g_e, update, parts)
    whole = sac_optim.adam_step(opt, [p], update)
    torch.testing.assert_close(st["step_dLE_task"].double() + st["step_dLE_energy"].double(), g_e @ whole,
                               rtol=1e-5, atol=1e-9)
    torch.testing.assert_close(st["step_dLR_task"].double() + st["step_dLR_energy"].double(), g_r @ whole,
                               rtol=1e-5, atol=1e-9)
    torch.testing.assert_close(st["step_dLE_task"].double(), g_e @ sac_optim.adam_step(opt, [p], g_r),
                               rtol=1e-5, atol=1e-9)


def test_momentum_split_is_the_step_of_the_energy_parts_alone():
    """sac_optim.momentum_split: with Adam's state after updates g_R_k + e_k, the energy part of the
    next step is -lr m_e_hat / (sqrt(v_hat) + eps), m_e the beta1 average of the e_k alone, and the
    task and energy parts add up to the step Adam then applies (momentum included: the energy parts
    of earlier updates are in it, which step_diagnostics' single-update split leaves in the task part)."""
    import sac_optim

    torch.manual_seed(0)
    n = 9
    p = torch.nn.Parameter(torch.randn(n, dtype=torch.float64))
    opt = torch.optim.Adam([p], lr=1e-3)
    sac_optim.adam_init(opt)
    m_e = torch.zeros(n, dtype=torch.float64)
    for k in range(5):
        g_r, e = torch.randn(n, dtype=torch.float64), 3 * torch.randn(n, dtype=torch.float64)
        update = g_r + e
        m_e = 0.9 * m_e + 0.1 * e
        st = sac_optim.momentum_split(opt, [p], g_r, update, m_e, ref=2 * g_r)
        before = p.detach().clone()
        sac_optim.adam_apply(opt, [p], [update], torch.tensor(True))
        delta = p.detach() - before
        v = opt.state[p]["exp_avg_sq"]
        t = k + 1
        d_e = -1e-3 * (m_e / (1 - 0.9 ** t)) / ((v / (1 - 0.999 ** t)).sqrt() + 1e-8)
        torch.testing.assert_close(st["mom_dLR_energy"].double(), g_r @ d_e, rtol=1e-5, atol=1e-12)
        torch.testing.assert_close(st["mom_dLR_task"].double() + st["mom_dLR_energy"].double(), g_r @ delta,
                                   rtol=1e-5, atol=1e-12)
        torch.testing.assert_close(st["mom_dLRref_energy"].double(), 2 * g_r @ d_e, rtol=1e-5, atol=1e-12)
        assert float(st["mom_energy_share"]) == pytest.approx(float(d_e.norm() / delta.norm()), rel=1e-5)
    # the single-update split sees only this update's (1 - beta1) share of the energy momentum
    one = sac_optim.step_diagnostics(opt, [p], g_r, g_r, update, {"entropy": g_r, "energy_critic": g_r})
    full = sac_optim.momentum_split(opt, [p], g_r, update, 0.9 * m_e + 0.1 * e)
    assert abs(float(one["step_dLR_energy"])) < abs(float(full["mom_dLR_energy"]))
