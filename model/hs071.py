"""Hock-Schittkowski problem 71: the analytic test problem that exercises the job server.

min x1 x4 (x1 + x2 + x3) + x3
s.t. x1 x2 x3 x4 >= 25,  x1^2 + x2^2 + x3^2 + x4^2 = 40,  1 <= xi <= 5.
Known optimum f* = 17.0140173 at x* = (1, 4.7430, 3.8211, 1.3794)
(Hock & Schittkowski 1981, Test Examples for Nonlinear Programming Codes, problem 71).
Start point x0 = (1, 5, 5, 1) from the same source.
"""
from __future__ import annotations

import hashlib
import json
import time
from dataclasses import dataclass, field

import numpy as np

from .api import Evaluation, ProblemSpec, perturb
from .configtools import ConfigError, doc

F_STAR = 17.0140173
X_STAR = (1.0, 4.7430, 3.8211, 1.3794)


@dataclass(frozen=True)
class HS071Config:
    """Config of the analytic problem (TOML section [hs071])."""

    eval_delay_s: float = field(default=0.0, metadata=doc(
        "artificial wall-clock delay per evaluation, s (default 0), so a run can be watched"))

    def validate(self) -> None:
        if not 0.0 <= self.eval_delay_s <= 3600.0:
            raise ConfigError(f"eval_delay_s must be in [0, 3600] s, got {self.eval_delay_s}")


class HS071:
    """The analytic problem; ``evaluate`` optionally sleeps ``eval_delay_s`` (wall clock only,
    the numbers never depend on it)."""

    def __init__(self, config: HS071Config = HS071Config()):
        self.config = config
        # The delay is deliberately left out of the digest: it changes timing, not numbers.
        digest = hashlib.sha256(json.dumps({"problem": "hs071", "v": 1}).encode()).hexdigest()
        self.spec = ProblemSpec(
            name="hs071", n=4, n_eq=1, n_ineq=1,
            lower=np.full(4, 1.0), upper=np.full(4, 5.0),
            x0=np.array([1.0, 5.0, 5.0, 1.0]), digest=digest,
            variable_names=("x1", "x2", "x3", "x4"),
            eq_names=("sum_squares_minus_40",), ineq_names=("product_minus_25",))

    def evaluate(self, x: np.ndarray) -> Evaluation:
        x = np.asarray(x, dtype=np.float64)
        if x.shape != (4,):
            raise ValueError(f"hs071: x must have shape (4,), got {x.shape}")
        if self.config.eval_delay_s > 0:
            time.sleep(self.config.eval_delay_s)
        x1, x2, x3, x4 = (float(v) for v in x)
        f = x1 * x4 * (x1 + x2 + x3) + x3
        eq = np.array([x1 * x1 + x2 * x2 + x3 * x3 + x4 * x4 - 40.0])
        ineq = np.array([x1 * x2 * x3 * x4 - 25.0])
        return Evaluation(cost=f, eq=eq, ineq=ineq)

    def nominal(self, x: np.ndarray) -> np.ndarray:
        return np.array(x, dtype=np.float64, copy=True)

    def evaluate_perturbed(self, nominal: np.ndarray, index: int, step: float) -> Evaluation:
        return self.evaluate(perturb(nominal, index, step))
