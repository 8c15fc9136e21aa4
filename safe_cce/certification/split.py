"""Split behaviour data by trajectory: one part for the search, one it never sees for the certificate."""
from __future__ import annotations

import torch
from tensordict import TensorDictBase

from safe_cce.utils.seeding import make_generator

__all__ = ["trajectory_ids", "split_trajectories"]


def trajectory_ids(transitions: TensorDictBase) -> torch.Tensor:
    """``[T]`` the index of the trajectory each transition belongs to (a new one at each ``is_init``).

    The first transition always opens a trajectory, whether or not the data mark it.
    """
    starts = transitions.get("is_init").reshape(-1).clone()
    starts[0] = True
    return starts.long().cumsum(0) - 1


def split_trajectories(transitions: TensorDictBase, holdout_fraction: float,
                       seed: int | torch.Generator = 0) -> tuple[TensorDictBase, TensorDictBase]:
    """Split transitions ``[T]`` into a search part and a held-out part, whole trajectories each.

    Each trajectory goes to the held-out part with probability ``holdout_fraction`` (drawn
    from ``seed``), so the two parts are independent given the behaviour policy: a policy
    chosen on the search part is a fixed policy for the held-out part, whose certificate then
    needs no correction for the search.

    Args:
        transitions: the dataset's transitions in time order, with ``is_init``.
        holdout_fraction: the held-out share of trajectories, in ``(0, 1)``.
        seed: an int seed or a ``torch.Generator``.

    Returns:
        ``(search, holdout)``, each a transitions TensorDict in time order.

    A dataset of ONE trajectory is cut in time instead: its first ``1 - holdout_fraction`` of
    steps for the search, the rest held out (marked as a start there). Given the state where
    the cut falls, the later steps are independent of the earlier ones (the Markov property),
    which is what counts-based certificates need; an estimated start distribution would see
    the cut as a start, so give the start distribution explicitly for such data.

    Raises:
        ValueError: a fraction outside ``(0, 1)``, or fewer than 2 transitions.

    Examples:
        >>> from tensordict import TensorDict
        >>> td = TensorDict(is_init=torch.tensor([1, 0, 1, 0, 1, 0, 1, 0], dtype=torch.bool), batch_size=[8])
        >>> search, holdout = split_trajectories(td, 0.5, seed=0)
        >>> search.batch_size[0] + holdout.batch_size[0], bool(search["is_init"][0] and holdout["is_init"][0])
        (8, True)
    """
    if not 0.0 < float(holdout_fraction) < 1.0:
        raise ValueError(f"holdout_fraction must lie in (0, 1), got {holdout_fraction}.")
    ids = trajectory_ids(transitions)
    num = int(ids[-1]) + 1
    if num < 2:
        T = transitions.batch_size[0]
        if T < 2:
            raise ValueError("the data hold one transition: a held-out certificate needs at least 2.")
        cut = min(T - 1, max(1, round(T * (1 - float(holdout_fraction)))))
        search, holdout = transitions[:cut], transitions[cut:].clone()
        holdout.get("is_init")[0] = True
        return search, holdout
    gen = make_generator(seed)
    held = torch.rand(num, generator=gen) < float(holdout_fraction)
    if held.all() or not held.any():  # both parts need a trajectory: move the first one across
        held[0] = ~held[0]
    mask = held[ids]
    return transitions[~mask], transitions[mask]
