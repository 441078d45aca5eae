"""SQP optimizer as ask/tell over one explicit, immutable state value.

Problem:  min f(x)  s.t.  c(x) = 0 (n_eq),  g(x) >= 0 (n_ineq),  lower <= x <= upper.

Method (Nocedal & Wright, Numerical Optimization 2006, chapter 18, "line-search SQP"):
* Lagrangian L = f - lam_eq^T c - lam_ineq^T g (lam_ineq >= 0);
* B ~ Hessian of L by damped BFGS (Powell 1978, "A fast algorithm for nonlinearly constrained
  optimization calculations"; N&W procedure 18.2), first update scaled by y^T y / s^T y;
* QP subproblem in elastic (S-l1-QP, Fletcher 1985) form, always feasible:
      min grad^T d + 1/2 d^T B d + nu (sum v + sum w + sum t)
      s.t. c + Jc d = v - w,  g + Jg d + t >= 0,  lower - x <= d <= upper - x,  v, w, t >= 0
  solved by the interior-point method of ``coordinator.sqp.qp``; nu grows x10 while the elastic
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

The phase handlers behind ``tell`` (gradient assembly, BFGS update, QP direction, line search
and second-order correction) live in ``coordinator.sqp.step``.

The state is a frozen dataclass of read-only float64/int64/bool arrays and scalars: ``ask`` and
``tell`` never modify it; ``tell`` returns a new one. No randomness is used anywhere.
"""
from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np

from model.api import Evaluation, ProblemSpec, perturb
from model.configtools import ConfigError, doc

from .qp import blas_single_thread
from .step import (
    _alphas,
    _fd_fresh,
    _feas_ratio,
    _feasible,
    _gradient_plan,
    _max_violation,
    _rel,
    _ro,
    _tell_gradient,
    _tell_line_search,
    _tell_soc,
)

