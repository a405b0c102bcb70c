"""Whole-process wall time of CleanRL's SAC against ours, same env, same budget (figures, not a test).

    git clone https://github.com/vwxyzjn/cleanrl /tmp/cleanrl && git -C /tmp/cleanrl checkout fe8d8a03
    python scripts/bench_cleanrl.py --cleanrl /tmp/cleanrl --env cheetah-run --hidden-dim 64

CleanRL's ``cleanrl/sac_continuous_action.py`` is run from its own source (commit fe8d8a03 was
the one measured; any later one works if the patterns below still match) on the env registered
here as ``pegrad/<env>-v0``, next to ``sac_lambda.py --lam 0 --arch mlp`` (eager and ``--compile``)
at the same width, batch, learning rates and budget. Each program is one whole process (imports,
env construction, compile, training; ours also writes its final checkpoint and runs one
evaluation episode, which CleanRL does not), timed by this script, the programs alternated in
every round so the machine's load hits them alike. The ratio printed is the median of the
per-round ratios to CleanRL.

The patches applied to a copy of CleanRL's file (each must match, or the script says which did
not): Gymnasium 1.x autoreset (``SyncVectorEnv(..., autoreset_mode=SAME_STEP)``, ``final_obs``
for ``final_observation``, ``final_info`` read as the dict of arrays Gymnasium 1.x returns), and
the hidden width of its four nn.Linear layers (256 in the source) set to ``--hidden-dim``.
Nothing of CleanRL's is stored in this repository.
"""

from __future__ import annotations

import argparse
import os
import re
import subprocess
import sys
import tempfile
import time

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

FINAL_INFO_OLD = re.compile(r'( *)if "final_info" in infos:\n(?:\1 .*\n)+?\1 +break\n')
FINAL_INFO_NEW = '''{i}if "final_info" in infos and "_episode" in infos["final_info"]:  # gymnasium 1.x: a dict of arrays
{i}    fi = infos["final_info"]
{i}    for k in np.flatnonzero(fi["_episode"]):
{i}        print(f"global_step={{global_step}}, episodic_return={{fi['episode']['r'][k]}}")
{i}        writer.add_scalar("charts/episodic_return", fi["episode"]["r"][k], global_step)
{i}        writer.add_scalar("charts/episodic_length", fi["episode"]["l"][k], global_step)
{i}        break
'''


def patch_cleanrl(src: str, hidden: int) -> str:
    """CleanRL's SAC made to run under Gymnasium 1.x at width ``hidden`` (see the module docstring)."""
    steps = [
        ("SyncVectorEnv autoreset", r"gym\.vector\.SyncVectorEnv\(\n(\s*\[make_env.*\]\n)(\s*)\)",
         lambda m: f"gym.vector.SyncVectorEnv(\n{m.group(1)}{m.group(2)}    ,"
                   f" autoreset_mode=gym.vector.AutoresetMode.SAME_STEP\n{m.group(2)})"),
        ("final_observation", r'infos\["final_observation"\]', lambda m: 'infos["final_obs"]'),
        ("final_info", FINAL_INFO_OLD.pattern, lambda m: FINAL_INFO_NEW.format(i=m.group(1))),
        ("hidden width", r"(nn\.Linear\([^\n]*?)\b256\b", lambda m: f"{m.group(1)}{hidden}"),
    ]
    for name, pat, rep in steps:
        if name == "hidden width" and hidden == 256:
            continue  # CleanRL's own width
        n_before = src
        src = re.sub(pat, rep, src)
        if src == n_before:
            raise SystemExit(f"error: CleanRL's sac_continuous_action.py no longer matches the '{name}' patch; "
                             "check out commit fe8d8a03 (see the docstring)")
    for _ in range(3):  # nn.Linear(256, 256): the second 256 on the same line
        src = re.sub(r"(nn\.Linear\(\d+, )256\)", rf"\g<1>{hidden})", src)
    src = re.sub(r"(nn\.Linear\(\n[^\n]*\n\s*)256,", rf"\g<1>{hidden},", src)  # the critic's first layer
    if hidden != 256 and re.search(r"nn\.Linear\([^)]*\b256\b", src):
        raise SystemExit("error: a 256-wide nn.Linear of CleanRL's SAC was left unpatched")
    return src


