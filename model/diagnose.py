"""What `gaitopt fdcheck` measures (its command line: deploy/fdcheck.py), at one point, the usable finite-difference step band and the
singular values of the scaled terminal-constraint Jacobian (issue 8, "Measure before choosing";
the method of notes-converging-shooting.md section 3 and Gill, Murray & Wright, Practical
Optimization 1981, section 8.6: a forward difference has truncation error ~ h |f''| / 2 and
cancellation error ~ 2 eps_f / h, so the quotient is flat over the usable band and scatters
below it).

Step band: for a few columns i (spread over the excitation nodes and initial activations) and
steps h = 1e-2 .. 1e-8 the forward quotients D_h = (F(x + h e_i) - F(x)) / h of the cost and of
the 90 constraints (rad, rad/s, 1) are compared between neighbouring steps:
rel(h) = |D_h - D_h'|_2 / max(|D_h|_2, |D_h'|_2). A step whose rel to both neighbours is below
1 % lies in the band; ``best_step`` is the h whose quotient agrees best with the next smaller
one (below it cancellation noise grows). eps_f ~ |D_hmin - D_best|_inf * h_min estimates the
noise floor.

Jacobian: all n columns at one step (default 1e-4) through the problem's snapshot restarts;
singular values of J as the paper states the constraints (rad, rad/s, 1) and with the 18 rate
rows divided by ``--velocity-scale`` rad/s (default 3, the notes' suggestion), plus rank counts.
All evaluations run in this process (CPU: ~n restarts of ~35 ms for the Jacobian).
"""
from __future__ import annotations

import numpy as np

STEPS = (1e-2, 3e-3, 1e-3, 3e-4, 1e-4, 3e-5, 1e-5, 3e-6, 1e-6, 1e-7, 1e-8)
BAND_REL = 0.01


def _signed(x: np.ndarray, i: int, h: float) -> float:
    return h if x[i] + h <= 1.0 else -h


def default_columns(problem, k: int = 10) -> list[int]:
    """k columns spread evenly over the control vector (all muscles, early to late nodes, the
    last ones being initial activations)."""
    n = problem.spec.n
    return sorted({int(round(v)) for v in np.linspace(0, n - 1, k)})


def step_band(problem, x: np.ndarray, columns, steps=STEPS) -> dict:
    """Per column: the quotients' agreement between neighbouring steps; see the module doc."""
    nom = problem.nominal(x)
    ev0 = nom.evaluation
    if not ev0.ok:
        raise ValueError(f"the base point does not evaluate: {ev0.reason}")
    f0 = np.concatenate([[ev0.cost], problem.terminal_eq(problem.constraints_of(ev0))])
    out = []
    for i in columns:
        D = []
        for h in steps:
            s = _signed(x, i, h)
            ev = problem.evaluate_perturbed(nom, i, s)
            if not ev.ok:
                D.append(None)
                continue
            hs = (x[i] + s) - x[i]  # the step actually taken, exact in floats
            D.append((np.concatenate([[ev.cost], problem.terminal_eq(problem.constraints_of(ev))]) - f0) / hs)
        rel = []
        for a, b in zip(D[:-1], D[1:]):
            if a is None or b is None:
                rel.append(None)
            else:
                den = max(np.linalg.norm(a), np.linalg.norm(b), 1e-300)
                rel.append(float(np.linalg.norm(a - b) / den))
        in_band = []
        for k in range(len(steps)):
            nb = [r for r in (rel[k - 1] if k > 0 else None, rel[k] if k < len(rel) else None)
                  if r is not None]
            in_band.append(bool(nb) and all(r < BAND_REL for r in nb))
        best = int(np.argmin([r if r is not None else np.inf for r in rel])) if rel else 0
        eps = None
        if D[-1] is not None and D[best] is not None:
            eps = float(np.max(np.abs(D[-1] - D[best])) * steps[-1])
        out.append({"column": int(i), "name": problem.spec.variable_names[i] if problem.spec.variable_names else str(i),
                    "x": float(x[i]), "rel_to_next": rel, "in_band": in_band,
                    "band": [steps[k] for k, b in enumerate(in_band) if b],
                    "best_step": steps[best] if rel else None,
                    "cost_quotients": [None if d is None else float(d[0]) for d in D],
                    "eq_norm_quotients": [None if d is None else float(np.linalg.norm(d[1:])) for d in D],
                    "noise_estimate": eps})
    return {"steps": list(steps), "columns": out, "cost": float(ev0.cost),
            "max_violation": float(np.max(np.abs(problem.terminal_eq(problem.constraints_of(ev0)))))}


def constraint_jacobian(problem, x: np.ndarray, h: float = 1e-4) -> np.ndarray:
    """(n_eq, n) forward-difference Jacobian of the constraints in the paper's units."""
    nom = problem.nominal(x)
    c0 = problem.terminal_eq(problem.constraints_of(nom.evaluation))
    J = np.empty((len(c0), problem.spec.n))
    for i in range(problem.spec.n):
        s = _signed(x, i, h)
        ev = problem.evaluate_perturbed(nom, i, s)
        hs = (x[i] + s) - x[i]
        J[:, i] = (problem.terminal_eq(problem.constraints_of(ev)) - c0) / hs if ev.ok else np.nan
    return J


def singular_values(J: np.ndarray, velocity_scale: float) -> dict:
    """Singular values as stated and with the rate rows divided by velocity_scale."""
    from .symmetry import CONSTRAINED_COORDS
    k = len(CONSTRAINED_COORDS)
    out = {}
    for name, scale in (("paper_units", 1.0), (f"rates_over_{velocity_scale:g}", velocity_scale)):
        Js = J.copy()
        Js[k:2 * k] /= scale
        good = np.all(np.isfinite(Js), axis=0)
        sv = np.linalg.svd(Js[:, good], compute_uv=False)
        smax = float(sv[0])
        row_norms = np.linalg.norm(Js[:, good], axis=1)
        out[name] = {
            "singular_values": [float(v) for v in sv], "max": smax, "min": float(sv[-1]),
            "condition": float(sv[0] / sv[-1]) if sv[-1] > 0 else None,
            "rank_1e-3": int(np.sum(sv > 1e-3 * smax)), "rank_1e-6": int(np.sum(sv > 1e-6 * smax)),
            "row_norm_by_kind": {kind: [float(np.min(row_norms[sl])), float(np.median(row_norms[sl])),
                                        float(np.max(row_norms[sl]))]
                                 for kind, sl in (("q", slice(0, k)), ("qd", slice(k, 2 * k)),
                                                  ("a", slice(2 * k, None)))},
            "columns_failed": int(np.sum(~good))}
    return out
