"""The vehicle env's step as one C loop over the cars, generated from :mod:`safe_cce_envs.vehicle.dynamics`.

A control step is ~1,500 elementwise operations per car (10 RK4 substeps of 4 derivative
evaluations). As torch ops each is a kernel launch, which costs more than its arithmetic at any
batch a CPU runs; as Python floats (one car) each is an interpreter op. Here the body of one RK4
substep is *traced*: :func:`~safe_cce_envs.vehicle.dynamics.rk4_substep` runs on symbols whose
operations write C statements, so the C code is the same equations in the same order (no second
copy of the model to keep in sync). Two kernels come out of one source:

- ``vstep_f32`` (a batch): float32, rounding like the eager torch ops it replaces
  (``torch.add(y, x, alpha=a)`` is a fused multiply-add in ATen's vectorised loop, ``addcmul`` is
  not, scalars are cast to float32 before the op); blocks of 64 cars, every substep one
  ``#pragma omp simd`` loop. ``sin``/``cos``/``hypot`` are evaluated in double and rounded once
  (correctly rounded, where torch's vectorised SLEEF functions are within 1 ulp), so results agree
  with the torch path to about 1 ulp per step, not bit for bit.
- ``vstep_f64`` (one car): float64 with libm's ``sin``/``cos``, as the Python-float path does,
  and cast to float32 once at the end of the step.

Both also compute the reward, cost, heading wrap, clock and done flags of the step, and check the
action indices. :func:`load_kernel` compiles the source once per machine with the system C
compiler (``$CC``, else ``cc``/``gcc``/``clang``; under a second) into a cache folder
(``$SAFE_CCE_CACHE``, else the temp dir) and loads it with ``ctypes``; without a compiler it
warns once and returns None, and the env steps in torch ops / Python floats instead.

Examples:
    >>> src = kernel_source()
    >>> "vstep_f32" in src and "vstep_f64" in src
    True
"""
from __future__ import annotations

import ctypes
import functools
import hashlib
import os
import platform
import shutil
import subprocess
import tempfile
import warnings
from dataclasses import fields
from typing import Any

from safe_cce_envs.vehicle.dynamics import Constants, rk4_substep

__all__ = ["kernel_source", "load_kernel", "constant_values", "KERNEL_FIELDS"]

# the float fields of Constants, in the order of the kernel's constant array C[]
KERNEL_FIELDS = tuple(f.name for f in fields(Constants) if f.name != "substeps")
# no implicit FMA (-ffp-contract=off): the kernel rounds where torch rounds; -fno-trapping-math lets
# the ?: of the brush law (a division in the discarded arm) vectorise as a blend
FLAGS = ("-O3", "-march=native", "-fopenmp-simd", "-ffp-contract=off", "-fno-math-errno", "-fno-trapping-math",
         "-shared", "-fPIC") + (("-mprefer-vector-width=512",) if platform.machine().lower() in ("x86_64", "amd64")
                                else ())  # 25% faster where AVX-512 is (ignored where not)


def constant_values(c: Constants) -> list[float]:
    """The kernel's constant array ``C[]`` for the folded parameters ``c`` (order :data:`KERNEL_FIELDS`)."""
    return [float(getattr(c, name)) for name in KERNEL_FIELDS]


# -- tracing: symbols whose arithmetic writes C ------------------------------------------------
class _Tracer:
    def __init__(self, ctype: str):
        self.ctype, self.lines, self.count = ctype, [], 0
        self.hoisted: dict[str, str] = {}  # constant expression -> its variable, declared before the loops

    def constant(self, code: str) -> str:
        if code not in self.hoisted:  # (a constant read inside the loop would be a masked load in the ?: arms)
            self.hoisted[code] = f"k{len(self.hoisted)}"
        return self.hoisted[code]

    def emit(self, expr: str) -> "_Sym":
        name = f"t{self.count}"
        self.count += 1
        self.lines.append(f"const {self.ctype} {name} = {expr};")
        return _Sym(self, name, False)


