"""A command line you can trust (issue 23): what the user sees for inputs that used to look like success.

Each test runs the command as a user would (``main(argv)``, or a subprocess where imports matter)
and checks the exit status, the one line of the message, and that nothing half-written is left.
"""
from __future__ import annotations

import csv
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from safe_cce_envs import CMDPModel
from safe_cce_envs.model_file import save_model_file
from safe_cce.cli import main
from safe_cce.trainers.checkpoint import load_checkpoint, save_checkpoint
from safe_cce.trainers.runloop import LOCK_FILE

ROOT = Path(__file__).resolve().parents[2]
SMALL = ["--samples", "12", "--no-progress"]
pytestmark = pytest.mark.usefixtures("one_thread")  # see conftest.py


def error_line(argv, capsys, status: int = 1) -> str:
    """Run the CLI, expect ``status`` and, for 1, exactly one ``safe-cce: error:`` line (no traceback)."""
    capsys.readouterr()
    assert main(argv) == status
    err = capsys.readouterr().err.strip()
    assert "Traceback" not in err
    if status == 1:
        line = [x for x in err.splitlines() if not x.startswith("safe-cce: warning:")]
        assert len(line) == 1 and line[0].startswith("safe-cce: error: "), err
        return line[0]
    return err.splitlines()[-1]


def collect(out: Path, seed: int = 0, *extra) -> list[str]:
    return ["collect", "threshold_mdp", "--steps", "40", "--envs", "10", "--seed", str(seed), "--out", str(out),
            "--no-progress", *extra]


def train(out: Path, *extra) -> list[str]:
    return ["train", "cce", "threshold_mdp", "--out", str(out), *SMALL, *extra]


@pytest.fixture
def model_file(tmp_path) -> Path:
    """A two-state CMDP where action a moves to state a w.p. 0.9; reward = cost = 1 in state 1.

    Exact: the constrained optimum at alpha 4 is V* = G = 4 (the constraint binds), unconstrained 10.
    """
    P = torch.tensor([[[0.9, 0.1], [0.1, 0.9]], [[0.9, 0.1], [0.1, 0.9]]], dtype=torch.float64)
    reward = torch.tensor([[0.0, 1.0], [0.0, 1.0]], dtype=torch.float64)
    m = CMDPModel(P, reward, reward.unsqueeze(-1).clone(), torch.tensor([1.0, 0.0], dtype=torch.float64), 0.9)
    return save_model_file(tmp_path / "good.npz", m, [4.0])


# ----------------------------------------------------------------------------- 1. resume knows its data
def test_resume_refuses_other_data_naming_both_hashes(tmp_path, capsys):
    data, out = tmp_path / "data", tmp_path / "run"
    assert main(collect(data)) == 0
    assert main(train(out, "--dataset", str(data), "--iterations", "2")) == 0
    first = json.loads((data / "safe_cce_dataset.json").read_text())["digest"]
    assert load_checkpoint(out / "checkpoint.pt")["dataset"] == {"digest": first, "source": str(data)}
    rows = (out / "metrics.csv").read_text()
    assert main(collect(data, 5, "--force")) == 0  # other data in the same folder
    second = json.loads((data / "safe_cce_dataset.json").read_text())["digest"]
    err = error_line(train(out, "--dataset", str(data), "--iterations", "4", "--resume"), capsys)
    assert "--resume on other data" in err and first[:16] in err and second[:16] in err and str(data) in err
    assert (out / "metrics.csv").read_text() == rows and not (out / LOCK_FILE).exists()  # nothing touched
    # the fix the message names: the run's own data again
    assert main(collect(data, 0, "--force")) == 0
    assert main(train(out, "--dataset", str(data), "--iterations", "3", "--resume")) == 0
    assert len(load_checkpoint(out / "checkpoint.pt")["rows"]) == 3


def test_resume_refuses_a_replaced_run_dataset(tmp_path, capsys):
    out = tmp_path / "run"
    base = train(out, "--data-steps", "40", "--data-envs", "10")
    assert main([*base, "--iterations", "1"]) == 0  # collects into OUT/dataset
    assert main(collect(out / "dataset", 5, "--force")) == 0
    err = error_line([*base, "--iterations", "2", "--resume"], capsys)
    assert f"--resume on other data: the run in {out} trained on {out / 'dataset'}" in err
    assert len(load_checkpoint(out / "checkpoint.pt")["rows"]) == 1


