"""Checks of user settings, shared by the command line, the recipes and the pipelines.

Each check raises ``ValueError`` with one line that says what is wrong and how to fix it,
before anything slow starts or anything is written. :class:`CheckedArgumentParser` runs the
range checks of :data:`RANGES` on every parsed flag of that name (so every script that parses
``--iterations`` rejects ``--iterations 0`` as a usage error), checks ``--device``, ``--out``,
``--dataset`` and ``--resume``; :func:`check_cce_config` / :func:`check_cac_config` check a
whole config, whether it came from flags, a ``--config`` file or Python.

Judgements made here (documented in the README's bad-input table):

- ``margin`` must be >= 0: a negative margin would select against ``alpha + |margin|``, a
  silently looser constraint; to loosen it, raise ``alpha`` instead (the same effect, visible).
- seeds must be >= 0; iteration and size counts >= 1; ``bootstrap`` is 0 (off) or >= 2; ``samples``
  > 10, the CEM trainer's own rule (Algorithm 1 of the paper, ``safe_cce.utils.schedules.MIN_SAMPLES``).

One rule per setting name, for every config dataclass that has the field (FiniteCCEConfig,
FiniteCACConfig, VehicleConfig) and every flag of that dest; ``tests/pipelines/test_checks.py``
checks that every numeric field of the finite configs has one.
"""
from __future__ import annotations

import argparse
import math
import os
from numbers import Real
from pathlib import Path
from typing import Any, Callable

from safe_cce.utils.registry import ANCHOR_RARE, CERTIFICATE_BOUNDS

__all__ = ["RANGES", "CheckedArgumentParser", "check_range", "check_device", "check_output_folder",
           "check_dataset_folder", "check_resume_folder", "check_cce_config", "check_cac_config",
           "check_sample_memory", "check_transition_memory", "physical_memory_bytes", "check_env_kwargs", "env_parameters",
           "check_model_memory", "check_rollout_memory", "cac_config_warnings", "folder_argument"]


def _int_at_least(low: int) -> Callable[[Any], str | None]:
    def rule(v):
        if isinstance(v, bool) or not isinstance(v, int) or v < low:
            return f"must be an integer >= {low}, got {v!r}"
        return None
    return rule


def _real(low: float, high: float, *, low_open: bool = False, high_open: bool = False) -> Callable[[Any], str | None]:
    lo, hi = ("(" if low_open else "["), (")" if high_open else "]")
    span = f"in {lo}{low:g}, {high:g}{hi}" if math.isfinite(high) else (f"> {low:g}" if low_open else f">= {low:g}")

    def rule(v):
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            return f"must be a finite number {span}, got {v!r}"
        if v < low or (low_open and v == low) or v > high or (high_open and v == high):
            return f"must be {span}, got {v!r}"
        return None
    return rule


def _bootstrap(v) -> str | None:
    if isinstance(v, bool) or not isinstance(v, int) or v < 0 or v == 1:
        return f"must be 0 (off) or at least 2 replicates, got {v!r}"
    return None


def _samples(v) -> str | None:
    from safe_cce.utils.schedules import MIN_SAMPLES

    if isinstance(v, bool) or not isinstance(v, int) or v < MIN_SAMPLES:
        return f"must be an integer > {MIN_SAMPLES - 1} (Algorithm 1 of the paper), got {v!r}"
    return None


def _margin(v) -> str | None:
    msg = _real(0.0, math.inf)(v)
    if msg and isinstance(v, (int, float)) and not isinstance(v, bool) and v < 0:
        return (f"must be >= 0, got {v!r}: a negative margin would select against alpha + {-v:g}, silently loosening "
                "the constraint; raise --alpha instead if that is what you want")
    return msg


_POS_INT, _NONNEG_INT = _int_at_least(1), _int_at_least(0)
_UNIT_OPEN_LOW = _real(0.0, 1.0, low_open=True)
_POSITIVE = _real(0.0, math.inf, low_open=True)


def _signal_pairs(v) -> str | None:
    """A known signal range: finite numbers, a low and a high per signal (their count is checked against the data's
    signals when the run starts, :func:`~safe_cce.certification.signal_range.range_from_pairs`)."""
    vals = list(v) if isinstance(v, (list, tuple)) else [v]  # the command line checks one value at a time
    if (isinstance(v, (list, tuple)) and len(vals) % 2) or not all(
            isinstance(x, Real) and math.isfinite(float(x)) for x in vals):
        return f"must be finite numbers, a low and a high per signal (reward, then costs: 0 1 0 1), got {v!r}"
    return None