class _Sym:
    """A C value: a per-car variable of the kernel's type, or a constant (``const``: a double expression).

    Operations between constants stay double (as Python computes ``0.5 * h``); a constant meets
    a per-car value cast to the kernel's type, as torch casts a Python scalar to the tensor's dtype.
    """

    __slots__ = ("tr", "code", "const")

    def __init__(self, tr: _Tracer, code: str, const: bool):
        self.tr, self.code, self.const = tr, code, const

    def arg(self) -> str:  # as an operand of a per-car operation
        return self.tr.constant(self.code) if self.const else self.code

    def _binary(self, other, op: str, reflected: bool = False) -> "_Sym":
        other = _lift(self.tr, other)
        a, b = (other, self) if reflected else (self, other)
        if a.const and b.const:
            return _Sym(self.tr, f"({a.code} {op} {b.code})", True)
        return self.tr.emit(f"{a.arg()} {op} {b.arg()}")

    def __add__(self, o): return self._binary(o, "+")
    def __radd__(self, o): return self._binary(o, "+", True)
    def __sub__(self, o): return self._binary(o, "-")
    def __rsub__(self, o): return self._binary(o, "-", True)
    def __mul__(self, o): return self._binary(o, "*")
    def __rmul__(self, o): return self._binary(o, "*", True)
    def __truediv__(self, o): return self._binary(o, "/")
    def __rtruediv__(self, o): return self._binary(o, "/", True)

    def __neg__(self):
        return _Sym(self.tr, f"(-{self.code})", True) if self.const else self.tr.emit(f"-{self.code}")

    def __abs__(self):
        return self.tr.emit(f"VABS({self.code})")


def _lift(tr: _Tracer, v) -> _Sym:
    if isinstance(v, _Sym):
        return v
    if isinstance(v, (int, float)):
        return _Sym(tr, repr(float(v)), True)  # repr round-trips the double exactly
    raise TypeError(f"cannot trace {type(v).__name__} into C")


class _COpsF32:
    """Rounding of the eager torch backend (``_TorchOps``) in float32."""

    @staticmethod
    def cos(x): return x.tr.emit(f"vcos({x.code})")

    @staticmethod
    def sin(x): return x.tr.emit(f"vsin({x.code})")

    @staticmethod
    def hypot(a, b): return a.tr.emit(f"vhypot({a.code}, {b.code})")

    @staticmethod
    def axpy(y, x, a):  # torch.add(y, x, alpha=a): fmadd(x, alpha, y) in ATen's vectorised loop
        a = _lift(y.tr, a)
        return y.tr.emit(f"fmaf({x.arg()}, {a.arg()}, {y.arg()})")

    @staticmethod
    def addmul(y, a, b, s=1.0):  # torch.addcmul(y, a, b, value=s): fmadd(s * a, b, y) (measured)
        s = _lift(y.tr, s)
        return y.tr.emit(f"fmaf({s.arg()} * {a.arg()}, {b.arg()}, {y.arg()})")

    @staticmethod
    def abs_floor(v, c):
        return _COpsF32.clamp_min(abs(v), c)

    @staticmethod
    def clamp_min(v, c):  # NaN propagates, as in torch.clamp_min
        c = _lift(v.tr, c)
        return v.tr.emit(f"({v.code} < {c.arg()}) ? {c.arg()} : {v.code}")

    @staticmethod
    def brush(u, a1, a2, k3):  # torch.where(u < 1, addcmul(1, add(a2, u, alpha=a1), u), k3 / u)
        tr, (a1, a2, k3) = u.tr, (_lift(u.tr, v) for v in (a1, a2, k3))
        p = tr.emit(f"fmaf({u.code}, {a1.arg()}, {a2.arg()})")
        return tr.emit(f"({u.code} < 1.0f) ? fmaf({p.code}, {u.code}, 1.0f) : ({k3.arg()} / {u.code})")


