"""The locomotion study's tools: plot.py's area under the curves (``--select auc``) on a crafted
runs.csv with hand-computed areas, and scripts/phase_diagnostics.py on crafted event files and on
a tiny real sac_pegrad.py / sac_lambda.py pair; scripts/check_results.py on every committed results
folder and on folders whose points or header were changed."""

from __future__ import annotations

import csv
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "scripts"))
import plot  # noqa: E402
import phase_diagnostics  # noqa: E402

PY = sys.executable
ENV = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1", PYTHONDONTWRITEBYTECODE="1")
PLOT = REPO / "scripts" / "plot.py"
PHASES = REPO / "scripts" / "phase_diagnostics.py"


def sh(args, check=True, timeout=300):
    p = subprocess.run([str(a) for a in args], capture_output=True, text=True, timeout=timeout, env=ENV)
    if check and p.returncode != 0:
        raise AssertionError(f"{args} exited {p.returncode}\nstdout:\n{p.stdout}\nstderr:\n{p.stderr}")
    return p


# ============================================================================ plot.py --select auc
# task -> method -> seed -> [(step, return, energy per step)]; steps 0, 1000, 4000 (unequal spacing)
CURVES = {"walker-walk": {
    "base": {1: [(0, 0.0, 10.0), (1000, 200.0, 10.0), (4000, 400.0, 4.0)],
             2: [(0, 100.0, 8.0), (1000, 100.0, 6.0), (4000, 300.0, 6.0)]},
    # seed 1 ends where Base's seed 1 ends (400) but gets there late; seed 2 early
    "pegrad": {1: [(0, 0.0, 4.0), (1000, 0.0, 4.0), (4000, 400.0, 4.0)],
               2: [(0, 0.0, 2.0), (1000, 300.0, 6.0), (4000, 300.0, 2.0)]},
}}
# by hand: trapezoid / 4000 (the steps spanned)
#   base 1:   (1000*(0+200)/2 + 3000*(200+400)/2) / 4000 = (100000 + 900000) / 4000 = 250;  energy (10000 + 21000) / 4000 = 7.75
#   base 2:   (1000*100 + 3000*200) / 4000 = 175;                                          energy (7000 + 18000) / 4000 = 6.25
#   pegrad 1: (0 + 3000*200) / 4000 = 150;                                                 energy 4
#   pegrad 2: (1000*150 + 3000*300) / 4000 = 262.5;                                        energy (4000 + 12000) / 4000 = 4
AUC = {("base", 1): (250.0, 7.75), ("base", 2): (175.0, 6.25), ("pegrad", 1): (150.0, 4.0), ("pegrad", 2): (262.5, 4.0)}


def write_runs_csv(path: Path, curves: dict, finished: bool = True):
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(plot.RUNS_CSV_FIELDS)
        for task, methods in curves.items():
            for method, seeds in methods.items():
                for seed, pts in seeds.items():
                    for step, r, e in pts:
                        w.writerow((task, method, seed, int(finished), "eval/return", step, repr(r)))
                    for step, r, e in pts:
                        w.writerow((task, method, seed, int(finished), "eval/energy_per_step", step, repr(e)))


def summary(path: Path) -> dict:
    with open(path) as f:
        return {(r["task"], r["method"]): r for r in csv.DictReader(f)}


def test_normalised_auc_by_hand():
    assert plot.normalised_auc(np.array([0, 1000, 4000]), np.array([0.0, 200.0, 400.0])) == 250.0
    assert plot.normalised_auc(np.array([10_000, 20_000]), np.array([5.0, 5.0])) == 5.0  # a flat curve: its value
    assert plot.normalised_auc(np.array([7]), np.array([3.0])) == 3.0  # one evaluation
    # training episodes ending at one step are averaged first: (0: 2, 10: 4) -> 3
    assert plot.normalised_auc(np.array([0, 0, 10]), np.array([1.0, 3.0, 4.0])) == 3.0
    # a late learner has the smaller area at the same final value
    late = plot.normalised_auc(np.array([0, 50, 100]), np.array([0.0, 0.0, 1.0]))
    early = plot.normalised_auc(np.array([0, 50, 100]), np.array([0.0, 1.0, 1.0]))
    assert (late, early) == (0.25, 0.75)


