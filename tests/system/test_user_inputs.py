"""What a new user sees for every input of the commands and recipes (issue 15): exit status,
one message line without a traceback, nothing half-written; and the outputs they look at
(defaults in --help, checkpoints that say what differs, figures, quiet logs)."""
from __future__ import annotations

import argparse
import importlib
import json
import math
import sys
from pathlib import Path

import pytest
import torch

import safe_cce_envs as envs
from safe_cce import reproduce
from safe_cce.trainers.checkpoint import load_checkpoint, save_checkpoint
from safe_cce.cli import main, run

SMALL = ["--samples", "12", "--data-steps", "300", "--data-envs", "1", "--no-progress"]
pytestmark = pytest.mark.usefixtures("one_thread")  # see conftest.py


def user_error(argv, capsys, status: int = 1) -> str:
    """Run the CLI, expect ``status`` (1 error, 2 usage error) and one message line; return it."""
    capsys.readouterr()
    assert main(argv) == status
    captured = capsys.readouterr()
    err = captured.err.strip()
    assert "Traceback" not in err and "Traceback" not in captured.out
    if status == 1:
        assert err.startswith("safe-cce: error: ") and "\n" not in err, err
        return err
    assert err.startswith("usage: safe-cce"), err
    last = err.splitlines()[-1]
    assert last.startswith("safe-cce") and ": error: " in last, err
    return last


def train(out, *extra):
    return ["train", "cce", "threshold_mdp", "--out", str(out), "--iterations", "1", *SMALL, *extra]


# ----------------------------------------------------------------------------- item 1: reproduce
class _Parsed(Exception):
    pass


@pytest.mark.parametrize("recipe", [r.name for r in reproduce.RECIPES])
def test_every_recipes_quick_arguments_parse(recipe, tmp_path, monkeypatch):
    """`reproduce --quick` hands each recipe arguments its parser accepts (Fig. 8 got --iterations)."""
    def stop(self, args=None, namespace=None):
        ns = argparse.ArgumentParser.parse_known_args(self, args, namespace)
        if ns[1]:
            self.error(f"unrecognized arguments: {' '.join(ns[1])}")
        raise _Parsed(ns[0])

    rec = next(r for r in reproduce.RECIPES if r.name == recipe)
    module = importlib.import_module(f"safe_cce.figures.{recipe}")
    argv = ["--out", str(tmp_path / recipe), *getattr(module, "QUICK_ARGS", rec.quick or ())]
    monkeypatch.setattr(argparse.ArgumentParser, "parse_args", stop)
    with pytest.raises(_Parsed):
        module.main(argv)


def test_reproduce_quick_fig8_runs(tmp_path):
    out = tmp_path / "rep"
    assert main(["reproduce", "--out", str(out), "--quick", "--only", "random_mdp_comparison"]) == 0
    res = json.loads((out / "reproduce.json").read_text())
    assert res["failed"] == [] and res["recipes"]["random_mdp_comparison"]["status"] == "ok"
    assert "Off-Pol-CCE: V = " in (out / "report.md").read_text()


@pytest.mark.slow
def test_reproduce_quick_every_recipe(tmp_path):
    assert main(["reproduce", "--out", str(tmp_path / "rep"), "--quick"]) == 0


# ----------------------------------------------------------------------------- item 3: tracebacks
@pytest.mark.parametrize("device, words", [("gpu0", "unknown device 'gpu0'; use cpu, cuda"),
                                            ("cuda:99", "device 'cuda:99'")])
def test_bad_device(device, words, tmp_path, capsys):
    if device.startswith("cuda") and not torch.cuda.is_available():
        words = "device 'cuda:99': this torch build has no CUDA" if torch.version.cuda is None else \
            "device 'cuda:99': no CUDA GPU is visible"
    assert words in user_error(train(tmp_path / "r", "--device", device), capsys, 1)  # not a usage error
    assert not (tmp_path / "r").exists()


