"""Dynamics of the straight-path car (:mod:`safe_cce_envs.vehicle.env`): one set of equations, two backends.

The bicycle model is written once, in :func:`rates`, over "numbers" that are either torch
tensors (a batch of cars, any shape) or Python floats (one car). :func:`control_step` runs a
control period of RK4 on the state's components with every parameter combination folded into
:class:`Constants` once; RK4 stages carry only ``(psi, v_x, v_y, r)`` because ``x`` and ``y``
feed nothing back. On tensors it is a flat sequence of elementwise ops that ``torch.compile``
fuses into a few C++ loops (:func:`compile_or_eager`); on floats it is the fast path for a
single car on the CPU, where per-op dispatch, not arithmetic, is the cost of a tensor op.
The env's default fast path, :mod:`safe_cce_envs.vehicle.kernel`, traces :func:`rk4_substep` into C.

Examples:
    >>> c = constants(VehicleParams())
    >>> out = control_step(c, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 1.0, 1.0, 0.0)  # floats
    >>> out[0] > 0 and out[1] == 0.0
    True
"""
from __future__ import annotations

import dataclasses
import functools
import math
import warnings
from dataclasses import dataclass
from typing import Any, Callable

import torch

__all__ = ["VehicleParams", "Constants", "constants", "rates", "rk4_substep", "control_step", "vehicle_derivatives", "vehicle_step",
           "compile_or_eager"]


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


@dataclass(frozen=True)
class Constants:
    """Parameter combinations of a :class:`~safe_cce_envs.vehicle.env.VehicleParams`, folded once.

    ``sat_f = C_a / (3 mu_s F_zf)`` maps ``|tan a_f|`` and ``c_x_u, c_a_u = (C_x, C_a) / (3 mu_s F_zr)``
    map the rear slips ``(s_x, s_y)`` to the brush variable ``u = |(c_x_u s_x, c_a_u s_y)|``; ``a1, a2, k3`` are the coefficients of
    ``F / gamma`` in ``u`` (the brush law of :func:`rates`). Forces enter divided by the mass
    (``c_x_m = C_x / m``, ``neg_c_a_m = -C_a / m``), so the yaw arms are ``yaw_f = l_f m / I_z``
    and ``yaw_r = l_r m / I_z``.
    """

    l_f: float
    l_r: float
    c_x: float
    c_a: float
    c_x_m: float
    neg_c_a_m: float
    yaw_f: float
    yaw_r: float
    drag: float
    floor: float
    sat_f: float
    c_x_u: float
    c_a_u: float
    a1: float
    a2: float
    k3: float
    h: float
    substeps: int


@functools.lru_cache(maxsize=64)
def constants(params) -> Constants:
    """The folded :class:`Constants` of ``params`` (a frozen, hashable VehicleParams; cached)."""
    p = params
    mu_s, mu_k = p.friction * p.mu_s, p.friction * p.mu_k
    k = mu_k / mu_s
    return Constants(
        l_f=p.l_f, l_r=p.l_r, c_x=p.c_x, c_a=p.c_a, c_x_m=p.c_x / p.m, neg_c_a_m=-p.c_a / p.m,
        yaw_f=p.l_f * p.m / p.i_z, yaw_r=p.l_r * p.m / p.i_z, drag=p.drag, floor=p.slip_speed_floor,
        sat_f=p.c_a / (3.0 * mu_s * p.f_zf), c_x_u=p.c_x / (3.0 * mu_s * p.f_zr), c_a_u=p.c_a / (3.0 * mu_s * p.f_zr), a1=1.0 - 2.0 * k / 3.0, a2=k - 2.0, k3=k / 3.0,
        h=p.dt / p.substeps, substeps=p.substeps,
    )


@functools.lru_cache(maxsize=256)
def _scalar(v: float, dtype: torch.dtype) -> torch.Tensor:
    """A 0-d CPU tensor, which ops take as a scalar (also beside tensors on another device)."""
    return torch.tensor(v, dtype=dtype)


