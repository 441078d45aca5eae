"""The poll: a derivative-free stationarity test for where finite differences stop being useful
(OptConfig.poll_directions > 0).

When the line search has failed at its accuracy limit (every round, B reset, trust box at
its minimum) at a feasible x, the run polls instead of stopping: the coordinate moves
x +- t e_i that stay inside the bounds (a positive spanning set, what generalised pattern
search polls: Torczon 1997, SIAM J. Optim. 7:1; Audet & Dennis 2003, SIAM J. Optim. 13:889),
and 2 k points x +- t v_j: v_0 is minus the finite-difference gradient projected on the null space of the active
constraints (the equalities and the inequalities within ACTIVE_G of their edge) and of the
variables at a bound, v_1..v_{k-1} seeded random directions projected
the same way, each scaled to max |v| = 1; t = poll_step. If a poll point is feasible and lower
than f(x) by more than poll_margin max(|f(x)|, 1), it is accepted as an ordinary step and the run goes
on; otherwise the run has converged by test "poll", with value the best relative gain found
(<= the margin, negative when every point was worse).

Why: on the paper's problem the rollout is only piecewise smooth (contact, 1 ms steps), and
at 06k's end (322.79 J/m) the cost rose along the direction the finite-difference gradient
called steepest descent (+0.0005 J/m at t = 1e-5 where -0.0046 was predicted). A poll is
what direct-search methods use as their stationarity certificate (a "mesh local optimizer" of
generalised pattern search / MADS: Audet & Dennis 2006, SIAM J. Optim. 17:188); here it is a
sampled one, stated with its directions, step and margin. The random directions come from
numpy's PCG64 seeded by (seed of the config, iteration), so the bits stay reproducible.
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np

from .state import end, feasible, update_best
from .types import OptState, Phase, Status

#: An inequality counts as active for the projection when g_j <= this (constraint units):
#: the final gait stage's band edges sit at g ~ 1e-7 .. 1e-4 (tol_feasibility 1e-3 there).
ACTIVE_G = 1e-3


def _active(st: OptState) -> np.ndarray:
    """Rows (n_eq + n_active, n) of the constraints the poll directions stay tangent to."""
    act = np.flatnonzero(np.asarray(st.g) <= max(ACTIVE_G, st.config.tol_feasibility))
    return np.vstack([st.jac_eq, st.jac_ineq[act]]) if st.n_eq + act.size else np.zeros((0, st.n))


def directions(st: OptState) -> np.ndarray:
    """(k, n) poll directions, max |v_j| = 1 (rows of zeros where nothing is free)."""
    cfg = st.config
    k = cfg.poll_directions
    tol = cfg.active_bound_tol
    free = (st.x - st.lower > tol) & (st.upper - st.x > tol)
    A = _active(st)[:, free]
    Q = np.linalg.qr(A.T)[0] if A.shape[0] else np.zeros((int(free.sum()), 0))

    def tangent(v):
        v = v - Q @ (Q.T @ v)
        m = float(np.max(np.abs(v), initial=0.0))
        out = np.zeros(st.n)
        if m > 0:
            out[free] = v / m
        return out
    rng = np.random.default_rng([int(cfg.poll_seed), int(st.iteration)])
    rows = [tangent(-np.asarray(st.grad)[free])]
    rows += [tangent(rng.standard_normal(int(free.sum()))) for _ in range(k - 1)]
    return np.array(rows)


def plan(st: OptState) -> list[tuple[int, float, np.ndarray | None]]:
    """The poll's requests in order, as (var, step, point): first the coordinate moves
    x +- t e_i that stay inside the bounds (var = i, point None: a "perturb" request, so a
    worker restarts from its prefix snapshot), then x +- t v_j for ``directions`` (var -1)."""
    t = st.config.poll_step
    out: list[tuple[int, float, np.ndarray | None]] = []
    for i in range(st.n):
        for step in (t, -t):
            if st.lower[i] <= st.x[i] + step <= st.upper[i]:
                out.append((i, step, None))
    for v in directions(st):
        for sign in (1.0, -1.0):
            out.append((-1, 0.0, np.clip(st.x + sign * t * v, st.lower, st.upper)))
    return out


def start(st: OptState, kw: dict) -> OptState:
    return dataclasses.replace(st, phase=Phase.POLL, **kw)


def tell(st: OptState, batch, results, usable, kw: dict, accept) -> OptState:
    """Accept the best poll point that beats the margin, else converge by "poll"."""
    cfg = st.config
    best_j, best_gain = -1, -math.inf
    for j, req in enumerate(batch.requests):
        if not usable[j][0]:
            continue
        r = results[j]
        update_best(kw, st, req.point(st.x), r.cost, r.eq, r.ineq)
        if not feasible(st, r.eq, r.ineq):
            continue
        gain = (st.f - r.cost) / max(abs(st.f), 1.0)  # relative; absolute where |f| < 1
        if gain > best_gain:
            best_j, best_gain = j, gain
    kw["poll_gain"] = best_gain if best_j >= 0 else math.nan
    if best_j >= 0 and best_gain > cfg.poll_margin:
        r = results[best_j]
        back = dataclasses.replace(st, phase=Phase.LINE_SEARCH, b_reset=False,
                                   radius=float(cfg.max_step))
        return accept(back, kw, 1.0, batch.requests[best_j].point(st.x), r.cost, r.eq, r.ineq, r.res)
    found = (f"best feasible poll point {best_gain:+.3g} x |f|" if best_j >= 0
             else "no poll point feasible")
    return end(st, Status.CONVERGED, "poll",
               f"poll at iteration {st.iteration}: {len(batch.requests)} points (x +- "
               f"{cfg.poll_step:g} e_i inside the bounds, and along minus the projected gradient "
               f"and {cfg.poll_directions - 1} random tangent directions), {found} <= margin "
               f"{cfg.poll_margin:g}, after the line search reached its accuracy limit", **kw)
