"""SQP optimizer as ask/tell over one explicit, immutable state value.

Problem:  min f(x)  s.t.  c(x) = 0 (n_eq),  g(x) >= 0 (n_ineq),  lower <= x <= upper.

Method (Nocedal & Wright, Numerical Optimization 2006, chapter 18, "line-search SQP"):
* Lagrangian L = f - lam_eq^T c - lam_ineq^T g (lam_ineq >= 0);
* B ~ Hessian of L by damped BFGS (Powell 1978, "A fast algorithm for nonlinearly constrained
  optimization calculations"; N&W procedure 18.2), first update scaled by y^T y / s^T y;
* QP subproblem in elastic (S-l1-QP, Fletcher 1985) form, always feasible:
      min grad^T d + 1/2 d^T B d + nu (sum v + sum w + sum t)
      s.t. c + Jc d = v - w,  g + Jg d + t >= 0,  lower - x <= d <= upper - x,  v, w, t >= 0
  solved by the interior-point method of ``coordinator.qp``; nu grows x10 while the elastic
  variables are needed (up to ``penalty_max_increases`` times);
* L1 merit phi = f + nu (||c||_1 + ||max(0, -g)||_1) with an Armijo test
  phi(x + alpha d) <= phi(x) + armijo * alpha * D, D = grad^T d - nu (viol_1(x) - viol_1 of the
  linearisation at d) (N&W eq. 18.29); trial points for all alphas of a round are requested in
  ONE batch, the first acceptable one in the configured order wins; when the full step is
  rejected, one second-order-corrected point (N&W algorithm 18.3) is requested first (state
  phase "soc", a one-point batch of phase "line_search"), which avoids the Maratos effect;
* optional box trust region ``max_step`` on |d_i| (0 = off);
* gradients by forward (optionally central) differences, one request per variable, each point
  built by ``model.api.perturb`` so the worker computes the very same bits.

The state is a frozen dataclass of read-only float64/int64/bool arrays and scalars: ``ask`` and
``tell`` never modify it; ``tell`` returns a new one. No randomness is used anywhere.
"""
from __future__ import annotations

import dataclasses
import hashlib
import math
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np

from model.api import Evaluation, ProblemSpec, perturb
from model.configtools import ConfigError, doc

from .qp import blas_single_thread, solve_qp

PHASES = ("gradient", "line_search", "soc", "done")
STATUSES = ("running", "converged", "stopped", "failed")


# --------------------------------------------------------------------------------- config
@dataclass(frozen=True)
class OptConfig:
    """SQP settings (TOML section [optimizer])."""

    max_iterations: int = field(default=50, metadata=doc(
        "maximum number of accepted SQP steps, count (default 50)"))
    fd_step: float = field(default=1e-4, metadata=doc(
        "finite-difference step h, units of x (default 1e-4); -h where x + h > upper"))
    central: bool = field(default=False, metadata=doc(
        "central differences (2 evaluations per variable) instead of forward (default false)"))
    fd_max_retries: int = field(default=3, metadata=doc(
        "retries of a failed perturbation with steps -h, h/10, -h/10, count (default 3)"))
    tol_optimality: float = field(default=1e-6, metadata=doc(
        "KKT tolerance: max |projected Lagrangian gradient| and |lam_ineq g|, cost units (default 1e-6)"))
    tol_feasibility: float = field(default=1e-6, metadata=doc(
        "max |c| and max(0, -g) at a solution, constraint units (default 1e-6)"))
    tol_step: float = field(default=1e-12, metadata=doc(
        "stop when the QP step max|d| <= tol_step (1 + max|x|), units of x (default 1e-12)"))
    active_bound_tol: float = field(default=1e-9, metadata=doc(
        "x_i within this of a bound counts as on it for the KKT test, units of x (default 1e-9)"))
    max_step: float = field(default=0.0, metadata=doc(
        "largest |d_i| of a QP step (a box trust region), units of x; 0 = no limit (default 0)"))
    line_search_alphas: tuple[float, ...] = field(default=(1.0, 0.5, 0.25, 0.125), metadata=doc(
        "step lengths tried in parallel in one batch, first acceptable wins (default 1, 0.5, 0.25, 0.125)"))
    line_search_rounds: int = field(default=2, metadata=doc(
        "batches per line search; each further round scales the alphas by alphas[-1]/2 (default 2)"))
    second_order_correction: bool = field(default=True, metadata=doc(
        "when the full step fails the merit test, try one second-order-corrected point first "
        "(one extra evaluation; N&W algorithm 18.3) (default true)"))
    armijo: float = field(default=1e-4, metadata=doc(
        "sufficient-decrease fraction of the merit's directional derivative, 1 (default 1e-4)"))
    bfgs_damping: float = field(default=0.2, metadata=doc(
        "Powell damping threshold theta: damp when s^T y < theta s^T B s, 1 (default 0.2)"))
    hessian_initial: float = field(default=1.0, metadata=doc(
        "initial B = hessian_initial * I, cost units per x unit squared (default 1)"))
    penalty_initial: float = field(default=10.0, metadata=doc(
        "initial L1 merit / elastic penalty nu, cost units per constraint unit (default 10)"))
    penalty_max_increases: int = field(default=4, metadata=doc(
        "x10 increases of nu per QP while elastic variables are needed, count (default 4)"))
    qp_tol: float = field(default=1e-10, metadata=doc(
        "relative tolerance of the interior-point QP solver, 1 (default 1e-10)"))
    qp_max_iterations: int = field(default=200, metadata=doc(
        "iteration limit of the QP solver, count (default 200)"))

    def validate(self) -> None:
        if self.max_iterations < 0:
            raise ConfigError(f"max_iterations must be >= 0, got {self.max_iterations}")
        for name in ("fd_step", "tol_optimality", "tol_feasibility", "hessian_initial",
                     "penalty_initial", "qp_tol"):
            v = getattr(self, name)
            if not (v > 0 and math.isfinite(v)):
                raise ConfigError(f"{name} must be a positive finite number, got {v}")
        if self.tol_step < 0 or self.active_bound_tol < 0 or self.max_step < 0:
            raise ConfigError("tol_step, active_bound_tol and max_step must be >= 0")
        a = self.line_search_alphas
        if not a or any(not (0 < x <= 1) for x in a) or any(a[i] <= a[i + 1] for i in range(len(a) - 1)):
            raise ConfigError(f"line_search_alphas must be decreasing values in (0, 1], got {a}")
        if self.line_search_rounds < 1:
            raise ConfigError(f"line_search_rounds must be >= 1, got {self.line_search_rounds}")
        if not 0 < self.armijo < 0.5:
            raise ConfigError(f"armijo must be in (0, 0.5), got {self.armijo}")
        if not 0 < self.bfgs_damping < 1:
            raise ConfigError(f"bfgs_damping must be in (0, 1), got {self.bfgs_damping}")
        if not 0 <= self.fd_max_retries <= 3:
            raise ConfigError(f"fd_max_retries must be in 0..3, got {self.fd_max_retries}")
        if self.penalty_max_increases < 0 or self.qp_max_iterations < 1:
            raise ConfigError("penalty_max_increases must be >= 0 and qp_max_iterations >= 1")


