"""TorchRL data as the dataset layout: what a ``Collector``, ``env.rollout`` or a replay buffer holds, made canonical.

The dataset layout (:mod:`safe_cce.data.dataset`) is one row per transition, ``[T]``, with integer
actions, ``behaviour_prob`` = mu(a_t|s_t), ``is_init`` at true trajectory starts and costs
``("next", "cost")`` ``[T, K]``. TorchRL pipelines write the same facts in other forms;
:func:`standardize_transitions` reads each of them:

- the behaviour probability as torchrl actors record it, ``action_log_prob`` (a log), or under
  any key named by :class:`~safe_cce.data.keys.DatasetKeys` (``behaviour_prob_is_log`` says which);
- one-hot actions ``[T, A]`` (torchrl's default for discrete gym spaces), turned into indices;
- costs ``[T]`` or ``[T, K]`` of any dtype, rewards ``[T]`` or TorchRL's ``[T, 1]``;
- data ``[*B, T]`` of B env copies (``SerialEnv``, ``ParallelEnv``, a Collector over several
  envs), each copy's time series after the other's;
- a collector's ``split_trajs=True`` batch ``[trajectories, longest]``: the padding rows, where
  ``("collector", "mask")`` is False, are dropped;
- collector trajectory ids ``("collector", "traj_ids")``: rows are grouped by trajectory
  (a buffer filled batch after batch interleaves the copies) and a new id opens a segment;
- a missing ``("next", "terminated")``: ``done`` and not ``truncated`` (refused without ``truncated``);
- a missing ``is_init``: taken from the previous step's ``done`` (the first row of a copy, whose
  past is not in the data, is taken for a start with a warning: add torchrl's ``InitTracker``).

A trajectory start (``is_init``) and a batch cut (the data begin, or resume, in the middle of a
trajectory) are different facts: both restart a trajectory-order estimator's traces, only starts
are samples of the start distribution. Cuts that are not starts are written as ``segment_start``
(absent when there are none, so data already in the layout come back unchanged, the same object).

With ``ordered=True`` (ETD, PTD: estimators that walk the data in time order) the rows must form
trajectories: ``next observation[t] == observation[t + 1]`` unless row ``t + 1`` opens a segment;
the first break is named. Counts-only estimators (the tabular statistics) pass ``ordered=False``:
an unordered, shuffled or wrapped circular buffer is then fine.

A replay buffer's sample (``rb.sample()``, whose rows carry the buffer's ``"index"``: a jump inside
a trajectory, or one storage position at two steps, :func:`sampled_rows`) is not trajectories:
torchrl's ``SliceSampler`` also marks each slice's first row ``is_init`` and its last
``truncated``, so mid-trajectory states would pass for starts (a FrozenLake G bound of 3.31
against a true 0.137). Ordered reading refuses it; counts-only reading warns. Pass the buffer
itself or ``rb[:]``. Slices drawn without replacement look like whole trajectories picked out of
``rb[:]`` (:func:`sliced_rows`): a warning. The index is dropped once read, so the library's own
picks of the rows (splits, folds, bootstrap redraws) are never taken for slices.
"""
from __future__ import annotations

import math
import warnings

import torch
from tensordict import TensorDictBase

from safe_cce.data.dataset import DatasetError, nonfinite_error
from safe_cce.data.keys import DatasetKeys

__all__ = ["standardize_transitions", "segment_starts", "starts_from_done", "ended_steps", "check_continuity",
           "TrajectoryOrderError", "action_indices", "sampled_rows", "sliced_rows", "check_actions_were_drawn",
           "check_recorded_probabilities", "check_minority_actions", "MODE_RUN_LEVEL", "TRAJ_IDS", "MASK",
           "SEGMENT_START", "LOG_PROB_KEYS"]

TRAJ_IDS = ("collector", "traj_ids")
MASK = ("collector", "mask")  # split_trajs=True: False on the rows that pad a trajectory to the longest
SEGMENT_START = "segment_start"
# where torchrl actors write log mu(a_t|s_t): ProbabilisticActor(return_log_prob=True) in 0.15, older releases
LOG_PROB_KEYS = ("action_log_prob", "sample_log_prob")


