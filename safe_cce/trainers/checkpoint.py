"""Atomic, verified checkpoints: a crash or Ctrl-C never leaves a half-written file in use."""
from __future__ import annotations

import hashlib
import io
import os
from pathlib import Path
from typing import Any

import torch

__all__ = ["save_checkpoint", "load_checkpoint", "write_atomic", "CheckpointError"]


class CheckpointError(RuntimeError):
    """A checkpoint file is missing its checksum, truncated or corrupt."""


def _sidecar(path: Path) -> Path:
    return path.with_name(path.name + ".sha256")


def write_atomic(path: str | Path, data: bytes | str) -> Path:
    """Write ``data`` to a temporary file beside ``path`` and rename it over ``path``: a process killed while
    writing leaves the previous file whole, never a truncated one."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    if isinstance(data, str):
        tmp.write_text(data)
    else:
        tmp.write_bytes(data)
    os.replace(tmp, path)
    return path


def save_checkpoint(state: Any, path: str | Path) -> Path:
    """Write ``state`` with ``torch.save`` to a temporary file, then rename it into place.

    A SHA-256 of the bytes is written beside it (``<path>.sha256``) so :func:`load_checkpoint`
    can tell a complete file from a damaged one.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    buf = io.BytesIO()
    torch.save(state, buf)
    data = buf.getvalue()
    # data first: a crash between the two leaves a checksum mismatch, never a silent mix
    write_atomic(path, data)
    write_atomic(_sidecar(path), hashlib.sha256(data).hexdigest())
    return path


def load_checkpoint(path: str | Path) -> Any:
    """Load a checkpoint written by :func:`save_checkpoint`, verifying its checksum.

    Raises:
        FileNotFoundError: no checkpoint at ``path``.
        CheckpointError: the checksum is missing or does not match (truncated or corrupt
            file), or the bytes do not unpickle.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no checkpoint at {path}.")
    data = path.read_bytes()
    side = _sidecar(path)
    if not side.is_file():
        raise CheckpointError(f"{path} has no checksum file {side.name}; it was not written by safe_cce or is incomplete.")
    if hashlib.sha256(data).hexdigest() != side.read_text().strip():
        raise CheckpointError(
            f"{path} does not match its checksum: the file is truncated or corrupt. "
            "Delete it to start afresh, or restore it from a copy."
        )
    try:
        return torch.load(io.BytesIO(data), weights_only=False)
    except Exception as err:  # noqa: BLE001 - any unpickling failure means the same thing here
        raise CheckpointError(f"{path} cannot be read: {err}") from err