# ------------------------------------------------------------------------ batch messages
@dataclass(frozen=True, eq=False)
class Request:
    """One evaluation wanted. kind "base": x = Batch.base_x; "perturb": x =
    ``perturb(base_x, var, step)``; "point": x given (line-search trial point)."""

    index: int
    kind: str
    var: int = -1
    step: float = 0.0
    x: np.ndarray | None = None

    def point(self, base_x: np.ndarray) -> np.ndarray:
        """The x this request evaluates, shape (n,)."""
        if self.kind == "base":
            return np.array(base_x, dtype=np.float64, copy=True)
        if self.kind == "perturb":
            return perturb(base_x, self.var, self.step)
        return np.array(self.x, dtype=np.float64, copy=True)


@dataclass(frozen=True, eq=False)
class Batch:
    """Evaluations the optimizer needs before it can move on. phase: "gradient" (one "base"
    request when f(x) is not known yet, then "perturb" requests) or "line_search" ("point"
    requests); ``seq`` counts batches in the run (unique per batch)."""

    iteration: int
    phase: str
    base_x: np.ndarray
    requests: tuple[Request, ...]
    seq: int = 0

    def key(self) -> str:
        """sha256 hex identifying this batch exactly (iteration, phase, seq, base x, requests)."""
        return batch_key(self)


def batch_key(batch: Batch) -> str:
    """sha256 hex over everything that defines ``batch``; two batches share a key only when
    they request the same evaluations at the same point of the run."""
    h = hashlib.sha256()
    h.update(f"gaitopt-batch-v1|{batch.iteration}|{batch.phase}|{batch.seq}|".encode())
    h.update(np.ascontiguousarray(batch.base_x, dtype="<f8").tobytes())
    for r in batch.requests:
        h.update(f"|{r.index}|{r.kind}|{r.var}|{float(r.step).hex()}|".encode())
        if r.x is not None:
            h.update(np.ascontiguousarray(r.x, dtype="<f8").tobytes())
    return h.hexdigest()


@dataclass(frozen=True, eq=False)
class EvalResult:
    """One evaluation's answer: cost, eq (n_eq,), ineq (n_ineq,); ok False means unusable."""

    cost: float
    eq: np.ndarray
    ineq: np.ndarray
    ok: bool = True
    reason: str = ""

    def __post_init__(self):
        object.__setattr__(self, "cost", float(self.cost))
        object.__setattr__(self, "eq", np.asarray(self.eq, dtype=np.float64).reshape(-1))
        object.__setattr__(self, "ineq", np.asarray(self.ineq, dtype=np.float64).reshape(-1))
        object.__setattr__(self, "ok", bool(self.ok))

    @classmethod
    def from_evaluation(cls, ev: Evaluation) -> "EvalResult":
        return cls(cost=ev.cost, eq=ev.eq, ineq=ev.ineq, ok=ev.ok, reason=ev.reason)