def action_indices(action: torch.Tensor, T: int, name="'action'") -> torch.Tensor:
    """Integer actions ``[T]`` from indices ``[T]`` / ``[T, 1]`` or one-hot rows ``[T, A]``.

    Raises:
        DatasetError: float indices, or ``[T, A]`` rows that are not one-hot (one 1, the rest 0).

    Examples:
        >>> action_indices(torch.tensor([[0, 1, 0], [1, 0, 0]]), 2)
        tensor([1, 0])
    """
    if action.shape == (T,) and not action.is_floating_point() and action.dtype != torch.bool:
        return action
    if action.dim() == 2 and action.shape[0] == T and action.shape[1] == 1 and not action.is_floating_point() \
            and action.dtype != torch.bool:
        return action[:, 0]
    if action.dim() == 2 and action.shape[0] == T:
        ones, zeros = action == 1, action == 0
        one_hot = (ones | zeros).all(-1) & (ones.sum(-1) == 1)
        if not one_hot.all():
            t = int((~one_hot).nonzero()[0])
            # a 0/1 row with several 1s is what torchrl's OneHotCategorical writes as its mode where actions tie
            tied = bool((ones | zeros)[t].all() and ones[t].sum() > 1)
            raise DatasetError(
                f"{name} of shape {tuple(action.shape)} ({action.dtype}) is read as one-hot rows [T, A], but row {t} "
                f"is {action[t].tolist()}, not one 1 and the rest 0. "
                + ("Several 1s are a torchrl OneHotCategorical actor's mode where its probabilities tie: it played "
                   "its mode, as actors do outside set_exploration_type(ExplorationType.RANDOM) (e.g. in "
                   "env.rollout(n, actor)); collect again inside `with set_exploration_type(ExplorationType.RANDOM):` "
                   "or with a Collector at its default exploration_type (RANDOM, which samples; "
                   "ExplorationType.DETERMINISTIC plays the mode too)." if tied else
                   "Store discrete actions as indices [T] (int64) or one-hot rows; for continuous actions collect "
                   "through torchrl's ActionDiscretizer (the data then hold the discrete choices)."))
        return action.to(torch.int64).argmax(-1)
    raise DatasetError(
        f"{name} must be integer indices [T] = [{T}] or one-hot rows [T, A]; got {action.dtype} "
        f"{tuple(action.shape)}" + (" (floating indices: cast them with .long())" if action.shape == (T,) else
                                    "; continuous actions: collect through torchrl's ActionDiscretizer, whose "
                                    "discrete choices the data then hold") + ".")


def _storage_gaps(td: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor] | None:
    """``(index [T], gaps [T - 1])``: a replay buffer's storage positions of the rows (its ``"index"``) and
    where consecutive rows are not consecutive positions; None when there is no such jump (or no index,
    or the index of a multi-dimensional storage)."""
    if td.batch_dims != 1 or "index" not in td.keys():
        return None
    index = td.get("index")
    if index.is_floating_point() or index.shape not in ((td.batch_size[0],), (td.batch_size[0], 1)):
        return None
    index = index.reshape(-1)
    gaps = (index[1:] - index[:-1]) != 1
    return (index, gaps) if bool(gaps.any()) else None  # consecutive rows (rb[:], rb[a:b]): no sample


def sampled_rows(td: TensorDictBase, starts: torch.Tensor | None = None) -> str | None:
    """Where a replay buffer's ``"index"`` shows the rows are a sample, not trajectories of storage rows; else None.

    A sample jumps to another storage position at a row that opens no trajectory (single rows
    drawn), or holds one position at two different steps of the trajectories it marks
    (overlapping slices, each opened by an ``is_init`` the sampler wrote). ``rb[:]``, a slice
    ``rb[a:b]`` and whole trajectories picked out of them (a split, a bootstrap's redraw) do
    neither. Only a ``[T]`` / ``[T, 1]`` index is read (a multi-dimensional storage writes others).

    Args:
        td: transitions ``[T]``.
        starts: ``[T]`` the rows that open a trajectory (default: ``is_init``).

    Examples:
        >>> from tensordict import TensorDict
        >>> init = torch.tensor([True, False, True, False])
        >>> sampled_rows(TensorDict({"index": torch.tensor([4, 5, 4, 5]), "is_init": init}, [4])) is None  # redrawn
        True
        >>> sampled_rows(TensorDict({"index": torch.tensor([4, 5, 5, 6]), "is_init": init}, [4]))
        'storage position 5 is step 1 of one trajectory and step 0 of another'
        >>> sampled_rows(TensorDict({"index": torch.tensor([4, 7, 9, 10]), "is_init": init}, [4]))
        "row 1's 'index' is 7 after 4, in the middle of a trajectory"
    """
    found = _storage_gaps(td)
    if found is None:
        return None
    index, gaps = found
    starts = (td.get("is_init") if starts is None else starts).reshape(-1).bool().clone()
    starts[0] = True
    jump = gaps & ~starts[1:]
    if jump.any():
        t = int(jump.nonzero()[0]) + 1
        return f"row {t}'s 'index' is {int(index[t])} after {int(index[t - 1])}, in the middle of a trajectory"
    rows = torch.arange(index.numel())
    first = torch.cummax(torch.where(starts, rows, torch.zeros_like(rows)), 0).values
    step = rows - first  # each row's step within the trajectory it is marked in
    order = torch.argsort(index * (index.numel() + 1) + step)
    same = index[order][1:] == index[order][:-1]
    differ = same & (step[order][1:] != step[order][:-1])
    if differ.any():
        k = int(differ.nonzero()[0])
        return (f"storage position {int(index[order][k])} is step {int(step[order][k + 1])} of one trajectory and "
                f"step {int(step[order][k])} of another")
    return None


