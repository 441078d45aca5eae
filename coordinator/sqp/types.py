"""The values the SQP passes around: requests and batches (what ``ask`` returns), results
(what ``tell`` takes), the state (the checkpoint), the outcome, and the phase / status enums.

``OptState`` is flat on purpose: its field names and order are checkpoint format 5's schema
(coordinator/checkpoint.py encodes field by field), so grouping them into sub-records would
change the file format for no change of behaviour. Its docstring groups them: the problem's
sizes and bounds, the iterate and its values, derivatives, the quasi-Newton model, the QP step
and merit, finite-difference scratch (fd_*), line-search scratch (ls_round, soc_d, fb_*), the
best point, the history, and counters.
"""
from __future__ import annotations

import enum
import hashlib
import math
from dataclasses import dataclass, field

import numpy as np

from model.api import Evaluation, perturb

from .config import OptConfig


class Phase(enum.StrEnum):
    """What the optimizer waits for: the finite-difference gradient at x (with f(x) first when
    it is not known), the trial points of a line-search round, the second-order-corrected
    point; DONE once the run has ended. A str: checkpoints and status documents hold the value
    ("line_search"), and comparisons with the plain string hold."""

    GRADIENT = "gradient"
    LINE_SEARCH = "line_search"
    SOC = "soc"
    RESTORE = "restore"
    POLL = "poll"
    DONE = "done"


class Status(enum.StrEnum):
    """How the run stands (OptResult.success needs more than CONVERGED: see OptResult)."""

    RUNNING = "running"
    CONVERGED = "converged"
    STOPPED = "stopped"
    FAILED = "failed"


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
    def failed(cls, sizes, reason: str) -> "EvalResult":
        """The answer "no usable value" for a problem of ``sizes`` (n_eq, n_ineq: a
        ProblemSpec): finite placeholders, ok False, no residuals; the job server's for jobs
        no worker can or may answer."""
        return cls(cost=0.0, eq=np.zeros(sizes.n_eq), ineq=np.zeros(sizes.n_ineq), ok=False,
                   reason=reason)

    @classmethod
    def from_evaluation(cls, ev: Evaluation) -> "EvalResult":
        return cls(cost=ev.cost, eq=ev.eq, ineq=ev.ineq, ok=ev.ok, reason=ev.reason,
                   res=getattr(ev, "res", np.zeros(0)) if ev.ok else np.zeros(0))


@dataclass(frozen=True, eq=False)
class OptState:
    """Everything the optimizer knows. Arrays are float64 unless noted, all read-only.

    n, n_eq, n_ineq: sizes; lower, upper (n,): bounds; x (n,): current iterate.
    have_base: f (cost), c (n_eq,), g (n_ineq,) are the values at x.
    grad (n,), jac_eq (n_eq, n), jac_ineq (n_ineq, n): derivatives at x (valid once the
    gradient phase of this iteration is complete). B (n, n): BFGS Lagrangian Hessian.
    lam_eq (n_eq,), lam_ineq (n_ineq,): multipliers from the latest QP; penalty: nu.
    have_prev, s_prev (n,), lag_grad_prev (n,): last step and Lagrangian gradient at the old x
    with the new multipliers, for the BFGS update; lam_prev_eq (n_eq,), lam_prev_ineq
    (n_ineq,): those multipliers. bfgs with Broyden steps: s_prev runs from the last point
    with finite-difference derivatives (the anchor, whose lag_grad_prev and lam_prev stay), so
    the update pairs two fresh gradients.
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
    tol_feasibility); history_feas (k,): feasibility ratio (``state.feas_ratio``, <= 1 =
    feasible) of each history row; best_feas: that ratio at best_x; stall_range: cost max - min
    over the last stall_window accepted iterates (NaN until the window is full or when off).
    broyden_count: accepted steps since the last finite-difference gradient whose Jacobians
    were Broyden updates (OptConfig.broyden_steps; 0 when the derivatives are fresh).
    rs_*: the candidates of a feasible line search (restoration.py, phase "restore"): rs_alpha
    (k,), the points rs_x (k, n) and their values rs_f (k,), rs_c (k, n_eq), rs_g (k, n_ineq),
    rs_r (k, n_res); rs_step: corrections made so far in this round.
    repairs: secant repairs of the derivatives made at this x (line_search.secant_repair).
    poll_gain: best relative cost gain of a feasible point of the last poll (poll.py; NaN: none).
    fd_since_full: gradients completed since the last one that perturbed every variable (-1:
    none yet; OptConfig.fd_reuse_held); fd_col_held (n,) bool: variable i's derivative column
    was last taken by finite differences with i held on a bound (fd.reused_columns).
    stopped_phase: the phase a max_iterations stop cut off ("" for any other state): where
    ``optimizer.extend`` picks the run up, so that 400 + 200 iterations are the bits of 600.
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
    phase: Phase
    status: Status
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
    lam_prev_eq: np.ndarray
    lam_prev_ineq: np.ndarray
    rs_alpha: np.ndarray
    rs_x: np.ndarray
    rs_f: np.ndarray
    rs_c: np.ndarray
    rs_g: np.ndarray
    rs_r: np.ndarray
    rs_step: int
    repairs: int
    poll_gain: float
    fd_since_full: int
    fd_col_held: np.ndarray
    stopped_phase: str

    def __post_init__(self):
        # transitions may write phase/status as the plain strings; the state holds the enums
        object.__setattr__(self, "phase", Phase(self.phase))
        object.__setattr__(self, "status", Status(self.status))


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
    status: Status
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
#: max |r_i| vs res_target; poll: the best relative gain of a feasible poll point (poll.py) vs
#: poll_margin.
STATIONARITY_TESTS = ("kkt", "kkt_relative", "small_step", "stall", "residual_target", "poll")
