"""A small constrained least-squares problem with a known answer, for the Gauss-Newton option.

min  w * sum_i s_i^2 (x_i - t_i)^2  (residuals r_i = s_i (x_i - t_i), ProblemSpec.res_weight = w)
s.t. sum_i x_i^2 - 1 = 0,  -5 <= x_i <= 5

Scales s_i = 10^(spread (2 i / (n - 1) - 1)) make the curvature span 10^(4 spread) (an
ill-conditioned least squares, where a Hessian built from the residuals pays off); spread = 0
gives the isotropic case, whose answer is the point of the unit sphere nearest to t:
x* = t / |t|, f* = w (|t| - 1)^2. In general (Lagrange: w s_i^2 (x_i - t_i) = lam x_i)
x_i = w s_i^2 t_i / (w s_i^2 - lam) with the one lam < 0 that puts x on the sphere, found by
bisection to machine precision. Targets t_i proportional to 1 + i / n (i = 0..n-1)
with |t| = 1.2, so the residuals do not vanish at the answer: the Lagrangian Hessian
2 (w - lam) I differs from the Gauss-Newton part 2 w I, which is what the optional BFGS of the
rest has to learn. Start x0 = (1, 0, 0, ...): on the sphere, far from the answer.
"""
from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field

import numpy as np

from .api import Evaluation, ProblemSpec, perturb
from .configtools import ConfigError, doc


@dataclass(frozen=True)
class LsqConfig:
    """Config of the sphere least-squares problem (TOML section [lsq_sphere])."""

    n: int = field(default=20, metadata=doc("number of variables, count (default 20)"))
    weight: float = field(default=1.0, metadata=doc("weight w of the sum of squares, 1 (default 1)"))
    spread: float = field(default=0.0, metadata=doc(
        "decades (each way) of the residual scales s_i, 1 (default 0: all s_i = 1)"))

    def validate(self) -> None:
        if not 2 <= self.n <= 2000:
            raise ConfigError(f"n must be in [2, 2000], got {self.n}")
        if not self.weight > 0:
            raise ConfigError(f"weight must be > 0, got {self.weight}")
        if not 0.0 <= self.spread <= 4.0:
            raise ConfigError(f"spread must be in [0, 4], got {self.spread}")


#: |t|: the answer's residuals are small but not zero (a "small-residual" problem, the case
#: Gauss-Newton is made for: the Lagrangian Hessian is 2 w S^2 + 2 |lam| I with |lam| ~ 0.2 w).
TARGET_NORM = 1.2


def targets(n: int) -> np.ndarray:
    t = 1.0 + np.arange(n) / n
    return t * (TARGET_NORM / np.linalg.norm(t))


class LsqSphere:
    """The problem above; evaluations return the residuals in ``Evaluation.res``."""

    def __init__(self, config: LsqConfig = LsqConfig()):
        config.validate()
        self.config = config
        n = config.n
        self.t = targets(n)
        self.s = 10.0 ** (config.spread * (2.0 * np.arange(n) / (n - 1) - 1.0))
        digest = hashlib.sha256(json.dumps({"problem": "lsq_sphere", "n": n, "w": config.weight.hex(),
                                            "spread": config.spread.hex(), "v": 1}).encode()).hexdigest()
        x0 = np.zeros(n)
        x0[0] = 1.0
        self.spec = ProblemSpec(
            name="lsq_sphere", n=n, n_eq=1, n_ineq=0, lower=np.full(n, -5.0),
            upper=np.full(n, 5.0), x0=x0, digest=digest, eq_names=("sum_squares_minus_1",),
            n_res=n, res_weight=float(config.weight),
            res_names=tuple(f"x{i}_minus_t{i}" for i in range(n)))

    def solution(self) -> tuple[np.ndarray, float]:
        """(x*, f*) of the module doc."""
        w, s2, t = self.config.weight, self.s ** 2, self.t
        if self.config.spread == 0.0:
            nt = float(np.linalg.norm(t))
            return t / nt, w * (nt - 1.0) ** 2
        x_of = lambda lam: w * s2 * t / (w * s2 - lam)
        lo, hi = -1.0, 0.0  # |x(0)| = |t| > 1; widen lo until |x(lo)| < 1
        while float(x_of(lo) @ x_of(lo)) >= 1.0:
            lo *= 2.0
        for _ in range(200):
            mid = 0.5 * (lo + hi)
            if mid in (lo, hi):
                break
            if float(x_of(mid) @ x_of(mid)) > 1.0:
                hi = mid
            else:
                lo = mid
        x = x_of(0.5 * (lo + hi))
        return x, w * float((self.s * (x - t)) @ (self.s * (x - t)))

    def evaluate(self, x: np.ndarray) -> Evaluation:
        x = np.asarray(x, dtype=np.float64)
        if x.shape != (self.spec.n,):
            raise ValueError(f"lsq_sphere: x must have shape ({self.spec.n},), got {x.shape}")
        r = self.s * (x - self.t)
        return Evaluation(cost=self.config.weight * float(r @ r), eq=np.array([float(x @ x) - 1.0]),
                          ineq=np.zeros(0), res=r)

    def nominal(self, x: np.ndarray) -> np.ndarray:
        return np.array(x, dtype=np.float64, copy=True)

    def evaluate_perturbed(self, nominal: np.ndarray, index: int, step: float) -> Evaluation:
        return self.evaluate(perturb(nominal, index, step))