# --------------------------------------------------------------------------------- state
@dataclass(frozen=True, eq=False)
class OptState:
    """Everything the optimizer knows. Arrays are float64 unless noted, all read-only.

    n, n_eq, n_ineq: sizes; lower, upper (n,): bounds; x (n,): current iterate.
    have_base: f (cost), c (n_eq,), g (n_ineq,) are the values at x.
    grad (n,), jac_eq (n_eq, n), jac_ineq (n_ineq, n): derivatives at x (valid once the
    gradient phase of this iteration is complete). B (n, n): BFGS Lagrangian Hessian.
    lam_eq (n_eq,), lam_ineq (n_ineq,): multipliers from the latest QP; penalty: nu.
    have_prev, s_prev (n,), lag_grad_prev (n,): last step and Lagrangian gradient at the old x
    with the new multipliers, for the BFGS update.
    fd_*: finite-difference bookkeeping of the gradient phase (per variable): done (bool),
    attempt (int64), hp/hm effective +/- steps, fp/cp/gp and fm/cm/gm values at the +/- points.
    d (n,): QP step; merit0, dmerit: merit and its directional derivative at x; ls_round.
    soc_d (n,): second-order-corrected step (phase "soc"); fb_*: the first acceptable point of
    the line-search round that preceded it (taken if the corrected point is not acceptable).
    history (k, 5): rows (iteration, cost, max_violation, step_norm, alpha) per accepted step.
    """

    config: OptConfig
    problem: str
    problem_digest: str
    n: int
    n_eq: int
    n_ineq: int
    lower: np.ndarray
    upper: np.ndarray
    iteration: int
    batch_seq: int
    phase: str
    status: str
    reason: str
    message: str
    x: np.ndarray
    have_base: bool
    f: float
    c: np.ndarray
    g: np.ndarray
    grad: np.ndarray
    jac_eq: np.ndarray
    jac_ineq: np.ndarray
    B: np.ndarray
    bfgs_updates: int
    b_reset: bool
    lam_eq: np.ndarray
    lam_ineq: np.ndarray
    penalty: float
    have_prev: bool
    s_prev: np.ndarray
    lag_grad_prev: np.ndarray
    fd_done: np.ndarray
    fd_attempt: np.ndarray
    fd_hp: np.ndarray
    fd_hm: np.ndarray
    fd_fp: np.ndarray
    fd_cp: np.ndarray
    fd_gp: np.ndarray
    fd_fm: np.ndarray
    fd_cm: np.ndarray
    fd_gm: np.ndarray
    d: np.ndarray
    soc_d: np.ndarray
    fb_have: bool
    fb_alpha: float
    fb_x: np.ndarray
    fb_f: float
    fb_c: np.ndarray
    fb_g: np.ndarray
    soc_tried: int
    soc_accepted: int
    merit0: float
    dmerit: float
    ls_round: int
    evaluations: int
    failed_evaluations: int
    qp_iterations: int
    kkt_optimality: float
    kkt_feasibility: float
    last_step_norm: float
    last_alpha: float
    have_best: bool
    best_x: np.ndarray
    best_cost: float
    best_violation: float
    history: np.ndarray


@dataclass(frozen=True, eq=False)
class OptResult:
    """Scipy-like outcome. status: "converged" | "stopped" | "failed" | "running";
    reason: "kkt" | "small_step" | "max_iterations" | "line_search" | "base_failed" |
    "gradient_failed" | "qp_failed" | "" (running)."""

    x: np.ndarray
    cost: float
    max_violation: float
    success: bool
    status: str
    reason: str
    message: str
    iterations: int
    evaluations: int
    eq: np.ndarray
    ineq: np.ndarray
    kkt_optimality: float
    best_x: np.ndarray
    best_cost: float
    best_violation: float


def _ro(a, dtype=np.float64) -> np.ndarray:
    out = np.array(a, dtype=dtype, copy=True)
    out.setflags(write=False)
    return out


def _max_violation(c: np.ndarray, g: np.ndarray) -> float:
    return max(float(np.max(np.abs(c), initial=0.0)), float(np.max(-g, initial=0.0)), 0.0)


def _viol1(c: np.ndarray, g: np.ndarray) -> float:
    return float(np.sum(np.abs(c)) + np.sum(np.maximum(0.0, -g)))


def _merit(f: float, c: np.ndarray, g: np.ndarray, nu: float) -> float:
    return f + nu * _viol1(c, g)