def test_plot_select_auc_on_a_crafted_runs_csv(tmp_path):
    src = tmp_path / "runs.csv"
    write_runs_csv(src, CURVES)
    out = tmp_path / "auc"
    p = sh([PY, PLOT, src, "--select", "auc", "--no-figures", "--n-boot", "500", "--out", out, "--target", "0.7", "0.9"])
    rows = summary(out / "summary.csv")
    for m in ("base", "pegrad"):
        r, e = (np.mean([AUC[(m, s)][i] for s in (1, 2)]) for i in (0, 1))
        assert float(rows[("walker-walk", m)]["return_mean"]) == pytest.approx(r, rel=1e-12)
        assert float(rows[("walker-walk", m)]["energy_mean"]) == pytest.approx(e, rel=1e-12)
        assert float(rows[("walker-walk", m)]["steps_mean"]) == 4000.0
    # base 212.5 / 7.0; pegrad 206.25 / 4.0
    peg = rows[("walker-walk", "pegrad")]
    assert float(peg["return_rel"]) == pytest.approx(206.25 / 212.5) and float(peg["energy_rel"]) == pytest.approx(4.0 / 7.0)
    assert peg["reference"] == "base"
    md = (out / "summary.md").read_text()
    assert md.startswith("Area under the curves (**auc**)")
    assert "| walker-walk | PEGrad | 2 | 206.2 [" in md and f"| {100 * (4.0 - 7.0) / 7.0:+.1f} % | 0.97× |" in md, md
    assert "| PEGrad | 1 (walker-walk) |" in md  # 0.57x energy at 0.97x AUC: meets (0.7, 0.9)
    assert md in p.stdout and "warning" not in p.stderr
    # the same runs at the final evaluation: both methods end at (400 + 300) / 2, the area tells them apart
    sh([PY, PLOT, src, "--select", "final", "--no-figures", "--n-boot", "500", "--out", tmp_path / "final"])
    fin = summary(tmp_path / "final" / "summary.csv")
    assert float(fin[("walker-walk", "pegrad")]["return_rel"]) == 1.0
    assert (tmp_path / "final" / "summary.md").read_text().startswith("Selected policy: **final**;")
    # the target in one score card: the final evaluation's energy and return and the return AUC;
    # final energies: base (4 + 6) / 2 = 5, pegrad (4 + 2) / 2 = 3 -> 0.6x at 1.0x return and 0.97x AUC
    for auc_min, n_ok in (("0.9", 1), ("0.98", 0)):
        o = tmp_path / f"card{auc_min}"
        p = sh([PY, PLOT, src, "--select", "final", "--no-figures", "--n-boot", "500", "--out", o,
                "--target", "0.7", "0.95", "--auc-min", auc_min])
        card = (o / "summary.md").read_text()
        assert f"Target: energy ≤ 0.7× and return ≥ 0.95× and return AUC ≥ {auc_min}× the reference's" in card
        assert f"| PEGrad | {n_ok} " in card
        assert "| return vs ref | return AUC vs ref |" in card and "| 1.00× | 0.97× |" in card, card
        row = summary(o / "summary.csv")[("walker-walk", "pegrad")]
        assert float(row["return_auc_rel"]) == pytest.approx(206.25 / 212.5) and float(row["return_auc_mean"]) == 206.25
        assert float(row["energy_rel"]) == pytest.approx(0.6)
    assert "return_auc_rel" not in (tmp_path / "final" / "summary.csv").read_text()  # only when asked
    assert "AUC" not in (tmp_path / "final" / "summary.md").read_text()
    # the runs.csv written alongside is the input's points: the same command on it gives the same tables
    again = tmp_path / "again"
    sh([PY, PLOT, out / "runs.csv", "--select", "auc", "--no-figures", "--n-boot", "500", "--out", again,
        "--target", "0.7", "0.9"])
    for name in ("summary.csv", "summary.md", "runs.csv"):
        assert (again / name).read_text() == (out / name).read_text(), name


def test_plot_select_auc_warns_on_runs_of_different_lengths(tmp_path):
    curves = {"walker-walk": {"base": dict(CURVES["walker-walk"]["base"]),
                              "pegrad": {1: CURVES["walker-walk"]["pegrad"][1][:2]}}}  # stopped at 1000
    src = tmp_path / "runs.csv"
    write_runs_csv(src, curves)
    p = sh([PY, PLOT, src, "--select", "auc", "--no-figures", "--n-boot", "200", "--out", tmp_path / "o"])
    assert "warning: walker-walk: the runs end at different steps (1000, 4000)" in p.stderr
    # (0 + 0) / 2 over 0..1000
    assert float(summary(tmp_path / "o" / "summary.csv")[("walker-walk", "pegrad")]["return_mean"]) == 0.0


