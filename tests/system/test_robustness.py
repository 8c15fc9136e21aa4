"""Bad inputs and what the user sees, through the public API and the `safe-cce` command line;
and a training process killed mid-run (SIGKILL) that resumes to the uninterrupted result."""
from __future__ import annotations

import csv
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import gymnasium
import pytest
import torch

import safe_cce_envs as envs
import safe_cce.gym_envs  # noqa: F401
from safe_cce.trainers.checkpoint import load_checkpoint
from safe_cce.cli import main
from safe_cce.data.dataset import DatasetError, TabularBehaviour, collect
from safe_cce.cmdp.exact import evaluate_policy
from safe_cce.pipelines.config import FiniteCCEConfig
from safe_cce.pipelines.finite_cce import run_finite_cce
from safe_cce.modules.features import OneHotFeatures
from safe_cce.modules.policies import SoftmaxPopulation
from safe_cce.prediction.evaluators import OffPolicyEvaluator

SMALL = ["--samples", "12", "--data-steps", "300", "--no-progress"]


pytestmark = pytest.mark.usefixtures("one_thread")  # see conftest.py


def cli_error(argv, capsys, status: int = 1) -> str:
    """Run the CLI, expect exit status 1 (an error) or 2 (a usage error), return the message the user sees.

    An error is one line ``safe-cce: error: ...``; a usage error is argparse's usage lines and one
    ``safe-cce <command>: error: ...`` line; neither has a traceback.
    """
    capsys.readouterr()
    assert main(argv) == status
    err = capsys.readouterr().err.strip()
    assert "Traceback" not in err
    if status == 1:
        assert err.startswith("safe-cce: error: ") and "\n" not in err, err
    else:
        assert err.startswith("usage: safe-cce") and err.splitlines()[-1].startswith("safe-cce"), err
        err = err.splitlines()[-1]
    return err


@pytest.fixture(scope="module")
def small_data(make_uniform_problem):
    """A small dataset [T] of the 6-state random MDP with uniform behaviour."""
    _, _, ds = make_uniform_problem("random_mdp", 100, num_states=6, num_actions=3, batch_size=[2], horizon=100)
    return ds.transitions()


def _evaluator(td, **kw):
    pop = SoftmaxPopulation(OneHotFeatures(6), 3)
    return OffPolicyEvaluator(td, pop, OneHotFeatures(6), gamma=0.9, **kw)


# ----------------------------------------------------------------------------- names and arguments
def test_unknown_benchmark(capsys):
    err = cli_error(["solve", "thresold_mdp"], capsys)
    assert ("unknown benchmark 'thresold_mdp'; choose one of ['chain_walk', 'random_mdp', 'scarce_cmdp', "
            "'threshold_mdp', 'vehicle']") in err


def test_unknown_env_argument(capsys):
    err = cli_error(["solve", "threshold_mdp", "--env-arg", "num_state=10"], capsys)
    assert "benchmark 'threshold_mdp' takes no argument ['num_state']; its arguments are ['num_states'," in err


def test_malformed_env_argument(capsys):
    assert "--env-arg expects key=value (e.g. --env-arg gamma=0.95), got 'gamma'" in cli_error(
        ["solve", "threshold_mdp", "--env-arg", "gamma"], capsys)


def test_thresholds_of_the_wrong_length(tmp_path, capsys):
    err = cli_error(["train", "cce", "threshold_mdp", "--alpha", "0", "1", "--out", str(tmp_path / "r"), *SMALL], capsys)
    assert "thresholds has shape (2,) but the model has 1 constraint(s); expected K=1 values" in err


def test_non_integer_flag_is_a_usage_error(capsys):
    assert main(["train", "cce", "threshold_mdp", "--out", "x", "--iterations", "ten"]) == 2
    assert "argument --iterations: invalid int value: 'ten'" in capsys.readouterr().err


def test_collect_zero_steps(tmp_path, capsys):
    assert "argument --steps: must be an integer >= 1, got 0" in cli_error(
        ["collect", "threshold_mdp", "--steps", "0", "--out", str(tmp_path / "d")], capsys, 2)
    assert not (tmp_path / "d").exists()


# ----------------------------------------------------------------------------- data
def test_missing_keys(small_data):
    with pytest.raises(DatasetError, match=r"missing keys \['behaviour_prob'\]; a behaviour dataset needs"):
        _evaluator(small_data.exclude("behaviour_prob"))