def run(cmd: list[str], env: dict, log: str) -> float:
    t0 = time.perf_counter()
    with open(log, "w") as f:
        r = subprocess.run(cmd, env=env, stdout=f, stderr=subprocess.STDOUT, cwd=os.path.dirname(log))
    dt = time.perf_counter() - t0
    if r.returncode:
        raise SystemExit(f"error: {' '.join(cmd[:3])} ... failed (exit {r.returncode}); its output: {log}")
    return dt


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--cleanrl", default=os.environ.get("CLEANRL_DIR", ""), help="a CleanRL checkout (or $CLEANRL_DIR)")
    p.add_argument("--env", default="cheetah-run")
    p.add_argument("--hidden-dim", type=int, default=64)
    p.add_argument("--total-timesteps", type=int, default=15_000)
    p.add_argument("--learning-starts", type=int, default=5_000)
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--threads", type=int, default=1, help="OMP/MKL threads of every process")
    p.add_argument("--ours", nargs="+", default=["eager", "compile"], choices=["eager", "compile"])
    p.add_argument("--keep", action="store_true", help="keep the run directories and logs (printed)")
    a = p.parse_args()
    src_path = os.path.join(a.cleanrl, "cleanrl", "sac_continuous_action.py")
    if not os.path.isfile(src_path):
        raise SystemExit(f"error: no CleanRL checkout at '{a.cleanrl}' (need {src_path}); see the docstring")
    work = tempfile.mkdtemp(prefix="bench_cleanrl_")
    patched = os.path.join(work, "sac_continuous_action.py")
    with open(src_path) as f, open(patched, "w") as g:
        g.write(patch_cleanrl(f.read(), a.hidden_dim))
    env = {**os.environ, "OMP_NUM_THREADS": str(a.threads), "MKL_NUM_THREADS": str(a.threads),
           "PYTHONPATH": os.pathsep.join([a.cleanrl, ROOT])}
    gid = f"pegrad/{a.env}-v0"
    # CleanRL's own CLI; `import envs` registers the pegrad/* ids with Gymnasium first
    runner = ("import sys, runpy, envs; sys.argv = sys.argv[1:]; "
              "runpy.run_path(sys.argv[0], run_name='__main__')")
    programs = {"cleanrl": lambda d: [sys.executable, "-c", runner, patched, "--env-id", gid, "--no-cuda", "--seed", "1",
                                      "--total-timesteps", str(a.total_timesteps),
                                      "--learning-starts", str(a.learning_starts)]}
    for mode in a.ours:
        programs[f"ours {mode}"] = lambda d, mode=mode: [
            sys.executable, os.path.join(ROOT, "sac_lambda.py"), "--env", a.env, "--lam", "0", "--arch", "mlp",
            "--hidden-dim", str(a.hidden_dim), "--total-timesteps", str(a.total_timesteps), "--learning-starts",
            str(a.learning_starts), "--eval-every", "0", "--eval-episodes", "1", "--checkpoint-every", "0",
            "--no-checkpoint-buffer", "--print-every", str(10 ** 9), "--no-cuda", "--seed", "1",
            *(["--compile"] if mode == "compile" else []), "--run-dir", os.path.join(d, "run")]
    times = {k: [] for k in programs}
    print(f"{a.env} (gymnasium id {gid}), hidden {a.hidden_dim}, {a.learning_starts} random + "
          f"{a.total_timesteps - a.learning_starts} learning steps, {a.threads} thread(s), {a.rounds} rounds")
    for r in range(a.rounds):
        for name, cmd in programs.items():
            d = os.path.join(work, f"{name.replace(' ', '_')}_{r}")
            os.makedirs(d)
            times[name].append(run(cmd(d), env, os.path.join(d, "log.txt")))
        print(f"  round {r + 1}: " + ", ".join(f"{k} {v[-1]:.1f} s" for k, v in times.items()), flush=True)
    base = np.array(times["cleanrl"])
    print("whole-process wall time, median over rounds, and the median per-round ratio to CleanRL:")
    for name, v in times.items():
        v = np.array(v)
        print(f"  {name:<14} {np.median(v):8.1f} s   x{np.median(v / base):.2f}")
    print(f"(run dirs and logs: {work})" if a.keep else "")
    if not a.keep:
        import shutil

        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