def test_a_checkpoint_without_a_dataset_hash_resumes_with_a_warning(tmp_path, capsys):
    out = tmp_path / "run"
    assert main(train(out, "--data-steps", "300", "--data-envs", "1", "--iterations", "1")) == 0
    state = load_checkpoint(out / "checkpoint.pt")
    del state["dataset"]  # as written before checkpoints recorded their data
    save_checkpoint(state, out / "checkpoint.pt")
    capsys.readouterr()
    assert main(train(out, "--data-steps", "300", "--data-envs", "1", "--iterations", "2", "--resume")) == 0
    err = capsys.readouterr().err
    assert "safe-cce: warning: the checkpoint in" in err and "does not record its dataset" in err


def test_a_second_run_into_a_locked_folder_is_refused(tmp_path, capsys):
    out = tmp_path / "run"
    out.mkdir()
    (out / LOCK_FILE).write_text(json.dumps({"pid": os.getpid(), "host": os.uname().nodename, "since": "now"}))
    err = error_line(train(out, "--iterations", "1", "--data-steps", "300", "--data-envs", "1"), capsys)
    assert f"{out} is in use by another run (lock {out / LOCK_FILE}: pid {os.getpid()}" in err
    assert f"delete {out / LOCK_FILE}" in err
    assert sorted(p.name for p in out.iterdir()) == [LOCK_FILE]  # no dataset, no checkpoint of a second run


def test_a_stale_lock_is_taken_over_and_every_lock_is_released(tmp_path, capsys):
    out = tmp_path / "run"
    out.mkdir()
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()  # a pid that no longer runs
    (out / LOCK_FILE).write_text(json.dumps({"pid": dead.pid, "host": os.uname().nodename}))
    capsys.readouterr()
    assert main(train(out, "--iterations", "1", "--data-steps", "300", "--data-envs", "1")) == 0
    assert f"removed the stale lock {out / LOCK_FILE} (pid {dead.pid}" in capsys.readouterr().err
    assert not (out / LOCK_FILE).exists()
    # released on errors too (a refused resume), and a folder the failed run created is gone
    error_line(train(out, "--iterations", "1", "--data-steps", "300", "--data-envs", "1", "--samples", "16",
                     "--resume"), capsys)
    assert not (out / LOCK_FILE).exists()


def test_resume_keeps_or_extends_the_budget_never_shrinks_it(tmp_path, capsys):
    out = tmp_path / "run"
    base = train(out, "--data-steps", "300", "--data-envs", "1")
    assert main([*base, "--iterations", "3"]) == 0
    err = error_line([*base, "--iterations", "2", "--resume"], capsys)
    assert "has already finished 3: a run cannot be shortened. Pass --iterations 3 or more" in err
    assert main([*base, "--resume"]) == 0  # without --iterations: the run's own 3
    assert json.loads((out / "summary.json").read_text())["iterations"] == 3
    assert main([*base, "--iterations", "4", "--resume"]) == 0  # the way to extend it
    assert json.loads((out / "summary.json").read_text())["iterations"] == 4


def test_the_used_out_message_names_the_flag(tmp_path, capsys):
    out = tmp_path / "run"
    base = train(out, "--data-steps", "300", "--data-envs", "1", "--iterations", "1")
    assert main(base) == 0
    err = error_line(base, capsys)
    assert "already holds a run; pass --resume to continue it" in err and "resume=True" not in err


