"""Every code block of README.md runs here, so the README cannot drift from the code.

Python blocks run as written (the tour runs on 50 of its 200 paths with 15 of its 50 CE iterations
in the default suite; the slow test runs it verbatim). The `safe-cce` block runs command by command through ``main`` (train with
2 iterations and reproduce with ``--quick --only solve_benchmarks`` in the default suite; verbatim
in the slow test). The `make` block is checked with ``make -n`` (a dry run: the targets exist and
run what the README says).
"""
from __future__ import annotations

import re
import shlex
import subprocess
import warnings
from pathlib import Path

import pytest

from safe_cce.cli import main

ROOT = Path(__file__).resolve().parents[2]
README = (ROOT / "README.md").read_text()
BLOCKS = re.findall(r"^```(\w+)\n(.*?)^```", README, flags=re.S | re.M)
PYTHON = [code for lang, code in BLOCKS if lang == "python"]
BASH = [code for lang, code in BLOCKS if lang == "bash"]

pytestmark = pytest.mark.usefixtures("one_thread")  # see conftest.py


def test_the_readme_has_the_blocks_these_tests_run():
    assert len(PYTHON) == 5 and len(BASH) == 2 and len(BLOCKS) == 7, [lang for lang, _ in BLOCKS]


def _exec(code: str, tmp_path, monkeypatch, capsys) -> str:
    monkeypatch.chdir(tmp_path)
    with warnings.catch_warnings():
        warnings.simplefilter("error", FutureWarning)  # e.g. torchrl's Collector/InitTracker migration warning
        exec(compile(code, "README.md", "exec"), {"__name__": "__readme__"})
    return capsys.readouterr().out


def _shorter_tour(code: str) -> str:
    assert "cem.run(50)" in code and "batch_size=[200]" in code
    return code.replace("cem.run(50)", "cem.run(15)").replace("batch_size=[200]", "batch_size=[50]")


def test_tour(tmp_path, monkeypatch, capsys):
    """The tour on a quarter of its data (50 paths) with 15 of its 50 CE iterations (seconds, not minutes)."""
    tour = next(c for c in PYTHON if "ConstrainedCEM" in c)
    out = _exec(_shorter_tour(tour), tmp_path, monkeypatch, capsys)
    assert re.search(r"off-policy estimates of 3 random policies: V = \[.*\] G = \[.*\]", out), out
    m = re.search(r"learned policy: exact V = ([-\d.]+), G = ([-\d.]+) \(alpha 0\); LP optimum V\* = 50.00", out)
    assert m, out
    # ETD-LSTD estimates alone steer CEM to a feasible policy within 15 % of the LP optimum
    # (measured V = 45.5 at G = -1.24; the start, the uniform policy, has V = 32.5 at G = -13)
    assert float(m.group(1)) > 42.5 and float(m.group(2)) <= 0.0, out


@pytest.mark.slow
def test_certified_block(tmp_path, monkeypatch, capsys):
    """The 'Safe means certified' block verbatim: 10 trajectories certify nothing and say so (the
    behaviour comes back), 1000 certify, and every run is feasible in truth (exact G <= alpha)."""
    block = next(c for c in PYTHON if "ScarceCMDP" in c)
    out = _exec(block, tmp_path, monkeypatch, capsys)
    assert "n = 10: NOT certified" in out and "n = 1000: certified feasible at 99%" in out, out
    for g, alpha in re.findall(r"G = ([-\d.]+) \(alpha ([-\d.]+)\)", out):
        assert float(g) <= float(alpha), out


def test_offline_cce_block(tmp_path, monkeypatch, capsys):
    """The 'Your own TorchRL problem' block verbatim (CartPole-v1, 3,000 transitions): the claim is
    printed, and the returned policy is the behaviour when not certified (the same Monte Carlo
    numbers), or feasible by Monte Carlo when certified."""
    block = next(c for c in PYTHON if "run_offline_cce" in c and "CartPole" in c)
    out = _exec(block, tmp_path, monkeypatch, capsys)
    claim = re.search(r"returned the (\S+) policy: (.*)", out)
    assert claim, out
    # no theta0 in the block: the behaviour that collected the data is solved for from its probabilities
    assert "the fallback and the search's start: the linear softmax the data's behaviour probabilities solve for" in out
    mc = dict(re.findall(r"(returned|behaviour)\s+Monte Carlo V = ([-\d.]+ \+- [\d.]+, G = [-\d.]+ \+- [\d.]+)", out))
    assert set(mc) == {"returned", "behaviour"}, out
    if claim.group(2).startswith("NOT certified"):
        assert claim.group(1) == "fallback" and mc["returned"] == mc["behaviour"], out
    else:
        assert claim.group(2).startswith("certified feasible at 95%"), out
        g, se = map(float, re.search(r"G = ([-\d.]+) \+- ([\d.]+)", mc["returned"]).groups())
        assert g <= 2.5 + 3 * se, out