class _TorchOps:
    """Tensor backend: ``axpy`` and ``addmul`` are one kernel each instead of two or three."""

    cos, sin, hypot = torch.cos, torch.sin, torch.hypot

    @staticmethod
    def axpy(y: torch.Tensor, x: torch.Tensor, a: float) -> torch.Tensor:
        return torch.add(y, x, alpha=a)  # y + a x

    @staticmethod
    def addmul(y: torch.Tensor, a: torch.Tensor, b: torch.Tensor, s: float = 1.0) -> torch.Tensor:
        return torch.addcmul(y, a, b, value=s)  # y + s a b

    @staticmethod
    def abs_floor(v: torch.Tensor, c: float) -> torch.Tensor:
        return v.abs().clamp_min(c)

    @staticmethod
    def clamp_min(v: torch.Tensor, c: float) -> torch.Tensor:
        return v.clamp_min(c)

    @staticmethod
    def brush(u: torch.Tensor, a1: float, a2: float, k3: float) -> torch.Tensor:
        # 0-d constants let add/addcmul/div take the scalar side: 1 + u (a2 + a1 u) in two kernels;
        # u = 0 makes k3 / u infinite in the branch that where() discards
        if torch.compiler.is_compiling():  # one fused loop anyway; keep the graph free of constants
            return torch.where(u < 1.0, (u * a1 + a2) * u + 1.0, k3 / u)
        one, a2_, k3_ = _scalar(1.0, u.dtype), _scalar(a2, u.dtype), _scalar(k3, u.dtype)
        return torch.where(u < 1.0, torch.addcmul(one, torch.add(a2_, u, alpha=a1), u), torch.div(k3_, u))


class _FloatOps:
    cos, sin, hypot = math.cos, math.sin, math.hypot

    @staticmethod
    def axpy(y: float, x: float, a: float) -> float:
        return y + a * x

    @staticmethod
    def addmul(y: float, a: float, b: float, s: float = 1.0) -> float:
        return y + s * a * b

    @staticmethod
    def abs_floor(v: float, c: float) -> float:
        v = abs(v)
        return v if v > c else c

    @staticmethod
    def clamp_min(v: float, c: float) -> float:
        return v if v > c else c

    @staticmethod
    def brush(u: float, a1: float, a2: float, k3: float) -> float:
        return (u * a1 + a2) * u + 1.0 if u < 1.0 else k3 / u


