"""The GPU carry (scripts/gpu/): wheels prepared here in parts, joined, checked and installed into
a fresh target dir, imports proven to come from that dir; and the three GPU session scripts, whose
stages run (or, with DRY_RUN=1, are listed) on this CPU.

Always on: a small bundle (tyro and its pure-Python dependencies, cp311 for this machine) through
the whole mechanism, with a missing part, a corrupted part and a rerun; the scripts' dry runs,
scripts/gpu/lib.sh's budget logic and a tiny real CPU run of gpu_sac_speed.sh. Opt-in
(PEGRAD_GPU_SCRIPTS_CPU=1): tiny real CPU runs of gpu_go2_warp.sh and gpu_pegrad_learning.sh. Opt-in (PEGRAD_GPU_CARRY_FULL=1, a few minutes, about 600 MB on
disk): the full cp311 set (sim + warp bundles, slimmed) installed into a fresh dir and imported,
in a subprocess whose sys.path holds only the stdlib, that dir, an imitation of the GPU image
(links to this venv's packages that scripts/gpu/image_packages.txt names) and the repo:
``import mujoco, mujoco_warp, warp, envs.go2_warp, dm_control.suite``, a dog-run step and a Warp CPU
step of the Go2 env. Wheels are downloaded once into PEGRAD_WHEEL_CACHE (default
~/.cache/pegrad-wheels); without them and without a network each test skips with one line.
"""

from __future__ import annotations

import importlib.metadata
import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PREP = ROOT / "scripts" / "gpu" / "prepare_wheels.py"
INST = ROOT / "scripts" / "gpu" / "install_wheels.py"
CACHE = Path(os.environ.get("PEGRAD_WHEEL_CACHE", Path.home() / ".cache" / "pegrad-wheels"))
PYVER = f"{sys.version_info.major}.{sys.version_info.minor}"
TINY = ["--extra-bundle", "ta=tyro==1.0.17,docstring-parser==0.18.0",
        "--extra-bundle", "tb=typeguard==4.7.0,typing-extensions==4.16.0", "--bundles", "ta,tb", "--part-mib", "0.05"]
FULL = os.environ.get("PEGRAD_GPU_CARRY_FULL") == "1"
#: the Go2 and learning scripts' real CPU runs take minutes (Warp CPU kernels, the evaluation protocols)
SCRIPTS_CPU = os.environ.get("PEGRAD_GPU_SCRIPTS_CPU") == "1"


def run(cmd, **kw):
    return subprocess.run([str(c) for c in cmd], capture_output=True, text=True, cwd=ROOT, **kw)


def prepare(out: Path, *args) -> subprocess.CompletedProcess:
    """prepare_wheels.py for this machine's Python; skips (one line) when the wheels cannot be had."""
    p = run([sys.executable, PREP, "--python-version", PYVER, "--out", out,
             "--wheel-dir", CACHE / f"cp{PYVER.replace('.', '')}", *args], timeout=1800)
    if p.returncode != 0 and "pip download failed" in p.stderr + p.stdout:
        pytest.skip("wheels not cached here and pip cannot download them (no network?)")
    assert p.returncode == 0, p.stdout + p.stderr
    return p


def install(parts: Path, stash: Path, target: Path, *args) -> subprocess.CompletedProcess:
    return run([sys.executable, INST, "--parts", parts, "--stash", stash, "--target", target, *args], timeout=900)


def isolated(code: str, *paths) -> subprocess.CompletedProcess:
    """``python -I -S``: no site-packages, no PYTHONPATH; sys.path = stdlib + ``paths``."""
    pre = "import sys; sys.path[:0] = %r\n" % [str(p) for p in paths]
    return run([sys.executable, "-I", "-S", "-c", pre + code], timeout=900)


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    out = tmp_path_factory.mktemp("whl")
    prepare(out, *TINY)
    return out