def _ladder(v) -> str | None:
    """The ladder's widths (:func:`~safe_cce.certification.ladder.ladder_error`; the command line checks one at a time)."""
    from safe_cce.certification.ladder import ladder_error

    return ladder_error(v, one_value=True)


def _ladder_steps(v) -> str | None:
    """The policies between two rungs (:func:`~safe_cce.certification.ladder.ladder_steps_error`)."""
    from safe_cce.certification.ladder import ladder_steps_error

    return ladder_steps_error(v)


# setting (argparse dest / config field) -> rule returning an error text or None
RANGES: dict[str, Callable[[Any], str | None]] = {
    "iterations": _POS_INT, "samples": _samples, "seed": _NONNEG_INT, "seeds": _NONNEG_INT,
    "elite_fraction": _UNIT_OPEN_LOW, "lam": _real(0.0, 1.0), "pt": _real(0.0, 1.0, low_open=True, high_open=True),
    "ridge": _real(0.0, math.inf), "step_size": _POSITIVE, "gamma": _real(0.0, 1.0, high_open=True),
    "data_steps": _POS_INT, "data_envs": _POS_INT, "data_horizon": _POS_INT, "order": _POS_INT,
    "temperature": _POSITIVE, "init_std": _POSITIVE, "min_std": _real(0.0, math.inf),
    "smoothing": _UNIT_OPEN_LOW, "std_smoothing": _UNIT_OPEN_LOW, "margin": _margin, "bootstrap": _bootstrap,
    "confidence": _real(0.5, 1.0, high_open=True), "certify": _real(0.5, 1.0, high_open=True),
    "holdout_fraction": _real(0.0, 1.0, low_open=True, high_open=True), "anchor_count": _NONNEG_INT,
    "anchor_rare": lambda v: None if v in ANCHOR_RARE else f"must be one of {ANCHOR_RARE}, got {v!r}",
    "certificate_bound": lambda v: (None if v in CERTIFICATE_BOUNDS
                                    else f"must be one of {CERTIFICATE_BOUNDS}, got {v!r}"),
    "signal_range": _signal_pairs, "ladder": _ladder, "ladder_iterations": _NONNEG_INT,
    "ladder_steps": _ladder_steps,
    # collect / evaluate / the recipes' own flags
    "steps": _POS_INT, "envs": _POS_INT, "horizon": _POS_INT, "episodes": _POS_INT, "visit_steps": _POS_INT,
    "cce_iterations": _POS_INT, "cac_steps": _POS_INT, "cac_replicas": _POS_INT, "cac_horizon": _POS_INT,
    "cac_actor_every": _POS_INT, "cac_checkpoint_every": _POS_INT, "cac_actor_scale": _POSITIVE,
    "eval_paths": _POS_INT, "eval_steps": _POS_INT,
    # constrained actor-critic
    "steps_per_iteration": _POS_INT, "replicas": _POS_INT, "actor_every": _POS_INT, "perturbation": _POSITIVE,
    "theta_max": _POSITIVE, "lambda_max": _POSITIVE, "total_steps": _POS_INT, "actor_scale": _POSITIVE,
}


def check_range(name: str, value: Any, flag: str | None = None) -> None:
    """Raise ``ValueError`` when ``value`` breaks the rule of setting ``name`` (None passes).

    Examples:
        >>> check_range("iterations", 3)
        >>> check_range("iterations", 0, "--iterations")
        Traceback (most recent call last):
        ...
        ValueError: --iterations must be an integer >= 1, got 0
    """
    rule = RANGES.get(name)
    msg = None if rule is None or value is None else rule(value)
    if msg:
        raise ValueError(f"{flag or name} {msg}")


def check_device(name: str | None) -> None:
    """Refuse a torch device string that does not parse or names hardware this torch cannot use."""
    if name is None:
        return
    import torch

    try:
        dev = torch.device(name)
    except (RuntimeError, TypeError):
        raise ValueError(f"unknown device {name!r}; use cpu, cuda or cuda:N (an NVIDIA GPU), or mps (Apple).") from None
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            build = "this torch build has no CUDA" if torch.version.cuda is None else "no CUDA GPU is visible"
            raise ValueError(f"device {name!r}: {build} (torch {torch.__version__}); use --device cpu.")
        if dev.index is not None and dev.index >= torch.cuda.device_count():
            raise ValueError(f"device {name!r}: only {torch.cuda.device_count()} CUDA device(s) are visible "
                             f"(cuda:0..cuda:{torch.cuda.device_count() - 1}).")
    elif dev.type == "mps" and not torch.backends.mps.is_available():
        raise ValueError(f"device {name!r}: MPS is not available here; use --device cpu.")
    elif dev.type not in ("cpu", "cuda", "mps"):
        raise ValueError(f"device {name!r}: safe_cce runs on cpu, cuda or mps, not {dev.type}.")