# ----------------------------------------------------------------------------- 2. your own CMDP end to end
def test_a_model_file_everywhere_a_benchmark_name_is(model_file, tmp_path, capsys):
    res = json.loads(_stdout(["solve", str(model_file), "--json"], capsys))
    assert res["constrained"]["value"] == pytest.approx(4.0) and res["unconstrained"]["value"] == pytest.approx(10.0)
    data = tmp_path / "data"
    assert main(["collect", str(model_file), "--steps", "50", "--envs", "10", "--out", str(data), "--no-progress"]) == 0
    hint = capsys.readouterr().out.splitlines()[-1]
    assert hint == f"train on it with: safe-cce train cce {model_file} --dataset {data} --out runs/good"
    run = tmp_path / "cce"
    assert main(["train", "cce", str(model_file), "--dataset", str(data), "--out", str(run), "--iterations", "3",
                 *SMALL]) == 0
    summary = json.loads((run / "summary.json").read_text())
    evaluated = json.loads(_stdout(["evaluate", str(run), "--json"], capsys))
    assert evaluated["value"] == pytest.approx(summary["final_exact_value"]) and evaluated["lp_value"] == pytest.approx(4.0)
    cac = tmp_path / "cac"
    assert main(["train", "cac", str(model_file), "--out", str(cac), "--iterations", "2", "--steps-per-iteration", "100",
                 "--no-progress"]) == 0
    summary = json.loads((cac / "summary.json").read_text())
    assert json.loads(_stdout(["evaluate", str(cac), "--json"], capsys))["value"] == pytest.approx(
        summary["final_exact_value"])
    # the run records the model's hash: a changed file is refused, not evaluated silently
    m = CMDPModel(torch.eye(2).repeat(2, 1, 1).permute(1, 0, 2).contiguous(), torch.zeros(2, 2), torch.zeros(2, 2, 1),
                  torch.tensor([1.0, 0.0]), 0.9)
    save_model_file(model_file, m, [4.0])
    err = error_line(["evaluate", str(run)], capsys)
    assert "was trained on a model with content hash" in err and "restore the model file" in err


def test_a_dataset_of_another_model_hints_a_command_that_works(model_file, tmp_path, capsys):
    data = tmp_path / "data"
    assert main(collect(data)) == 0
    err = error_line(["train", "cce", str(model_file), "--dataset", str(data), "--out", str(tmp_path / "r"),
                      "--iterations", "1", *SMALL], capsys)
    assert f"(safe-cce collect {model_file} --out DIR)" in err
    assert not (tmp_path / "r").exists()


def _stdout(argv, capsys) -> str:
    capsys.readouterr()
    assert main(argv) == 0
    return capsys.readouterr().out


# ----------------------------------------------------------------------------- 3. conflicts and no-ops
@pytest.mark.parametrize("argv, words", [
    (["solve", "threshold_mdp", "--gamma", "0.9", "--env-arg", "gamma=0.5"],
     "--gamma 0.9 and --env-arg gamma=0.5 set the same setting to different values"),
    (["train", "cce", "threshold_mdp", "--out", "{out}", "--gamma", "0.9", "--env-arg", "gamma=0.5"],
     "--gamma 0.9 and --env-arg gamma=0.5 set the same setting"),
    (["train", "cac", "threshold_mdp", "--out", "{out}", "--alpha", "0", "--env-arg", "alpha=5"],
     "--alpha 0 and --env-arg alpha=5 set the same setting"),
])
def test_a_flag_and_an_env_arg_that_disagree_are_refused_in_every_command(argv, words, tmp_path, capsys):
    argv = [a.replace("{out}", str(tmp_path / "r")) for a in argv]
    assert words in error_line(argv, capsys)
    assert not (tmp_path / "r").exists()


def test_a_flag_and_an_env_arg_that_agree_pass(capsys):
    res = json.loads(_stdout(["solve", "threshold_mdp", "--alpha", "5", "--env-arg", "alpha=[5]", "--json"], capsys))
    assert res["thresholds"] == [5.0]


def test_a_margin_no_policy_meets_is_warned(tmp_path, capsys):
    capsys.readouterr()
    assert main(train(tmp_path / "r", "--margin", "1e9", "--iterations", "1", "--data-steps", "300",
                      "--data-envs", "1")) == 0
    err = capsys.readouterr().err
    assert "safe-cce: warning: --margin 1e+09 selects against alpha - margin" in err and "infeasible" in err
    assert json.loads((tmp_path / "r" / "summary.json").read_text())  # the run still happens, as asked


def test_cac_settings_that_train_nothing(tmp_path, capsys):
    base = ["train", "cac", "random_mdp", "--env-arg", "num_states=6", "--env-arg", "num_actions=2", "--no-progress"]
    capsys.readouterr()
    assert main([*base, "--out", str(tmp_path / "a"), "--iterations", "2", "--steps-per-iteration", "100",
                 "--actor-every", "1000"]) == 0
    assert "safe-cce: warning: actor_every 1000 > iterations x steps_per_iteration = 2 x 100 = 200 env steps: the " \
           "actor never moves" in capsys.readouterr().err
    err = error_line([*base, "--out", str(tmp_path / "b"), "--perturbation", "1e6"], capsys)
    assert "perturbation 1e+06 is over 1000 x theta_max" in err and not (tmp_path / "b").exists()