def test_plot_select_auc_with_figures(tmp_path):
    src = tmp_path / "runs.csv"
    write_runs_csv(src, CURVES)
    out = tmp_path / "fig"
    sh([PY, PLOT, src, "--select", "auc", "--n-boot", "200", "--out", out])
    for kind in ("pareto", "return", "energy"):
        assert (out / f"{kind}_walker-walk.png").stat().st_size > 5000


# ============================================================================ phase_diagnostics.py
def write_events(run_dir: Path, scalars: dict):
    import torch
    from torch.utils.tensorboard import SummaryWriter

    torch.set_num_threads(1)
    w = SummaryWriter(str(run_dir))
    for tag, pts in scalars.items():
        for step, v in pts:
            w.add_scalar(tag, v, step)
    w.close()


def table_rows(text: str, task: str) -> dict:
    """{(diagnostic, method): [cells]} of the task's table."""
    blocks = text.split(f"## {task}\n", 1)[1].split("## ", 1)[0].split("\n\n")
    block = next(b.strip("\n") for b in blocks if b.strip("\n").startswith("| diagnostic |"))
    out = {}
    for ln in block.splitlines()[2:]:
        cells = [c.strip() for c in ln.strip("|").split("|")]
        out[(cells[0], cells[1])] = cells[2:]
    return out


def test_phase_diagnostics_on_crafted_runs(tmp_path):
    root = tmp_path / "sw"
    ev = lambda rets: {"eval/return": [(s, r) for s, r in zip((100, 200, 300), rets)],  # noqa: E731
                       "eval/energy_per_step": [(100, 4.0), (200, 2.0), (300, 1.0)]}
    write_events(root / "cheetah-run" / "pegrad" / "seed1", {
        **ev([10.0, 20.0, 30.0]),
        "pegrad/rescale_frac": [(50, 1.0), (100, 0.5), (150, 0.25), (250, 0.0), (300, float("nan"))],
        "pegrad/step_dLR_energy": [(50, 0.5), (150, -0.25)], "pegrad/step_dLR_task": [(50, -2.0), (150, -1.0)],
        "pegrad/mom_dLR_energy": [(50, 1.0), (150, 0.5)], "pegrad/mom_dLR_task": [(50, -4.0), (150, -1.0)],
        "losses/alpha": [(50, 0.5), (150, 0.25), (250, 0.125)],
        "losses/entropy": [(50, -3.0), (150, -5.0), (250, -7.0)], "pegrad/dH_energy": [(150, -0.5), (250, -1.5)]})
    write_events(root / "cheetah-run" / "pegrad" / "seed2", {
        **ev([0.0, 40.0, 50.0]), "pegrad/rescale_frac": [(50, 0.0), (150, 0.75)], "losses/alpha": [(50, 0.25)]})
    (root / "cheetah-run" / "pegrad" / "seed2" / "DONE").write_text("300\n")
    write_events(root / "cheetah-run" / "base" / "seed1", {**ev([5.0, 15.0, 60.0]), "losses/alpha": [(150, 1.0)]})
    out = tmp_path / "phases.md"
    p = sh([PY, PHASES, root, "--phases", "0", "100", "300", "--out", out])
    text = out.read_text()
    assert text in p.stdout
    rows = table_rows(text, "cheetah-run")
    # phases (0, 100] and (100, 300]; seed 1's rescale_frac: (1 + 0.5)/2, (0.25 + 0)/2 (NaN left out);
    # seed 1: 0.75, 0.125; seed 2: 0, 0.75 -> means 0.375 [0, 0.75] and 0.4375 [0.125, 0.75]
    assert rows[("cap binds", "PEGrad")] == ["0.375 [0, 0.75]", "0.438 [0.125, 0.75]"]
    # alpha: seed 1 0.5 and (0.25 + 0.125)/2; seed 2 only in phase 1
    assert rows[("α", "PEGrad")] == ["0.375 [0.25, 0.5]", "0.188 (n=1 of 2)"]
    assert rows[("α", "Base")] == ["–", "1"]
    # entropy and the energy step's dH: seed 1 only (seed 2 logs neither)
    assert rows[("entropy", "PEGrad")] == ["-3 (n=1 of 2)", "-6 (n=1 of 2)"]
    assert rows[("dH, E step", "PEGrad")] == ["–", "-1 (n=1 of 2)"]
    # the ratio per point: 0.5 / 2 = 0.25 and -0.25 / 1 = -0.25; seed 2 logs no step_* rows
    assert rows[("dL_R ratio, E/task", "PEGrad")] == ["0.25 (n=1 of 2)", "-0.25 (n=1 of 2)"]
    # with the momentum: 1 / 4 and 0.5 / 1; no run logs mom_dLRref_*, so that row is empty
    assert rows[("dL_R ratio, E/task, momentum", "PEGrad")] == ["0.25 (n=1 of 2)", "0.5 (n=1 of 2)"]
    assert rows.get(("the same along g_R's average", "PEGrad"), ["–", "–"]) == ["–", "–"]
    # the evaluation at 100 is in the first phase: returns (10 + 0)/2; then (20+30)/2 and (40+50)/2
    assert rows[("return", "PEGrad")] == ["5 [0, 10]", "35 [25, 45]"]
    assert rows[("return", "Base")] == ["5", "37.5"]
    assert ("cap binds", "Base") not in rows and ("cos(g_R, ref)", "PEGrad") not in rows
    # the Runs table: the last evaluation of each run, Base first
    runs = text.split("## Runs\n", 1)[1].lstrip("\n").split("\n\n", 1)[0].splitlines()[2:]
    assert runs == ["| cheetah-run | Base | 1 | 300 | 60 | 1 | no |",
                    "| cheetah-run | PEGrad | 1 | 300 | 30 | 1 | no |",
                    "| cheetah-run | PEGrad | 2 | 300 | 50 | 1 | yes |"]
    assert [phase_diagnostics._fmt(x) for x in (1646.4, 999.6, 999.4, 0.00744, 2e7, float("nan"))] == [
        "1646", "1000", "999", "0.00744", "2e+07", "–"]
    # the plateau table: K = 3 needs 6 evaluations (none here); K = 1: the last against the one before
    plateau = lambda t: t.split("## Plateau\n", 1)[1].lstrip("\n").split("\n\n", 2)[1].splitlines()[2:]  # noqa: E731
    assert plateau(text) == []
    p = sh([PY, PHASES, root, "--plateau", "1"])
    assert plateau(p.stdout) == ["| cheetah-run | Base | 1 | 60 | 15 | +300 % | 300 |",
                                 "| cheetah-run | PEGrad | 1 | 30 | 20 | +50 % | 300 |",
                                 "| cheetah-run | PEGrad | 2 | 50 | 40 | +25 % | 300 |"]
    # default phases: thirds of the longest run (300): (0, 100], (100, 200], (200, 300]
    p = sh([PY, PHASES, root, "--methods", "base"])
    assert "| diagnostic | method | (0, 100] | (100, 200] | (200, 300] |" in p.stdout
    assert table_rows(p.stdout, "cheetah-run")[("return", "Base")] == ["5", "15", "60"]
    # bad input: one line, exit 1 / 2
    p = sh([PY, PHASES, tmp_path / "nothing"], check=False)
    assert p.returncode == 1 and p.stderr.count("\n") == 1
    p = sh([PY, PHASES, root, "--phases", "100", "0"], check=False)
    assert p.returncode == 2 and "ascending" in p.stderr


