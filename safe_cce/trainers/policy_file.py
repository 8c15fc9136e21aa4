"""The one policy-file schema (``final_policy.pt``): written by every pipeline, read by ``safe-cce evaluate``.

Every pipeline writes its final policy with :func:`save_policy_file`: a dict with
``"format_version"``, ``"kind"`` (``"table"``: a ``[S, A]`` ``"probs"`` table of a finite
benchmark; ``"vehicle"``: the vehicle recipe's policy parameters ``"theta"``; ``"parameters"``: the
``"theta"`` of any policy family, written by :func:`safe_cce.pipelines.offline_cce.run_offline_cce`), ``"benchmark"``,
``"algorithm"``, the training ``"config"`` and extras (``"theta"`` of a table policy, CAC's
replicas). ``safe-cce evaluate`` (:func:`safe_cce.pipelines.policy_evaluation.evaluate_policy_file`) reads the
``kind`` and ``benchmark`` fields; files written before the schema (no ``format_version``), a
bare ``[S, A]`` tensor and a dict with an ``"actor"`` module are still read (and CAC's
``"probs_replicas"`` of older files as ``"replica_probs"``). A run folder stands
for its ``final_policy.pt``.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any

import torch

__all__ = ["resolve_policy_path", "load_policy_file", "save_policy_file", "policy_kind", "is_vehicle_recipe_policy",
           "POLICY_FORMAT"]

POLICY_FORMAT = 1
_KINDS = ("table", "vehicle", "parameters")


def save_policy_file(out: str | Path, *, kind: str, benchmark: str, algorithm: str, config: dict,
                     probs: torch.Tensor | None = None, theta: torch.Tensor | None = None, **extra: Any) -> Path:
    """Write ``out/final_policy.pt`` in the one schema (see the module doc); returns its path.

    Args:
        out: the run folder.
        kind: ``"table"`` (needs ``probs`` ``[S, A]``), ``"vehicle"`` or ``"parameters"`` (need ``theta``).
        benchmark: the benchmark it was trained on.
        algorithm: ``"cce"``, ``"cac"``, ``"empirical-lp"``, ...
        config: the training config (JSON-like).
        probs, theta: the policy.
        **extra: further tensors or JSON-like entries (e.g. CAC's ``replica_probs``).

    Examples:
        >>> import tempfile
        >>> path = save_policy_file(tempfile.mkdtemp(), kind="table", benchmark="threshold_mdp", algorithm="cce",
        ...                         config={}, probs=torch.full((400, 4), 0.25))
        >>> policy_kind(load_policy_file(path)), load_policy_file(path)["benchmark"]
        ('table', 'threshold_mdp')
    """
    if kind not in _KINDS:
        raise ValueError(f"kind must be one of {_KINDS}; got {kind!r}.")
    if kind == "table" and (not isinstance(probs, torch.Tensor) or probs.dim() != 2):
        raise ValueError("a 'table' policy needs probs, a [S, A] tensor.")
    if kind in ("vehicle", "parameters") and not isinstance(theta, torch.Tensor):
        raise ValueError(f"a {kind!r} policy needs theta, a tensor of the policy parameters.")
    record: dict[str, Any] = {"format_version": POLICY_FORMAT, "kind": kind, "benchmark": benchmark,
                              "algorithm": algorithm, "config": config}
    if probs is not None:
        record["probs"] = probs.float()
    if theta is not None:
        record["theta"] = theta
    record.update(extra)
    path = Path(out) / "final_policy.pt"
    torch.save(record, path)
    return path


def policy_kind(obj: dict) -> str:
    """``"table"``, ``"vehicle"`` or ``"actor"``: the schema's ``kind``, or for older files what they hold."""
    if obj.get("format_version") is not None and obj.get("kind") in _KINDS:
        return obj["kind"]
    if "probs" in obj:
        return "table"
    if "actor" in obj:
        return "actor"
    return "vehicle" if is_vehicle_recipe_policy(obj) else "unknown"


def resolve_policy_path(path: str | Path) -> Path:
    """``path`` itself, or ``path/final_policy.pt`` for a run folder."""
    path = Path(path)
    if path.is_dir():
        inner = path / "final_policy.pt"
        if not inner.is_file():
            raise FileNotFoundError(f"{path} is a folder without final_policy.pt (a run folder gets one when its "
                                    "training finishes); pass a policy file or a finished run's folder.")
        return inner
    if not path.is_file():
        raise FileNotFoundError(f"no policy file at {path}.")
    return path


def is_vehicle_recipe_policy(obj: dict) -> bool:
    """A vehicle recipe's final_policy.pt written before the schema: {"theta", "config": VehicleConfig.to_dict()}."""
    cfg = obj.get("config")
    return "theta" in obj and isinstance(cfg, dict) and {"start", "hidden", "factorized", "mc_runs"} <= set(cfg)


def load_policy_file(path: str | Path) -> dict:
    """Read a policy file (see the module doc) as a dict; a bare tensor becomes ``{"probs": tensor}``."""
    path = resolve_policy_path(path)
    try:
        obj = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as err:  # noqa: BLE001 - unpickling fails in many ways, all meaning "unreadable"
        raise ValueError(f"cannot read policy file {path}: {type(err).__name__}: {err} "
                         "(truncated, or not written by torch.save?)") from None
    if isinstance(obj, torch.Tensor):
        obj = {"probs": obj}
    if isinstance(obj, dict) and "probs_replicas" in obj and "replica_probs" not in obj:
        # CAC files written before the one CAC pipeline named the replicas' tables so
        obj["replica_probs"] = obj.pop("probs_replicas")
    if not isinstance(obj, dict) or policy_kind(obj) == "unknown":
        keys = sorted(obj) if isinstance(obj, dict) else type(obj).__name__
        raise ValueError(f"policy file {path} holds {keys}; expected a dict with 'probs' (a [S, A] table, as in "
                         "final_policy.pt), 'actor' (a TorchRL actor module), or 'theta' with the vehicle recipe's "
                         "config, or a bare [S, A] tensor.")
    return obj
