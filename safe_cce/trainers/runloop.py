"""The checkpointed training loop, its resume check and the metrics CSV shared by the pipelines.

A run's ``checkpoint.pt`` holds ``{"format_version", "algorithm", "config", "trainer", "rows",
"elapsed"}``. :func:`open_run` is the one resume check: it refuses to overwrite a run without
``resume``, a checkpoint of another algorithm or of a newer format, a config that differs
(naming each setting as ``checkpoint -> now``) and a budget below the iterations already run;
:func:`check_resume_data` refuses to resume on other data than the checkpoint records (its
``"dataset"`` entry: content hash and source); :func:`restore_trainer` refuses a trainer state
with missing or unexpected fields. :func:`run_lock` holds a run folder for one run at a time.
"""
from __future__ import annotations

import contextlib
import csv
import io
import json
import os
import socket
import time
import warnings
from pathlib import Path
from typing import Callable, Iterable, Iterator, Sequence

from safe_cce.trainers.checkpoint import CheckpointError, load_checkpoint, save_checkpoint, write_atomic

__all__ = ["run_checkpointed", "write_rows_csv", "read_rows_csv", "open_run", "restore_trainer", "describe_config_diff",
           "check_resume_data", "run_lock", "RunLockedError", "LOCK_FILE", "CHECKPOINT_FORMAT", "RUN_OUTPUTS",
           "RESUME_HINT"]

# 1: adds "format_version" and "algorithm"; files without them (format 0) are read as before
CHECKPOINT_FORMAT = 1
_MISSING = object()
LOCK_FILE = "run.lock"


class RunLockedError(RuntimeError):
    """Another run holds the run folder (its lock file names the process)."""


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # alive, but another user's
        return True
    return True


def _refuse_a_file(out: Path) -> None:
    if out.exists() and not out.is_dir():
        raise FileExistsError(f"{out} is a file, not a run folder: choose another --out (a folder, new or a run's).")