def test_phase_diagnostics_phases_from_bases_learning(tmp_path):
    root = tmp_path / "sw"
    steps = (100, 200, 300, 400)
    for seed, rets in ((1, (0.0, 40.0, 80.0, 100.0)), (2, (0.0, 60.0, 100.0, 100.0))):
        write_events(root / "quadruped-walk" / "base" / f"seed{seed}", {"eval/return": list(zip(steps, rets))})
    write_events(root / "quadruped-walk" / "pegrad" / "seed1", {
        "eval/return": list(zip(steps, (0.0, 10.0, 20.0, 30.0))),
        "pegrad/rescale_frac": [(150, 1.0), (250, 0.5), (350, 0.25), (450, 0.125)]})
    # Base's mean curve 0, 50, 90, 100; last 2 evaluations' mean 95: 50 % (47.5) first at 200, 90 % (85.5) at 300;
    # the task's last logged step 450
    p = sh([PY, PHASES, root, "--base-phases", "--plateau", "2"])
    assert ("Phases from Base's learning (the mean over its 2 seed(s)): it first reaches 50 % of its last 2 "
            "evaluations' mean (95) at 200 and 90 % at 300.") in p.stdout
    assert "| diagnostic | method | (0, 200] | (200, 300] | (300, 450] |" in p.stdout
    rows = table_rows(p.stdout, "quadruped-walk")
    assert rows[("cap binds", "PEGrad")] == ["1", "0.5", "0.188"]
    assert rows[("return", "Base")] == ["25 [20, 30]", "90 [80, 100]", "100 [100, 100]"]
    p = sh([PY, PHASES, root, "--base-phases", "--phases", "0", "100"], check=False)
    assert p.returncode == 2 and "exclude each other" in p.stderr