@pytest.mark.skipif(torch.cuda.is_available(), reason="needs a machine without CUDA")
def test_cuda_on_a_cpu_machine(tmp_path, capsys):
    assert "device 'cuda'" in user_error(train(tmp_path / "r", "--device", "cuda"), capsys, 1)


@pytest.mark.parametrize("argv", [
    lambda f: ["train", "cce", "threshold_mdp", "--out", str(f / "run"), "--iterations", "1", *SMALL],
    lambda f: ["collect", "threshold_mdp", "--steps", "10", "--out", str(f / "data")],
    lambda f: ["solve", "threshold_mdp", "--out", str(f / "optima")],
    lambda f: ["reproduce", "--out", str(f / "rep"), "--quick"],
], ids=["train", "collect", "solve", "reproduce"])
def test_out_under_a_file(argv, tmp_path, capsys):
    blocker = tmp_path / "a_file"
    blocker.write_text("x")
    err = user_error(argv(blocker), capsys, 1)  # a folder that does not fit is no usage error
    assert f"{blocker} is a file, not a folder; choose another --out" in err
    assert blocker.read_text() == "x"


def test_out_is_a_file(tmp_path, capsys):
    f = tmp_path / "f"
    f.write_text("x")
    assert f"--out {f} is a file, not a folder" in user_error(["collect", "threshold_mdp", "--steps", "5", "--out",
                                                              str(f)], capsys, 1)


def test_too_many_samples_is_refused_before_collecting(tmp_path, capsys):
    err = user_error(train(tmp_path / "r", "--samples", "10000000"), capsys)
    assert "--samples 10000000 needs at least" in err and "use fewer samples" in err
    assert not (tmp_path / "r" / "dataset").exists()


def test_too_much_data_is_refused(tmp_path, capsys):
    err = user_error(["collect", "threshold_mdp", "--steps", "100000000", "--envs", "1000", "--out",
                      str(tmp_path / "d")], capsys)
    assert "transitions need at least" in err and not (tmp_path / "d").exists()


# ----------------------------------------------------------------------------- item 4: silent acceptance
@pytest.mark.parametrize("flag, value, words", [
    ("--iterations", "0", "argument --iterations: must be an integer >= 1, got 0"),
    ("--iterations", "-3", "argument --iterations: must be an integer >= 1, got -3"),
    ("--samples", "1", "argument --samples: must be an integer > 10 (Algorithm 1 of the paper), got 1"),
    ("--elite-fraction", "0", "argument --elite-fraction: must be in (0, 1], got 0.0"),
    ("--elite-fraction", "1.5", "argument --elite-fraction: must be in (0, 1], got 1.5"),
    ("--gamma", "1", "argument --gamma: must be in [0, 1), got 1.0"),
    ("--lam", "2", "argument --lam: must be in [0, 1], got 2.0"),
    ("--pt", "0", "argument --pt: must be in (0, 1), got 0.0"),
    ("--smoothing", "0", "argument --smoothing: must be in (0, 1], got 0.0"),
    ("--temperature", "0", "argument --temperature: must be > 0, got 0.0"),
    ("--init-std", "-1", "argument --init-std: must be > 0, got -1.0"),
    ("--bootstrap", "1", "argument --bootstrap: must be 0 (off) or at least 2 replicates, got 1"),
    ("--data-steps", "0", "argument --data-steps: must be an integer >= 1, got 0"),
    ("--seed", "-1", "argument --seed: must be an integer >= 0, got -1"),
    ("--ridge", "nan", "argument --ridge: must be a finite number >= 0, got nan"),
    ("--margin", "-5", "argument --margin: must be >= 0, got -5.0: a negative margin would select against alpha + 5"),
])
def test_out_of_range_train_flags(flag, value, words, tmp_path, capsys):
    assert words in user_error(train(tmp_path / "r", flag, value), capsys, 2)
    assert not (tmp_path / "r").exists()  # nothing half-written