def check_output_folder(path: str | Path, flag: str = "--out") -> None:
    """Refuse an output folder that is a file, lies under a file, or cannot be written."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise ValueError(f"{flag} {path} is a file, not a folder; choose another {flag}.")
    probe = path
    while not probe.exists():
        if probe.parent == probe:
            break
        probe = probe.parent
    if probe.exists() and not probe.is_dir():
        raise ValueError(f"cannot create {flag} {path}: {probe} is a file, not a folder; choose another {flag}.")
    if probe.exists() and not os.access(probe, os.W_OK | os.X_OK):
        raise ValueError(f"cannot write into {probe} (permission denied); choose another {flag}.")


def check_dataset_folder(path: str | Path | None, flag: str = "--dataset") -> None:
    """Refuse a ``--dataset`` that is not a dataset folder (before anything slow starts)."""
    if path is None:
        return
    from safe_cce.data.dataset import METADATA_FILE

    path = Path(path)
    if not path.exists():
        raise ValueError(f"{flag} {path} does not exist; collect one first (safe-cce collect BENCHMARK --out {path}).")
    if not (path / METADATA_FILE).is_file():
        raise ValueError(f"{flag} {path} is not a dataset folder ({METADATA_FILE} is missing); pass a folder written "
                         "by safe-cce collect or BehaviourDataset.save.")


def check_resume_folder(out: str | Path, *, checkpoint: bool) -> None:
    """``--resume`` needs something to resume: the folder (and with ``checkpoint``, its checkpoint.pt)."""
    out = Path(out)
    if not out.is_dir() or (checkpoint and not (out / "checkpoint.pt").is_file()):
        what = "does not exist" if not out.exists() else "holds no checkpoint.pt"
        raise ValueError(f"--resume: {out} {what}, so there is no run to continue; check --out, or drop --resume to "
                         "start a new run.")


def physical_memory_bytes() -> int | None:
    """This machine's RAM (None where the OS does not say)."""
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):
        return None


def check_sample_memory(samples: int, param_dim: int, *, flag: str = "--samples") -> None:
    """Refuse a population whose parameter samples alone would not fit in memory.

    CEM holds the samples, their noise and the evaluator's per-sample work at once: at least
    four float32 copies of ``[samples, param_dim]``; more than half the machine's RAM is refused.
    """
    ram = physical_memory_bytes()
    need = 4 * 4 * samples * param_dim
    if ram is not None and need > ram // 2:
        raise ValueError(f"{flag} {samples} needs at least {need / 2**30:.1f} GiB for {samples} x {param_dim} policy "
                         f"parameters (this machine has {ram / 2**30:.1f} GiB); use fewer samples.")


def env_parameters(name: str) -> dict:
    """The constructor parameters of benchmark ``name``: ``{parameter: (annotation text, default)}``."""
    import inspect

    import safe_cce_envs as envs

    params = inspect.signature(envs.BENCHMARKS[name].__init__).parameters
    skip = (inspect.Parameter.VAR_KEYWORD, inspect.Parameter.VAR_POSITIONAL)
    return {p: (str(v.annotation), v.default) for p, v in params.items() if p != "self" and v.kind not in skip}


def _type_error(key: str, value: Any, annotation: str, default: Any) -> str | None:
    """Why ``value`` does not fit a parameter annotated ``annotation`` (None when it fits or is unknown)."""
    text = annotation.replace(" ", "")
    kinds = set(text.split("|"))
    if value is None:
        return None if "None" in kinds or default is None else f"{key} cannot be null"
    if kinds & {"int"} and not kinds & {"float", "Sequence[float]", "Sequence[int]"} and kinds <= {"int", "None"}:
        if isinstance(value, bool) or not isinstance(value, int):
            return f"{key} must be an integer, got {value!r}"
    elif kinds <= {"float", "None"} and "float" in kinds:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            return f"{key} must be a number, got {value!r}"
    elif kinds == {"bool"} and not isinstance(value, bool):
        return f"{key} must be true or false, got {value!r}"
    return None


