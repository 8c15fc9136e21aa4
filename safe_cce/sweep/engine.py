"""Running a sweep's trials: one trial per folder, in this process or as Ray tasks.

``run_trial`` is the unit of work. It skips a trial whose ``summary.json`` exists, resumes one
whose ``checkpoint.pt`` exists (the pipelines continue exactly, same numbers), and records a
failure (``error.txt``: the traceback) instead of raising, so one bad trial never stops the others.
Each trial folder holds ``trial.json`` (what it runs), the pipeline's own files and, once it ended,
``record.json`` (status, times, the numbers the results tables use).

``run_sweep`` expands a spec, runs the trials with ``engine="local"`` (in this process, one at a
time) or ``engine="ray"`` (one ``ray.remote(num_cpus=1)`` task each, one torch thread each), and
writes the results over seeds (:mod:`safe_cce.sweep.results`). Ctrl-C or a kill leaves every
finished trial in place; running it again resumes.

Ray, not a home-made pool: a laptop run is a real one-node cluster (``ray.init(num_cpus=N)``;
``ray.init(local_mode=True)`` is gone in Ray 2.x, it raises), a cluster run the same code with
``address="auto"``. Tasks write their own folders, so on a cluster ``out`` is shared storage.
"""
from __future__ import annotations

import json
import logging
import math
import os
import socket
import time
import traceback
from pathlib import Path
from typing import Callable, Sequence

from safe_cce.sweep import methods as M
from safe_cce.sweep.spec import SweepSpec, Trial, expand

__all__ = ["run_trial", "run_sweep", "check_trial_settings", "finished_elsewhere", "ENGINES"]

ENGINES = ("local", "ray")
SUMMARY, TRIAL, RECORD, ERROR = "summary.json", "trial.json", "record.json", "error.txt"


def _report(summary: dict, folder: Path) -> dict:
    """V/V* and V_worst of a summary that lacks them (CAC's), from its final_policy.pt."""
    import torch

    import safe_cce_envs as envs
    from safe_cce.cmdp.report import optimum_reference, policy_report

    model = envs.make(summary["env"]).model.to(dtype=torch.float64)
    probs = torch.load(folder / "final_policy.pt", map_location="cpu", weights_only=False)["probs"].double()
    return policy_report(model, probs, summary["thresholds"], optimum_reference(model, summary["thresholds"]))


def score(summary: dict, folder: str | Path) -> dict:
    """The numbers the results use, from the summary of the pipeline run in ``folder``.

    ``ratio`` is the pipelines' ``fraction_of_lp_optimum``: ``V / V*`` when V is maximised and
    ``(V_worst - V) / (V_worst - V*)`` when it is minimised (V_worst: the largest cost-to-go of
    any policy), so 1 is the optimum either way.
    """
    if "fraction_of_lp_optimum" not in summary or "worst_value" not in summary:
        summary = {**summary, **_report(summary, Path(folder))}
    nan = lambda x: math.nan if x is None else float(x)  # noqa: E731
    return {"value": float(summary["final_exact_value"]), "constraint": list(summary["final_exact_constraint"]),
            "feasible": bool(summary["final_feasible"]), "lp_value": nan(summary.get("lp_value")),
            "worst_value": nan(summary["worst_value"]), "ratio": nan(summary["fraction_of_lp_optimum"]),
            "wall_seconds": float(summary["wall_seconds"]), "alpha": list(summary["thresholds"]),
            "maximize": bool(summary.get("maximize", True))}


def _read(path: Path) -> dict | None:
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        return None


def _write(path: Path, obj: dict) -> None:
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(obj, indent=2, default=str))
    os.replace(tmp, path)  # a kill never leaves half a JSON file


def _one_line(err: BaseException) -> str:
    return " ".join(f"{type(err).__name__}: {err}".split())


