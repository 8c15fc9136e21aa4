"""Behaviour datasets of the benchmarks the way ``torchrl.data.datasets`` serves offline data.

TorchRL's built-in offline datasets (``MinariExperienceReplay``, ``D4RLExperienceReplay``, ...)
are :class:`~torchrl.data.datasets.BaseDatasetExperienceReplay` replay buffers built from a
dataset id and a ``root`` folder: the first construction downloads and memory-maps the data
under ``root``, later ones open the copy on disk; ``torchrl.data.datasets.load_dataset`` builds
them from ``"<prefix>:<dataset-id>"`` strings. :class:`SafeCCEOfflineDataset` is the same for
our benchmarks, where "download" means "collect with the behaviour policy" (deterministic in
the seed), and ``import safe_cce.data`` registers the prefix ``"safe_cce"`` (for this class)::

    import safe_cce.data
    from torchrl.data.datasets import load_dataset
    data = load_dataset("safe_cce:threshold_mdp", steps=20_000, seed=0, batch_size=256)
    batch = data.sample()                    # a random minibatch (TorchRL habits)
    transitions = data.transitions()         # all [T] in time order (what ETD/PTD need)
    data = load_dataset("safe_cce:runs/thr/dataset")   # or any folder written by BehaviourDataset.save

The folder layout is :meth:`safe_cce.data.dataset.BehaviourDataset.save`'s (validated and hash-checked
on load), so ``safe-cce collect``, ``run_finite_cce`` and this class read each other's data.

:func:`load_or_collect` is the one load-or-collect-and-check of the pipelines (the finite ones and
the vehicle's): the dataset saved in a folder, checked against the run, else collected and saved.

:func:`transitions_from_rollout` turns what a TorchRL pipeline produced (``env.rollout``, a
``Collector`` batch) into the dataset layout, and :func:`collect_benchmark` /
:func:`make_behaviour` are the collection step that ``safe-cce collect`` and
``run_finite_cce`` share.
"""
from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any, Callable

import torch
from tensordict import TensorDictBase
from torchrl.data.replay_buffers.writers import ImmutableDatasetWriter

from safe_cce.data.dataset import METADATA_FILE, BehaviourDataset, DatasetError, TabularBehaviour, UniformBehaviour, collect
from safe_cce.utils.attributes import optional_attribute

__all__ = [
    "SafeCCEOfflineDataset",
    "collect_benchmark",
    "make_behaviour",
    "transitions_from_rollout",
    "check_dataset_matches",
    "check_dataset_for_env",
    "load_or_collect",
    "is_saved_dataset",
    "saved_digest",
    "BEHAVIOURS",
    "default_root",
]

BEHAVIOURS = ("uniform", "lp-mixture", "benchmark")

# env settings that change how data is sampled or judged, not the model the data comes from
_MODEL_FREE_KEYS = {"batch_size", "horizon", "alpha", "gamma", "one_hot", "env_seed", "thresholds", "name", "model_file"}


def check_dataset_matches(metadata: dict, env, source: str | Path = "the dataset") -> None:
    """Refuse a dataset collected on another benchmark, or on another model of it.

    Off-policy estimates from another model's data are silently wrong, so this compares the
    dataset's metadata record (written by :func:`~safe_cce.data.dataset.collect`) with ``env.config``
    on every setting that defines the model (costs seed, sizes, cells, ...). Discount,
    thresholds, horizon and batch shape may differ. Records without env information pass.

    Args:
        metadata: :attr:`BehaviourDataset.metadata <safe_cce.data.dataset.BehaviourDataset.metadata>`.
        env: the benchmark env to train on (its ``config`` dict).
        source: where the dataset came from, for the message.

    Raises:
        ValueError: naming the mismatching settings as ``{setting: (dataset, env)}``.

    Examples:
        >>> import safe_cce_envs as envs
        >>> check_dataset_matches({"env": {"name": "chain_walk", "seed": 0}}, envs.make("chain_walk"))
    """
    env_cfg = metadata.get("env") or {}
    ref = dict(optional_attribute(env, "config", {}) or {})
    benchmark = ref.get("name")
    name = metadata.get("benchmark") or env_cfg.get("name")
    if name is not None and benchmark is not None and name != benchmark:
        raise ValueError(f"dataset {source} was collected on {name!r}, not {benchmark!r}; "
                         f"collect one on {benchmark} (safe-cce collect {ref.get('model_file', benchmark)} --out DIR).")
    # the threshold MDP has no random part: its seed only seeds sampling
    skip = _MODEL_FREE_KEYS | ({"seed"} if benchmark == "threshold_mdp" else set())
    diff = {k: (env_cfg[k], ref[k]) for k in ref if k not in skip and k in env_cfg and env_cfg[k] != ref[k]}
    if diff:
        raise ValueError(f"dataset {source} was collected on another {benchmark} model: {{setting: (dataset, "
                         f"training)}} = {diff}; build the env with matching arguments (safe-cce: --env-arg "
                         "KEY=VALUE) or collect a new dataset.")