def test_prepare_writes_parts_and_a_manifest_that_add_up(tiny):
    import hashlib

    m = json.loads((tiny / "MANIFEST.json").read_text())
    ta, tb = m["bundles"]
    assert m["tag"] == f"cp{PYVER.replace('.', '')}" and m["compress"] == "xz" and (ta["name"], tb["name"]) == ("ta", "tb")
    names = [p["name"] for p in m["parts"]]
    assert len(names) >= 3 and m["calls"] == [[n] for n in names]
    assert sorted(x.name for x in tiny.glob("part-*")) == names
    assert all(p["bytes"] == int(0.05 * 2**20) for p in m["parts"][:-1])  # full parts, the last one the rest
    stream = b"".join((tiny / n).read_bytes() for n in names)
    assert len(stream) == ta["archive_bytes"] + tb["archive_bytes"] and tb["offset"] == ta["archive_bytes"]
    for b in (ta, tb):
        assert hashlib.sha256(stream[b["offset"]:b["offset"] + b["archive_bytes"]]).hexdigest() == b["archive_sha256"]
    assert ta["parts"][0] == "part-01" and tb["parts"][-1] == names[-1]
    assert ta["parts"][-1] == tb["parts"][0]  # the part where one bundle ends and the next begins is shared


def test_install_a_missing_part_then_all_then_again(tiny, tmp_path):
    parts, stash, target = tmp_path / "whl", tmp_path / "stash", tmp_path / "site"
    shutil.copytree(tiny, parts, ignore=shutil.ignore_patterns("wheels-*", "archives"))
    m = json.loads((tiny / "MANIFEST.json").read_text())
    last = m["parts"][-1]["name"]
    held = tmp_path / "held"
    held.mkdir()
    shutil.move(parts / last, held / last)  # the last part is still "on its way": ta is complete, tb is not
    p = install(parts, stash, target)
    assert p.returncode == 3 and "installed ta" in p.stderr and f"tb: " in p.stderr and f"missing {last}" in p.stderr, p.stderr
    assert (target / "tyro").is_dir() and not (target / "typeguard").exists()
    assert not (parts / "part-01").exists() and len(list(stash.glob("*.part"))) == len(m["parts"]) - 1  # out of the checkout
    shutil.move(held / last, parts / last)  # the next call carries it (the manifest too)
    p = install(parts, stash, target, "--env")
    assert p.returncode == 0 and "ta: already installed" in p.stderr and "installed tb" in p.stderr, p.stderr
    assert p.stdout.strip() == f"export PYTHONPATH={target}${{PYTHONPATH:+:$PYTHONPATH}}"
    p = install(parts, stash, target)
    assert p.returncode == 0 and p.stderr.count("already installed") == 2 and "installed t" not in p.stderr, p.stderr
    # the imports come from the target: no site-packages at all in the subprocess
    code = ("import tyro, typeguard, docstring_parser, typing_extensions, dataclasses\n"
            "for m in (tyro, typeguard, docstring_parser, typing_extensions): assert m.__file__.startswith(%r), m.__file__\n"
            "@dataclasses.dataclass\nclass A:\n    n: int = 1\n"
            "print(tyro.cli(A, args=['--n', '3']).n)\n" % str(target))
    r = isolated(code, target)
    assert r.returncode == 0 and r.stdout.strip() == "3", r.stderr
    assert isolated("import tyro").returncode != 0  # and without the target, no tyro


