"""The SAC family end to end: gradients, the level-set property, runs, checkpoints, resume, CLI errors."""

import dataclasses
import os
import subprocess
import sys

import numpy as np
import pytest
import torch
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

import envs
import sac_lambda
import sac_pcgrad
import sac_pegrad

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SCRIPTS = {"sac_pegrad": sac_pegrad, "sac_pcgrad": sac_pcgrad, "sac_lambda": sac_lambda}

# tiny settings: gradient steps do happen (learning_starts < total_timesteps)
TINY = dict(env="cartpole-balance", arch="mlp", hidden_dim=32, batch_size=32, total_timesteps=1200,
            learning_starts=1000, eval_every=0, eval_episodes=1, log_every=50, print_every=10_000,
            checkpoint_every=0, cuda=False)


def scalars(run_dir):
    ea = EventAccumulator(str(run_dir), size_guidance={"scalars": 0})
    ea.Reload()
    return {t: [(e.step, e.value) for e in ea.Scalars(t)] for t in ea.Tags()["scalars"]}


def real_minibatch(n=128, seed=0):
    env = envs.make_env("cheetah-run", seed=seed)
    obs, _ = env.reset()
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        out.append(obs)
        obs, *_ = env.step(rng.uniform(-1, 1, 6).astype(np.float32))
    x = np.array(out)
    return torch.as_tensor((x - x.mean(0)) / (x.std(0) + 1e-8), dtype=torch.float64)


def agent(module, arch="simba", obs_dim=17, act_dim=6, seed=0):
    torch.manual_seed(seed)
    args = module.Args(arch=arch, hidden_dim=32)
    return module.Actor(obs_dim, act_dim, args).double(), module.Critics(obs_dim, act_dim, args).double()


@pytest.mark.parametrize("module", [sac_pegrad, sac_pcgrad])
@pytest.mark.parametrize("arch", ["simba", "mlp"])
def test_one_pass_gradients_equal_direct_autograd(module, arch):
    actor, qf = agent(module, arch)
    x, params = real_minibatch(), list(actor.parameters())
    alpha, scale = 0.2, 3.7
    torch.manual_seed(1)
    g_r, g_e, loss_r, loss_e, _ = module.actor_gradients(actor, qf, x, alpha, scale, params)
    torch.manual_seed(1)  # same sampled action
    a, logp = actor.sample(x)
    q = qf(x, a)
    l_r = (alpha * logp - torch.min(q[0], q[1])).mean()
    l_e = (alpha * logp + scale * torch.max(q[2], q[3])).mean()
    d_r = torch.cat([g.reshape(-1) for g in torch.autograd.grad(l_r, params, retain_graph=True)])
    d_e = torch.cat([g.reshape(-1) for g in torch.autograd.grad(l_e, params)])
    torch.testing.assert_close(g_r, d_r, rtol=1e-10, atol=1e-12)
    torch.testing.assert_close(g_e, d_e, rtol=1e-10, atol=1e-12)
    assert float(loss_r) == pytest.approx(float(l_r)) and float(loss_e) == pytest.approx(float(l_e))
    assert float(d_r @ d_e) != 0.0  # a real pair of gradients, not degenerate


def test_lambda_gradient_is_the_scalarised_loss():
    actor, qf = agent(sac_lambda)
    x, params = real_minibatch(), list(actor.parameters())
    torch.manual_seed(2)
    g, *_ = sac_lambda.actor_gradient(actor, qf, x, 0.2, 3.7, 0.1, params)
    torch.manual_seed(2)
    g_r, g_e, *_ = sac_pegrad.actor_gradients(actor, qf, x, 0.2, 3.7, params)
    # L = L_R + lam * (L_E - alpha log pi)  =>  g = g_R + lam * (g_E - g_ent); check along g_R's complement
    torch.manual_seed(2)
    a, logp = actor.sample(x)
    g_ent = torch.cat([t.reshape(-1) for t in torch.autograd.grad((0.2 * logp).mean(), params)])
    torch.testing.assert_close(g, g_r + 0.1 * (g_e - g_ent), rtol=1e-9, atol=1e-12)


