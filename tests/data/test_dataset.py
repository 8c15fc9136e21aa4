"""Behaviour datasets: collection layout, order, save/load round trip, and every validation error."""
from __future__ import annotations

import json

import pytest
import torch

import safe_cce_envs as envs
from safe_cce.data.dataset import BehaviourDataset, DatasetError, TabularBehaviour, UniformBehaviour, collect


@pytest.fixture()
def small_env():
    return envs.make("random_mdp", num_states=6, num_actions=3, seed=2, batch_size=[3], horizon=7)


def _mu(env, seed=0):
    g = torch.Generator().manual_seed(seed)
    p = torch.rand(env.num_states, env.num_actions, generator=g) + 0.1
    return TabularBehaviour(p / p.sum(-1, keepdim=True))


def test_collect_layout_and_trajectory_order(small_env):
    mu = _mu(small_env)
    ds = collect(small_env, mu, num_steps=20, seed=1)
    td = ds.transitions()
    assert len(ds) == td.shape[0] == 60  # 3 copies x 20 steps
    assert td["next", "reward"].shape == (60, 1) and td["next", "cost"].shape == (60, 1)
    # the taken action's recorded probability is mu's table entry
    assert torch.allclose(td["behaviour_prob"], mu.probs[td["observation"], td["action"]])
    assert torch.allclose(td["behaviour_probs"], mu.probs[td["observation"]])
    # rewards are the model's expected rewards of the visited pairs
    model = small_env.model
    assert torch.allclose(td["next", "reward"][:, 0], model.reward[td["observation"], td["action"]])
    # in time order: within a trajectory, next observation t == observation t+1
    init = td["is_init"]
    assert init[0] and init[20] and init[40]
    cont = ~init[1:]
    assert torch.equal(td["next", "observation"][:-1][cont], td["observation"][1:][cont])
    # horizon 7: copies reset after steps 7 and 14, opening new trajectories
    assert init.reshape(3, 20)[:, [7, 14]].all() and init.sum() == 9
    assert td["next", "truncated"].reshape(3, 20)[:, [6, 13]].all()


def test_collect_seeded(small_env):
    a = collect(small_env, _mu(small_env), 15, seed=4).transitions()
    b = collect(small_env, _mu(small_env), 15, seed=4).transitions()
    c = collect(small_env, _mu(small_env), 15, seed=5).transitions()
    assert torch.equal(a["action"], b["action"]) and torch.equal(a["observation"], b["observation"])
    assert not torch.equal(a["action"], c["action"])


def test_behaviour_frequencies_follow_mu():
    env = envs.make("threshold_mdp", batch_size=[50])
    probs = torch.tensor([0.1, 0.2, 0.3, 0.4]).expand(400, 4)
    td = collect(env, TabularBehaviour(probs), 200, seed=0).transitions()
    freq = torch.bincount(td["action"], minlength=4).float() / td.shape[0]
    assert torch.allclose(freq, probs[0], atol=0.01)  # 10,000 draws: std < 0.005


def test_save_load_roundtrip_and_metadata(tmp_path, small_env):
    ds = collect(small_env, UniformBehaviour(3), 10, seed=0, metadata={"note": "x"})
    ds.save(tmp_path / "d")
    meta = json.loads((tmp_path / "d" / "safe_cce_dataset.json").read_text())
    assert meta["env"]["name"] == "random_mdp" and meta["seed"] == 0 and meta["num_steps"] == 10
    assert meta["num_envs"] == 3 and meta["behaviour"]["kind"] == "uniform" and meta["note"] == "x"
    assert "library_version" in meta
    back = BehaviourDataset.load(tmp_path / "d")
    a, b = ds.transitions(), back.transitions()
    for key in a.keys(include_nested=True, leaves_only=True):
        assert torch.equal(a[key], b[key]), key
    # the env rebuilds from the recorded config
    assert envs.make(meta["env"]).num_states == 6


def test_walk_buffer_in_order(small_env):
    ds = collect(small_env, UniformBehaviour(3), 10, seed=0)
    batches = [b["observation"] for b in ds.buffer]  # in-order sampler: one pass, insertion order
    assert torch.equal(torch.cat(batches), ds.transitions()["observation"])


# ------------------------------------------------------------------ bad input
def _td(small_env):
    return collect(small_env, _mu(small_env), 5, seed=0).transitions()


def test_missing_key(small_env):
    with pytest.raises(DatasetError, match="missing keys.*behaviour_prob.*RandomPolicy over A actions"):
        BehaviourDataset.from_transitions(_td(small_env).exclude("behaviour_prob"))
    with pytest.raises(DatasetError, match="missing keys") as err:  # no probability hint where none is missing
        BehaviourDataset.from_transitions(_td(small_env).exclude(("next", "cost")))
    assert "RandomPolicy" not in str(err.value)


def test_nan_reward(small_env):
    td = _td(small_env)
    td["next", "reward"][3] = float("nan")
    with pytest.raises(DatasetError, match=r"reward.*NaN or inf \(first at transition 3\)"):
        BehaviourDataset.from_transitions(td)


def test_zero_behaviour_probability(small_env):
    td = _td(small_env)
    td["behaviour_prob"][2] = 0.0
    td = td.exclude("behaviour_probs")
    with pytest.raises(DatasetError, match=r"behaviour_prob\[2\] = 0"):
        BehaviourDataset.from_transitions(td)


def test_inconsistent_behaviour_rows(small_env):
    td = _td(small_env)
    td["behaviour_prob"][1] = td["behaviour_prob"][1] * 0.5
    with pytest.raises(DatasetError, match="disagrees"):
        BehaviourDataset.from_transitions(td)


def test_wrong_shapes(small_env):
    td = _td(small_env)
    td.set(("next", "reward"), td["next", "reward"].expand(-1, 2).clone())
    with pytest.raises(DatasetError, match=r"reward.*\[T, 1\]"):
        BehaviourDataset.from_transitions(td)
    with pytest.raises(DatasetError, match="one batch dimension"):
        BehaviourDataset.from_transitions(_td(small_env).reshape(3, 5))


def test_out_of_order(small_env):
    with pytest.raises(DatasetError, match="is_init"):
        BehaviourDataset.from_transitions(_td(small_env)[1:])


def test_corrupt_and_truncated_files(tmp_path, small_env):
    ds = collect(small_env, UniformBehaviour(3), 10, seed=0)
    path = ds.save(tmp_path / "d")
    reward_file = next((path / "buffer").rglob("reward.memmap"))
    raw = bytearray(reward_file.read_bytes())
    raw[0] ^= 0xFF
    reward_file.write_bytes(bytes(raw))
    with pytest.raises(DatasetError, match="corrupt|NaN"):
        BehaviourDataset.load(path)
    path2 = ds.save(tmp_path / "e")
    action_file = next((path2 / "buffer").rglob("action.memmap"))
    action_file.write_bytes(action_file.read_bytes()[:8])
    with pytest.raises(DatasetError):
        BehaviourDataset.load(path2)
    (path2 / "safe_cce_dataset.json").write_text("{not json")
    with pytest.raises(DatasetError, match="corrupt"):
        BehaviourDataset.load(path2)
    with pytest.raises(DatasetError, match="not a safe_cce dataset"):
        BehaviourDataset.load(tmp_path / "nothing")
