"""The documentation's numbers, links and sweep claims (scripts/check_docs_numbers.py); pure Python, ~1 s."""
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "scripts"))
import check_docs_numbers as cdn  # noqa: E402

SUMMARY = """Selected policy: **final**; energy: **per step** (Σ|τ|); mean over seeds [95 % bootstrap CI].

| task | method | seeds | return | energy | Δenergy vs ref | return vs ref |
| --- | --- | --- | --- | --- | --- | --- |
| ball_in_cup-catch | Base | 5 | 788.3 [437.9, 966.8] | 3.401 [1.59, 5.313] | ref | – |
| ball_in_cup-catch | PEGrad (ema-taskcap-vtask) | 5 | 960.1 [950, 969.3] | 1.43 [0.7045, 2.284] | -58.0 % | 1.22× |
| cartpole-balance | PEGrad (ema-taskcap-vtask) | 5 | 953 [919.7, 980.1] | 0.09287 [0.05959, 0.133] | -87.9 % | 1.06× |

Target: energy ≤ 0.6× and return ≥ 0.95× the reference's (means over seeds).

| method | tasks meeting the target | tasks using more energy than the reference | tasks |
| --- | --- | --- | --- |
| PEGrad (ema-taskcap-vtask) | 2 (ball_in_cup-catch, cartpole-balance) | 0  | 4 |
"""


@pytest.fixture
def site(tmp_path):
    res = tmp_path / "docs" / "results" / "x"
    res.mkdir(parents=True)
    (res / "summary.md").write_text(SUMMARY, encoding="utf-8")
    return tmp_path


def page(site, text):
    p = site / "README.md"
    p.write_text(text, encoding="utf-8")
    return p


def test_claims_parse_units_ranges_signs_and_pairs():
    nums, pairs = cdn.claims("| a | −58 % at 1.00–1.22×, 1.71 vs 3.74, **3 / 0**, 60k–100k, 5 seeds, s1 713 / 1.85, "
                             "`0.2` [x100](../results/x100/summary.md) |")
    assert nums == [("−58", "%"), ("1.00", "×"), ("1.22", "×"), ("1.71", ""), ("3.74", ""), ("1.85", "")]
    assert pairs == [(3, 0)]


def test_numbers_that_agree_with_the_cited_summary_pass(site):
    p = page(site, "| default | −58 % and −88 % energy at 1.22× and 1.06× return, 1.43 per step; "
                   "target **2 / 0** | [summary](docs/results/x/summary.md) |\n"
                   "A line that cites nothing is not checked: 9.99 % and 7 / 7.\n")
    assert cdn.check_numbers(p) == []


def test_a_number_the_summary_does_not_hold_is_reported(site):
    p = page(site, "| default | −60 % energy at 1.22× return | [summary](docs/results/x/summary.md) |\n"
                   "| default | +58 % energy, 1.3× return, 1.430 per step | [summary](docs/results/x/summary.md) |\n")
    src = site / "docs/results/x/summary.md"
    errors = [e.split(": ", 1)[1] for e in cdn.check_numbers(p)]
    assert errors == [f"−60% is in none of {src}",
                      f"58% is in none of {src}",     # the sign counts
                      f"1.3× is in none of {src}"]    # 1.22 rounds to 1.2, not 1.3; 1.430 is the summary's 1.43


def test_a_score_pair_that_is_no_score_card_row_is_reported(site):
    p = page(site, "| default | target met on 3 of 4: **3 / 0** | [summary](docs/results/x/summary.md) |\n")
    errors = cdn.check_numbers(p)
    assert len(errors) == 1 and "score 3 / 0 is no score card row" in errors[0], errors


def test_a_tables_rows_are_checked_against_its_caption(site):
    """A table takes the results files the paragraph above it links; a later paragraph does not."""
    p = page(site, "The default against Base ([summary](docs/results/x/summary.md)):\n\n"
                   "| task | return | Δenergy |\n| --- | --- | --- |\n"
                   "| ball_in_cup | 1.22× | −58.0 % |\n| balance | 1.06× | −80.0 % |\n\n"
                   "A new paragraph: 9.99 % is not checked.\n\n| x | 7.77× |\n")
    errors = cdn.check_numbers(p)
    assert len(errors) == 1 and ":6: −80.0% is in none of" in errors[0], errors


def test_the_command_line_exits_1_on_a_mismatch(site):
    p = page(site, "| default | −60 % | [summary](docs/results/x/summary.md) |\n")
    r = subprocess.run([sys.executable, REPO / "scripts" / "check_docs_numbers.py", "--no-links", p],
                       capture_output=True, text=True)
    assert r.returncode == 1 and "−60% is in none of" in r.stdout, r.stdout + r.stderr