def test_pegrad_update_moves_along_the_task_level_set():
    """A small SGD step along g_R + g_E_perp changes L_R by the same first-order amount as g_R
    alone; the naive sum g_R + g_E does not."""
    actor, qf = agent(sac_pegrad)
    x, params = real_minibatch(256), list(actor.parameters())
    alpha, scale = 0.2, 5.0

    def loss_r_at(theta):
        torch.nn.utils.vector_to_parameters(theta, params)
        torch.manual_seed(7)
        a, logp = actor.sample(x)
        q = qf(x, a)
        return float((alpha * logp - torch.min(q[0], q[1])).mean())

    theta0 = torch.nn.utils.parameters_to_vector(params).detach().clone()
    torch.manual_seed(7)
    g_r, g_e, *_ = sac_pegrad.actor_gradients(actor, qf, x, alpha, scale, params)
    update, stats = sac_pegrad.pegrad_project(g_r, g_e)
    assert abs(float(stats["cos"])) > 0.05  # the two objectives interact on this batch
    eta = 1e-4 / float(g_r.norm())
    base = loss_r_at(theta0)
    d_task = loss_r_at(theta0 - eta * g_r) - base
    d_pegrad = loss_r_at(theta0 - eta * update) - base
    d_naive = loss_r_at(theta0 - eta * (g_r + g_e)) - base
    first_order = -eta * float(g_r @ g_r)
    assert d_task == pytest.approx(first_order, rel=0.05)
    assert d_pegrad == pytest.approx(d_task, rel=0.05)
    assert abs(d_naive - d_task) > 0.2 * abs(d_task)


@pytest.fixture(scope="module")
def tiny_runs(tmp_path_factory):
    runs = {}
    for name, module in SCRIPTS.items():
        run_dir = tmp_path_factory.mktemp(name)
        extra = {"lam": 0.1} if name == "sac_lambda" else {}
        module.main(module.Args(**TINY, **extra, run_dir=str(run_dir)))
        runs[name] = run_dir
    return runs


@pytest.mark.parametrize("name", sorted(SCRIPTS))
def test_script_end_to_end(tiny_runs, name):
    run_dir, module = tiny_runs[name], SCRIPTS[name]
    s = scalars(run_dir)
    for tag in ("charts/episodic_return", "charts/episodic_length", "charts/episodic_energy",
                "charts/episodic_energy_per_step", "charts/SPS", "eval/return", "eval/energy",
                "eval/energy_per_step", "losses/qf1_loss", "losses/qf2_loss", "losses/qfe1_loss",
                "losses/qfe2_loss", "losses/actor_loss", "losses/alpha", "losses/entropy"):
        assert tag in s, tag
    # gradient steps happened: losses logged after learning_starts, finite
    steps = [st for st, _ in s["losses/qf1_loss"]]
    assert min(steps) >= TINY["learning_starts"] and len(steps) >= 3
    assert all(np.isfinite(v) for _, v in s["losses/qf1_loss"] + s["losses/actor_loss"])
    # the critics learn: 200 updates cut both TD errors several-fold from the first logged value
    for tag in ("losses/qf1_loss", "losses/qfe1_loss"):
        first, last = s[tag][0][1], s[tag][-1][1]
        assert last < 0.3 * first, (tag, first, last)
    diag = {"sac_pegrad": ["pegrad/cos_gr_ge", "pegrad/norm_gr", "pegrad/norm_ge", "pegrad/norm_ge_perp",
                           "pegrad/rescale_frac"],
            "sac_pcgrad": ["pcgrad/conflict_frac", "pcgrad/cos_gr_ge"], "sac_lambda": []}[name]
    for tag in diag:
        assert tag in s, tag
    # the entropy estimate -E[log pi] of a tanh-squashed policy on [-1, 1] (act_dim 1): at most ln 2,
    # the uniform's (+log pi logged instead would exceed it here), and it moves as alpha is tuned
    ent = [v for _, v in s["losses/entropy"]]
    assert all(np.isfinite(ent)) and max(ent) < np.log(2) + 0.05 and len(set(ent)) > 1, ent
    for tag in ("pegrad/rescale_frac", "pcgrad/conflict_frac"):
        if tag in s:
            assert all(0.0 <= v <= 1.0 for _, v in s[tag])
    assert os.path.exists(run_dir / "DONE")
    # the checkpoint reloads and reproduces the final evaluation exactly
    ckpt = torch.load(run_dir / "checkpoints" / "last.pt", weights_only=False)
    assert ckpt["script"] == name and ckpt["global_step"] == TINY["total_timesteps"]
    policy = module.load_policy(ckpt)
    args = module.Args(**{k: v for k, v in ckpt["args"].items() if k in {f.name for f in dataclasses.fields(module.Args)}})
    env = envs.make_env(ckpt["env_id"], seed=0, energy=args.energy, **ckpt["env_options"])
    obs, _ = env.reset(seed=args.seed + 100_000)
    ret = 0.0
    while True:
        a = policy(obs[None])[0]
        assert a.shape == (1,) and -1 <= a[0] <= 1
        obs, r, term, trunc, _ = env.step(a)
        ret += r
        if term or trunc:
            break
    assert ret == pytest.approx(s["eval/return"][-1][1], rel=1e-5)
    best = torch.load(run_dir / "checkpoints" / "best.pt", weights_only=False)
    assert best["best_eval"] == pytest.approx(s["eval/return"][-1][1], rel=1e-6)


