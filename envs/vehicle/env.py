"""Straight-path navigation (paper section 4.1.4): a 1:10 RC car on a slippery road.

The car is the dynamic bicycle model with brush (Fiala) tyres of E. Ahn, *Towards Safe
Reinforcement Learning in the Real World* (CMU-RI-TR-19-56, 2019), which the paper adapts.
:func:`vehicle_derivatives` and :func:`vehicle_step` (in :mod:`safe_cce_envs.vehicle.dynamics`, re-exported
here) are pure batched functions of the state ``(x, y, psi, v_x, v_y, r)``;
:class:`StraightPathNavigation` wraps them as a TorchRL env with a constraint cost. The task's
constants, action grids, reward/cost, setting checks and specs are in :mod:`safe_cce_envs.vehicle.task`
(its public names re-exported here).
"""
from __future__ import annotations

import dataclasses
import functools
import math
from typing import Any, Mapping, Sequence

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.envs import EnvBase

from safe_cce.utils.seeding import make_generator
from safe_cce_envs.vehicle.dynamics import (VehicleParams, compile_or_eager, constants, control_step, vehicle_derivatives,
                                   vehicle_step)
from safe_cce_envs.vehicle.kernel import constant_values, load_kernel
# the task's constants, grids, reward/cost and setting checks (public names re-exported here)
from safe_cce_envs.vehicle.task import STATE_NAMES  # noqa: F401  (re-exported)
from safe_cce_envs.vehicle.task import (INITIAL_HIGH, INITIAL_LOW, OBSERVATION_HIGH, OBSERVATION_LOW, batched_env_step,
                               check_settings,
                               make_specs, paper_steering_values, reward_and_cost, state_vector,
                               symmetric_steering_values)

__all__ = [
    "StraightPathNavigation",
    "VehicleParams",
    "vehicle_derivatives",
    "vehicle_step",
    "paper_steering_values",
    "symmetric_steering_values",
    "INITIAL_LOW",
    "INITIAL_HIGH",
    "OBSERVATION_LOW",
    "OBSERVATION_HIGH",
]


def _sign(z: float) -> float:
    return float((z > 0) - (z < 0))


