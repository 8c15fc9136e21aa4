"""safe_cce: TorchRL-native components for offline safe RL with the off-policy constrained
cross-entropy method (Off-Pol-CCE)."""
from __future__ import annotations

__version__ = "0.1.0"
