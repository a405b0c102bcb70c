"""Tests of the Go2 CPU recipe's plumbing (issue 38): the command curriculum (schedule functions,
the env's command sampling, the level in a run and across a resume), the reward-term and tracking
scalars, a tiny run with scripts/sweeps/go2_cpu.conf's settings, the per-evaluation policy
snapshots, scripts/evaluate.py on them and the exported policy acting in the simulator.
Tiny settings everywhere (2 shared CPU cores)."""

from __future__ import annotations

import json
import math
import os
import shlex
import subprocess
import sys

import numpy as np
import pytest
import torch

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
import ppo_pegrad_go2 as P  # noqa: E402
from envs.errors import EnvError  # noqa: E402
from envs.go2 import COMMAND_RANGES, Go2VecEnv, ZERO_COMMAND_PROB  # noqa: E402

torch.set_num_threads(1)
CONF = os.path.join(ROOT, "scripts", "sweeps", "go2_cpu.conf")
# tiny networks and batches; the protocols cut short so an evaluation takes a second
TINY = ["--num-envs", "4", "--num-steps", "16", "--num-minibatches", "2", "--update-epochs", "2",
        "--actor-hidden", "32", "32", "--critic-hidden", "32", "--disc-hidden", "32", "16",
        "--disc-batch-size", "32", "--no-cuda", "--env-threads", "1", "--num-threads", "1"]
SHORT_PROTOCOLS = ["--eval-episodes", "1", "--stand-burnin-s", "0.1", "--stand-seconds", "0.3",
                   "--walk-distance", "0.05", "--walk-startup-s", "0.1", "--walk-slowdown-s", "0.1"]
START = {"vx": (0.4, 0.6), "vy": (0.0, 0.0), "wz": (0.0, 0.0)}


def scalars(run_dir: str) -> dict:
    import glob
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


# ------------------------------------------------------------------------------ the schedule (pure)
def test_command_ranges_at_interpolates_every_bound():
    full = {k: tuple(v) for k, v in COMMAND_RANGES.items()}
    assert P.command_ranges_at(0.0, START, full) == START
    assert P.command_ranges_at(1.0, START, full) == full
    mid = P.command_ranges_at(0.5, START, full)
    assert mid["vx"] == pytest.approx(((0.4 - 1.0) / 2, (0.6 + 1.0) / 2))
    assert mid["vy"] == pytest.approx((-0.5, 0.5)) and mid["wz"] == pytest.approx((-0.5, 0.5))
    assert P.command_ranges_at(-3.0, START, full) == START and P.command_ranges_at(7.0, START, full) == full
    # monotone: every range at a higher level contains the one below
    prev = START
    for lv in np.linspace(0, 1, 11):
        cur = P.command_ranges_at(float(lv), START, full)
        for k in full:
            assert cur[k][0] <= prev[k][0] + 1e-12 and cur[k][1] >= prev[k][1] - 1e-12
        prev = cur


def test_next_cmd_level_widens_only_on_good_tracking():
    assert P.next_cmd_level(0.0, 0.85, 0.8, 0.05) == pytest.approx(0.05)
    assert P.next_cmd_level(0.3, 0.80, 0.8, 0.05) == 0.3          # not above the threshold
    assert P.next_cmd_level(0.3, 0.2, 0.8, 0.05) == 0.3
    assert P.next_cmd_level(0.98, 0.99, 0.8, 0.05) == 1.0         # capped at the full ranges
    assert P.next_cmd_level(0.4, float("nan"), 0.8, 0.05) == 0.4  # no moving command in the rollout
    assert P.curriculum_ranges(P.Args(), 0.0) == START           # the flags' defaults: near 0.5 m/s forward
    assert P.curriculum_ranges(P.Args(), 1.0) == {k: tuple(v) for k, v in COMMAND_RANGES.items()}