def run_trial(trial: Trial, root: str | Path) -> dict:
    """Run (or skip, or resume) one trial into ``root/trial.key``; never raises but on Ctrl-C.

    Returns:
        the record: the trial's labels, ``status`` (``"done"``, ``"skipped"``: finished before,
        ``"failed"``), ``error`` (one line), ``resumed_from`` (iterations found in a checkpoint),
        ``started``/``finished`` (Unix times), ``seconds`` (the trial's wall time, set-up
        included), where it ran (``host``, ``pid``, ``torch_threads``) and the numbers of :func:`score`.
    """
    folder = Path(root) / trial.key
    record = {"key": trial.key, **trial.labels(), "status": "failed", "error": "", "resumed_from": 0}
    saved = _read(folder / TRIAL)
    # settings added to the config class since the folder was written take their defaults
    saved = None if saved is None else {**M.config_class(trial.method)().to_dict(), **saved.get("config", {})}
    if saved is not None and saved != trial.config:
        diff = sorted(k for k in trial.config if saved.get(k) != trial.config[k])
        record["error"] = (f"{folder} holds a trial with other settings ({diff}); use another --out or delete "
                           "the folder.")
        return record
    summary = _read(folder / SUMMARY)
    if summary is not None:
        old = _read(folder / RECORD) or {}
        record.update({k: old[k] for k in ("started", "finished", "seconds", "resumed_from", "host", "pid") if k in old})
        try:
            record.update(status="skipped", **score(summary, folder))
        except Exception as err:  # noqa: BLE001 - a summary.json of another shape
            record["error"] = f"cannot score the finished trial's summary.json: {_one_line(err)}"
        return record
    folder.mkdir(parents=True, exist_ok=True)
    _write(folder / TRIAL, {"method": trial.method, "labels": trial.labels(), "config": trial.config})
    (folder / ERROR).unlink(missing_ok=True)
    ckpt = folder / "checkpoint.pt"
    if ckpt.is_file():
        from safe_cce.trainers.checkpoint import load_checkpoint

        try:
            record["resumed_from"] = len(load_checkpoint(ckpt)["rows"])
        except Exception:  # noqa: BLE001 - an unreadable checkpoint: the pipeline reports it below
            pass
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # one CPU per trial: many trials share the machine
    record.update(started=time.time(), host=socket.gethostname(), pid=os.getpid(),
                  torch_threads=torch.get_num_threads())
    try:
        config = M.config_class(trial.method)(**trial.config)
        summary = M.runner(trial.method)(config, folder)
        record.update(status="done", **score(summary, folder))
    except Exception as err:  # noqa: BLE001 - recorded, so the other trials go on
        record["error"] = _one_line(err)
        (folder / ERROR).write_text(traceback.format_exc())
    finally:
        torch.set_num_threads(threads)
    record["finished"] = time.time()
    record["seconds"] = record["finished"] - record["started"]
    _write(folder / RECORD, record)
    return record


def _run_local(trials: Sequence[Trial], root: Path, on_trial: Callable | None) -> list[dict]:
    records = []
    for trial in trials:
        records.append(run_trial(trial, root))
        if on_trial is not None:
            on_trial(records[-1])
    return records


def _run_ray(trials: Sequence[Trial], root: Path, on_trial: Callable | None, *, num_cpus: int | None,
             address: str | None) -> list[dict]:
    try:
        import ray
    except ImportError:
        raise ImportError("--engine ray needs Ray: pip install 'ray>=2.40,<3' (it is a safe_cce dependency).") from None
    started = not ray.is_initialized()
    if started:
        if address:
            ray.init(address=address, log_to_driver=False, logging_level=logging.WARNING)
        else:
            # the workers import this very checkout (not another install) with one BLAS thread each
            code = str(Path(M.__file__).resolve().parents[2])
            path = os.pathsep.join(p for p in (code, os.environ.get("PYTHONPATH")) if p)
            ray.init(num_cpus=num_cpus or os.cpu_count(), include_dashboard=False, log_to_driver=False,
                     logging_level=logging.WARNING, runtime_env={"env_vars": {"PYTHONPATH": path, "OMP_NUM_THREADS": "1"}})
    try:
        task = ray.remote(num_cpus=1)(run_trial)
        refs = {task.remote(t, str(root)): i for i, t in enumerate(trials)}
        records: list[dict | None] = [None] * len(trials)
        pending = list(refs)
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            i = refs[done[0]]
            try:
                records[i] = ray.get(done[0])
            except Exception as err:  # noqa: BLE001 - a worker that died (OOM, node lost)
                records[i] = {"key": trials[i].key, **trials[i].labels(), "status": "failed",
                              "error": _one_line(err)[:300], "resumed_from": 0}
            if on_trial is not None:
                on_trial(records[i])
        return records  # type: ignore[return-value]
    finally:
        if started:
            ray.shutdown()


