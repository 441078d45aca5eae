"""When a run ends, and why: the tests after a new QP direction at a fresh finite-difference
gradient (KKT, relative KKT, small step, max_iterations), the tests after an accepted step
(stall, residual target, max_iterations), and ``stationarity``, which recomputes the test
that ended a converged run for its report; ``at_limit`` and ``extend``: the max_iterations
stop, and going on past it.

The success rule (issue 8): a run is a success only when it is feasible at the returned x
(``state.feasible``) AND one of STATIONARITY_TESTS passed; stopping for any other reason
(max_iterations, a failed line search) never is.
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np

from .state import end, feas_ratio, feasible, rel
from .types import STATIONARITY_TESTS, OptState, Status


def after_gradient(st: OptState) -> OptState:
    """The run's end at x, derivatives and QP step d just computed, or ``st`` to go on."""
    if st.status != Status.RUNNING:
        return st
    cfg = st.config
    is_feasible = feasible(st, st.c, st.g)
    feas_txt = (f"feasibility {st.kkt_feasibility:.3g} <= {cfg.tol_feasibility:g}" if not st.eq_tol.size
                else f"feasibility ratio {feas_ratio(st, st.c, st.g):.3g} <= 1 (|c_i| / eq_tol_i)")
    if is_feasible and st.kkt_optimality <= cfg.tol_optimality:
        return end(st, Status.CONVERGED, "kkt",
                   f"KKT conditions met at iteration {st.iteration}: optimality "
                   f"{st.kkt_optimality:.3g} <= {cfg.tol_optimality:g}, {feas_txt}")
    if cfg.tol_optimality_rel > 0 and is_feasible:
        gmax = float(np.max(np.abs(st.grad), initial=0.0))
        ratio = rel(st.kkt_optimality, gmax)
        if ratio <= cfg.tol_optimality_rel:
            return end(st, Status.CONVERGED, "kkt_relative",
                       f"relative KKT test met at iteration {st.iteration}: optimality "
                       f"{st.kkt_optimality:.3g} = {ratio:.3g} x max |cost gradient| {gmax:.3g} "
                       f"<= {cfg.tol_optimality_rel:g} x; {feas_txt}")
    dn = float(np.max(np.abs(st.d), initial=0.0))
    if dn <= cfg.tol_step * (1.0 + float(np.max(np.abs(st.x), initial=0.0))):
        if is_feasible:
            return end(st, Status.CONVERGED, "small_step",
                       f"QP step {dn:.3g} below tol_step at a feasible point (optimality "
                       f"{st.kkt_optimality:.3g})")
        return end(st, Status.STOPPED, "small_step",
                   f"QP step {dn:.3g} below tol_step but infeasible ({st.kkt_feasibility:.3g})")
    return at_limit(st)


def after_step(new: OptState, c, g, r) -> OptState | None:
    """The run's end at the point ``new`` just accepted (values c, g, residuals r; its
    history, history_feas and stall_range updated), or None to go on."""
    cfg, it, w = new.config, new.iteration, new.config.stall_window
    feas, stall_range = new.history_feas, new.stall_range
    # Stationarity for noisy finite differences (issue 8: "cost change < 0.1 % over the last 20
    # feasible iterations"): the KKT figures of a finite-difference gradient may never get
    # small, but a cost that no longer moves over a window of feasible iterates is the
    # practical optimum. Checked before max_iterations: a test that passed is a convergence.
    if w > 0 and len(new.history) >= w and bool(np.all(feas[-w:] <= 1.0)) and feasible(new, c, g):
        ratio = rel(stall_range, new.f)
        if ratio <= cfg.stall_rel_change:
            return end(new, Status.CONVERGED, "stall",
                       f"cost stalled at iteration {it}: max - min over the last {w} accepted "
                       f"iterates {stall_range:.3g} = {ratio:.3g} x |cost| <= "
                       f"{cfg.stall_rel_change:g}, all of them feasible (largest feasibility "
                       f"ratio {float(np.max(feas[-w:])):.3g} <= 1)")
    rmax = float(np.max(np.abs(r), initial=0.0))
    if cfg.res_target > 0 and new.n_res and rmax <= cfg.res_target and feasible(new, c, g):
        return end(new, Status.CONVERGED, "residual_target",
                   f"residual target met at iteration {it}: max |r_i| {rmax:.3g} <= "
                   f"res_target {cfg.res_target:g}")
    return None


def at_limit(st: OptState) -> OptState:
    """``st`` stopped for max_iterations when its iteration count has reached it, else ``st``.
    Applied to the state the run would go on with (a line search on a new direction, a
    gradient to take), which it keeps as ``stopped_phase`` beside its data: ``extend`` then
    continues from exactly there, so a run stopped and extended takes the steps of a run
    started with the larger limit, bit for bit."""
    cfg = st.config
    if st.status != Status.RUNNING or st.iteration < cfg.max_iterations:
        return st
    return end(st, Status.STOPPED, "max_iterations", f"max_iterations = {cfg.max_iterations} reached",
               stopped_phase=str(st.phase))


def extend(st: OptState, max_iterations: int) -> OptState:
    """``st`` under a new max_iterations: a run that limit had stopped goes on in the phase
    it was cut off in (``stopped_phase``) when the new limit lies beyond its iteration; any
    other state only takes the new limit (a running run stops at it, an ended one stays
    ended). ValueError: a negative limit, or a stop recorded without its phase (a checkpoint
    of format 7 stopped right after a gradient: start a new stage from its x instead)."""
    if isinstance(max_iterations, bool) or not isinstance(max_iterations, int) or max_iterations < 0:
        raise ValueError(f"max_iterations must be an integer >= 0, got {max_iterations!r}")
    new = dataclasses.replace(st, config=dataclasses.replace(st.config, max_iterations=max_iterations))
    reopen = st.status == Status.STOPPED and st.reason == "max_iterations" and max_iterations > st.iteration
    if not reopen:
        return new
    if not st.stopped_phase:
        raise ValueError(f"cannot extend this run past iteration {st.iteration}: its checkpoint does "
                         "not record the phase max_iterations stopped it in (written by an older "
                         "version right after a gradient); start a new run from its x (--x0-from)")
    return dataclasses.replace(new, status=Status.RUNNING, reason="", message="",
                               phase=st.stopped_phase, stopped_phase="")


def stationarity(state: OptState) -> tuple[str, float, float]:
    """(test, value, limit) of the stationarity test that ended a converged run (see
    STATIONARITY_TESTS), recomputed from the state; ("", nan, nan) otherwise."""
    cfg, t = state.config, state.reason
    if state.status != Status.CONVERGED or t not in STATIONARITY_TESTS:
        return "", math.nan, math.nan
    if t == "kkt":
        return t, state.kkt_optimality, cfg.tol_optimality
    if t == "kkt_relative":
        gmax = float(np.max(np.abs(state.grad), initial=0.0))
        return t, rel(state.kkt_optimality, gmax), cfg.tol_optimality_rel
    if t == "small_step":
        return (t, float(np.max(np.abs(state.d), initial=0.0)),
                cfg.tol_step * (1.0 + float(np.max(np.abs(state.x), initial=0.0))))
    if t == "poll":
        return t, state.poll_gain, cfg.poll_margin
    if t == "residual_target":
        return t, float(np.max(np.abs(state.r), initial=0.0)), cfg.res_target
    return t, rel(state.stall_range, state.f), cfg.stall_rel_change