class _COpsF64:
    """Rounding of the Python-float backend (``_FloatOps``) in float64."""

    @staticmethod
    def cos(x): return x.tr.emit(f"cos({x.code})")

    @staticmethod
    def sin(x): return x.tr.emit(f"sin({x.code})")

    @staticmethod
    def hypot(a, b): return a.tr.emit(f"hypot({a.code}, {b.code})")

    @staticmethod
    def axpy(y, x, a):  # y + a * x
        return y + a * x

    @staticmethod
    def addmul(y, a, b, s=1.0):  # y + s * a * b
        return y + s * a * b

    @staticmethod
    def abs_floor(v, c):
        return _COpsF64.clamp_min(abs(v), c)

    @staticmethod
    def clamp_min(v, c):  # v if v > c else c
        c = _lift(v.tr, c)
        return v.tr.emit(f"({v.code} > {c.arg()}) ? {v.code} : {c.arg()}")

    @staticmethod
    def brush(u, a1, a2, k3):  # (u a1 + a2) u + 1 if u < 1 else k3 / u
        tr, (a1, a2, k3) = u.tr, (_lift(u.tr, v) for v in (a1, a2, k3))
        p = tr.emit(f"({u.code} * {a1.arg()} + {a2.arg()}) * {u.code} + 1.0")
        return tr.emit(f"({u.code} < 1.0) ? {p.code} : ({k3.arg()} / {u.code})")


def _substep_body(ctype: str, ops) -> tuple[str, str]:
    """C of one :func:`rk4_substep`: the constants' declarations, and the statements at block index ``j``."""
    tr = _Tracer(ctype)
    c = Constants(**{name: _Sym(tr, f"C[{i}]", True) for i, name in enumerate(KERNEL_FIELDS)}, substeps=1)
    names = ("x", "y", "psi", "vx", "vy", "r", "ws", "cd", "sd")
    args = [_Sym(tr, f"{n}[j]", False) for n in names]
    out = rk4_substep(c, *args, ops=ops)
    stores = [f"{n}[j] = {v.code};" for n, v in zip(names[:6], out)]
    consts = [f"const {ctype} {name} = ({ctype}){code};" for code, name in tr.hoisted.items()]
    return "\n    ".join(consts), "\n            ".join(tr.lines + stores)


_PRELUDE = r"""
#include <math.h>
#define BLK 64

/* sin / cos / hypot of a float in double, rounded once: correctly rounded but for inputs within
   ~1e-16 of a rounding boundary. Branch-free, so that the substep loop vectorises. */
static inline double poly_sin(double r, double r2) {
    return r + r * r2 * (-1.0 / 6 + r2 * (1.0 / 120 + r2 * (-1.0 / 5040 + r2 * (1.0 / 362880
           + r2 * (-1.0 / 39916800 + r2 * (1.0 / 6227020800.0 + r2 * (-1.0 / 1307674368000.0)))))));
}
static inline double poly_cos(double r2) {
    return 1.0 + r2 * (-0.5 + r2 * (1.0 / 24 + r2 * (-1.0 / 720 + r2 * (1.0 / 40320 + r2 * (-1.0 / 3628800
           + r2 * (1.0 / 479001600.0 + r2 * (-1.0 / 87178291200.0 + r2 * (1.0 / 20922789888000.0))))))));
}
/* x = k pi/2 + r, |r| <= pi/4; pi/2 in two parts (fdlibm's pio2_1 has 33 bits: k pio2_1 is exact) */
#define REDUCE(xf) double x = (double)(xf); double k = rint(x * 6.36619772367581382433e-01); \
    double r = (x - k * 1.57079632673412561417e+00) - k * 6.07710050650619224932e-11; \
    double r2 = r * r; int q = ((int)k) & 3; double s = poly_sin(r, r2), c = poly_cos(r2);
static inline float vsin(float xf) {
    REDUCE(xf)
    double v = (q & 1) ? c : s;
    return (float)((q & 2) ? -v : v);
}
static inline float vcos(float xf) {
    REDUCE(xf)
    double v = (q & 1) ? s : c;
    return (float)(((q + 1) & 2) ? -v : v);
}
static inline float vhypot(float a, float b) {
    return (float)sqrt((double)a * (double)a + (double)b * (double)b);
}
"""

