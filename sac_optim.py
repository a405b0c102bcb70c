"""The optimiser step of the SAC scripts' algorithms, and what PEGrad and PCGrad+ read from it.

One module because all three scripts take the same step: repeated in each it would be ~130
identical lines three times. What is here:

* :func:`adam_apply` -- Adam's step, taken only where the gradients are finite (branch-free, so
  it compiles whole and can be captured in a CUDA graph), with ``v_grads``: what Adam's second
  moment is estimated from (``sac_pegrad.py --second-moment task`` passes g_R alone; that is
  the default PEGrad);
* :func:`adam_precond` -- the diagonal metric of Adam's next step (``--projection adam``);
* :func:`adam_step`, :func:`step_diagnostics` -- the parameter change Adam would apply and its
  first-order effects on L_R and L_E (the ``pegrad/step_*`` diagnostics); :func:`momentum_split`,
  the same step split exactly into task and energy parts with Adam's momentum (``pegrad/mom_*``);
* :func:`adam_init`, :func:`adam_moments`, :func:`all_finite`, :func:`unflatten`, :func:`assign_flat_grad`.

``ppo_pegrad_go2.py`` uses :func:`momentum_split` and :func:`adam_moments` too, on its torch Adam (its ``step/*`` diagnostics).
"""

from __future__ import annotations

import torch


def adam_moments(opt: torch.optim.Adam, params):
    """Flat ``exp_avg``, ``exp_avg_sq`` and the step count of a single-group Adam (zeros before its first step)."""
    st = [opt.state.get(p, {}) for p in params]
    m = torch.cat([s["exp_avg"].reshape(-1) if s else torch.zeros_like(p).reshape(-1) for s, p in zip(st, params)])
    v = torch.cat([s["exp_avg_sq"].reshape(-1) if s else torch.zeros_like(p).reshape(-1) for s, p in zip(st, params)])
    step = st[0]["step"].to(torch.float64) if st[0] else torch.zeros((), dtype=torch.float64, device=m.device)
    return m, v, step  # float64 step: beta ** t in float32 would be off by ~1e-7, visible in 1 - beta2 ** t


def adam_step(opt: torch.optim.Adam, params, grad: torch.Tensor, v_grad: torch.Tensor | None = None) -> torch.Tensor:
    """The flat parameter change Adam's next ``step()`` would apply for ``grad`` (nothing is applied);
    ``v_grad``: the gradient whose square enters the second moment (default ``grad``; see :func:`adam_apply`)."""
    g = opt.param_groups[0]
    (beta1, beta2), eps, lr = g["betas"], g["eps"], g["lr"]
    m, v, step = adam_moments(opt, params)
    t = step + 1
    vg = grad if v_grad is None else v_grad
    m = beta1 * m + (1 - beta1) * grad
    v = beta2 * v + (1 - beta2) * vg * vg
    return -lr * (m / (1 - beta1 ** t)) / ((v / (1 - beta2 ** t)).sqrt() + eps)


def step_diagnostics(opt, params, g_r, g_e, update, parts: dict, v_grad: torch.Tensor | None = None,
                     eps: float = 1e-30) -> dict:
    """What the optimiser actually does with ``update``: first-order effects of its applied step.

    The energy part of the step is ``d_E = step(update) - step(g_R)`` from the same Adam state
    (momentum common to both cancels). ``dLR_energy = g_R . d_E`` and ``dLE_energy = g_E . d_E``
    are the first-order changes of L_R and L_E it causes; ``dLR_task = g_R . step(g_R)`` is the
    task step's own (negative) change of L_R, the scale to read them against, and ``dLE_task = g_E .
    step(g_R)`` the task step's change of L_E (with Adam's momentum, which carries earlier energy
    steps): ``dLE_task + dLE_energy`` is the whole update's first-order change of L_E. The shares:
    ``energy_raises_LE`` (``dLE_energy > 0``: the energy step does not descend L_E) and
    ``energy_moves_LR`` (``|dLR_energy| > 0.1 |dLR_task|``). Gradient parts (from
    ``actor_gradients(parts=...)``): ``norm_ge_entropy`` = ||alpha grad log pi||,
    ``norm_ge_critic`` = ||c grad Q_e||, ``cos_ge_parts`` their cosine. ``v_grad``: what the
    optimiser's second moment is updated with (``--second-moment task``: g_R; default ``update``).
    """
    d = lambda x, y: (x.double() @ y.double())  # noqa: E731
    d_task = adam_step(opt, params, g_r)
    d_e = adam_step(opt, params, update, v_grad) - d_task
    dlr_e, dle_e, dlr_t, dle_t = d(g_r, d_e), d(g_e, d_e), d(g_r, d_task), d(g_e, d_task)
    h, c = parts["entropy"], parts["energy_critic"]
    nh, nc = d(h, h).sqrt(), d(c, c).sqrt()
    out = {
        "step_dLR_task": dlr_t, "step_dLR_energy": dlr_e, "step_dLE_energy": dle_e, "step_dLE_task": dle_t,
        "step_cos_gr_denergy": dlr_e / (d(g_r, g_r).sqrt() * d(d_e, d_e).sqrt()).clamp_min(eps),
        "step_energy_raises_LE": (dle_e > 0).double(),
        "step_energy_moves_LR": (dlr_e.abs() > 0.1 * dlr_t.abs()).double(),
        "norm_ge_entropy": nh, "norm_ge_critic": nc, "cos_ge_parts": d(h, c) / (nh * nc).clamp_min(eps),
    }
    return {k: v.float() for k, v in out.items()}