def sliced_rows(td: TensorDictBase, starts: torch.Tensor | None = None) -> str | None:
    """Where a replay buffer's ``"index"`` jumps between storage positions; else None.

    Read after :func:`sampled_rows` (which finds the samples that give themselves away) found
    nothing, so every jump is at a start the rows mark. What torchrl's
    ``SliceSamplerWithoutReplacement`` draws looks so (each slice's first row marked ``is_init`` by
    the sampler), and so do whole trajectories picked out of ``rb[:]``: the rows cannot tell the
    two apart, so this is a warning, not an error.

    Examples:
        >>> from tensordict import TensorDict
        >>> init = torch.tensor([True, False, True, False])
        >>> sliced_rows(TensorDict({"index": torch.tensor([4, 5, 9, 10]), "is_init": init}, [4]))
        "row 2's 'index' is 9 after 5, at a start the rows mark (1 of their 2 starts)"
        >>> sliced_rows(TensorDict({"index": torch.tensor([4, 5, 6, 7]), "is_init": init}, [4])) is None
        True
    """
    found = _storage_gaps(td)
    if found is None:
        return None
    index, gaps = found
    starts = (td.get("is_init") if starts is None else starts).reshape(-1).bool()
    t = int(gaps.nonzero()[0]) + 1
    return (f"row {t}'s 'index' is {int(index[t])} after {int(index[t - 1])}, at a start the rows mark "
            f"({int(gaps.sum())} of their {int(starts.sum())} starts)")


def segment_starts(td: TensorDictBase) -> torch.Tensor:
    """``[T]`` rows where a trajectory-order estimator restarts: a start (``is_init``) or a cut (``segment_start``).

    The first row always opens one.
    """
    starts = td.get("is_init").reshape(-1).clone()
    if SEGMENT_START in td.keys():
        starts |= td.get(SEGMENT_START).reshape(-1)
    starts[0] = True
    return starts


def _get(td: TensorDictBase, key):
    return td.get(key) if key in td.keys(include_nested=True) else None


def ended_steps(td: TensorDictBase) -> torch.Tensor | None:
    """``[*B, T]`` whether each row's step ended its trajectory (done, or terminated | truncated)."""
    done = _get(td, ("next", "done"))
    if done is None:
        term, trunc = _get(td, ("next", "terminated")), _get(td, ("next", "truncated"))
        if term is None:
            return None
        done = term if trunc is None else (term.bool() | trunc.bool())
    return done.reshape(td.batch_size).bool()


def starts_from_done(ended: torch.Tensor) -> torch.Tensor:
    """``[*B, T]`` trajectory starts: where the previous step ended; each copy's first row too."""
    init = torch.zeros(ended.shape, dtype=torch.bool)
    init[..., 1:] = ended[..., :-1]
    init[..., 0] = True
    return init


