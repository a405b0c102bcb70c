"""run_harness.py: the one resume rule, DONE, atomic saves, RNG state, skipped non-finite steps,
progress output; and the PPO script's use of it (stale DONE, injected NaN, ONNX export)."""

from __future__ import annotations

import dataclasses
import os
import sys
from typing import Literal, Optional

import numpy as np
import pytest
import torch

import run_harness as H

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@dataclasses.dataclass
class Toy:
    seed: int = 1
    lr: float = 1e-3
    arch: Literal["simba", "mlp"] = "simba"
    total_timesteps: int = 2_000_000
    eval_every: int = 100
    run_dir: Optional[str] = None
    resume: Optional[str] = None


def toy_run(tmp_path, step=600, total=1000, done=False, **stored):
    d = tmp_path / "run"
    (d / "checkpoints").mkdir(parents=True)
    args = {**dataclasses.asdict(Toy(total_timesteps=total, seed=7, lr=0.5)), "run_dir": str(d), **stored}
    torch.save({"script": "toy", "resumable": True, "args": args, "global_step": step}, d / "checkpoints" / "last.pt")
    if done:
        H.mark_done(str(d), step)
    return d


def test_resume_keeps_the_stored_budget_and_arguments(tmp_path):
    d = toy_run(tmp_path)
    for args in (Toy(resume=str(d)), H.parse_cli(Toy, ["--resume", str(d)])):  # in code and on the command line
        new, ckpt = H.resume_args(args, "toy")
        assert new.total_timesteps == 1000 and new.seed == 7 and new.lr == 0.5 and ckpt["global_step"] == 600
        assert new.run_dir == str(d) and new.resume == str(d)


def test_resume_extends_the_budget_only_when_given(tmp_path):
    d = toy_run(tmp_path)
    assert H.resume_args(Toy(resume=str(d), total_timesteps=5000), "toy")[0].total_timesteps == 5000
    # given on the command line even where it equals the class default
    new, _ = H.resume_args(H.parse_cli(Toy, ["--resume", str(d), "--total-timesteps", "2000000"]), "toy")
    assert new.total_timesteps == 2_000_000
    new, _ = H.resume_args(H.parse_cli(Toy, ["--resume", str(d), "--eval-every", "5"]), "toy")
    assert (new.eval_every, new.total_timesteps) == (5, 1000)


def test_resume_refuses_to_change_a_stored_flag_in_one_line(tmp_path):
    d = toy_run(tmp_path)
    for args in (Toy(resume=str(d), lr=0.1), H.parse_cli(Toy, ["--resume", str(d), "--lr", "0.1"])):
        with pytest.raises(SystemExit) as e:
            H.resume_args(args, "toy")
        msg = str(e.value.code)
        assert msg.startswith("error: --lr cannot change on --resume") and "--total-timesteps" in msg and "\n" not in msg
    # the same value as stored is not a change
    assert H.resume_args(H.parse_cli(Toy, ["--resume", str(d), "--lr", "0.5"]), "toy")[0].lr == 0.5


def test_resume_drops_done_only_when_the_budget_grows(tmp_path):
    d = toy_run(tmp_path, step=1000, total=1000, done=True)
    H.resume_args(Toy(resume=str(d)), "toy")
    assert (d / "DONE").exists()
    H.resume_args(Toy(resume=str(d), total_timesteps=3000), "toy")
    assert not (d / "DONE").exists()


def test_resume_of_a_foreign_or_partial_checkpoint_is_one_line(tmp_path):
    d = toy_run(tmp_path)
    for script in ("other",):
        with pytest.raises(SystemExit, match="is not a full other checkpoint"):
            H.resume_args(Toy(resume=str(d)), script)
    with pytest.raises(SystemExit, match="no checkpoint at"):
        H.parse_cli(Toy, ["--resume", str(tmp_path / "nope")])


def _scalars(run_dir, tag="x"):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
    acc = EventAccumulator(str(run_dir))
    acc.Reload()
    return [(e.step, e.value) for e in acc.Scalars(tag)]


def test_a_fresh_run_in_a_dir_with_a_dead_runs_events_reads_as_the_new_run_only(tmp_path):
    # a run killed before its first checkpoint leaves events and no last.pt; sweep.sh starts it
    # again in the same dir, and readers must see the new run's curve only
    from torch.utils.tensorboard import SummaryWriter
    d = tmp_path / "run"
    dead = SummaryWriter(str(d))
    for step in range(0, 500, 100):
        dead.add_scalar("x", -1.0, step)
    dead.close()
    w = H.open_run(Toy(run_dir=str(d)), "unused", start_step=0, resumed=False)
    for step in range(0, 300, 100):
        w.add_scalar("x", float(step), step)
    w.close()
    assert _scalars(d) == [(0, 0.0), (100, 100.0), (200, 200.0)]
    # and a resume from a checkpoint at step 100 keeps 0..100 and drops the 200 logged after it
    w = H.open_run(Toy(run_dir=str(d)), "unused", start_step=100, resumed=True)
    w.add_scalar("x", 7.0, 200)
    w.close()
    assert _scalars(d) == [(0, 0.0), (100, 100.0), (200, 7.0)]