# ---------------------------------------------------------------------------------- init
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
    return OptState(
        config=config, problem=spec.name, problem_digest=spec.digest, n=n, n_eq=me, n_ineq=mi,
        lower=_ro(lower), upper=_ro(upper), iteration=0, batch_seq=0, phase="gradient",
        status="running", reason="", message="", x=_ro(x), have_base=False, f=0.0,
        c=_ro(z(me)), g=_ro(z(mi)), grad=_ro(z(n)), jac_eq=_ro(z((me, n))), jac_ineq=_ro(z((mi, n))),
        B=_ro(config.hessian_initial * np.eye(n)), bfgs_updates=0, b_reset=False,
        lam_eq=_ro(z(me)), lam_ineq=_ro(z(mi)), penalty=float(config.penalty_initial),
        have_prev=False, s_prev=_ro(z(n)), lag_grad_prev=_ro(z(n)),
        **_fd_fresh(n, me, mi),
        d=_ro(z(n)), soc_d=_ro(z(n)), fb_have=False, fb_alpha=0.0, fb_x=_ro(x), fb_f=0.0,
        fb_c=_ro(z(me)), fb_g=_ro(z(mi)), soc_tried=0, soc_accepted=0, merit0=0.0, dmerit=0.0, ls_round=0, evaluations=0, failed_evaluations=0,
        qp_iterations=0, kkt_optimality=math.inf, kkt_feasibility=math.inf, last_step_norm=0.0,
        last_alpha=0.0, have_best=False, best_x=_ro(x), best_cost=math.inf, best_violation=math.inf,
        history=_ro(z((0, 5))))


def _fd_fresh(n: int, me: int, mi: int) -> dict:
    z = np.zeros
    return dict(fd_done=_ro(z(n, bool), bool), fd_attempt=_ro(z(n, np.int64), np.int64),
                fd_hp=_ro(z(n)), fd_hm=_ro(z(n)), fd_fp=_ro(z(n)), fd_cp=_ro(z((n, me))),
                fd_gp=_ro(z((n, mi))), fd_fm=_ro(z(n)), fd_cm=_ro(z((n, me))), fd_gm=_ro(z((n, mi))))


# ------------------------------------------------------------------------ finite differences
def _fd_plan(xi: float, li: float, ui: float, h: float, central: bool, attempt: int,
             max_retries: int) -> tuple[float, float | None] | None:
    """(plus step, minus step or None) of attempt ``attempt`` for one variable, or None when
    the attempts are exhausted. Attempt 0: central (h, -h) if asked and both fit in the bounds,
    else forward h (or -h when x + h > upper). Retries: forward -s0, s0/10, -s0/10 inside bounds."""
    s0 = h if xi + h <= ui else -h
    if attempt == 0:
        if central and xi + h <= ui and xi - h >= li:
            return (h, -h)
        return (s0, None)
    cands = [s for s in (-s0, 0.1 * s0, -0.1 * s0)[:max_retries] if li <= xi + s <= ui]
    return (cands[attempt - 1], None) if attempt - 1 < len(cands) else None


def _gradient_plan(st: OptState) -> list[tuple[int, float, float | None]]:
    cfg = st.config
    out = []
    for i in np.flatnonzero(~st.fd_done).tolist():
        plan = _fd_plan(float(st.x[i]), float(st.lower[i]), float(st.upper[i]), cfg.fd_step,
                        cfg.central, int(st.fd_attempt[i]), cfg.fd_max_retries)
        assert plan is not None  # exhausted variables end the run in tell
        out.append((i, plan[0], plan[1]))
    return out


def _alphas(cfg: OptConfig, rnd: int) -> tuple[float, ...]:
    factor = (cfg.line_search_alphas[-1] * 0.5) ** rnd
    return tuple(a * factor for a in cfg.line_search_alphas)


def _trial_point(st: OptState, alpha: float) -> np.ndarray:
    return np.clip(st.x + alpha * st.d, st.lower, st.upper)


def _soc_point(st: OptState) -> np.ndarray:
    return np.clip(st.x + st.soc_d, st.lower, st.upper)


# ------------------------------------------------------------------------------------ ask
def ask(state: OptState) -> Batch | None:
    """The evaluations needed next (None once the run has ended). Pure and deterministic."""
    if state.status != "running":
        return None
    reqs: list[Request] = []
    if state.phase == "gradient":
        if not state.have_base:
            reqs.append(Request(index=0, kind="base"))
        for i, sp, sm in _gradient_plan(state):
            reqs.append(Request(index=len(reqs), kind="perturb", var=i, step=sp))
            if sm is not None:
                reqs.append(Request(index=len(reqs), kind="perturb", var=i, step=sm))
    elif state.phase == "line_search":
        for a in _alphas(state.config, state.ls_round):
            reqs.append(Request(index=len(reqs), kind="point", x=_ro(_trial_point(state, a))))
    elif state.phase == "soc":
        reqs.append(Request(index=0, kind="point", x=_ro(_soc_point(state))))
    else:
        return None
    phase = "gradient" if state.phase == "gradient" else "line_search"
    return Batch(iteration=state.iteration, phase=phase, base_x=state.x,
                 requests=tuple(reqs), seq=state.batch_seq)


