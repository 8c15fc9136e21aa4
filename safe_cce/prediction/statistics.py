"""Sufficient statistics of a tabular behaviour dataset: counts and signal sums per (s, a, s').

With one-hot (tabular) value features every linear TD fixed point, and the certainty-equivalent
model, is a function of a few sums over the transitions that share a triple ``(s, a, s')``.
:class:`TabularStatistics` accumulates them in one pass, so an evaluator built on them costs the
same whatever the number of transitions T, and a dataset of 10^7 transitions is stored in
kilobytes to megabytes (one row per distinct triple, never more than ``S * A * (S + 1)``).
"""
from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path

import torch
from tensordict import TensorDictBase
from torchrl.data import ReplayBuffer

from safe_cce.data.keys import DatasetKeys
from safe_cce.data.dataset import DatasetError, validate_transitions
from safe_cce.data.layout import TRAJ_IDS, action_indices, check_recorded_probabilities, standardize_transitions

__all__ = ["TabularStatistics", "as_transitions", "joined_batches", "states_for", "index_state_count", "STATISTICS_FILE"]

STATISTICS_FILE = "tabular_statistics.pt"
_FORMAT_VERSION = 1
_TENSORS = ("index", "count", "inv_mu", "signal_sum", "signal_sq", "signal_inv_mu", "start_count",
            "signal_min", "signal_max")


def as_transitions(dataset, keys: DatasetKeys | None = None, *, ordered: bool = True) -> TensorDictBase:
    """The transitions ``[T]`` of any dataset form this library reads, in the dataset layout.

    Accepts a :class:`~safe_cce.data.dataset.BehaviourDataset`, the TorchRL dataset class
    (:class:`~safe_cce.data.torchrl_dataset.SafeCCEOfflineDataset`), any TorchRL replay buffer, a
    transitions TensorDict itself (``[T]`` or ``[*B, T]``), or a list of a collector's batches in
    the order it gave them (:func:`joined_batches`); ``keys`` (a
    :class:`~safe_cce.data.keys.DatasetKeys`) says where a dataset with other names keeps each entry,
    and :func:`~safe_cce.data.layout.standardize_transitions` reads TorchRL's forms of the entries
    (``action_log_prob``, one-hot actions, ``[T]`` costs, collector trajectory ids, a missing
    ``is_init``). Data in the layout come back unchanged.

    Args:
        ordered: the caller walks the rows in time order (ETD, PTD): trajectories must be in
            sequence, and a wrapped circular buffer without trajectory ids is refused. False for
            estimators that only count transitions.
    """
    if isinstance(dataset, (list, tuple)):
        dataset = joined_batches(dataset)
    if isinstance(dataset, TensorDictBase):
        td = dataset
    elif hasattr(dataset, "transitions"):
        td = dataset.transitions()
    elif isinstance(dataset, ReplayBuffer):
        td = dataset[:]
        if ordered and _wrapped(dataset) and TRAJ_IDS not in td.keys(include_nested=True, leaves_only=True):
            raise DatasetError(
                f"the replay buffer is a full circular buffer that has wrapped ({dataset.write_count} writes into "
                f"{len(dataset)} slots): its rows are not in time order and its oldest trajectory is cut. ETD and "
                "PTD walk the data in time order: keep the Collector's ('collector', 'traj_ids') in the data, use a "
                "storage that holds all of it, or use a counts-only (tabular) estimator, which reads it as is.")
    else:
        raise TypeError(
            f"expected a BehaviourDataset, a TorchRL replay buffer, a transitions TensorDict or a list of collector "
            f"batches; got {type(dataset).__name__}."
        )
    return standardize_transitions(td, keys, ordered=ordered)