# ------------------------------------------------------------------------------ the env's command sampling
def test_env_samples_commands_from_the_set_ranges():
    v = Go2VecEnv(num_envs=400, seed=3, num_threads=1, domain_randomization=False, obs_noise=False)
    assert v.command_ranges == {k: tuple(r) for k, r in COMMAND_RANGES.items()}
    v.set_command_ranges(START)
    v.reset()
    c = v.commands.copy()
    zero = np.all(c == 0.0, axis=1)
    assert 0.1 < zero.mean() < 0.3  # ZERO_COMMAND_PROB of standing commands stay
    assert abs(zero.mean() - ZERO_COMMAND_PROB) < 0.08
    assert np.all((c[~zero, 0] >= 0.4) & (c[~zero, 0] <= 0.6)) and np.all(c[:, 1:] == 0.0)
    # widened: the full ranges come back at the next reset
    v.set_command_ranges({k: tuple(r) for k, r in COMMAND_RANGES.items()})
    v.reset()
    c = v.commands
    assert (np.abs(c[:, 1]) > 0.2).any() and (np.abs(c[:, 2]) > 0.2).any() and (c[:, 0] < 0).any()
    # a key left out keeps its range; bad ranges are one-line errors
    v.set_command_ranges({"vx": (0.5, 0.5)})
    assert v.command_ranges["vx"] == (0.5, 0.5) and v.command_ranges["wz"] == tuple(COMMAND_RANGES["wz"])
    for bad in ({"vx": (0.6, 0.4)}, {"vz": (0.0, 1.0)}, {"wz": (0.0, float("nan"))}):
        with pytest.raises(EnvError):
            v.set_command_ranges(bad)
    v.close()


def test_command_ranges_are_part_of_the_env_state():
    a = Go2VecEnv(num_envs=8, seed=0, num_threads=1)
    a.set_command_ranges(START)
    a.reset()
    st = a.get_state()
    b = Go2VecEnv(num_envs=8, seed=5, num_threads=1)
    b.set_state(st)
    assert b.command_ranges == START
    for _ in range(3):  # same commands drawn on the next resets
        a.reset(), b.reset()
        assert np.array_equal(a.commands, b.commands)
    old = dict(st)
    del old["command_ranges"]  # a state saved before the ranges could change: the full ranges
    b.set_state(old)
    assert b.command_ranges == {k: tuple(r) for k, r in COMMAND_RANGES.items()}


# ------------------------------------------------------------------------------ in a run
def test_curriculum_level_moves_in_a_run_and_resumes(tmp_path):
    a, b, c = (str(tmp_path / x) for x in "abc")
    cur = ["--cmd-curriculum", "--cmd-curriculum-step", "0.25", "--eval-every", "0", "--checkpoint-every", "64"]
    run(TINY + cur + ["--cmd-curriculum-threshold", "0", "--total-timesteps", "192", "--run-dir", a])  # always widens
    s = scalars(a)
    assert [s[("charts/cmd_level", k)] for k in (64, 128, 192)] == [0.25, 0.5, 0.75]
    for k in (64, 128, 192):
        assert 0.0 <= s[("charts/cmd_tracking", k)] <= 1.0
        for term in ("lin_vel_xy", "ang_vel_yaw", "feet_air_time", "orientation", "torque"):
            assert math.isfinite(s[(f"charts/reward_terms/{term}", k)])
    ck = torch.load(os.path.join(a, "checkpoints", "last.pt"), weights_only=False)
    assert ck["cmd_level"] == 0.75
    assert ck["env_state"]["env"]["command_ranges"] == P.curriculum_ranges(P.Args(), 0.75)
    # a never-met threshold keeps the start ranges
    run(TINY + cur + ["--cmd-curriculum-threshold", "1", "--total-timesteps", "64", "--run-dir", c])
    ck = torch.load(os.path.join(c, "checkpoints", "last.pt"), weights_only=False)
    assert ck["cmd_level"] == 0.0 and ck["env_state"]["env"]["command_ranges"] == START
    # interrupted at 128 and resumed: the same run
    run(TINY + cur + ["--cmd-curriculum-threshold", "0", "--total-timesteps", "128", "--run-dir", b])
    run(["--resume", b, "--total-timesteps", "192"])
    sb = scalars(b)
    timing = ("charts/SPS", "charts/rollout_seconds", "charts/update_seconds")
    keys = [k for k in s if k[1] == 192 and k[0] not in timing]
    assert ("charts/cmd_level", 192) in keys and len(keys) > 20
    for k in keys:
        assert s[k] == sb[k], (k, s[k], sb[k])