# ----------------------------------------------------------------------------------- tell
def _usable(r: EvalResult, me: int, mi: int, where: str) -> tuple[bool, str]:
    if not isinstance(r, EvalResult):
        raise TypeError(f"{where}: expected EvalResult, got {type(r).__name__}")
    if not r.ok:
        return False, r.reason or "failed"
    if r.eq.shape != (me,) or r.ineq.shape != (mi,):
        # A worker that evaluated another problem: its numbers are unusable, not a crash.
        return False, (f"shape mismatch: eq{r.eq.shape} ineq{r.ineq.shape}, problem has "
                       f"n_eq={me}, n_ineq={mi}")
    if not (math.isfinite(r.cost) and np.all(np.isfinite(r.eq)) and np.all(np.isfinite(r.ineq))):
        return False, "non-finite value in an ok result"
    return True, ""


def _end(st: OptState, status: str, reason: str, message: str, **kw) -> OptState:
    return dataclasses.replace(st, status=status, reason=reason, message=message, phase="done", **kw)


def _update_best(kw: dict, st: OptState, x, f: float, c, g) -> None:
    """Keep the best point seen: feasible (within tol_feasibility) with lowest cost, else least violation."""
    tol = st.config.tol_feasibility
    v = _max_violation(c, g)
    have = kw.get("have_best", st.have_best)
    bc, bv = kw.get("best_cost", st.best_cost), kw.get("best_violation", st.best_violation)
    if have:
        better = (v <= tol and f < bc) if bv <= tol else v < bv
        if not better:
            return
    kw.update(have_best=True, best_x=_ro(x), best_cost=float(f), best_violation=v)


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
    usable = [_usable(r, state.n_eq, state.n_ineq, f"tell: result {k}") for k, r in enumerate(results)]
    nfail = sum(1 for u in usable if not u[0])
    common = dict(batch_seq=state.batch_seq + 1, evaluations=state.evaluations + len(results),
                  failed_evaluations=state.failed_evaluations + nfail)
    if state.phase == "gradient":
        return _tell_gradient(state, batch, results, usable, common)
    if state.phase == "soc":
        return _tell_soc(state, batch, results, usable, common)
    return _tell_line_search(state, batch, results, usable, common)


def _tell_gradient(st: OptState, batch: Batch, results, usable, kw: dict) -> OptState:
    k = 0
    if not st.have_base:
        ok, why = usable[0]
        if not ok:
            return _end(st, "failed", "base_failed",
                        f"evaluation of x at iteration {st.iteration} failed: {why}", **kw)
        r = results[0]
        kw.update(have_base=True, f=r.cost, c=_ro(r.eq), g=_ro(r.ineq))
        _update_best(kw, st, st.x, r.cost, r.eq, r.ineq)
        k = 1
    done = np.array(st.fd_done)
    attempt = np.array(st.fd_attempt)
    hp, hm, fp, fm = (np.array(a) for a in (st.fd_hp, st.fd_hm, st.fd_fp, st.fd_fm))
    cp, cm, gp, gm = (np.array(a) for a in (st.fd_cp, st.fd_cm, st.fd_gp, st.fd_gm))
    exhausted = []
    for i, sp, sm in _gradient_plan(st):
        idx = [k] if sm is None else [k, k + 1]
        k += len(idx)
        bad = [usable[j][1] for j in idx if not usable[j][0]]
        if bad:
            attempt[i] += 1
            if _fd_plan(float(st.x[i]), float(st.lower[i]), float(st.upper[i]), st.config.fd_step,
                        st.config.central, int(attempt[i]), st.config.fd_max_retries) is None:
                exhausted.append((i, bad[-1]))
            continue
        rp = results[idx[0]]
        hp[i] = perturb(st.x, i, sp)[i] - st.x[i]  # the step actually taken, exact in floats
        fp[i], cp[i], gp[i] = rp.cost, rp.eq, rp.ineq
        if sm is not None:
            rm = results[idx[1]]
            hm[i] = perturb(st.x, i, sm)[i] - st.x[i]
            fm[i], cm[i], gm[i] = rm.cost, rm.eq, rm.ineq
        else:
            hm[i] = 0.0
        done[i] = True
    kw.update(fd_done=_ro(done, bool), fd_attempt=_ro(attempt, np.int64), fd_hp=_ro(hp),
              fd_hm=_ro(hm), fd_fp=_ro(fp), fd_fm=_ro(fm), fd_cp=_ro(cp), fd_cm=_ro(cm),
              fd_gp=_ro(gp), fd_gm=_ro(gm))
    if exhausted:
        names = ", ".join(f"x[{i}] ({why})" for i, why in exhausted[:5])
        more = f" and {len(exhausted) - 5} more" if len(exhausted) > 5 else ""
        return _end(st, "failed", "gradient_failed",
                    f"iteration {st.iteration}: finite difference failed for every step tried "
                    f"at {names}{more}", **kw)
    st = dataclasses.replace(st, **kw)
    if not np.all(done):
        return st  # ask() now returns the retries
    return _complete_gradient(st)