def rates(c: Constants, psi, vx, vy, r, wheel_speed, cos_d, sin_d, ops: Any = _TorchOps):
    """``(dx, dy, dv_x, dv_y, dr)`` of the bicycle model (``dpsi = r``); see :func:`vehicle_derivatives`.

    Brush (Fiala) law, as the ratio ``F(gamma) / gamma`` with ``gamma = |(C_x s_x, C_a s_y)|``:
    ``F = gamma - (2 - k) gamma^2 / (3 mu_s F_z) + (1 - 2k/3) gamma^3 / (9 mu_s^2 F_z^2)``,
    ``k = mu_k / mu_s``, below saturation ``u = gamma / (3 mu_s F_z) < 1``, and ``mu_k F_z``
    above (the branches meet with equal value and zero slope). The ratio is a polynomial in
    ``u`` below saturation, which keeps ``gamma = 0`` free of 0/0.

    Args:
        c: the folded parameters; psi, vx, vy, r: state components (tensors or floats);
        wheel_speed, cos_d, sin_d: the action terms, held over the control period;
        ops: the backend (``_TorchOps`` or ``_FloatOps``).

    Returns:
        Five components of the shape of ``vx``.
    """
    cos_p, sin_p = ops.cos(psi), ops.sin(psi)
    axpy, addmul = ops.axpy, ops.addmul  # y + a x, y + s a b: one kernel each on tensors
    # front axle: velocity of the contact point in the wheel frame
    vyf = axpy(vy, r, c.l_f)
    v_lon, v_lat = addmul(vx * cos_d, vyf, sin_d), addmul(vyf * cos_d, vx, sin_d, -1.0)
    tan_af = v_lat / ops.abs_floor(v_lon, c.floor)
    fyf = tan_af * ops.brush(abs(tan_af) * c.sat_f, c.a1, c.a2, c.k3) * c.neg_c_a_m  # F_yf / m
    # rear axle: combined longitudinal / lateral slip from the wheel speed
    vx_den = ops.abs_floor(vx, c.floor)
    kappa = (wheel_speed - vx) / vx_den
    one_k = ops.clamp_min(kappa + 1.0, 1e-2)  # a locked wheel (kappa = -1) slides
    sx = kappa / one_k
    sy = axpy(vy, r, -c.l_r) / (vx_den * one_k)
    ratio = ops.brush(ops.hypot(sx * c.c_x_u, sy * c.c_a_u), c.a1, c.a2, c.k3)
    fxr = sx * ratio * c.c_x_m
    fyr = sy * ratio * c.neg_c_a_m
    fyf_cos = fyf * cos_d
    dvx = axpy(addmul(addmul(fxr, fyf, sin_d, -1.0), r, vy), vx, -c.drag)  # fxr - fyf sin d + r vy - drag vx
    dvy = addmul(axpy(fyf_cos + fyr, vy, -c.drag), r, vx, -1.0)            # fyf cos d + fyr - r vx - drag vy
    dr = axpy(axpy(fyf_cos * c.yaw_f, fyr, -c.yaw_r), r, -c.drag)          # (l_f F_yf cos d - l_r F_yr) / I_z - drag r
    return addmul(vx * cos_p, vy, sin_p, -1.0), addmul(vx * sin_p, vy, cos_p), dvx, dvy, dr


def rk4_substep(c: Constants, x, y, psi, vx, vy, r, wheel_speed, cos_d, sin_d, ops: Any = _TorchOps):
    """One classic RK4 step of length ``c.h`` with the action held (the body of :func:`control_step`).

    Also traced into C by :mod:`safe_cce_envs.vehicle.kernel` (with ``ops`` that write C), so that the
    kernel runs these very operations in this order.

    Args:
        c: the folded parameters; x .. r: state components; wheel_speed, cos_d, sin_d: action;
        ops: the backend (``_TorchOps`` or ``_FloatOps``).

    Returns:
        ``(x, y, psi, v_x, v_y, r)`` one substep later.
    """
    axpy, h = ops.axpy, c.h
    hh, w = 0.5 * h, h / 6.0

    def rk4_sum(s, k1, k2, k3, k4):  # s + h/6 (k1 + 2 k2 + 2 k3 + k4)
        return axpy(s, axpy(k1 + k4, k2 + k3, 2.0), w)

    dx1, dy1, a1, b1, e1 = rates(c, psi, vx, vy, r, wheel_speed, cos_d, sin_d, ops)
    r2 = axpy(r, e1, hh)
    dx2, dy2, a2, b2, e2 = rates(c, axpy(psi, r, hh), axpy(vx, a1, hh), axpy(vy, b1, hh), r2,
                                 wheel_speed, cos_d, sin_d, ops)
    r3 = axpy(r, e2, hh)
    dx3, dy3, a3, b3, e3 = rates(c, axpy(psi, r2, hh), axpy(vx, a2, hh), axpy(vy, b2, hh), r3,
                                 wheel_speed, cos_d, sin_d, ops)
    r4 = axpy(r, e3, h)
    dx4, dy4, a4, b4, e4 = rates(c, axpy(psi, r3, h), axpy(vx, a3, h), axpy(vy, b3, h), r4,
                                 wheel_speed, cos_d, sin_d, ops)
    x, y = rk4_sum(x, dx1, dx2, dx3, dx4), rk4_sum(y, dy1, dy2, dy3, dy4)
    psi = rk4_sum(psi, r, r2, r3, r4)
    vx, vy, r = rk4_sum(vx, a1, a2, a3, a4), rk4_sum(vy, b1, b2, b3, b4), rk4_sum(r, e1, e2, e3, e4)
    return x, y, psi, vx, vy, r