@pytest.mark.skipif(not (REPO / "sac_pegrad.py").is_file(), reason="no sac_pegrad.py")
def test_phase_diagnostics_on_a_tiny_real_pegrad_and_base_run(tmp_path):
    root = tmp_path / "sw" / "cartpole-balance"
    common = ["--env", "cartpole-balance", "--arch", "mlp", "--hidden-dim", "16", "--batch-size", "32",
              "--buffer-size", "1000", "--total-timesteps", "400", "--learning-starts", "100", "--eval-every", "200",
              "--eval-episodes", "1", "--checkpoint-every", "0", "--log-every", "50", "--no-cuda", "--seed", "1"]
    sh([PY, REPO / "sac_pegrad.py", *common, "--diag-every", "10", "--run-dir", root / "pegrad" / "seed1"])
    sh([PY, REPO / "sac_lambda.py", *common, "--lam", "0", "--run-dir", root / "base" / "seed1"])
    p = sh([PY, PHASES, tmp_path / "sw", "--phases", "0", "200", "400"])
    rows = table_rows(p.stdout, "cartpole-balance")
    for name in ("return", "energy/step", "α", "Q_e rel. bias", "cap binds", "cos(g_R, ref)", "‖g_E⊥‖",
                 "E step moves L_R", "dL_R ratio, E/task"):
        cells = rows[(name, "PEGrad")]
        assert len(cells) == 2 and all(c != "–" for c in cells), (name, cells)
    assert all(c != "–" for c in rows[("α", "Base")]) and ("cap binds", "Base") not in rows
    cap = [float(c) for c in rows[("cap binds", "PEGrad")]]
    cos = [float(c) for c in rows[("cos(g_R, ref)", "PEGrad")]]
    assert all(0 <= x <= 1 for x in cap) and all(-1 <= x <= 1 for x in cos)
    assert "| cartpole-balance | PEGrad | 1 | 400 |" in p.stdout and p.stdout.count("| yes |") == 2


# ============================================================================ the protocol
ENERGY_FLAGS = ("--energy-loss", "--energy-units", "--projection", "--energy-grad", "--task-ref", "--energy-cap",
                "--second-moment")


def test_locomotion_conf_tunes_on_two_tasks_and_pins_every_energy_option(tmp_path):
    import shlex

    conf = REPO / "scripts" / "sweeps" / "cpu_locomotion.conf"
    p = sh(["bash", REPO / "scripts" / "sweep.sh", "--list", "--config", conf, "--root", tmp_path, "--python", "python",
            "--methods", "base,pegrad-ema-taskcap-vtask,pegrad-paper,pegrad-ema-taskcap-vtask-mean,"
                         "pegrad-ema-adam-taskcap-vtask"])
    cmds = {tuple(ln.split("\t")[0].split("/")[-3:]): shlex.split(ln.split("\t")[1]) for ln in p.stdout.splitlines()}
    assert {k[0] for k in cmds} == {"cheetah-run", "quadruped-walk"}  # hopper-stand, quadruped-run: confirmation only
    assert len(cmds) == 2 * 5 * 3
    for (task, method, seed), cmd in cmds.items():
        assert cmd[cmd.index("--total-timesteps") + 1] == "300000"
        i = cmd.index("--arch")
        assert cmd[i:i + 4] == ["--arch", "mlp", "--hidden-dim", "64"] and "--compile" in cmd
        assert cmd[cmd.index("--eval-every") + 1] == "10000" and cmd[cmd.index("--eval-episodes") + 1] == "10"
        if method == "base":
            assert cmd[1].endswith("sac_lambda.py") and cmd[cmd.index("--lam") + 1] == "0"
            continue
        assert cmd[1].endswith("sac_pegrad.py") and all(f in cmd for f in ENERGY_FLAGS), (method, cmd)
    paper = cmds[("cheetah-run", "pegrad-paper", "seed1")]
    assert [paper[paper.index(f) + 1] for f in ENERGY_FLAGS] == ["paper", "raw", "plain", "sample", "minibatch", "ref", "update"]
    default = cmds[("cheetah-run", "pegrad-ema-taskcap-vtask", "seed1")]
    assert [default[default.index(f) + 1] for f in ENERGY_FLAGS] == ["paper", "raw", "plain", "sample", "ema", "task", "task"]


# ============================================================================ critic_gradient_check.py
import critic_gradient_check as cgc  # noqa: E402