def joined_batches(batches) -> TensorDictBase:
    """Collector batches kept in a list, in the order the collector gave them, as one TensorDict.

    Each batch is ``[T_i]`` or ``[*B, T_i]`` (one row of ``B`` per env copy); they are joined along time,
    so a copy's trajectory that runs on from one batch into the next stays one trajectory (the layout's
    continuity check names the first row where a join does not run on: batches of different collectors,
    or out of order).

    Examples:
        >>> from tensordict import TensorDict
        >>> joined_batches([TensorDict({"x": torch.zeros(2, 3)}, [2, 3]), TensorDict({"x": torch.ones(2, 1)}, [2, 1])]).batch_size
        torch.Size([2, 4])
    """
    batches = list(batches)
    if not batches or not all(isinstance(b, TensorDictBase) for b in batches):
        kinds = sorted({type(b).__name__ for b in batches}) or ["nothing"]
        raise TypeError(f"a list of data must hold the collector's TensorDict batches; got {', '.join(kinds)}. Pass "
                        "one TensorDict (torch.cat the batches along time), a replay buffer or a BehaviourDataset.")
    lead = {tuple(b.batch_size[:-1]) for b in batches if b.batch_dims}
    if len(lead) > 1 or any(b.batch_dims == 0 for b in batches):
        shapes = ", ".join(str(tuple(b.batch_size)) for b in batches[:4])
        raise ValueError(f"the collector batches have different env batch shapes ({shapes}...): batches of one "
                         "collector are [*B, T] with the same B; join the others yourself or pass them as "
                         "separate datasets.")
    return batches[0] if len(batches) == 1 else torch.cat(batches, dim=-1)


def index_state_count(reader) -> int | None:
    """S when ``reader`` (value features or a policy population) reads state indices in ``[0, S)``, else None."""
    from safe_cce.modules.features import OneHotFeatures
    from safe_cce.modules.policies import SoftmaxPopulation

    if isinstance(reader, OneHotFeatures):
        return reader.num_states
    if isinstance(reader, SoftmaxPopulation):  # a tabular softmax reads indices; over other features, vectors
        return reader.feature_dim if isinstance(reader.features, OneHotFeatures) else None
    return getattr(reader, "num_states", None)  # NeuralPopulation(num_states=S)


def states_for(reader, obs: torch.Tensor) -> torch.Tensor:
    """``obs`` as ``reader`` reads it: one-hot rows ``[T, S]`` (``GymEnv``'s default for a ``Discrete`` space)
    become state indices ``[T]`` when ``reader`` reads indices of ``S`` states; anything else is unchanged.

    A ``[T, S]`` observation cannot be one state index per row, so the rows are read as one-hot (and refused,
    naming the row, when one is not); :class:`TabularStatistics` reads them the same way.

    Examples:
        >>> from safe_cce.modules.features import OneHotFeatures
        >>> states_for(OneHotFeatures(3), torch.tensor([[0, 0, 1], [1, 0, 0]]))
        tensor([2, 0])
    """
    S = index_state_count(reader)
    if S is None or obs.dim() != 2 or obs.shape[1] != S:
        return obs
    return action_indices(obs, obs.shape[0], "'observation'")


def _wrapped(buffer: ReplayBuffer) -> bool:
    """Whether a round-robin buffer has overwritten its oldest rows (storage order != write order)."""
    try:
        return int(buffer.write_count) > len(buffer)
    except (AttributeError, TypeError):
        return False