@pytest.mark.parametrize("argv, words", [
    (["collect", "threshold_mdp", "--steps", "10", "--envs", "0"], "argument --envs: must be an integer >= 1, got 0"),
    (["collect", "threshold_mdp", "--steps", "10", "--horizon", "0"], "argument --horizon: must be an integer >= 1"),
    (["evaluate", "p.pt", "--episodes", "0"], "argument --episodes: must be an integer >= 1, got 0"),
    (["evaluate", "p.pt", "--steps", "-2"], "argument --steps: must be an integer >= 1, got -2"),
    (["train", "cac", "random_mdp", "--replicas", "0"], "argument --replicas: must be an integer >= 1, got 0"),
    (["train", "cac", "random_mdp", "--perturbation", "0"], "argument --perturbation: must be > 0, got 0.0"),
    (["train", "cac", "random_mdp", "--steps-per-iteration", "0"], "argument --steps-per-iteration: must be an"),
])
def test_out_of_range_flags_of_the_other_commands(argv, words, tmp_path, capsys):
    extra = ["--out", str(tmp_path / "o")] if argv[0] in ("collect", "train") else []
    assert words in user_error([*argv, *extra], capsys, 2)


@pytest.mark.parametrize("arg, words", [
    ("num_states=10.5", "benchmark 'threshold_mdp': num_states must be an integer, got 10.5"),
    ("num_states=abc", "benchmark 'threshold_mdp': num_states must be an integer, got 'abc'"),
    ("gamma=1.5", "gamma must be in [0, 1), got 1.5"),
    ("one_hot=3", "benchmark 'threshold_mdp': one_hot must be true or false, got 3"),
])
def test_env_argument_of_the_wrong_type(arg, words, capsys):
    assert words in user_error(["solve", "threshold_mdp", "--env-arg", arg], capsys)


def test_a_negative_margin_in_a_config_file_is_refused_too(tmp_path, capsys):
    cfg = tmp_path / "c.json"
    cfg.write_text(json.dumps({"margin": -1.0}))
    err = user_error(train(tmp_path / "r", "--config", str(cfg)), capsys)
    assert "margin must be >= 0, got -1.0" in err and not (tmp_path / "r").exists()


@pytest.mark.parametrize("content, words", [({"samples": 0}, "samples must be an integer > 10 (Algorithm 1 of the paper), got 0"),
                                            ({"samples": 12.5}, "samples must be an integer > 10 (Algorithm 1 of the paper), got 12.5"),
                                            ({"device": "gpu0"}, "unknown device 'gpu0'")])
def test_bad_values_in_a_config_file(content, words, tmp_path, capsys):
    cfg = tmp_path / "c.json"
    cfg.write_text(json.dumps(content))
    assert words in user_error(["train", "cce", "threshold_mdp", "--out", str(tmp_path / "r"), "--config", str(cfg)],
                               capsys)


def test_config_file_that_is_a_folder(tmp_path, capsys):
    assert "is a folder; pass a JSON file" in user_error(
        ["train", "cce", "threshold_mdp", "--out", str(tmp_path / "r"), "--config", str(tmp_path)], capsys)


def test_resume_of_a_missing_run(tmp_path, capsys):
    err = user_error(train(tmp_path / "typo", "--resume"), capsys, 1)
    assert "--resume: " in err and "does not exist, so there is no run to continue" in err
    (tmp_path / "empty").mkdir()
    err = user_error(train(tmp_path / "empty", "--resume"), capsys)
    assert "holds no checkpoint.pt, so there is no run to continue; check --out, or drop --resume" in err
    assert not (tmp_path / "typo").exists()


def test_dataset_that_is_not_a_dataset(tmp_path, capsys):
    assert "is not a dataset folder (safe_cce_dataset.json is missing)" in user_error(
        train(tmp_path / "r", "--dataset", str(tmp_path)), capsys, 1)


def test_lp_mixture_behaviour_needs_a_finite_benchmark(tmp_path, capsys):
    assert "--behaviour lp-mixture needs a finite benchmark" in user_error(
        ["collect", "vehicle", "--steps", "5", "--behaviour", "lp-mixture", "--out", str(tmp_path / "d")], capsys)


