"""Straight-path navigation (paper section 4.1.4): a 1:10 RC car on a slippery road.

The car is the dynamic bicycle model with brush (Fiala) tyres of E. Ahn, *Towards Safe
Reinforcement Learning in the Real World* (CMU-RI-TR-19-56, 2019), which the paper adapts.
:func:`vehicle_derivatives` and :func:`vehicle_step` are pure batched functions of the state
``(x, y, psi, v_x, v_y, r)``; :class:`StraightPathNavigation` wraps them as a TorchRL env with a
constraint cost.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any, Mapping, Sequence

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from envs.seeding import make_generator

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

STATE_NAMES = ("x", "y", "psi", "v_x", "v_y", "r")
# Initial-state box of the paper notes: x = 0, y ~ U(-.25, .25), psi ~ U(-pi/3, pi/3),
# v_x ~ U(0, 1.3), v_y ~ U(-.6, .6), r ~ U(-2, 2).
INITIAL_LOW = (0.0, -0.25, -math.pi / 3, 0.0, -0.6, -2.0)
INITIAL_HIGH = (0.0, 0.25, math.pi / 3, 1.3, 0.6, 2.0)
# Feature-scaling ranges (not limits): 400 steps of 0.1 s at about v_f = 1 m/s cover x in
# [0, 40] m; a controlled car stays within 2 m of the line, turns slower than 5 rad/s and
# slips sideways slower than 2 m/s. Feature maps clamp values outside.
OBSERVATION_LOW = (-5.0, -2.0, -math.pi, -1.0, -2.0, -5.0)
OBSERVATION_HIGH = (50.0, 2.0, math.pi, 5.0, 2.0, 5.0)


@dataclass(frozen=True)
class VehicleParams:
    """Physical and numerical parameters of the car (SI units); defaults are Ahn's RC car.

    Args:
        m: mass [kg].
        l_f, l_r: distance from the centre of mass to the front / rear axle [m].
        i_z: yaw moment of inertia [kg m^2].
        f_zf, f_zr: normal load on the front / rear axle [N] (constant: no load transfer).
        c_x: longitudinal slip stiffness of the rear tyre [N].
        c_a: cornering stiffness of each axle [N/rad].
        mu_s, mu_k: friction coefficients on a dry road; ``mu_s`` sets where the tyre saturates
            (``tan a_sl = 3 mu_s F_z / C_a``), ``mu_k`` the sliding force ``mu_k F_z``
            (Hindiyeh-Gerdes form of the Fiala model). With Ahn's values ``mu_k > mu_s``, so the
            force rises monotonically up to saturation and stays there.
        friction: road scale applied to both coefficients (1 = dry). Defaults to 0.5, the
            paper's "slippery road".
        drag: linear drag rate [1/s] on ``v_x``, ``v_y`` and ``r`` (rolling resistance and
            air drag lumped; it also lets a free-rolling car come to rest).
        dt: control period [s] (paper: 0.1); the action is held over it.
        substeps: fixed integration steps per control period.
        integrator: ``"rk4"`` (classic Runge-Kutta, default) or ``"euler"`` (semi-implicit
            Euler: velocities first, then the pose with the new velocities; first order, about
            3x cheaper per control step at 12 substeps). See :func:`vehicle_step`.
        slip_speed_floor: speed [m/s] below which slip denominators are held at this value,
            so that slips stay finite and the ODE non-stiff at standstill (see
            :func:`vehicle_derivatives`).
    """

    m: float = 2.645
    l_f: float = 0.137
    l_r: float = 0.120
    i_z: float = 0.0558
    f_zf: float = 12.10
    f_zr: float = 13.82
    c_x: float = 103.94
    c_a: float = 56.4
    mu_s: float = 1.37
    mu_k: float = 1.96
    friction: float = 0.5
    drag: float = 0.1
    dt: float = 0.1
    substeps: int = 10
    integrator: str = "rk4"
    slip_speed_floor: float = 0.25

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if f.name == "integrator":
                if v not in ("rk4", "euler"):
                    raise ValueError(f"integrator must be 'rk4' or 'euler', got {v!r}.")
            elif f.name == "substeps":
                if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                    raise ValueError(f"substeps must be a positive int, got {v!r}.")
            elif f.name == "drag":
                if not (math.isfinite(v) and v >= 0):
                    raise ValueError(f"drag must be finite and >= 0, got {v!r}.")
            elif not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"{f.name} must be a finite positive number, got {v!r}.")


def _brush_ratio(gamma: torch.Tensor, mu_s: float, mu_k: float, f_z: float) -> torch.Tensor:
    """``F(gamma) / gamma`` of the Fiala brush tyre, ``gamma = |(C_x s_x, C_a s_y)|`` (>= 0).

    ``F = gamma - (2 - k) gamma^2 / (3 mu_s F_z) + (1 - 2k/3) gamma^3 / (9 mu_s^2 F_z^2)``
    with ``k = mu_k / mu_s`` below saturation ``gamma < 3 mu_s F_z``, ``mu_k F_z`` above (the two
    branches meet with equal value and zero slope). Returning the ratio, a polynomial below
    saturation, keeps ``gamma = 0`` free of 0/0.
    """
    k = mu_k / mu_s
    u = gamma * (1.0 / (3.0 * mu_s * f_z))
    adhesion = (u * (1.0 - 2.0 * k / 3.0) + (k - 2.0)) * u + 1.0
    sliding = (k / 3.0) / u.clamp_min(1.0)
    return torch.where(u < 1.0, adhesion, sliding)


def _velocity_rates(vx: torch.Tensor, vy: torch.Tensor, r: torch.Tensor, wheel_speed: torch.Tensor,
                    cos_d: torch.Tensor, sin_d: torch.Tensor, p: VehicleParams) -> list[torch.Tensor]:
    """``(dv_x, dv_y, dr)``; the action terms come precomputed because they are held over dt."""
    mu_s, mu_k, floor = p.friction * p.mu_s, p.friction * p.mu_k, p.slip_speed_floor
    # front axle: velocity of the contact point in the wheel frame
    vyf = torch.add(vy, r, alpha=p.l_f)
    v_lon = vx * cos_d + vyf * sin_d
    v_lat = vyf * cos_d - vx * sin_d
    tan_af = v_lat / v_lon.abs().clamp_min(floor)
    fyf = tan_af * _brush_ratio(tan_af.abs() * p.c_a, mu_s, mu_k, p.f_zf) * (-p.c_a)
    # rear axle: combined longitudinal / lateral slip from the wheel speed
    vx_den = vx.abs().clamp_min(floor)
    kappa = (wheel_speed - vx) / vx_den
    one_k = (kappa + 1.0).clamp_min(1e-2)  # a locked wheel (kappa = -1) slides
    sx = kappa / one_k
    sy = torch.add(vy, r, alpha=-p.l_r) / (vx_den * one_k)
    ratio = _brush_ratio(torch.hypot(sx * p.c_x, sy * p.c_a), mu_s, mu_k, p.f_zr)
    fxr = sx * ratio * p.c_x
    fyr = sy * ratio * (-p.c_a)
    fyf_cos, fyf_sin = fyf * cos_d, fyf * sin_d
    dvx = (fxr - fyf_sin) * (1.0 / p.m) + r * vy - vx * p.drag
    dvy = (fyf_cos + fyr) * (1.0 / p.m) - r * vx - vy * p.drag
    dr = (fyf_cos * p.l_f - fyr * p.l_r) * (1.0 / p.i_z) - r * p.drag
    return [dvx, dvy, dr]


def _derivatives(s: torch.Tensor, wheel_speed, cos_d, sin_d, p: VehicleParams) -> torch.Tensor:
    _, _, psi, vx, vy, r = s.unbind(-1)
    cos_p, sin_p = torch.cos(psi), torch.sin(psi)
    dx = vx * cos_p - vy * sin_p
    dy = vx * sin_p + vy * cos_p
    return torch.stack([dx, dy, r, *_velocity_rates(vx, vy, r, wheel_speed, cos_d, sin_d, p)], dim=-1)


def vehicle_derivatives(state: torch.Tensor, wheel_speed: torch.Tensor, steer: torch.Tensor,
                        params: VehicleParams) -> torch.Tensor:
    """Time derivative of the bicycle-model state, for any batch shape.

    Body-frame equations (front wheel undriven, rear wheel driven, constant loads)::

        dv_x/dt = (F_xr - F_yf sin d) / m + r v_y - drag v_x
        dv_y/dt = (F_yf cos d + F_yr) / m - r v_x - drag v_y
        dr/dt   = (l_f F_yf cos d - l_r F_yr) / I_z - drag r
        dx/dt = v_x cos psi - v_y sin psi,  dy/dt = v_x sin psi + v_y cos psi,  dpsi/dt = r

    Slip: the front slip angle is measured in the wheel frame,
    ``tan a_f = v_lat / max(|v_lon|, v_floor)``, which equals
    ``tan(atan2(v_y + l_f r, v_x) - d)`` whenever the wheel rolls forward faster than
    ``v_floor``, and keeps the force opposing the slip in reverse and for ``|d| > pi/2`` (the
    paper's grid). Rear: ``kappa = (v_w - v_x) / max(|v_x|, v_floor)``,
    ``tan a_r = (v_y - l_r r) / max(|v_x|, v_floor)``, theoretical slips
    ``s_x = kappa / (1 + kappa)``, ``s_y = tan a_r / (1 + kappa)`` (``1 + kappa`` floored at
    1e-2: a locked wheel slides, with the right force direction). Forces are
    ``F_x = C_x s_x F/gamma``, ``F_y = -C_a s_y F/gamma`` with ``gamma = |(C_x s_x, C_a s_y)|``
    (the front has ``s_x = 0``, ``s_y = tan a_f``), with the brush law of
    :func:`_brush_ratio` and ``mu = friction * mu``. The floor ``v_floor`` removes the 0/0 of a
    car at rest and bounds the stiffness: with the default parameters the fastest decay rate
    is about 130 /s for ``|d| <= 0.4`` and 220 /s for any ``d``.

    Args:
        state: ``[..., 6]`` ``(x, y, psi, v_x, v_y, r)``.
        wheel_speed: ``[...]`` rear wheel surface speed ``v_w`` [m/s].
        steer: ``[...]`` front steering angle ``d`` [rad] (positive turns left).
        params: the car.

    Returns:
        ``[..., 6]`` derivative of ``state``.
    """
    return _derivatives(state, wheel_speed, torch.cos(steer), torch.sin(steer), params)


def vehicle_step(state: torch.Tensor, wheel_speed: torch.Tensor, steer: torch.Tensor,
                 params: VehicleParams) -> torch.Tensor:
    """Advance the state by one control period ``params.dt`` with the action held.

    ``params.substeps`` fixed steps of RK4 (default, 10 steps of 10 ms) or of semi-implicit
    Euler (velocities first, then the pose with the new velocities). The fine step matters:
    at low speed the slip dynamics decay at up to about 220 /s (default parameters, any
    steering), and explicit schemes are stable only for ``h * 220 < 2.78`` (RK4) or ``< 2``
    (Euler), so keep at least 8 RK4 or 12 Euler substeps per 0.1 s. Against a 200-substep
    reference, 10 RK4 substeps are exact to ~1e-5 per control step and 12 Euler substeps to
    ~1e-2. The heading is not wrapped here.

    Args:
        state: ``[..., 6]``; wheel_speed, steer: ``[...]``; params: the car.

    Returns:
        ``[..., 6]`` the state ``dt`` later.

    Examples:
        >>> s = torch.tensor([[0.0, 0.0, 0.0, 1.0, 0.0, 0.0]])
        >>> nxt = vehicle_step(s, torch.ones(1), torch.zeros(1), VehicleParams())
        >>> bool(nxt[0, 0] > 0) and nxt[0, 1].item() == 0.0
        True
    """
    p = params
    h = p.dt / p.substeps
    cos_d, sin_d = torch.cos(steer), torch.sin(steer)
    s = state
    if p.integrator == "rk4":
        f = lambda s: _derivatives(s, wheel_speed, cos_d, sin_d, p)  # noqa: E731
        for _ in range(p.substeps):
            k1 = f(s)
            k2 = f(torch.add(s, k1, alpha=0.5 * h))
            k3 = f(torch.add(s, k2, alpha=0.5 * h))
            k4 = f(torch.add(s, k3, alpha=h))
            k = torch.add(k1, k2, alpha=2.0).add_(k3, alpha=2.0).add_(k4)
            s = torch.add(s, k, alpha=h / 6.0)
        return s
    x, y, psi, vx, vy, r = state.unbind(-1)
    for _ in range(p.substeps):
        dvx, dvy, dr = _velocity_rates(vx, vy, r, wheel_speed, cos_d, sin_d, p)
        vx, vy, r = torch.add(vx, dvx, alpha=h), torch.add(vy, dvy, alpha=h), torch.add(r, dr, alpha=h)
        psi = torch.add(psi, r, alpha=h)
        cos_p, sin_p = torch.cos(psi), torch.sin(psi)
        x = x + (vx * cos_p - vy * sin_p) * h
        y = y + (vx * sin_p + vy * cos_p) * h
    return torch.stack([x, y, psi, vx, vy, r], dim=-1)


def paper_steering_values() -> list[float]:
    """The paper's literal steering grid ``-5pi/6, -4pi/6, ..., pi`` (12 values) [rad]."""
    return [k * math.pi / 6 for k in range(-5, 7)]


def symmetric_steering_values(max_steer: float = 0.4, num: int = 13) -> list[float]:
    """``num`` evenly spaced steering angles in ``[-max_steer, max_steer]`` [rad].

    With the default odd ``num = 13`` the grid contains 0 and has the paper's resolution of a
    sixth of the range on each side (the paper: ``pi/6`` steps up to ``pi``).
    """
    if num < 2:
        return [0.0]
    # integer numerators make the grid exactly mirror-symmetric (and its middle exactly 0)
    return [max_steer * ((2 * i - (num - 1)) / (num - 1)) for i in range(num)]


def _grid(values: Sequence[float] | torch.Tensor, what: str) -> list[float]:
    out = [float(v) for v in torch.as_tensor(values, dtype=torch.float64).reshape(-1).tolist()]
    if not out or not all(math.isfinite(v) for v in out):
        raise ValueError(f"{what} must be a non-empty sequence of finite numbers, got {values!r}.")
    return out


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
    ) -> None:
        if params is None:
            params = VehicleParams()
        elif isinstance(params, Mapping):
            params = VehicleParams(**params)
        elif not isinstance(params, VehicleParams):
            raise TypeError(f"params must be a VehicleParams or a mapping, got {type(params).__name__}.")
        if friction is not None:
            params = dataclasses.replace(params, friction=float(friction))
        if isinstance(horizon, bool) or not isinstance(horizon, int) or horizon < 1:
            raise ValueError(f"horizon must be a positive int, got {horizon!r}.")
        if not 0.0 < gamma < 1.0:
            raise ValueError(f"gamma must lie in (0, 1), got {gamma!r}.")
        if reward_speed not in ("speed", "v_x"):
            raise ValueError(f"reward_speed must be 'speed' or 'v_x', got {reward_speed!r}.")
        if road_half_width is not None and not road_half_width > 0:
            raise ValueError(f"road_half_width must be positive or None, got {road_half_width!r}.")
        speeds = _grid(range(1, 11) if speed_values is None else speed_values, "speed_values")
        if min(speeds) < 0:
            raise ValueError(f"speed_values must be >= 0 (the model has no reverse gear), got {speeds}.")
        if steering_values is not None:
            steers = _grid(steering_values, "steering_values")
        elif steering_grid == "paper":
            steers = paper_steering_values()
        elif steering_grid == "symmetric":
            if not 0 < max_steer <= math.pi:
                raise ValueError(f"max_steer must lie in (0, pi], got {max_steer!r}.")
            steers = symmetric_steering_values(max_steer, 13)
        else:
            raise ValueError(f"steering_grid must be 'symmetric' or 'paper', got {steering_grid!r}.")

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
        self.initial_low = self._vec6(initial_low, "initial_low")
        self.initial_high = self._vec6(initial_high, "initial_high")
        if (self.initial_high < self.initial_low).any():
            raise ValueError("initial_high must be >= initial_low in every dimension.")
        self.initial_state = None if initial_state is None else self._vec6(initial_state, "initial_state")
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
        self.set_seed(torch.Generator().seed() if seed is None else seed)

    # -- attributes -----------------------------------------------------------------------
    @property
    def gamma(self) -> float:
        return self._gamma

    @property
    def num_actions(self) -> int:
        return self.speed_values.numel() * self.steering_values.numel()

    @property
    def num_constraints(self) -> int:
        return 1

    def _vec6(self, v, what: str) -> torch.Tensor:
        t = torch.as_tensor(v, dtype=torch.float32).reshape(-1).to(self.device)
        if t.numel() != 6 or not torch.isfinite(t).all():
            raise ValueError(f"{what} must be 6 finite values {STATE_NAMES}, got {v!r}.")
        return t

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
        B, dev = self.batch_size, self.device
        obs = {
            "observation": Unbounded(shape=(*B, 6), dtype=torch.float32, device=dev),
            "time_step": Bounded(low=0, high=self.horizon, shape=(*B, 1), dtype=torch.int64, device=dev),
        }
        self.observation_spec = Composite(obs, shape=B, device=dev)
        # _step reads the car state from its input, so it is env input (state) too
        self.state_spec = Composite({k: v.clone() for k, v in obs.items()}, shape=B, device=dev)
        self.action_spec = Categorical(n=self.num_actions, shape=B, dtype=torch.int64, device=dev)
        self.reward_spec = Composite(
            reward=Unbounded(shape=(*B, 1), dtype=torch.float32, device=dev),
            cost=Unbounded(shape=(*B, 1), dtype=torch.float32, device=dev),
            shape=B, device=dev,
        )
        flag = lambda: Categorical(n=2, shape=(*B, 1), dtype=torch.bool, device=dev)  # noqa: E731
        self.done_spec = Composite(done=flag(), terminated=flag(), truncated=flag(), shape=B, device=dev)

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
        v = torch.sqrt(vx * vx + vy * vy) if self.reward_speed == "speed" else vx
        reward = -y.abs() - self.speed_weight * (v - self.target_speed) ** 2
        cost = (steer * (torch.sign(y) + torch.sign(psi))).clamp_min(0.0)
        return reward.unsqueeze(-1), cost.unsqueeze(-1)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        B = self.batch_size
        a = tensordict["action"]
        if a.numel() != B.numel():
            raise ValueError(f"action has shape {tuple(a.shape)}; expected {tuple(B)} indices.")
        speed, steer = self.action_values(a.reshape(B))
        state = tensordict["observation"]
        reward, cost = self.signals(state, steer)
        nxt = vehicle_step(state, speed, steer, self.params)
        psi = torch.remainder(nxt[..., 2] + math.pi, 2 * math.pi) - math.pi
        nxt = torch.cat([nxt[..., :2], psi.unsqueeze(-1), nxt[..., 3:]], dim=-1)
        t = tensordict["time_step"] + 1
        truncated = t >= self.horizon
        if self.road_half_width is None:
            terminated = torch.zeros_like(truncated)
        else:
            terminated = nxt[..., 1:2].abs() > self.road_half_width
        out = {"observation": nxt, "time_step": t, "reward": reward, "cost": cost,
               "done": terminated | truncated, "terminated": terminated, "truncated": truncated}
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
            if reset is not None and "observation" in tensordict.keys():
                # partial reset: cars outside the mask keep their state and clock
                keep = ~reset.reshape(*B, 1)
                state = torch.where(keep, tensordict["observation"], state)
                time_step = torch.where(keep, tensordict["time_step"], time_step)
        flags = torch.zeros((*B, 1), dtype=torch.bool, device=dev)
        out = {"observation": state, "time_step": time_step, "done": flags, "terminated": flags.clone(),
               "truncated": flags.clone()}
        return TensorDict(out, batch_size=B, device=dev)

    def _set_seed(self, seed: int | None) -> None:
        self.rng = make_generator(seed, self.device)
