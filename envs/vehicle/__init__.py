"""The straight-path vehicle benchmark (Fig. 9) as a TorchRL env, ``StraightPathNavigation``.

:mod:`~safe_cce_envs.vehicle.env` is the env, :mod:`~safe_cce_envs.vehicle.task` the task apart from it (constants,
action grids, reward and cost, setting checks, specs, the batched torch-op step),
:mod:`~safe_cce_envs.vehicle.dynamics` the car's equations, and :mod:`~safe_cce_envs.vehicle.kernel` the same step
traced into one C loop over the cars (built once per machine into a cache folder).
"""
from __future__ import annotations

from safe_cce.utils.lazy import lazy_exports

# {module: [names]}: each imported when one of its names is first used
__getattr__, __dir__, __all__ = lazy_exports(__name__, {
    "safe_cce_envs.vehicle.env": ["StraightPathNavigation", "VehicleParams", "vehicle_derivatives", "vehicle_step",
                         "paper_steering_values", "symmetric_steering_values", "INITIAL_LOW", "INITIAL_HIGH",
                         "OBSERVATION_LOW", "OBSERVATION_HIGH"],
})
