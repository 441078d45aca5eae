"""What every optimization problem offers the job server: its shape, and evaluations of x.

The coordinator uses only ``ProblemSpec`` (sizes, bounds, start point); a worker calls
``Problem.evaluate`` / ``Problem.evaluate_perturbed``. Expected outcomes (a fall, a diverged
simulation) are fields of ``Evaluation``, never exceptions.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Mapping, Protocol

import numpy as np


@dataclass(frozen=True)
class ProblemSpec:
    """Shape of a problem: n variables in [lower, upper], n_eq equalities c(x) = 0 and
    n_ineq inequalities g(x) >= 0.

    ``digest`` identifies the problem and its config exactly (sha256 hex), so a worker can
    cache a built problem and refuse a job whose digest differs from what it built.
    """

    name: str
    n: int
    n_eq: int
    n_ineq: int
    lower: np.ndarray  # (n,)
    upper: np.ndarray  # (n,)
    x0: np.ndarray  # (n,) default start point
    digest: str
    variable_names: tuple[str, ...] = ()
    eq_names: tuple[str, ...] = ()
    ineq_names: tuple[str, ...] = ()
    # Least-squares part of the cost (optional): cost = rest(x) + res_weight * r(x)^T r(x)
    # with r (n_res,) returned in Evaluation.res, so an optimizer can build a Gauss-Newton
    # Hessian 2 res_weight J_r^T J_r from the finite differences it already computes.
    n_res: int = 0
    res_weight: float = 0.0
    res_names: tuple[str, ...] = ()
    # Tolerance of each equality (optional, shape (n_eq,), problem units, > 0): the optimizer
    # counts a point as feasible for convergence when every |c_i| <= eq_tol[i]. Empty: every
    # equality uses the optimizer's tol_feasibility (the rule before eq_tol existed).
    eq_tol: np.ndarray = field(default_factory=lambda: np.zeros(0))


@dataclass(frozen=True)
class Evaluation:
    """One evaluation of a problem at x.

    cost: objective value (problem units; gait: J/m + ligament penalty).
    eq: (n_eq,) equality residuals, zero when satisfied.
    ineq: (n_ineq,) inequality values, feasible when >= 0.
    ok: False when no usable value could be computed (e.g. NaN from a diverged simulation);
        cost/eq/ineq are then NaN-free placeholders and must not be used.
    reason: "" when fine, otherwise a short machine-readable word plus detail ("diverged: ...").
    info: extra named scalars (gait: metabolic terms, distance_m, speed_m_s, fell as 0/1...).
    res: (n_res,) least-squares residuals whose weighted sum of squares is part of cost
        (ProblemSpec.res_weight); empty for problems without one.
    """

    cost: float
    eq: np.ndarray
    ineq: np.ndarray
    ok: bool = True
    reason: str = ""
    info: Mapping[str, float] = field(default_factory=dict)
    res: np.ndarray = field(default_factory=lambda: np.zeros(0))


def perturb(x: np.ndarray, index: int, step: float) -> np.ndarray:
    """x with x[index] replaced by x[index] + step: the one definition of a perturbed point,
    used by the optimizer, the worker and the tests, so all of them get the same bits."""
    xp = np.array(x, dtype=np.float64, copy=True)
    xp[index] = xp[index] + step
    return xp


def value_error(sizes: Any, cost: float, eq, ineq, res, ok: bool = True,
                finite: bool = False) -> tuple[str, str]:
    """Why these values cannot be an evaluation of a problem of these ``sizes`` (anything with
    n_eq, n_ineq, n_res: a ProblemSpec, the optimizer's state), as (field, what is wrong), or
    ("", "") when they can: eq must be (n_eq,) and ineq (n_ineq,); an ok
    evaluation's res must be (n_res,) and every number of it finite (field "values"); a failed
    one (ok False) carries placeholders, whose sizes alone are checked. The one rule the worker
    (its problem's answers), the job server (answers off the wire) and the optimizer (what it
    is told) apply, each wording the refusal for its side. finite=True: the numbers are known
    to be finite already (decoded by protocol.codec, which refuses any other), so only the
    sizes are checked."""
    # (np.asarray only where a value is not a float64 array already, ndarray.all rather than
    # np.all, and no finiteness test the codec made already: the job server runs this on
    # every result it takes, where it was ~18 us of ~110 us per result)
    eq, ineq = _f64(eq), _f64(ineq)
    if eq.shape != (sizes.n_eq,):
        return "eq", f"shape {eq.shape}, the problem has n_eq={sizes.n_eq}"
    if ineq.shape != (sizes.n_ineq,):
        return "ineq", f"shape {ineq.shape}, the problem has n_ineq={sizes.n_ineq}"
    if not ok:
        return "", ""
    res = _f64(res)
    if res.shape != (sizes.n_res,):
        return "res", f"shape {res.shape}, the problem has n_res={sizes.n_res}"
    if finite:
        return "", ""
    if not (math.isfinite(cost) and np.isfinite(eq).all() and np.isfinite(ineq).all()
            and np.isfinite(res).all()):
        return "values", "non-finite value in an ok result"
    return "", ""


def _f64(a) -> np.ndarray:
    return a if type(a) is np.ndarray and a.dtype == np.float64 else np.asarray(a, dtype=np.float64)


def failed(spec: ProblemSpec, reason: str, info: Mapping[str, float] | None = None) -> Evaluation:
    """An Evaluation meaning "no usable value": finite placeholders, ok=False."""
    return Evaluation(cost=0.0, eq=np.zeros(spec.n_eq), ineq=np.zeros(spec.n_ineq),
                      ok=False, reason=reason, info=dict(info or {}), res=np.zeros(spec.n_res))


class Problem(Protocol):
    """A problem a worker can evaluate. Implementations must be deterministic: the same x
    gives bitwise the same Evaluation, in any process."""

    spec: ProblemSpec

    def evaluate(self, x: np.ndarray) -> Evaluation:
        """Evaluate at x, shape (n,)."""
        ...

    def nominal(self, x: np.ndarray) -> Any:
        """Prepare for perturbations of base point x (e.g. simulate it and keep snapshots).
        Returns an opaque cache object that ``evaluate_perturbed`` takes."""
        ...

    def evaluate_perturbed(self, nominal: Any, index: int, step: float) -> Evaluation:
        """Evaluate at ``perturb(x, index, step)``; bitwise equal to ``evaluate`` there."""
        ...