def check_dataset_for_env(dataset: BehaviourDataset, env, source: str | Path = "the dataset") -> None:
    """Refuse a dataset of another model (:func:`check_dataset_matches`) or with another number of constraints."""
    check_dataset_matches(dataset.metadata, env, source)
    if dataset.num_constraints != env.num_constraints:
        raise ValueError(f"dataset {source} has {dataset.num_constraints} constraint(s), the env {env.num_constraints}.")


def is_saved_dataset(path: str | Path | None) -> bool:
    """Whether ``path`` is a folder written by :meth:`BehaviourDataset.save` (it holds the metadata record)."""
    return path is not None and (Path(path) / METADATA_FILE).is_file()


def saved_digest(path: str | Path | None) -> str | None:
    """The content hash a saved dataset's metadata record names (None for none, or a record without one).

    Files kept beside a dataset (e.g. its sufficient statistics) are named after it, so that a
    dataset rewritten in the same folder never reuses what belonged to the one it replaced.
    """
    if not is_saved_dataset(path):
        return None
    return json.loads((Path(path) / METADATA_FILE).read_text()).get("digest")


def load_or_collect(path: str | Path | None, collect_data: Callable[[], BehaviourDataset], *,
                    check: Callable[[BehaviourDataset, Path], None] | None = None,
                    required: bool = False) -> BehaviourDataset:
    """The dataset saved at ``path`` (loaded, hash-checked and ``check``-ed), else ``collect_data()`` saved there.

    The one load-or-collect-and-check of the pipelines (``run_finite_cce``, the vehicle's).

    Args:
        path: the dataset folder (None: collect and keep in memory only).
        collect_data: collects the dataset when none is saved at ``path``.
        check: ``check(dataset, path)`` raises ``ValueError`` when a loaded dataset does not fit the run
            (e.g. :func:`check_dataset_for_env`); collected data fit by construction.
        required: the user named ``path``: a folder without a dataset is an error, not a place to collect into.

    Raises:
        FileNotFoundError: ``required`` and no dataset at ``path``.

    Examples:
        >>> import tempfile, envs
        >>> folder = Path(tempfile.mkdtemp()) / "data"
        >>> env = envs.make("threshold_mdp", batch_size=[2], horizon=5)
        >>> first = load_or_collect(folder, lambda: collect(env, UniformBehaviour(4), 5, seed=0))
        >>> again = load_or_collect(folder, lambda: 1 / 0, check=lambda ds, p: check_dataset_for_env(ds, env, p))
        >>> len(first), len(again), saved_digest(folder) is not None
        (10, 10, True)
    """
    if is_saved_dataset(path):
        dataset = BehaviourDataset.load(path)
        if check is not None:
            check(dataset, Path(path))
        return dataset
    if required:
        raise FileNotFoundError(f"no dataset at {path}; collect one first (safe-cce collect).")
    dataset = collect_data()
    if path is not None:
        dataset.save(path)
    return dataset


def default_root() -> Path:
    """``~/.cache/torchrl/safe_cce``, where torchrl keeps its own offline datasets' folders."""
    return Path.home() / ".cache" / "torchrl" / "safe_cce"


