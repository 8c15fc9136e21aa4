"""Small helpers every layer may use; they import nothing else of safe_cce.

:mod:`~safe_cce.utils.seeding` (``make_generator``), :mod:`~safe_cce.utils.schedules` (CEM's
``rho_j`` / ``n_j`` and the step sizes ``PowerSchedule``), :mod:`~safe_cce.utils.threads` (the
``--threads`` policy), :mod:`~safe_cce.utils.flags` (command-line flags generated from config
dataclasses), :mod:`~safe_cce.utils.formatting` (numbers as text), :mod:`~safe_cce.utils.plotting`
(PNG figures, imported on use: it loads matplotlib), :mod:`~safe_cce.utils.linalg` (the CPU
LAPACK guard) and :mod:`~safe_cce.utils.attributes` (an env's optional attribute, also from a closed
batched env).
"""
from __future__ import annotations

from safe_cce.utils.lazy import lazy_exports

# {module: [names]}: each imported when one of its names is first used
__getattr__, __dir__, __all__ = lazy_exports(__name__, {
    "safe_cce.utils.seeding": ["make_generator"],
    "safe_cce.utils.formatting": ["fmt"],
})