class _AnalyticCritics(torch.nn.Module):
    """Members 0, 1: Q_r = a . w and a . w + 1 (the twin's min is a . w); members 2, 3: the energy
    critic as the scripts store it, divided by the energy scale: sum gear |a| / scale, and 1 less."""

    def __init__(self, w, gear, scale):
        super().__init__()
        self.w, self.gear, self.scale = torch.as_tensor(w, dtype=torch.float32), torch.as_tensor(gear, dtype=torch.float32), scale

    def forward(self, obs, act):
        q_r = act @ self.w
        q_e = (act.abs() * self.gear).sum(-1) / self.scale
        return torch.stack([q_r, q_r + 1, q_e, q_e - 1])


def test_critic_gradient_check_finite_differences_match_cheetah_motor_energy():
    """cheetah-run's actuators are motors (force = ctrl): one step's energy is sum_m gear_m |a_m|
    exactly, so with a one-step horizon the finite difference of the energy is gear * sign(a); and
    the restored state makes both branches start where the policy left off (not a fresh reset)."""
    import envs

    env = envs.make_env("cheetah-run", seed=0)
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    for _ in range(20):
        env.step(rng.uniform(-1, 1, 6))
    state = envs.env_state(env)
    gear = env.unwrapped.physics.model.actuator_gear[:, 0].copy()
    act = np.array([0.5, -0.3, 0.7, -0.8, 0.2, -0.6])
    d_r, d_e = cgc.finite_differences(env, state, act, lambda o: np.zeros(6), eps=0.05, horizons=[1, 3], gamma=0.99)
    np.testing.assert_allclose(d_e[0], gear * np.sign(act), rtol=1e-6)
    # after the first step the policy acts the same on both branches (zero action: no force, no energy)
    np.testing.assert_allclose(d_e[1], gear * np.sign(act), rtol=1e-6)
    assert d_r.shape == (2, 6) and np.all(np.isfinite(d_r))
    # a branch from the saved state repeats exactly; from a reset it would not
    r, e = cgc.branch(env, state, act, lambda o: act, horizons=[10, 1], gamma=0.99)
    np.testing.assert_allclose(e, [e[0], (np.abs(act) * gear).sum()])  # in the order asked: H 10, then H 1
    np.testing.assert_allclose(e[0], (np.abs(act) * gear).sum() * (1 - 0.99 ** 10) / (1 - 0.99))
    assert np.array_equal(np.stack(cgc.branch(env, state, act, lambda o: act, horizons=[10, 1], gamma=0.99)), np.stack([r, e]))
    env.reset(seed=1)
    assert np.array_equal(np.stack(cgc.branch(env, state, act, lambda o: act, horizons=[10, 1], gamma=0.99)), np.stack([r, e]))


def test_critic_gradient_check_reads_the_critics_as_the_actor_does():
    """grad Q_r from the task twin's min; grad Q_e from the twin's max (--energy-twin max) in env
    units (the stored critic times the energy scale) or the twin's mean (--energy-twin mean)."""
    import sac_pegrad

    gear, w, scale = np.array([3.0, 2.0, 1.0]), np.array([0.1, -0.2, 0.3]), 4.0
    args = sac_pegrad.Args(arch="mlp", hidden_dim=8, cuda=False)
    agent = sac_pegrad.Learner(args, 5, 3, "cpu")
    agent.qf = _AnalyticCritics(w, gear, scale)
    act = np.array([0.4, -0.5, 0.6])
    g_r, g_e = cgc.critic_grads(sac_pegrad, args, agent, None, scale, np.zeros(5), act)
    np.testing.assert_allclose(g_r, w, rtol=1e-6)
    np.testing.assert_allclose(g_e, gear * np.sign(act), rtol=1e-6)
    args.energy_twin = "mean"
    np.testing.assert_allclose(cgc.critic_grads(sac_pegrad, args, agent, None, scale, np.zeros(5), act)[1],
                               gear * np.sign(act), rtol=1e-6)


