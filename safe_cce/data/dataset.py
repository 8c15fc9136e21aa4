"""Behaviour datasets: one fixed set of transitions in a TorchRL replay buffer.

Layout (TorchRL's TED convention), one row per transition ``t``::

    observation, action, behaviour_prob (mu(a_t|s_t)), behaviour_probs ([A], mu(.|s_t)),
    is_init (True where a trajectory starts), next/{observation, reward [1], cost [K],
    done, terminated, truncated}

Rows are stored trajectory by trajectory, so walking the buffer in insertion order
(``dataset.transitions()`` or an in-order sampler) gives the time order TD needs; the
trajectories of B parallel env copies follow one another, each opened by ``is_init``.
"""
from __future__ import annotations

import contextlib
import hashlib
import json
import logging
import time
from pathlib import Path
from typing import Any, Callable

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import LazyMemmapStorage, LazyTensorStorage, TensorDictReplayBuffer
from torchrl.data.datasets import BaseDatasetExperienceReplay
from torchrl.data.replay_buffers.samplers import SamplerWithoutReplacement
from tqdm.auto import trange

from safe_cce.data.behaviours import PopulationBehaviour, TabularBehaviour, UniformBehaviour  # noqa: F401  (re-exported)
from safe_cce.utils.attributes import optional_attribute

__all__ = [
    "BehaviourDataset",
    "TabularBehaviour",
    "UniformBehaviour",
    "PopulationBehaviour",
    "collect",
    "validate_transitions",
    "nonfinite_error",
    "DatasetError",
]

METADATA_FILE = "safe_cce_dataset.json"
FORMAT_VERSION = 1
REQUIRED_KEYS = (
    "observation",
    "action",
    "behaviour_prob",
    "is_init",
    ("next", "observation"),
    ("next", "reward"),
    ("next", "cost"),
    ("next", "terminated"),
)


@contextlib.contextmanager
def _quiet_storage_logs():
    """Silence torchrl's INFO line on storage initialisation ("Initialized LazyTensorStorage ...").

    It is printed (with colour codes, to stdout) every time a dataset is built or loaded and says
    nothing a user needs; warnings and errors still show.
    """
    logger = logging.getLogger("torchrl")
    level = logger.level
    logger.setLevel(max(level, logging.WARNING))
    try:
        yield
    finally:
        logger.setLevel(level)


class DatasetError(ValueError):
    """A behaviour dataset is malformed, inconsistent or corrupt."""


# --------------------------------------------------------------------------- validation
def nonfinite_error(td: TensorDictBase, key) -> DatasetError | None:
    """The error for a floating entry of ``td`` (``[T, ...]``) holding NaN or inf, naming its first row; else None.

    Examples:
        >>> from tensordict import TensorDict
        >>> str(nonfinite_error(TensorDict({"reward": torch.tensor([0.0, float("nan")])}, [2]), "reward"))
        "'reward' contains NaN or inf (first at transition 1); clean or re-collect the data."
    """
    value = td.get(key)
    if not value.is_floating_point() or bool(torch.isfinite(value).all()):
        return None
    t = (~torch.isfinite(value)).reshape(td.batch_size.numel(), -1).any(-1).nonzero()[0].item()
    return DatasetError(f"{key!r} contains NaN or inf (first at transition {t}); clean or re-collect the data.")


