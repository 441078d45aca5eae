"""The floating-point environment a rollout's bits depend on, as one short digest.

Why: the same controls give bitwise-equal rollouts only where the elementary functions give
bitwise-equal results, and they do not everywhere. glibc's libm picks its exp, log, pow, sin,
cos, ... variant by CPU feature (an FMA build where the CPU has FMA), numpy dispatches its own
SIMD loops by CPU (AVX2, AVX-512), and PyBullet and our compiled kernels call that libm.
Measured on the development machines (issue 8 note, session 11): of 16 libm functions tried,
all but sqrt changed their bits for some of 200,000 inputs when glibc was told to ignore FMA
(GLIBC_TUNABLES=glibc.cpu.hwcaps=-FMA), and so did a 0.56 s rollout's cost (478.04702073890553
-> 478.0470207389048 J/m); the published walking result, computed on another machine, gives a
third value here. Workers whose digests differ would return different bits for the same job, so
a run that mixed them would depend on which worker got which job, and redundant evaluation would
take honest workers for liars. The coordinator therefore serves one digest per run
(coordinator/leasing.py).

``fingerprint()`` hashes, for fixed inputs, the results of the elementary functions the model
uses, computed the three ways a rollout computes them: Python's math (the libm PyBullet also
calls), a numba-compiled loop (the kernels' path: model/fused.py, model/paths.py) and numpy's
ufuncs; plus the versions of the libraries whose code is in the rollout. Same digest: the
rollout's arithmetic is the same function of its inputs (up to code paths these inputs miss).
"""
from __future__ import annotations

import functools
import hashlib
import math
import platform
from importlib import metadata

import numba
import numpy as np

#: (name, math function, numpy ufunc); the arguments are mapped into each function's domain
_FUNCS = (("exp", math.exp, np.exp), ("log", math.log, np.log), ("sin", math.sin, np.sin),
          ("cos", math.cos, np.cos), ("tan", math.tan, np.tan), ("atan", math.atan, np.arctan),
          ("acos", math.acos, np.arccos), ("asin", math.asin, np.arcsin),
          ("sinh", math.sinh, np.sinh), ("cosh", math.cosh, np.cosh), ("tanh", math.tanh, np.tanh),
          ("expm1", math.expm1, np.expm1), ("log1p", math.log1p, np.log1p))
N_INPUTS = 4096  # per function: enough that a variant differing in 1 of ~10^4 results shows


def inputs() -> np.ndarray:
    """(N_INPUTS,) fixed arguments in [-1, 1): a Weyl sequence (no RNG, whose stream could
    change with numpy's version), in exact binary arithmetic."""
    k = np.arange(N_INPUTS, dtype=np.float64)
    frac = (k * 0.6180339887498949) % 1.0
    return 2.0 * frac - 1.0


def _domain(name: str, u: np.ndarray) -> np.ndarray:
    """Arguments for ``name`` from u in [-1, 1): the ranges a gait rollout sees (angles up to
    +-4 rad, exponents up to +-20)."""
    if name in ("acos", "asin"):
        return u
    if name in ("log", "log1p"):
        return np.abs(u) * 50.0 + 1e-3
    if name in ("exp", "expm1", "sinh", "cosh"):
        return u * 20.0
    return u * 4.0


@numba.njit(cache=True, fastmath=False)
def _compiled(code: int, x: np.ndarray) -> np.ndarray:
    out = np.empty_like(x)
    for i in range(x.shape[0]):
        v = x[i]
        if code == 0:
            out[i] = math.exp(v)
        elif code == 1:
            out[i] = math.log(v)
        elif code == 2:
            out[i] = math.sin(v)
        elif code == 3:
            out[i] = math.cos(v)
        elif code == 4:
            out[i] = math.tan(v)
        elif code == 5:
            out[i] = math.atan(v)
        elif code == 6:
            out[i] = math.acos(v)
        elif code == 7:
            out[i] = math.asin(v)
        elif code == 8:
            out[i] = math.sinh(v)
        elif code == 9:
            out[i] = math.cosh(v)
        elif code == 10:
            out[i] = math.tanh(v)
        elif code == 11:
            out[i] = math.expm1(v)
        else:
            out[i] = math.log1p(v)
    return out


@numba.njit(cache=True, fastmath=False)
def _compiled_pow_atan2(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    out = np.empty(2 * x.shape[0])
    for i in range(x.shape[0]):
        out[2 * i] = math.pow(1.0 + abs(x[i]) * 3.0, y[i] * 8.0)
        out[2 * i + 1] = math.atan2(x[i], y[i] + 0.5)
    return out


def _version(dist: str) -> str:
    try:
        return metadata.version(dist)
    except metadata.PackageNotFoundError:
        return "absent"


@functools.cache  # a process's environment does not change: computed once, whoever asks
def fingerprint() -> str:
    """16 hex digits naming this process's floating-point environment (see the module doc);
    ~20 ms the first time once numba's cache holds the compiled loops."""
    h = hashlib.sha256()
    h.update("|".join((platform.machine(), platform.python_version(), np.__version__,
                       numba.__version__, _version("pybullet"))).encode())
    u = inputs()
    for code, (name, fm, fnp) in enumerate(_FUNCS):
        x = _domain(name, u)
        h.update(name.encode())
        h.update(np.array([fm(float(v)) for v in x]).tobytes())
        h.update(_compiled(code, x).tobytes())
        h.update(fnp(x).tobytes())
    y = u[::-1].copy()
    h.update(np.array([math.pow(1.0 + abs(a) * 3.0, b * 8.0) for a, b in zip(u, y)]).tobytes())
    h.update(np.array([math.atan2(a, b + 0.5) for a, b in zip(u, y)]).tobytes())
    h.update(_compiled_pow_atan2(u, y).tobytes())
    h.update(np.power(1.0 + np.abs(u) * 3.0, y * 8.0).tobytes())
    h.update(np.arctan2(u, y + 0.5).tobytes())
    return h.hexdigest()[:16]


if __name__ == "__main__":  # `python -m model.numerics`: this environment's digest
    print(fingerprint())