@pytest.mark.parametrize("argv, words", [
    (["recipes.threshold_mdp", "--iterations", "0"], "argument --iterations: must be an integer >= 1, got 0"),
    (["recipes.chain_walk", "--margin", "-1"], "argument --margin: must be >= 0"),
    (["recipes.random_mdp_comparison", "--cac-steps", "0"], "argument --cac-steps: must be an integer >= 1"),
    (["recipes.threshold_mdp", "--out", ""], "argument --out: must name a folder, got ''"),
])
def test_recipe_flags_are_checked_too(argv, words, capsys):
    module = importlib.import_module(argv[0])
    with pytest.raises(SystemExit) as exc:
        module.main(argv[1:])
    assert exc.value.code == 2
    assert words in capsys.readouterr().err.strip().splitlines()[-1]


@pytest.mark.parametrize("argv, words", [
    (["recipes.random_mdp", "--device", "gpu0"], "unknown device 'gpu0'"),
    (["recipes.threshold_mdp", "--resume", "--out", "nowhere/x"], "--resume: nowhere/x does not exist"),
])
def test_recipe_folders_and_devices_are_errors_not_usage(argv, words):
    # the recipe's script() turns these into one line and exit status 1 (tests/system: a recipe in a subprocess)
    with pytest.raises(ValueError, match=words.replace("(", r"\(")):
        importlib.import_module(argv[0]).main(argv[1:])


# ----------------------------------------------------------------------------- item 5: checkpoints
@pytest.fixture
def run_dir(tmp_path):
    out = tmp_path / "r"
    assert main(train(out)) == 0
    return out


def _edit_checkpoint(out: Path, edit) -> None:
    state = load_checkpoint(out / "checkpoint.pt")
    edit(state)
    save_checkpoint(state, out / "checkpoint.pt")


def test_checkpoint_records_its_format_and_algorithm(run_dir):
    state = load_checkpoint(run_dir / "checkpoint.pt")
    assert state["format_version"] == 1 and state["algorithm"] == "cce"


def test_checkpoint_with_an_extra_setting_names_it(run_dir, capsys):
    _edit_checkpoint(run_dir, lambda s: s["config"].update(renamed_field=3))
    err = user_error(train(run_dir, "--resume"), capsys)
    assert "different configuration than the checkpoint: renamed_field: checkpoint 3 -> now (absent)" in err


def test_checkpoint_missing_a_trainer_field(run_dir, capsys):
    _edit_checkpoint(run_dir, lambda s: s["trainer"].pop("generator"))
    err = user_error(train(run_dir, "--resume"), capsys)
    assert "the trainer state does not fit this ConstrainedCEM (missing ['generator'], unexpected nothing)" in err


def test_checkpoint_of_a_newer_format(run_dir, capsys):
    _edit_checkpoint(run_dir, lambda s: s.update(format_version=99))
    assert "was written by a newer safe_cce (checkpoint format 99" in user_error(train(run_dir, "--resume"), capsys)


def test_an_old_checkpoint_without_format_still_resumes(run_dir):
    def strip(s):
        del s["format_version"], s["algorithm"]
    _edit_checkpoint(run_dir, strip)
    assert main([*train(run_dir, "--resume")[:6], "2", *SMALL, "--resume"]) == 0


def test_resuming_a_cac_run_with_train_cce(tmp_path, capsys):
    out = tmp_path / "cac"
    base = ["--env-arg", "num_states=12", "--env-arg", "num_actions=3", "--no-progress"]
    assert main(["train", "cac", "random_mdp", "--out", str(out), "--iterations", "1", "--steps-per-iteration", "20",
                 *base]) == 0
    err = user_error(["train", "cce", "random_mdp", "--out", str(out), "--iterations", "2", "--resume", *base], capsys)
    assert "holds a cac run, not a cce one: resume it with `safe-cce train cac`" in err


