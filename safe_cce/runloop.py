"""The checkpointed training loop and metrics CSV shared by the pipelines and the CLI."""
from __future__ import annotations

import csv
import time
from pathlib import Path
from typing import Callable

from safe_cce.checkpoint import save_checkpoint

__all__ = ["run_checkpointed", "write_rows_csv"]


def write_rows_csv(rows: list[dict], path: str | Path) -> None:
    """Write rows (dicts) as CSV; the header is the union of their keys in first-seen order."""
    if not rows:
        return
    keys: list[str] = []
    for r in rows:
        keys += [k for k in r if k not in keys]
    with open(path, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=keys, restval="")
        writer.writeheader()
        writer.writerows(rows)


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
) -> float:
    """Step ``trainer`` until ``trainer.iteration == total``, checkpointing after every step.

    Each step's metrics become a row (``make_row``, timed with the step; ``wall_seconds`` is
    appended); the checkpoint holds ``config``, ``trainer.state_dict()``, the rows and the
    elapsed time, so a stopped run resumes from its last finished step. The rows are written
    to ``metrics_csv`` however the loop ends (Ctrl-C included).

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
        on_iteration: called with each new row.

    Returns:
        the elapsed training seconds.
    """
    from tqdm.auto import tqdm

    bar = tqdm(total=total, initial=trainer.iteration, disable=not progress, desc=desc)
    try:
        while trainer.iteration < total:
            start = time.perf_counter()
            row = make_row(trainer.step())
            elapsed += time.perf_counter() - start
            row["wall_seconds"] = elapsed
            rows.append(row)
            save_checkpoint({"config": config, "trainer": trainer.state_dict(), "rows": rows, "elapsed": elapsed},
                            checkpoint)
            bar.update(1)
            if postfix is not None:
                bar.set_postfix(V=f"{row[postfix[0]]:.3f}", G=f"{row[postfix[1]]:.3f}")
            if on_iteration is not None:
                on_iteration(row)
    finally:
        bar.close()
        write_rows_csv(rows, metrics_csv)
    return elapsed