def make_behaviour(name: str, env) -> Callable[[torch.Tensor], torch.Tensor]:
    """The behaviour policy ``name`` for ``env``.

    ``"uniform"``: mu(a|s) = 1/A (any env). ``"lp-mixture"``: the exact constrained LP optimum
    mixed 50/50 with the uniform policy (finite envs with a feasible LP; every action keeps
    probability >= 1/(2A)), the same as ``FiniteCCEConfig(behaviour="lp-mixture")``. ``"benchmark"``:
    the env's own ``behaviour_table`` (the scarce CMDP's, :func:`safe_cce_envs.scarce.scarce_behaviour`).
    """
    if name == "uniform":
        return UniformBehaviour(env.num_actions)
    if name == "lp-mixture":
        from safe_cce.cmdp.solvers import solve_cmdp_lp

        model = optional_attribute(env, "model")
        if model is None:
            raise ValueError("behaviour 'lp-mixture' needs a finite benchmark with an exact model; use 'uniform'.")
        lp = solve_cmdp_lp(model.to(dtype=torch.float64), env.thresholds.double())
        if not lp.feasible:
            raise ValueError("behaviour 'lp-mixture' needs a feasible LP; use 'uniform'.")
        return TabularBehaviour((0.5 * lp.policy + 0.5 / env.num_actions).float())
    if name == "benchmark":  # a benchmark's own behaviour policy (scarce_cmdp's env.behaviour_table)
        if optional_attribute(env, "behaviour_table") is None:
            raise ValueError("behaviour 'benchmark' needs a benchmark with its own behaviour policy (scarce_cmdp).")
        return TabularBehaviour(env.behaviour_table.float())
    raise ValueError(f"behaviour must be one of {list(BEHAVIOURS)}, got {name!r}.")


def collect_benchmark(
    benchmark: str,
    *,
    steps: int,
    envs: int = 1,
    behaviour: str = "uniform",
    seed: int = 0,
    horizon: int | None = None,
    env_kwargs: dict | None = None,
    progress: bool = False,
) -> BehaviourDataset:
    """Collect a behaviour dataset on a benchmark: ``envs`` copies, ``steps`` steps each.

    With the same arguments this is the dataset that ``run_finite_cce`` collects for
    ``FiniteCCEConfig(data_steps=steps, data_envs=envs, data_horizon=horizon, behaviour=...,
    seed=seed, env_kwargs=env_kwargs)``.

    Args:
        benchmark: a name of :data:`safe_cce_envs.BENCHMARKS`.
        steps: steps per env copy (>= 1).
        envs: parallel env copies B (>= 1); the dataset holds ``B * steps`` transitions.
        behaviour: ``"uniform"`` or ``"lp-mixture"`` (see :func:`make_behaviour`).
        seed: seeds the env and the action draws.
        horizon: steps before a copy is reset; default ``steps`` for finite benchmarks (one
            trajectory per copy), the benchmark's own horizon otherwise.
        env_kwargs: benchmark constructor arguments.
    """
    import safe_cce_envs as benchmarks

    env_kwargs = dict(env_kwargs or {})
    if isinstance(envs, bool) or not isinstance(envs, int) or envs < 1:
        raise ValueError(f"envs (parallel copies) must be an int >= 1, got {envs!r}.")
    if isinstance(steps, bool) or not isinstance(steps, int) or steps < 1:
        raise ValueError(f"steps must be an int >= 1, got {steps!r}.")
    for key in ("batch_size", "horizon"):
        if key in env_kwargs:
            raise ValueError(f"pass {key} through the envs/horizon arguments, not env_kwargs.")
    ref = benchmarks.make(benchmark, **env_kwargs)
    if horizon is None and isinstance(ref, benchmarks.FiniteCMDPEnv):
        horizon = steps
    extra = {} if horizon is None else {"horizon": int(horizon)}
    env = benchmarks.make(benchmark, **env_kwargs, batch_size=[envs], **extra)
    return collect(env, make_behaviour(behaviour, ref), steps, seed=seed, progress=progress,
                   metadata={"benchmark": benchmark, "behaviour_name": behaviour})