def test_no_curriculum_by_default_keeps_the_full_ranges(tmp_path):
    d = str(tmp_path / "d")
    run(TINY + ["--eval-every", "0", "--total-timesteps", "64", "--run-dir", d])
    ck = torch.load(os.path.join(d, "checkpoints", "last.pt"), weights_only=False)
    assert ck["cmd_level"] == 0.0
    assert ck["env_state"]["env"]["command_ranges"] == {k: tuple(r) for k, r in COMMAND_RANGES.items()}
    assert ("charts/cmd_level", 64) not in scalars(d)


def test_curriculum_flag_errors():
    for argv, needle in ((["--cmd-curriculum", "--cmd-start-vx", "0.6", "0.4"], "--cmd-start-vx"),
                         (["--cmd-curriculum", "--cmd-curriculum-step", "0"], "--cmd-curriculum-step"),
                         (["--cmd-curriculum", "--env-backend", "warp"], "C backend")):
        with pytest.raises(SystemExit) as e:
            P.parse_args(argv)
        assert needle in str(e.value.code) and "\n" not in str(e.value.code)


def test_joint_damping_reaches_the_training_model_and_the_evaluations():
    """--joint-damping sets the leg joints' passive damping of the training sim, is stored with the
    env options that the evaluations rebuild the model from, and changes the dynamics."""
    from envs.go2 import load_model, make_vec_env

    m = load_model(joint_damping=0.1)
    assert np.all(m.dof_damping[6:] == 0.1) and np.all(m.dof_damping[:6] == load_model().dof_damping[:6])
    assert np.all(load_model().dof_damping[6:] == 2.0)  # go2.xml as written
    with pytest.raises(EnvError, match="joint_damping"):
        load_model(joint_damping=-1.0)
    args = P.parse_args(["--joint-damping", "0.1"]).args
    assert P.env_options(args)["model_options"] == {"joint_damping": 0.1}
    assert "model_options" not in P.env_options(P.parse_args([]).args)
    swing = {}
    for d in (None, 0.1):  # the same action pulse: the less damped legs move faster
        env = make_vec_env(num_envs=1, seed=0, backend="loop", domain_randomization=False, obs_noise=False,
                           model_options=None if d is None else {"joint_damping": d})
        env.reset(seed=0)
        a = np.zeros((1, 12))
        a[0, 2::3] = 2.0  # the calves
        obs = env.step(a)[0]
        swing[d] = np.abs(obs[0, 24:36]).max()
    assert swing[0.1] > 1.2 * swing[None]
    with pytest.raises(SystemExit) as e:
        P.parse_args(["--joint-damping", "-1"])
    assert "--joint-damping" in str(e.value.code) and "\n" not in str(e.value.code)


