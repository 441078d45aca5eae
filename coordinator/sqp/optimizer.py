"""SQP optimizer as ask/tell over one explicit, immutable state value.

Problem:  min f(x)  s.t.  c(x) = 0 (n_eq),  g(x) >= 0 (n_ineq),  lower <= x <= upper.

Method (Nocedal & Wright, Numerical Optimization 2006, chapter 18, "line-search SQP"):
* Lagrangian L = f - lam_eq^T c - lam_ineq^T g (lam_ineq >= 0);
* B ~ Hessian of L by damped BFGS (Powell 1978, "A fast algorithm for nonlinearly constrained
  optimization calculations"; N&W procedure 18.2), first update scaled by y^T y / s^T y;
* QP subproblem in elastic (S-l1-QP, Fletcher 1985) form, always feasible:
      min grad^T d + 1/2 d^T B d + nu (sum v + sum w + sum t)
      s.t. c + Jc d = v - w,  g + Jg d + t >= 0,  lower - x <= d <= upper - x,  v, w, t >= 0
  solved by the interior-point method of ``qp.py``; nu grows x10 while the elastic
  variables are needed (up to ``penalty_max_increases`` times);
* L1 merit phi = f + nu (||c||_1 + ||max(0, -g)||_1) with an Armijo test
  phi(x + alpha d) <= phi(x) + armijo * alpha * D, D = grad^T d - nu (viol_1(x) - viol_1 of the
  linearisation at d) (N&W eq. 18.29); trial points for all alphas of a round are requested in
  ONE batch, the first acceptable one in the configured order wins; when the full step is
  rejected, one second-order-corrected point (N&W algorithm 18.3) is requested first (state
  phase "soc", a one-point batch of phase "line_search"), which avoids the Maratos effect;
* optional box trust region on |d_i|, at most ``max_step`` (0 = off): quartered when a line
  search fails even after a B reset (instead of stopping), doubled back after a full step;
* gradients by forward (optionally central) differences, one request per variable, each point
  built by ``model.api.perturb`` so the worker computes the very same bits.

This module is ``init / ask / tell / result / summary`` (and ``extend``: a larger max_iterations); the phase handlers behind ``tell``
are by concern in this package: fd.py (the gradient phase), bfgs.py (the QP's Hessian),
direction.py (the QP step), line_search.py (trial points, acceptance, second-order
correction), convergence.py (when a run ends, and the success rule); config.py holds the
settings, types.py the values (state, batches, results), state.py the primitives they share.

The state is a frozen dataclass of read-only float64/int64/bool arrays and scalars: ``ask`` and
``tell`` never modify it; ``tell`` returns a new one. No randomness is used anywhere.
"""
from __future__ import annotations

import math
from typing import Sequence

import numpy as np

from model.api import ProblemSpec, value_error

from . import poll, restoration
from .convergence import extend, stationarity
from .fd import fd_fresh, gradient_plan, tell_gradient
from .line_search import accept, alphas, line_search_failed, soc_point, tell_line_search, tell_soc, trial_point
from .qp import blas_single_thread
from .state import feas_ratio, feasible, max_violation, ro
from .types import Batch, EvalResult, OptConfig, OptResult, OptState, Phase, Request, Status

__all__ = ["init", "ask", "tell", "result", "summary", "stationarity", "extend"]