def standardize_transitions(td: TensorDictBase, keys: DatasetKeys | None = None, *, ordered: bool = True,
                            warn: bool = True) -> TensorDictBase:
    """A TorchRL TensorDict of transitions (``[T]`` or ``[*B, T]``) in the dataset layout ``[T']``.

    Data already in the layout come back as the same object (so their estimates do not move).

    Args:
        td: a transitions TensorDict, a collector batch or ``env.rollout`` output (time last).
        keys: where entries with other names live (:class:`~safe_cce.data.keys.DatasetKeys`).
        ordered: check that the rows form trajectories in time order (for ETD / PTD); False for
            estimators that only count transitions.
        warn: warn when a missing ``is_init`` had to be assumed at a copy's first row.

    Returns:
        the transitions ``[T']`` (``T' = prod(B) T``), trajectory-major, with ``segment_start`` when
        some segment opens at a cut.

    Raises:
        DatasetError: an entry that cannot be read (naming it and the fix), or with ``ordered`` a
            break in the trajectories (naming the first).
        KeyError: an entry named by ``keys`` that is missing.

    Examples:
        >>> from tensordict import TensorDict
        >>> td = TensorDict({"observation": torch.tensor([[0, 1], [1, 0]]), "action": torch.eye(2)[[1, 0, 0, 1]].reshape(2, 2, 2),
        ...                  "action_log_prob": torch.full((2, 2), -0.6931), "next": {"observation": torch.tensor([[1, 0], [0, 1]]),
        ...                  "reward": torch.zeros(2, 2, 1), "cost": torch.ones(2, 2, dtype=torch.float64),
        ...                  "terminated": torch.zeros(2, 2, 1, dtype=torch.bool)}}, batch_size=[2, 2])
        >>> out = standardize_transitions(td, warn=False)
        >>> out["action"].tolist(), out["is_init"].tolist(), tuple(out["next", "cost"].shape)
        ([1, 0, 0, 1], [True, False, True, False], (4, 1))
    """
    if keys is not None and not keys.is_default():
        td = keys.rename(td)
    if td.batch_dims < 1:
        raise DatasetError("transitions need a time dimension: batch [T] or [*B, T] (time last).")
    present = set(td.keys(include_nested=True, leaves_only=True))
    changes: dict = {}
    B, T = td.batch_size[:-1], td.batch_size[-1]
    # split_trajs=True: the rows that are real transitions (padding is dropped below, after the per-copy cuts)
    real = td.get(MASK).reshape(-1).bool() if MASK in present else None
    if real is not None and not real.any():
        raise DatasetError("('collector', 'mask') is False on every row: the batch holds no transition.")
    # ----------------------------------------------------------- behaviour probability
    if "behaviour_prob" not in present:
        log_key = next((k for k in LOG_PROB_KEYS if k in present), None)
        if log_key is not None:
            changes["behaviour_prob"] = td.get(log_key).reshape(td.batch_size).exp()
    elif keys is not None and keys.behaviour_prob_is_log:
        changes["behaviour_prob"] = td.get("behaviour_prob").reshape(td.batch_size).exp()
    prob = changes.get("behaviour_prob", _get(td, "behaviour_prob"))
    if prob is not None and prob.shape != td.batch_size and prob.numel() == td.batch_size.numel():
        changes["behaviour_prob"] = prob.reshape(td.batch_size)  # [T, 1] -> [T]
    # ----------------------------------------------------------- actions, signals
    action = _get(td, "action")
    if action is not None and (action.shape[td.batch_dims:] != () or action.is_floating_point()
                               or action.dtype == torch.bool):
        flat = action.reshape(td.batch_size.numel(), *action.shape[td.batch_dims:])
        if real is None:
            changes["action"] = action_indices(flat, flat.shape[0]).reshape(td.batch_size)
        else:  # a padding row's all-zero one-hot action is no action: only the real rows are read
            index = torch.zeros(flat.shape[0], dtype=torch.long)
            index[real] = action_indices(flat[real], int(real.sum()))
            changes["action"] = index.reshape(td.batch_size)
    cost = _get(td, ("next", "cost"))
    if cost is not None and cost.shape == td.batch_size:
        changes[("next", "cost")] = cost.unsqueeze(-1)  # one constraint [T] -> [T, 1]
    reward = _get(td, ("next", "reward"))
    if reward is not None and reward.shape == td.batch_size:
        changes[("next", "reward")] = reward.unsqueeze(-1)  # [T] -> TorchRL's [T, 1], as a cost [T] is read
    if ("next", "cost") not in present and "cost" in present:
        raise DatasetError(
            "the data hold a top-level 'cost' but no ('next', 'cost'): a top-level cost is an observation-spec "
            "entry (e.g. SafetyGymnasiumWrapper's), the cost of the step *into* that row's state, not of the row's "
            "step. Keep the ('next', ...) entries (rollouts and collectors do), or if 'cost' really is each row's "
            "step cost, say so with DatasetKeys(cost='cost').")
    if ("next", "terminated") not in present and ("next", "done") in present:
        truncated = _get(td, ("next", "truncated"))
        if truncated is None:
            raise DatasetError(
                "the data hold ('next', 'done') but no ('next', 'terminated'): done alone cannot tell a termination "
                "(nothing follows, worth 0) from a time limit (the value goes on). Keep the ('next', 'terminated') "
                "entry torchrl envs write, or ('next', 'truncated') beside done.")
        done = _get(td, ("next", "done"))
        changes[("next", "terminated")] = done.bool() & ~truncated.reshape(done.shape).bool()
    cost = changes.get(("next", "cost"), _get(td, ("next", "cost")))
    if cost is not None and not cost.is_floating_point():
        changes[("next", "cost")] = cost.to(torch.float32)
    # ----------------------------------------------------------- trajectory starts
    init = _get(td, "is_init")
    derived = init is None
    if derived:
        ended = ended_steps(td)
        if ended is None:
            raise DatasetError("the data have no 'is_init' and no ('next', 'done') / ('next', 'terminated') to derive "
                               "trajectory starts from; add torchrl's InitTracker transform to the env.")
        init = starts_from_done(ended)
        if warn:
            warnings.warn(
                "the data have no 'is_init': trajectory starts were taken from the previous step's done, and the "
                f"first row of each env copy ({max(B.numel(), 1)} here) is assumed to start one (it may be a "
                "collector batch cut). Add torchrl's InitTracker transform to the env so starts are recorded.",
                UserWarning, stacklevel=2)
        changes["is_init"] = init
    elif init.shape != td.batch_size:
        changes["is_init"] = init.reshape(td.batch_size)
    init = changes.get("is_init", init).bool()
    sample = sampled_rows(td, init.reshape(-1)) if td.batch_dims == 1 else None
    if sample is not None:
        what = (f"these rows look like a replay buffer's sample (rb.sample()), not its contents: {sample}. A sampler "
                "draws rows or slices out of their trajectories, and torchrl's SliceSampler marks every slice's first "
                "row is_init and its last truncated, so mid-trajectory states pass for starts. Pass the buffer itself "
                "or rb[:] (whole trajectories in storage order); if these rows are whole trajectories in order, drop "
                "the entry (td.exclude('index')).")
        if ordered:
            raise DatasetError(what)
        if warn:
            warnings.warn(what + " Counting them anyway: the start distribution is the sample's.", UserWarning,
                          stacklevel=2)
    elif warn and td.batch_dims == 1 and (sliced := sliced_rows(td, init.reshape(-1))) is not None:
        warnings.warn(
            f"these rows carry a replay buffer's 'index' that jumps between storage positions: {sliced}. If they are "
            "a sampler's slices (torchrl's SliceSamplerWithoutReplacement marks every slice's first row is_init), "
            "each slice's first row is taken for a trajectory start, which biases the start distribution and every "
            "estimate from it: pass the buffer itself or rb[:] for whole trajectories. If these rows are whole "
            "trajectories, drop the entry (td.exclude('index')).", UserWarning, stacklevel=2)
    check_actions_were_drawn(td, changes.get("action", action), real,
                             changes.get("behaviour_prob", _get(td, "behaviour_prob")))
    check_minority_actions(changes.get("behaviour_prob", _get(td, "behaviour_prob")), real)
    if "index" in td.keys():  # the storage's bookkeeping, read above: trajectories picked out later would read as slices
        td = td.exclude("index")
    if not changes and td.batch_dims == 1 and TRAJ_IDS not in present and MASK not in present and bool(init[0]):
        if ordered:
            check_continuity(td)
        return td  # already the layout: untouched
    out = td.clone(False)  # a new structure over the same tensors: the caller's TensorDict is not modified
    for key, value in changes.items():
        out.set(key, value)
    # each copy's series opens a segment: its first row is a start or a cut
    cut = torch.zeros(td.batch_size, dtype=torch.bool)
    if td.batch_dims > 1:
        cut[..., 0] = ~init[..., 0]
    out = out.reshape(-1)
    cut = cut.reshape(-1)
    if real is not None:  # padding (at each trajectory's end) is no transition: before cuts and ids are read
        out, cut = out[real], cut[real]
    if TRAJ_IDS in present:
        ids = out.get(TRAJ_IDS).reshape(-1)
        if ordered:
            order = torch.sort(ids, stable=True).indices  # a buffer filled batch by batch interleaves copies
            if not torch.equal(order, torch.arange(order.numel())):
                out, cut, ids = out[order], cut[order], ids[order]
        cut[1:] |= ids[1:] != ids[:-1]
    cut[0] = True
    cut &= ~out.get("is_init").reshape(-1)
    if cut.any():
        out.set(SEGMENT_START, cut)
    if ordered:
        check_continuity(out)
    return out