def control_step(c: Constants, x, y, psi, vx, vy, r, wheel_speed, cos_d, sin_d):
    """One control period: ``c.substeps`` classic RK4 steps (:func:`rk4_substep`) with the action held.

    Works on tensors (one elementwise op at a time, any batch shape, any float dtype) and on
    Python floats (one car, float64 arithmetic). Stages carry only ``(psi, v_x, v_y, r)``.

    Args:
        c: the folded parameters; x .. r: state components; wheel_speed, cos_d, sin_d: action.

    Returns:
        ``(x, y, psi, v_x, v_y, r)`` one control period later (heading not wrapped).
    """
    ops = _TorchOps if isinstance(vx, torch.Tensor) else _FloatOps
    for _ in range(c.substeps):
        x, y, psi, vx, vy, r = rk4_substep(c, x, y, psi, vx, vy, r, wheel_speed, cos_d, sin_d, ops)
    return x, y, psi, vx, vy, r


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
    :func:`rates` and ``mu = friction * mu``. The floor ``v_floor`` removes the 0/0 of a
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
    x, y, psi, vx, vy, r = state.unbind(-1)
    dx, dy, dvx, dvy, dr = rates(constants(params), psi, vx, vy, r, wheel_speed, torch.cos(steer), torch.sin(steer))
    return torch.stack([dx, dy, r, dvx, dvy, dr], dim=-1)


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
    c = constants(params)
    cos_d, sin_d = torch.cos(steer), torch.sin(steer)
    if params.integrator == "rk4":
        return torch.stack(control_step(c, *state.unbind(-1), wheel_speed, cos_d, sin_d), dim=-1)
    h = c.h
    x, y, psi, vx, vy, r = state.unbind(-1)
    for _ in range(params.substeps):
        _, _, dvx, dvy, dr = rates(c, psi, vx, vy, r, wheel_speed, cos_d, sin_d)
        vx, vy, r = torch.add(vx, dvx, alpha=h), torch.add(vy, dvy, alpha=h), torch.add(r, dr, alpha=h)
        psi = torch.add(psi, r, alpha=h)
        cos_p, sin_p = torch.cos(psi), torch.sin(psi)
        x = x + (vx * cos_p - vy * sin_p) * h
        y = y + (vx * sin_p + vy * cos_p) * h
    return torch.stack([x, y, psi, vx, vy, r], dim=-1)


_COMPILED: dict[Any, Callable] = {}


def compile_or_eager(fn: Callable) -> Callable:
    """``torch.compile(fn)`` (static shapes), or ``fn`` itself where compiling fails.

    The first call per batch shape compiles (tens of seconds to minutes on a small CPU); a
    failure (no C++ compiler, an unsupported platform) warns once and falls back to eager.

    Args:
        fn: a tensor function.

    Returns:
        A callable with the signature of ``fn``.
    """
    if fn in _COMPILED:
        return _COMPILED[fn]
    compiled = torch.compile(fn, dynamic=False, fullgraph=True)
    state = {"broken": False}

    @functools.wraps(fn)
    def call(*args, **kwargs):
        if not state["broken"]:
            try:
                return compiled(*args, **kwargs)
            except Exception as err:  # noqa: BLE001 - any compiler failure degrades to eager
                state["broken"] = True
                warnings.warn(f"torch.compile of the vehicle step failed ({type(err).__name__}: "
                              f"{str(err).splitlines()[0] if str(err) else ''}); running eager.",
                              RuntimeWarning, stacklevel=2)
        return fn(*args, **kwargs)

    _COMPILED[fn] = call
    return call
