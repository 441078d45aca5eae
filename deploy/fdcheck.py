"""`gaitopt fdcheck`: the command line of model/diagnose.py (the step band and the singular
values of the terminal-constraint Jacobian at a point). Here, not in model/, because the
point may be another run's result or checkpoint, read as a warm start is
(coordinator.warmstart.load_x0)."""
from __future__ import annotations

import argparse
import json
import time
from types import SimpleNamespace

import numpy as np

from model.diagnose import constraint_jacobian, default_columns, singular_values, step_band


def _load_x(src: str | None, problem) -> np.ndarray:
    if not src:
        return problem.spec.x0.copy()
    from coordinator.warmstart import load_x0
    x, _ = load_x0(src, SimpleNamespace(name="gait", n=problem.spec.n))
    return np.clip(x, problem.spec.lower, problem.spec.upper)


def cmd_fdcheck(args) -> int:
    from model.configtools import from_mapping, load_toml
    from model.problem import GaitConfig, GaitProblem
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
