"""Experiment tooling: scripts/sweep.sh (local and Slurm), scripts/plot.py, scripts/evaluate.py, scripts/stats.py.

Tests that need the SAC training script (tiny real sweeps, a real checkpoint) skip while
sac_pegrad.py is not in the tree; the Slurm tests skip when scripts/ci/start_slurm.sh cannot
start a local Slurm (it says why). Everything else runs on a bare checkout.
"""

from __future__ import annotations

import csv
import json
import math
import os
import shlex
import shutil
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
SWEEP = REPO / "scripts" / "sweep.sh"
SWEEP_SLURM = REPO / "scripts" / "sweep_slurm.sh"
sys.path.insert(0, str(REPO / "scripts"))
from stats import bootstrap_ci  # noqa: E402

PY = sys.executable
ENV = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1", PYTHONDONTWRITEBYTECODE="1")
HAVE_SAC = (REPO / "sac_pegrad.py").is_file()
needs_sac = pytest.mark.skipif(not HAVE_SAC, reason="sac_pegrad.py is not in the tree yet (lead's issue-7 part)")
HAVE_PPO = (REPO / "ppo_pegrad_go2.py").is_file()
needs_ppo = pytest.mark.skipif(not HAVE_PPO, reason="ppo_pegrad_go2.py is not in the tree yet (issue 6)")
# the smallest ppo_pegrad_go2.py run: 2 PPO iterations of 4 envs x 16 steps
TINY_PPO = ["--num-envs", "4", "--num-steps", "16", "--num-minibatches", "2", "--update-epochs", "2",
            "--actor-hidden", "32", "32", "--critic-hidden", "32", "--disc-hidden", "32", "16",
            "--disc-batch-size", "32", "--no-cuda", "--env-threads", "1", "--num-threads", "1",
            "--total-timesteps", "128", "--eval-every", "0", "--checkpoint-every", "64"]
# the smallest sac_pegrad.py run that reaches gradient steps and writes its checkpoints
TINY_SAC = ["--arch", "mlp", "--hidden-dim", "32", "--batch-size", "32", "--buffer-size", "1000",
            "--total-timesteps", "300", "--learning-starts", "100", "--eval-every", "0", "--eval-episodes", "1",
            "--checkpoint-every", "200", "--no-cuda"]


def sh(args, check=True, timeout=120, env=None, **kw):
    p = subprocess.run([str(a) for a in args], capture_output=True, text=True, timeout=timeout, env=env or ENV, **kw)
    if check and p.returncode != 0:
        raise AssertionError(f"{args} exited {p.returncode}\nstdout:\n{p.stdout}\nstderr:\n{p.stderr}")
    return p


# ============================================================================ stats
def test_bootstrap_ci_contains_the_mean_and_shrinks_with_more_seeds():
    rng = np.random.default_rng(7)
    widths = {}
    for n in (3, 10, 40):
        w = []
        for _ in range(20):
            x = rng.normal(5.0, 2.0, size=n)
            mean, lo, hi = bootstrap_ci(x, n_boot=2000, seed=1)
            assert mean == pytest.approx(x.mean())
            assert lo <= mean <= hi
            assert lo >= x.min() and hi <= x.max()
            w.append(hi - lo)
        widths[n] = np.mean(w)
    assert widths[3] > widths[10] > widths[40]
    # the width of a percentile bootstrap scales like 1/sqrt(n): 2 sigma * 1.96 / sqrt(n) roughly
    assert widths[40] == pytest.approx(2 * 1.96 * 2.0 / math.sqrt(40), rel=0.25)


def test_bootstrap_ci_exact_cases_and_axis():
    # two values: resampled means are x1, (x1+x2)/2, x2 with probabilities 1/4, 1/2, 1/4
    assert bootstrap_ci([2.0, 4.0]) == (3.0, 2.0, 4.0)
    assert bootstrap_ci([7.5]) == (7.5, 7.5, 7.5)
    assert bootstrap_ci([1.0, 1.0, 1.0]) == (1.0, 1.0, 1.0)
    x = np.random.default_rng(0).normal(size=(4, 6))
    m, lo, hi = bootstrap_ci(x, axis=0, n_boot=500, seed=3)
    for k in range(6):  # same resamples along the curve = the 1-D result of each column
        assert (m[k], lo[k], hi[k]) == pytest.approx(bootstrap_ci(x[:, k], n_boot=500, seed=3))
    assert bootstrap_ci(x, n_boot=500, seed=3) == bootstrap_ci(x, n_boot=500, seed=3)
    for bad in ([], [1.0, float("nan")]):
        with pytest.raises(ValueError):
            bootstrap_ci(bad)
    with pytest.raises(ValueError, match="confidence"):
        bootstrap_ci([1.0, 2.0], confidence=1.5)


# ============================================================================ sweep.sh, no training
def expected_command(root, script_dir, script, task, tag, seed, margs, total=None, extra=(), how="--run-dir"):
    cmd = [PY, f"{script_dir}/{script}"]
    if not script.startswith("ppo"):
        cmd += ["--env", task]
    cmd += ["--seed", str(seed), "--exp-name", tag, *margs]
    if total is not None:
        cmd += ["--total-timesteps", str(total)]
    cmd += [*extra, how, f"{root}/{task}/{tag}/seed{seed}"]
    return cmd


def test_sweep_dry_run_expands_tasks_methods_lambdas_seeds(tmp_path):
    root = tmp_path / "sw"
    # one run finished, one interrupted: the dry run must skip the first and resume the second
    (root / "dog-run" / "pegrad" / "seed2").mkdir(parents=True)
    (root / "dog-run" / "pegrad" / "seed2" / "DONE").write_text("")
    (root / "h1-walk" / "lambda-0.1" / "seed1" / "checkpoints").mkdir(parents=True)
    (root / "h1-walk" / "lambda-0.1" / "seed1" / "checkpoints" / "last.pt").write_bytes(b"x")
    p = sh(["bash", SWEEP, "--dry-run", "--tasks", "dog-run,h1-walk,go2", "--methods", "pegrad,lambda,base,pcgrad,ppo",
            "--lams", "0.01,0.1", "--seeds", "1-2", "--total-timesteps", "1000", "--root", root,
            "--python", PY, "--", "--arch", "mlp", "--hidden-dim", "64"])
    assert not (root / "go2-saw").exists() and not any(root.glob("*.log")), "a dry run must not run anything"
    lines = [ln for ln in p.stdout.splitlines() if ln.strip()]
    got = [shlex.split(ln) for ln in lines if not ln.startswith("#")]
    skips = [ln for ln in lines if ln.startswith("#")]
    assert skips == [f"# skip (DONE): {root}/dog-run/pegrad/seed2"]
    extra = ["--arch", "mlp", "--hidden-dim", "64"]
    exp = []
    for task in ("dog-run", "h1-walk", "go2-saw"):
        for method in ("pegrad", "lambda", "base", "pcgrad", "ppo-penalty", "ppo-pegrad"):
            if method.startswith("ppo") != (task == "go2-saw") and method.startswith("ppo"):
                continue
            variants = {
                "pegrad": [("sac_pegrad.py", "pegrad", [])],
                "pcgrad": [("sac_pcgrad.py", "pcgrad", [])],
                "lambda": [("sac_lambda.py", f"lambda-{v}", ["--lam", v]) for v in ("0.01", "0.1")],
                "base": [("sac_lambda.py", "base", ["--lam", "0"] + (["--small-control"] if task == "h1-walk" else []))],
                "ppo-penalty": [("ppo_pegrad_go2.py", f"ppo-penalty-{v}", ["--method", "penalty", "--torque-penalty", v])
                                for v in ("0", "0.0002")],
                "ppo-pegrad": [("ppo_pegrad_go2.py", "ppo-pegrad", ["--method", "pegrad"])],
            }[method]
            for script, tag, margs in variants:
                for seed in (1, 2):
                    if (task, tag, seed) == ("dog-run", "pegrad", 2):
                        continue
                    how = "--resume" if (task, tag, seed) == ("h1-walk", "lambda-0.1", 1) else "--run-dir"
                    exp.append(expected_command(root, REPO, script, task, tag, seed, margs, 1000, extra, how))
    assert got == exp
    # SAC methods on go2-saw are allowed, PPO ones on a non-go2 task are not combined
    assert sum(c[1].endswith("ppo_pegrad_go2.py") for c in got) == 6
    assert any(c[1].endswith("sac_pegrad.py") and "go2-saw" in c for c in got)