def init(spec: ProblemSpec, config: OptConfig = OptConfig(), x0: np.ndarray | None = None) -> OptState:
    """The state before any evaluation; x0 (default ``spec.x0``) is clipped into the bounds."""
    config.validate()
    n, me, mi = int(spec.n), int(spec.n_eq), int(spec.n_ineq)
    lower = np.asarray(spec.lower, dtype=np.float64)
    upper = np.asarray(spec.upper, dtype=np.float64)
    if lower.shape != (n,) or upper.shape != (n,):
        raise ValueError(f"{spec.name}: bounds must have shape ({n},), got {lower.shape}, {upper.shape}")
    if np.any(~(lower < upper)):
        bad = np.flatnonzero(~(lower < upper))[:5].tolist()
        raise ValueError(f"{spec.name}: lower < upper required for every variable; violated at {bad}")
    x = np.asarray(spec.x0 if x0 is None else x0, dtype=np.float64)
    if x.shape != (n,) or not np.all(np.isfinite(x)):
        raise ValueError(f"{spec.name}: x0 must be finite with shape ({n},), got shape {x.shape}")
    x = np.clip(x, lower, upper)
    z = np.zeros
    nr = int(getattr(spec, "n_res", 0))
    wr = float(getattr(spec, "res_weight", 0.0))
    if nr < 0 or not (wr >= 0 and math.isfinite(wr)):
        raise ValueError(f"{spec.name}: n_res must be >= 0 and res_weight finite >= 0")
    gn = config.hessian == "gauss_newton"
    eq_tol = np.asarray(getattr(spec, "eq_tol", np.zeros(0)), dtype=np.float64).reshape(-1)
    if eq_tol.size and (eq_tol.shape != (me,) or not np.all((eq_tol > 0) & np.isfinite(eq_tol))):
        raise ValueError(f"{spec.name}: eq_tol must be empty or positive finite with shape "
                         f"({me},), got shape {eq_tol.shape}")
    return OptState(
        config=config, problem=spec.name, problem_digest=spec.digest, n=n, n_eq=me, n_ineq=mi,
        lower=ro(lower), upper=ro(upper), iteration=0, batch_seq=0, phase=Phase.GRADIENT,
        status=Status.RUNNING, reason="", message="", x=ro(x), have_base=False, f=0.0,
        c=ro(z(me)), g=ro(z(mi)), grad=ro(z(n)), jac_eq=ro(z((me, n))), jac_ineq=ro(z((mi, n))),
        B=ro(z((n, n)) if gn else config.hessian_initial * np.eye(n)), bfgs_updates=0, b_reset=False,
        radius=float(config.max_step), lam_eq=ro(z(me)), lam_ineq=ro(z(mi)), penalty=float(config.penalty_initial),
        have_prev=False, s_prev=ro(z(n)), lag_grad_prev=ro(z(n)),
        **fd_fresh(n, me, mi, nr),
        d=ro(z(n)), soc_d=ro(z(n)), fb_have=False, fb_alpha=0.0, fb_x=ro(x), fb_f=0.0,
        fb_c=ro(z(me)), fb_g=ro(z(mi)), soc_tried=0, soc_accepted=0, merit0=0.0, dmerit=0.0, ls_round=0, evaluations=0, failed_evaluations=0,
        qp_iterations=0, kkt_optimality=math.inf, kkt_feasibility=math.inf, last_step_norm=0.0,
        last_alpha=0.0, have_best=False, best_x=ro(x), best_cost=math.inf, best_violation=math.inf,
        history=ro(z((0, 5))), n_res=nr, res_weight=wr, r=ro(z(nr)), jac_res=ro(z((nr, n))),
        fb_r=ro(z(nr)), lm=float(config.lm_initial), eq_tol=ro(eq_tol), history_feas=ro(z(0)),
        best_feas=math.inf, stall_range=math.nan, broyden_count=0, lam_prev_eq=ro(z(me)), lam_prev_ineq=ro(z(mi)),
        rs_alpha=ro(z(0)), rs_x=ro(z((0, n))), rs_f=ro(z(0)), rs_c=ro(z((0, me))),
        rs_g=ro(z((0, mi))), rs_r=ro(z((0, nr))), rs_step=0, repairs=0,
        poll_gain=math.nan, fd_since_full=-1,
        fd_col_held=ro(z(n, bool), bool), stopped_phase="")


def ask(state: OptState) -> Batch | None:
    """The evaluations needed next (None once the run has ended). Pure and deterministic; on
    one BLAS thread like ``tell``, which rebuilds this batch to pair the results with it (a
    trial point corrected by lstsq, restoration.points, must come out the same bits in both)."""
    with blas_single_thread():
        return _ask(state)


def _ask(state: OptState) -> Batch | None:
    if state.status != Status.RUNNING:
        return None
    reqs: list[Request] = []
    if state.phase == Phase.GRADIENT:
        if not state.have_base:
            reqs.append(Request(index=0, kind="base"))
        for i, sp, sm in gradient_plan(state):
            reqs.append(Request(index=len(reqs), kind="perturb", var=i, step=sp))
            if sm is not None:
                reqs.append(Request(index=len(reqs), kind="perturb", var=i, step=sm))
    elif state.phase == Phase.LINE_SEARCH:
        for a in alphas(state.config, state.ls_round):
            reqs.append(Request(index=len(reqs), kind="point", x=ro(trial_point(state, a))))
    elif state.phase == Phase.SOC:
        reqs.append(Request(index=0, kind="point", x=ro(soc_point(state))))
    elif state.phase == Phase.POLL:
        for var, step, p in poll.plan(state):
            reqs.append(Request(index=len(reqs), kind="perturb", var=var, step=step) if p is None
                        else Request(index=len(reqs), kind="point", x=ro(p)))
    elif state.phase == Phase.RESTORE:
        for p in restoration.points(state):
            reqs.append(Request(index=len(reqs), kind="point", x=ro(p)))
    else:
        return None
    phase = "gradient" if state.phase == Phase.GRADIENT else "line_search"
    return Batch(iteration=state.iteration, phase=phase, base_x=state.x,
                 requests=tuple(reqs), seq=state.batch_seq)