_KERNEL = r"""
/* One control step of n cars. state [n, 6], action [n] (indices into table [na, 4] rows
   (wheel speed, cos d, sin d, d)), tstep [n]; out: obs [n, 6], reward [n], cost [n], t_out [n],
   terminated [n], truncated [n], done [n]. Returns -1, or the position of the first action
   outside [0, na) (nothing is written then). */
long long vstep_SUFFIX(long long n, const float* state, const long long* action, const long long* tstep,
                      const float* table, long long na, const double* C, long long substeps,
                      double speed_weight, double target_speed, int use_speed, long long horizon,
                      int has_half_width, double half_width,
                      float* obs, float* reward_out, float* cost_out, long long* t_out,
                      unsigned char* term_out, unsigned char* trunc_out, unsigned char* done_out) {
    for (long long i = 0; i < n; i++)
        if (action[i] < 0 || action[i] >= na) return i;
    CONSTS
    const T PI = (T)3.14159265358979311600e+00, TWO_PI = (T)6.28318530717958623200e+00;
    for (long long i0 = 0; i0 < n; i0 += BLK) {
        const int m = (n - i0 < BLK) ? (int)(n - i0) : BLK;
        T x[BLK], y[BLK], psi[BLK], vx[BLK], vy[BLK], r[BLK], ws[BLK], cd[BLK], sd[BLK];
        for (int j = 0; j < m; j++) {
            const float* s = state + 6 * (i0 + j);
            const float* a = table + 4 * action[i0 + j];
            x[j] = s[0]; y[j] = s[1]; psi[j] = s[2]; vx[j] = s[3]; vy[j] = s[4]; r[j] = s[5];
            ws[j] = a[0]; cd[j] = a[1]; sd[j] = a[2];
            const T steer = a[3];
            REWARD_COST
            reward_out[i0 + j] = (float)reward;
            cost_out[i0 + j] = (float)cost;
        }
        for (long long step = 0; step < substeps; step++) {
            #pragma omp simd
            for (int j = 0; j < m; j++) {
            BODY
            }
        }
        for (int j = 0; j < m; j++) {
            const long long i = i0 + j;
            /* heading to [-pi, pi): remainder(psi + pi, 2 pi) - pi (fmod, then the sign of the divisor) */
            T w = FMOD(psi[j] + PI, TWO_PI);
            if (w != 0 && (w < 0) != (TWO_PI < 0)) w += TWO_PI;
            float* o = obs + 6 * i;
            o[0] = (float)x[j]; o[1] = (float)y[j]; o[2] = (float)(w - PI);
            o[3] = (float)vx[j]; o[4] = (float)vy[j]; o[5] = (float)r[j];
            const long long t = tstep[i] + 1;
            const int trunc = t >= horizon;
            const int term = has_half_width && VABS(y[j]) > (T)half_width;
            t_out[i] = t;
            term_out[i] = (unsigned char)term; trunc_out[i] = (unsigned char)trunc;
            done_out[i] = (unsigned char)(term | trunc);
        }
    }
    return -1;
}
"""

# reward_and_cost on tensors (float32): v = sqrt(v_x^2 + v_y^2), -|y| - (v - v_f)^2 * lambda_1, clamp_min(d (sgn y + sgn psi), 0)
_REWARD_F32 = """const T v = use_speed ? sqrtf(vx[j] * vx[j] + vy[j] * vy[j]) : vx[j];
            const T dv = v - (T)target_speed;
            const T reward = -VABS(y[j]) - (dv * dv) * (T)speed_weight;
            const T q = steer * (SGN(y[j]) + SGN(psi[j]));
            const T cost = (q < 0) ? (T)0 : q;"""
# the single-car Python step (float64): max(0.0, q) is q only if q > 0
_REWARD_F64 = """const T v = use_speed ? sqrt(vx[j] * vx[j] + vy[j] * vy[j]) : vx[j];
            const T dv = v - target_speed;
            const T reward = -VABS(y[j]) - speed_weight * (dv * dv);
            const T q = steer * (SGN(y[j]) + SGN(psi[j]));
            const T cost = (q > 0) ? q : 0.0;"""