def _complete_gradient(st: OptState) -> OptState:
    """All perturbations are in: derivatives, BFGS update, QP step, KKT test."""
    cfg = st.config
    central = st.fd_hm != 0.0
    den = np.where(central, st.fd_hp - st.fd_hm, st.fd_hp)
    f0 = np.where(central, st.fd_fm, st.f)
    grad = (st.fd_fp - f0) / den
    c0 = np.where(central[:, None], st.fd_cm, st.c[None, :])
    g0 = np.where(central[:, None], st.fd_gm, st.g[None, :])
    jac_eq = ((st.fd_cp - c0) / den[:, None]).T.copy()
    jac_ineq = ((st.fd_gp - g0) / den[:, None]).T.copy()
    B = np.array(st.B)
    updates = st.bfgs_updates
    if st.have_prev:
        y = grad - jac_eq.T @ st.lam_eq - jac_ineq.T @ st.lam_ineq - st.lag_grad_prev
        B, did = _damped_bfgs(B, st.s_prev, y, cfg.bfgs_damping, first=(updates == 0))
        updates += int(did)
    st = dataclasses.replace(st, grad=_ro(grad), jac_eq=_ro(jac_eq), jac_ineq=_ro(jac_ineq),
                             B=_ro(B), bfgs_updates=updates, b_reset=False)
    st = _new_direction(st)
    if st.status != "running":
        return st
    if st.kkt_feasibility <= cfg.tol_feasibility and st.kkt_optimality <= cfg.tol_optimality:
        return _end(st, "converged", "kkt",
                    f"KKT conditions met at iteration {st.iteration}: optimality "
                    f"{st.kkt_optimality:.3g} <= {cfg.tol_optimality:g}, feasibility "
                    f"{st.kkt_feasibility:.3g} <= {cfg.tol_feasibility:g}")
    dn = float(np.max(np.abs(st.d), initial=0.0))
    if dn <= cfg.tol_step * (1.0 + float(np.max(np.abs(st.x), initial=0.0))):
        if st.kkt_feasibility <= cfg.tol_feasibility:
            return _end(st, "converged", "small_step",
                        f"QP step {dn:.3g} below tol_step at a feasible point (optimality "
                        f"{st.kkt_optimality:.3g})")
        return _end(st, "stopped", "small_step",
                    f"QP step {dn:.3g} below tol_step but infeasible ({st.kkt_feasibility:.3g})")
    if st.iteration >= cfg.max_iterations:
        return _end(st, "stopped", "max_iterations", f"max_iterations = {cfg.max_iterations} reached")
    return st


def _damped_bfgs(B: np.ndarray, s: np.ndarray, y: np.ndarray, theta: float,
                 first: bool) -> tuple[np.ndarray, bool]:
    """Powell-damped BFGS update of B (n, n) with step s and Lagrangian gradient change y."""
    if not (np.all(np.isfinite(s)) and np.all(np.isfinite(y))) or not np.any(s):
        return B, False
    sy = float(s @ y)
    if first and sy > 0:
        B = (float(y @ y) / sy) * np.eye(B.shape[0])  # Shanno-Phua scaling of B0 (N&W eq. 6.20)
    Bs = B @ s
    sBs = float(s @ Bs)
    if not sBs > 0:
        return B, False
    if sy >= theta * sBs:
        r = y
    else:
        phi = (1.0 - theta) * sBs / (sBs - sy)
        r = phi * y + (1.0 - phi) * Bs
    sr = float(s @ r)
    if not sr > 0:
        return B, False
    B = B - np.outer(Bs, Bs) / sBs + np.outer(r, r) / sr
    return 0.5 * (B + B.T), True


def _qp_data(st: OptState) -> tuple:
    """H, A, C, lo, hi of the elastic QP at x (variables d, v, w, t; see the module doc)."""
    cfg = st.config
    n, me, mi = st.n, st.n_eq, st.n_ineq
    N = n + 2 * me + mi
    H = np.zeros((N, N))
    H[:n, :n] = st.B
    A = np.zeros((me, N))
    A[:, :n] = st.jac_eq
    A[:, n:n + me] = -np.eye(me)
    A[:, n + me:n + 2 * me] = np.eye(me)
    C = np.zeros((mi, N))
    C[:, :n] = st.jac_ineq
    C[:, n + 2 * me:] = np.eye(mi)
    lo_d, hi_d = st.lower - st.x, st.upper - st.x
    if cfg.max_step > 0:
        lo_d, hi_d = np.maximum(lo_d, -cfg.max_step), np.minimum(hi_d, cfg.max_step)
    lo = np.concatenate([lo_d, np.zeros(2 * me + mi)])
    hi = np.concatenate([hi_d, np.full(2 * me + mi, np.inf)])
    return H, A, C, lo, hi