def test_kp_reaches_the_training_model_the_evaluations_and_the_export():
    """--kp sets the PD servos' gain of the training sim (default: the task's 20), is stored with the
    env options that the evaluations rebuild the model from, changes the torque of the same action,
    and is what the env and the exported policy's spec report."""
    import export_policy
    from envs.go2 import KP, load_model, make_vec_env

    assert KP == 20.0 and P.parse_args([]).args.kp is None
    m = load_model(kp=80.0)
    assert np.all(m.actuator_gainprm[:, 0] == 80.0) and np.all(m.actuator_biasprm[:, 1] == -80.0)
    assert np.all(m.actuator_biasprm[:, 2] == -0.5)  # Kd stays
    assert np.all(load_model().actuator_gainprm[:, 0] == 20.0)
    with pytest.raises(EnvError, match="kp"):
        load_model(kp=0.0)
    args = P.parse_args(["--kp", "80", "--joint-damping", "0.1"]).args
    assert P.env_options(args)["model_options"] == {"joint_damping": 0.1, "kp": 80.0}
    tau = {}
    for kp in (None, 80.0):  # the same action, the same state: 4x the PD torque
        env = make_vec_env(num_envs=1, seed=0, backend="loop", domain_randomization=False, obs_noise=False,
                           model_options=None if kp is None else {"kp": kp})
        assert env.kp == (20.0 if kp is None else 80.0)
        env.reset(seed=0)
        a = np.zeros((1, 12))
        a[0, 2::3] = 0.4  # 0.1 rad on the calves
        tau[kp] = env.step(a)[4]["energy_abs_torque"][0]
    assert tau[80.0] > 1.5 * tau[None]
    assert export_policy.deployment_spec()["kp"] == 20.0
    assert export_policy.deployment_spec(P.env_options(args)["model_options"])["kp"] == 80.0
    with pytest.raises(SystemExit) as e:
        P.parse_args(["--kp", "-1"])
    assert "--kp" in str(e.value.code) and "\n" not in str(e.value.code)


# ------------------------------------------------------------------------------ the CPU recipe, end to end
def conf_extra() -> list[str]:
    """The ``extra =`` arguments of scripts/sweeps/go2_cpu.conf (what every run of the recipe gets)."""
    for line in open(CONF):
        if line.split("=", 1)[0].strip() == "extra":
            return shlex.split(line.split("=", 1)[1])
    raise AssertionError("go2_cpu.conf has no extra line")


def test_cpu_recipe_conf_lists_the_comparison():
    keys = {ln.split("=", 1)[0].strip(): ln.split("=", 1)[1].strip() for ln in open(CONF)
            if "=" in ln and not ln.lstrip().startswith("#")}
    assert keys["tasks"] == "go2-saw" and {m.strip() for m in keys["methods"].split(",")} == {"ppo-pegrad-tstep", "ppo-penalty"}
    assert keys["torque_penalties"] == "0.0002" and int(keys["total_timesteps"]) <= 15_000_000
    args = P.parse_args(conf_extra())  # the recipe parses, and is the CPU one
    args = getattr(args, "args", args)  # parse_args may box the Args (run_harness.Cli)
    assert args.cmd_curriculum and args.cmd_curriculum_step == 0.01 and args.num_threads == 1 and args.env_threads == 1
    assert args.num_envs * args.num_steps < P.Args().num_envs * P.Args().num_steps and args.kp == 80.0
    # the PEGrad form that walks: its variant line parses, with the recipe's flags after it (as sweep.sh runs it)
    variant = next(shlex.split(ln.split("=", 1)[1]) for ln in open(CONF) if ln.startswith("variant") and "ppo-pegrad-tstep" in ln)
    assert variant[:2] == ["ppo-pegrad-tstep", "ppo_pegrad_go2.py"]
    a = P.parse_args(variant[2:] + conf_extra())
    a = getattr(a, "args", a)
    assert (a.method, a.energy_terminal, a.projection, a.task_ref, a.step_basis) == ("pegrad", "bootstrap", "step", "ema", "ref+task")