# the chance under the recorded probabilities below which "every action is its row's mode" is taken for a
# deterministic run (a test of the data against the behaviour they claim, at level 1e-6)
MODE_RUN_LEVEL = 1e-6


def check_actions_were_drawn(td: TensorDictBase, action: torch.Tensor | None, real: torch.Tensor | None = None,
                             prob: torch.Tensor | None = None) -> None:
    """Refuse data whose actions are not drawn from the recorded ``logits``: a recorded probability that is not
    the logits' probability of the action taken (an action changed after the actor recorded it), or every
    action its row's most likely one, when the recorded probabilities give that run a chance under
    :data:`MODE_RUN_LEVEL`.

    A torchrl ``ProbabilisticActor`` plays its distribution's mode outside
    ``set_exploration_type(ExplorationType.RANDOM)`` (``env.rollout(n, actor)`` sets none; a ``Collector`` does)
    and still records the log-probability of the action it played: the data then claim a stochastic behaviour
    that never ran (FrozenLake-v1, a uniform actor, ``env.rollout(3000, actor)``: action 0 at every step, each
    recorded at probability 0.25). Importance ratios, the behaviour read back from the data and every
    estimate resting on them are then wrong. Under the recorded probabilities the chance that every action is
    its row's first most likely one (``logits.argmax``, the mode torchrl plays) is ``prod_t max_a mu(a|s_t)``,
    so the test cannot fire on a behaviour that did sample from its probabilities more often than 1 in 10^6;
    a truly deterministic behaviour (probability 1) passes.

    Args:
        td: the transitions (``[*B, T]``), with ``"logits"`` ``[*B, T, A]`` when the actor wrote them.
        action: ``[*B, T]`` integer actions (None: nothing to check).
        real: ``[prod(B) T]`` the rows that are transitions (a ``split_trajs`` batch's mask), or None.
        prob: ``[*B, T]`` the recorded behaviour probabilities (None: not compared with the logits; nor are
            they where an ``"action_mask"`` shapes the distribution beyond its logits).

    Examples:
        >>> from tensordict import TensorDict
        >>> td = TensorDict({"logits": torch.zeros(20, 4)}, [20])
        >>> check_actions_were_drawn(td, torch.randint(4, (20,), generator=torch.Generator().manual_seed(0)))
        >>> check_actions_were_drawn(td, torch.zeros(20, dtype=torch.long))  # doctest: +ELLIPSIS
        Traceback (most recent call last):
        ...
        safe_cce.data.dataset.DatasetError: every one of the 20 actions is its row's most likely one under the recorded logits...
    """
    logits = _get(td, "logits")
    if action is None or logits is None or not logits.is_floating_point() or logits.dim() != td.batch_dims + 1:
        return
    logits, action = logits.reshape(-1, logits.shape[-1]), action.reshape(-1)
    if prob is not None:
        prob = prob.reshape(-1)
    if real is not None:
        logits, action = logits[real], action[real]
        prob = None if prob is None else prob[real]
    if logits.shape[0] != action.shape[0] or not logits.shape[0] or int(action.max()) >= logits.shape[-1]:
        return
    log_p = torch.log_softmax(logits.double(), -1)
    if prob is not None and prob.shape == action.shape and _get(td, "action_mask") is None:
        # the recorded probability is the logits' probability of the action taken, unless the action was
        # replaced after the actor recorded it (an EGreedyModule after a ProbabilisticActor)
        taken = log_p.gather(-1, action.long()[:, None])[:, 0]
        off = (prob.double().clamp_min(1e-300).log() - taken).abs() > 1e-3
        if off.any():
            t = int(off.nonzero()[0])
            raise DatasetError(
                f"row {t}'s recorded behaviour probability {float(prob[t]):.4g} is not the probability its logits give "
                f"the action it took (action {int(action[t])}: {float(taken[t].exp()):.4g}; {int(off.sum())} of "
                f"{off.numel()} rows differ): the action was changed after the actor recorded its log-probability (a "
                "wrapper such as torchrl's EGreedyModule after a ProbabilisticActor), so the records are not the "
                "policy that acted. Record the probability of the final action (for epsilon-greedy over an actor "
                "pi: eps / A + (1 - eps) pi(a|s)) as 'behaviour_prob', and drop or fix 'logits'.")
    mode = log_p.argmax(-1)
    if not torch.equal(mode, action.long()):
        return
    log_chance = float(log_p.gather(-1, mode[:, None]).sum())
    if log_chance < math.log(MODE_RUN_LEVEL):
        raise DatasetError(
            f"every one of the {action.numel()} actions is its row's most likely one under the recorded logits, a run "
            f"the recorded probabilities give a chance of 10^{log_chance / math.log(10):.0f}: the actor played its mode "
            "(a torchrl ProbabilisticActor does outside set_exploration_type(ExplorationType.RANDOM), e.g. in "
            "env.rollout(n, actor)), so the recorded behaviour probabilities are not the policy that acted. Collect "
            "again inside `with set_exploration_type(ExplorationType.RANDOM):` (torchrl.envs.utils) or with a "
            "Collector at its default exploration_type (RANDOM, which samples; ExplorationType.DETERMINISTIC plays "
            "the mode too).")