def test_cli_choices_are_listed_in_one_line():
    with pytest.raises(SystemExit) as e:
        H.parse_cli(Toy, ["--arch", "transformer"])
    assert str(e.value.code).startswith("error: unknown --arch 'transformer'; valid choices: simba, mlp")
    with pytest.raises(SystemExit) as e:
        H.parse_cli(Toy, ["--seed", "x"])
    assert "Error parsing --seed" in str(e.value.code) and "\n" not in str(e.value.code)


def test_rng_state_round_trip():
    g = np.random.default_rng(3)
    st = H.rng_state(None, g=g)
    a = (np.random.rand(), torch.rand(2), g.random())
    H.set_rng_state(st, None, g=g)
    b = (np.random.rand(), torch.rand(2), g.random())
    assert a[0] == b[0] and torch.equal(a[1], b[1]) and a[2] == b[2]


def test_save_atomic_leaves_no_partial_file(tmp_path, monkeypatch):
    path = str(tmp_path / "c" / "last.pt")
    H.save_atomic({"x": 1}, path)

    def dying(obj, f, *a, **k):
        open(f, "wb").write(b"partial")
        raise KeyboardInterrupt

    monkeypatch.setattr(torch, "save", dying)
    with pytest.raises(KeyboardInterrupt):
        H.save_atomic({"x": 2}, path)
    monkeypatch.undo()
    assert torch.load(path)["x"] == 1 and os.listdir(tmp_path / "c") == ["last.pt"]


def test_step_if_finite_skips_a_nan_gradient_and_keeps_weights_and_adam_state():
    p = torch.nn.Parameter(torch.ones(3))
    opt = torch.optim.Adam([p], lr=0.1)
    p.grad = torch.tensor([1.0, 2.0, 3.0])
    assert H.step_if_finite(opt)
    before, state = p.detach().clone(), {k: v.clone() for k, v in opt.state[p].items()}
    p.grad = torch.tensor([1.0, float("nan"), 3.0])
    assert not H.step_if_finite(opt)
    assert torch.equal(p.detach(), before) and p.grad is None
    assert all(torch.equal(opt.state[p][k], v) for k, v in state.items())
    p.grad = torch.ones(3)  # finite gradient, non-finite loss: skipped too
    assert not H.step_if_finite(opt, loss=torch.tensor(float("inf"))) and torch.equal(p.detach(), before)


def test_progress_prints_one_line_per_interval_when_not_a_terminal(capsys):
    pr = H.Progress(total=100, start=0, print_every=40, interactive=False, estimate_after=0.0, hint=" (hint)")
    pr.mark()
    for s in range(1, 101):
        pr.update(s, **({"return": 1.5, "energy": 0.25} if s > 50 else {}))
    pr.close()
    out = capsys.readouterr().out.splitlines()
    assert [ln.split()[0] for ln in out if ln.startswith("step=")] == ["step=40", "step=80"]
    assert "step=80 return=1.50 energy/step=0.250" in out[-1] or any("step=80 return=1.50" in ln for ln in out)
    assert sum(ln.startswith("estimate: ") and ln.endswith("(hint)") for ln in out) == 1


# ------------------------------------------------------------------------------ the PPO script on it
import ppo_pegrad_go2 as P  # noqa: E402

TINY = ["--num-envs", "4", "--num-steps", "16", "--num-minibatches", "2", "--update-epochs", "2",
        "--actor-hidden", "32", "32", "--critic-hidden", "32", "--disc-hidden", "32", "16",
        "--disc-batch-size", "32", "--no-cuda", "--env-threads", "1", "--num-threads", "1", "--eval-every", "0"]