def transitions_from_rollout(
    td: TensorDictBase,
    *,
    log_prob_key: Any = "action_log_prob",
    logits_key: Any = "logits",
    action_key: Any = "action",
    previous: TensorDictBase | None = None,
    warn: bool = True,
) -> TensorDictBase:
    """A TorchRL rollout or collector batch ``[*B, T]`` as dataset transitions ``[B * T]``.

    The output has the keys of the dataset layout (``observation``, ``action`` as indices,
    ``behaviour_prob``, ``is_init``, ``("next", {observation, reward, cost, terminated, ...})``,
    and ``behaviour_probs`` when logits are present), trajectory-major: the time series of
    copy 0, then copy 1, ... (the order ETD needs); see
    :func:`~safe_cce.data.layout.standardize_transitions` for the forms it reads.

    ``is_init`` marks true trajectory starts only: it is the ``InitTracker`` key when the env has
    one, else ``time_step == 0`` or ``step_count == 0``, else the previous step's ``done``. A batch
    cut (a collector batch that begins mid-trajectory) is not a start: it is written as
    ``segment_start`` (always present, so batches concatenate), and batches stored one after the
    other keep the data's start distribution.
    When the data cannot tell whether a copy's first row starts a trajectory (none of the keys
    above), trajectory ids and ``previous`` decide (a row whose trajectory id appears in the
    previous batch continues it); otherwise it is taken for a start, with a warning.

    Args:
        td: ``env.rollout(...)`` / a ``Collector`` batch with batch ``[*B, T]`` (time last),
            produced by an actor that writes ``log_prob_key`` (e.g.
            ``population.actor(theta)``, whose ``ProbabilisticActor`` writes
            ``"action_log_prob"``) or ``logits_key``. Actions may be indices or one-hot.
        previous: the previous batch of the same collector (raw or converted), when this one is
            not the first: its ``("collector", "traj_ids")`` tell continuations from starts.
        warn: warn when starts had to be assumed.

    Raises:
        DatasetError: no behaviour log-probability or logits to read mu(a_t|s_t) from, or
            the result fails :func:`~safe_cce.data.dataset.validate_transitions`.
    """
    from safe_cce.data.dataset import validate_transitions
    from safe_cce.data.layout import SEGMENT_START, TRAJ_IDS, action_indices, standardize_transitions

    if td.batch_dims < 1:
        raise DatasetError("a rollout needs a time dimension: batch [T] or [*B, T].")
    keys = set(td.keys(include_nested=True, leaves_only=True))
    out = td.clone(False)
    n = td.batch_size.numel()
    if action_key not in keys:
        raise DatasetError(f"the rollout has no {action_key!r}: pass action_key= naming the actions.")
    raw_action = td.get(action_key)
    action = action_indices(raw_action.reshape(n, *raw_action.shape[td.batch_dims:]), n).reshape(td.batch_size)
    out.set("action", action)
    if logits_key in keys:
        probs = torch.softmax(td.get(logits_key).float(), dim=-1)
        out.set("behaviour_probs", probs)
        prob = probs.gather(-1, action.long().unsqueeze(-1)).squeeze(-1)
    elif log_prob_key in keys:
        prob = td.get(log_prob_key).float().exp()
    else:
        raise DatasetError(
            f"the rollout has neither {log_prob_key!r} nor {logits_key!r}: the behaviour probability "
            "mu(a_t|s_t) of each taken action must be recorded (drive the env with a ProbabilisticActor "
            "with return_log_prob=True, e.g. population.actor(theta))."
        )
    out.set("behaviour_prob", prob.reshape(td.batch_size))
    if "is_init" in keys:
        is_init = td.get("is_init").reshape(td.batch_size).clone()
    elif "time_step" in keys:
        is_init = td.get("time_step").reshape(td.batch_size) == 0
    elif "step_count" in keys:
        is_init = td.get("step_count").reshape(td.batch_size) == 0
    else:
        from safe_cce.data.layout import ended_steps, starts_from_done

        ended = ended_steps(td)
        if ended is None:
            raise DatasetError("the rollout has no is_init, time_step, step_count or done to find trajectory "
                               "starts; add torchrl's InitTracker transform to the env.")
        is_init = starts_from_done(ended)
        first = torch.ones(td.batch_size[:-1], dtype=torch.bool)
        if TRAJ_IDS in keys and previous is not None:
            if TRAJ_IDS not in previous.keys(include_nested=True, leaves_only=True):
                raise DatasetError("previous= needs ('collector', 'traj_ids') to tell continuations from starts.")
            seen = previous.get(TRAJ_IDS).reshape(-1)
            first = ~torch.isin(td.get(TRAJ_IDS)[..., 0], seen)
        elif warn:
            import warnings

            warnings.warn(
                "the rollout has no is_init (InitTracker), time_step or step_count: the first row of each env copy "
                "is taken for a trajectory start, but a collector batch after the first begins mid-trajectory. Add "
                "torchrl's InitTracker transform to the env, or pass previous= (the previous batch, with the "
                "collector's traj_ids).", UserWarning, stacklevel=2)
        is_init[..., 0] = first
    out.set("is_init", is_init)
    out = standardize_transitions(out, warn=False)
    if SEGMENT_START not in out.keys():  # every batch the same keys, so batches concatenate and extend a buffer
        out.set(SEGMENT_START, torch.zeros(out.batch_size, dtype=torch.bool))
    validate_transitions(out)
    return out