PHASES = ("gradient", "line_search", "soc", "done")
HESSIANS = ("bfgs", "gauss_newton")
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
        "initial B = hessian_initial * I (bfgs; gauss_newton starts its B of the rest at 0), cost units per x unit squared (default 1)"))
    penalty_initial: float = field(default=10.0, metadata=doc(
        "initial L1 merit / elastic penalty nu, cost units per constraint unit (default 10)"))
    penalty_max_increases: int = field(default=4, metadata=doc(
        "x10 increases of nu per QP while elastic variables are needed, count (default 4)"))
    qp_tol: float = field(default=1e-10, metadata=doc(
        "relative tolerance of the interior-point QP solver, 1 (default 1e-10)"))
    qp_max_iterations: int = field(default=200, metadata=doc(
        "iteration limit of the QP solver, count (default 200)"))
    hessian: str = field(default="bfgs", metadata=doc(
        "QP Hessian: \"bfgs\" (damped BFGS of the Lagrangian) or \"gauss_newton\" (2 w J_r^T J_r of "
        "the problem's residuals + lm I + BFGS of the rest, Levenberg-Marquardt damped) (default bfgs)"))
    gn_bfgs_rest: bool = field(default=True, metadata=doc(
        "gauss_newton: add a damped BFGS of the Lagrangian minus the residual term (starts at 0) "
        "(default true)"))
    lm_initial: float = field(default=1e-3, metadata=doc(
        "gauss_newton: initial Levenberg-Marquardt damping lm, cost units per x unit squared (default 1e-3)"))
    lm_min: float = field(default=1e-8, metadata=doc(
        "gauss_newton: lower limit of lm, cost units per x unit squared (default 1e-8)"))
    lm_max: float = field(default=1e8, metadata=doc(
        "gauss_newton: upper limit of lm, cost units per x unit squared (default 1e8)"))
    stall_window: int = field(default=20, metadata=doc(
        "stationarity test for noisy finite differences: converged when the last stall_window "
        "accepted iterates were all feasible (|c_i| within the problem's eq_tol, else "
        "tol_feasibility) and the cost's max - min over them <= stall_rel_change |cost|, "
        "accepted iterations; 0 = off (default 20)"))
    stall_rel_change: float = field(default=1e-3, metadata=doc(
        "relative cost range of the stall test, 1 (default 1e-3 = 0.1 %)"))
    tol_optimality_rel: float = field(default=0.0, metadata=doc(
        "relative KKT test: converged at a feasible point when max |projected Lagrangian "
        "gradient| <= tol_optimality_rel * max |cost gradient|, 1; 0 = off (default 0)"))
    broyden_steps: int = field(default=0, metadata=doc(
        "gauss_newton: after a step accepted on finite-difference derivatives, up to this many "
        "more steps on Jacobians updated by Broyden's rank-one formula (3 evaluations instead "
        "of n + 1); a failed line search on them refreshes by finite differences; for problems "
        "whose cost is all residuals (the rest's gradient stays that of the last refresh), "
        "count; 0 = off (default 0)"))
    res_target: float = field(default=0.0, metadata=doc(
        "residual target: converged when an accepted iterate has every |r_i| <= res_target, "
        "residual units (a gait feasibility stage's residuals are in units of their "
        "tolerances, so 0.5 = half the tolerance); 0 = off (default 0)"))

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
        if not 0 <= self.broyden_steps <= 1000:
            raise ConfigError(f"broyden_steps must be in [0, 1000], got {self.broyden_steps}")
        if self.broyden_steps and self.hessian != "gauss_newton":
            raise ConfigError("broyden_steps needs hessian = \"gauss_newton\"")
        if not (self.res_target >= 0 and math.isfinite(self.res_target)):
            raise ConfigError(f"res_target must be finite and >= 0, got {self.res_target}")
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
        if self.hessian not in HESSIANS:
            raise ConfigError(f"hessian must be one of {', '.join(HESSIANS)}, got {self.hessian!r}")
        if not (0 < self.lm_min <= self.lm_initial <= self.lm_max and math.isfinite(self.lm_max)):
            raise ConfigError("need 0 < lm_min <= lm_initial <= lm_max < inf")
        if self.stall_window < 0 or (self.stall_window == 1):
            # one iterate has no range: a window of 1 would stop at the first feasible point
            raise ConfigError(f"stall_window must be 0 (off) or >= 2, got {self.stall_window}")
        if not (self.stall_rel_change >= 0 and math.isfinite(self.stall_rel_change)):
            raise ConfigError(f"stall_rel_change must be finite and >= 0, got {self.stall_rel_change}")
        if not (0 <= self.tol_optimality_rel < 1):
            raise ConfigError(f"tol_optimality_rel must be in [0, 1), got {self.tol_optimality_rel}")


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
    """One evaluation's answer: cost, eq (n_eq,), ineq (n_ineq,), res (n_res,: least-squares
    residuals, see model.api.ProblemSpec.res_weight; empty without); ok False means unusable."""

    cost: float
    eq: np.ndarray
    ineq: np.ndarray
    ok: bool = True
    reason: str = ""
    res: np.ndarray = field(default_factory=lambda: np.zeros(0))

    def __post_init__(self):
        object.__setattr__(self, "cost", float(self.cost))
        object.__setattr__(self, "eq", np.asarray(self.eq, dtype=np.float64).reshape(-1))
        object.__setattr__(self, "ineq", np.asarray(self.ineq, dtype=np.float64).reshape(-1))
        object.__setattr__(self, "res", np.asarray(self.res, dtype=np.float64).reshape(-1))
        object.__setattr__(self, "ok", bool(self.ok))

    @classmethod
    def from_evaluation(cls, ev: Evaluation) -> "EvalResult":
        return cls(cost=ev.cost, eq=ev.eq, ineq=ev.ineq, ok=ev.ok, reason=ev.reason,
                   res=getattr(ev, "res", np.zeros(0)) if ev.ok else np.zeros(0))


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
    n_res, res_weight: least-squares part of the cost, res_weight r^T r (model.api.ProblemSpec);
    r (n_res,): residuals at x; jac_res (n_res, n); fd_rp/fd_rm (n, n_res) at the +/- points;
    fb_r (n_res,); lm: Levenberg-Marquardt damping (hessian "gauss_newton"; B then holds the
    BFGS of the rest of the Lagrangian, without the residual term).
    eq_tol (n_eq,) or (0,): per-equality tolerances (model.api.ProblemSpec.eq_tol; empty = all
    tol_feasibility); history_feas (k,): feasibility ratio (``step._feas_ratio``, <= 1 =
    feasible) of each history row; best_feas: that ratio at best_x; stall_range: cost max - min
    over the last stall_window accepted iterates (NaN until the window is full or when off).
    broyden_count: accepted steps since the last finite-difference gradient whose Jacobians
    were Broyden updates (OptConfig.broyden_steps; 0 when the derivatives are fresh).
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
    radius: float  # current box trust radius on |d_i| (max_step adapted; 0 = off)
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
    n_res: int
    res_weight: float
    r: np.ndarray
    jac_res: np.ndarray
    fd_rp: np.ndarray
    fd_rm: np.ndarray
    fb_r: np.ndarray
    lm: float
    eq_tol: np.ndarray
    history_feas: np.ndarray
    best_feas: float
    stall_range: float
    broyden_count: int