def _solve_elastic(st: OptState, data: tuple, nu: float, c: np.ndarray, g: np.ndarray):
    """(QPResult, step d (n,), L1 violation of the linearisation c + Jc d, g + Jg d)."""
    H, A, C, lo, hi = data
    n, k = st.n, 2 * st.n_eq + st.n_ineq
    q = np.concatenate([st.grad, np.full(k, nu)])
    r = solve_qp(H, q, A, -c, C, -g, lo, hi, tol=st.config.qp_tol,
                 max_iter=st.config.qp_max_iterations)
    d = np.clip(r.z[:n], lo[:n], hi[:n])
    return r, d, _viol1(c + st.jac_eq @ d, g + st.jac_ineq @ d)


def _new_direction(st: OptState) -> OptState:
    """Solve the elastic QP at x (raising nu as needed); set d, multipliers, merit, KKT figures."""
    cfg = st.config
    data = _qp_data(st)
    nu = st.penalty
    v1 = _viol1(st.c, st.g)
    qp_its = st.qp_iterations

    def solve(nu_):
        return _solve_elastic(st, data, nu_, st.c, st.g)

    r, d, lin = solve(nu)
    qp_its += r.iterations
    if not r.converged:
        return _end(st, "failed", "qp_failed",
                    f"iteration {st.iteration}: QP subproblem not solved: {r.message}",
                    qp_iterations=qp_its)
    # Steering (after Byrd, Nocedal & Waltz 2008, Math. Program. 112:159): raise nu x10 only
    # while that makes the linearised constraints markedly more feasible; when they cannot be
    # met (e.g. saturated constraints) nu stays, instead of growing without bound.
    for _ in range(cfg.penalty_max_increases):
        if lin <= 1e-8 * max(1.0, v1):
            break
        r2, d2, lin2 = solve(10.0 * nu)
        qp_its += r2.iterations
        if not r2.converged or not lin2 < 0.9 * lin:
            break
        nu, r, d, lin = 10.0 * nu, r2, d2, lin2
    lam_eq, lam_ineq = r.y, r.lam
    # The elastic QP's multipliers are bounded by nu, and its step is a descent direction of
    # the L1 merit with the same nu (Fletcher 1985, S-l1-QP), so the merit uses this nu.
    dmerit = float(st.grad @ d) - nu * (v1 - lin)
    # KKT at x with the QP's multipliers; bound multipliers implied by the projection.
    rl = st.grad - st.jac_eq.T @ lam_eq - st.jac_ineq.T @ lam_ineq
    tol_b = cfg.active_bound_tol
    at_lo = st.x - st.lower <= tol_b
    at_hi = st.upper - st.x <= tol_b
    res = np.where(at_lo, np.maximum(0.0, -rl), np.where(at_hi, np.maximum(0.0, rl), np.abs(rl)))
    compl = float(np.max(np.abs(lam_ineq * st.g), initial=0.0))
    opt = max(float(np.max(res, initial=0.0)), compl)
    return dataclasses.replace(
        st, d=_ro(d), lam_eq=_ro(lam_eq), lam_ineq=_ro(lam_ineq), penalty=float(nu),
        merit0=_merit(st.f, st.c, st.g, nu), dmerit=dmerit, ls_round=0, phase="line_search",
        qp_iterations=qp_its, kkt_optimality=opt, kkt_feasibility=_max_violation(st.c, st.g))


def _accept(st: OptState, kw: dict, alpha: float, xn: np.ndarray, f: float, c, g) -> OptState:
    """Move to xn (values f, c, g known): BFGS data, history row, next gradient phase."""
    cfg = st.config
    step = xn - st.x
    lag_prev = st.grad - st.jac_eq.T @ st.lam_eq - st.jac_ineq.T @ st.lam_ineq
    sn = float(np.max(np.abs(step), initial=0.0))
    it = st.iteration + 1
    row = np.array([[it, f, _max_violation(c, g), sn, alpha]])
    kw.update(x=_ro(xn), have_base=True, f=float(f), c=_ro(c), g=_ro(g),
              have_prev=True, s_prev=_ro(step), lag_grad_prev=_ro(lag_prev), iteration=it,
              phase="gradient", ls_round=0, last_step_norm=sn, last_alpha=float(alpha),
              fb_have=False, history=_ro(np.vstack([st.history, row])),
              **_fd_fresh(st.n, st.n_eq, st.n_ineq))
    new = dataclasses.replace(st, **kw)
    if it >= cfg.max_iterations:
        return _end(new, "stopped", "max_iterations", f"max_iterations = {cfg.max_iterations} reached")
    return new


def _acceptable(st: OptState, alpha: float, r: EvalResult) -> bool:
    phi = _merit(r.cost, r.eq, r.ineq, st.penalty)
    return phi <= st.merit0 + st.config.armijo * alpha * min(st.dmerit, 0.0)


