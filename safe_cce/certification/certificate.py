"""Certify the policy a search returns on data the search never saw, or fall back and say so.

The high-confidence policy improvement pattern (Thomas, Theocharous and Ghavamzadeh, ICML 2015):
the search chooses on one part of the data; each candidate (the search's policy, its mixtures
with the behaviour, the behaviour itself) is then a fixed policy for the held-out part, where
the tabular evaluator's ``"certificate"`` bound (:mod:`safe_cce.prediction.functional.bounds`) holds at
every count. With ``M`` candidates each is first tested at level ``1 - delta / M`` (Bonferroni),
and, Holm's step-down, the rest again at ``1 - delta / (M - R)`` once ``R`` are certified, so the
one returned is feasible in truth with probability at least ``1 - delta`` whichever it is.
Among the certified candidates the one with the best pessimistic value wins. When the fallback
is safe (a policy the user gives, or the behaviour when it is itself certified), a candidate must
also improve on it: its pessimistic value must beat the fallback's estimated value, so little
data return the fallback rather than a certified policy worse than it (on the data-scarce
benchmark at 200 trajectories, one seed's certified mixture was worth 0.53 of V* beside the
behaviour's 0.88). When no candidate qualifies the run returns the fallback (the user's, else
the behaviour policy the data record; but when the behaviour's own held-out estimate breaks a
threshold, the candidate with the least bound violation, since the behaviour is then known to be
unsafe) and the certificate says it is not certified.

Cross-fitting (:func:`certify_folds`): with the data split in two, a search on each part gives a
set of candidates that is fixed for the OTHER part, so each set is certified on the part its
search never saw, the two sets sharing ``delta`` (half each, then Bonferroni within); the
certified candidate with the best pessimistic value over both wins. Every candidate is still
certified on data it was not selected on, and the better of two searches is returned: on the
data-scarce benchmark at 1000 trajectories (seeds 0-9) the certified V/V* went from 0.961 to
0.974, none infeasible in truth; a single search whose own policy misses the held-out test falls
to a coarse mixture with the behaviour, the other fold's search often passes.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Callable, Sequence

import torch
from tensordict import TensorDict

from safe_cce.certification.signal_range import range_caveat
from safe_cce.prediction.tabular import TabularEvaluator
from safe_cce.utils.registry import CERTIFICATE_BOUNDS

__all__ = ["Certificate", "CERTIFICATE_BOUNDS", "behaviour_is_candidate", "candidate_level", "certify_tables",
           "certify_folds", "PROCEDURES", "holm_step_down",
           "describe_certificate", "describe_grounds", "BOUND_BASIS", "bernstein_check", "describe_bernstein_check",
           "mixture_candidates", "MIXTURE_WEIGHTS"]

# what a claim by each held-out bound rests on, said beside the claim
BOUND_BASIS = {
    "certificate": ("by the large-sample certificate: it assumes no successor rarer than about 1/n of a pair's n "
                    "held-out visits hides a far-off value (README 'a known limit')"),
    "bernstein": "by the empirical Bernstein certificate, valid at every count for this policy",
    "robust": "by the robust bound, valid at every count for every policy",
}
# the search policy's share in the candidates tried between it and the behaviour
MIXTURE_WEIGHTS = (1.0, 0.5, 0.25)
# how certify_tables shares delta between its candidates (Holm's step-down is uniformly more powerful)
PROCEDURES = ("holm", "bonferroni")


@dataclass
class Certificate:
    """What the held-out data say of the returned policy.

    Attributes:
        certified: whether the returned policy's bounds meet every threshold.
        choice: which candidate was returned (``"search"``, ``"mixture 0.5"``, ``"behaviour"``,
            ``"fallback: behaviour policy"``, ``"fallback: your fallback policy"``).
        confidence: the overall level ``1 - delta``; each candidate was tested at
            ``1 - delta / len(candidates)`` first (then higher, :func:`certify_tables`' Holm
            procedure; ``data["procedure"]``).
        bound: the held-out bound used (``"certificate"``, ``"bernstein"`` or ``"robust"``, :data:`CERTIFICATE_BOUNDS`).
        thresholds: ``[K]`` alpha.
        value_estimate, value_bound: the returned policy's held-out estimate and pessimistic bound.
        constraint_estimate, constraint_bound: ``[K]`` likewise for the constraints.
        data: transitions and trajectories of the search and held-out parts; for a claim by the
            ``"certificate"`` bound, ``valid_check``: the returned policy's empirical Bernstein bound
            (valid at every count) at the candidates' level, and whether it too meets alpha.
        candidates: one record per candidate (label, estimates, bounds, certified).
    """

    certified: bool
    choice: str
    confidence: float
    bound: str
    thresholds: list[float]
    value_estimate: float
    value_bound: float
    constraint_estimate: list[float]
    constraint_bound: list[float]
    data: dict = field(default_factory=dict)
    candidates: list[dict] = field(default_factory=list)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    def message(self) -> str:
        """One line for a report (:func:`describe_certificate`)."""
        return describe_certificate(self.to_dict())


def bernstein_check(row, thresholds, level: float, strict: bool = True) -> dict:
    """A certificate's ``data["valid_check"]``: the returned policy's empirical Bernstein bounds (``row``, one
    policy's evaluation with ``bound="bernstein"`` at ``level``) and whether they too meet ``thresholds``.

    Examples:
        >>> row = {"value_bound": torch.tensor(1.0), "constraint_bound": torch.tensor([0.4])}
        >>> bernstein_check(row, torch.tensor([0.5]), 0.99)["meets_alpha"]
        True
    """
    g = row["constraint_bound"].double().reshape(-1)
    alpha = torch.as_tensor(thresholds, dtype=torch.float64).reshape(-1).to(g.device)
    return {"bound": "bernstein", "confidence": float(level), "value_bound": float(row["value_bound"]),
            "constraint_bound": g.tolist(), "meets_alpha": bool(((g < alpha) if strict else (g <= alpha)).all())}


def describe_bernstein_check(check: dict) -> str:
    """What the bound valid at every count (:func:`bernstein_check`) makes of a large-sample claim.

    Examples:
        >>> describe_bernstein_check({"constraint_bound": [10.68], "meets_alpha": False})
        'the empirical Bernstein bound, valid at every count, says only G <= [10.68]'
    """
    g = [float(f"{b:.4g}") for b in check["constraint_bound"]]
    return f"the empirical Bernstein bound, valid at every count, {'agrees: ' if check['meets_alpha'] else 'says only '}G <= {g}"


def describe_grounds(cert: dict | None) -> str | None:
    """What a certified claim rests on (None for no claim): its bound (:data:`BOUND_BASIS`), whether the
    bound valid at every count agrees (``data["valid_check"]``) and, unless the user gave the signals'
    range, that the data's range is taken for the true one (:func:`~safe_cce.certification.signal_range.range_caveat`).

    Examples:
        >>> describe_grounds({"certified": True, "bound": "bernstein", "data": {}})
        'by the empirical Bernstein certificate, valid at every count for this policy'
    """
    if not cert or not cert.get("certified"):
        return None
    data = cert.get("data") or {}
    basis = BOUND_BASIS.get(cert.get("bound"))
    check = data.get("valid_check")
    if check:  # where it agrees, the assumption is not what the claim rests on
        basis = f"{'by the large-sample certificate' if check['meets_alpha'] else basis}; {describe_bernstein_check(check)}"
    parts = [x for x in (basis, range_caveat(data.get("signal_range"))) if x]
    return "; ".join(parts) or None


def describe_certificate(cert: dict | None, with_grounds: bool = True) -> str:
    """One line on a certificate (a :meth:`Certificate.to_dict`, as summaries hold it): what is
    certified, at which level and on which data, or plainly that nothing is; with ``with_grounds``,
    what a claim rests on (:func:`describe_grounds`) too.

    Examples:
        >>> describe_certificate(None)
        'not certified: this run held out no data for a certificate (certify=None)'
    """
    if not cert:
        return "not certified: this run held out no data for a certificate (certify=None)"
    g = ", ".join(f"{b:.4g}" for b in cert["constraint_bound"])
    a = ", ".join(f"{x:.4g}" for x in cert["thresholds"])
    held = (cert.get("data") or {}).get("holdout_transitions")
    why = (cert.get("data") or {}).get("uncertifiable")
    if why:
        return (f"NOT certified: {why}; returned the {cert['choice'].removeprefix('fallback: ')} instead (its bound "
                f"G <= [{g}]): do not treat it as feasible")
    if cert["certified"]:
        grounds = describe_grounds(cert) if with_grounds else None
        return (f"certified feasible at {cert['confidence']:.0%} ({cert['choice']}): G <= [{g}] against alpha [{a}], "
                f"V >= {cert['value_bound']:.4g}, on {held} held-out transitions the search never saw"
                + (f"; {grounds}" if grounds else ""))
    return (f"NOT certified: no candidate's {cert['confidence']:.0%} bound meets alpha [{a}] on the {held} held-out "
            f"transitions; returned the {cert['choice'].removeprefix('fallback: ')} instead (its bound "
            f"G <= [{g}]): do not treat it as feasible")


def candidate_level(confidence: float, num_candidates: int = len(MIXTURE_WEIGHTS) + 1) -> float:
    """The level each of ``num_candidates`` is tested at for an overall ``confidence`` (Bonferroni);
    a search that predicts the held-out test bounds its samples at this level too.

    Examples:
        >>> round(candidate_level(0.99), 6)  # four candidates: the search, two mixtures, the behaviour
        0.9975
    """
    return 1 - (1 - float(confidence)) / num_candidates


def holm_step_down(ok: torch.Tensor, bound: torch.Tensor, passes: Callable[[torch.Tensor], torch.Tensor],
                   bound_at: Callable[[float], torch.Tensor], num: int,
                   confidence: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Holm's step-down (Holm 1979) after a first Bonferroni test of ``num`` candidates.

    With ``R`` certified, the others are tested again at ``1 - (1 - confidence) / (num - R)`` until
    no more pass; every claim still holds together at ``confidence`` (a closed testing procedure
    with Bonferroni's local tests, valid under any dependence).

    Args:
        ok: ``[M]`` which candidates passed at ``1 - (1 - confidence) / num``.
        bound: ``[M, K]`` their constraint bounds at that level.
        passes: ``bound [M, K] -> [M]`` bool, which bounds certify (thresholds, attainability).
        bound_at: ``level -> [M, K]`` every candidate's constraint bound at another level.
        num: the candidates sharing ``1 - confidence`` (a reference row, never certified, excluded).
        confidence: the overall level.

    Returns:
        ``(ok, bound)``: the certified candidates and each one's bound at the last level it was tested at.

    Examples:
        >>> at = lambda level: torch.tensor([[1.0], [3.0 if level > 0.9 else 2.5]])  # narrower at 0.9
        >>> ok, b = holm_step_down(torch.tensor([True, False]), at(0.95), lambda g: (g <= 2.9).all(-1), at, 2, 0.9)
        >>> ok.tolist(), b.tolist()  # the second fails at 0.95, then passes alone at 0.9
        ([True, True], [[1.0], [2.5]])
    """
    while 0 < int(ok.sum()) < num:
        retest = bound_at(candidate_level(confidence, num - int(ok.sum())))
        bound = torch.where(ok[:, None], bound, retest)
        new = passes(retest) & ~ok
        if not new.any():
            break
        ok = ok | new
    return ok, bound


def behaviour_is_candidate(search, behaviour: torch.Tensor, thresholds, *, gamma: float,
                           initial: torch.Tensor | None, maximize: bool = True, strict: bool = False) -> bool:
    """Whether the behaviour and its mixtures are worth certifying: the behaviour's certainty-equivalent
    estimate on the SEARCH part meets every threshold.

    Decided before the held-out part is looked at, so the candidates stay fixed for it; when the
    behaviour is estimated infeasible its mixtures with the search's policy lean the same way, and
    testing them only costs the search's policy a share of ``delta`` (the chain walk's uniform
    behaviour has G = 10.5 against alpha = 8: its search's policy is then tested alone, at
    ``1 - delta`` of its fold instead of ``1 - delta / 4``). The behaviour is then kept as a
    reference only (``certify_tables(..., reference=True)``).

    Args:
        search: :class:`~safe_cce.prediction.statistics.TabularStatistics` of the search part.
        behaviour: ``[S, A]`` the behaviour table.
        thresholds: ``[K]`` alpha.

    Keyword Args:
        gamma, initial, maximize, strict: as :func:`certify_tables`.

    Examples:
        >>> import safe_cce_envs as envs
        >>> from safe_cce.data import UniformBehaviour, collect
        >>> from safe_cce.prediction.statistics import TabularStatistics
        >>> data = collect(envs.ThresholdMDP(batch_size=[100], horizon=20), UniformBehaviour(4), 20, seed=0)
        >>> stats, uniform = TabularStatistics.from_dataset(data, 400, 4), torch.full((400, 4), 0.25).double()
        >>> [behaviour_is_candidate(stats, uniform, [a], gamma=0.9, initial=None) for a in (1e9, -1e9)]
        [True, False]
    """
    alpha = torch.as_tensor(thresholds, dtype=torch.float64).reshape(-1)
    ev = TabularEvaluator(search, None, gamma=gamma, initial=initial, maximize=maximize)
    g = ev.evaluate_tables(torch.as_tensor(behaviour, dtype=torch.float64)[None])["constraint"][0]
    if g.numel() != alpha.numel():
        raise ValueError(f"thresholds has {alpha.numel()} entries; the data hold {g.numel()} costs.")
    return bool(((g < alpha) if strict else (g <= alpha)).all())


def mixture_candidates(search: torch.Tensor, behaviour: torch.Tensor, weights: Sequence[float] = MIXTURE_WEIGHTS,
                       anchor: torch.Tensor | None = None) -> tuple[torch.Tensor, list[str]]:
    """``([M, S, A], labels)``: ``w search + (1 - w) base`` for each weight, then ``anchor`` (when
    given; ``base`` is ``anchor``, else the behaviour), then the behaviour.

    Examples:
        >>> one = torch.tensor([[1.0, 0.0]])
        >>> tables, labels = mixture_candidates(one, torch.tensor([[0.5, 0.5]]), anchor=torch.tensor([[0.0, 1.0]]))
        >>> labels, tables[1].tolist()
        (['search', 'mixture 0.5', 'mixture 0.25', 'anchored behaviour', 'behaviour'], [[0.5, 0.5]])
    """
    base = behaviour if anchor is None else anchor
    tables = [w * search + (1 - w) * base for w in weights] + ([] if anchor is None else [anchor]) + [behaviour]
    labels = (["search" if w == 1 else f"mixture {w:g}" for w in weights]
              + ([] if anchor is None else ["anchored behaviour"]) + ["behaviour"])
    return torch.stack([t.double() for t in tables]), labels


def certify_tables(tables: torch.Tensor, labels: Sequence[str], holdout, thresholds, *, gamma: float,
                   initial: torch.Tensor | None, maximize: bool = True, confidence: float = 0.99,
                   strict: bool = False, fallback: torch.Tensor | None = None, fallback_label: str = "behaviour policy",
                   signal_range=None, data_info: dict | None = None,
                   reference: bool = False, procedure: str = "holm",
                   uncertifiable: str | None = None, bound: str = "certificate",
                   rungs: torch.Tensor | None = None,
                   rung_labels: Sequence[str] = ()) -> tuple[torch.Tensor, Certificate]:
    """Certify candidate policy tables on held-out statistics; return the chosen table and its certificate.

    Two ways to share ``delta`` between the ``M`` candidates (``procedure``), both valid whichever
    candidate is returned (every certified candidate is feasible at once with probability at least
    ``1 - delta``):

    * ``"bonferroni"``: each candidate is tested at ``1 - delta / M``.
    * ``"holm"`` (default; Holm 1979, step-down): test every candidate at ``1 - delta / M``; with
      ``R`` certified, test the others again at ``1 - delta / (M - R)``, until no more pass. A
      closed testing procedure with Bonferroni's local tests, so valid under any dependence, and
      never certifying less than Bonferroni: when the behaviour and its mixtures are safely
      feasible, the search's own policy is tested at the whole level.

    The ladder (``rungs``, a fixed-sequence test after the step-down): policies chosen, like the
    candidates, without the held-out data, in an order fixed beforehand (the search continued at narrower
    predicted widths and the points between them, each bolder than the last). Only when every candidate is certified do the rungs get
    the error, all of it: each is tested in turn at the whole ``1 - delta``, stopping at the first that
    fails. Valid whichever are true: a graphical procedure (Bretz et al. 2009) whose candidates pass their
    weight to the ladder only once all of them are rejected. If any candidate is infeasible, a false
    claim needs its own false pass first (the step-down's ``delta``); if none is, a false claim needs the
    first infeasible rung to pass at ``1 - delta``. The rungs cost nothing until then, and the candidates
    are tested exactly as without them.

    Each candidate's constraint bound is the one of the last level it was tested at (the level it
    passed at, when certified). The value bounds (which choose among the certified candidates and
    decide the improvement over a safe fallback) are made at ``1 - delta / (M + L)``: simultaneous over
    the candidates and the rungs.

    Args:
        tables: ``[M, S, A]`` candidates, chosen without the held-out data.
        labels: ``M`` names for the report.
        holdout: :class:`~safe_cce.prediction.statistics.TabularStatistics` of the held-out part.
        thresholds: ``[K]`` alpha.

    Keyword Args:
        gamma, initial, maximize, signal_range: as :class:`~safe_cce.prediction.TabularEvaluator`
            (``initial`` None: the held-out starts).
        confidence: the overall level ``1 - delta``.
        strict: feasibility as ``G < alpha`` instead of ``G <= alpha``.
        fallback: ``[S, A]`` returned when nothing is certified (default: the last candidate).
        fallback_label: its name in the certificate.
        data_info: sizes of the data parts, copied into the certificate.
        reference: the last table (the behaviour) is a reference only, not a candidate: its
            held-out estimate still decides the fallback, but it is never certified and does not
            count in the split of ``delta`` (:func:`behaviour_is_candidate` says when the
            behaviour is hopeless on the search part).
        procedure: ``"holm"`` or ``"bonferroni"`` (:data:`PROCEDURES`, above).
        uncertifiable: why these data can certify nothing, or None
            (:func:`~safe_cce.certification.signal_range.flat_cost_reason`). The bounds are still
            computed and reported, but no candidate is certified and the reason is the
            certificate's ``data["uncertifiable"]``.
        bound: the held-out bound (:data:`CERTIFICATE_BOUNDS`): ``"certificate"`` (default; a normal
            approximation that a rare transition the held-out part never shows can break, README "a known
            limit"), ``"bernstein"`` (an empirical Bernstein bound that charges a successor the data never
            show: valid at every count for the returned policy, wider) or ``"robust"`` (valid at every count
            for every policy, far wider).
        rungs: ``[L, S, A]`` the ladder (above), in the order it is tested; None: no ladder.
        rung_labels: ``L`` names for them.

    Returns:
        ``(table [S, A], certificate)``; a rung's record has ``rung`` (its place in the ladder) and ``tested``.

    Examples:
        >>> import safe_cce_envs as envs
        >>> from safe_cce.data import UniformBehaviour, collect
        >>> from safe_cce.prediction.statistics import TabularStatistics
        >>> env = envs.ThresholdMDP(batch_size=[100], horizon=20)
        >>> stats = TabularStatistics.from_dataset(collect(env, UniformBehaviour(4), 20, seed=0), 400, 4)
        >>> uniform = torch.full((1, 400, 4), 0.25, dtype=torch.float64)
        >>> table, cert = certify_tables(uniform, ["uniform"], stats, [1e9], gamma=0.9, initial=env.model.initial)
        >>> cert.certified, cert.choice
        (True, 'uniform')
    """
    tables = torch.as_tensor(tables, dtype=torch.float64)
    M = tables.shape[0]
    if len(labels) != M:
        raise ValueError(f"{M} candidate tables but {len(labels)} labels.")
    alpha = torch.as_tensor(thresholds, dtype=torch.float64).reshape(-1)
    if reference and M < 2:
        raise ValueError("reference=True needs a candidate before the reference table (the last one).")
    if procedure not in PROCEDURES:
        raise ValueError(f"procedure must be one of {PROCEDURES}, got {procedure!r}.")
    if bound not in CERTIFICATE_BOUNDS:
        raise ValueError(f"bound must be one of {CERTIFICATE_BOUNDS}, got {bound!r}.")
    L = 0 if rungs is None else int(rungs.shape[0])
    if len(rung_labels) != L:
        raise ValueError(f"{L} rung tables but {len(rung_labels)} rung labels.")
    num = M - 1 if reference else M
    value_level = candidate_level(confidence, num + L)  # Bonferroni over the candidates and the rungs
    everything = tables if L == 0 else torch.cat([tables, torch.as_tensor(rungs, dtype=torch.float64)])
    labels = list(labels) + list(rung_labels)

    def evaluate(level: float, policy: torch.Tensor, with_bound: str = bound) -> TensorDict:
        ev = TabularEvaluator(holdout, None, gamma=gamma, initial=initial, maximize=maximize, bound=with_bound,
                              confidence=level, signal_range=signal_range)
        return ev.evaluate_tables(policy)

    out = evaluate(value_level, everything)
    value_bound, g_bound = out["value_bound"], out["constraint_bound"].clone()
    if L:  # the candidates' first test shares delta between them alone (the rungs wait for the whole level)
        g_bound[:M] = evaluate(candidate_level(confidence, num), tables)["constraint_bound"]
    if g_bound.shape[1] != alpha.numel():
        raise ValueError(f"thresholds has {alpha.numel()} entries; the data hold {g_bound.shape[1]} costs.")

    def passes(bound: torch.Tensor) -> torch.Tensor:
        ok = ((bound < alpha) if strict else (bound <= alpha)).all(-1)
        if reference and ok.shape[0] == M:
            ok[M - 1] = False
        return ok & (uncertifiable is None)

    ok = torch.zeros(M + L, dtype=torch.bool)
    ok[:M] = passes(g_bound[:M])
    if procedure == "holm":
        ok[:M], g_bound[:M] = holm_step_down(ok[:M], g_bound[:M], passes,
                                             lambda level: evaluate(level, tables)["constraint_bound"], num, confidence)
    tested = 0
    if L and bool(ok[:num].all()):  # every candidate certified: the ladder gets the whole level, rung by rung
        ladder = evaluate(float(confidence), everything[M:])["constraint_bound"]
        for k in range(L):
            tested += 1
            g_bound[M + k] = ladder[k]
            if not bool(passes(ladder[k:k + 1])[0]):
                break
            ok[M + k] = True
    records = [{"label": labels[m], "value_estimate": float(out["value"][m]), "value_bound": float(value_bound[m]),
                "constraint_estimate": out["constraint"][m].tolist(), "constraint_bound": g_bound[m].tolist(),
                "certified": bool(ok[m]), "candidate": not (reference and m == M - 1),
                **({} if m < M else {"rung": m - M, "tested": m - M < tested})}
               for m in range(M + L)]
    # Safe improvement: when the fallback is safe (given by the user, or the behaviour certified
    # here), a candidate must beat the fallback's estimated value with its pessimistic one
    fb = tables[-1] if fallback is None else torch.as_tensor(fallback, dtype=torch.float64)
    fb_row = out[M - 1] if fallback is None else evaluate(value_level, fb[None])[0]
    sign = 1.0 if maximize else -1.0
    improves = sign * value_bound >= sign * fb_row["value"]
    reference_safe = fallback is not None or bool(ok[M - 1])
    eligible = ok & improves if reference_safe else ok.clone()
    if fallback is None and bool(ok[M - 1]):
        eligible[M - 1] = True  # the certified behaviour is always a candidate
    for m, rec in enumerate(records):
        rec["improves_on_fallback"] = bool(improves[m])
    if eligible.any():
        score = value_bound.masked_fill(~eligible, -torch.inf if maximize else torch.inf)
        m = int(score.argmax() if maximize else score.argmin())
        chosen, choice, certified = everything[m], labels[m], True
    elif fallback is None and bool((fb_row["constraint"] > alpha).any()):
        # the behaviour's own held-out estimate breaks a threshold: returning it would be, by the data,
        # unsafe, so the candidate closest to certified (least bound violation) comes back, uncertified
        violation = (g_bound[:M] - alpha).clamp_min(0).amax(-1)  # the rungs are no fallback
        if reference:
            violation[M - 1] = torch.inf
        m = int(violation.argmin())
        chosen = tables[m]
        choice, certified = f"fallback: {labels[m]} (the behaviour's own estimate is infeasible)", False
    else:
        m = None
        chosen, choice, certified = fb, f"fallback: {fallback_label}", False
    if m is None:
        row = (float(fb_row["value"]), float(fb_row["value_bound"]), fb_row["constraint"].tolist(),
               fb_row["constraint_bound"].tolist())
    else:
        row = (float(out["value"][m]), float(value_bound[m]), out["constraint"][m].tolist(), g_bound[m].tolist())
    info = {**dict(data_info or {}), "procedure": procedure,
            **({} if uncertifiable is None else {"uncertifiable": uncertifiable})}
    if certified and bound == "certificate":  # say whether a bound valid at every count agrees with the claim
        info["valid_check"] = bernstein_check(evaluate(value_level, chosen[None], "bernstein")[0], alpha, value_level,
                                              strict)
    cert = Certificate(certified, choice, float(confidence), bound, alpha.tolist(), *row, info, records)
    return chosen, cert


def rung_kwargs(rungs: tuple[torch.Tensor, Sequence[str]] | None) -> dict:
    """:func:`certify_tables`'s keywords for a ladder ``(tables [L, S, A], labels)`` (none for None)."""
    return {} if rungs is None else {"rungs": rungs[0], "rung_labels": list(rungs[1])}


def certify_folds(folds: Sequence[tuple[torch.Tensor, Sequence[str], object]], thresholds, *, gamma: float,
                  initial: torch.Tensor | None, maximize: bool = True, confidence: float = 0.99, strict: bool = False,
                  fallback: torch.Tensor | None = None, fallback_label: str = "behaviour policy", signal_range=None,
                  data_info: Sequence[dict] | None = None,
                  references: Sequence[bool] | None = None,
                  procedure: str = "holm", uncertifiable: str | None = None,
                  bound: str = "certificate",
                  rungs: Sequence[tuple[torch.Tensor, Sequence[str]] | None] | None = None
                  ) -> tuple[torch.Tensor, Certificate]:
    """Certify several candidate sets, each on its own held-out statistics, with one overall level.

    Fold ``f`` holds ``M_f`` candidates chosen without its held-out data (a search on the other
    part of a split, :func:`~safe_cce.certification.certified_tabular_cce` with ``cross_fit``).
    Each fold gets ``delta / F`` of the error, which :func:`certify_tables` shares between its
    ``M_f`` candidates (``procedure``), so by the union bound every certificate of every fold holds at once with
    probability at least ``1 - delta``; the certified candidate (one that also improves on a safe
    fallback, as in :func:`certify_tables`) with the best pessimistic value over all folds is
    returned. When no fold certifies one, the first fold's fallback decision stands.

    Args:
        folds: ``(tables [M_f, S, A], labels, holdout statistics)`` per fold.
        thresholds: ``[K]`` alpha.

    Keyword Args:
        gamma, initial, maximize, strict, fallback, fallback_label, signal_range, uncertifiable: as
            :func:`certify_tables`.
        confidence: the overall level ``1 - delta``.
        data_info: per fold, the sizes of its data parts; the returned fold's go into the
            certificate's ``data`` (with ``fold`` and ``folds``).
        references: per fold, whether its last table is a reference only (:func:`certify_tables`).
        procedure: how each fold shares its level between its candidates (:func:`certify_tables`).
        bound: the held-out bound (:func:`certify_tables`).
        rungs: per fold, ``(tables [L, S, A], labels)`` of its ladder (:func:`certify_tables`), or None.

    Returns:
        ``(table [S, A], certificate)``; each candidate record names its ``fold``, and a
        choice from fold ``f > 0`` reads ``"<label> (fold f)"``.

    Examples:
        >>> import safe_cce_envs as envs
        >>> from safe_cce.data import UniformBehaviour, collect
        >>> from safe_cce.prediction.statistics import TabularStatistics
        >>> env = envs.ThresholdMDP(batch_size=[100], horizon=20)
        >>> parts = [TabularStatistics.from_dataset(collect(env, UniformBehaviour(4), 20, seed=s), 400, 4) for s in (0, 1)]
        >>> uniform = torch.full((1, 400, 4), 0.25, dtype=torch.float64)
        >>> table, cert = certify_folds([(uniform, ["uniform"], parts[1]), (uniform, ["uniform"], parts[0])], [1e9],
        ...                             gamma=0.9, initial=env.model.initial)
        >>> cert.certified, len(cert.candidates), cert.data["folds"]
        (True, 2, 2)
    """
    if len(folds) == 0:
        raise ValueError("certify_folds needs at least one fold of (tables, labels, holdout statistics).")
    infos = list(data_info) if data_info is not None else [{} for _ in folds]
    refs = list(references) if references is not None else [False] * len(folds)
    ladders = list(rungs) if rungs is not None else [None] * len(folds)
    if len(infos) != len(folds) or len(refs) != len(folds) or len(ladders) != len(folds):
        raise ValueError(f"{len(folds)} folds but {len(infos)} data_info, {len(refs)} references and {len(ladders)} "
                         "rungs entries: give one per fold.")
    per_fold = 1 - (1 - float(confidence)) / len(folds)
    results = []
    for f, (tables, labels, holdout) in enumerate(folds):
        table, cert = certify_tables(tables, labels, holdout, thresholds, gamma=gamma, initial=initial,
                                     maximize=maximize, confidence=per_fold, strict=strict, fallback=fallback,
                                     fallback_label=fallback_label, signal_range=signal_range,
                                     data_info={**infos[f], "fold": f, "folds": len(folds)}, reference=refs[f],
                                     procedure=procedure, uncertifiable=uncertifiable, bound=bound,
                                     **rung_kwargs(ladders[f]))
        results.append((table, cert))
    sign = 1.0 if maximize else -1.0
    certified = [f for f, (_, c) in enumerate(results) if c.certified]
    best = max(certified, key=lambda f: sign * results[f][1].value_bound) if certified else 0
    table, cert = results[best]
    records = [{**rec, "fold": f} for f, (_, c) in enumerate(results) for rec in c.candidates]
    choice = cert.choice if best == 0 else f"{cert.choice} (fold {best})"
    return table, dataclasses.replace(cert, choice=choice, confidence=float(confidence), candidates=records)