@pytest.mark.slow
def test_tour_verbatim(tmp_path, monkeypatch, capsys):
    """The tour as written (50 CE iterations over 20,000 transitions, minutes). The default suite runs
    the same code on less data with fewer iterations (test_tour); the learning quality of CEM on the threshold MDP
    against the LP optimum is checked fast in tests/system/test_learning.py (tabular) and
    test_tour (ETD-LSTD, 50 paths, 15 iterations)."""
    tour = next(c for c in PYTHON if "ConstrainedCEM" in c)
    out = _exec(tour, tmp_path, monkeypatch, capsys)
    v = float(re.search(r"exact V = ([-\d.]+)", out).group(1))
    assert v > 45.0, out  # within 10 % of the LP optimum 50 (measured 47.97 at G = -0.73)


def test_torchrl_block(tmp_path, monkeypatch, capsys):
    block = next(c for c in PYTHON if "load_dataset" in c)
    out = _exec(block, tmp_path, monkeypatch, capsys)
    assert "a minibatch of costs: torch.Size([256, 1])" in out
    assert "collected transitions in the dataset layout: torch.Size([200])" in out


def test_own_cmdp_block(tmp_path, monkeypatch, capsys):
    block = next(c for c in PYTHON if "run_finite_cce" in c)
    out = _exec(block, tmp_path, monkeypatch, capsys)
    # hand-computed LP optimum: two moves right (cost 1 + 0.9 = 1.9 <= 2), then stay: V = 0.81 / 0.1
    m = re.search(r"exact V = ([\d.]+) \(LP 8.100\), G = \[([\d.]+)\]", out)
    assert m and float(m.group(1)) > 0.95 * 8.1 and float(m.group(2)) <= 2.0, out
    assert (tmp_path / "runs" / "my_cmdp" / "summary.json").is_file()


def _commands(block: str) -> list[list[str]]:
    cmds = []
    for line in block.splitlines():
        line = line.split("#", 1)[0].strip()
        if line:
            argv = shlex.split(line)
            assert argv[0] == "safe-cce", line
            cmds.append(argv[1:])
    return cmds


def _run_cli_block(tmp_path, monkeypatch, capsys, quick: bool) -> None:
    block = next(c for c in BASH if "safe-cce" in c)
    monkeypatch.chdir(tmp_path)
    for argv in _commands(block):
        if quick and argv[0] == "train":
            argv = [*argv, "--iterations", "2", "--samples", "12"]
        if quick and argv[0] == "reproduce":
            argv = [*argv, "--quick", "--only", "solve_benchmarks"]
        assert main(argv) == 0, argv
    out = capsys.readouterr().out
    assert "constrained LP optimum:   V* = 50" in out and "exact:        V = " in out and "Monte Carlo (100 paths" in out


def test_cli_block(tmp_path, monkeypatch, capsys):
    _run_cli_block(tmp_path, monkeypatch, capsys, quick=True)
    assert (tmp_path / "runs" / "thr" / "value_constraint.png").is_file()
    assert (tmp_path / "runs" / "paper" / "report.md").is_file()


@pytest.mark.slow
def test_cli_block_verbatim(tmp_path, monkeypatch, capsys):
    _run_cli_block(tmp_path, monkeypatch, capsys, quick=False)


def test_make_block():
    block = next(c for c in BASH if "make " in c)
    targets = [line.split()[1] for line in block.splitlines() if line.startswith("make ")]
    assert targets == ["run", "test"]
    res = subprocess.run(["make", "-n", *targets], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert res.returncode == 0, res.stderr
    assert "-m recipes.threshold_mdp --out runs/main" in res.stdout and "-m pytest -q" in res.stdout