def test_critic_gradient_check_end_to_end_and_its_errors(tmp_path):
    """A checkpoint as the scripts write it (the learner's parts, args, normaliser, energy scale):
    one state, a short horizon, a table row with finite cosines; bad input: one line, no traceback."""
    import dataclasses

    import sac_common
    import sac_pegrad

    torch.manual_seed(0)
    args = sac_pegrad.Args(env="cheetah-run", arch="mlp", hidden_dim=8, cuda=False)
    agent = sac_pegrad.Learner(args, 17, 6, "cpu")
    norm = sac_common.ObsNormalizer(17)
    ck = {**agent.state_dict(), "script": "sac_pegrad", "args": dataclasses.asdict(args), "obs_dim": 17, "act_dim": 6,
          "obs_rms": norm.state_dict(), "energy_scale": 2.5, "global_step": 1234}
    path = tmp_path / "last.pt"
    torch.save(ck, path)
    res = cgc.check(str(path), n_states=1, horizons=[1, 3], eps=0.05, seed=0)
    assert res["env"] == "cheetah-run" and res["step"] == 1234 and [r["horizon"] for r in res["rows"]] == [1, 3]
    row = res["rows"][0]
    assert all(np.isfinite(row[k]) and -1 <= row[k] <= 1 for k in ("cos_e", "floor_e", "energy_gain"))
    assert all(np.isnan(row[k]) or -1 <= row[k] <= 1 for k in ("cos_r", "floor_r", "cost"))  # nan: no reward yet
    assert row["ratio_e"] > 0 and (np.isnan(row["ratio_r"]) or row["ratio_r"] > 0)
    md = cgc.table([res], 0.05)
    assert "| cheetah-run | 1234 | 1 | 1 |" in md and "| cheetah-run | 1234 | 3 | 1 |" in md and md.count("\n| ") == 4 and md.splitlines()[2].count("|") == 17 == md.splitlines()[-1].count("|")
    # the stochastic continuation: common random numbers, so one step's motor energy is still exact
    sampled = cgc.check(str(path), n_states=1, horizons=[1, 3], eps=0.05, seed=0, continuation="sample")
    assert sampled["rows"][0]["cos_e"] == pytest.approx(row["cos_e"])  # H 1: the continuation plays no part
    assert "stochastic continuation" in cgc.table([sampled], 0.05, "sample")
    import envs

    env = envs.make_env("cheetah-run", seed=0)
    env.reset(seed=0)
    state, cont = envs.env_state(env), cgc.SampledContinuation(agent.actor, None, seed=3)
    a0 = np.zeros(6)
    first = np.stack(cgc.branch(env, state, a0, cont, [20], 0.99))
    assert np.array_equal(np.stack(cgc.branch(env, state, a0, cont, [20], 0.99)), first)  # reset: the same noise
    cont.seed = 4
    assert not np.array_equal(np.stack(cgc.branch(env, state, a0, cont, [20], 0.99)), first)
    p = sh([PY, REPO / "scripts" / "critic_gradient_check.py", tmp_path / "nothing"], check=False)
    assert p.returncode != 0 and p.stderr.strip().count("\n") == 0 and "no checkpoint at" in p.stderr
    (tmp_path / "bad.pt").write_bytes(b"not a checkpoint")
    p = sh([PY, REPO / "scripts" / "critic_gradient_check.py", tmp_path / "bad.pt"], check=False)
    assert p.returncode != 0 and p.stderr.strip().count("\n") == 0 and "cannot read" in p.stderr