def check_minority_actions(prob: torch.Tensor | None, real: torch.Tensor | None = None,
                           level: float = MODE_RUN_LEVEL) -> None:
    """Refuse recorded probabilities that say the behaviour sampled where it played its most likely action,
    from the taken actions' probabilities alone (no ``logits``, any state space).

    At a visit where the behaviour gives its most likely action ``q > 1/2``, a recorded ``mu_t > 1/2`` names
    that action, and ``Z_t = (1 - mu_t) / mu_t`` (0 otherwise) has mean ``1 - q``: the chance that an action
    recorded below 1/2 is taken, ``V_t = 1{mu_t < 1/2}``, which has mean at least that (every other action is
    below 1/2). Where no action passes 1/2 both ``Z_t`` and the bound are 0. So ``sum_t (Z_t - V_t)`` is a
    supermartingale with increments in ``[-1, 1]``, whatever the behaviour (stationary or not) and the
    number of actions, and Azuma's inequality puts it above ``sqrt(2 T log(1 / level))`` with chance at
    most ``level``. An actor that played its mode (a ``Collector`` at ``ExplorationType.DETERMINISTIC``,
    ``env.rollout(n, actor)``) and recorded the log-probability of what it played never takes a minority
    action: ``V = 0`` while ``Z`` grows with ``T`` (two actions at ``q = 0.8``: refused from about 450 rows).
    A behaviour near uniform or near deterministic is near what it played, and is not refused.

    Args:
        prob: ``[*B, T]`` the recorded probability of each taken action (None: nothing to check).
        real: ``[prod(B) T]`` the rows that are transitions (a ``split_trajs`` batch's mask), or None.
        level: the chance of refusing correctly recorded data (at most).

    Raises:
        DatasetError: with the counts and the fix.

    Examples:
        >>> g = torch.Generator().manual_seed(0)
        >>> q = 0.6 + 0.3 * torch.rand(2000, generator=g)  # the likelier of two actions at each row
        >>> took = torch.rand(2000, generator=g) < q
        >>> check_minority_actions(torch.where(took, q, 1 - q))  # sampled: accepted
        >>> check_minority_actions(q)  # doctest: +ELLIPSIS
        Traceback (most recent call last):
        ...
        safe_cce.data.dataset.DatasetError: the recorded behaviour probabilities say the behaviour sampled, yet of 2000 rows...
    """
    if prob is None or not prob.is_floating_point() or not prob.numel():
        return
    mu = prob.reshape(-1).double()
    if real is not None and real.shape == mu.shape:
        mu = mu[real]
    mu = mu[torch.isfinite(mu) & (mu > 0) & (mu <= 1)]  # other values are refused, with their own message, later
    T = mu.numel()
    if not T:
        return
    major = mu > 0.5
    expected = float(torch.where(major, (1 - mu) / mu, torch.zeros_like(mu)).sum())
    taken = int((mu < 0.5).sum())
    if expected - taken <= math.sqrt(2 * T * math.log(1 / level)):
        return
    raise DatasetError(
        f"the recorded behaviour probabilities say the behaviour sampled, yet of {T} rows the {int(major.sum())} "
        f"whose action was recorded above 1/2 expect about {expected:.0f} takes of an action recorded below 1/2, "
        f"and there were {taken} (a shortfall the recorded probabilities give a chance under {level:g}): the actor "
        "played its most likely action and recorded that action's probability. A torchrl ProbabilisticActor plays "
        "its mode outside set_exploration_type(ExplorationType.RANDOM) (e.g. in env.rollout(n, actor)) and in a "
        "Collector at exploration_type=ExplorationType.DETERMINISTIC; collect again sampling (a Collector's "
        "default, RANDOM), or, for a behaviour that really was deterministic, record behaviour_prob = 1.")