def _usable(r: EvalResult, st: OptState, where: str) -> tuple[bool, str]:
    """(True, "") for a result the phase handlers may use, else (False, why): a failed
    evaluation, or values that do not fit the problem (a worker that evaluated another one:
    its numbers are unusable, not a crash), by ``model.api.value_error``."""
    if not isinstance(r, EvalResult):
        raise TypeError(f"{where}: expected EvalResult, got {type(r).__name__}")
    if not r.ok:
        return False, r.reason or "failed"
    field, why = value_error(st, r.cost, r.eq, r.ineq, r.res)
    if field == "values":
        return False, why
    if field:
        return False, f"shape mismatch: {field} {why}"
    return True, ""


def tell(state: OptState, results: Sequence[EvalResult]) -> OptState:
    """The state after the results of ``ask(state)`` (in request-index order) are known.
    Linear algebra runs on one BLAS thread (``qp.blas_single_thread``) so the bits do not
    depend on the machine's core count."""
    with blas_single_thread():
        return _tell(state, results)


def _tell(state: OptState, results: Sequence[EvalResult]) -> OptState:
    batch = ask(state)
    if batch is None:
        raise ValueError(f"tell: the run has ended (status {state.status}); nothing was asked")
    results = list(results)
    if len(results) != len(batch.requests):
        raise ValueError(f"tell: batch {batch.seq} (iteration {batch.iteration}, {batch.phase}) has "
                         f"{len(batch.requests)} requests but {len(results)} results were given")
    usable = [_usable(r, state, f"tell: result {k}") for k, r in enumerate(results)]
    nfail = sum(1 for u in usable if not u[0])
    common = dict(batch_seq=state.batch_seq + 1, evaluations=state.evaluations + len(results),
                  failed_evaluations=state.failed_evaluations + nfail)
    if state.phase == Phase.GRADIENT:
        return tell_gradient(state, batch, results, usable, common)
    if state.phase == Phase.SOC:
        return tell_soc(state, batch, results, usable, common)
    if state.phase == Phase.POLL:
        return poll.tell(state, batch, results, usable, common, accept)
    if state.phase == Phase.RESTORE:
        return restoration.tell(state, batch, results, usable, common, accept, line_search_failed)
    return tell_line_search(state, batch, results, usable, common)


def result(state: OptState) -> OptResult:
    """The outcome so far (final once ``ask`` returns None). x is the final iterate (best_x is
    reported beside it); success is judged at that x: feasible there AND a stationarity test
    passed; a run stopped for any other reason (max_iterations, line search...) never succeeds."""
    have = state.have_base
    ratio = feas_ratio(state, state.c, state.g) if have else math.nan
    is_feasible = bool(have and feasible(state, state.c, state.g))
    test, value, limit = stationarity(state)
    passed = bool(test) and value <= limit
    return OptResult(
        x=state.x, cost=state.f if have else math.nan,
        max_violation=max_violation(state.c, state.g) if have else math.nan,
        success=state.status == Status.CONVERGED and is_feasible and passed, status=state.status,
        reason=state.reason,
        message=state.message, iterations=state.iteration, evaluations=state.evaluations,
        eq=state.c, ineq=state.g, kkt_optimality=state.kkt_optimality, best_x=state.best_x,
        best_cost=state.best_cost, best_violation=state.best_violation,
        feasibility_ratio=ratio, feasible=is_feasible, stationarity_test=test if passed else "",
        stationarity_value=value, stationarity_limit=limit)


def _num(v: float) -> float | None:
    return float(v) if math.isfinite(v) else None


def summary(state: OptState) -> dict:
    """JSON-able figures for status displays (None where not known yet)."""
    have = state.have_base
    return {
        "iteration": state.iteration, "phase": state.phase, "status": state.status,
        "reason": state.reason, "message": state.message,
        "cost": _num(state.f) if have else None,
        "max_violation": _num(max_violation(state.c, state.g)) if have else None,
        "step": state.last_step_norm, "step_norm": state.last_step_norm, "alpha": state.last_alpha,
        "best_cost": _num(state.best_cost), "best_violation": _num(state.best_violation),
        "kkt_optimality": _num(state.kkt_optimality), "penalty": state.penalty,
        "evaluations": state.evaluations, "failed_evaluations": state.failed_evaluations,
        "batch_seq": state.batch_seq, "line_search_round": state.ls_round,
        "hessian": state.config.hessian,
        "lm": state.lm if state.config.hessian == "gauss_newton" else None,
        "residual_ss": float(state.r @ state.r) if have and state.n_res else None,
        "feasibility_ratio": _num(feas_ratio(state, state.c, state.g)) if have else None,
        "stall_range": _num(state.stall_range),
    }