def validate_transitions(td: TensorDictBase, *, num_actions: int | None = None, ordered: bool = True,
                         needs_behaviour: bool = True) -> None:
    """Check a transitions TensorDict ``[T]`` against the dataset layout; raise :class:`DatasetError`.

    Checks: 1-D batch, required keys, shapes, NaN/inf in floating entries, behaviour
    probabilities in ``(0, 1]`` for every taken action, actions in range, and that
    ``behaviour_probs`` (when present) is a distribution agreeing with ``behaviour_prob``.
    With ``ordered`` (estimators that walk the data in time order) also that the first row opens
    a trajectory or a segment (``is_init`` / ``segment_start``); False for counts-only estimators,
    which read an unordered or wrapped buffer as well. Other TorchRL forms of the same data
    (``action_log_prob``, one-hot actions, ``[*B, T]``, ...) are made canonical by
    :func:`safe_cce.data.layout.standardize_transitions` first. ``needs_behaviour=False`` (an
    estimator without importance ratios) lets ``behaviour_prob`` be absent.
    """
    if td.batch_dims != 1:
        raise DatasetError(f"transitions must have one batch dimension [T]; got batch_size {tuple(td.batch_size)}.")
    T = td.batch_size[0]
    if T == 0:
        raise DatasetError("the dataset holds no transitions.")
    keys = set(td.keys(include_nested=True, leaves_only=True))
    # estimators without importance ratios (LSTDQ) need no behaviour probabilities; given ones are still checked
    missing = [k for k in REQUIRED_KEYS if k not in keys and (needs_behaviour or k != "behaviour_prob")]
    if missing:
        hint = ("; the behaviour's probability of each taken action: collect with a ProbabilisticActor that records "
                "it (return_log_prob=True writes action_log_prob; population.actor(theta) does), or, for torchrl's "
                "RandomPolicy over A actions, set it yourself: td.set('behaviour_prob', torch.full(td.shape, 1 / A))"
                if "behaviour_prob" in missing else "")
        raise DatasetError(
            f"missing keys {missing}; a behaviour dataset needs {list(REQUIRED_KEYS)} "
            f"(collect it with safe_cce.data.dataset.collect){hint}."
        )
    prob = td.get("behaviour_prob", None)
    if prob is not None and prob.shape != (T,):
        raise DatasetError(f"'behaviour_prob' must be [T] = [{T}]; got {tuple(prob.shape)}.")
    # before the NaN/inf scan: a log-probability of -inf (a taken action of probability 0) is this error
    bad = torch.zeros(T, dtype=torch.bool) if prob is None else (prob <= 0) | (prob > 1 + 1e-6)
    if bad.any():
        t = bad.nonzero()[0].item()
        raise DatasetError(
            f"behaviour_prob[{t}] = {prob[t].item():.10g}: the behaviour probability of a taken action must lie in "
            "(0, 1]; importance ratios pi/mu are undefined otherwise. Record mu(a_t|s_t) of the policy that acted"
            " (an action_log_prob of -inf is a probability of 0)."
        )
    for key in keys:
        error = nonfinite_error(td, key)
        if error is not None:
            raise error
    reward, cost = td.get(("next", "reward")), td.get(("next", "cost"))
    if reward.shape != (T, 1):
        raise DatasetError(f"('next', 'reward') must be [T, 1] = [{T}, 1]; got {tuple(reward.shape)}.")
    if cost.dim() != 2 or cost.shape[0] != T:
        raise DatasetError(f"('next', 'cost') must be [T, K]; got {tuple(cost.shape)}.")
    action = td.get("action")
    if action.shape != (T,) or action.is_floating_point():
        raise DatasetError(f"'action' must be integer indices [T] = [{T}]; got {action.dtype} {tuple(action.shape)} "
                           "(one-hot [T, A] rows are read by safe_cce.data.layout.standardize_transitions, which "
                           "every evaluator applies).")
    if "behaviour_probs" in keys:
        probs = td.get("behaviour_probs")
        if probs.dim() != 2 or probs.shape[0] != T:
            raise DatasetError(f"'behaviour_probs' must be [T, A]; got {tuple(probs.shape)}.")
        num_actions = num_actions or probs.shape[1]
        if probs.shape[1] != num_actions:
            raise DatasetError(f"'behaviour_probs' has {probs.shape[1]} actions, expected {num_actions}.")
        if (probs < 0).any() or not torch.allclose(probs.sum(-1), torch.ones_like(probs[:, 0]), atol=1e-4):
            raise DatasetError("'behaviour_probs' rows must be non-negative and sum to 1.")
        taken = probs.gather(-1, action.long().clamp(0, num_actions - 1)[:, None])[:, 0]
        if prob is not None and not torch.allclose(taken, prob, atol=1e-5):
            raise DatasetError("'behaviour_prob' disagrees with 'behaviour_probs' at the taken actions.")
    if num_actions is not None and action.numel() and (action.min() < 0 or action.max() >= num_actions):
        raise DatasetError(f"actions must lie in [0, {num_actions}); got range [{action.min()}, {action.max()}].")
    first = bool(td.get("is_init").reshape(T)[0]) or ("segment_start" in keys and bool(td.get("segment_start")[0]))
    if ordered and not first:
        raise DatasetError("the first transition must open a trajectory (is_init[0] is False): data out of order? "
                           "(data that begin mid-trajectory, e.g. one collector batch, go through "
                           "safe_cce.data.layout.standardize_transitions, which marks the cut)")