def test_wrong_reward_shape(small_data):
    """Two rewards per row are refused; one per row, [T] (as a cost [T]), is read as TorchRL's [T, 1]."""
    td = small_data.clone()
    td["next", "reward"] = td["next", "reward"].expand(200, 2).clone()
    with pytest.raises(DatasetError, match=r"\('next', 'reward'\) must be \[T, 1\] = \[200, 1\]; got \(200, 2\)"):
        _evaluator(td)
    flat = small_data.clone()
    flat["next", "reward"] = flat["next", "reward"][:, 0]
    theta = torch.randn(2, 18, generator=torch.Generator().manual_seed(0))
    out, ref = _evaluator(flat)(theta), _evaluator(small_data)(theta)
    assert torch.equal(out["value"], ref["value"]) and torch.equal(out["constraint"], ref["constraint"])


def test_zero_behaviour_probability_of_a_taken_action(small_data):
    td = small_data.clone()
    td["behaviour_prob"][5] = 0.0
    with pytest.raises(DatasetError, match=r"behaviour_prob\[5\] = 0: the behaviour probability of a taken action "
                                           r"must lie in \(0, 1\]; importance ratios pi/mu are undefined"):
        _evaluator(td)


def test_nan_rewards(small_data):
    td = small_data.clone()
    td["next", "reward"][3] = float("nan")
    with pytest.raises(DatasetError, match=r"\('next', 'reward'\) contains NaN or inf \(first at transition 3\)"):
        _evaluator(td)


def test_action_index_out_of_range_in_data(small_data):
    td = small_data.clone().exclude("behaviour_probs")
    td["action"][7] = 3
    with pytest.raises(DatasetError, match=r"actions must lie in \[0, 3\); got range \[0, 3\]"):
        _evaluator(td)


def test_target_needs_an_action_the_behaviour_never_took():
    env = envs.make("random_mdp", num_states=6, num_actions=3, batch_size=[2], horizon=100)
    mu = torch.tensor([[0.5, 0.5, 0.0]] * 6)  # action 2 never taken
    data = collect(env, TabularBehaviour(mu), 100, seed=0).transitions()
    theta = torch.zeros(1, 18)
    with pytest.raises(ValueError, match=r"puts probability 0.333 on action 2 .* the behaviour policy never takes it"):
        _evaluator(data)(theta)


def test_corrupt_dataset_file(tmp_path, capsys):
    data = tmp_path / "data"
    assert main(["collect", "threshold_mdp", "--steps", "300", "--out", str(data), "--no-progress"]) == 0
    cost = data / "buffer" / "storage" / "next" / "cost.memmap"
    raw = bytearray(cost.read_bytes())
    raw[400:416] = bytes(16)  # four costs become 0.0: valid numbers, different data
    cost.write_bytes(bytes(raw))
    err = cli_error(["train", "cce", "threshold_mdp", "--dataset", str(data), "--out", str(tmp_path / "r"), *SMALL], capsys)
    assert "does not match its recorded hash: the dataset is corrupt or was modified" in err
    (data / "safe_cce_dataset.json").write_text("{ not json")
    err = cli_error(["train", "cce", "threshold_mdp", "--dataset", str(data), "--out", str(tmp_path / "r"), *SMALL], capsys)
    assert "safe_cce_dataset.json is corrupt" in err and "re-collect or restore the dataset" in err


def test_missing_dataset_folder(tmp_path, capsys):
    err = cli_error(["train", "cce", "threshold_mdp", "--dataset", str(tmp_path / "nowhere"), "--out",
                     str(tmp_path / "r"), *SMALL], capsys, 1)  # a missing folder is no usage error
    assert "nowhere does not exist; collect one first (safe-cce collect BENCHMARK --out" in err
    assert not (tmp_path / "r").exists()  # refused before anything was written


def test_dataset_of_another_benchmark(tmp_path, capsys):
    data = tmp_path / "thr"
    assert main(["collect", "threshold_mdp", "--steps", "100", "--out", str(data), "--no-progress"]) == 0
    err = cli_error(["train", "cce", "chain_walk", "--dataset", str(data), "--out", str(tmp_path / "r"), *SMALL], capsys)
    assert "was collected on 'threshold_mdp', not 'chain_walk'" in err
    cw = tmp_path / "cw"
    assert main(["collect", "chain_walk", "--steps", "100", "--out", str(cw), "--no-progress"]) == 0
    err = cli_error(["train", "cce", "chain_walk", "--dataset", str(cw), "--env-arg", "seed=1", "--out",
                     str(tmp_path / "r2"), *SMALL], capsys)
    assert "was collected on another chain_walk model" in err and "'seed': (0, 1)" in err