# ----------------------------------------------------------------------------- item 6: defaults
def test_train_help_shows_defaults(capsys):
    assert main(["train", "cce", "--help"]) == 0
    out = " ".join(capsys.readouterr().out.split())
    assert ("--samples SAMPLES policy samples per CE iteration n_j (default: 100; chain_walk 800, random_mdp 400, "
            "scarce_cmdp 400)") in out
    assert "(default: the benchmark's: chain_walk 8.0, random_mdp -0.5, scarce_cmdp per seed, threshold_mdp 0.0)" in out
    assert main(["train", "cac", "--help"]) == 0
    out = " ".join(capsys.readouterr().out.split())
    assert "--steps-per-iteration STEPS_PER_ITERATION env steps per iteration (default: 1000)" in out


def test_presets_are_the_recipes_training_defaults():
    from safe_cce.pipelines.presets import CCE_PRESETS

    for name, preset in CCE_PRESETS.items():
        recipe = importlib.import_module(f"safe_cce.figures.{name}").DEFAULTS
        assert preset == {k: v for k, v in recipe.items() if k not in ("alpha", "gamma")}, name


def test_solve_and_train_report_one_optimum(tmp_path):
    solved = run(["solve", "random_mdp"])
    trained = run(["train", "cce", "random_mdp", "--out", str(tmp_path / "r"), "--iterations", "1", *SMALL])
    assert trained["thresholds"] == solved["thresholds"] == [envs.make("random_mdp").thresholds.item()]
    assert trained["lp_value"] == pytest.approx(solved["constrained"]["value"])


# ----------------------------------------------------------------------------- item 7: noise
def test_no_torchrl_info_lines_or_colour_codes(tmp_path, capfd):
    assert main(["collect", "threshold_mdp", "--steps", "20", "--out", str(tmp_path / "d"), "--no-progress"]) == 0
    assert main(train(tmp_path / "r", "--dataset", str(tmp_path / "d"))) == 0
    captured = capfd.readouterr()
    for text in (captured.out, captured.err):
        assert "Initialized" not in text and "\x1b[" not in text


# ----------------------------------------------------------------------------- item 8: figures
def _capture_figures(monkeypatch) -> list:
    import matplotlib.pyplot as plt

    figs, close = [], plt.close
    monkeypatch.setattr(plt, "close", lambda fig=None: figs.append(fig))
    return figs


def test_iteration_ticks_are_integers(tmp_path, monkeypatch):
    from safe_cce.utils.plotting import plot_curves, value_constraint_panels

    figs = _capture_figures(monkeypatch)
    rows = [{"iteration": i, "exact_value": float(i), "exact_constraint_0": 0.0, "estimated_value": 0.0,
             "estimated_constraint_0": 0.0} for i in (1, 2)]
    plot_curves(tmp_path / "c.png", value_constraint_panels({"run": rows}, 0.0, 1.0))
    for ax in figs[0].axes:
        ticks = [t for t in ax.get_xticks() if ax.get_xlim()[0] <= t <= ax.get_xlim()[1]]
        assert ticks and all(t == round(t) for t in ticks), ticks


def test_runs_of_different_lengths_share_one_figure(tmp_path, monkeypatch):
    """Fig. 6 puts the 200-iteration tabular run beside 100-iteration ETD/PTD runs (reproduce once
    failed on it): each curve is drawn over its own iterations."""
    from safe_cce.utils.plotting import plot_curves, value_constraint_panels

    figs = _capture_figures(monkeypatch)
    rows = lambda n: [{"iteration": i + 1, "exact_value": float(i), "exact_constraint_0": 0.0} for i in range(n)]  # noqa: E731
    plot_curves(tmp_path / "c.png", value_constraint_panels({"long": rows(20), "short": rows(10)}, 0.0, 1.0,
                                                            exact_only=True))
    lines = {line.get_label(): line for line in figs[0].axes[0].get_lines()}
    assert len(lines["long (exact)"].get_xdata()) == 20 and len(lines["short (exact)"].get_xdata()) == 10