def check_env_kwargs(name: str, kwargs: dict) -> None:
    """Refuse benchmark arguments it does not take, or of the wrong type (``num_states=10.5``).

    Examples:
        >>> check_env_kwargs("threshold_mdp", {"num_states": 40})
        >>> check_env_kwargs("threshold_mdp", {"num_states": 10.5})
        Traceback (most recent call last):
        ...
        ValueError: benchmark 'threshold_mdp': num_states must be an integer, got 10.5
    """
    import safe_cce_envs as envs

    if name not in envs.BENCHMARKS:
        raise ValueError(f"unknown benchmark {name!r}; choose one of {sorted(envs.BENCHMARKS)}.")
    params = env_parameters(name)
    unknown = sorted(set(kwargs) - set(params))
    if unknown:
        raise ValueError(f"benchmark {name!r} takes no argument {unknown}; its arguments are {list(params)}.")
    for key, value in kwargs.items():
        msg = _type_error(key, value, *params[key])
        if msg:
            raise ValueError(f"benchmark {name!r}: {msg}")
    check_range("gamma", kwargs.get("gamma"), "gamma")


def check_transition_memory(transitions: int, *, flag: str = "--steps x --envs") -> None:
    """Refuse a dataset that could not be held in memory while it is collected.

    Collection keeps every step's TensorDict and then stacks them: at least ~2 x 64 bytes per
    transition; more than half the machine's RAM is refused.
    """
    ram = physical_memory_bytes()
    need = 128 * transitions
    if ram is not None and need > ram // 2:
        raise ValueError(f"{flag} = {transitions} transitions need at least {need / 2**30:.1f} GiB while collecting "
                         f"(this machine has {ram / 2**30:.1f} GiB); collect fewer.")


def _too_big(need: int) -> int | None:
    """The limit (half this machine's RAM) when ``need`` bytes exceed it, else None."""
    ram = physical_memory_bytes()
    return ram // 2 if ram is not None and need > ram // 2 else None


def check_model_memory(name: str, kwargs: dict) -> None:
    """Refuse a finite benchmark whose dense model would not fit in memory, before it is built.

    The transition tensor ``[S, A, S]`` alone takes ``8 S^2 A`` bytes in float64 (the exact
    evaluation and the LP use it); more than half the machine's RAM is refused.

    Examples:
        >>> check_model_memory("chain_walk", {"num_states": 1_000_000_000})
        Traceback (most recent call last):
        ...
        ValueError: chain_walk with num_states=1000000000 needs about 1.6e+10 GB for its [S, A, S] transition model (S=1000000000, A=2), over the limit of ... GB (half this machine's memory); use fewer states.
    """
    params = env_parameters(name) if name in _finite_benchmarks() else {}
    if "num_states" not in params:
        return
    S = kwargs.get("num_states", params["num_states"][1])
    A = kwargs.get("num_actions", params.get("num_actions", (None, 2))[1])
    if not isinstance(S, int) or not isinstance(A, int):
        return
    need = 8 * S * S * A
    limit = _too_big(need)
    if limit is not None:
        raise ValueError(f"{name} with num_states={S} needs about {need / 1e9:.3g} GB for its [S, A, S] transition "
                         f"model (S={S}, A={A}), over the limit of {limit / 1e9:.3g} GB (half this machine's memory); "
                         "use fewer states.")


def _finite_benchmarks() -> tuple[str, ...]:
    from safe_cce.utils.registry import FINITE_NAMES

    return FINITE_NAMES


# bytes per path and step of a batched Monte Carlo rollout (the steps' TensorDicts are kept): the
# threshold MDP's 100,000 paths x 132 steps held over 0.9 GB (70 bytes each), rounded down
ROLLOUT_BYTES_PER_PATH_STEP = 64


def check_rollout_memory(episodes: int, steps: int | None = None, *, flag: str = "--episodes") -> None:
    """Refuse a batched Monte Carlo evaluation whose paths could not be held in memory at once.

    Args:
        episodes: paths, all run at once.
        steps: steps per path (None: counted as 100, fewer than any default of ``safe-cce evaluate``).

    Examples:
        >>> check_rollout_memory(100, 50)
    """
    need = ROLLOUT_BYTES_PER_PATH_STEP * episodes * (steps or 100)
    limit = _too_big(need)
    if limit is not None:
        raise ValueError(f"{flag} {episodes} runs every path at once and needs at least {need / 1e9:.3g} GB, over the "
                         f"limit of {limit / 1e9:.3g} GB (half this machine's memory); use fewer episodes.")


