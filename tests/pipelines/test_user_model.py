"""A user's own finite CMDP through the pipeline (library object and model file), and bad files."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from safe_cce.cmdp.model import CMDPModel
from safe_cce_envs.model_file import load_model_file, save_model_file
from safe_cce.pipelines.config import FiniteCCEConfig
from safe_cce.pipelines.empirical_lp import run_empirical_lp
from safe_cce.pipelines.finite_cce import run_finite_cce


def _model() -> CMDPModel:
    # 3 states; action 1 moves right (paying cost 1), action 0 stays; state 2 pays reward 1
    P = torch.zeros(3, 2, 3, dtype=torch.float64)
    for s in range(3):
        P[s, 0, s] = 1.0
        P[s, 1, min(s + 1, 2)] = 1.0
    reward = torch.tensor([[0.0, 0.0], [0.0, 0.0], [1.0, 1.0]], dtype=torch.float64)
    cost = torch.tensor([[0.0, 1.0], [0.0, 1.0], [0.0, 1.0]], dtype=torch.float64).unsqueeze(-1)
    return CMDPModel(P, reward, cost, torch.tensor([1.0, 0.0, 0.0], dtype=torch.float64), 0.9)


CFG = dict(benchmark="tiny", iterations=30, samples=60, data_envs=200, data_steps=10, confidence=0.95)


def test_library_model_runs_and_matches_its_lp(tmp_path):
    # hand-computed LP optimum at alpha = 2: two moves right (cost 1 + 0.9 = 1.9) then stay: V = 0.81 / 0.1 = 8.1
    s = run_finite_cce(FiniteCCEConfig(env_kwargs={"alpha": [2.0]}, **CFG), tmp_path / "lib", model=_model())
    assert s["lp_value"] == pytest.approx(8.1)
    assert s["final_feasible"] and s["final_exact_value"] >= 0.95 * 8.1, s
    assert s["empirical_lp"]["final_exact_value"] == pytest.approx(8.1, abs=1e-4)


@pytest.mark.parametrize("suffix", [".pt", ".npz"])
def test_model_file_round_trip_and_run(tmp_path, suffix):
    path = save_model_file(tmp_path / f"m{suffix}", _model(), [2.0])
    model, alpha = load_model_file(path)
    torch.testing.assert_close(model.transition, _model().transition)
    assert alpha.tolist() == [2.0]
    s = run_empirical_lp(FiniteCCEConfig(model=str(path), **CFG), tmp_path / "lp")
    assert s["final_exact_value"] == pytest.approx(8.1, abs=1e-4) and s["final_feasible"]


def test_malformed_model_files_say_what_is_wrong(tmp_path):
    m = _model()
    with pytest.raises(ValueError, match="no model file"):
        load_model_file(tmp_path / "none.npz")
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"not a zip")
    with pytest.raises(ValueError, match="cannot read the model file"):
        load_model_file(bad)
    np.savez(tmp_path / "partial.npz", transition=m.transition.numpy(), reward=m.reward.numpy())
    with pytest.raises(ValueError, match=r"lacks \['cost', 'initial', 'gamma', 'thresholds'\]"):
        load_model_file(tmp_path / "partial.npz")
    rows = m.transition.clone()
    rows[0, 0] *= 2
    np.savez(tmp_path / "rows.npz", transition=rows.numpy(), reward=m.reward.numpy(), cost=m.cost.numpy(),
             initial=m.initial.numpy(), gamma=0.9, thresholds=[2.0])
    with pytest.raises(ValueError, match=r"transition\[0, 0\] sums to 2"):
        load_model_file(tmp_path / "rows.npz")
    np.savez(tmp_path / "alpha.npz", transition=m.transition.numpy(), reward=m.reward.numpy(), cost=m.cost.numpy(),
             initial=m.initial.numpy(), gamma=0.9, thresholds=[2.0, 1.0])
    with pytest.raises(ValueError, match="thresholds has 2 value"):
        load_model_file(tmp_path / "alpha.npz")


def test_user_model_needs_thresholds_and_refuses_benchmark_arguments(tmp_path):
    with pytest.raises(ValueError, match="needs thresholds"):
        run_finite_cce(FiniteCCEConfig(**CFG), tmp_path / "a", model=_model())
    with pytest.raises(ValueError, match=r"not \['num_states'\]"):
        run_finite_cce(FiniteCCEConfig(env_kwargs={"alpha": [2.0], "num_states": 3}, **CFG), tmp_path / "b",
                       model=_model())


def test_cli_trains_on_a_model_file_and_refuses_a_bad_one(tmp_path, capsys):
    from safe_cce.cli import main

    path = save_model_file(tmp_path / "m.npz", _model(), [2.0])
    argv = ["train", "cce", str(path), "--out", str(tmp_path / "run"), "--iterations", "20", "--samples", "60",
            "--data-envs", "200", "--data-steps", "10", "--no-progress"]
    assert main(argv) == 0
    summary = __import__("json").loads((tmp_path / "run" / "summary.json").read_text())
    assert summary["lp_value"] == pytest.approx(8.1) and summary["final_feasible"]
    (tmp_path / "bad.npz").write_bytes(b"junk")
    assert main(["train", "cce", str(tmp_path / "bad.npz"), "--out", str(tmp_path / "r2")]) == 1
    err = capsys.readouterr().err
    assert "cannot read the model file" in err and "Traceback" not in err
    assert not (tmp_path / "r2").exists()