def _digest(td: TensorDictBase) -> str:
    """A content hash of every leaf, so a corrupt or edited file is never used silently."""
    h = hashlib.sha256()
    for key in sorted(td.keys(include_nested=True, leaves_only=True), key=str):
        h.update(str(key).encode())
        h.update(td.get(key).contiguous().cpu().numpy().tobytes())
    return h.hexdigest()


# --------------------------------------------------------------------------- dataset
class BehaviourDataset(BaseDatasetExperienceReplay):
    """A behaviour dataset: a TorchRL offline dataset (a replay buffer) of transitions plus what it is.

    The one dataset type of the library: :func:`collect` returns it, :meth:`load` reads it,
    ``torchrl.data.datasets.load_dataset("safe_cce:...")`` builds its subclass
    :class:`~safe_cce.data.torchrl_dataset.SafeCCEOfflineDataset`, and every evaluator takes it (or any
    TensorDict replay buffer of the same layout) as is. The default sampler walks the data in
    insertion (time) order, one batch of everything unless ``batch_size`` says otherwise.

    Args:
        storage: the TorchRL storage holding the transitions in trajectory order.
        metadata: env name and arguments, behaviour policy, seed, sizes, library version.

    Keyword Args:
        data_path: the folder the data were loaded from (None for data in memory).
        sampler, writer, batch_size, transform, prefetch, pin_memory, collate_fn: as for any
            TorchRL replay buffer.

    Examples:
        >>> import safe_cce_envs as envs
        >>> env = envs.make("threshold_mdp", batch_size=[4], horizon=10)
        >>> ds = collect(env, UniformBehaviour(env.num_actions), num_steps=10, seed=0)
        >>> isinstance(ds, TensorDictReplayBuffer), len(ds), ds.sample()["next", "cost"].shape
        (True, 40, torch.Size([40, 1]))
    """

    def __init__(self, storage, metadata: dict | None = None, *, data_path: str | Path | None = None, sampler=None,
                 writer=None, batch_size: int | None = None, transform=None, prefetch: int | None = None,
                 pin_memory: bool = False, collate_fn=None) -> None:
        if isinstance(storage, TensorDictReplayBuffer):  # a buffer handed over: share its storage
            storage = storage.storage
        if sampler is None:
            sampler = SamplerWithoutReplacement(shuffle=False, drop_last=False)
        super().__init__(storage=storage, sampler=sampler, writer=writer, batch_size=batch_size, transform=transform,
                         prefetch=prefetch, pin_memory=pin_memory, collate_fn=collate_fn)
        self.metadata = dict(metadata or {})
        self._data_path = None if data_path is None else Path(data_path)
        self.root = None if data_path is None else self._data_path.parent

    @classmethod
    def from_transitions(cls, td: TensorDictBase, metadata: dict | None = None, *, memmap: bool = False):
        """Store a transitions TensorDict ``[T]`` (validated) in a dataset read in time order."""
        validate_transitions(td)
        T = td.batch_size[0]
        meta = dict(metadata or {})
        meta.setdefault("num_transitions", T)
        meta["num_constraints"] = td.get(("next", "cost")).shape[-1]
        ds = BehaviourDataset(LazyMemmapStorage(T) if memmap else LazyTensorStorage(T), meta, batch_size=T)
        with _quiet_storage_logs():
            ds.extend(td)
        return ds

    @property
    def data_path(self) -> Path | None:
        """The folder the data were loaded from (None for data built in memory)."""
        return self._data_path

    @property
    def data_path_root(self) -> Path | None:
        return None if self._data_path is None else self._data_path.parent

    def _is_downloaded(self) -> bool:
        return self._data_path is not None and (self._data_path / METADATA_FILE).is_file()

    @property
    def buffer(self) -> "BehaviourDataset":
        """The replay buffer: the dataset itself (for code written when it wrapped one)."""
        return self

    @property
    def behaviour_dataset(self) -> "BehaviourDataset":
        """The dataset itself (for code written when the TorchRL class wrapped this one)."""
        return self

    def transitions(self) -> TensorDict:
        """All transitions ``[T]`` in stored (time) order, whatever the sampler (without the buffer's
        ``"index"``: the storage's bookkeeping, by which trajectories picked out of these rows would read
        as a sampler's slices, :func:`~safe_cce.data.layout.sliced_rows`)."""
        td = self.storage[:]
        return td.exclude("index") if "index" in td.keys() else td

    @property
    def num_constraints(self) -> int:
        return int(self.metadata["num_constraints"])

    def save(self, path: str | Path) -> Path:
        """Write the buffer with its own ``dumps`` (memmap) and a metadata record beside it."""
        path = Path(path)
        path.mkdir(parents=True, exist_ok=True)
        self.dumps(path / "buffer")
        meta = dict(self.metadata, format_version=FORMAT_VERSION, digest=_digest(self.transitions()))
        (path / METADATA_FILE).write_text(json.dumps(meta, indent=1))
        return path

    @classmethod
    def load(cls, path: str | Path) -> "BehaviourDataset":
        """Load a dataset written by :meth:`save`, validating layout, values and content hash.

        Raises:
            DatasetError: missing or unreadable files, a layout error, or a content hash
                mismatch (a corrupt or modified dataset).
        """
        path = Path(path)
        meta_file = path / METADATA_FILE
        if not meta_file.is_file():
            raise DatasetError(f"{path} is not a safe_cce dataset: {METADATA_FILE} is missing.")
        try:
            meta = json.loads(meta_file.read_text())
            T = int(meta["num_transitions"])
        except (json.JSONDecodeError, KeyError, ValueError, TypeError) as err:
            raise DatasetError(f"{meta_file} is corrupt ({err}); re-collect or restore the dataset.") from err
        ds = BehaviourDataset(LazyMemmapStorage(T), meta, data_path=path, batch_size=T)
        try:
            with _quiet_storage_logs():
                ds.loads(path / "buffer")
                td = ds.transitions()
        except Exception as err:  # torchrl raises many kinds here; all mean the same to the user
            raise DatasetError(f"cannot read the replay buffer under {path / 'buffer'}: {err}") from err
        if len(ds) != T:
            raise DatasetError(f"{path} holds {len(ds)} transitions but its metadata says {T}: truncated file?")
        validate_transitions(td)
        if meta.get("digest") != _digest(td):
            raise DatasetError(f"the content of {path} does not match its recorded hash: the dataset is corrupt or was modified.")
        return ds