def test_a_corrupted_part_is_named_and_nothing_is_installed(tiny, tmp_path):
    parts, stash, target = tmp_path / "whl", tmp_path / "stash", tmp_path / "site"
    shutil.copytree(tiny, parts, ignore=shutil.ignore_patterns("wheels-*", "archives"))
    data = bytearray((parts / "part-01").read_bytes())
    data[len(data) // 2] ^= 0xFF
    (parts / "part-01").write_bytes(bytes(data))
    p = install(parts, stash, target)
    assert p.returncode == 2 and "bad part(s), not stashed: part-01" in p.stderr, p.stderr
    assert "ta: " in p.stderr and "missing part-01" in p.stderr and not (target / "tyro").exists()
    # a manifest that lies about the archive (parts fine): the join's checksum catches it, nothing lands
    m = json.loads((tiny / "MANIFEST.json").read_text())
    m["bundles"][0]["archive_sha256"] = "0" * 64
    shutil.rmtree(parts)
    shutil.copytree(tiny, parts, ignore=shutil.ignore_patterns("wheels-*", "archives"))
    (parts / "MANIFEST.json").write_text(json.dumps(m))
    p = install(parts, tmp_path / "stash2", target)
    assert p.returncode == 2 and "joined archive's sha256" in p.stderr and not (target / "tyro").exists(), p.stderr


def test_the_pinned_bundles_match_requirements_txt():
    sys.path.insert(0, str(PREP.parent))
    try:
        import prepare_wheels as pw
    finally:
        sys.path.remove(str(PREP.parent))
    pins = {}
    for line in (ROOT / "requirements.txt").read_text().splitlines():
        m = re.match(r"^([A-Za-z0-9_.-]+)==(\S+)", line.strip())
        if m:
            pins[pw.norm(m.group(1))] = m.group(2)
    carried = {pw.norm(n): v for b in pw.BUNDLES.values() for n, v in b}
    for name in ("mujoco", "mujoco-warp", "warp-lang", "dm-control", "gymnasium", "tyro"):
        assert carried[name] == pins[name], name
    for name, v in carried.items():  # every carried dependency at the version this venv tests with
        try:
            assert importlib.metadata.version(name) == v, name
        except importlib.metadata.PackageNotFoundError:
            pass
    image = pw.image_packages()
    assert {"torch", "numpy", "absl-py", "etils", "lxml", "scipy"} <= image
    assert not image & {"mujoco", "warp-lang", "dm-control", "gymnasium", "tyro", "mujoco-warp"}


def image_site(tmp: Path, carried: set[str]) -> Path:
    """Links to this venv's distributions that the GPU image has (image_packages.txt), nothing else."""
    sys.path.insert(0, str(PREP.parent))
    try:
        import prepare_wheels as pw
    finally:
        sys.path.remove(str(PREP.parent))
    image = pw.image_packages() - carried
    site = tmp / "image-site"
    site.mkdir()
    for d in importlib.metadata.distributions():
        if pw.norm(d.metadata["Name"]) not in image:
            continue
        tops = {Path(str(f)).parts[0] for f in (d.files or []) if not str(f).startswith("..")}
        base = Path(d.locate_file(""))
        for t in tops:
            if (base / t).exists() and not (site / t).exists() and t != "__pycache__":
                (site / t).symlink_to(base / t)
    return site


@pytest.mark.skipif(not FULL, reason="the full cp311 set: PEGRAD_GPU_CARRY_FULL=1 (a few minutes)")
def test_full_set_installs_slimmed_and_imports_from_the_target_alone(tmp_path):
    out = tmp_path / "whl"
    prepare(out, "--compress", "none", "--part-mib", "50")
    m = json.loads((out / "MANIFEST.json").read_text())
    assert [b["name"] for b in m["bundles"]] == ["sim", "warp"]
    target = tmp_path / "site"
    p = install(out, tmp_path / "stash", target)
    assert p.returncode == 0, p.stderr
    assert not (target / "dm_control" / "locomotion" / "walkers" / "assets").exists()
    assert (target / "dm_control" / "suite" / "dog_assets").is_dir() and (target / "warp" / "native").is_dir()
    carried = {pw_name for b in m["bundles"] for pw_name in (x.split("==")[0] for x in b["packages"])}
    site = image_site(tmp_path, {re.sub(r"[-_.]+", "-", c).lower() for c in carried})
    code = (
        "import os\nos.environ['MUJOCO_GL'] = 'egl'\n"
        "import mujoco, mujoco_warp, warp, dm_control.suite, gymnasium, tyro, dm_control.locomotion\n"
        "for mod in (mujoco, mujoco_warp, warp, dm_control, gymnasium, tyro):\n"
        "    assert mod.__file__.startswith(%r), mod.__file__\n"
        "import envs, envs.go2_warp, torch\n"
        "env = envs.make_env('dog-run', seed=0); env.reset(seed=0); env.step(env.action_space.sample())\n"
        "from envs.go2 import make_vec_env\n"
        "v = make_vec_env(num_envs=1, seed=0, backend='warp', device='cpu'); v.reset(); v.step(torch.zeros(1, 12))\n"
        "print('ok', mujoco.__version__, warp.__version__)\n" % str(target))
    r = isolated(code, target, site, ROOT)
    assert r.returncode == 0 and r.stdout.strip().startswith("ok 4.0.1 1.19.0"), r.stdout + r.stderr


# ---------------------------------------------------------------- the GPU session scripts on a CPU
def bash(script: str, tmp_path: Path, timeout=900, **env) -> subprocess.CompletedProcess:
    e = {k: v for k, v in os.environ.items() if k not in ("OUT", "PYTHONPATH", "BUDGET_S", "DEADLINE", "SKIP")}
    e.update({"PATH": f"{Path(sys.executable).parent}:{os.environ.get('PATH', '')}", "DEVICE": "cpu",
              "OUT_DIR": str(tmp_path / "out"), "OMP_NUM_THREADS": "1", **env})
    return subprocess.run(["bash", str(ROOT / "scripts" / script)], capture_output=True, text=True, cwd=ROOT,
                          env=e, timeout=timeout)


STAGES = {"gpu_sac_speed.sh": ["bench", "parity", "sps_sac_pegrad_eager", "sps_sac_lambda_eager",
                               "sps_sac_pegrad_fast", "sps_sac_lambda_fast", "sps_table"],
          "gpu_go2_warp.sh": ["bench_go2", "bench_ppo", "tests", "train_pegrad", "train_penalty"],
          "gpu_pegrad_learning.sh": ["learn", "summary"]}


@pytest.mark.parametrize("script", sorted(STAGES))
def test_dry_run_lists_the_stages_in_order_and_a_rerun_skips_what_is_done(script, tmp_path):
    p = bash(script, tmp_path, DRY_RUN="1")
    assert p.returncode == 0, p.stderr
    listed = re.findall(r"^\[gpu_\w+\] (\w+) \(~\d+ s\): ", p.stdout, re.M)
    assert listed == STAGES[script], p.stdout
    first = STAGES[script][0]
    (tmp_path / "out" / f"{first}.DONE").write_text("12 s\n")
    p = bash(script, tmp_path, DRY_RUN="1")
    assert f"{first}: done earlier (12 s), skipped" in p.stdout
    assert re.findall(r"^\[gpu_\w+\] (\w+) \(~", p.stdout, re.M) == STAGES[script][1:]


def test_learning_script_runs_algorithm_1_pinned_and_the_default_unpinned(tmp_path):
    """gpu_pegrad_learning.sh's pegrad-paper is Algorithm 1 exactly (every energy flag the paper sweeps
    pin, read from paper_dmc.conf) and its pegrad-default is the scripts' default (no energy flag)."""
    import shlex

    import sac_pegrad
    assert bash("gpu_pegrad_learning.sh", tmp_path, DRY_RUN="1", TASKS="dog-run").returncode == 0
    cmds = {ln.split("\t")[0].split("/")[-2]: shlex.split(ln.split("\t")[1])
            for ln in (tmp_path / "out" / "runs.tsv").read_text().splitlines()}
    assert sorted(cmds) == ["base", "pegrad-default", "pegrad-paper"]
    paper = cmds["pegrad-paper"]
    flags = {a[2:].replace("-", "_"): b for a, b in zip(paper, paper[1:]) if a.startswith("--")}
    assert {k: flags[k] for k in sac_pegrad.Args.FORMER_DEFAULTS} == sac_pegrad.Args.FORMER_DEFAULTS
    assert (flags["energy_loss"], flags["energy_units"], flags["projection"], flags["energy_grad"]) == (
        "paper", "raw", "plain", "sample")
    assert not any(a.startswith("--energy") or a in ("--projection", "--task-ref", "--second-moment")
                   for a in cmds["pegrad-default"])


def test_lib_stages_keep_to_the_budget_record_failures_and_return_files(tmp_path):
    """scripts/gpu/lib.sh alone: a stage that does not fit is not started, one that overruns is
    killed at the deadline, a failure leaves no DONE, and $OUT gets the packed small files."""
    ret = tmp_path / "ret"
    code = (". scripts/gpu/lib.sh; gpu_init t t_default; "
            "gpu_stage ok 1 true; gpu_stage big 100 true; gpu_stage bad 1 false; gpu_stage slow 1 sleep 30; "
            "echo left=$(gpu_left)")
    e = {**os.environ, "OUT_DIR": str(tmp_path / "out"), "OUT": str(ret), "BUDGET_S": "4"}
    p = subprocess.run(["bash", "-c", code], capture_output=True, text=True, cwd=ROOT, env=e, timeout=120)
    assert p.returncode == 0, p.stderr
    out = tmp_path / "out"
    assert "big: not started, needs ~100 s" in p.stdout and "bad: FAILED (exit 1)" in p.stdout
    assert "slow: FAILED (exit 124, out of time)" in p.stdout, p.stdout
    assert sorted(x.name for x in out.glob("*.DONE")) == ["ok.DONE"]
    rows = [ln.split("\t")[:2] for ln in (out / "stages.tsv").read_text().splitlines()[1:]]
    assert rows == [["ok", "ok"], ["big", "no-time"], ["bad", "rc=1"], ["slow", "rc=124"]]
    assert (ret / "t.tsv").read_text() == (out / "stages.tsv").read_text()
    import tarfile

    with tarfile.open(ret / "t.tgz") as tar:
        assert {"./ok.DONE", "./stages.tsv", "./bad.log"} <= set(tar.getnames())
    p = subprocess.run(["bash", "-c", code], capture_output=True, text=True, cwd=ROOT, env=e, timeout=120)
    assert "ok: done earlier" in p.stdout


def test_sac_speed_runs_on_a_cpu_and_returns_its_files(tmp_path):
    ret = tmp_path / "ret"
    p = bash("gpu_sac_speed.sh", tmp_path, OUT=str(ret), ENV="cartpole-balance", MODES="eager", SKIP="parity",
             BENCH_ARGS="--archs mlp --hidden-dim 16 --batch-size 16 --iters 1 --repeats 1", STEPS="140",
             LEARNING_STARTS="100", LOG_EVERY="10", SPS_MODES="eager",
             SPS_ARGS="--arch mlp --hidden-dim 16 --batch-size 16")
    assert p.returncode == 0, p.stdout + p.stderr
    out = tmp_path / "out"
    for s in ("bench", "sps_sac_pegrad_eager", "sps_sac_lambda_eager", "sps_table"):
        assert (out / f"{s}.DONE").is_file(), p.stdout
    assert "eager: PEGrad / lambda-0 steady" in (out / "sps_table.log").read_text()
    assert (ret / "gpu_sac_speed.tsv").is_file() and (ret / "gpu_sac_speed.tgz").is_file()
    p = bash("gpu_sac_speed.sh", tmp_path, OUT=str(ret), ENV="cartpole-balance", MODES="eager", SKIP="parity",
             SPS_MODES="eager")
    assert p.stdout.count("done earlier") == 3 and "sps_table: ok" in p.stdout, p.stdout


@pytest.mark.skipif(not SCRIPTS_CPU, reason="the Go2 script's real CPU run: PEGRAD_GPU_SCRIPTS_CPU=1 (minutes)")
def test_go2_warp_runs_on_a_cpu_with_tiny_knobs(tmp_path):
    tiny = ("--num-steps 8 --num-minibatches 2 --update-epochs 1 --actor-hidden 16 16 --critic-hidden 16 "
            "--disc-hidden 16 8 --disc-batch-size 16 --num-threads 1 --env-threads 1 --eval-episodes 2 "
            "--stand-burnin-s 0.1 --stand-seconds 0.2 --walk-distance 0.05 --walk-startup-s 0.1 --walk-slowdown-s 0.1")
    p = bash("gpu_go2_warp.sh", tmp_path, NUM_ENVS="8", BENCH_ENVS="2", BENCH_SECONDS="0.2", PPO_ITERS="2",
             PPO_ARGS="--num-steps 8 --torch-threads 1", SKIP="tests", TRAIN_STEPS="128", CKPT_STEPS="64",
             TRAIN_ARGS=tiny)
    out = tmp_path / "out"
    assert p.returncode == 0, p.stdout + p.stderr
    for s in ("bench_go2", "bench_ppo", "train_pegrad", "train_penalty"):
        assert (out / f"{s}.DONE").is_file(), p.stdout + (out / f"{s}.log").read_text()
    assert (out / "train_pegrad" / "DONE").is_file() and (out / "train_penalty" / "checkpoints" / "last.pt").is_file()


@pytest.mark.skipif(not SCRIPTS_CPU, reason="the learning script's real CPU run: PEGRAD_GPU_SCRIPTS_CPU=1 (minutes)")
def test_pegrad_learning_runs_on_a_cpu(tmp_path):
    extra = "--arch mlp --hidden-dim 16 --batch-size 16 --learning-starts 50"
    env = dict(TASKS="cartpole-balance", METHODS="base pegrad-default", STEPS="100", EVAL_EVERY="50",
               EVAL_EPISODES="1", EXTRA=extra)
    p = bash("gpu_pegrad_learning.sh", tmp_path, **env)
    assert p.returncode == 0, p.stdout + p.stderr
    out = tmp_path / "out"
    assert (out / "learn.DONE").is_file() and (out / "summary.DONE").is_file(), p.stdout
    assert "learn: 2 of 2 runs reached 100 steps" in p.stdout
    assert (out / "summary.md").is_file()