def momentum_split(opt: torch.optim.Adam, params, g_r, update, m_energy_next, v_grad=None,
                   ref: torch.Tensor | None = None, eps: float = 1e-30) -> dict:
    """Adam's next step for ``update`` split exactly into its task and energy parts, momentum included.

    Adam's first moment is linear in the gradients it is handed, so ``m = m_task + m_energy`` with
    ``m_energy`` the same beta1 average of the energy parts ``update - g_R`` alone (``m_energy_next``:
    that average with this update's part folded in). The step ``-lr m_hat / (sqrt(v_hat) + eps)``
    then splits into ``delta_energy = -lr m_energy_hat / (sqrt(v_hat) + eps)`` -- what this and every
    earlier energy part still moves -- and ``delta_task = delta - delta_energy``. Unlike
    :func:`step_diagnostics`' ``step_dLR_energy`` (this update's energy part only, a ``1 - beta1``
    share of it), this is the whole energy part of the step. Returns ``mom_dLR_task = g_R .
    delta_task``, ``mom_dLR_energy = g_R . delta_energy``, the same against ``ref`` (g_R's running
    average, ``mom_dLRref_*``) when given, and ``mom_energy_share = ||delta_energy|| / ||delta||``.
    """
    g = opt.param_groups[0]
    (beta1, beta2), eps_adam, lr = g["betas"], g["eps"], g["lr"]
    m, v, step = adam_moments(opt, params)
    t = step + 1
    vg = update if v_grad is None else v_grad
    m = (beta1 * m + (1 - beta1) * update).double()
    v = (beta2 * v + (1 - beta2) * vg * vg).double()
    den = (v / (1 - beta2 ** t)).sqrt() + eps_adam
    delta = -lr * m / (1 - beta1 ** t) / den
    d_e = -lr * m_energy_next.double() / (1 - beta1 ** t) / den
    d_t, r = delta - d_e, g_r.double()
    out = {"mom_dLR_task": r @ d_t, "mom_dLR_energy": r @ d_e,
           "mom_energy_share": torch.linalg.vector_norm(d_e) / torch.linalg.vector_norm(delta).clamp_min(eps)}
    if ref is not None:
        q = ref.double()
        out.update(mom_dLRref_task=q @ d_t, mom_dLRref_energy=q @ d_e)
    return {k: x.float() for k, x in out.items()}


def adam_precond(opt: torch.optim.Adam, params, g_r: torch.Tensor) -> torch.Tensor:
    """Diagonal ``P = 1 / (sqrt(v_hat) + eps)`` of Adam's next step, with ``v`` as a step on g_R alone leaves it.

    Adam applies ``-lr m_hat / (sqrt(v_hat) + eps)``: the new gradient's own share of the step
    is ``-lr (1 - beta1) / (1 - beta1^t) * P g``. Taking ``v`` after g_R (not after the final
    update, which depends on P) leaves only the ``(1 - beta2)`` share of ``g_E_perp`` in ``v``
    out of the metric, a second-order effect once ``v`` has history.
    """
    g = opt.param_groups[0]
    beta2, eps = g["betas"][1], g["eps"]
    _, v, step = adam_moments(opt, params)
    v_hat = (beta2 * v + (1 - beta2) * g_r * g_r) / (1 - beta2 ** (step + 1))
    return 1.0 / (v_hat.sqrt() + eps)