@contextlib.contextmanager
def run_lock(out: str | Path) -> Iterator[Path]:
    """Hold ``out`` for one run: ``out/run.lock`` is created atomically (``O_EXCL``) with this pid and host.

    A second run into the same folder is refused (:class:`RunLockedError`, naming the lock and
    its owner); a lock left by a process of this host that no longer runs is stale and taken
    over (with a warning). The lock is removed however the block ends; a folder this call
    created is removed again when the block fails and leaves it empty (nothing half-written).

    Examples:
        >>> import tempfile
        >>> d = tempfile.mkdtemp()
        >>> with run_lock(d) as lock:
        ...     lock.name
        'run.lock'
    """
    out = Path(out)
    _refuse_a_file(out)
    created = not out.exists()
    out.mkdir(parents=True, exist_ok=True)
    lock = out / LOCK_FILE
    me = {"pid": os.getpid(), "host": socket.gethostname(), "since": time.strftime("%Y-%m-%d %H:%M:%S")}
    for _ in range(2):
        try:
            fd = os.open(lock, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
        except FileExistsError:
            try:
                owner = json.loads(lock.read_text() or "{}")
            except (OSError, ValueError):
                owner = {}
            pid, host = owner.get("pid"), owner.get("host")
            if isinstance(pid, int) and host == me["host"] and not _pid_alive(pid):
                warnings.warn(f"removed the stale lock {lock} (pid {pid} on {host} is no longer running).", stacklevel=3)
                lock.unlink(missing_ok=True)
                continue
            who = f"pid {pid} on {host}, since {owner.get('since', '?')}" if pid else "an unreadable lock"
            raise RunLockedError(
                f"{out} is in use by another run (lock {lock}: {who}); wait for it to finish or choose another --out. "
                f"If no run is using it (e.g. that process died on another machine), delete {lock}.") from None
        with os.fdopen(fd, "w") as f:
            json.dump(me, f)
        break
    else:  # pragma: no cover - a race with another process taking the stale lock first
        raise RunLockedError(f"{out} is in use by another run (lock {lock}); choose another --out.")
    ok = False
    try:
        yield lock
        ok = True
    finally:
        lock.unlink(missing_ok=True)
        if created and not ok:
            with contextlib.suppress(OSError):
                out.rmdir()  # only when empty


def describe_config_diff(saved: dict, now: dict, prefix: str = "") -> str:
    """The settings where two configs differ, as ``name: checkpoint X -> now Y`` (sorted by name).

    Nested settings (dicts on both sides) are compared entry by entry (``env_kwargs.horizon``);
    a long value is cut to its head and its length.

    Examples:
        >>> describe_config_diff({"samples": 12, "old": 1}, {"samples": 16, "new": 2})
        'new: checkpoint (absent) -> now 2; old: checkpoint 1 -> now (absent); samples: checkpoint 12 -> now 16'
        >>> describe_config_diff({"env_kwargs": {"horizon": 20, "seed": 0}}, {"env_kwargs": {"horizon": 7, "seed": 0}})
        'env_kwargs.horizon: checkpoint 20 -> now 7'
    """
    show = lambda v: "(absent)" if v is _MISSING else _short(v)  # noqa: E731
    parts = []
    for k in sorted(set(saved) | set(now), key=str):
        a, b = saved.get(k, _MISSING), now.get(k, _MISSING)
        if a == b:
            continue
        if isinstance(a, dict) and isinstance(b, dict):
            parts.append(describe_config_diff(a, b, f"{prefix}{k}."))
        else:
            parts.append(f"{prefix}{k}: checkpoint {show(a)} -> now {show(b)}")
    return "; ".join(parts)


def _short(value, limit: int = 60) -> str:
    """``repr(value)``, a long one cut to its head and its length (a 64-entry theta0, a digest)."""
    text = repr(value)
    if len(text) <= limit:
        return text
    size = f", {len(value)} entries" if isinstance(value, (list, tuple, dict)) else ""
    return f"{text[:limit - 20]}... ({len(text)} characters{size})"


# how the library tells a caller to reuse a run's folder (the command lines put their flags in its place)
RESUME_HINT = "pass resume=True (--resume) or choose another --out."
# what a finished or running run leaves in its folder: a fresh run must not write over them
RUN_OUTPUTS = ("checkpoint.pt", "summary.json", "final_policy.pt", "metrics.csv")


def _algorithm_of(state: dict) -> str | None:
    """The algorithm of a checkpoint; format-0 files are told apart by their trainer state."""
    if state.get("algorithm"):
        return state["algorithm"]
    trainer = state.get("trainer") or {}
    return "cce" if "distribution" in trainer else "cac" if "theta" in trainer else None


def open_run(
    out: str | Path,
    config: dict,
    *,
    algorithm: str,
    resume: bool,
    defaults: dict | None = None,
    may_differ: Iterable[str] = ("iterations",),
) -> dict | None:
    """The checkpoint of the run in ``out`` to resume from, or None to start afresh.

    Args:
        out: the run folder (its ``checkpoint.pt``).
        config: this run's config (JSON-like).
        algorithm: this run's algorithm name (``"cce"``, ``"cac"``); a checkpoint of another is refused.
        resume: continue a run in ``out``; without it a checkpoint there is refused.
        defaults: values of settings added after a checkpoint was written (they fill its config).
        may_differ: settings a resumed run may change (e.g. ``iterations``, which may grow).

    Returns:
        the checkpoint dict, or None when ``out`` holds no checkpoint.

    Raises:
        FileExistsError: ``out`` holds a run (a checkpoint, or a run's outputs: :data:`RUN_OUTPUTS`)
            and ``resume`` is False (the message says whether it is this run, to resume, or
            another, naming the settings that differ); or ``out`` is a file.
        ValueError: the checkpoint is of another algorithm, a newer format, or another config.
        CheckpointError: the checkpoint is truncated or corrupt.
    """
    out_dir = Path(out)
    _refuse_a_file(out_dir)
    path = out_dir / "checkpoint.pt"
    if not path.is_file():
        outputs = [name for name in RUN_OUTPUTS if (out_dir / name).exists()]
        if outputs:
            raise FileExistsError(f"{out} already holds {', '.join(outputs)} but no checkpoint.pt to resume from: "
                                  "choose another --out, or move those files away to reuse the folder.")
        return None
    if not resume:
        try:
            saved = load_checkpoint(path).get("config")
        except Exception:  # noqa: BLE001 - an unreadable checkpoint is still a run not to overwrite
            saved = None
        if isinstance(saved, dict):
            diff = describe_config_diff({**(defaults or {}), **saved,
                                         **{k: config[k] for k in may_differ if k in config}}, config)
            if diff:
                raise FileExistsError(f"{out} already holds a different run ({diff}): choose another --out, or "
                                      "delete that folder to replace its run.")
        raise FileExistsError(f"{out} already holds a run; {RESUME_HINT}")
    state = load_checkpoint(path)
    if not isinstance(state, dict) or not {"config", "trainer", "rows"} <= set(state):
        raise CheckpointError(f"{path} is not a safe_cce training checkpoint (it lacks config, trainer or rows).")
    version = int(state.get("format_version", 0))
    if version > CHECKPOINT_FORMAT:
        raise ValueError(f"{path} was written by a newer safe_cce (checkpoint format {version}, this one reads up to "
                         f"{CHECKPOINT_FORMAT}); upgrade safe_cce or choose another --out.")
    theirs = _algorithm_of(state)
    if theirs is not None and theirs != algorithm:
        raise ValueError(f"{out} holds a {theirs} run, not a {algorithm} one: resume it with `safe-cce train {theirs}`, "
                         "or choose another --out.")
    done = len(state["rows"])
    if isinstance(config.get("iterations"), int) and config["iterations"] < done:
        raise ValueError(f"--resume with iterations {config['iterations']}, but the run in {out} has already finished "
                         f"{done}: a run cannot be shortened. Pass --iterations {done} or more to continue or extend it "
                         f"(e.g. --iterations {2 * done}), or choose another --out for a shorter run.")
    keep = set(may_differ)
    saved = {**(defaults or {}), **state["config"], **{k: config[k] for k in keep if k in config}}
    now = {**config}
    if saved != now:
        raise ValueError(f"--resume with a different configuration than the checkpoint: {describe_config_diff(saved, now)}"
                         "; rerun with the checkpoint's settings, or choose another --out for the new ones.")
    return state


def check_resume_data(state: dict, record: dict | None, out: str | Path) -> None:
    """Refuse to resume on other data than the checkpoint's run trained on.

    Args:
        state: the checkpoint (its ``"dataset"`` entry ``{"digest", "source"}``, absent in files
            written before checkpoints recorded it: those resume with a warning).
        record: this run's data, ``{"digest", "source"}`` (None: a run without data).
        out: the run folder, for the message.

    Raises:
        ValueError: naming both content hashes and sources, and the fix.
    """
    saved = state.get("dataset")
    if record is None or (saved is None and "dataset" in state):
        return
    if saved is None:
        warnings.warn(f"the checkpoint in {out} does not record its dataset (written by an older safe_cce): resuming on "
                      f"{record['source']} without checking that it is the data the run started on.", stacklevel=2)
        return
    if saved.get("digest") != record.get("digest"):
        raise ValueError(
            f"--resume on other data: the run in {out} trained on {saved.get('source')} (content hash "
            f"{str(saved.get('digest'))[:16]}), but {record['source']} now holds data with hash "
            f"{str(record.get('digest'))[:16]}. Resume with the run's own data (restore it, or pass it with --dataset), "
            "or train on the new data in another --out.")


def restore_trainer(trainer, state: dict, path: str | Path = "the checkpoint") -> None:
    """Load ``state["trainer"]`` into ``trainer`` after checking it has exactly the trainer's fields.

    Raises:
        CheckpointError: naming the missing and unexpected fields.
    """
    saved, expected = set(state["trainer"]), set(trainer.state_dict())
    optional = {"best_feasible"}  # CEM's record of the best feasible sample, absent in early files
    missing, extra = sorted(expected - saved - optional), sorted(saved - expected)
    if missing or extra:
        raise CheckpointError(f"{path}: the trainer state does not fit this {type(trainer).__name__} (missing "
                              f"{missing or 'nothing'}, unexpected {extra or 'nothing'}); it was written by another "
                              "safe_cce version or modified. Choose another --out to start afresh.")
    trainer.load_state_dict(state["trainer"])


def write_rows_csv(rows: list[dict], path: str | Path) -> None:
    """Write rows (dicts) as CSV; the header is the union of their keys in first-seen order.

    Written to a temporary file beside ``path`` and renamed over it: a run killed while the file is
    rewritten (SIGKILL after every iteration's rewrite) keeps the previous rows, never an empty file.
    """
    if not rows:
        return
    keys: list[str] = []
    for r in rows:
        keys += [k for k in r if k not in keys]
    text = io.StringIO(newline="")
    writer = csv.DictWriter(text, fieldnames=keys, restval="")
    writer.writeheader()
    writer.writerows(rows)
    write_atomic(path, text.getvalue())


def read_rows_csv(path: str | Path) -> list[dict]:
    """The rows of a metrics CSV written by :func:`write_rows_csv`, numbers as floats (empty cells dropped)."""
    with open(path, newline="") as f:
        return [{k: float(v) for k, v in r.items() if v != ""} for r in csv.DictReader(f)]


def run_checkpointed(
    trainer,
    total: int,
    checkpoint: str | Path,
    *,
    config: dict,
    make_row: Callable[[object], dict],
    rows: list[dict],
    elapsed: float,
    metrics_csv: str | Path,
    progress: bool = False,
    desc: str | None = None,
    postfix: tuple[str, str] | None = None,
    on_iteration: Callable[[dict], None] | None = None,
    algorithm: str | None = None,
    extra: dict | None = None,
    row_hooks: Sequence[Callable[[object, object], dict | None]] = (),
) -> float:
    """Step ``trainer`` until ``trainer.iteration == total``, checkpointing after every step.

    Each step's metrics become a row (``make_row``, timed with the step; then each of
    ``row_hooks`` adds its columns, untimed; ``wall_seconds`` is appended); the checkpoint holds ``config``, ``trainer.state_dict()``, the rows and the
    elapsed time, so a stopped run resumes from its last finished step. The rows are written
    to ``metrics_csv`` after every step and however the loop ends (Ctrl-C included).

    Args:
        trainer: anything with ``iteration``, ``step()`` and ``state_dict()``.
        total: the iteration count to reach.
        checkpoint: checkpoint file.
        config: JSON-like config stored with the checkpoint.
        make_row: metrics -> dict of numbers.
        rows: rows so far (extended in place).
        elapsed: seconds spent so far.
        metrics_csv: CSV file of the rows.
        progress: show a tqdm bar (``desc``; ``postfix`` names the V and G row keys shown).
        on_iteration: called with each new row, after its checkpoint is written.
        row_hooks: ``hook(trainer, metrics) -> dict | None`` each, called after each step (like
            torchrl's trainer hooks): the columns it returns join the row before it is
            checkpointed (e.g. an exact or Monte Carlo check of the current policy; evaluation
            time is not training time, so it is left out of ``wall_seconds``).
        algorithm: the trainer's name, stored so a resume with another trainer is refused.
        extra: further JSON-like entries of the checkpoint (e.g. ``"dataset"``: the data's hash).

    Returns:
        the elapsed training seconds.
    """
    from tqdm.auto import tqdm

    bar = tqdm(total=total, initial=trainer.iteration, disable=not progress, desc=desc)
    try:
        while trainer.iteration < total:
            start = time.perf_counter()
            metrics = trainer.step()
            row = make_row(metrics)
            elapsed += time.perf_counter() - start
            for hook in row_hooks:
                row.update(hook(trainer, metrics) or {})
            row["wall_seconds"] = elapsed
            rows.append(row)
            save_checkpoint({"format_version": CHECKPOINT_FORMAT, "algorithm": algorithm, "config": config,
                             "trainer": trainer.state_dict(), "rows": rows, "elapsed": elapsed, **(extra or {})}, checkpoint)
            write_rows_csv(rows, metrics_csv)  # a killed run (SIGKILL skips the finally) keeps its rows too
            bar.update(1)
            if postfix is not None:
                bar.set_postfix(V=f"{row[postfix[0]]:.3f}", G=f"{row[postfix[1]]:.3f}")
            if on_iteration is not None:
                on_iteration(row)
    finally:
        bar.close()
        write_rows_csv(rows, metrics_csv)
    return elapsed