# --------------------------------------------------------------------------- collection
def _check_collect_arguments(env, behaviour, num_steps) -> None:
    """What :func:`collect` refuses before its first step: a non-integer count, a behaviour that is no callable or of another action count."""
    if isinstance(num_steps, bool) or not isinstance(num_steps, int) or num_steps < 1:
        raise ValueError(f"num_steps must be an integer >= 1 (steps per env copy), got {num_steps!r}.")
    if not callable(behaviour):
        raise TypeError(f"behaviour must be a callable obs -> action probabilities [*B, A] (e.g. UniformBehaviour(A) "
                        f"or TabularBehaviour(table)), got {behaviour!r}; the names ('uniform', ...) are for "
                        "collect_benchmark / safe-cce collect.")
    A = getattr(behaviour, "num_actions", None)
    n = getattr(optional_attribute(env, "action_spec"), "n", None) or optional_attribute(env, "num_actions")
    if A is not None and n is not None and int(A) != int(n):
        raise ValueError(f"the behaviour has {A} actions but the env has {n}; build it for this env "
                         f"(e.g. UniformBehaviour({n})).")


def collect(
    env,
    behaviour: Callable[[torch.Tensor], torch.Tensor],
    num_steps: int,
    *,
    seed: int = 0,
    progress: bool = False,
    metadata: dict[str, Any] | None = None,
) -> BehaviourDataset:
    """Run a behaviour policy in a (batched) env and store every transition.

    Each of the env's B copies takes ``num_steps`` steps (``B * num_steps`` transitions);
    copies that hit the horizon are reset and a new trajectory opens (``is_init``). Actions
    are drawn with one ``torch.multinomial`` call per step from a generator seeded by
    ``seed`` (the env is seeded with it too), so the same seed gives the same dataset.

    Args:
        env: a TorchRL env of this library (a discrete ``"action"``, a reward spec with cost).
        behaviour: maps observations ``[*B, ...]`` to action probabilities ``[*B, A]``
            (e.g. :class:`TabularBehaviour`); its ``describe()`` goes into the metadata.
        num_steps: steps per env copy.
        seed: seed of the env and of the action draws.
        progress: show a tqdm bar.
        metadata: extra entries for the metadata record.

    Returns:
        a :class:`BehaviourDataset` in trajectory order.
    """
    _check_collect_arguments(env, behaviour, num_steps)
    import safe_cce

    gen = torch.Generator().manual_seed(int(seed))
    env.set_seed(int(seed))
    batch = env.batch_size
    td = env.reset()
    is_init = torch.ones(*batch, 1, dtype=torch.bool)
    frames = []
    for _ in trange(num_steps, disable=not progress, desc="collect", leave=False):
        probs = behaviour(td.get("observation")).to(torch.float32)
        flat = probs.reshape(-1, probs.shape[-1])
        action = torch.multinomial(flat, 1, generator=gen).reshape(batch)
        td.set("action", action)
        td.set("behaviour_probs", probs)
        td.set("behaviour_prob", flat.gather(-1, action.reshape(-1, 1)).reshape(batch))
        td.set("is_init", is_init)
        td, nxt = env.step_and_maybe_reset(td)
        # an env's private state keys ("_state", ...) are its business, not the dataset's
        private = [k for k in td.keys(include_nested=True, leaves_only=True)
                   if (k if isinstance(k, str) else k[-1]).startswith("_")]
        frames.append(td.exclude("logits", *private, inplace=False))
        is_init = td.get(("next", "done")).clone()
        td = nxt
    data = torch.stack(frames, dim=len(batch))  # [*B, T]: one trajectory per copy, in time order
    data = data.reshape(-1)
    data.set("is_init", data.get("is_init").reshape(-1))
    meta = {
        "env": optional_attribute(env, "config", {"name": type(env).__name__}),
        "behaviour": behaviour.describe() if hasattr(behaviour, "describe") else {"kind": type(behaviour).__name__},
        "seed": int(seed),
        "num_steps": int(num_steps),
        "num_envs": int(torch.Size(batch).numel()),
        "library_version": safe_cce.__version__,
        "created": time.strftime("%Y-%m-%dT%H:%M:%S"),
    }
    meta.update(metadata or {})
    return BehaviourDataset.from_transitions(data, meta)