def test_link_check_reports_missing_files_and_anchors(site):
    (site / "docs" / "a.md").write_text("# Title\n\n## The α section (one)\n\ntext\n", encoding="utf-8")
    p = page(site, "[ok](docs/a.md) [ok](docs/a.md#the-α-section-one) [ok](#intro) ![fig](docs/results/x/summary.md)\n"
                   "[bad](docs/b.md) [bad](docs/a.md#nope) [web](https://example.org/x.md)\n"
                   "```\n[in code](nowhere.md)\n```\n# Intro\n")
    errors = cdn.check_links([p])
    assert len(errors) == 2, errors
    assert "docs/b.md: no such file" in errors[0] and "no heading with anchor #nope" in errors[1]


def test_the_real_readme_numbers_and_every_docs_link_agree():
    """README.md's numbers against the results files each line cites; the links of README.md and docs/*.md."""
    errors = cdn.check_numbers(REPO / "README.md") + cdn.check_links(cdn.default_link_pages())
    assert errors == [], "\n".join(errors)


def test_the_fidelity_pages_numbers_agree_with_their_results():
    pages = [REPO / "docs" / "cpu_fidelity.md", REPO / "docs" / "results" / "cpu_fidelity" / "README.md",
             REPO / "docs" / "results" / "cpu_locomotion" / "forms.md", REPO / "docs" / "results" / "cpu_locomotion" / "README.md"]
    errors = [e for p in pages for e in cdn.check_numbers(p)] + cdn.check_links(pages[1:])
    assert errors == [], "\n".join(errors)


def test_readme_keeps_the_two_commands_and_one_page():
    lines = (REPO / "README.md").read_text(encoding="utf-8").splitlines()
    head = "\n".join(lines[:12])
    assert "pip install -r requirements.txt && python sac_pegrad.py --env dog-run" in head
    assert "pip install -r requirements-dev.txt && python -m pytest -q tests" in head
    assert "python -m pytest -q tests" in (REPO / ".ci" / "run").read_text()
    assert len(lines) <= 200
    assert len((REPO / "docs" / "cpu_fidelity.md").read_text(encoding="utf-8").splitlines()) <= 350


@pytest.mark.parametrize("conf, n_tasks", [("paper_dmc.conf", 6), ("paper_h1.conf", 4)])
def test_paper_sweeps_run_the_default_next_to_the_pinned_paper_form(conf, n_tasks, tmp_path):
    p = subprocess.run(["bash", REPO / "scripts" / "sweep.sh", "--list", "--config", REPO / "scripts" / "sweeps" / conf,
                        "--root", tmp_path, "--seeds", "1", "--python", "python"], capture_output=True, text=True)
    assert p.returncode == 0, p.stderr
    cmds = {ln.split("\t")[0].split("/")[-2]: shlex.split(ln.split("\t")[1]) for ln in p.stdout.splitlines()}
    assert len(p.stdout.splitlines()) == n_tasks * 8  # base, 4 lambdas, pcgrad-paper, pegrad-paper, pegrad
    paper, default = cmds["pegrad-paper"], cmds["pegrad"]
    i = paper.index("--energy-loss")
    assert paper[i:i + 14] == ["--energy-loss", "paper", "--energy-units", "raw", "--projection", "plain",
                               "--energy-grad", "sample", "--task-ref", "minibatch", "--energy-cap", "ref",
                               "--second-moment", "update"]
    assert default[1].endswith("sac_pegrad.py") and not any(a.startswith("--energy") or a in (
        "--projection", "--task-ref", "--second-moment") for a in default)  # the scripts' default, unpinned
    d = subprocess.run(["bash", REPO / "scripts" / "sweep.sh", "--dry-run", "--config", REPO / "scripts" / "sweeps" / conf,
                        "--root", tmp_path], capture_output=True, text=True)
    assert d.returncode == 0 and len(d.stdout.splitlines()) == n_tasks * 8 * 3, d.stderr


def test_sac_pegrad_help_names_the_defaults_flags_and_evidence():
    """`sac_pegrad.py --help` opens with the energy defaults, the page that measures them, and the flags
    of Algorithm 1 as written; the flags it names are the ones the script runs with."""
    import re

    import sac_pegrad
    p = subprocess.run([sys.executable, REPO / "sac_pegrad.py", "--help"], capture_output=True, text=True, cwd=REPO)
    assert p.returncode == 0, p.stderr
    head = " ".join(p.stdout.split("options")[0].split())
    defaults = re.search(r"energy defaults \(([^,]*),", head).group(1)
    paper = re.search(r"Algorithm 1 as written: ([^.]*)\.", head).group(1)
    pairs = lambda s: dict(re.findall(r"--([a-z-]+) ([a-z+]+)", s))  # noqa: E731
    assert pairs(defaults) == {f.replace("_", "-"): getattr(sac_pegrad.Args, f) for f in
                               ("task_ref", "energy_cap", "second_moment")}
    assert pairs(paper) == {k.replace("_", "-"): v for k, v in sac_pegrad.Args.FORMER_DEFAULTS.items()}
    page = re.search(r"(docs/[\w/]+\.md)", head).group(1)
    assert (REPO / page).is_file() and "### Locomotion" in (REPO / page).read_text(encoding="utf-8")