# ----------------------------------------------------------------------------- runs and checkpoints
def test_truncated_checkpoint(tmp_path, capsys):
    out = tmp_path / "r"
    argv = ["train", "cce", "threshold_mdp", "--out", str(out), "--iterations", "1", *SMALL]
    assert main(argv) == 0
    ckpt = out / "checkpoint.pt"
    ckpt.write_bytes(ckpt.read_bytes()[:-200])
    err = cli_error([*argv[:-len(SMALL)], "--iterations", "2", "--resume", *SMALL], capsys)
    assert "checkpoint.pt does not match its checksum: the file is truncated or corrupt" in err


def test_resume_with_a_different_config_and_rerun_without_resume(tmp_path, capsys):
    out = tmp_path / "r"
    assert main(["train", "cce", "threshold_mdp", "--out", str(out), "--iterations", "1", *SMALL]) == 0
    err = cli_error(["train", "cce", "threshold_mdp", "--out", str(out), "--iterations", "2", "--resume",
                     *SMALL, "--samples", "16"], capsys)
    assert "--resume with a different configuration than the checkpoint: samples: checkpoint 12 -> now 16" in err
    err = cli_error(["train", "cce", "threshold_mdp", "--out", str(out), "--iterations", "2", *SMALL], capsys)
    # the command line names its own flag; the library's message names its argument
    assert "already holds a run; pass --resume to continue it" in err and "resume=True" not in err
    with pytest.raises(FileExistsError, match=r"already holds a different run \(confidence: checkpoint 0.99 -> now "
                                              r"None; data_envs: checkpoint 200 -> now 1; "):
        run_finite_cce(FiniteCCEConfig(iterations=2, samples=12, data_steps=300, data_envs=1), out)
    same = FiniteCCEConfig(iterations=1, samples=12, data_steps=300, data_envs=1)
    run_finite_cce(same, tmp_path / "same")
    with pytest.raises(FileExistsError, match=r"already holds a run; pass resume=True"):
        run_finite_cce(same, tmp_path / "same")


def test_a_used_folder_is_never_written_over(tmp_path, capsys):
    out = tmp_path / "r"
    assert main(["train", "cce", "threshold_mdp", "--out", str(out), "--iterations", "1", *SMALL]) == 0
    # another run (another seed) is named as such: resuming would not help
    err = cli_error(["train", "cce", "threshold_mdp", "--out", str(out), "--iterations", "1", *SMALL, "--seed", "3"],
                    capsys)
    assert "already holds a different run (" in err and "seed: checkpoint 0 -> now 3" in err and "--resume" not in err
    # a finished run's outputs without their checkpoint (or a file of the user's) are not overwritten either
    (out / "checkpoint.pt").unlink()
    before = (out / "summary.json").read_text()
    err = cli_error(["train", "cce", "threshold_mdp", "--out", str(out), "--iterations", "1", *SMALL, "--seed", "3"],
                    capsys)
    assert "already holds summary.json, final_policy.pt, metrics.csv but no checkpoint.pt" in err
    assert (out / "summary.json").read_text() == before
    (tmp_path / "afile").write_text("mine")
    err = cli_error(["train", "cce", "threshold_mdp", "--out", str(tmp_path / "afile"), "--iterations", "1", *SMALL],
                    capsys)
    assert "afile is a file" in err and (tmp_path / "afile").read_text() == "mine"
    with pytest.raises(FileExistsError, match="afile is a file, not a run folder"):
        run_finite_cce(FiniteCCEConfig(iterations=1, samples=12, data_steps=300, data_envs=1), tmp_path / "afile")


def test_a_long_setting_in_a_config_difference_is_cut_short():
    from safe_cce.trainers.runloop import describe_config_diff

    text = describe_config_diff({"theta0": [0.0] * 64, "seed": 0}, {"theta0": [1.0] * 64, "seed": 1})
    assert "seed: checkpoint 0 -> now 1" in text and "64 entries" in text and len(text) < 300


# ----------------------------------------------------------------------------- policies
def test_theta_of_the_wrong_width(small_data):
    with pytest.raises(ValueError, match=r"theta must have shape \[N, 18\] for this population "
                                         r"\(SoftmaxPopulation\); got \(4, 5\)"):
        _evaluator(small_data)(torch.zeros(4, 5))