def test_visit_bars_show_the_visited_states(tmp_path, monkeypatch):
    from safe_cce.utils.plotting import plot_visits

    figs = _capture_figures(monkeypatch)
    a, b = torch.zeros(400), torch.zeros(400)
    a[[0, 300]] = torch.tensor([0.52, 0.48])
    b[0] = 1.0
    plot_visits(tmp_path / "v.png", {"CCE": a.numpy(), "QL": b.numpy()}, state_label=lambda s: f"s{s}")
    ax = figs[0].axes[0]
    assert [t.get_text() for t in ax.get_xticklabels()] == ["s0", "s300"]  # not 400 one-pixel bars
    widths = {round(p.get_width(), 3) for p in ax.patches}
    assert widths == {0.4}
    assert sorted(t.get_text() for t in ax.texts if t.get_text()) == ["100%", "48%", "52%"]


def test_train_writes_a_figure(run_dir):
    png = run_dir / "value_constraint.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


# ----------------------------------------------------------------------------- item 9: evaluate
def test_evaluate_a_run_folder_with_standard_errors(run_dir, capsys):
    res = run(["evaluate", str(run_dir), "--monte-carlo"])
    out = capsys.readouterr().out
    assert res["policy"] == str(run_dir / "final_policy.pt") and res["monte_carlo"]["episodes"] == 100
    assert "(+-: one standard error of the mean)" in out and "100 paths" in out
    summary = json.loads((run_dir / "summary.json").read_text())
    assert res["value"] == pytest.approx(summary["final_exact_value"], abs=1e-4)


def test_evaluate_a_folder_without_a_policy(tmp_path, capsys):
    err = user_error(["evaluate", str(tmp_path)], capsys)
    assert "is a folder without final_policy.pt" in err


def test_standard_error_closed_form():
    from safe_cce.pipelines.policy_evaluation import mean_and_standard_error

    m, se = mean_and_standard_error(torch.tensor([[1.0, 0.0], [2.0, 0.0], [6.0, 0.0]]))
    assert m.tolist() == [3.0, 0.0] and se[0].item() == pytest.approx(math.sqrt(7.0 / 3.0)) and se[1] == 0
    assert math.isnan(mean_and_standard_error(torch.tensor([1.0]))[1])


def test_python_m_safe_cce_error_has_no_traceback(tmp_path):
    import subprocess

    res = subprocess.run([sys.executable, "-m", "safe_cce", "solve", "threshold_mdp", "--env-arg", "num_states=10.5"],
                         capture_output=True, text=True, timeout=120, cwd=Path(__file__).resolve().parents[2])
    assert res.returncode == 1 and res.stderr.strip().startswith("safe-cce: error: ") and "Traceback" not in res.stderr


def test_out_in_a_folder_that_cannot_be_written(tmp_path, monkeypatch, capsys):
    import os

    real = os.access
    monkeypatch.setattr(os, "access", lambda p, mode: False if Path(p) == tmp_path else real(p, mode))
    err = user_error(["collect", "threshold_mdp", "--steps", "5", "--out", str(tmp_path / "d")], capsys, 1)
    assert f"cannot write into {tmp_path} (permission denied); choose another --out." in err


def test_a_recipe_script_reports_a_library_error_in_one_line(tmp_path):
    import subprocess

    out = tmp_path / "cw"
    res = subprocess.run([sys.executable, "-m", "recipes.chain_walk", "--num-states", "5", "--out", str(out),
                          "--no-progress"], capture_output=True, text=True, timeout=300,
                         cwd=Path(__file__).resolve().parents[2])
    assert res.returncode == 1 and "Traceback" not in res.stderr, res.stderr
    assert res.stderr.strip() == ("chain_walk: error: goal_state must be a cell index in [0, 5), got 299; a chain "
                                  "with the default goal (index 299) needs num_states >= 300, or pass "
                                  "goal_state/penalty_state.")
    assert not out.exists()


def test_a_checkpoint_that_is_not_a_training_checkpoint(run_dir, capsys):
    save_checkpoint({"weights": torch.zeros(3)}, run_dir / "checkpoint.pt")  # valid checksum, other content
    assert "is not a safe_cce training checkpoint (it lacks config, trainer or rows)" in user_error(
        train(run_dir, "--resume"), capsys)