def _spec_name(benchmark: str, behaviour: str, steps: int, envs: int, horizon: int | None, seed: int,
               env_kwargs: dict) -> str:
    name = f"{benchmark}-{behaviour}-T{steps}-B{envs}-H{horizon or 'default'}-seed{seed}"
    if env_kwargs:
        tag = hashlib.sha256(json.dumps(env_kwargs, sort_keys=True).encode()).hexdigest()[:10]
        name += f"-{tag}"
    return name


class SafeCCEOfflineDataset(BehaviourDataset):
    """A behaviour dataset of a benchmark, built from an id and a ``root`` as TorchRL's offline datasets are.

    Built like torchrl's offline datasets: from a dataset id and a ``root``. The id is a
    benchmark name (the data are then collected on first use into
    ``root/<benchmark>-<behaviour>-T<steps>-B<envs>-H<horizon>-seed<seed>[-<kwargs hash>]`` and
    reopened from there later), or the path of a folder written by
    :meth:`~safe_cce.data.dataset.BehaviourDataset.save` / ``safe-cce collect`` (``root`` is then unused).

    Args:
        dataset_id: benchmark name or dataset folder.
        batch_size: default minibatch size of :meth:`sample` (None: pass it to ``sample``).

    Keyword Args:
        root: folder of generated datasets (default: :func:`default_root`,
            ``~/.cache/torchrl/safe_cce``).
        steps, envs, behaviour, seed, horizon, env_kwargs: how to collect a named dataset
            (see :func:`collect_benchmark`); ignored for a folder.
        download: collect a named dataset that is not on disk yet (default True); False
            raises instead.
        sampler: defaults to an in-order :class:`SamplerWithoutReplacement` (``shuffle=False``),
            so consecutive ``sample()`` calls walk the data in time order; pass
            ``SamplerWithoutReplacement()`` or ``RandomSampler()`` for shuffled minibatches.
        transform, prefetch, pin_memory, collate_fn: as for any TorchRL replay buffer.

    Attributes:
        metadata: the dataset's metadata record (env, behaviour policy, seed, sizes, hash).
        data_path: the dataset folder.

    Examples:
        >>> import tempfile
        >>> data = SafeCCEOfflineDataset("threshold_mdp", batch_size=32, steps=200, root=tempfile.mkdtemp())
        >>> data.sample()["next", "cost"].shape, len(data)
        (torch.Size([32, 1]), 200)
        >>> isinstance(data, BehaviourDataset)  # what every evaluator takes
        True
    """

    available_datasets = ("chain_walk", "random_mdp", "threshold_mdp", "vehicle")

    def __init__(
        self,
        dataset_id: str | Path,
        batch_size: int | None = None,
        *,
        root: str | Path | None = None,
        steps: int = 20_000,
        envs: int = 1,
        behaviour: str = "uniform",
        seed: int = 0,
        horizon: int | None = None,
        env_kwargs: dict | None = None,
        download: bool = True,
        sampler=None,
        transform=None,
        prefetch: int | None = None,
        pin_memory: bool = False,
        collate_fn=None,
    ) -> None:
        self.dataset_id = str(dataset_id)
        self.root = root if root is not None else default_root()
        folder = Path(self.dataset_id)
        import safe_cce_envs as benchmarks

        if (folder / METADATA_FILE).is_file():
            self._data_path = folder  # a dataset folder (validated and hash-checked by load below)
        elif self.dataset_id not in benchmarks.BENCHMARKS:
            raise DatasetError(
                f"{self.dataset_id!r} is neither a dataset folder (no {METADATA_FILE} in it) nor a benchmark; "
                f"pass a folder written by BehaviourDataset.save / safe-cce collect, or one of "
                f"{sorted(benchmarks.BENCHMARKS)}."
            )
        else:
            env_kwargs = dict(env_kwargs or {})
            self._data_path = self.root / _spec_name(self.dataset_id, behaviour, steps, envs, horizon, seed, env_kwargs)
            if not self._is_downloaded():
                if not download:
                    raise FileNotFoundError(f"no dataset at {self._data_path} and download=False.")
                collect_benchmark(self.dataset_id, steps=steps, envs=envs, behaviour=behaviour, seed=seed,
                                  horizon=horizon, env_kwargs=env_kwargs).save(self._data_path)
        loaded = BehaviourDataset.load(self._data_path)
        super().__init__(
            loaded.storage, loaded.metadata, data_path=self._data_path, sampler=sampler,
            writer=ImmutableDatasetWriter(), batch_size=batch_size, transform=transform, prefetch=prefetch,
            pin_memory=pin_memory, collate_fn=collate_fn,
        )
        self.root = root if root is not None else default_root()