def test_ppo_resume_with_a_larger_budget_drops_done_until_it_finishes(tmp_path, monkeypatch):
    d = str(tmp_path / "r")
    P.main(P.parse_args(TINY + ["--total-timesteps", "64", "--run-dir", d]))
    assert os.path.isfile(os.path.join(d, "DONE"))

    def crash(*a, **k):
        raise RuntimeError("preempted")

    monkeypatch.setattr(P, "log_iteration", crash)  # dies inside the extended session
    with pytest.raises(RuntimeError, match="preempted"):
        P.main(P.parse_args(["--resume", d, "--total-timesteps", "128"]))
    assert not os.path.exists(os.path.join(d, "DONE"))  # a sweep must not skip it as finished
    monkeypatch.undo()
    P.main(P.parse_args(["--resume", d]))  # no checkpoint of the 128-step session: its stored budget is 64
    assert torch.load(os.path.join(d, "checkpoints", "last.pt"), weights_only=False)["global_step"] == 64
    P.main(P.parse_args(["--resume", d, "--total-timesteps", "128"]))
    assert open(os.path.join(d, "DONE")).read().strip() == "128"


def test_ppo_resume_refuses_a_changed_hyperparameter(tmp_path):
    d = str(tmp_path / "r")
    P.main(P.parse_args(TINY + ["--total-timesteps", "64", "--run-dir", d]))
    with pytest.raises(SystemExit, match="--learning-rate cannot change on --resume"):
        P.main(P.parse_args(["--resume", d, "--learning-rate", "0.5"]))


def test_ppo_injected_nan_skips_the_update_and_the_run_goes_on(tmp_path, monkeypatch):
    """A NaN policy mean in one minibatch: that actor step is skipped, the weights stay finite."""
    from tests.test_ppo_go2 import scalars

    calls = {"n": 0}
    dist = P.Actor.dist

    def poisoned(self, obs):
        calls["n"] += 1
        d = dist(self, obs)
        if calls["n"] == 17:  # the first minibatch of the first update (16 rollout steps before it)
            return torch.distributions.Normal(d.loc * float("nan"), d.scale, validate_args=False)
        return d

    monkeypatch.setattr(P.Actor, "dist", poisoned)
    d = str(tmp_path / "nan")
    P.main(P.parse_args(TINY + ["--total-timesteps", "128", "--run-dir", d, "--method", "pegrad"]))
    ck = torch.load(os.path.join(d, "checkpoints", "last.pt"), weights_only=False)
    assert all(torch.isfinite(v).all() for v in ck["actor"].values())
    assert ck["totals"]["skipped_updates"] >= 1
    s = scalars(d)
    assert s[("losses/skipped_updates", 64)] >= 1 and ("charts/physics_resets", 64) in s


def test_onnx_export_gives_the_torchscript_actions(tmp_path):
    import onnxruntime as ort

    import export_policy as E
    d = str(tmp_path / "exp")
    P.main(P.parse_args(TINY + ["--total-timesteps", "64", "--run-dir", d]))
    assert E.main([d]) == 0
    ex = os.path.join(d, "export")
    ts = torch.jit.load(os.path.join(ex, "policy.pt"))
    sess = ort.InferenceSession(os.path.join(ex, "policy.onnx"))
    obs = np.random.default_rng(1).normal(size=(32, 48)).astype(np.float32) * 3
    with torch.no_grad():
        a_ts = ts(torch.as_tensor(obs)).numpy()
    a_onnx = sess.run(["action"], {"obs": obs})[0]
    assert a_onnx.shape == (32, 12)
    np.testing.assert_allclose(a_onnx, a_ts, rtol=1e-5, atol=1e-6)
    import json
    from envs import go2
    meta = json.load(open(os.path.join(ex, "policy.json")))
    assert [row["name"] for row in meta["obs_layout"]] == [n for n, _, _ in go2.OBS_LAYOUT]
    assert meta["files"] == {"torchscript": "policy.pt", "onnx": "policy.onnx"}


def test_checkpoints_written_before_the_harness_still_resume(tmp_path):
    """A sweep started with the old scripts resumes with the new ones: old RNG key names, a bare
    Go2VecEnv state, no fault counters (the checkpoint is rewritten here in the old layout)."""
    d = str(tmp_path / "old")
    P.main(P.parse_args(TINY + ["--total-timesteps", "64", "--run-dir", d]))
    path = os.path.join(d, "checkpoints", "last.pt")
    ck = torch.load(path, weights_only=False)
    rng = ck.pop("rng")
    ck.update(py_rng=rng["py"], np_rng=rng["np"], torch_rng=rng["torch"], cuda_rng=None,
              demo_rng=rng["generators"]["demo"], shuffle_rng=rng["generators"]["shuffle"],
              env_state=ck["env_state"]["env"])
    for k in ("resumable", "totals"):
        ck.pop(k)
    torch.save(ck, path)
    P.main(P.parse_args(["--resume", d, "--total-timesteps", "128"]))
    assert open(os.path.join(d, "DONE")).read().strip() == "128"