def test_an_infeasible_lp_is_reported_as_infeasible(capsys):
    out = _stdout(["solve", "threshold_mdp", "--alpha", "-1000"], capsys)
    assert "infeasible: no policy keeps G <= alpha = [-1000]" in out
    assert "nan" not in out and "bind" not in out


def test_one_monte_carlo_path_has_no_standard_error(tmp_path, capsys):
    out = tmp_path / "r"
    assert main(train(out, "--iterations", "1", "--data-steps", "300", "--data-envs", "1")) == 0
    text = _stdout(["evaluate", str(out), "--monte-carlo", "--episodes", "1"], capsys)
    assert "nan" not in text and "no standard error; it needs --episodes 2 or more" in text


@pytest.mark.parametrize("command", [["train", "cce", "threshold_mdp"], ["collect", "threshold_mdp", "--steps", "5"],
                                     ["sweep", "--methods", "cce-exact"]])
def test_an_empty_out_is_refused(command, capsys):
    assert "argument --out: must name a folder, got ''" in error_line([*command, "--out", ""], capsys, 2)


# ----------------------------------------------------------------------------- 4. sweeps fail loudly
SWEEP = ["sweep", "--benchmarks", "threshold_mdp", "--methods", "cce-exact", "--set", "iterations=1",
         "--set", "samples=12", "--no-progress"]


def test_a_bad_sweep_setting_is_refused_before_any_trial(tmp_path, capsys):
    err = error_line([*SWEEP, "--set", "samples=0", "--out", str(tmp_path / "s")], capsys)
    assert "sweep setting samples=0 must be an integer > 10 (Algorithm 1 of the paper), got 0" in err and "no trial was run" in err
    assert not (tmp_path / "s").exists()


def test_failed_trials_make_the_sweep_fail(tmp_path, capsys):
    err = error_line([*SWEEP, "--set", "env.alpha=[0, 1]", "--seeds", "0", "1", "--out", str(tmp_path / "s")], capsys)
    assert err.startswith("safe-cce: error: 2 of 2 trial(s) failed (first: ") and "running the same command" in err
    assert not list(tmp_path.glob("s/*.png"))  # no empty figure


def test_a_smaller_rerun_keeps_every_finished_trial_in_the_results(tmp_path, capsys):
    out = tmp_path / "s"
    assert main([*SWEEP, "--seeds", "0", "1", "--out", str(out)]) == 0
    assert main([*SWEEP, "--seeds", "0", "--out", str(out)]) == 0
    with open(out / "results.csv") as f:
        (row,) = list(csv.DictReader(f))
    assert row["seeds"] == "2"
    with open(out / "trials.csv") as f:
        assert sorted(r["seed"] for r in csv.DictReader(f)) == ["0", "1"]


def test_a_curve_of_one_point_has_a_marker(tmp_path, monkeypatch):
    import matplotlib.axes

    from safe_cce.utils.plotting import plot_curves

    seen = []
    real = matplotlib.axes.Axes.plot
    monkeypatch.setattr(matplotlib.axes.Axes, "plot", lambda self, *a, **k: seen.append(k.get("marker")) or real(
        self, *a, **k))
    plot_curves(tmp_path / "f.png", [{"ylabel": "G", "curves": {"one alpha": [0.5]}, "x": [0.0]}])
    assert seen == ["o"]


# ----------------------------------------------------------------------------- 5. sizes
def test_a_model_too_big_for_memory_is_refused_before_it_is_built(capsys):
    err = error_line(["solve", "chain_walk", "--env-arg", "num_states=1000000000"], capsys)
    assert "needs about 1.6e+10 GB for its [S, A, S] transition model" in err and "use fewer states" in err


def test_too_many_monte_carlo_paths_are_refused_before_the_rollout(tmp_path, capsys):
    out = tmp_path / "r"
    assert main(train(out, "--iterations", "1", "--data-steps", "300", "--data-envs", "1")) == 0
    err = error_line(["evaluate", str(out), "--monte-carlo", "--episodes", "100000000"], capsys)
    assert "--episodes 100000000 runs every path at once and needs at least" in err and "use fewer episodes" in err