@dataclass
class TabularStatistics:
    """Counts and signal sums of a tabular dataset, one row per distinct ``(s, a, s')``.

    The successor index ``s' = S`` stands for a terminated transition (value 0 afterwards).
    Signals are the reward followed by the K costs (``C = 1 + K`` columns).

    Attributes:
        num_states, num_actions: S and A.
        index: ``[E]`` flat triple index ``(s * A + a) * (S + 1) + s'``, sorted, distinct.
        count: ``[E]`` number of transitions; ``inv_mu``: ``[E]`` sum of ``1 / mu(a_t|s_t)``.
        signal_sum, signal_sq, signal_inv_mu: ``[E, C]`` sums of ``r_t``, ``r_t^2``, ``r_t / mu_t``.
        start_count: ``[S]`` trajectory starts per state.
        signal_min, signal_max: ``[C]`` the smallest and largest observed one-step signal.

    Examples:
        >>> import safe_cce_envs as envs
        >>> from safe_cce.data.dataset import UniformBehaviour, collect
        >>> env = envs.ThresholdMDP(batch_size=[4], horizon=5)
        >>> stats = TabularStatistics.from_dataset(collect(env, UniformBehaviour(4), 5, seed=0), 400, 4)
        >>> int(stats.count.sum()), stats.num_signals
        (20, 2)
    """

    num_states: int
    num_actions: int
    index: torch.Tensor
    count: torch.Tensor
    inv_mu: torch.Tensor
    signal_sum: torch.Tensor
    signal_sq: torch.Tensor
    signal_inv_mu: torch.Tensor
    start_count: torch.Tensor
    signal_min: torch.Tensor
    signal_max: torch.Tensor

    # ------------------------------------------------------------------ building
    @classmethod
    def from_dataset(cls, dataset, num_states: int, num_actions: int,
                     keys: DatasetKeys | None = None) -> "TabularStatistics":
        """Accumulate the statistics of a dataset (any form :func:`as_transitions` takes).

        Args:
            dataset: the behaviour data; observations must be state indices in ``[0, S)``.
            num_states: S.
            num_actions: A.
            keys: where a dataset with other key names keeps each entry (default: the library's names).

        Returns:
            the statistics (float64).

        Raises:
            DatasetError: a malformed dataset, or a state index outside ``[0, S)``.
        """
        td = as_transitions(dataset, keys, ordered=False)  # counts need no order: any buffer will do
        validate_transitions(td, num_actions=num_actions, ordered=False)
        S, A = int(num_states), int(num_actions)
        obs, nxt = td.get("observation"), td.get(("next", "observation"))
        if obs.dim() == 2 and obs.shape[1] == S:  # one-hot states (torchrl's default for Discrete gym spaces)
            T = obs.shape[0]
            obs, nxt = action_indices(obs, T, "'observation'"), action_indices(nxt, T, "('next', 'observation')")
        for name, x in (("observation", obs), (("next", "observation"), nxt)):
            if x.is_floating_point() or x.shape != obs.shape[:1] or (x.min() < 0) or (x.max() >= S):
                raise DatasetError(
                    f"{name!r} must hold integer state indices [T] in [0, {S}) for tabular statistics; "
                    f"got {x.dtype} {tuple(x.shape)}."
                )
        terminal = td.get(("next", "terminated")).reshape(-1)
        succ = torch.where(terminal, torch.full_like(nxt, S), nxt).long()
        flat = (obs.long() * A + td.get("action").long()) * (S + 1) + succ
        signals = torch.cat([td.get(("next", "reward")), td.get(("next", "cost"))], -1).double()
        check_recorded_probabilities(obs, td.get("action"), td.get("behaviour_prob"), S, A)
        inv_mu = td.get("behaviour_prob").double().reciprocal()
        index, inverse = torch.unique(flat, sorted=True, return_inverse=True)
        E, C = index.numel(), signals.shape[1]

        def add(values: torch.Tensor) -> torch.Tensor:
            out = values.new_zeros((E, *values.shape[1:]))
            return out.index_add_(0, inverse, values)

        starts = obs[td.get("is_init").reshape(-1)].long()
        return cls(
            S, A, index, add(torch.ones_like(inv_mu)), add(inv_mu), add(signals), add(signals ** 2),
            add(signals * inv_mu[:, None]), torch.bincount(starts, minlength=S).double(),
            signals.amin(0), signals.amax(0),
        )

    def merge(self, other: "TabularStatistics") -> "TabularStatistics":
        """The statistics of both datasets together (e.g. data collected in parts)."""
        if (self.num_states, self.num_actions, self.num_signals) != (other.num_states, other.num_actions, other.num_signals):
            raise ValueError("merge needs statistics of the same S, A and number of signals.")
        index, inverse = torch.unique(torch.cat([self.index, other.index]), sorted=True, return_inverse=True)

        def add(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
            both = torch.cat([a, b])
            return both.new_zeros((index.numel(), *both.shape[1:])).index_add_(0, inverse, both)

        return TabularStatistics(
            self.num_states, self.num_actions, index, add(self.count, other.count), add(self.inv_mu, other.inv_mu),
            add(self.signal_sum, other.signal_sum), add(self.signal_sq, other.signal_sq),
            add(self.signal_inv_mu, other.signal_inv_mu), self.start_count + other.start_count,
            torch.minimum(self.signal_min, other.signal_min), torch.maximum(self.signal_max, other.signal_max),
        )

    # ------------------------------------------------------------------ views
    @property
    def num_signals(self) -> int:
        return self.signal_sum.shape[1]

    @property
    def num_transitions(self) -> int:
        return int(self.count.sum())

    @property
    def pair(self) -> torch.Tensor:
        """``[E]`` flat state-action index ``s * A + a`` of each triple."""
        return torch.div(self.index, self.num_states + 1, rounding_mode="floor")

    @property
    def state(self) -> torch.Tensor:
        return torch.div(self.pair, self.num_actions, rounding_mode="floor")

    @property
    def action(self) -> torch.Tensor:
        return self.pair % self.num_actions

    @property
    def successor(self) -> torch.Tensor:
        """``[E]`` next state; ``S`` for a terminated transition."""
        return self.index % (self.num_states + 1)

    def worst_signal(self, maximize: bool = True) -> torch.Tensor:
        """``[C]`` the pessimistic one-step signal: the worst observed objective (the smallest
        reward, or the largest cost-to-go when minimised), then the largest observed costs."""
        worst = self.signal_max.clone()
        if maximize:
            worst[0] = self.signal_min[0]
        return worst

    def pair_count(self) -> torch.Tensor:
        """``[S, A]`` visits N(s, a)."""
        S, A = self.num_states, self.num_actions
        return self.count.new_zeros(S * A).index_add_(0, self.pair, self.count).reshape(S, A)

    def pair_sum(self, values: torch.Tensor, dim: int = 0) -> torch.Tensor:
        """Sum ``values`` (triples along ``dim``, size E) over the successors of each pair (size ``S * A``)."""
        dim = dim % values.dim()
        front = values.movedim(dim, 0)  # index_add_ along the leading dim reads contiguous rows: much faster
        out = front.new_zeros((self.num_states * self.num_actions, *front.shape[1:]))
        return out.index_add_(0, self.pair, front.contiguous()).movedim(0, dim)

    # ------------------------------------------------------------------ files
    def state_dict(self) -> dict:
        return {"format_version": _FORMAT_VERSION, "num_states": self.num_states, "num_actions": self.num_actions,
                **{k: getattr(self, k) for k in _TENSORS}}

    def save(self, path: str | Path) -> Path:
        """Write the statistics (a small ``.pt`` with a content hash); a folder gets ``STATISTICS_FILE``."""
        path = Path(path)
        if path.is_dir() or not path.suffix:
            path.mkdir(parents=True, exist_ok=True)
            path = path / STATISTICS_FILE
        state = self.state_dict()
        torch.save({**state, "digest": _digest(state)}, path)
        return path

    @classmethod
    def load(cls, path: str | Path) -> "TabularStatistics":
        """Read statistics written by :meth:`save` (a file, or a folder holding ``STATISTICS_FILE``).

        Raises:
            DatasetError: the file is missing, unreadable, of another format or does not match its hash.
        """
        path = Path(path)
        if path.is_dir():
            path = path / STATISTICS_FILE
        if not path.is_file():
            raise DatasetError(f"no tabular statistics at {path}; build them with TabularStatistics.from_dataset.")
        try:
            state = torch.load(path, weights_only=True)
            digest = state.pop("digest")
        except Exception as err:  # torch raises many kinds for a damaged file; all mean the same here
            raise DatasetError(f"cannot read tabular statistics {path} ({err}): the file is corrupt.") from err
        if state.get("format_version") != _FORMAT_VERSION:
            raise DatasetError(f"{path} has format version {state.get('format_version')}, expected {_FORMAT_VERSION}.")
        if digest != _digest(state):
            raise DatasetError(f"the content of {path} does not match its recorded hash: the file is corrupt or was modified.")
        return cls(int(state["num_states"]), int(state["num_actions"]), *(state[k] for k in _TENSORS))


def _digest(state: dict) -> str:
    h = hashlib.sha256()
    for key in sorted(state):
        value = state[key]
        h.update(key.encode())
        h.update(value.contiguous().numpy().tobytes() if isinstance(value, torch.Tensor) else repr(value).encode())
    return h.hexdigest()