def test_same_seed_same_losses(tiny_runs, tmp_path):
    sac_pegrad.main(sac_pegrad.Args(**TINY, run_dir=str(tmp_path)))
    a, b = scalars(tiny_runs["sac_pegrad"]), scalars(tmp_path)
    for tag in a:
        if tag.startswith(("losses/", "pegrad/", "eval/")):
            assert a[tag] == b[tag], tag


@pytest.mark.parametrize("task_ref", ["minibatch", "ema"])  # ema: its running average is in the checkpoint
def test_resume_continues_exactly(tmp_path, task_ref):
    full, part = tmp_path / "full", tmp_path / "part"
    cfg = {**TINY, "total_timesteps": 1300, "learning_starts": 1000, "log_every": 20, "task_ref": task_ref}
    sac_pegrad.main(sac_pegrad.Args(**{**cfg, "checkpoint_every": 1100}, run_dir=str(full)))
    sac_pegrad.main(sac_pegrad.Args(**{**cfg, "total_timesteps": 1100}, run_dir=str(part)))
    assert (part / "DONE").exists()
    sac_pegrad.main(sac_pegrad.Args(resume=str(part), total_timesteps=1300))
    assert (part / "DONE").read_text().strip() == "1300"
    # the first session's evaluation at the checkpoint step survives the resume
    assert [st for st, _ in scalars(part)["eval/return"]] == [1100, 1300]
    a, b = scalars(full), scalars(part)
    tags = ("losses/qf1_loss", "losses/qfe1_loss", "losses/actor_loss", "pegrad/cos_gr_ge")
    for tag in tags + (("pegrad/norm_ref",) if task_ref == "ema" else ()):
        after_a = [(st, v) for st, v in a[tag] if st > 1100]
        after_b = [(st, v) for st, v in b[tag] if st > 1100]
        assert after_a and after_a == after_b, tag


