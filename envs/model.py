"""``envs.model.CMDPModel``: the finite CMDP model lives in :mod:`safe_cce.model` (re-exported here)."""
from safe_cce.model import CMDPModel

__all__ = ["CMDPModel"]