# ----------------------------------------------------------------------------- 6. quick to say no
@pytest.mark.parametrize("argv", [["solve", "thresold_mdp"], ["collect", "thresold_mdp", "--steps", "3", "--out", "x"],
                                  ["evaluate", "run", "--benchmark", "thresold_mdp"], ["solve", "missing.npz"],
                                  ["train", "cce", "thresold_mdp", "--out", "x"], ["train", "cac", "missing.npz", "--out", "x"],
                                  ["--help"]])
def test_argument_errors_come_before_torch_is_imported(argv, tmp_path):
    code = ("import sys; from safe_cce.cli import main; rc = main(sys.argv[1:]); "
            "print(rc, sorted(m for m in ('torch', 'torchrl', 'tensordict') if m in sys.modules))")
    res = subprocess.run([sys.executable, "-c", code, *argv], capture_output=True, text=True, timeout=120, cwd=tmp_path,
                         env={**os.environ, "PYTHONPATH": str(ROOT)})
    status = 0 if argv == ["--help"] else 1
    assert res.stdout.strip().splitlines()[-1] == f"{status} []", res.stderr
    if status:
        assert res.stderr.startswith("safe-cce: error: ")


# ----------------------------------------------------------------------------- 7. words that agree with the code
def test_help_texts_state_the_defaults_the_code_uses(capsys):
    import importlib

    from safe_cce.pipelines.presets import cce_preset

    with pytest.raises(SystemExit):
        importlib.import_module("recipes.threshold_mdp").main(["--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert "95%" not in text and f"Default: {cce_preset('threshold_mdp')['confidence']} with --evaluator tabular" in text
    assert main(["train", "cce", "--help"]) == 0
    text = " ".join(capsys.readouterr().out.split())
    assert "(ETD/PTD)" not in text and "--evaluator (its default is shown below)" in text
    assert main(["train", "cac", "--help"]) == 0
    assert "model file" in capsys.readouterr().out  # train cac takes one (test above)


def test_a_second_make_run_resumes(tmp_path):
    line = next(x for x in (ROOT / "Makefile").read_text().splitlines() if "recipes.threshold_mdp" in x)
    command = line.strip().replace("$(BIN)/python", "echo").replace("$(OUT)", str(tmp_path / "out")).replace("$$", "$")
    first = subprocess.run(["bash", "-c", command], capture_output=True, text=True, check=True).stdout
    (tmp_path / "out").mkdir()
    second = subprocess.run(["bash", "-c", command], capture_output=True, text=True, check=True).stdout
    assert "--resume" not in first and second.split()[-1] == "--resume"


def test_the_ctrl_c_hint_offers_resume_only_where_it_works(tmp_path, monkeypatch, capsys):
    from safe_cce.cli import collect as collect_cmd
    from safe_cce.cli import train as train_cmd

    def interrupted(argv) -> str:
        parser_module = train_cmd if argv[0] == "train" else collect_cmd
        with monkeypatch.context() as m:
            m.setattr(parser_module, "run", lambda args: (_ for _ in ()).throw(KeyboardInterrupt()))
            capsys.readouterr()
            assert main(argv) == 130
        return capsys.readouterr().err.strip()

    assert "--resume" not in interrupted(collect(tmp_path / "d"))
    assert "nothing to resume" in interrupted(train(tmp_path / "r", "--iterations", "1"))
    out = tmp_path / "done"
    assert main(train(out, "--iterations", "1", "--data-steps", "300", "--data-envs", "1")) == 0
    assert f"the run in {out} resumes from its last finished iteration with --resume" in interrupted(
        train(out, "--iterations", "2", "--resume"))


def test_a_recipe_into_a_used_out_names_its_flag(tmp_path):
    import importlib

    recipe = importlib.import_module("recipes.threshold_mdp")
    argv = ["--out", str(tmp_path / "r"), "--iterations", "1", "--samples", "12", "--data-steps", "20",
            "--data-envs", "10", "--no-compare", "--visit-steps", "10", "--no-progress"]
    recipe.main(argv)
    with pytest.raises(FileExistsError, match=r"already holds a run; pass --resume to continue it") as err:
        recipe.main(argv)
    assert "resume=True" not in str(err.value)
    recipe.main([*argv, "--resume"])  # what a second `make run` does
