"""``envs.seeding.make_generator`` lives in :mod:`safe_cce.seeding` (re-exported here)."""
from safe_cce.seeding import make_generator

__all__ = ["make_generator"]