@dataclass(frozen=True, eq=False)
class OptResult:
    """Scipy-like outcome. status: "converged" | "stopped" | "failed" | "running";
    reason: "kkt" | "kkt_relative" | "small_step" | "stall" | "residual_target" | "max_iterations" | "line_search"
    | "base_failed" | "gradient_failed" | "qp_failed" | "" (running).

    success is True only when BOTH hold at the returned x: feasible (feasibility_ratio <= 1:
    every |c_i| <= eq_tol_i, or tol_feasibility without eq_tol, and max(0, -g) <=
    tol_feasibility) and a stationarity test passed (stationarity_test: one of
    STATIONARITY_TESTS, with stationarity_value <= stationarity_limit; "" when none passed).
    """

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
    feasibility_ratio: float = math.nan
    feasible: bool = False
    stationarity_test: str = ""
    stationarity_value: float = math.nan
    stationarity_limit: float = math.nan


#: Stationarity tests a converged run can have passed (OptState.reason), and what their value
#: and limit are: kkt: max |projected Lagrangian gradient| vs tol_optimality (cost units);
#: kkt_relative: that over max |cost gradient| vs tol_optimality_rel; small_step: max |QP
#: step| vs tol_step (1 + max |x|) (units of x); stall: cost range over the last stall_window
#: accepted iterates over |cost| vs stall_rel_change; residual_target (a goal met, not a
#: stationarity: feasibility stages, whose optimum is any point with residuals this small):
#: max |r_i| vs res_target.
STATIONARITY_TESTS = ("kkt", "kkt_relative", "small_step", "stall", "residual_target")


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
        lower=_ro(lower), upper=_ro(upper), iteration=0, batch_seq=0, phase="gradient",
        status="running", reason="", message="", x=_ro(x), have_base=False, f=0.0,
        c=_ro(z(me)), g=_ro(z(mi)), grad=_ro(z(n)), jac_eq=_ro(z((me, n))), jac_ineq=_ro(z((mi, n))),
        B=_ro(z((n, n)) if gn else config.hessian_initial * np.eye(n)), bfgs_updates=0, b_reset=False,
        radius=float(config.max_step), lam_eq=_ro(z(me)), lam_ineq=_ro(z(mi)), penalty=float(config.penalty_initial),
        have_prev=False, s_prev=_ro(z(n)), lag_grad_prev=_ro(z(n)),
        **_fd_fresh(n, me, mi, nr),
        d=_ro(z(n)), soc_d=_ro(z(n)), fb_have=False, fb_alpha=0.0, fb_x=_ro(x), fb_f=0.0,
        fb_c=_ro(z(me)), fb_g=_ro(z(mi)), soc_tried=0, soc_accepted=0, merit0=0.0, dmerit=0.0, ls_round=0, evaluations=0, failed_evaluations=0,
        qp_iterations=0, kkt_optimality=math.inf, kkt_feasibility=math.inf, last_step_norm=0.0,
        last_alpha=0.0, have_best=False, best_x=_ro(x), best_cost=math.inf, best_violation=math.inf,
        history=_ro(z((0, 5))), n_res=nr, res_weight=wr, r=_ro(z(nr)), jac_res=_ro(z((nr, n))),
        fb_r=_ro(z(nr)), lm=float(config.lm_initial), eq_tol=_ro(eq_tol), history_feas=_ro(z(0)),
        best_feas=math.inf, stall_range=math.nan, broyden_count=0)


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
def _usable(r: EvalResult, me: int, mi: int, where: str, nr: int = 0) -> tuple[bool, str]:
    if not isinstance(r, EvalResult):
        raise TypeError(f"{where}: expected EvalResult, got {type(r).__name__}")
    if not r.ok:
        return False, r.reason or "failed"
    if r.eq.shape != (me,) or r.ineq.shape != (mi,):
        # A worker that evaluated another problem: its numbers are unusable, not a crash.
        return False, (f"shape mismatch: eq{r.eq.shape} ineq{r.ineq.shape}, problem has "
                       f"n_eq={me}, n_ineq={mi}")
    if r.res.shape != (nr,):
        return False, f"shape mismatch: res{r.res.shape}, problem has n_res={nr}"
    if not (math.isfinite(r.cost) and np.all(np.isfinite(r.eq)) and np.all(np.isfinite(r.ineq))
            and np.all(np.isfinite(r.res))):
        return False, "non-finite value in an ok result"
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
    usable = [_usable(r, state.n_eq, state.n_ineq, f"tell: result {k}", state.n_res)
              for k, r in enumerate(results)]
    nfail = sum(1 for u in usable if not u[0])
    common = dict(batch_seq=state.batch_seq + 1, evaluations=state.evaluations + len(results),
                  failed_evaluations=state.failed_evaluations + nfail)
    if state.phase == "gradient":
        return _tell_gradient(state, batch, results, usable, common)
    if state.phase == "soc":
        return _tell_soc(state, batch, results, usable, common)
    return _tell_line_search(state, batch, results, usable, common)