def test_cpu_recipe_tiny_run_evaluates_exports_and_acts(tmp_path):
    d = str(tmp_path / "recipe")
    # the recipe's flags, then tiny sizes on top (later flags win)
    argv = conf_extra() + TINY + SHORT_PROTOCOLS + ["--method", "penalty", "--total-timesteps", "128",
                                                    "--eval-every", "64", "--checkpoint-every", "64", "--run-dir", d,
                                                    "--export"]
    run(argv)
    assert open(os.path.join(d, "DONE")).read().split()[0] == "128"
    snaps = sorted(f for f in os.listdir(os.path.join(d, "checkpoints")) if f.startswith("policy_"))
    assert snaps == ["policy_128.pt", "policy_64.pt"]
    snap = torch.load(os.path.join(d, "checkpoints", "policy_64.pt"), weights_only=False)
    assert snap["global_step"] == 64 and "walk/success" in snap["eval"] and "stand/torque" in snap["eval"]
    # scripts/evaluate.py runs the protocols on a policy snapshot (and renders them where OpenGL works)
    out, gif = str(tmp_path / "ev"), tmp_path / "gif" / "pol"
    gl = subprocess.run([sys.executable, "-c", "import sys; sys.path.insert(0, 'scripts'); import evaluate; "
                         "print(evaluate.pick_gl_backend())"], capture_output=True, text=True, cwd=ROOT, timeout=300)
    render = gl.returncode == 0
    p = subprocess.run([sys.executable, os.path.join(ROOT, "scripts", "evaluate.py"),
                        os.path.join(d, "checkpoints", "policy_64.pt"), "--episodes", "1", "--max-steps", "20",
                        "--n-boot", "50", "--out", out, "--quiet"] + (["--protocol-gif", str(gif), "--gif-size", "48x64"]
                                                                      if render else []),
                       capture_output=True, text=True, cwd=ROOT, timeout=600)
    assert p.returncode == 0, p.stderr
    res = json.load(open(out + ".json"))
    assert res["global_step"] == 64 and res["protocols"]["walk/success"] in (0.0, 1.0)
    assert "walking" in p.stdout and "standing" in p.stdout
    if render:
        from PIL import Image
        for name in ("stand", "walk"):
            im = Image.open(f"{gif}_{name}.gif")
            assert im.size == (64, 48) and im.n_frames == res["protocol_gifs"][name]["frames"] >= 2
    # the exported TorchScript policy acts in the simulator like the checkpoint's policy
    ts = torch.jit.load(os.path.join(d, "export", "policy.pt"))
    pol = P.load_policy(torch.load(os.path.join(d, "checkpoints", "last.pt"), weights_only=False))
    v = Go2VecEnv(num_envs=2, seed=0, num_threads=1, domain_randomization=False, obs_noise=False)
    obs, _ = v.reset()
    for _ in range(10):
        with torch.no_grad():
            act = ts(torch.as_tensor(obs)).numpy()
        np.testing.assert_allclose(act, pol(obs), rtol=1e-5, atol=1e-6)
        assert act.shape == (2, 12) and np.isfinite(act).all()
        obs, *_ = v.step(act)
    meta = json.load(open(os.path.join(d, "export", "policy.json")))
    assert meta["method"] == "penalty" and meta["global_step"] == 128
    # scripts/go2_progress.py: one row per evaluation, the logged numbers, compute hours accumulating
    sys.path.insert(0, os.path.join(ROOT, "scripts"))
    import go2_progress
    rows = go2_progress.progress_rows(__import__("pathlib").Path(d))
    s = scalars(d)
    assert [r["step"] for r in rows] == [64, 128]
    for r in rows:
        assert r["walk_success"] == s[("eval/walk/success", r["step"])]
        assert r["stand_torque"] == pytest.approx(s[("eval/stand/torque", r["step"])])
    assert 0 < rows[0]["train_h"] < rows[1]["train_h"]
    assert rows[1]["train_h"] * 3600 == pytest.approx(sum(s[(t, k)] for t in ("charts/rollout_seconds",
                                                                              "charts/update_seconds") for k in (64, 128)))
    assert go2_progress.main([str(tmp_path), "--csv", str(tmp_path / "p.csv")]) == 0
    assert len(open(tmp_path / "p.csv").read().splitlines()) == 3