def check_recorded_probabilities(states: torch.Tensor, actions: torch.Tensor, mu: torch.Tensor, num_states: int,
                                 num_actions: int, level: float = MODE_RUN_LEVEL) -> None:
    """Refuse recorded behaviour probabilities that the actions' own frequencies contradict (index states).

    Whatever the behaviour (stationary or not), each visit ``t`` of a state ``s`` has
    ``E[1{a_t = a} / mu_t(a|s) | past] = 1`` for an action it gives positive probability, so over the
    ``n(s)`` visits ``Z(s, a) = sum_{t: s_t = s, a_t = a} 1 / mu_t`` has mean ``n(s)``: a martingale with
    increments in ``[0, 1 / mu]``. Bernstein's (Freedman's) inequality bounds its upper deviation with the
    variance ``sum_t (1 / mu_t - 1)`` and its lower one with the second moment ``sum_t 1 / mu_t``, each the
    larger of its estimate from the taken visits (``sum 1 / mu^2 - 1 / mu``, ``sum 1 / mu^2``, without bias)
    and from the pair's mean recorded ``1 / mu`` over all ``n(s)`` visits (a sample that took a rare action too
    seldom has the first too small, which would read its own shortfall as evidence); a pair beyond
    either at ``level`` (Bonferroni over the pairs and both tails) is an error. Recorded probabilities that
    do not belong to the actions: an ``EGreedyModule`` (or any wrapper) that replaces the actor's action
    after it recorded its log-probability, ``behaviour_prob = 1 / A`` set for a behaviour that is not uniform,
    an actor that played its mode (FrozenLake-v1: action 0 at each of 1,323 visits of state 0, each recorded
    at 0.25, ``Z = 5292`` against ``n = 1323``).

    Args:
        states, actions: ``[T]`` integer state and action indices.
        mu: ``[T]`` the recorded probability of each taken action.
        num_states, num_actions: S and A.
        level: the overall chance of refusing correctly recorded data (at most).

    Raises:
        DatasetError: naming the pair, its counts, and the likely causes.

    Examples:
        >>> s, a = torch.zeros(400, dtype=torch.long), torch.zeros(400, dtype=torch.long)
        >>> check_recorded_probabilities(s, a, torch.full((400,), 0.25), 1, 4)  # doctest: +ELLIPSIS
        Traceback (most recent call last):
        ...
        safe_cce.data.dataset.DatasetError: the recorded behaviour probabilities contradict how often the actions were taken: in state 0 action 0 was taken 400 times in 400 visits...
    """
    pair = states.long() * num_actions + actions.long()
    P = num_states * num_actions
    w = mu.double().reciprocal()
    z = torch.zeros(P, dtype=torch.float64).index_add_(0, pair, w)
    m2 = torch.zeros(P, dtype=torch.float64).index_add_(0, pair, w * w)
    b = torch.zeros(P, dtype=torch.float64).scatter_reduce_(0, pair, w, "amax", include_self=False)
    taken = torch.bincount(pair, minlength=P)
    visits = torch.bincount(states.long(), minlength=num_states).double().repeat_interleave(num_actions)
    seen = taken > 0
    log_term = math.log(2 * max(int(seen.sum()), 1) / level)
    excess = z - visits
    # the visits' sums of 1/mu - 1 (variance) and 1/mu (second moment): the larger of two estimates, from
    # the taken visits and from the pair's recorded mean 1/mu over every visit (a stationary behaviour)
    mean_w = torch.where(seen, z / taken.clamp_min(1), torch.zeros_like(z))
    var_up = torch.maximum((m2 - z).clamp_min(0.0), visits * (mean_w - 1).clamp_min(0.0))
    second = torch.maximum(m2, visits * mean_w)
    upper = (2 * var_up * log_term).sqrt() + b * log_term / 3
    lower = (2 * second * log_term).sqrt()
    bad = seen & ((excess > upper) | (-excess > lower))
    if not bad.any():
        return
    k = int(torch.where(bad, (excess.abs() / torch.where(excess > 0, upper, lower).clamp_min(1e-12)),
                        torch.zeros_like(excess)).argmax())
    s_, a_ = divmod(k, num_actions)
    mean_mu = float(taken[k] / z[k])
    raise DatasetError(
        f"the recorded behaviour probabilities contradict how often the actions were taken: in state {s_} action {a_} "
        f"was taken {int(taken[k])} times in {int(visits[k])} visits, recorded at probability {mean_mu:.4g} (harmonic "
        f"mean), so the sum of 1 / mu over those takes is {float(z[k]):.6g} where the visits give it mean "
        f"{int(visits[k])} (a deviation the recorded probabilities give a chance under {level:g}, over all the "
        f"{int(seen.sum())} pairs). Record the probability of the policy that chose each action: a wrapper that "
        "changes the actor's action after it recorded its log-probability (torchrl's EGreedyModule) records the "
        "wrong one, as does behaviour_prob = 1 / A for a behaviour that is not uniform, or an actor that played its "
        "mode (outside set_exploration_type(ExplorationType.RANDOM)).")


