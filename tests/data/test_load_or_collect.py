"""The one load-or-collect-and-check (safe_cce.data.torchrl_dataset.load_or_collect) of the finite and vehicle pipelines."""
from __future__ import annotations

import pytest
import torch

import safe_cce_envs as envs
from safe_cce.data.dataset import UniformBehaviour, collect
from safe_cce.data.torchrl_dataset import check_dataset_for_env, is_saved_dataset, load_or_collect, saved_digest


def _collector(env, calls):
    def collect_data():
        calls.append(1)
        return collect(env, UniformBehaviour(env.num_actions), 6, seed=0)
    return collect_data


def test_collects_once_then_loads_the_same_data(tmp_path):
    env = envs.make("threshold_mdp", batch_size=[3], horizon=6)
    calls: list = []
    first = load_or_collect(tmp_path / "d", _collector(env, calls))
    second = load_or_collect(tmp_path / "d", _collector(env, calls))
    assert calls == [1] and is_saved_dataset(tmp_path / "d") and len(saved_digest(tmp_path / "d")) >= 16
    assert torch.equal(first.transitions()["observation"], second.transitions()["observation"])
    assert load_or_collect(None, _collector(env, calls)) is not None and not is_saved_dataset(None) and calls == [1, 1]


def test_a_named_folder_without_data_is_an_error_and_a_foreign_dataset_is_refused(tmp_path):
    env = envs.make("chain_walk", batch_size=[2], horizon=6)
    with pytest.raises(FileNotFoundError, match="no dataset at .*collect one first"):
        load_or_collect(tmp_path / "none", _collector(env, []), required=True)
    load_or_collect(tmp_path / "d", _collector(env, []))
    other = envs.make("chain_walk", seed=3)
    with pytest.raises(ValueError, match="another chain_walk model"):
        load_or_collect(tmp_path / "d", _collector(env, []), check=lambda ds, p: check_dataset_for_env(ds, other, p))


def test_the_vehicle_dataset_is_checked_against_its_config(tmp_path):
    from safe_cce.vehicle.config import VehicleConfig, vehicle_dataset

    cfg = VehicleConfig(data_envs=2, data_steps=5)
    vehicle_dataset(cfg, tmp_path / "d")
    assert len(vehicle_dataset(cfg, tmp_path / "d")) == 10
    with pytest.raises(ValueError, match="was collected with"):
        vehicle_dataset(VehicleConfig(data_envs=2, data_steps=5, seed=1), tmp_path / "d")
