"""`gaitopt fdcheck`: measure, at one point, the usable finite-difference step band and the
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

import argparse
import json
import sys
import time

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


def _load_x(src: str | None, problem) -> np.ndarray:
    if not src:
        return problem.spec.x0.copy()
    from types import SimpleNamespace

    from coordinator.warmstart import load_x0
    x, _ = load_x0(src, SimpleNamespace(name="gait", n=problem.spec.n))
    return np.clip(x, problem.spec.lower, problem.spec.upper)


def cmd_fdcheck(args) -> int:
    from .configtools import from_mapping, load_toml
    from .problem import GaitConfig, GaitProblem
    data = load_toml(args.config) if args.config else {}
    prob = GaitProblem(from_mapping(GaitConfig, data.get("gait", {}), f"{args.config} [gait]"))
    try:
        x = _load_x(args.x, prob)
        cols = [int(c) for c in args.columns.split(",")] if args.columns else default_columns(prob, args.k)
        t0 = time.process_time()
        rep = {"point": args.x or "default x0", "band": step_band(prob, x, cols)}
        rep["band_cpu_s"] = time.process_time() - t0
        if args.svd:
            t1 = time.process_time()
            J = constraint_jacobian(prob, x, args.h)
            rep["jacobian_step"] = args.h
            rep["svd"] = singular_values(J, args.velocity_scale)
            rep["jacobian_cpu_s"] = time.process_time() - t1
            if args.save_jacobian:
                np.save(args.save_jacobian, J, allow_pickle=False)
    finally:
        prob.close()
    if args.json:
        print(json.dumps(rep))
        return 0
    b = rep["band"]
    print(f"point: {rep['point']}  cost {b['cost']:.6g}  max |c| {b['max_violation']:.3g} (rad, rad/s, 1)")
    print("relative change of the forward quotient (cost + 90 constraints) to the next smaller step:")
    print(f"{'column':>28} " + " ".join(f"{h:>8.0e}" for h in b["steps"][:-1])
          + "   band (rel < 1 %), best h, noise")
    for c in b["columns"]:
        cells = " ".join("    fail" if r is None else f"{r:8.1e}" for r in c["rel_to_next"])
        band = f"{min(c['band']):.0e}..{max(c['band']):.0e}" if c["band"] else "none"
        print(f"{c['name'][:28]:>28} {cells}   {band}  best {c['best_step']:.0e}  "
              f"eps~{c['noise_estimate'] or float('nan'):.1e}")
    if "svd" in rep:
        for name, s in rep["svd"].items():
            sv = s["singular_values"]
            print(f"singular values ({name}): max {s['max']:.3g}, min {s['min']:.3g}, condition "
                  f"{s['condition'] or float('inf'):.3g}, above 1e-3 max: {s['rank_1e-3']}, above 1e-6 max: "
                  f"{s['rank_1e-6']} of {len(sv)}; row norms (min/median/max) "
                  + ", ".join(f"{k} {v[0]:.2g}/{v[1]:.2g}/{v[2]:.2g}" for k, v in s["row_norm_by_kind"].items()))
            print("  deciles: " + " ".join(f"{sv[int(q * (len(sv) - 1))]:.2g}" for q in np.linspace(0, 1, 11)))
    print(f"cpu: band {rep['band_cpu_s']:.1f} s" + (f", jacobian {rep['jacobian_cpu_s']:.1f} s" if "svd" in rep else ""))
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("fdcheck", help="finite-difference step band and singular values of the "
                       "terminal-constraint Jacobian at a point (gait)")
    p.add_argument("--config", help="run config TOML whose [gait] section defines the problem")
    p.add_argument("--x", metavar="PATH", help="the point: a run's result.json, RUN_DIR or .npy "
                   "(default: the problem's x0)")
    p.add_argument("--k", type=int, default=10, help="number of columns for the step band (default 10)")
    p.add_argument("--columns", help="comma-separated column indices instead of --k spread ones")
    p.add_argument("--svd", action="store_true", help="also the full Jacobian and its singular values")
    p.add_argument("--h", type=float, default=1e-4, help="step of the full Jacobian (default 1e-4)")
    p.add_argument("--velocity-scale", type=float, default=3.0,
                   help="rad/s divisor of the rate rows for the scaled SVD (default 3)")
    p.add_argument("--save-jacobian", metavar="FILE.npy", help="write the (90, n) Jacobian")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_fdcheck)