def test_sweep_config_file_and_command_line_precedence(tmp_path):
    cfg = tmp_path / "sweep.conf"
    cfg.write_text(textwrap.dedent(f"""\
        # a small sweep
        tasks = cartpole-balance, point_mass-easy
        methods = lambda
        lams = 0.5
        seeds = 3
        root = {tmp_path}/from-config
        extra = --arch mlp --exp-note "two words"
        base_args = --keep-control
        """))
    p = sh(["bash", SWEEP, "--list", "--config", cfg, "--seeds", "4,5", "--methods", "lambda,base", "--python", PY,
            "--", "--cuda"])
    rows = [ln.split("\t") for ln in p.stdout.splitlines()]
    dirs = [r[0] for r in rows]
    assert dirs == [f"{tmp_path}/from-config/{t}/{m}/seed{s}" for t in ("cartpole-balance", "point_mass-easy")
                    for m in ("lambda-0.5", "base") for s in (4, 5)]
    first = shlex.split(rows[0][1])
    assert first == [PY, f"{REPO}/sac_lambda.py", "--env", "cartpole-balance", "--seed", "4", "--exp-name", "lambda-0.5",
                     "--lam", "0.5", "--arch", "mlp", "--exp-note", "two words", "--cuda"]
    base = shlex.split(rows[2][1])
    assert base[base.index("--lam"):base.index("--lam") + 3] == ["--lam", "0", "--keep-control"]
    cfg.write_text("tasks = dog-run\nmethod = pegrad\n")
    p = sh(["bash", SWEEP, "--list", "--config", cfg], check=False)
    assert p.returncode == 2 and "unknown key 'method'" in p.stderr and "methods" in p.stderr


@pytest.mark.parametrize("args,msg", [
    (["--tasks", "dog-run", "--methods", "pegradd"], "unknown method 'pegradd'; valid choices: pegrad, pcgrad, lambda"),
    (["--tasks", "dog-run", "--methods", "lambda", "--lams", "0.1,abc"], "bad lambda 'abc'"),
    (["--tasks", "dog-run", "--methods", "pegrad", "--seeds", "3-1"], "bad seed range '3-1'"),
    (["--tasks", "dog-run", "--methods", "ppo-pegrad"], "the sweep is empty"),
    (["--methods", "pegrad"], "no tasks given"),
    (["--tasks", "dog-run", "--methods", "pegrad", "--jobs", "0"], "--jobs must be a positive integer"),
    (["--frobnicate"], "unknown option '--frobnicate'"),
])
def test_sweep_bad_input_is_one_clear_line(tmp_path, args, msg):
    p = sh(["bash", SWEEP, "--dry-run", "--root", tmp_path, *args], check=False)
    assert p.returncode == 2
    assert p.stderr.count("\n") == 1 and msg in p.stderr, p.stderr


def test_sweep_slurm_job_script(tmp_path):
    """--no-submit: the job script an array submission would use (no Slurm needed)."""
    root = tmp_path / "sw"
    (root / "dog-run" / "pegrad" / "seed1").mkdir(parents=True)
    (root / "dog-run" / "pegrad" / "seed1" / "DONE").write_text("")
    p = sh(["bash", SWEEP_SLURM, "--no-submit", "--tasks", "dog-run", "--methods", "pegrad,pcgrad", "--seeds", "1,2",
            "--root", root, "--python", PY, "--partition", "gpu", "--time", "2-00:00:00", "--gres", "gpu:1",
            "--cpus-per-task", "4", "--mem", "16G", "--max-parallel", "2", "--sbatch-arg", "--qos=low"])
    assert f"# skip (DONE): {root}/dog-run/pegrad/seed1" in p.stdout
    jobdir = Path(p.stdout.split(" -> ")[1].split("/job.sbatch")[0])
    runs = [ln.split("\t") for ln in (jobdir / "runs.tsv").read_text().splitlines()]
    assert [r[0] for r in runs] == [f"{root}/dog-run/pegrad/seed2", f"{root}/dog-run/pcgrad/seed1",
                                    f"{root}/dog-run/pcgrad/seed2"]
    assert shlex.split(runs[1][1]) == [PY, f"{REPO}/sac_pcgrad.py", "--env", "dog-run", "--seed", "1",
                                       "--exp-name", "pcgrad"]
    job = (jobdir / "job.sbatch").read_text()
    directives = [ln[len("#SBATCH "):] for ln in job.splitlines() if ln.startswith("#SBATCH ")]
    for d in ("--array=0-2%2", "--requeue", "--open-mode=append", f"--output={jobdir}/%A_%a.out", "--partition=gpu",
              "--time=2-00:00:00", "--signal=B:USR1@120", "--gres=gpu:1", "--cpus-per-task=4", "--mem=16G",
              "--qos=low", f"--chdir={REPO}"):
        assert d in directives, (d, directives)
    assert f"--exec-list {jobdir}/runs.tsv --index \"$SLURM_ARRAY_TASK_ID\"" in job
    assert sh(["bash", "-n", jobdir / "job.sbatch"]).returncode == 0
    # without --time there is no time-limit signal
    p = sh(["bash", SWEEP_SLURM, "--no-submit", "--tasks", "dog-run", "--methods", "pcgrad", "--seeds", "1",
            "--root", tmp_path / "sw2", "--python", PY])
    job = next((tmp_path / "sw2" / "slurm").glob("*/job.sbatch")).read_text()
    assert "--signal" not in job and "#SBATCH --array=0-0\n" in job


# A training script that follows the run-dir contract (DONE, checkpoints/last.pt, --run-dir /
# --resume) and records what it was asked to do; it trains nothing. It lets the sweep
# machinery (pool, skip, resume, Slurm requeue) be tested exactly and fast.
CONTRACT_SCRIPT = r'''
import json, os, sys, time
argv = sys.argv[1:]
def opt(name, default=None):
    return argv[argv.index(name) + 1] if name in argv else default
run_dir = opt("--resume") or opt("--run-dir")
mode = "resume" if "--resume" in argv else "start"
os.makedirs(os.path.join(run_dir, "checkpoints"), exist_ok=True)
with open(os.path.join(run_dir, "calls.jsonl"), "a") as f:
    f.write(json.dumps({"mode": mode, "argv": argv, "t0": time.time(), "pid": os.getpid(),
                        "restart": os.environ.get("SLURM_RESTART_COUNT"),
                        "threads": os.environ.get("OMP_NUM_THREADS")}) + "\n")
if mode == "start":
    with open(os.path.join(run_dir, "checkpoints", "last.pt.tmp"), "w") as f:
        f.write("step 1")
    os.replace(os.path.join(run_dir, "checkpoints", "last.pt.tmp"), os.path.join(run_dir, "checkpoints", "last.pt"))
    hold = os.path.join(os.path.dirname(os.path.dirname(os.path.dirname(run_dir))), "HOLD-" + opt("--seed"))
    deadline = time.time() + 60
    while os.path.exists(hold) and time.time() < deadline:   # "training" until preempted
        time.sleep(0.1)
time.sleep(float(os.environ.get("FAKE_TRAIN_SECONDS", "0")))
if opt("--seed") == os.environ.get("FAKE_FAIL_SEED"):
    sys.exit(3)
with open(os.path.join(run_dir, "calls.jsonl"), "a") as f:
    f.write(json.dumps({"mode": "end", "t1": time.time(), "pid": os.getpid()}) + "\n")
open(os.path.join(run_dir, "DONE"), "w").close()
'''


@pytest.fixture
def contract_scripts(tmp_path):
    d = tmp_path / "scripts_under_test"
    d.mkdir()
    for name in ("sac_pegrad.py", "sac_lambda.py", "sac_pcgrad.py", "ppo_pegrad_go2.py"):
        (d / name).write_text(CONTRACT_SCRIPT)
    return d


def calls(run_dir: Path) -> list[dict]:
    f = run_dir / "calls.jsonl"
    return [json.loads(x) for x in f.read_text().splitlines()] if f.exists() else []


def test_sweep_local_pool_bounds_parallelism_skips_done_and_resumes(tmp_path, contract_scripts):
    root = tmp_path / "sw"
    base = ["bash", SWEEP, "--tasks", "cartpole-balance", "--methods", "pegrad,pcgrad", "--seeds", "1,2",
            "--root", root, "--python", PY, "--script-dir", contract_scripts]
    # an interrupted run: it has a checkpoint but no DONE
    interrupted = root / "cartpole-balance" / "pcgrad" / "seed2"
    (interrupted / "checkpoints").mkdir(parents=True)
    (interrupted / "checkpoints" / "last.pt").write_text("step 1")
    env = dict(ENV, FAKE_TRAIN_SECONDS="0.3")
    p = sh([*base, "--jobs", "1"], env=env)
    assert "4 run(s) executed, 0 skipped (DONE), 0 failed" in p.stdout
    dirs = [root / "cartpole-balance" / m / f"seed{s}" for m in ("pegrad", "pcgrad") for s in (1, 2)]
    spans = []
    for d in dirs:
        c = calls(d)
        assert (d / "DONE").exists() and [x["mode"] for x in c] == (["resume", "end"] if d == interrupted else ["start", "end"])
        assert c[0]["argv"][-2:] == (["--resume", str(d)] if d == interrupted else ["--run-dir", str(d)])
        assert (Path(f"{d}.log")).exists()
        spans.append((c[0]["t0"], c[-1]["t1"]))
    spans.sort()
    assert all(a[1] <= b[0] for a, b in zip(spans, spans[1:])), "--jobs 1 must run one at a time"
    # everything DONE: a second sweep runs nothing
    p = sh([*base, "--jobs", "2"], env=env)
    assert "0 run(s) executed, 4 skipped (DONE), 0 failed" in p.stdout
    assert all(len(calls(d)) == 2 for d in dirs)