@pytest.mark.parametrize("cap", ["ref", "task"])
def test_energy_cap_reaches_the_update(tmp_path, cap):
    """--task-ref ema: with --energy-cap ref the logged energy step never exceeds ||ref||; with
    task it is bounded by ||g_R|| instead, and exceeds ||ref|| where ||ref|| < ||g_R||."""
    cfg = {**TINY, "total_timesteps": 1100, "learning_starts": 1000, "log_every": 2, "task_ref": "ema", "energy_cap": cap}
    sac_pegrad.main(sac_pegrad.Args(**cfg, run_dir=str(tmp_path)))
    s = scalars(tmp_path)
    perp, ref, gr = (np.array([v for _, v in s[f"pegrad/{k}"]]) for k in ("norm_ge_perp", "norm_ref", "norm_gr"))
    assert len(perp) >= 20
    if cap == "ref":
        assert (perp <= ref * (1 + 1e-5)).all()
    else:
        assert (perp <= gr * (1 + 1e-5)).all() and (perp > ref * 1.01).mean() > 0.5


def test_interrupted_checkpoint_write_keeps_previous(tmp_path, monkeypatch):
    import run_harness  # every script saves through it

    path = str(tmp_path / "checkpoints" / "last.pt")
    run_harness.save_atomic({"global_step": 1}, path)

    def dying_save(obj, f, *a, **k):
        with open(f, "wb") as fh:
            fh.write(b"partial")
        raise KeyboardInterrupt  # killed mid-write

    monkeypatch.setattr(run_harness.torch, "save", dying_save)
    with pytest.raises(KeyboardInterrupt):
        run_harness.save_atomic({"global_step": 2}, path)
    monkeypatch.undo()
    assert torch.load(path, weights_only=False)["global_step"] == 1


def test_h1_stand_smoke(tmp_path):
    sac_pegrad.main(sac_pegrad.Args(env="h1-stand", arch="mlp", hidden_dim=32, batch_size=32, total_timesteps=300,
                                    learning_starts=200, eval_every=0, eval_episodes=1, log_every=20,
                                    cuda=False, run_dir=str(tmp_path)))
    s = scalars(tmp_path)
    assert [st for st, _ in s["losses/qf1_loss"]][0] >= 200
    assert "charts/episodic_return" in s and "pegrad/cos_gr_ge" in s


def run_cli(*argv):
    return subprocess.run([sys.executable, *argv], cwd=ROOT, capture_output=True, text=True, timeout=120)


@pytest.mark.parametrize("argv,msg", [
    (["sac_pegrad.py", "--env", "dgo-run"], "unknown env id 'dgo-run'"),
    (["sac_lambda.py", "--lam", "-0.1"], "--lam must be a finite number >= 0"),
    (["sac_pcgrad.py", "--arch", "transformer"], "unknown --arch 'transformer'; valid choices: simba, mlp"),
    (["sac_pegrad.py", "--resume", "tests/conftest.py"], "cannot read checkpoint"),
    (["sac_lambda.py", "--total-timesteps", "many"], "Error parsing --total-timesteps"),
    (["sac_pegrad.py", "--step-basis", "ref+task"], "--step-basis ref+task needs --projection step"),
    (["sac_pegrad.py", "--energy-guard", "1.5"], "need --energy-guard in [0, 1)"),
    (["sac_pegrad.py", "--guard-plateau", "20"], "--guard-plateau needs the return guard on"),
    (["sac_pegrad.py", "--energy-guard", "0.05", "--guard-plateau", "-1"], "--guard-plateau must be >= 0"),
    (["sac_pegrad.py", "--energy-guard", "0.05", "--guard-soft"], "--guard-soft needs --guard-plateau"),
    (["sac_pegrad.py", "--projection", "momentum", "--second-moment", "update"], "--projection momentum needs --second-moment task"),
])
def test_bad_cli_input_is_one_line(argv, msg):
    p = run_cli(*argv)
    assert p.returncode != 0
    err = p.stderr.strip().splitlines()
    err = [line for line in err if "WARNING" not in line and "GLFW" not in line and "warnings.warn" not in line]
    assert len(err) == 1 and err[0].startswith("error: ") and msg in err[0], p.stderr