def cac_config_warnings(config) -> list[str]:
    """Settings of a :class:`~safe_cce.pipelines.finite_cac.FiniteCACConfig` that leave its actor (mostly) idle.

    Examples:
        >>> from safe_cce.pipelines.finite_cac import FiniteCACConfig
        >>> cac_config_warnings(FiniteCACConfig(iterations=5, steps_per_iteration=100, actor_every=1000))[0][:60]
        'actor_every 1000 > iterations x steps_per_iteration = 5 x 10'
    """
    out = []
    total = config.iterations * config.steps_per_iteration
    if config.actor_every > total:
        out.append(f"actor_every {config.actor_every} > iterations x steps_per_iteration = {config.iterations} x "
                   f"{config.steps_per_iteration} = {total} env steps: the actor never moves, so the initial (uniform) "
                   f"policy comes back; use --actor-every <= {total} or more --iterations.")
    elif config.actor_every > config.steps_per_iteration:
        out.append(f"actor_every {config.actor_every} > steps_per_iteration {config.steps_per_iteration}: the actor "
                   f"moves only once every {math.ceil(config.actor_every / config.steps_per_iteration)} iterations.")
    if config.perturbation > 2 * config.theta_max:
        out.append(f"perturbation {config.perturbation:g} is wider than the theta box (2 x theta_max = "
                   f"{2 * config.theta_max:g}): SPSA divides its gradient by it, so the actor barely moves; use a "
                   f"perturbation <= {2 * config.theta_max:g} (default 1.5).")
    return out


def _check_fields(values: dict, names) -> None:
    for name in names:
        check_range(name, values.get(name))


def check_cce_config(config) -> None:
    """Check every range of a :class:`~safe_cce.pipelines.config.FiniteCCEConfig` and its device."""
    values = config.to_dict()
    _check_fields(values, [f for f in values if f in RANGES])
    if "ladder" in values:  # the rule above reads a command line's values one at a time; a config's must be a list
        from safe_cce.certification.ladder import check_ladder

        check_ladder(values["ladder"])
    check_range("gamma", (values.get("env_kwargs") or {}).get("gamma"), "gamma")
    check_device(values.get("device"))


def check_cac_config(config) -> None:
    """Check every range of a :class:`~safe_cce.pipelines.finite_cac.FiniteCACConfig` and refuse an absurd perturbation."""
    values = config.to_dict()
    _check_fields(values, [f for f in values if f in RANGES])
    check_range("gamma", (values.get("env_kwargs") or {}).get("gamma"), "gamma")
    if config.perturbation >= 1e3 * config.theta_max:
        raise ValueError(f"perturbation {config.perturbation:g} is over 1000 x theta_max ({config.theta_max:g}): SPSA "
                         "divides its gradient by it, so the actor would not move and the initial (uniform) policy "
                         f"would come back; use a perturbation <= {2 * config.theta_max:g} (default 1.5).")


def folder_argument(text: str) -> Path:
    """The argparse ``type`` of ``--out``: a folder path; an empty one is refused (it would mean the current folder).

    Examples:
        >>> folder_argument("runs/a")
        PosixPath('runs/a')
    """
    if not text.strip():
        raise argparse.ArgumentTypeError("must name a folder, got '' (an empty path would write into the current "
                                         "folder); pass --out DIR, or --out . to mean this folder")
    return Path(text)


class CheckedArgumentParser(argparse.ArgumentParser):
    """An ``ArgumentParser`` that checks the parsed values of the settings it knows.

    Every dest in :data:`RANGES` is range-checked: a value out of its range is a usage error
    (exit status 2, argparse's usage and one line), as is an empty ``--out`` (every ``--out``
    of such a parser is a :func:`folder_argument`). ``device``, ``out`` (when ``--resume`` is not
    given, or given with an existing folder), ``dataset`` and ``resume`` are checked too: a
    folder or device that does not fit is not a usage error but raises ``ValueError`` (one line,
    exit status 1 where the command line reports it), before any slow start-up.
    """

    def add_argument(self, *names, **kwargs):
        if "--out" in names and kwargs.get("type") in (None, Path):
            kwargs["type"] = folder_argument
        return super().add_argument(*names, **kwargs)

    def parse_known_args(self, args=None, namespace=None):
        ns, extra = super().parse_known_args(args, namespace)
        try:
            for dest, value in vars(ns).items():
                if dest in RANGES and value is not None:
                    values = value if isinstance(value, list) else [value]
                    for v in values:
                        check_range(dest, v, "argument --" + dest.replace("_", "-") + ":")
        except ValueError as err:
            self.error(str(err))
        check_device(getattr(ns, "device", None))
        if getattr(ns, "out", None) is not None:
            check_output_folder(ns.out)
            if getattr(ns, "resume", False):
                check_resume_folder(ns.out, checkpoint=False)
        check_dataset_folder(getattr(ns, "dataset", None))
        return ns, extra