def _tell_line_search(st: OptState, batch: Batch, results, usable, kw: dict) -> OptState:
    cfg = st.config
    alphas = _alphas(cfg, st.ls_round)
    accepted = None
    for j, (a, req) in enumerate(zip(alphas, batch.requests)):
        if not usable[j][0]:
            continue
        r = results[j]
        _update_best(kw, st, req.x, r.cost, r.eq, r.ineq)
        if accepted is None and _acceptable(st, a, r):
            accepted = (j, a, req.x, r)
    full_rejected = st.ls_round == 0 and usable[0][0] and (accepted is None or accepted[0] != 0)
    if cfg.second_order_correction and full_rejected:
        # Full step rejected although it could be evaluated (Maratos effect, or curvature of
        # the constraints): re-solve the QP with the constraint values at the trial point,
        # c~ = c(x + s) - Jc s (N&W eq. 18.51), and try that point before backtracking.
        s1 = batch.requests[0].x - st.x
        r1 = results[0]
        q, d_soc, _ = _solve_elastic(st, _qp_data(st), st.penalty, r1.eq - st.jac_eq @ s1,
                                     r1.ineq - st.jac_ineq @ s1)
        kw["qp_iterations"] = st.qp_iterations + q.iterations
        if q.converged:
            fb = {}
            if accepted is not None:
                _, a, xa, ra = accepted
                fb = dict(fb_have=True, fb_alpha=float(a), fb_x=_ro(xa), fb_f=ra.cost,
                          fb_c=_ro(ra.eq), fb_g=_ro(ra.ineq))
            else:
                fb = dict(fb_have=False)
            return dataclasses.replace(st, phase="soc", soc_d=_ro(d_soc),
                                       soc_tried=st.soc_tried + 1, **fb, **kw)
    if accepted is not None:
        _, a, xn, r = accepted
        return _accept(st, kw, a, xn, r.cost, r.eq, r.ineq)
    return _line_search_failed(st, kw)


def _tell_soc(st: OptState, batch: Batch, results, usable, kw: dict) -> OptState:
    xs = batch.requests[0].x
    if usable[0][0]:
        r = results[0]
        _update_best(kw, st, xs, r.cost, r.eq, r.ineq)
        if _acceptable(st, 1.0, r):
            kw["soc_accepted"] = st.soc_accepted + 1
            return _accept(st, kw, 1.0, xs, r.cost, r.eq, r.ineq)
    if st.fb_have:
        return _accept(st, kw, st.fb_alpha, st.fb_x, st.fb_f, st.fb_c, st.fb_g)
    return _line_search_failed(dataclasses.replace(st, phase="line_search"), kw)


def _line_search_failed(st: OptState, kw: dict) -> OptState:
    """No acceptable point in this round: next round, else one restart with B reset, else stop."""
    cfg = st.config
    if st.ls_round + 1 < cfg.line_search_rounds:
        return dataclasses.replace(st, phase="line_search", ls_round=st.ls_round + 1, **kw)
    if not st.b_reset:
        # The quasi-Newton model may be poor: restart from B = hessian_initial * I once.
        fresh = dataclasses.replace(st, B=_ro(cfg.hessian_initial * np.eye(st.n)), b_reset=True,
                                    bfgs_updates=0, **kw)
        fresh = _new_direction(fresh)
        return dataclasses.replace(fresh, b_reset=True) if fresh.status == "running" else fresh
    hint = ("; x is feasible, so this is likely the accuracy limit of the finite-difference "
            "derivatives" if st.kkt_feasibility <= cfg.tol_feasibility else "")
    return _end(st, "stopped", "line_search",
                f"iteration {st.iteration}: line search found no acceptable point "
                f"({cfg.line_search_rounds} rounds, also after resetting B); "
                f"merit {st.merit0:.6g}, directional derivative {st.dmerit:.3g}, KKT optimality "
                f"{st.kkt_optimality:.3g}{hint}", **kw)


# -------------------------------------------------------------------------------- reports
def result(state: OptState) -> OptResult:
    """The outcome so far (final once ``ask`` returns None)."""
    return OptResult(
        x=state.x, cost=state.f if state.have_base else math.nan,
        max_violation=_max_violation(state.c, state.g) if state.have_base else math.nan,
        success=state.status == "converged", status=state.status, reason=state.reason,
        message=state.message, iterations=state.iteration, evaluations=state.evaluations,
        eq=state.c, ineq=state.g, kkt_optimality=state.kkt_optimality, best_x=state.best_x,
        best_cost=state.best_cost, best_violation=state.best_violation)


def _num(v: float) -> float | None:
    return float(v) if math.isfinite(v) else None


def summary(state: OptState) -> dict:
    """JSON-able figures for status displays (None where not known yet)."""
    have = state.have_base
    return {
        "iteration": state.iteration, "phase": state.phase, "status": state.status,
        "reason": state.reason, "message": state.message,
        "cost": _num(state.f) if have else None,
        "max_violation": _num(_max_violation(state.c, state.g)) if have else None,
        "step": state.last_step_norm, "step_norm": state.last_step_norm, "alpha": state.last_alpha,
        "best_cost": _num(state.best_cost), "best_violation": _num(state.best_violation),
        "kkt_optimality": _num(state.kkt_optimality), "penalty": state.penalty,
        "evaluations": state.evaluations, "failed_evaluations": state.failed_evaluations,
        "batch_seq": state.batch_seq, "line_search_round": state.ls_round,
    }