def test_action_out_of_range_in_the_env():
    env = envs.make("threshold_mdp")
    td = env.reset()
    td["action"] = torch.tensor(9)
    with pytest.raises(ValueError, match=r"action 9 out of range: valid actions are 0..3"):
        env.step(td)
    genv = gymnasium.make("safe_cce/ThresholdMDP-v0").unwrapped
    genv.reset(seed=0)
    with pytest.raises(ValueError, match=r"action 9 is not in the action space Discrete\(4\)"):
        genv.step(9)


def test_policy_table_of_the_wrong_shape(tmp_path, capsys):
    path = tmp_path / "p.pt"
    torch.save({"probs": torch.full((3, 4), 0.25)}, path)
    err = cli_error(["evaluate", str(path), "--benchmark", "threshold_mdp"], capsys)
    assert "policy has shape (3, 4) but the model needs [..., S, A] = [..., 400, 4]" in err


def test_policy_rows_not_summing_to_one():
    model = envs.make("threshold_mdp").model
    with pytest.raises(ValueError, match=r"policy rows must sum to 1; row \(0,\) .* sums to 2"):
        evaluate_policy(model, torch.full((400, 4), 0.5))


def test_unreadable_and_mismatched_policy_files(tmp_path, capsys):
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a torch file")
    assert "cannot read policy file" in cli_error(["evaluate", str(junk), "--benchmark", "threshold_mdp"], capsys)
    out = tmp_path / "r"
    assert main(["train", "cce", "threshold_mdp", "--out", str(out), "--iterations", "1", *SMALL]) == 0
    policy = out / "final_policy.pt"
    assert "was trained on 'threshold_mdp', not 'chain_walk'" in cli_error(
        ["evaluate", str(policy), "--benchmark", "chain_walk"], capsys)
    policy.write_bytes(policy.read_bytes()[:100])  # truncated
    assert "cannot read policy file" in cli_error(["evaluate", str(policy)], capsys)


def test_gymnasium_env_is_unbatched():
    with pytest.raises(ValueError, match="gymnasium envs are unbatched: drop batch_size"):
        gymnasium.make("safe_cce/ThresholdMDP-v0", batch_size=[4])


# ----------------------------------------------------------------------------- a real kill
def _table(path: Path) -> list[dict]:
    with open(path) as f:
        return [{k: v for k, v in r.items() if k != "wall_seconds"} for r in csv.DictReader(f)]


def _summary(path: Path) -> dict:
    s = json.loads((path / "summary.json").read_text())
    s.pop("wall_seconds")
    return s


def test_sigkilled_training_resumes_to_the_uninterrupted_result(tmp_path):
    args = ["train", "cce", "threshold_mdp", "--iterations", "20", "--samples", "12", "--data-steps", "300",
            "--seed", "1", "--no-progress"]
    killed, ref = tmp_path / "killed", tmp_path / "ref"
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    log = open(tmp_path / "log.txt", "w")
    proc = subprocess.Popen([sys.executable, "-m", "safe_cce", "--threads", "1", *args, "--out", str(killed)],
                            stdout=log, stderr=subprocess.STDOUT, env=env)
    ckpt = killed / "checkpoint.pt"
    deadline = time.monotonic() + 90
    done = 0
    try:
        while time.monotonic() < deadline and proc.poll() is None:
            if ckpt.is_file():
                try:
                    done = len(load_checkpoint(ckpt)["rows"])
                except Exception:  # noqa: BLE001 - caught between the data and checksum renames
                    done = 0
                if done >= 3:
                    break
            time.sleep(0.02)
        proc.send_signal(signal.SIGKILL)
    finally:
        proc.wait(timeout=30)
        log.close()
    assert proc.returncode == -signal.SIGKILL, (tmp_path / "log.txt").read_text()
    assert 3 <= done < 20 and not (killed / "summary.json").exists()
    # the metrics of the finished iterations are on disk although the kill skipped every cleanup
    assert len(_table(killed / "metrics.csv")) >= done - 1

    assert main([*args, "--out", str(killed), "--resume"]) == 0  # picks up after the last finished iteration
    assert main([*args, "--out", str(ref)]) == 0  # the uninterrupted run
    assert len(_table(killed / "metrics.csv")) == 20
    assert _table(killed / "metrics.csv") == _table(ref / "metrics.csv")
    a, b = _summary(killed), _summary(ref)
    assert a == b
    pa, pb = (torch.load(d / "final_policy.pt") for d in (killed, ref))
    assert torch.equal(pa["theta"], pb["theta"]) and torch.equal(pa["probs"], pb["probs"])
