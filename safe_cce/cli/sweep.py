"""``safe-cce sweep``: a grid of pipeline runs over seeds, here or on Ray (safe_cce.sweep)."""
from __future__ import annotations


def add_parser(sub) -> None:
    from safe_cce.sweep.cli import add_subparser

    add_subparser(sub).set_defaults(handler=run)


def run(args) -> dict:
    from safe_cce.sweep.cli import run_args

    return run_args(args)