def test_resume_without_total_timesteps_keeps_the_stored_budget(tmp_path):
    """A preempted 1300-step run resumed with a bare --resume stops at 1300, not at the
    2,000,000-step default (a subprocess with a timeout: the old rule would run for days)."""
    part = tmp_path / "part"
    cfg = {**TINY, "total_timesteps": 1300, "checkpoint_every": 1100}
    sac_pegrad.main(sac_pegrad.Args(**{**cfg, "total_timesteps": 1100}, run_dir=str(part)))
    ck = torch.load(part / "checkpoints" / "last.pt", weights_only=False)
    ck["args"]["total_timesteps"] = 1300  # as if preempted at 1100 on the way to 1300
    torch.save(ck, part / "checkpoints" / "last.pt")
    (part / "DONE").unlink()
    p = run_cli("sac_pegrad.py", "--resume", str(part))
    assert p.returncode == 0, p.stderr
    assert (part / "DONE").read_text().strip() == "1300"
    assert torch.load(part / "checkpoints" / "last.pt", weights_only=False)["global_step"] == 1300
    assert "resumed at step 1,100" in p.stdout


def test_checkpoint_written_before_the_harness_still_resumes(tmp_path):
    """Runs a sweep started with the old script resume with this one (old RNG keys, no
    'resumable' flag, no fault counters; the checkpoint is rewritten here in the old layout)."""
    import run_harness

    part = tmp_path / "part"  # the old script's behaviour: minibatch reference
    sac_pegrad.main(sac_pegrad.Args(**{**TINY, "total_timesteps": 1100, "task_ref": "minibatch"}, run_dir=str(part)))
    path = part / "checkpoints" / "last.pt"
    ck = torch.load(path, weights_only=False)
    rng = ck.pop("rng")
    ck.update(py_random=rng["py"], np_random=rng["np"], torch_rng=rng["torch"], cuda_rng=None,
              rng=rng["generators"]["warmup"])
    for k in ("resumable", "skipped_updates", "physics_resets"):
        ck.pop(k)
    for k in ("task_ref", "energy_grad", "energy_cap", "second_moment"):  # flags added later (FORMER_DEFAULTS)
        ck["args"].pop(k)
    torch.save(ck, path)
    sac_pegrad.main(sac_pegrad.Args(resume=str(part), total_timesteps=1200))
    assert (part / "DONE").read_text().strip() == "1200"
    # it continued with the old reference direction (no norm_ref logged), not today's default ema
    assert sac_pegrad.Args().task_ref == "ema" and "pegrad/norm_ref" not in scalars(part)
    args, _ = run_harness.resume_args(sac_pegrad.Args(resume=str(part)), "sac_pegrad")
    assert args.task_ref == "minibatch" and args.energy_grad == "sample" and args.energy_cap == "ref"
    assert args.second_moment == "update"


@pytest.mark.parametrize("plateau", [0, 1])
def test_energy_guard_run_keeps_its_state(tmp_path, plateau):
    """--energy-guard in a run: the gate is shut until --guard-episodes episodes have ended (the first
    ends at step 999, in the random warm-up) and open after (one episode: its mean is its best); with
    --guard-plateau 1 it stays shut, as no best of an episode earlier exists yet. The guard's window
    and bests ride in the checkpoint's run state, for a resume."""
    cfg = {**TINY, "log_every": 20, "energy_guard": 0.05, "guard_episodes": 1, "learning_starts": 900,
           "guard_plateau": plateau}
    sac_pegrad.main(sac_pegrad.Args(**cfg, run_dir=str(tmp_path)))
    s = scalars(tmp_path)
    gate = dict(s["pegrad/energy_gate"])
    after = {v for st, v in gate.items() if st > 1000}
    assert {v for st, v in gate.items() if st < 999} == {0.0} and after == {float(not plateau)}
    first = s["charts/episodic_return"][0][1]
    assert s["charts/guard_best_return"] == [(999, pytest.approx(first))]
    ckpt = torch.load(tmp_path / "checkpoints" / "last.pt", weights_only=False)
    want = {"returns": [pytest.approx(first)], "best": pytest.approx(first), "open": not plateau}
    assert ckpt["guard"] == (want | {"bests": [pytest.approx(first)]} if plateau else want)