@pytest.mark.parametrize("jobs, given, want", [(1, None, None), (2, None, None), (64, None, 1), (2, "3", 3)])
def test_sweep_shares_the_cores_among_parallel_runs(tmp_path, contract_scripts, jobs, given, want):
    """Each run's OMP_NUM_THREADS is the cores shared out among --jobs (at least 1), unless it is set."""
    cores = int(subprocess.run(["nproc"], capture_output=True, text=True).stdout)
    want = want or max(1, cores // jobs)
    env = {k: v for k, v in ENV.items() if k not in ("OMP_NUM_THREADS", "MKL_NUM_THREADS")}
    if given:
        env["OMP_NUM_THREADS"] = given
    root = tmp_path / "sw"
    sh(["bash", SWEEP, "--tasks", "cartpole-balance", "--methods", "pegrad", "--seeds", "1", "--root", root,
        "--python", PY, "--script-dir", contract_scripts, "--jobs", str(jobs)], env=env)
    assert calls(root / "cartpole-balance" / "pegrad" / "seed1")[0]["threads"] == str(want)


def test_sweep_extends_finished_runs_to_a_larger_budget(tmp_path, contract_scripts):
    root = tmp_path / "sw"
    base = ["bash", SWEEP, "--tasks", "cartpole-balance", "--methods", "pegrad", "--seeds", "1,2,3,4",
            "--root", root, "--python", PY, "--script-dir", contract_scripts, "--jobs", "1"]
    d = {s: root / "cartpole-balance" / "pegrad" / f"seed{s}" for s in (1, 2, 3, 4)}
    for s, done in ((1, "50000\n"), (2, "100000\n"), (3, ""), (4, "50000\n")):
        (d[s] / "checkpoints").mkdir(parents=True)
        (d[s] / "DONE").write_text(done)
        if s != 4:  # seed 4 finished but lost its checkpoint: nothing to extend from
            (d[s] / "checkpoints" / "last.pt").write_text("step")
    # the same budget (or none given): every finished run is skipped
    for extra in ([], ["--total-timesteps", "50000"]):
        p = sh([*base, *extra])
        assert "0 run(s) executed, 4 skipped (DONE), 0 failed" in p.stdout
    dry = sh([*base, "--total-timesteps", "100000", "--dry-run"]).stdout
    assert f"--resume {d[1]}" in dry and f"# skip (DONE): {d[2]}" in dry
    # a larger budget: only the run whose DONE records fewer steps (and has last.pt) is resumed
    p = sh([*base, "--total-timesteps", "100000"])
    assert "1 run(s) executed, 3 skipped (DONE), 0 failed" in p.stdout and f"sweep.sh: extend {d[1]}" in p.stdout
    c = calls(d[1])
    assert [x["mode"] for x in c] == ["resume", "end"]
    assert c[0]["argv"][-2:] == ["--resume", str(d[1])] and "100000" in c[0]["argv"]
    assert all(not calls(d[s]) for s in (2, 3, 4))


def test_sweep_local_pool_runs_in_parallel_and_reports_failures(tmp_path, contract_scripts):
    root = tmp_path / "sw"
    env = dict(ENV, FAKE_TRAIN_SECONDS="1.0", FAKE_FAIL_SEED="2")
    p = sh(["bash", SWEEP, "--tasks", "cartpole-balance", "--methods", "pegrad", "--seeds", "1-3", "--jobs", "3",
            "--root", root, "--python", PY, "--script-dir", contract_scripts], env=env, check=False)
    assert p.returncode == 1
    assert "3 run(s) executed, 0 skipped (DONE), 1 failed" in p.stdout
    assert f"{root}/cartpole-balance/pegrad/seed2 (exit 3" in p.stderr
    spans = [(calls(root / "cartpole-balance" / "pegrad" / f"seed{s}")[0]["t0"]) for s in (1, 2, 3)]
    assert max(spans) - min(spans) < 0.9, "--jobs 3 must start the three runs together"
    assert not (root / "cartpole-balance" / "pegrad" / "seed2" / "DONE").exists()
    assert (root / "cartpole-balance" / "pegrad" / "seed3" / "DONE").exists()


# ============================================================================ tiny real SAC sweep
@pytest.fixture(scope="module")
def tiny_sac_sweep(tmp_path_factory):
    if not HAVE_SAC:
        pytest.skip("sac_pegrad.py is not in the tree yet (lead's issue-7 part)")
    root = tmp_path_factory.mktemp("tiny_sac") / "sw"
    cmd = ["bash", SWEEP, "--tasks", "cartpole-balance", "--methods", "pegrad", "--seeds", "1,2", "--jobs", "2",
           "--root", root, "--python", PY, "--", *TINY_SAC, "--log-every", "100"]  # logs (diagnostics) at 100, 200
    t0 = time.perf_counter()
    first = sh(cmd, timeout=600, check=False)
    return root, cmd, first, time.perf_counter() - t0


@needs_sac
def test_tiny_real_sweep_completes_and_rerun_skips(tiny_sac_sweep):
    root, cmd, first, _ = tiny_sac_sweep
    dirs = [root / "cartpole-balance" / "pegrad" / f"seed{s}" for s in (1, 2)]
    assert first.returncode == 0, first.stdout + first.stderr + "".join(Path(f"{d}.log").read_text() for d in dirs
                                                                       if Path(f"{d}.log").exists())
    assert "2 run(s) executed, 0 skipped (DONE), 0 failed" in first.stdout
    for d in dirs:
        assert (d / "DONE").exists() and (d / "checkpoints" / "last.pt").exists()
        assert list(d.glob("events.out.tfevents.*"))
    logs = [Path(f"{d}.log").read_text() for d in dirs]
    again = sh(cmd, timeout=120)
    assert "0 run(s) executed, 2 skipped (DONE), 0 failed" in again.stdout
    assert [Path(f"{d}.log").read_text() for d in dirs] == logs, "a skipped run must not be started"


@needs_sac
def test_plot_on_the_tiny_real_sweep(tiny_sac_sweep, tmp_path):
    import re

    root, _, first, _ = tiny_sac_sweep
    assert first.returncode == 0, first.stderr
    p = sh([PY, REPO / "scripts" / "plot.py", root, "--out", tmp_path, "--select", "final", "--n-boot", "500"])
    row = read_summary(tmp_path / "summary.csv")[("cartpole-balance", "pegrad")]
    assert int(row["n_seeds"]) == 2 and row["seeds"] == "1 2"
    # the final evaluation the runs printed (2 decimals) is what the table reports
    printed = []
    for s in (1, 2):
        log = Path(f"{root}/cartpole-balance/pegrad/seed{s}.log").read_text()
        printed.append(float(re.findall(r"eval step=\d+ return=([-\d.]+)", log)[-1]))
    assert float(row["return_mean"]) == pytest.approx(np.mean(printed), abs=0.01)
    assert (tmp_path / "pareto_cartpole-balance.png").is_file() and (tmp_path / "energy_cartpole-balance.pdf").is_file()
    # --diagnostics on real runs: PEGrad's own scalars are there and in their ranges
    sh([PY, REPO / "scripts" / "plot.py", root, "--out", tmp_path / "d", "--no-figures", "--n-boot", "100", "--diagnostics"])
    rows = {ln.split(" | ")[0][2:]: ln for ln in (tmp_path / "d" / "diagnostics.md").read_text().splitlines()
            if ln.startswith("| ")}
    assert rows["seeds"].endswith("| 1,2 |")
    for name, lo, hi in (("cos_gr_ge", -1, 1), ("rescale_frac", 0, 1), ("norm_gr", 0, np.inf), ("losses/alpha", 0, np.inf)):
        mean = float(rows[name].split(" | ")[1].split(" [")[0])
        assert lo <= mean <= hi, rows[name]


# ============================================================================ Slurm
@pytest.fixture(scope="module")
def slurm():
    """The local single-node Slurm of scripts/ci/start_slurm.sh (started here if .ci/run has not)."""
    starter = REPO / "scripts" / "ci" / "start_slurm.sh"
    conf = os.environ.get("PEGRAD_SLURM_DIR", "/tmp/pegrad-slurm") + "/slurm.conf"
    env = dict(ENV, SLURM_CONF=conf)
    try:
        was_up = "is UP" in subprocess.run(["scontrol", "ping"], capture_output=True, text=True, env=env,
                                           timeout=10).stdout
    except (OSError, subprocess.TimeoutExpired):
        was_up = False
    p = subprocess.run(["bash", str(starter)], capture_output=True, text=True, timeout=120)
    if p.returncode != 0:
        pytest.skip(f"no local Slurm: {(p.stderr.strip().splitlines() or ['start_slurm.sh failed'])[-1]}")
    yield env
    if not was_up:  # leave the machine as we found it
        subprocess.run(["bash", str(starter), "--stop"], capture_output=True, timeout=60)


def submit(env, args) -> tuple[str, Path]:
    p = sh(["bash", SWEEP_SLURM, *args], env=env)
    line = [ln for ln in p.stdout.splitlines() if "submitted array job" in ln]
    assert line, p.stdout + p.stderr
    jobid = line[0].split("submitted array job ")[1].split()[0]
    jobdir = Path(p.stdout.split(" -> ")[1].split("/job.sbatch")[0])
    return jobid, jobdir


def wait_for(pred, timeout, what, poll=0.3):
    t0 = time.time()
    while time.time() - t0 < timeout:
        if pred():
            return
        time.sleep(poll)
    raise AssertionError(f"timed out after {timeout}s waiting for {what}")


def squeue(env, jobid) -> list[str]:
    """The array's tasks still in the queue ("ID STATE" lines); retried while squeue fails."""
    for _ in range(6):
        p = sh(["squeue", "-h", "-r", "-j", jobid, "-o", "%i %T"], env=env, check=False)
        if p.returncode == 0:
            return [ln for ln in p.stdout.splitlines() if ln.strip()]
        time.sleep(0.5)
    if "Invalid job id" in p.stderr:  # purged: no longer in the queue
        return []
    raise AssertionError(f"squeue keeps failing: {p.stderr}")


@pytest.mark.parametrize("how", ["preempt", "time-limit"])
def test_slurm_array_requeue_resumes_from_checkpoint(tmp_path, slurm, contract_scripts, how):
    """A preempted array task (scontrol requeue), or one warned of its time limit (the USR1 that
    --time's --signal=B:USR1@120 sends, delivered here by scancel), runs again and resumes."""
    root = tmp_path / "sw"
    root.mkdir()
    (root / "HOLD-1").write_text("")  # run seed1 "trains" until it is preempted
    args = ["--tasks", "cartpole-balance", "--methods", "pegrad", "--seeds", "1,2", "--root", root, "--python", PY,
            "--script-dir", contract_scripts] + (["--time", "30:00"] if how == "time-limit" else [])
    jobid, jobdir = submit(slurm, args)
    try:
        assert (jobdir / "runs.tsv").read_text().count("\n") == 2
        d1, d2 = (root / "cartpole-balance" / "pegrad" / f"seed{s}" for s in (1, 2))
        wait_for(lambda: (d2 / "DONE").exists(), 60, "array task 1 to finish")
        wait_for(lambda: (d1 / "checkpoints" / "last.pt").exists() and calls(d1), 60, "array task 0 to checkpoint")
        assert not (d1 / "DONE").exists()
        # preempt array task 0: Slurm kills it and puts it back in the queue
        if how == "preempt":
            sh(["scontrol", "requeue", f"{jobid}_0"], env=slurm)
        else:
            sh(["scancel", "--batch", "--signal=USR1", f"{jobid}_0"], env=slurm)
        # (HOLD-1 stays: only a "start" holds, so the run ends only if the requeue resumes it)
        # a requeued job waits ~2 min before it is eligible again: once it is pending, let it start now

        def resumed():
            if (d1 / "DONE").exists():
                return True
            if any(x.startswith(f"{jobid}_0 PENDING") for x in squeue(slurm, jobid)):
                sh(["scontrol", "update", f"jobid={jobid}_0", "StartTime=now"], env=slurm, check=False)
            return False

        wait_for(resumed, 90, "the requeued task to resume and finish", poll=0.5)
        try:
            wait_for(lambda: not squeue(slurm, jobid), 30, "the array job to leave the queue")
        except AssertionError as e:
            raise AssertionError(f"{e}: {squeue(slurm, jobid)}") from None
    finally:
        subprocess.run(["scancel", jobid], env=slurm, capture_output=True)
    c1, c2 = calls(d1), calls(d2)
    out0 = (jobdir / f"{jobid}_0.out").read_text()
    assert [x["mode"] for x in c2] == ["start", "end"]
    assert [x["mode"] for x in c1] == ["start", "resume", "end"], (c1, out0)
    assert c1[0]["argv"][-2:] == ["--run-dir", str(d1)] and c1[1]["argv"][-2:] == ["--resume", str(d1)]
    assert c1[0]["restart"] in (None, "0") and c1[1]["restart"] == "1"
    assert (d1 / "DONE").exists() and (d2 / "DONE").exists()
    assert "DUE TO JOB REQUEUE" in out0 and "array task 0 exit 0" in out0
    if how == "time-limit":
        assert "time limit near, requeueing" in out0
    # resubmitting a finished sweep submits nothing
    p = sh(["bash", SWEEP_SLURM, *args], env=slurm)
    assert "every run is DONE, nothing to submit" in p.stdout


@needs_sac
def test_slurm_tiny_real_sac_array(tmp_path, slurm):
    root = tmp_path / "sw"
    jobid, jobdir = submit(slurm, ["--tasks", "cartpole-balance", "--methods", "pegrad", "--seeds", "1,2",
                                   "--root", root, "--python", PY, "--", *TINY_SAC])
    try:
        wait_for(lambda: not squeue(slurm, jobid), 300, "the 2-task array to finish", poll=1.0)
    finally:
        subprocess.run(["scancel", jobid], env=slurm, capture_output=True)
    for s in (1, 2):
        d = root / "cartpole-balance" / "pegrad" / f"seed{s}"
        out = (jobdir / f"{jobid}_{s - 1}.out").read_text()
        assert (d / "DONE").exists(), out + (Path(f"{d}.log").read_text() if Path(f"{d}.log").exists() else "")
        assert f"array task {s - 1} exit 0" in out
        assert (d / "checkpoints" / "last.pt").exists() and list(d.glob("events.out.tfevents.*"))


# ============================================================================ plot.py
def write_events(run_dir: Path, scalars: dict[str, list[tuple[int, float]]]):
    import torch
    from torch.utils.tensorboard import SummaryWriter

    torch.set_num_threads(1)
    w = SummaryWriter(str(run_dir))
    for tag, pts in scalars.items():
        for step, v in pts:
            w.add_scalar(tag, v, step)
    w.close()


# known values, exactly representable in float32 (TensorBoard stores scalars as float32)
KNOWN = {  # method -> seed -> [(step, eval/return, eval/energy_per_step)]
    "base": {1: [(1000, 100.0, 10.0), (2000, 300.0, 12.0), (3000, 250.0, 11.0)],
             2: [(1000, 120.0, 9.0), (2000, 280.0, 14.0), (3000, 290.0, 13.0)]},
    "lambda-0.1": {1: [(1000, 80.0, 6.0), (2000, 200.0, 6.5), (3000, 210.0, 7.0)],
                   2: [(1000, 90.0, 5.0), (2000, 230.0, 6.0), (3000, 220.0, 5.5)]},
    "pegrad": {1: [(1000, 110.0, 5.0), (2000, 310.0, 6.0), (3000, 305.0, 5.5)],
               2: [(1000, 100.0, 5.25), (2000, 260.0, 6.25), (3000, 295.0, 6.75)],
               3: [(1000, 90.0, 4.75), (2000, 270.0, 5.75), (3000, 280.0, 6.5)]},
}


KNOWN2 = {"base": {1: [(500, 40.0, 2.0), (1000, 60.0, 3.0)]},  # a second task: one seed per method
          "pegrad": {1: [(500, 50.0, 1.5), (1000, 45.0, 1.0)]}}
TASKS_KNOWN = {"walker-walk": KNOWN, "cheetah-run": KNOWN2}


@pytest.fixture(scope="module")
def plot_sweep(tmp_path_factory):
    root = tmp_path_factory.mktemp("plot") / "sw"
    for task, known in TASKS_KNOWN.items():
        for method, seeds in known.items():
            for seed, pts in seeds.items():
                write_events(root / task / method / f"seed{seed}", {
                    "eval/return": [(s, r) for s, r, _ in pts],
                    "eval/energy_per_step": [(s, e) for s, _, e in pts],
                    "charts/episodic_return": [(s - 500, r - 50) for s, r, _ in pts],
                })
    return root


def read_summary(path: Path) -> dict:
    with open(path) as f:
        return {(r["task"], r["method"]): r for r in csv.DictReader(f)}


@pytest.mark.parametrize("select", ["best", "final", "tail"])
def test_plot_figures_and_table_equal_the_known_values(plot_sweep, tmp_path, select):
    out = tmp_path / "fig"
    p = sh([PY, REPO / "scripts" / "plot.py", plot_sweep, "--out", out, "--select", select, "--n-boot", "2000"])
    for task in TASKS_KNOWN:
        for kind in ("pareto", "return", "energy"):
            for ext in ("png", "pdf"):
                f = out / f"{kind}_{task}.{ext}"
                assert f.is_file() and f.stat().st_size > 5000, f
    assert (out / "pareto_all.png").is_file() and (out / "pareto_all.pdf").is_file()
    assert (out / "pareto_walker-walk.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert (out / "pareto_walker-walk.pdf").read_bytes()[:5] == b"%PDF-"
    rows = read_summary(out / "summary.csv")
    assert set(rows) == {(t, m) for t, known in TASKS_KNOWN.items() for m in known}

    def chosen(pts):
        if select == "final":
            return pts[-1][1], pts[-1][2]
        if select == "tail":  # the last ceil(n/2) evaluations, averaged
            tail = pts[len(pts) - (len(pts) + 1) // 2:]
            return np.mean([r for _, r, _ in tail]), np.mean([e for _, _, e in tail])
        i = int(np.argmax([r for _, r, _ in pts]))
        return pts[i][1], pts[i][2]

    md = (out / "summary.md").read_text()
    for task, known in TASKS_KNOWN.items():
        energy = {}
        for method, seeds in known.items():
            rs, es = zip(*(chosen(pts) for pts in seeds.values()))
            row = rows[(task, method)]
            assert int(row["n_seeds"]) == len(seeds)
            assert float(row["return_mean"]) == pytest.approx(np.mean(rs), rel=1e-12)
            assert float(row["energy_mean"]) == pytest.approx(np.mean(es), rel=1e-12)
            m, lo, hi = bootstrap_ci(es, n_boot=2000)
            assert (float(row["energy_ci_low"]), float(row["energy_ci_high"])) == pytest.approx((lo, hi))
            energy[method] = np.mean(es)
        for method in known:
            row = rows[(task, method)]
            assert row["reference"] == "base"
            assert float(row["energy_change_pct"]) == pytest.approx(
                100 * (energy[method] - energy["base"]) / energy["base"])
        pe = 100 * (energy["pegrad"] - energy["base"]) / energy["base"]
        assert f"| {task} | PEGrad | {len(known['pegrad'])} |" in md and f"{pe:+.1f} %" in md
    assert md in p.stdout


def test_plot_target_scorecard_counts_the_tasks(plot_sweep, tmp_path):
    out = tmp_path / "fig"
    p = sh([PY, REPO / "scripts" / "plot.py", plot_sweep, "--out", out, "--select", "final", "--n-boot", "200",
            "--no-figures", "--target", "0.6", "0.95"])
    rows = read_summary(out / "summary.csv")
    ok, more = [], []
    for task, known in TASKS_KNOWN.items():
        ref_r = np.mean([pts[-1][1] for pts in known["base"].values()])
        ref_e = np.mean([pts[-1][2] for pts in known["base"].values()])
        r = np.mean([pts[-1][1] for pts in known["pegrad"].values()])
        e = np.mean([pts[-1][2] for pts in known["pegrad"].values()])
        row = rows[(task, "pegrad")]
        assert float(row["return_rel"]) == pytest.approx(r / ref_r) and float(row["energy_rel"]) == pytest.approx(e / ref_e)
        if e / ref_e <= 0.6 and r / ref_r >= 0.95:
            ok.append(task)
        if e / ref_e > 1:
            more.append(task)
    line = [ln for ln in p.stdout.splitlines() if ln.startswith("| PEGrad |")][0]
    assert line.startswith(f"| PEGrad | {len(ok)} ") and f"| {len(more)} " in line, line
    # --finished keeps only runs with DONE (none here: the fixture's runs are event files alone)
    p = sh([PY, REPO / "scripts" / "plot.py", plot_sweep, "--out", out, "--no-figures", "--finished"], check=False)
    assert p.returncode == 1 and "no finished run" in p.stderr


def test_plot_diagnostics_are_second_half_means_over_seeds(tmp_path):
    """diagnostics.md: each run's mean over steps >= half its last step, then mean [min, max] over
    seeds; pegrad/X and pcgrad/X share a row; runs from a runs.csv add none."""
    root = tmp_path / "sw"
    task = "cartpole-balance"
    ev = {"eval/return": [(2000, 10.0), (4000, 20.0)], "eval/energy_per_step": [(2000, 1.0), (4000, 2.0)]}
    # steps 1000..4000: the second half is 2000, 3000, 4000
    write_events(root / task / "pegrad" / "seed1", {**ev, "pegrad/cos_gr_ge": [(1000, -1.0), (2000, 0.5), (3000, 0.25), (4000, 0.75)],
                                                     "pegrad/rescale_frac": [(1000, 0.0), (3000, 1.0)], "losses/alpha": [(4000, 0.125)]})
    write_events(root / task / "pegrad" / "seed2", {**ev, "pegrad/cos_gr_ge": [(1000, 1.0), (2000, -0.5), (4000, -0.25)],
                                                     "losses/alpha": [(4000, 0.25)]})
    write_events(root / task / "pcgrad" / "seed1", {**ev, "pcgrad/cos_gr_ge": [(2000, 0.5)], "pcgrad/conflict_frac": [(4000, 0.5)],
                                                     "losses/qf1_loss": [(4000, 9.0)]})
    write_events(root / task / "base" / "seed1", ev)
    out = tmp_path / "out"
    sh([PY, REPO / "scripts" / "plot.py", root, "--out", out, "--no-figures", "--n-boot", "100", "--diagnostics"])
    lines = (out / "diagnostics.md").read_text().splitlines()
    header = next(ln for ln in lines if ln.startswith("| diagnostic |"))
    assert header == "| diagnostic | Base | PCGrad+ | PEGrad |"
    rows = {ln.split(" | ")[0][2:]: ln.split(" | ")[1:] for ln in lines if ln.startswith("| ") and ln != header}
    assert rows["seeds"] == ["–", "1", "1,2 |"]
    # seed 1: (0.5 + 0.25 + 0.75) / 3 = 0.5; seed 2: (-0.5 - 0.25) / 2 = -0.375 -> mean 0.0625
    assert rows["cos_gr_ge"] == ["–", "0.5", "0.0625 [-0.375, 0.5] |"]
    assert rows["rescale_frac"] == ["–", "–", "1 |"]  # seed 2 does not log it: seed 1 alone
    assert rows["conflict_frac"] == ["–", "0.5", "– |"]
    assert rows["losses/alpha"] == ["–", "–", "0.1875 [0.125, 0.25] |"]
    assert "losses/qf1_loss" not in rows and "eval/return" not in rows
    order = [k for k in rows if k != "seeds"]
    assert order == ["losses/alpha", "cos_gr_ge", "rescale_frac", "conflict_frac"], order
    # the runs.csv written alongside keeps return and energy only: remade from it, no diagnostics
    sh([PY, REPO / "scripts" / "plot.py", out / "runs.csv", "--out", tmp_path / "again", "--no-figures", "--n-boot", "100",
        "--diagnostics"])
    again = [ln for ln in (tmp_path / "again" / "diagnostics.md").read_text().splitlines() if ln.startswith("| ")]
    assert again[1:] == ["| seeds | – | – | – |"], again


def test_plot_follows_symlinked_run_dirs(plot_sweep, tmp_path):
    """A sweep assembled from links to run dirs kept elsewhere is read like a real one."""
    linked = tmp_path / "linked"
    for method in ("base", "pegrad"):
        (linked / "walker-walk" / method).mkdir(parents=True)
        for seed in KNOWN[method]:
            (linked / "walker-walk" / method / f"seed{seed}").symlink_to(plot_sweep / "walker-walk" / method / f"seed{seed}")
    out_l, out_r = tmp_path / "fig_l", tmp_path / "fig_r"
    sh([PY, REPO / "scripts" / "plot.py", linked, "--out", out_l, "--n-boot", "2000"])
    sh([PY, REPO / "scripts" / "plot.py", plot_sweep, "--out", out_r, "--n-boot", "2000", "--tasks", "walker-walk",
        "--methods", "base,pegrad"])
    assert read_summary(out_l / "summary.csv") == read_summary(out_r / "summary.csv")


def test_plot_curves_and_resumed_runs(tmp_path):
    import plot

    # a resumed run: steps 0..400 logged, crash, resumed from the checkpoint at step 200
    d = tmp_path / "sw" / "cheetah-run" / "pegrad" / "seed1"
    write_events(d, {"eval/return": [(0, 1.0), (200, 2.0), (400, 99.0)]})
    time.sleep(0.05)
    write_events(d, {"eval/return": [(200, 2.0), (400, 4.0), (600, 6.0)],
                     "eval/energy_per_step": [(200, 1.0), (400, 1.0), (600, 1.0)]})
    run = plot.find_runs([tmp_path / "sw"])[0]
    run.scalars = plot.read_scalars(run.path)
    steps, vals = run.scalars["eval/return"]
    assert steps.tolist() == [0, 200, 400, 600] and vals.tolist() == [1.0, 2.0, 4.0, 6.0]
    assert plot.select_point(run, "best", "per_step", 10) == (6.0, 1.0, 600)
    # tail: the evaluations of the second half (the last 2 of 4), return and energy averaged
    assert plot.select_point(run, "tail", "per_step", 10) == (5.0, 1.0, 600)
    # curves of seeds on a common grid, where every seed has data
    r1, r2 = (plot.Run(Path(f"s{i}"), "t", "m", i) for i in (1, 2))
    r1.scalars = {"eval/return": (np.array([0, 100, 200]), np.array([0.0, 10.0, 20.0]))}
    r2.scalars = {"eval/return": (np.array([50, 150, 250]), np.array([5.0, 15.0, 25.0]))}
    grid, ys = plot.curves([r1, r2], ("eval/return",), 4, 1)
    assert grid.tolist() == [50.0, 100.0, 150.0, 200.0]
    assert ys.tolist() == [[5.0, 10.0, 15.0, 20.0], [5.0, 10.0, 15.0, 20.0]]
    assert plot._identify(Path("/x/dog-run__pegrad__3__1700000000"), Path("/x")) == ("dog-run", "pegrad", 3)


def test_plot_bad_input_is_one_line(tmp_path, plot_sweep):
    p = sh([PY, REPO / "scripts" / "plot.py", tmp_path], check=False)
    assert p.returncode == 1 and p.stderr.strip().count("\n") == 0 and "no TensorBoard event files" in p.stderr
    p = sh([PY, REPO / "scripts" / "plot.py", plot_sweep, "--tasks", "dog-run", "--no-figures"], check=False)
    assert p.returncode == 1 and "task(s) dog-run not found; found: cheetah-run, walker-walk" in p.stderr
    p = sh([PY, REPO / "scripts" / "plot.py", plot_sweep, "--seeds", "4-5", "--no-figures"], check=False)
    assert p.returncode == 1 and "seed(s) 4, 5 not found; found: 1, 2, 3" in p.stderr
    for bad in ("x", "3-1", ","):
        p = sh([PY, REPO / "scripts" / "plot.py", plot_sweep, "--seeds", bad], check=False)
        assert p.returncode == 2 and "--seeds" in p.stderr and "1-3 or 1,2,5" in p.stderr, p.stderr


def test_plot_seeds_compares_the_same_seeds(plot_sweep, tmp_path):
    """--seeds 1-2 leaves PEGrad's third seed out, so every method of walker-walk has seeds 1 and 2."""
    out = tmp_path / "s"
    sh([PY, REPO / "scripts" / "plot.py", plot_sweep, "--out", out, "--select", "final", "--n-boot", "200",
        "--no-figures", "--seeds", "1-2"])
    rows = read_summary(out / "summary.csv")
    for method, seeds in KNOWN.items():
        row = rows[("walker-walk", method)]
        assert row["seeds"] == "1 2"
        assert float(row["energy_mean"]) == pytest.approx(np.mean([seeds[s][-1][2] for s in (1, 2)]))
    assert rows[("cheetah-run", "pegrad")]["seeds"] == "1"  # a task without seed 2 keeps what it has


def test_plot_runs_csv_remakes_the_tables_and_adds_seeds(plot_sweep, tmp_path):
    """runs.csv holds what the tables are made of: read back in place of the run dirs it gives the
    same summary, a runs.csv plus a folder of new seeds gives the tables of both, a run in both is
    read once while two different runs under one task, method and seed are refused, and --out may
    not replace an input runs.csv with fewer runs."""
    plot_py = REPO / "scripts" / "plot.py"
    a, b = tmp_path / "a", tmp_path / "b"
    sh([PY, plot_py, plot_sweep, "--out", a, "--select", "tail", "--n-boot", "300", "--no-figures",
        "--return-bins", "0", "150", "400"])
    with open(a / "runs.csv") as f:
        rows = list(csv.DictReader(f))
    assert {(r["task"], r["method"], int(r["seed"])) for r in rows} == {
        (t, m, s) for t, known in TASKS_KNOWN.items() for m, seeds in known.items() for s in seeds}
    assert {r["tag"] for r in rows} == {"eval/return", "eval/energy_per_step"}  # the series used, not charts/*
    assert all(r["finished"] == "0" for r in rows)
    sh([PY, plot_py, a / "runs.csv", "--out", b, "--select", "tail", "--n-boot", "300", "--no-figures",
        "--return-bins", "0", "150", "400"])
    for name in ("summary.csv", "summary.md", "energy_by_return.md", "runs.csv"):
        assert (a / name).read_text() == (b / name).read_text(), name
    # published seeds 1-2 (a runs.csv) + a folder holding seed 3: the tables of all three
    c, d = tmp_path / "c", tmp_path / "d"
    sh([PY, plot_py, plot_sweep, "--out", c, "--seeds", "1-2", "--n-boot", "300", "--no-figures"])
    new = tmp_path / "new" / "walker-walk" / "pegrad" / "seed3"
    shutil.copytree(plot_sweep / "walker-walk" / "pegrad" / "seed3", new)
    (new / "DONE").write_text("3000\n")
    sh([PY, plot_py, c / "runs.csv", tmp_path / "new", "--out", d, "--n-boot", "300", "--no-figures"])
    full = tmp_path / "full"
    sh([PY, plot_py, plot_sweep, "--out", full, "--n-boot", "300", "--no-figures"])
    assert read_summary(d / "summary.csv") == read_summary(full / "summary.csv")
    with open(d / "runs.csv") as f:  # finished as found: seed 3 has DONE, the others had none
        assert {r["seed"] for r in csv.DictReader(f) if r["finished"] == "1"} == {"3"}
    sh([PY, plot_py, d / "runs.csv", "--finished", "--out", tmp_path / "f", "--no-figures", "--n-boot", "300"])
    assert set(read_summary(tmp_path / "f" / "summary.csv")) == {("walker-walk", "pegrad")}
    # the same run from two sources is read once; two different runs under one key are refused
    sh([PY, plot_py, a / "runs.csv", plot_sweep, "--select", "tail", "--n-boot", "300", "--no-figures",
        "--return-bins", "0", "150", "400", "--out", tmp_path / "e"])
    assert (tmp_path / "e" / "summary.csv").read_text() == (a / "summary.csv").read_text()
    with open(c / "runs.csv") as f:
        rows = list(csv.DictReader(f))
    changed = [dict(r) for r in rows]  # one point of one run moved
    changed[-1]["value"] = repr(float(changed[-1]["value"]) + 1.0)
    last = (rows[-1]["task"], rows[-1]["method"], rows[-1]["seed"])
    flipped = [dict(r, finished="1") if (r["task"], r["method"], r["seed"]) == last else dict(r) for r in rows]
    for name, edited in (("changed", changed), ("flipped", flipped)):  # flipped: one run's finished flag
        with open(tmp_path / f"{name}.csv", "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=list(rows[0]))
            w.writeheader()
            w.writerows(edited)
        p = sh([PY, plot_py, c / "runs.csv", tmp_path / f"{name}.csv", "--no-figures", "--out", tmp_path / name],
               check=False)
        assert p.returncode == 1 and "that differ" in p.stderr and p.stderr.strip().count("\n") == 0, name
    # a file that is not a runs.csv, and a subset written over its input
    (tmp_path / "x.csv").write_text("task,method\nt,m\n")
    p = sh([PY, plot_py, tmp_path / "x.csv", "--no-figures"], check=False)
    assert p.returncode == 1 and "not a runs.csv" in p.stderr and p.stderr.strip().count("\n") == 0
    before = (a / "runs.csv").read_text()
    p = sh([PY, plot_py, a / "runs.csv", "--seeds", "1", "--out", a, "--no-figures"], check=False)
    assert p.returncode == 1 and "without" in p.stderr and (a / "runs.csv").read_text() == before
    sh([PY, plot_py, a / "runs.csv", "--out", a, "--no-figures", "--select", "tail", "--n-boot", "300"])
    assert (a / "runs.csv").read_text() == before  # all of its runs: allowed, and the same file


# ============================================================================ evaluate.py
LINEAR_POLICY = '''
import numpy as np
def load_policy(ckpt, device="cpu"):
    w = np.asarray(ckpt["weights"], dtype=np.float32)
    return lambda obs: np.tanh(obs @ w)
'''


def linear_checkpoint(tmp_path) -> Path:
    """A checkpoint of the contract's shape whose 'script' is a small linear policy module."""
    import torch

    (tmp_path / "linear_policy.py").write_text(LINEAR_POLICY)
    ckpt = {"script": "linear_policy", "args": {"energy": "abs_torque", "env": "cartpole-balance"},
            "global_step": 4321, "env_id": "cartpole-balance", "env_options": {},
            "weights": np.linspace(-0.5, 0.5, 5, dtype=np.float32).reshape(5, 1)}
    run = tmp_path / "run"
    (run / "checkpoints").mkdir(parents=True)
    torch.save(ckpt, run / "checkpoints" / "last.pt")
    return run


EVAL_COLUMNS = ["episode", "return", "length", "energy_abs_torque_per_step", "energy_mech_power_per_step",
                "energy_abs_torque_total", "energy_mech_power_total"]


def test_evaluate_writes_csv_and_json_that_match_a_direct_rollout(tmp_path):
    import envs

    run = linear_checkpoint(tmp_path)
    env = dict(ENV, PYTHONPATH=str(tmp_path))
    p = sh([PY, REPO / "scripts" / "evaluate.py", run, "--episodes", "2", "--max-steps", "150", "--seed", "5",
            "--out", tmp_path / "res", "--n-boot", "1000"], env=env)
    with open(tmp_path / "res.csv") as f:
        reader = csv.DictReader(f)
        assert reader.fieldnames == EVAL_COLUMNS
        rows = list(reader)
    assert len(rows) == 2
    # the same episodes by hand
    w = np.linspace(-0.5, 0.5, 5, dtype=np.float32).reshape(5, 1)
    e = envs.make_env("cartpole-balance", seed=5)
    obs, _ = e.reset()
    for row in rows:
        ret = ea = em = 0.0
        for n in range(1, 151):
            obs, r, term, trunc, info = e.step(np.tanh(obs[None] @ w)[0])
            ret += r
            ea += info["energy_abs_torque"]
            em += info["energy_mech_power"]
            if term or trunc:
                break
        obs, _ = e.reset()
        assert int(row["length"]) == n == 150
        assert float(row["return"]) == pytest.approx(ret, rel=1e-12)
        assert float(row["energy_abs_torque_per_step"]) == pytest.approx(ea / n, rel=1e-12)
        assert float(row["energy_mech_power_per_step"]) == pytest.approx(em / n, rel=1e-12)
        assert float(row["energy_abs_torque_total"]) == pytest.approx(ea, rel=1e-12)
    res = json.loads((tmp_path / "res.json").read_text())
    assert res["env_id"] == "cartpole-balance" and res["global_step"] == 4321 and res["episodes"] == 2
    m = res["metrics"]["return"]
    vals = [float(r["return"]) for r in rows]
    assert m["mean"] == pytest.approx(np.mean(vals))
    assert (m["ci95_low"], m["ci95_high"]) == pytest.approx(bootstrap_ci(vals, n_boot=1000)[1:])
    assert "energy_abs_torque_per_step" in p.stdout and "[95% bootstrap CI]" in p.stdout.replace("mean [", "[")


def test_evaluate_missing_or_corrupt_checkpoint_is_one_line(tmp_path):
    ev = REPO / "scripts" / "evaluate.py"
    (tmp_path / "bad.pt").write_bytes(b"\x80\x02not a checkpoint")
    (tmp_path / "empty").mkdir()
    cases = [(tmp_path / "nope.pt", "not found"), (tmp_path / "bad.pt", "corrupt or not a torch.save file"),
             (tmp_path / "empty", "no checkpoint in")]
    import torch

    torch.save({"script": "x"}, tmp_path / "partial.pt")
    cases.append((tmp_path / "partial.pt", "lacks args, global_step, env_id, env_options"))
    for path, msg in cases:
        p = sh([PY, ev, path], check=False)
        assert p.returncode == 1, p.stderr
        assert p.stderr.count("\n") == 1 and p.stderr.startswith("evaluate.py: ") and msg in p.stderr, p.stderr


def test_evaluate_video(tmp_path):
    run = linear_checkpoint(tmp_path)
    env = dict(ENV, PYTHONPATH=str(tmp_path))
    env.pop("MUJOCO_GL", None)
    p = sh([PY, REPO / "scripts" / "evaluate.py", run, "--episodes", "1", "--max-steps", "20", "--video",
            tmp_path / "v.mp4", "--video-size", "64x96", "--out", tmp_path / "res", "--quiet"], env=env, check=False)
    if p.returncode != 0:
        assert p.stderr.count("\n") == 1 and "none works here" in p.stderr, p.stderr
        pytest.skip(f"no OpenGL here: {p.stderr.strip()}")
    import imageio_ffmpeg

    reader = imageio_ffmpeg.read_frames(str(tmp_path / "v.mp4"))
    meta = next(reader)
    frames = [np.frombuffer(f, np.uint8) for f in reader]
    assert meta["size"] == (96, 64) and len(frames) == 21  # the first observation + 20 steps
    assert float(np.std(frames[0])) > 1.0  # a rendered scene, not a blank frame
    assert float(np.abs(frames[20].astype(int) - frames[0].astype(int)).mean()) > 0.0  # it moves
    # rendering does not change the episode
    sh([PY, REPO / "scripts" / "evaluate.py", run, "--episodes", "1", "--max-steps", "20", "--out", tmp_path / "novid",
        "--quiet"], env=env)
    assert (tmp_path / "res.csv").read_text() == (tmp_path / "novid.csv").read_text()
    # a backend that does not exist: one clear line
    p = sh([PY, REPO / "scripts" / "evaluate.py", run, "--video", tmp_path / "w.mp4"],
           env=dict(env, MUJOCO_GL="no-such-gl"), check=False)
    assert p.returncode == 1 and p.stderr.count("\n") == 1 and "OpenGL backend" in p.stderr


@needs_sac
def test_evaluate_tiny_sac_checkpoint(tiny_sac_sweep, tmp_path):
    root, _, first, _ = tiny_sac_sweep
    assert first.returncode == 0, first.stderr
    run = root / "cartpole-balance" / "pegrad" / "seed1"
    p = sh([PY, REPO / "scripts" / "evaluate.py", run, "--episodes", "2", "--max-steps", "50", "--out",
            tmp_path / "res", "--quiet"])
    with open(tmp_path / "res.csv") as f:
        reader = csv.DictReader(f)
        assert reader.fieldnames == EVAL_COLUMNS
        rows = list(reader)
    assert len(rows) == 2 and all(int(r["length"]) == 50 for r in rows)
    assert all(float(r["energy_abs_torque_per_step"]) > 0 for r in rows)
    res = json.loads((tmp_path / "res.json").read_text())
    assert res["script"] == "sac_pegrad" and res["env_id"] == "cartpole-balance" and res["global_step"] > 0
    assert "sac_pegrad on cartpole-balance" in p.stdout


@needs_ppo
def test_tiny_real_ppo_sweep_and_evaluate(tmp_path):
    root = tmp_path / "sw"
    cmd = ["bash", SWEEP, "--tasks", "go2", "--methods", "ppo-pegrad", "--seeds", "1", "--root", root,
           "--python", PY, "--", *TINY_PPO]
    p = sh(cmd, timeout=600, check=False)
    d = root / "go2-saw" / "ppo-pegrad" / "seed1"
    assert p.returncode == 0, p.stdout + p.stderr + (Path(f"{d}.log").read_text() if Path(f"{d}.log").exists() else "")
    assert (d / "DONE").exists() and (d / "checkpoints" / "last.pt").exists()
    assert "0 run(s) executed, 1 skipped (DONE)" in sh(cmd).stdout
    sh([PY, REPO / "scripts" / "evaluate.py", d, "--which", "last", "--episodes", "1", "--max-steps", "20",
        "--out", tmp_path / "res", "--quiet"])
    with open(tmp_path / "res.csv") as f:
        reader = csv.DictReader(f)
        assert reader.fieldnames == EVAL_COLUMNS
        rows = list(reader)
    assert len(rows) == 1 and 1 <= int(rows[0]["length"]) <= 20 and float(rows[0]["energy_abs_torque_per_step"]) > 0
    assert json.loads((tmp_path / "res.json").read_text())["env_id"] == "go2-saw"


@needs_ppo
def test_evaluate_ppo_checkpoint_on_the_nominal_robot_with_the_protocols(tmp_path):
    """A PPO checkpoint is evaluated as the PPO script evaluates: no domain randomisation, no
    observation noise (the training env has both), and the standing/walking protocols."""
    import envs
    import torch

    import ppo_pegrad_go2 as P

    d = tmp_path / "run"
    sh([PY, REPO / "ppo_pegrad_go2.py", *TINY_PPO, "--run-dir", d, "--stand-burnin-s", "0.1", "--stand-seconds",
        "0.2", "--walk-distance", "0.05", "--walk-startup-s", "0.1", "--walk-slowdown-s", "0.1"], timeout=300)
    p = sh([PY, REPO / "scripts" / "evaluate.py", d, "--which", "last", "--episodes", "2", "--max-steps", "30",
            "--seed", "3", "--out", tmp_path / "res", "--quiet"], timeout=300)
    with open(tmp_path / "res.csv") as f:
        rows = list(csv.DictReader(f))
    ck = torch.load(d / "checkpoints" / "last.pt", weights_only=False)
    assert ck["env_options"] == {"domain_randomization": True, "obs_noise": True}  # how it was trained
    policy = P.load_policy(ck)
    env = envs.make_env("go2-saw", seed=3, domain_randomization=False, obs_noise=False)
    obs, _ = env.reset()
    for row in rows:
        ret, n = 0.0, 0
        while True:
            obs, r, term, trunc, _ = env.step(policy(obs[None])[0])
            ret, n = ret + r, n + 1
            if term or trunc or n >= 30:
                break
        obs, _ = env.reset()
        assert int(row["length"]) == n and float(row["return"]) == pytest.approx(ret, rel=1e-9, abs=1e-12)
    res = json.loads((tmp_path / "res.json").read_text())
    assert res["env_options"] == {"domain_randomization": False, "obs_noise": False}
    assert {"stand/torque", "stand/success", "walk/success", "walk/speed_error", "return"} <= set(res["protocols"])
    assert "standing" in p.stdout and "walking" in p.stdout


# ============================================================================ sweep variants
def test_sweep_named_variants_pin_their_flags(tmp_path):
    """A config's 'variant =' lines and --variant define methods with their own args and dirs;
    PPO variants pair with go2-* tasks only; the shipped fidelity config expands as documented."""
    cfg = tmp_path / "v.conf"
    cfg.write_text("tasks = cartpole-balance, go2-saw\nmethods = base, peg-a, ppo-x\nseeds = 1\n"
                   "variant = peg-a sac_pegrad.py --energy-loss critic --projection adam\n"
                   "variant = ppo-x ppo_pegrad_go2.py --method pegrad\n")
    p = sh(["bash", SWEEP, "--list", "--config", cfg, "--root", tmp_path / "r", "--python", PY,
            "--variant", "pcg-b sac_pcgrad.py --energy-units normalised", "--methods", "base,peg-a,ppo-x,pcg-b"])
    rows = [ln.split("\t") for ln in p.stdout.splitlines()]
    by_dir = {r[0].removeprefix(f"{tmp_path}/r/"): shlex.split(r[1]) for r in rows}
    assert sorted(by_dir) == ["cartpole-balance/base/seed1", "cartpole-balance/pcg-b/seed1",
                              "cartpole-balance/peg-a/seed1", "go2-saw/base/seed1", "go2-saw/pcg-b/seed1",
                              "go2-saw/peg-a/seed1", "go2-saw/ppo-x/seed1"]
    assert by_dir["cartpole-balance/peg-a/seed1"] == [
        PY, f"{REPO}/sac_pegrad.py", "--env", "cartpole-balance", "--seed", "1", "--exp-name", "peg-a",
        "--energy-loss", "critic", "--projection", "adam"]
    assert by_dir["go2-saw/ppo-x/seed1"][1:] == [f"{REPO}/ppo_pegrad_go2.py", "--seed", "1", "--exp-name", "ppo-x",
                                                 "--method", "pegrad"]
    assert by_dir["go2-saw/pcg-b/seed1"][-2:] == ["--energy-units", "normalised"]
    for spec, msg in [("pegrad sac_pegrad.py", "variant name 'pegrad' is a built-in method"),
                      ("x sac_foo.py", "variant 'x': unknown script 'sac_foo.py'; valid choices: sac_pegrad.py"),
                      ("only-a-name", "expected: NAME SCRIPT")]:
        p = sh(["bash", SWEEP, "--dry-run", "--tasks", "dog-run", "--methods", "base", "--variant", spec], check=False)
        assert p.returncode == 2 and p.stderr.count("\n") == 1 and msg in p.stderr, p.stderr
    fid = sh(["bash", SWEEP, "--list", "--config", REPO / "scripts" / "sweeps" / "cpu_fidelity.conf",
              "--root", tmp_path / "f", "--seeds", "1", "--", "--autotune"])
    cmds = [shlex.split(ln.split("\t")[1]) for ln in fid.stdout.splitlines()]
    assert len(cmds) == 4 * 14  # 4 tasks x 14 methods
    # every PEGrad and PCGrad+ variant pins its energy options (--energy-cap matters only with --task-ref ema)
    for c in (c for c in cmds if c[1].endswith(("sac_pegrad.py", "sac_pcgrad.py"))):
        need = ["--energy-loss", "--energy-units", "--projection", "--energy-grad", "--second-moment"]
        if c[1].endswith("sac_pegrad.py"):
            need += ["--task-ref"] + (["--energy-cap"] if c[c.index("--task-ref") + 1] == "ema" else [])
        assert all(f in c for f in need), c
    paper = [c for c in cmds if "pegrad-paper" in c and "cartpole-swingup" in c][0]
    i = paper.index("--energy-loss")
    assert paper[i:i + 10] == ["--energy-loss", "paper", "--energy-units", "raw", "--projection", "plain",
                               "--energy-grad", "sample", "--task-ref", "minibatch"]
    assert paper[-1] == "--autotune" and paper[paper.index("--total-timesteps") + 1] == "100000"  # the 100k protocol


def test_plot_energy_at_matched_return(plot_sweep, tmp_path):
    """--return-bins: every evaluation of every seed, binned by its return (hand-computed)."""
    out = tmp_path / "bins"
    sh([PY, REPO / "scripts" / "plot.py", plot_sweep, "--out", out, "--no-figures", "--n-boot", "200",
        "--return-bins", "0", "200", "400"])
    md = (out / "energy_by_return.md").read_text()
    walker = md.split("**walker-walk**")[1].split("**")[0]
    assert "| Base | 9.5 (2) | 12.5 (4) |" in walker
    assert "| PEGrad | 5 (3) | 6.12 (6) |" in walker
    assert "| λ=0.1 | 5.5 (2) | 6.25 (4) |" in walker
    cheetah = md.split("**cheetah-run**")[1]
    assert "| Base | 2.5 (2) | – |" in cheetah
    p = sh([PY, REPO / "scripts" / "plot.py", plot_sweep, "--out", out, "--return-bins", "5", "1"], check=False)
    assert p.returncode == 2 and "ascending" in p.stderr


def test_matched_return_cells_read_as_plain_numbers():
    """Energies of thousands per step (the quadruped's) print whole, not as 2.03e+03."""
    import plot
    assert [plot.readable(v) for v in (2034.6, 999.4, 6.125, 0.01783, -1500.2)] == \
        ["2035", "999", "6.12", "0.0178", "-1500"]
    assert plot.readable(999.6) == "1000" and plot.readable(float("nan")) == "–"


def test_plot_grid_gives_a_method_one_colour_in_every_panel():
    """The grid's one legend is only right if a variant keeps its colour where another task
    lacks some method (a per-panel palette shifted the colours)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import plot

    runs = [plot.Run(Path(f"{t}{m}"), t, m, 1) for t, ms in (("a", ("base", "pegrad-x", "pegrad-y")),
                                                               ("b", ("base", "pegrad-y"))) for m in ms]
    points = {id(r): (1.0, 1.0, 10) for r in runs}
    args = plot.parse_args(["x", "--select", "final"])
    palette = plot.method_order({r.method for r in runs})
    colours = {}
    for task in ("a", "b"):
        fig, ax = plt.subplots()
        plot.pareto_axes(ax, task, [r for r in runs if r.task == task], points, args, palette)
        for h, lab in zip(*ax.get_legend_handles_labels()):
            colours.setdefault(lab.split(" (n=")[0], set()).add(tuple(h.get_facecolor()[0]))
        plt.close(fig)
    assert all(len(c) == 1 for c in colours.values()), colours