def run_sweep(spec: SweepSpec, out: str | Path, *, engine: str = "local", num_cpus: int | None = None,
              address: str | None = None, on_trial: Callable[[dict], None] | None = None) -> dict:
    """Run every trial of ``spec`` into ``out/trials/`` and write the results over seeds into ``out``.

    Args:
        spec: the grid.
        out: the sweep folder (on a cluster: shared storage, the same path on every node).
        engine: ``"local"`` (this process) or ``"ray"``.
        num_cpus: CPUs of the local Ray instance (default: all); ignored with ``address``.
        address: a running Ray cluster to join (e.g. ``"auto"``).
        on_trial: called with each trial's record as it ends (progress bars).

    Returns:
        ``{"records": [...], "results": [...], "files": {...}}``, records in trial order.

    Examples:
        >>> spec = SweepSpec(["random_mdp"], ["cce-exact"], seeds=[0, 1],
        ...                  config={"iterations": 2, "samples": 12, "env.num_states": 6})
        >>> import tempfile; out = run_sweep(spec, tempfile.mkdtemp())
        >>> [r["status"] for r in out["records"]], out["results"][0]["seeds"]
        (['done', 'done'], 2)
    """
    from safe_cce.sweep.results import write_results

    if engine not in ENGINES:
        raise ValueError(f"engine must be one of {ENGINES}, got {engine!r}.")
    trials = expand(spec)
    check_trial_settings(trials)  # a bad value fails here, before any trial runs or anything is written
    out = Path(out)
    (out / "trials").mkdir(parents=True, exist_ok=True)
    _write(out / "sweep.json", {"spec": spec.to_dict(), "trials": [t.key for t in trials]})
    root = out / "trials"
    start = time.perf_counter()
    if engine == "local":
        records = _run_local(trials, root, on_trial)
    else:
        records = _run_ray(trials, root, on_trial, num_cpus=num_cpus, address=address)
    seconds = time.perf_counter() - start
    earlier = finished_elsewhere(root, {t.key for t in trials})
    results, files = write_results([*records, *earlier], out)
    return {"records": records, "earlier": earlier, "results": results, "files": files, "seconds": seconds,
            "engine": engine}


def check_trial_settings(trials: Sequence[Trial]) -> None:
    """Refuse a setting out of its range (:data:`safe_cce.pipelines.checks.RANGES`) in any trial, naming it.

    Raises:
        ValueError: ``sweep setting samples=0: must be an integer >= 2, got 0; ...``.
    """
    from safe_cce.pipelines.checks import RANGES

    for trial in trials:
        env = trial.config.get("env_kwargs") or {}
        for key, value, shown in [*((k, v, k) for k, v in trial.config.items()), ("gamma", env.get("gamma"), "env.gamma")]:
            rule = RANGES.get(key)
            msg = None if rule is None or value is None else rule(value)
            if msg:
                raise ValueError(f"sweep setting {shown}={json.dumps(value)} {msg}; fix it in --set, --grid or the spec "
                                 "(no trial was run).")


def finished_elsewhere(root: Path, keys: set[str]) -> list[dict]:
    """The records of finished trials in ``root`` that are not among ``keys`` (e.g. of an earlier, larger grid).

    The results tables are over every finished trial in the sweep folder, so a re-run with a
    smaller grid adds to them instead of dropping the others.
    """
    out = []
    for path in sorted(Path(root).rglob(RECORD)):
        record = _read(path)
        if (record is not None and record.get("status") == "done" and record.get("key") not in keys
                and (path.parent / SUMMARY).is_file()):
            out.append({**record, "status": "skipped"})
    return out