def test_critic_gradient_check_refit_fits_a_known_q_and_reads_its_gradients(tmp_path):
    """--refit on a buffer whose every transition terminates with reward a . w: the TD target is the
    reward itself, so each fitted member is Q(s, a) = a . w and its action-gradient is w (the mean's
    and the twin's too); the members start from different initialisations. A checkpoint without a
    replay buffer, or --refit 1: one-line errors."""
    import dataclasses

    import sac_common
    import sac_pegrad

    torch.manual_seed(0)
    args = sac_pegrad.Args(env="cheetah-run", arch="mlp", hidden_dim=32, cuda=False)
    agent = sac_pegrad.Learner(args, 17, 6, "cpu")
    rng = np.random.default_rng(0)
    n, w = 2000, np.array([0.5, -0.4, 0.3, 0.0, 0.2, -0.6])
    obs, act = rng.standard_normal((n, 17)).astype(np.float32), rng.uniform(-1, 1, (n, 6)).astype(np.float32)
    buf = {"obs": obs, "next_obs": obs, "act": act, "rew": act @ w, "energy": np.zeros(n), "term": np.ones(n)}
    ens = cgc.refit_task_critics(sac_pegrad, args, agent, None, buf, k=3, steps=1500, seed=0)
    assert not torch.equal(ens.enc.net[0].weight[0], ens.enc.net[0].weight[1])
    with torch.no_grad():  # the value, not only its slope: a target that bootstrapped past term would add gamma V(s')
        q = ens(torch.as_tensor(obs[:200]), torch.as_tensor(act[:200]))
    assert q.shape == (3, 200) and float((q - torch.as_tensor(act[:200] @ w, dtype=torch.float32)).abs().mean()) < 0.05
    for s in range(5):
        g, q_mean = cgc.refit_grads(ens, None, obs[s], act[s])
        assert g.shape == (3, 6) and q_mean == pytest.approx(float(act[s] @ w), abs=0.1)
        assert all(cgc.cos(x, w) > 0.95 for x in g) and cgc.cos(g.mean(0), w) > 0.97
        assert cgc.cos(cgc.twin_min_grad(ens, None, obs[s], act[s]), w) > 0.95
    # a checkpoint without its buffer
    ck = {**agent.state_dict(), "script": "sac_pegrad", "args": dataclasses.asdict(args), "obs_dim": 17, "act_dim": 6,
          "obs_rms": sac_common.ObsNormalizer(17).state_dict(), "energy_scale": 1.0, "global_step": 10}
    torch.save(ck, tmp_path / "last.pt")
    p = sh([PY, REPO / "scripts" / "critic_gradient_check.py", tmp_path / "last.pt", "--states", "1", "--horizons", "1",
            "--refit", "2"], check=False)
    assert p.returncode != 0 and p.stderr.strip().count("\n") == 0 and "no replay buffer" in p.stderr
    p = sh([PY, REPO / "scripts" / "critic_gradient_check.py", tmp_path / "last.pt", "--refit", "1"], check=False)
    assert p.returncode != 0 and "K >= 2" in p.stderr
    # with the buffer: the refit table
    ck["buffer"] = {"pos": n, "size": n, **{k: torch.as_tensor(v, dtype=torch.float32).reshape(n, -1) for k, v in buf.items()}}
    torch.save(ck, tmp_path / "last.pt")
    res = cgc.check(str(tmp_path / "last.pt"), n_states=1, horizons=[1], eps=0.05, seed=0, refit=2, refit_steps=20)
    row = res["rows"][0]
    assert all(np.isnan(row[k]) or -1 <= row[k] <= 1 for k in ("refit_mean", "refit_twin", "refit_member"))
    assert np.isfinite(row["refit_q"]) and np.isfinite(row["saved_q"])
    md = cgc.table([res], 0.05)
    assert "Refit task critics" in md and "| cheetah-run | 1 | 2, 20 |" in md and md.splitlines()[-1].count("|") == 13


# ============================================================================ scripts/check_results.py
CHECK = REPO / "scripts" / "check_results.py"


def test_every_committed_results_table_is_what_plot_makes_of_its_runs_csv():
    """The check the locomotion issue names: each published table is remade from the published
    runs.csv beside it (no run dirs), with the options its own header states."""
    p = sh([PY, CHECK], check=False, timeout=600)
    assert p.returncode == 0, p.stdout + p.stderr
    assert "folder(s) remade from their runs.csv" in p.stdout


def test_check_results_reports_a_table_its_points_no_longer_make(tmp_path):
    src = REPO / "docs" / "results" / "cpu_locomotion" / "by_task" / "cheetah-run"
    good, moved, retarget = (tmp_path / n for n in ("good", "moved", "retarget"))
    for d in (good, moved, retarget):
        d.mkdir()
        for n in ("summary.md", "summary.csv", "runs.csv"):
            (d / n).write_bytes((src / n).read_bytes())
    # one evaluation return of one run moved: the published table is no longer what its points make
    with open(moved / "runs.csv", newline="") as f:
        rows = list(csv.reader(f))
    i = next(k for k, r in enumerate(rows) if r[1] == "base" and r[4] == "eval/return" and r[5] == "300000")
    rows[i][6] = str(float(rows[i][6]) + 50.0)
    with open(moved / "runs.csv", "w", newline="") as f:
        csv.writer(f).writerows(rows)
    # the header's target changed: the score card plot.py writes for that target differs
    md = (retarget / "summary.md").read_text(encoding="utf-8")
    (retarget / "summary.md").write_text(md.replace("energy ≤ 0.7×", "energy ≤ 0.8×"), encoding="utf-8")
    assert sh([PY, CHECK, good]).stdout.strip().endswith("all 1 folder(s) remade from their runs.csv")
    p = sh([PY, CHECK, tmp_path], check=False)
    assert p.returncode == 1
    bad = [ln for ln in p.stdout.splitlines() if "differ from plot.py" in ln]
    assert len(bad) == 2 and any(str(moved) in ln for ln in bad) and any(str(retarget) in ln for ln in bad), p.stdout
    assert "2 of 3 folder(s) differ" in p.stdout