class StraightPathNavigation(EnvBase):
    """Drive a car along the line ``y = 0`` at speed ``v_f``, without steering outward.

    The env is stateless like torchrl's ``PendulumEnv``: the car state and the step counter
    travel in the tensordict and ``_step`` integrates all ``B`` cars at once with
    :func:`vehicle_step`; the only mutable member is the private ``torch.Generator`` of the
    initial-state draw. Action ``i`` means wheel speed ``speed_values[i // S]`` and steering
    ``steering_values[i % S]`` (``S`` steering values; :meth:`action_values` decodes).

    Reward and cost are the paper's ``R(s, a)`` and ``c_1(s, a)`` at the state ``s`` the action
    is taken in (the ``(x, y, psi, ...)`` of ``"observation"``, not of ``("next", ...)``)::

        reward = -|y| - lambda_1 (v - v_f)^2,       v = sqrt(v_x^2 + v_y^2) by default
        cost   = max(0, d (sgn y + sgn psi))          d = steering angle applied [rad]

    so the cost is positive exactly when the wheel is turned further away from the line.

    Choices where the paper is silent or unusable (documented deviations):

    - Speed grid ``1, 2, ..., 10`` m/s (step 1 up to 10): 0 would lock the rear wheel, which
      never helps to track ``v_f = 1``; pass ``speed_values`` to change it.
    - Steering: the paper's ``-5pi/6 .. pi`` (``steering_grid="paper"``) is not a car's steering
      (+-150 deg, asymmetric); the default ``"symmetric"`` grid has 13 values
      ``k * max_steer / 6, k = -6..6`` with ``max_steer = 0.4`` rad, which contains 0 and is
      mirror-symmetric. ``steering_values`` overrides both.
    - The rear wheel speed follows the command instantly (an ideal speed controller).
    - ``psi`` is wrapped to ``[-pi, pi)`` after every step so that ``sgn psi`` means "heading
      away from the line" even after a spin.

    Data contract (``*B`` = ``batch_size``):

    - ``"observation"``: float32 ``[*B, 6]`` ``(x, y, psi, v_x, v_y, r)`` in m, rad, m/s, rad/s
      (velocities in the body frame), ``Unbounded``; ``env.observation_bounds`` gives
      feature-scaling ranges.
    - ``"time_step"``: int64 ``[*B, 1]``, steps since the last reset.
    - ``"action"``: int64 ``[*B]``, ``Categorical(n=num_actions)``.
    - ``("next", "reward")``: float32 ``[*B, 1]``; ``("next", "cost")``: float32 ``[*B, 1]``
      (both in the reward spec; ``env.reward_key`` is ambiguous: pass keys explicitly).
    - ``"done"``, ``"terminated"``, ``"truncated"``: bool ``[*B, 1]``; ``truncated`` at
      ``horizon``; ``terminated`` when ``|y| > road_half_width`` (off by default).
    - ``"_state"`` / ``"_time_step"``: the env's own copy of the car state and clock, which
      ``_step`` reads, so transforms may drop or cast ``observation`` and ``time_step``.

    Args:
        params: a :class:`VehicleParams` or a mapping of its fields. Defaults to Ahn's car on a
            road of friction 0.5.

    Keyword Args:
        friction: shortcut that overrides ``params.friction``.
        speed_values: wheel-speed grid [m/s]. Defaults to ``1..10``.
        steering_grid: ``"symmetric"`` (default) or ``"paper"``; ignored if ``steering_values``.
        steering_values: explicit steering grid [rad].
        max_steer: half-range of the symmetric grid [rad]. Defaults to 0.4.
        target_speed: ``v_f`` [m/s]. Defaults to 1.
        speed_weight: ``lambda_1``. Defaults to 0.25.
        reward_speed: ``"speed"`` (``|v|``, default) or ``"v_x"`` for ``v`` in the reward.
        thresholds: ``alpha`` ``[1]``. Defaults to ``[1.0]`` (the paper).
        gamma: discount. Defaults to 0.9 (the paper).
        horizon: steps before ``truncated``. Defaults to 400 (the paper's evaluation length).
        road_half_width: terminate when ``|y|`` exceeds it; None (default) never terminates.
        initial_state: a fixed start ``[6]`` for every reset (the paper's Fig. 9 puts ``beta``
            on one state); None (default) draws uniformly from ``[initial_low, initial_high]``.
        initial_low, initial_high: the box of the random start. Defaults to
            :data:`INITIAL_LOW` / :data:`INITIAL_HIGH`.
        batch_size: number of cars, ``()`` or ``(B,)`` (any shape works).
        device: where tensors and the generator live. Defaults to the CPU.
        seed: seed of the private generator; None draws OS entropy (global RNG untouched).
        compile_dynamics: run the step of a batch (more than one car) through ``torch.compile``
            (fused C++ loops; the first step per batch shape compiles, which takes minutes on a
            small CPU; falls back to eager, with a warning, where compiling fails). Not part of
            ``config``: it changes speed, not numbers (beyond float32 rounding). Not TorchRL's
            own ``compile=`` constructor option, which compiles ``step_and_maybe_reset``.
        fast_step: step RK4 cars on the CPU in the C kernel of :mod:`safe_cce_envs.vehicle.kernel` (built
            once per machine with the system C compiler in about a second; without one, a warning
            and the torch / Python-float step). False: always the torch / Python-float step. Not part
            of ``config``: same numbers (float32 rounding of one ulp here and there), 20-50x faster.

    Speed: with ``fast_step`` (default) an RK4 step on the CPU is one call of a C loop generated
    from the equations of :mod:`safe_cce_envs.vehicle.dynamics` (float64 for a single car, as the
    Python-float path; float32 for a batch, rounding as the torch ops), which also computes
    reward, cost and flags; ``_step`` then only allocates the outputs, and the env skips TorchRL's
    per-step completion of missing done keys (it writes all of them). Otherwise a single car
    (``batch_size`` of one element) steps in Python float64 arithmetic and a batch in one
    elementwise torch op per term. Either way the action index is checked in the lookup itself.

    Attributes:
        params, speed_values, steering_values (float32 tensors), num_actions, num_constraints
        (1), thresholds, gamma, horizon, observation_bounds, and config (a JSON-serialisable
        dict that rebuilds the env through ``envs.make``).

    Examples:
        >>> env = StraightPathNavigation(batch_size=(4,), seed=0)
        >>> td = env.rollout(3)
        >>> td["next", "cost"].shape, env.num_actions
        (torch.Size([4, 3, 1]), 130)
        >>> env.action_values(torch.tensor(6))  # slowest speed, straight ahead
        (tensor(1.), tensor(0.))
    """

    _supports_set_state = True

    def __init__(
        self,
        params: VehicleParams | Mapping[str, Any] | None = None,
        *,
        friction: float | None = None,
        speed_values: Sequence[float] | torch.Tensor | None = None,
        steering_grid: str = "symmetric",
        steering_values: Sequence[float] | torch.Tensor | None = None,
        max_steer: float = 0.4,
        target_speed: float = 1.0,
        speed_weight: float = 0.25,
        reward_speed: str = "speed",
        thresholds: Sequence[float] | torch.Tensor | float = 1.0,
        gamma: float = 0.9,
        horizon: int = 400,
        road_half_width: float | None = None,
        initial_state: Sequence[float] | torch.Tensor | None = None,
        initial_low: Sequence[float] = INITIAL_LOW,
        initial_high: Sequence[float] = INITIAL_HIGH,
        batch_size: Sequence[int] | torch.Size = (),
        device: torch.device | str | None = None,
        seed: int | None = None,
        compile_dynamics: bool = False,
        fast_step: bool = True,
    ) -> None:
        params, speeds, steers = check_settings(
            params, friction=friction, horizon=horizon, gamma=gamma, reward_speed=reward_speed,
            road_half_width=road_half_width, speed_values=speed_values, steering_grid=steering_grid,
            steering_values=steering_values, max_steer=max_steer)
        batch_size = torch.Size(batch_size)
        super().__init__(device=device, batch_size=batch_size)
        self.params = params
        self.horizon = horizon
        self._gamma = float(gamma)
        self.target_speed = float(target_speed)
        self.speed_weight = float(speed_weight)
        self.reward_speed = reward_speed
        self.road_half_width = None if road_half_width is None else float(road_half_width)
        self.speed_values = torch.tensor(speeds, dtype=torch.float32, device=self.device)
        self.steering_values = torch.tensor(steers, dtype=torch.float32, device=self.device)
        t = torch.as_tensor(thresholds, dtype=torch.float32).reshape(-1).to(self.device)
        if t.numel() != 1 or not torch.isfinite(t).all():
            raise ValueError(f"thresholds must be one finite value (K = 1), got {thresholds!r}.")
        self.thresholds = t
        self.initial_low = state_vector(initial_low, "initial_low", self.device)
        self.initial_high = state_vector(initial_high, "initial_high", self.device)
        if (self.initial_high < self.initial_low).any():
            raise ValueError("initial_high must be >= initial_low in every dimension.")
        self.initial_state = None if initial_state is None else state_vector(initial_state, "initial_state", self.device)
        self.observation_bounds = (
            torch.tensor(OBSERVATION_LOW, dtype=torch.float32, device=self.device),
            torch.tensor(OBSERVATION_HIGH, dtype=torch.float32, device=self.device),
        )
        self.config: dict[str, Any] = {
            "name": "vehicle", "params": dataclasses.asdict(params), "speed_values": speeds,
            "steering_values": steers, "target_speed": self.target_speed,
            "speed_weight": self.speed_weight, "reward_speed": reward_speed,
            "thresholds": t.tolist(), "gamma": self._gamma, "horizon": horizon,
            "road_half_width": self.road_half_width,
            "initial_state": None if self.initial_state is None else self.initial_state.tolist(),
            "initial_low": self.initial_low.tolist(), "initial_high": self.initial_high.tolist(),
            "batch_size": list(batch_size),
        }
        self._make_specs()
        # per-action constants, looked up (and range-checked) by one index_select per step
        n, idx = self.steering_values.numel(), torch.arange(self.num_actions, device=self.device)
        steer = self.steering_values[idx % n]
        self._action_table = torch.stack([self.speed_values[idx // n], torch.cos(steer), torch.sin(steer), steer], -1)
        self._action_rows = [tuple(row) for row in self._action_table.tolist()]
        depth = len(batch_size)
        self._nest = lambda v: functools.reduce(lambda acc, _: [acc], range(depth), v)
        self._consts_of, self._consts = params, constants(params)
        self._single_car = batch_size.numel() == 1 and (self.device is None or self.device.type == "cpu")
        self._batched_step = compile_or_eager(batched_env_step) if compile_dynamics else batched_env_step
        on_cpu = self.device is None or self.device.type == "cpu"
        # torch.compile, when asked for, runs the batch; the kernel then serves only the single car
        use_kernel = fast_step and on_cpu and (self._single_car or not compile_dynamics)
        # a flag, not the ctypes library, so that the env stays picklable / deep-copyable
        self._use_kernel = use_kernel and load_kernel() is not None  # False: no compiler (warned once)
        self._kernel_consts = torch.tensor(constant_values(self._consts), dtype=torch.float64)
        self.set_seed(torch.Generator().seed() if seed is None else seed)

    # -- attributes -----------------------------------------------------------------------
    @property
    def _kernel(self):
        """The C kernel library the step calls, or None (``fast_step=False``, no compiler, not on the CPU)."""
        return load_kernel() if self._use_kernel else None

    @property
    def gamma(self) -> float:
        return self._gamma

    @property
    def num_actions(self) -> int:
        return self.speed_values.numel() * self.steering_values.numel()

    @property
    def num_constraints(self) -> int:
        return 1

    def action_values(self, index: torch.Tensor | int) -> tuple[torch.Tensor, torch.Tensor]:
        """Decode action indices into ``(wheel speed [m/s], steering [rad])``.

        Args:
            index: int64 tensor (any shape) or int, in ``[0, num_actions)``.

        Returns:
            Two float32 tensors of the shape of ``index``.
        """
        idx = self._check_action(torch.as_tensor(index, device=self.device))
        n = self.steering_values.numel()
        return self.speed_values[idx // n], self.steering_values[idx % n]

    def _make_specs(self) -> None:
        for name, spec in make_specs(self.batch_size, self.device, self.horizon, self.num_actions).items():
            setattr(self, name, spec)  # in make_specs' order: observation, state, action, reward, done

    # -- dynamics -------------------------------------------------------------------------
    def _check_action(self, a: torch.Tensor) -> torch.Tensor:
        n = self.num_actions
        if a.dtype.is_floating_point or a.dtype.is_complex or a.dtype == torch.bool:
            raise ValueError(f"action must be an integer index in [0, {n}), got dtype {a.dtype}.")
        a = a.long()
        bad = (a < 0) | (a >= n)
        if bad.any():
            raise ValueError(f"action {a[bad].flatten()[0].item()} out of range: valid actions are "
                             f"0..{n - 1} ({self.speed_values.numel()} speeds x "
                             f"{self.steering_values.numel()} steering angles).")
        return a

    def signals(self, state: torch.Tensor, steer: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Reward and cost of applying steering ``steer`` in ``state``.

        Args:
            state: ``[..., 6]``; steer: ``[...]`` [rad].

        Returns:
            ``(reward, cost)``, each ``[..., 1]``.
        """
        y, psi, vx, vy = state[..., 1], state[..., 2], state[..., 3], state[..., 4]
        reward, cost = reward_and_cost(y, psi, vx, vy, steer, self.speed_weight, self.target_speed,
                                    self.reward_speed == "speed")
        return reward.unsqueeze(-1), cost.unsqueeze(-1)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        B = self.batch_size
        a = tensordict["action"]
        if a.dtype not in (torch.int64, torch.int32):
            a = self._check_action(a)  # floats and bools fail here; narrow ints are widened
        if a.numel() != B.numel():
            raise ValueError(f"action has shape {tuple(a.shape)}; expected {tuple(B)} indices.")
        if self._consts_of is not self.params:
            self._consts_of, self._consts = self.params, constants(self.params)
            self._kernel_consts = torch.tensor(constant_values(self._consts), dtype=torch.float64)
        euler = None if self.params.integrator == "rk4" else self.params
        state, clock = tensordict.get("_state", None), tensordict.get("_time_step", None)
        if state is None:  # a hand-made input: the public keys
            state, clock = tensordict["observation"], tensordict["time_step"]
        if self._use_kernel and euler is None:
            return self._kernel_step(state, clock, a)
        if self._single_car and euler is None:
            i = a.item()
            if not 0 <= i < len(self._action_rows):
                self._check_action(a)  # raises the message that names the valid range
            return self._single_car_step(state, self._action_rows[i], clock)
        try:
            action = self._action_table.index_select(0, a.reshape(-1))
        except IndexError:
            self._check_action(a)  # raises the message that names the valid range
            raise
        half_width = self.road_half_width
        obs, t, reward, cost, terminated, truncated, done = self._batched_step(
            self._consts, state, action.reshape(*B, 4), clock, self.horizon,
            self.speed_weight, self.target_speed, self.reward_speed == "speed", half_width, euler)
        out = {"observation": obs, "time_step": t, "_state": obs, "_time_step": t, "reward": reward, "cost": cost,
               "done": done, "terminated": terminated, "truncated": truncated}
        return TensorDict(out, batch_size=B, device=self.device)

    def _kernel_step(self, state: torch.Tensor, clock: torch.Tensor, a: torch.Tensor) -> TensorDictBase:
        """:func:`~safe_cce_envs.vehicle.task.batched_env_step` (or :meth:`_single_car_step`) as one call of the C kernel."""
        B = self.batch_size
        n = B.numel()
        if state.numel() != 6 * n or clock.numel() != n:  # the kernel reads exactly these many values
            raise ValueError(f"observation {tuple(state.shape)} and time_step {tuple(clock.shape)} must be "
                             f"{(*B, 6)} and {(*B, 1)}.")
        if state.dtype is not torch.float32 or not state.is_contiguous():
            state = state.to(torch.float32).contiguous()
        if clock.dtype is not torch.int64 or not clock.is_contiguous():
            clock = clock.to(torch.int64).contiguous()
        if a.dtype is not torch.int64 or not a.is_contiguous():
            a = a.to(torch.int64).contiguous()
        # fresh outputs every step (a rollout keeps each step's), written by the kernel in place
        one, empty = (*B, 1), torch.empty
        obs, reward, cost = empty((*B, 6)), empty(one), empty(one)
        t, terminated, truncated, done = (empty(one, dtype=torch.int64), empty(one, dtype=torch.bool),
                                          empty(one, dtype=torch.bool), empty(one, dtype=torch.bool))
        fn = self._kernel.vstep_f64 if self._single_car else self._kernel.vstep_f32
        half_width = self.road_half_width
        bad = fn(n, state.data_ptr(), a.data_ptr(), clock.data_ptr(), self._action_table.data_ptr(),
                 len(self._action_rows), self._kernel_consts.data_ptr(), self._consts.substeps, self.speed_weight,
                 self.target_speed, self.reward_speed == "speed", self.horizon, half_width is not None,
                 0.0 if half_width is None else half_width, obs.data_ptr(), reward.data_ptr(), cost.data_ptr(),
                 t.data_ptr(), terminated.data_ptr(), truncated.data_ptr(), done.data_ptr())
        if bad >= 0:
            self._check_action(a)  # raises the message that names the valid range
        out = {"observation": obs, "time_step": t, "_state": obs, "_time_step": t, "reward": reward, "cost": cost,
               "done": done, "terminated": terminated, "truncated": truncated}
        return TensorDict(out, batch_size=B, device=self.device)

    def _step_proc_data(self, next_tensordict_out: TensorDictBase) -> TensorDictBase:
        # every path of _step writes reward, cost and all three done flags at their specs' shapes,
        # so TorchRL's per-step reshaping and completion of missing done keys has nothing to do
        return next_tensordict_out

    def _single_car_step(self, state: torch.Tensor, action: tuple[float, ...], time_step: torch.Tensor) -> TensorDictBase:
        """:func:`~safe_cce_envs.vehicle.task.batched_env_step` for one car, in Python floats (float64), cast back to float32."""
        B = self.batch_size
        x, y, psi, vx, vy, r = state.reshape(6).tolist()
        speed, cos_d, sin_d, steer = action
        v = math.sqrt(vx * vx + vy * vy) if self.reward_speed == "speed" else vx
        reward = -abs(y) - self.speed_weight * (v - self.target_speed) ** 2
        cost = max(0.0, steer * (_sign(y) + _sign(psi)))
        x, y, psi, vx, vy, r = control_step(self._consts, x, y, psi, vx, vy, r, speed, cos_d, sin_d)
        psi = (psi + math.pi) % (2 * math.pi) - math.pi
        t = int(time_step.item()) + 1
        truncated = t >= self.horizon
        terminated = self.road_half_width is not None and abs(y) > self.road_half_width
        nest = self._nest  # lists nested to the batch shape: tensors built in their final shape
        dev = self.device
        signals = torch.tensor(nest([reward, cost]), dtype=torch.float32, device=dev)
        flags = torch.tensor(nest([terminated, truncated, terminated or truncated]), device=dev)
        obs, clock = torch.tensor(nest([x, y, psi, vx, vy, r]), dtype=torch.float32, device=dev), torch.tensor(nest([t]), device=dev)
        out = {"observation": obs, "_state": obs, "reward": signals[..., :1], "cost": signals[..., 1:],
               "time_step": clock, "_time_step": clock,
               "terminated": flags[..., :1], "truncated": flags[..., 1:2], "done": flags[..., 2:]}
        return TensorDict(out, batch_size=B, device=self.device)

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        B, dev = self.batch_size, self.device
        time_step = torch.zeros((*B, 1), dtype=torch.int64, device=dev)
        if kwargs.get("set_state") and tensordict is not None and "observation" in tensordict.keys():
            # deterministic reset to given states (e.g. to evaluate from chosen starts)
            state = tensordict["observation"].to(torch.float32).reshape(*B, 6)
        else:
            if self.initial_state is not None:
                state = self.initial_state.expand(*B, 6).clone()
            else:
                u = torch.rand((*B, 6), generator=self.rng, device=dev)
                state = self.initial_low + (self.initial_high - self.initial_low) * u
            reset = None if tensordict is None else tensordict.get("_reset", None)
            keys = () if tensordict is None else tensordict.keys()
            own = "_state" in keys
            if reset is not None and (own or "observation" in keys):
                # partial reset: cars outside the mask keep their state and clock
                keep = ~reset.reshape(*B, 1)
                state = torch.where(keep, tensordict["_state" if own else "observation"], state)
                time_step = torch.where(keep, tensordict["_time_step" if own else "time_step"], time_step)
        flags = torch.zeros((*B, 1), dtype=torch.bool, device=dev)
        out = {"observation": state, "time_step": time_step, "_state": state, "_time_step": time_step,
               "done": flags, "terminated": flags.clone(),
               "truncated": flags.clone()}
        return TensorDict(out, batch_size=B, device=dev)

    def _set_seed(self, seed: int | None) -> None:
        self.rng = make_generator(seed, self.device)