def check_continuity(td: TensorDictBase) -> None:
    """Raise :class:`DatasetError` where ``next observation[t] != observation[t + 1]`` inside a segment.

    A row opens a segment when it is a start (``is_init``), a cut (``segment_start``), or the row
    before ended (``done``); everywhere else it must continue the row before.
    """
    keys = set(td.keys(include_nested=True, leaves_only=True))
    if "observation" not in keys or ("next", "observation") not in keys or td.batch_size[0] < 2:
        return
    for key in ("observation", ("next", "observation")):  # NaN != NaN: a NaN would read as a break
        error = nonfinite_error(td, key)
        if error is not None:
            raise error
    obs, nxt = td.get("observation"), td.get(("next", "observation"))
    T = obs.shape[0]
    opens = segment_starts(td)
    ended = ended_steps(td)
    if ended is not None:
        opens[1:] |= ended.reshape(-1)[:-1]
    same = (nxt[:-1] == obs[1:]).reshape(T - 1, -1).all(-1)
    broken = ~same & ~opens[1:]
    if broken.any():
        t = int(broken.nonzero()[0]) + 1
        raise TrajectoryOrderError(
            f"the transitions are not in trajectory order: row {t - 1}'s next observation differs from row {t}'s "
            f"observation, and row {t} does not open a trajectory (is_init False).",
            "Estimators that walk the data in time order (ETD, PTD) need each trajectory's rows in sequence. Fix: keep "
            "the ('collector', 'traj_ids') the Collector writes (rows are then grouped by trajectory), pass [*B, T] "
            "data of several env copies unflattened, record starts with torchrl's InitTracker, read a wrapped "
            "circular buffer in write order; or use a counts-only estimator (the tabular ones), which needs no order.")


class TrajectoryOrderError(DatasetError):
    """The rows break a trajectory (:func:`check_continuity`): ``where`` names the first break, ``fix`` what to do.

    A caller with other needs (a pipeline that splits by trajectory whatever its estimator) keeps ``where`` and
    says its own fix.
    """

    def __init__(self, where: str, fix: str) -> None:
        super().__init__(f"{where} {fix}")
        self.where, self.fix = where, fix
