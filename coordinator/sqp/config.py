"""The SQP settings: TOML section [optimizer] (``OptConfig``); every field documents its unit
and default, ``validate`` its range."""
from __future__ import annotations

import math
from dataclasses import dataclass, field

from model.configtools import ConfigError, doc

HESSIANS = ("bfgs", "gauss_newton")
QP_SOLVERS = ("interior", "clarabel")


@dataclass(frozen=True)
class OptConfig:
    """SQP settings (TOML section [optimizer])."""

    max_iterations: int = field(default=50, metadata=doc(
        "maximum number of accepted SQP steps, count (default 50); may be raised on --resume "
        "(`--max-iterations`): a run stopped by it goes on where it stopped"))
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
    bfgs_scaling: str = field(default="shanno_phua", metadata=doc(
        "bfgs: B before its first update: \"shanno_phua\" (y'y / s'y * I, N&W eq. 6.20) or "
        "\"none\" (hessian_initial * I kept) (default shanno_phua)"))
    bfgs_reset_below: float = field(default=0.0, metadata=doc(
        "bfgs: a step on fresh finite-difference derivatives accepted only at an alpha below "
        "this restarts B from hessian_initial * I for the directions after it, 1; 0 = off "
        "(default 0)"))
    bfgs_damping: float = field(default=0.2, metadata=doc(
        "Powell damping threshold theta: damp when s^T y < theta s^T B s, 1 (default 0.2)"))
    hessian_initial: float = field(default=1.0, metadata=doc(
        "initial B = hessian_initial * I (bfgs; gauss_newton starts its B of the rest at 0), cost units per x unit squared (default 1)"))
    penalty_initial: float = field(default=10.0, metadata=doc(
        "initial L1 merit / elastic penalty nu, cost units per constraint unit (default 10)"))
    penalty_max_increases: int = field(default=4, metadata=doc(
        "x10 increases of nu per QP while elastic variables are needed, count (default 4)"))
    fd_reuse_held: int = field(default=0, metadata=doc(
        "bfgs: a gradient skips the perturbations of the controls on a bound that the last step "
        "left there with a multiplier holding them (their derivative columns carried over), "
        "except every fd_reuse_held-th gradient, which takes all, count; 0 = off (default 0)"))
    qp_hold_bounds: bool = field(default=False, metadata=doc(
        "solve each QP first with the steps of the controls that sit at a bound and stayed there "
        "in the last step held at it (qp_fixed.py; the full KKT conditions are checked, wrong "
        "guesses released, the full QP is the fallback) (default false)"))
    qp_tol: float = field(default=1e-10, metadata=doc(
        "relative tolerance of the interior-point QP solver, 1 (default 1e-10)"))
    qp_max_iterations: int = field(default=200, metadata=doc(
        "iteration limit of the QP solver, count (default 200)"))
    qp_solver: str = field(default="interior", metadata=doc(
        "QP solver: \"interior\" (qp.py, Mehrotra predictor-corrector) or \"clarabel\" "
        "(qp_conic.py, falling back to the first where it fails; survives active tolerance bands and "
        "large elastic penalties where the first stalls or stops early) (default interior)"))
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
    radius_to_step: bool = field(default=False, metadata=doc(
        "box trust region (max_step > 0): after an accepted step with alpha < 1/4, the next "
        "radius is twice that step's max |x change| (default false: the radius changes only "
        "on failed line searches and full steps)"))
    radius_keep: float = field(default=0.0, metadata=doc(
        "radius_to_step: the next radius is at least this fraction of the current one (a short "
        "step then shrinks the box by at most this factor), 1; 0 = twice the step alone (default 0)"))
    secant_repairs: int = field(default=0, metadata=doc(
        "after a line-search round without an acceptable point: up to this many rank-one "
        "(Broyden) corrections of grad and the constraint Jacobians along the shortest "
        "evaluable trial step, each followed by a new QP step from the same x, count per "
        "iteration; 0 = off (default 0)"))
    poll_directions: int = field(default=0, metadata=doc(
        "when the line search fails at its accuracy limit at a feasible x: poll x +- poll_step "
        "v along minus the projected gradient and this many - 1 random tangent directions "
        "(poll.py); converged by \"poll\" when no feasible poll point gains more than "
        "poll_margin, count; 0 = off, the run stops there (default 0)"))
    poll_step: float = field(default=1e-4, metadata=doc(
        "poll step t along each direction (max |v| = 1), units of x (default 1e-4)"))
    poll_margin: float = field(default=1e-5, metadata=doc(
        "relative cost gain a poll point must beat to be taken as a step, 1 (default 1e-5)"))
    poll_seed: int = field(default=0, metadata=doc(
        "seed of the poll's random directions (with the iteration), count (default 0)"))
    restoration_steps: int = field(default=0, metadata=doc(
        "feasible line search (problems with eq_tol): minimum-norm corrections -J^+ c of the "
        "trial points before they are judged, per round, count; 0 = off, the L1-merit search "
        "(default 0)"))
    restoration_target: float = field(default=0.5, metadata=doc(
        "feasible line search: feasibility ratio (1 = the tolerances) an accepted point and x "
        "itself must meet, 1 (default 0.5)"))
    stall_rel_change: float = field(default=1e-3, metadata=doc(
        "relative cost range of the stall test, 1 (default 1e-3 = 0.1 %)"))
    tol_optimality_rel: float = field(default=0.0, metadata=doc(
        "relative KKT test: converged at a feasible point when max |projected Lagrangian "
        "gradient| <= tol_optimality_rel * max |cost gradient|, 1; 0 = off (default 0)"))
    broyden_steps: int = field(default=0, metadata=doc(
        "after a step accepted on finite-difference derivatives, up to this many more steps on "
        "constraint Jacobians updated by Broyden's rank-one formula (a few evaluations instead "
        "of n + 1); a failed line search on them refreshes by finite differences; the cost "
        "gradient (gauss_newton: of the rest) stays that of the last refresh, and bfgs takes its "
        "update over the whole stretch between two refreshes; count; 0 = off (default 0)"))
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
        if not (self.res_target >= 0 and math.isfinite(self.res_target)):
            raise ConfigError(f"res_target must be finite and >= 0, got {self.res_target}")
        if self.line_search_rounds < 1:
            raise ConfigError(f"line_search_rounds must be >= 1, got {self.line_search_rounds}")
        if not 0 < self.armijo < 0.5:
            raise ConfigError(f"armijo must be in (0, 0.5), got {self.armijo}")
        if self.bfgs_scaling not in ("shanno_phua", "none"):
            raise ConfigError(f"bfgs_scaling must be \"shanno_phua\" or \"none\", got {self.bfgs_scaling!r}")
        if not 0 < self.bfgs_damping < 1:
            raise ConfigError(f"bfgs_damping must be in (0, 1), got {self.bfgs_damping}")
        if not 0 <= self.fd_max_retries <= 3:
            raise ConfigError(f"fd_max_retries must be in 0..3, got {self.fd_max_retries}")
        if self.penalty_max_increases < 0 or self.qp_max_iterations < 1:
            raise ConfigError("penalty_max_increases must be >= 0 and qp_max_iterations >= 1")
        if self.qp_solver not in QP_SOLVERS:
            raise ConfigError(f"qp_solver must be one of {', '.join(QP_SOLVERS)}, got {self.qp_solver!r}")
        if self.hessian not in HESSIANS:
            raise ConfigError(f"hessian must be one of {', '.join(HESSIANS)}, got {self.hessian!r}")
        if not (0 < self.lm_min <= self.lm_initial <= self.lm_max and math.isfinite(self.lm_max)):
            raise ConfigError("need 0 < lm_min <= lm_initial <= lm_max < inf")
        if self.stall_window < 0 or (self.stall_window == 1):
            # one iterate has no range: a window of 1 would stop at the first feasible point
            raise ConfigError(f"stall_window must be 0 (off) or >= 2, got {self.stall_window}")
        if not 0 <= self.poll_directions <= 10000:
            raise ConfigError(f"poll_directions must be in 0..10000, got {self.poll_directions}")
        if not (self.poll_step > 0 and math.isfinite(self.poll_step)) or not (
                self.poll_margin >= 0 and math.isfinite(self.poll_margin)):
            raise ConfigError("poll_step must be > 0 and poll_margin >= 0 (finite)")
        if not (0.0 <= self.radius_keep <= 1.0):
            raise ConfigError(f"radius_keep must be in [0, 1], got {self.radius_keep}")
        if not 0 <= self.secant_repairs <= 100:
            raise ConfigError(f"secant_repairs must be in 0..100, got {self.secant_repairs}")
        if not 0.0 <= self.bfgs_reset_below <= 1.0:
            raise ConfigError(f"bfgs_reset_below must be in [0, 1], got {self.bfgs_reset_below}")
        if self.fd_reuse_held < 0 or self.fd_reuse_held == 1:
            raise ConfigError(f"fd_reuse_held must be 0 (off) or >= 2, got {self.fd_reuse_held}")
        if self.fd_reuse_held and self.hessian != "bfgs":
            raise ConfigError("fd_reuse_held needs hessian = \"bfgs\" (the Gauss-Newton gradient "
                              "is rebuilt from the residual Jacobian, every column of it)")
        if not 0 <= self.restoration_steps <= 20:
            raise ConfigError(f"restoration_steps must be in 0..20, got {self.restoration_steps}")
        if not (0 < self.restoration_target <= 1):
            raise ConfigError(f"restoration_target must be in (0, 1], got {self.restoration_target}")
        if not (self.stall_rel_change >= 0 and math.isfinite(self.stall_rel_change)):
            raise ConfigError(f"stall_rel_change must be finite and >= 0, got {self.stall_rel_change}")
        if not (0 <= self.tol_optimality_rel < 1):
            raise ConfigError(f"tol_optimality_rel must be in [0, 1), got {self.tol_optimality_rel}")