def adam_init(opt: torch.optim.Adam) -> None:
    """Adam's state made up front (zeros, step 0, all on the parameters' device), as its first
    ``step()`` would make it: :func:`adam_apply` then only updates tensors in place (what a
    captured step needs), and a state loaded from a checkpoint (step on the CPU) moves over."""
    for g in opt.param_groups:
        for p in g["params"]:
            st = opt.state[p]
            if not st:
                st.update(step=torch.zeros((), device=p.device), exp_avg=torch.zeros_like(p),
                          exp_avg_sq=torch.zeros_like(p))
            else:
                st["step"] = st["step"].to(device=p.device, dtype=torch.float32)


def all_finite(tensors, loss=None) -> torch.Tensor:
    """0-d bool: every tensor (and ``loss``) finite. No host sync."""
    ok = torch.isfinite(torch.stack(torch._foreach_norm(list(tensors))).sum())
    return ok if loss is None else ok & torch.isfinite(loss).all()


@torch.no_grad()
def adam_apply(opt: torch.optim.Adam, params, grads, ok: torch.Tensor, v_grads=None) -> None:
    """``opt``'s Adam step (single group, no weight decay / amsgrad) for ``grads``, taken only
    where ``ok`` (0-d bool): otherwise weights, moments and step count stay bit for bit (what
    :func:`run_harness.step_if_finite` does, without its host sync: a NaN/inf loss or gradient
    skips the step). Branch-free foreach ops on the state :func:`adam_init` made, so it traces
    with ``torch.compile(fullgraph=True)`` and can be captured; the state is ``opt``'s own, so
    its ``state_dict`` and :func:`adam_step` see every step. The arithmetic is Adam's
    (``m = b1 m + (1 - b1) g``, ``v = b2 v + (1 - b2) g^2``, ``p -= lr m_hat / (sqrt(v_hat) +
    eps)``), rounded in a different order than ``torch.optim.Adam`` (last-bit differences).
    ``v_grads`` (default ``grads``): the gradients whose squares update ``v``, i.e. set the
    per-coordinate step size (sac_pegrad's ``--second-moment task`` passes g_R alone)."""
    g = opt.param_groups[0]
    (b1, b2), eps, lr = g["betas"], g["eps"], g["lr"]
    st = [opt.state[p] for p in params]
    m, v, steps = [s["exp_avg"] for s in st], [s["exp_avg_sq"] for s in st], [s["step"] for s in st]
    okf = ok.to(m[0].dtype)
    grads = [torch.where(ok, x, 0.0) for x in grads]  # zero where skipped: then (1 - b) g = 0 exactly
    v_grads = grads if v_grads is None else [torch.where(ok, x, 0.0) for x in v_grads]
    torch._foreach_add_(steps, okf)
    t = steps[0].to(torch.float64).clamp_min(1.0)  # bias corrections in float64, as Adam's Python floats
    torch._foreach_mul_(m, 1 - (1 - b1) * okf)  # b1 where stepping, 1 where skipped
    torch._foreach_add_(m, grads, alpha=1 - b1)
    torch._foreach_mul_(v, 1 - (1 - b2) * okf)
    torch._foreach_addcmul_(v, v_grads, v_grads, value=1 - b2)
    denom = torch._foreach_sqrt(v)
    torch._foreach_div_(denom, (1 - b2 ** t).sqrt().to(okf.dtype))
    torch._foreach_add_(denom, eps)
    # as Adam(capturable=True): p += m / (denom / -step_size); skipped: step_size 0, m / inf = 0
    torch._foreach_div_(denom, (-lr * okf / (1 - b1 ** t)).to(okf.dtype))
    torch._foreach_addcdiv_(params, m, denom)


def unflatten(params, flat: torch.Tensor) -> list:
    """Views of a flat vector shaped like ``params`` (no copy)."""
    out, i = [], 0
    for p in params:
        out.append(flat[i:i + p.numel()].view_as(p))
        i += p.numel()
    return out


def assign_flat_grad(params, flat: torch.Tensor) -> None:
    i = 0
    for p in params:
        n = p.numel()
        p.grad = flat[i:i + n].view_as(p)  # views into the fresh flat update, no copy
        i += n