# -------------------------------------------------------------------------------- reports
def stationarity(state: OptState) -> tuple[str, float, float]:
    """(test, value, limit) of the stationarity test that ended a converged run (see
    STATIONARITY_TESTS), recomputed from the state; ("", nan, nan) otherwise."""
    cfg, t = state.config, state.reason
    if state.status != "converged" or t not in STATIONARITY_TESTS:
        return "", math.nan, math.nan
    if t == "kkt":
        return t, state.kkt_optimality, cfg.tol_optimality
    if t == "kkt_relative":
        gmax = float(np.max(np.abs(state.grad), initial=0.0))
        return t, _rel(state.kkt_optimality, gmax), cfg.tol_optimality_rel
    if t == "small_step":
        return (t, float(np.max(np.abs(state.d), initial=0.0)),
                cfg.tol_step * (1.0 + float(np.max(np.abs(state.x), initial=0.0))))
    if t == "residual_target":
        return t, float(np.max(np.abs(state.r), initial=0.0)), cfg.res_target
    return t, _rel(state.stall_range, state.f), cfg.stall_rel_change


def result(state: OptState) -> OptResult:
    """The outcome so far (final once ``ask`` returns None). x is the final iterate (best_x is
    reported beside it); success is judged at that x: feasible there AND a stationarity test
    passed; a run stopped for any other reason (max_iterations, line search...) never succeeds."""
    have = state.have_base
    ratio = _feas_ratio(state, state.c, state.g) if have else math.nan
    feasible = bool(have and _feasible(state, state.c, state.g))
    test, value, limit = stationarity(state)
    passed = bool(test) and value <= limit
    return OptResult(
        x=state.x, cost=state.f if have else math.nan,
        max_violation=_max_violation(state.c, state.g) if have else math.nan,
        success=state.status == "converged" and feasible and passed, status=state.status,
        reason=state.reason,
        message=state.message, iterations=state.iteration, evaluations=state.evaluations,
        eq=state.c, ineq=state.g, kkt_optimality=state.kkt_optimality, best_x=state.best_x,
        best_cost=state.best_cost, best_violation=state.best_violation,
        feasibility_ratio=ratio, feasible=feasible, stationarity_test=test if passed else "",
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
        "max_violation": _num(_max_violation(state.c, state.g)) if have else None,
        "step": state.last_step_norm, "step_norm": state.last_step_norm, "alpha": state.last_alpha,
        "best_cost": _num(state.best_cost), "best_violation": _num(state.best_violation),
        "kkt_optimality": _num(state.kkt_optimality), "penalty": state.penalty,
        "evaluations": state.evaluations, "failed_evaluations": state.failed_evaluations,
        "batch_seq": state.batch_seq, "line_search_round": state.ls_round,
        "hessian": state.config.hessian,
        "lm": state.lm if state.config.hessian == "gauss_newton" else None,
        "residual_ss": float(state.r @ state.r) if have and state.n_res else None,
        "feasibility_ratio": _num(_feas_ratio(state, state.c, state.g)) if have else None,
        "stall_range": _num(state.stall_range),
    }