@functools.lru_cache(maxsize=1)
def kernel_source() -> str:
    """The C source of both kernels (deterministic: it keys the build cache)."""
    parts = [_PRELUDE]
    for suffix, ctype, ops, reward, vabs, fmod in (("f32", "float", _COpsF32, _REWARD_F32, "fabsf", "fmodf"),
                                                  ("f64", "double", _COpsF64, _REWARD_F64, "fabs", "fmod")):
        consts, body = _substep_body(ctype, ops)
        parts.append(f"#define T {ctype}\n#define VABS {vabs}\n#define FMOD {fmod}\n"
                     "#define SGN(z) ((T)(((z) > 0) - ((z) < 0)))\n"
                     + _KERNEL.replace("SUFFIX", suffix).replace("REWARD_COST", reward).replace("BODY", body).replace("CONSTS", consts)
                     + "#undef T\n#undef VABS\n#undef FMOD\n#undef SGN\n")
    return "\n".join(parts)


def _compiler() -> str | None:
    cc = os.environ.get("CC")
    if cc:
        return shutil.which(cc)
    return next((p for p in map(shutil.which, ("cc", "gcc", "clang")) if p), None)


_ARGTYPES = ([ctypes.c_longlong] + [ctypes.c_void_p] * 4 + [ctypes.c_longlong, ctypes.c_void_p, ctypes.c_longlong,
             ctypes.c_double, ctypes.c_double, ctypes.c_int, ctypes.c_longlong, ctypes.c_int, ctypes.c_double]
             + [ctypes.c_void_p] * 7)


def _build(cc: str, src: str, lib: str) -> None:
    folder = os.path.dirname(lib)
    os.makedirs(folder, exist_ok=True)
    fd, tmp_src = tempfile.mkstemp(suffix=".c", dir=folder)
    with os.fdopen(fd, "w") as f:
        f.write(src)
    tmp_lib = tmp_src[:-2] + ".so"
    try:
        subprocess.run([cc, *FLAGS, tmp_src, "-o", tmp_lib, "-lm"], check=True, capture_output=True, text=True,
                       timeout=120)
        os.replace(tmp_lib, lib)  # atomic: processes building at once each install a whole library
    finally:
        for p in (tmp_src, tmp_lib):
            if os.path.exists(p):
                os.remove(p)


@functools.lru_cache(maxsize=1)
def load_kernel() -> Any | None:
    """The compiled kernels as a ``ctypes`` library (``vstep_f32``, ``vstep_f64``), or None.

    Compiles on first use per machine (cached by a hash of source, flags, compiler and host);
    where no C compiler is found or the build fails, warns once and returns None.

    Returns:
        A ``ctypes.CDLL`` or None.
    """
    cc = _compiler()
    if cc is None:
        warnings.warn("no C compiler found ($CC, cc, gcc, clang): the vehicle env steps in torch ops / Python "
                      "floats (same numbers to float rounding, about 20x slower).", RuntimeWarning, stacklevel=2)
        return None
    src = kernel_source()
    key = hashlib.sha256("\n".join([src, *FLAGS, cc, platform.node(), platform.machine()]).encode()).hexdigest()[:16]
    folder = os.environ.get("SAFE_CCE_CACHE") or os.path.join(tempfile.gettempdir(), f"safe_cce_{os.getuid()}")
    lib = os.path.join(folder, f"vehicle_kernel_{key}.so")
    try:
        if not os.path.exists(lib):
            _build(cc, src, lib)
        dll = ctypes.CDLL(lib)
    except (OSError, subprocess.SubprocessError) as err:
        detail = getattr(err, "stderr", None) or str(err)
        warnings.warn(f"building the vehicle kernel with {cc} failed ({detail.strip().splitlines()[-1:]}); the "
                      "vehicle env steps in torch ops / Python floats instead.", RuntimeWarning, stacklevel=2)
        return None
    for name in ("vstep_f32", "vstep_f64"):
        fn = getattr(dll, name)
        fn.argtypes, fn.restype = _ARGTYPES, ctypes.c_longlong
    return dll
