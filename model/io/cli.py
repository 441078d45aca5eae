"""`gaitopt model info`, `gaitopt simulate` and `gaitopt bench rollout`."""
from __future__ import annotations

import argparse
import json
import statistics
import sys
import time

import numpy as np

from model.actuators import MUSCLE_SET
from model.configtools import ConfigError, load_toml
from model.symmetry import constraint_names


def _gait_config(path: str | None):
    from model.configtools import from_mapping
    from model.problem import GaitConfig
    if not path:
        return GaitConfig()
    data = load_toml(path)
    return from_mapping(GaitConfig, data.get("gait", {}), f"{path} [gait]")


def load_controls(path: str, n: int) -> np.ndarray:
    """A controls file: .npy float64 vector of n values in [0, 1], or a run's result.json (its
    "x", written exactly: JSON floats round-trip); clear errors otherwise."""
    if str(path).endswith(".json"):
        x = _result_x(path)
    else:
        try:
            x = np.load(path, allow_pickle=False)
        except FileNotFoundError:
            raise ConfigError(f"{path}: controls file not found") from None
        except ValueError as exc:
            raise ConfigError(f"{path}: not a .npy array file ({exc})") from None
    if x.dtype != np.float64 or x.shape != (n,):
        raise ConfigError(f"{path}: controls must be a float64 vector of shape ({n},), got {x.dtype} {x.shape}")
    bad = np.flatnonzero(~np.isfinite(x) | (x < 0) | (x > 1))
    if bad.size:
        raise ConfigError(f"{path}: controls must be finite and in [0, 1]; first bad index {bad[0]} = {x[bad[0]]!r}")
    return x


def muscle_rows() -> list[dict]:
    """One row per actuator: name, members, parameters, crossed coordinates and the moment
    arms r = -dL/dq [m] at the default posture (all coordinates 0), from the exact paths."""
    from model import actuators
    from model import gait2354 as g
    from model.geometry import muscle_coordinates
    from model.paths import ExactGeometry
    table = g.muscle_table()
    _, arms = ExactGeometry().evaluate(np.zeros(g.N_DOF))
    rows = []
    for i, name in enumerate(g.MUSCLES):
        mem = [m.muscle if m.part == "whole" else f"{m.muscle} ({m.part})" for m in actuators.members() if m.actuator == i]
        coords = [g.COORDINATES[c] for c in muscle_coordinates()[i]]
        rows.append({"name": name, "members": mem, "fmax_n": float(table.fmax[i]), "lopt_m": float(table.lopt[i]),
                     "tendon_slack_m": float(table.lts[i]), "pennation_rad": float(table.alpha0[i]),
                     "coordinates": coords,
                     "moment_arms_m": {c: float(arms[i, g.COORD_INDEX[c]]) for c in coords}})
    return rows


def cmd_muscles(args) -> int:
    rows = muscle_rows()
    if args.json:
        print(json.dumps({"muscle_set": MUSCLE_SET, "actuators": rows}))
        return 0
    print(f"muscle set: {MUSCLE_SET}; moment arms r = -dL/dq at the default posture, cm")
    for r in rows:
        arms = ", ".join(f"{c} {100 * v:+.2f}" for c, v in r["moment_arms_m"].items())
        print(f"{r['name']:9s} Fmax {r['fmax_n']:6.0f} N  lopt {100 * r['lopt_m']:5.2f} cm  "
              f"lts {100 * r['tendon_slack_m']:5.2f} cm  pennation {np.rad2deg(r['pennation_rad']):4.1f} deg  "
              f"[{' + '.join(r['members'])}]  {arms}")
    return 0


def cmd_guess(args) -> int:
    """Static optimisation along the measured half cycle -> an .npy of the 810 controls."""
    from model.gait2354 import GRAVITY
    from model.initial_guess import static_guess
    from model.problem import GaitProblem
    prob = GaitProblem(_gait_config(args.config))
    try:
        g = static_guess(prob, n_samples=args.samples)
        np.save(args.out, g.x)
        ev = prob.evaluate(g.x)
    finally:
        prob.close()
    bw = prob.sim.body.mass * GRAVITY
    out = {"out": str(args.out), "samples": int(len(g.t)),
           "reserve_rms_nm": float(np.sqrt(np.mean(g.residual[:, 6:] ** 2))),
           "grf_vertical_bw_median": float(np.median(g.grf[:, :, 1].sum(axis=1) / bw)),
           "replay": {"ok": ev.ok, "cost": ev.cost,
                      "max_violation": float(np.max(np.abs(prob.constraints_of(ev)), initial=0.0)),
                      "min_pelvis_height_m": ev.info.get("min_pelvis_height_m"), "fell": ev.reason == "fell"}}
    print(json.dumps(out) if args.json else
          f"wrote {args.out}: reserve torques {out['reserve_rms_nm']:.1f} N m RMS; replayed open loop: cost "
          f"{ev.cost:.1f}, max violation {out['replay']['max_violation']:.2f}, lowest pelvis "
          f"{out['replay']['min_pelvis_height_m']:.3f} m")
    return 0


def cmd_info(args) -> int:
    from model import gait2354 as g
    from model.problem import GaitProblem
    cfg = _gait_config(args.config)
    prob = GaitProblem(cfg)
    info = {
        "dof": g.N_DOF, "muscles": g.N_MUSCLES, "muscle_set": MUSCLE_SET, "mass_kg": g.TOTAL_MASS,
        "coordinates": list(g.COORDINATES), "muscle_names": list(g.MUSCLES),
        "controls": prob.spec.n, "constraints": prob.spec.n_eq,
        "controls_layout": "x[m*(nodes-1)+k] = excitation node k of muscle m (k < nodes-1, the last node is tied to "
                           "the mirror muscle's first); x[54*(nodes-1)+m] = initial activation of muscle m",
        "control_names": list(prob.spec.variable_names), "constraint_names": list(prob.spec.eq_names),
        "nodes": cfg.nodes, "duration_s": cfg.duration_s, "dt_s": cfg.dt_s, "model_version": g.MODEL_VERSION,
    }
    if args.json:
        print(json.dumps(info))
    else:
        for k in ("dof", "muscles", "muscle_set", "mass_kg", "controls", "constraints", "nodes", "duration_s", "dt_s", "model_version"):
            print(f"{k:>14}: {info[k]}")
        print(f"{'layout':>14}: {info['controls_layout']}")
    return 0


def _result_x(path: str) -> np.ndarray:
    try:
        doc = json.loads(open(path).read())
    except FileNotFoundError:
        raise ConfigError(f"{path}: controls file not found") from None
    except (OSError, ValueError) as exc:
        raise ConfigError(f"{path}: not a readable JSON file ({exc})") from None
    if not isinstance(doc, dict) or not isinstance(doc.get("x"), list) \
            or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in doc["x"]):
        raise ConfigError(f"{path}: expected a run's result.json with its controls as a list of numbers "
                          f"under \"x\"")
    return np.array(doc["x"], dtype=np.float64)


def cmd_simulate(args) -> int:
    from model import gait2354 as g
    from model.problem import GaitProblem
    cfg = _gait_config(args.config)
    prob = GaitProblem(cfg)
    x = load_controls(args.controls, prob.spec.n) if args.controls else prob.spec.x0
    ev, traj = prob.simulate(x)  # recorded: the walking criteria below read the trajectory
    terms = ("basal", "activation", "maintenance", "shortening", "work")
    metabolic = {t: ev.info.get(f"metabolic_{t}_J", float("nan")) for t in terms}
    metabolic["total"] = ev.info.get("metabolic_total_J", float("nan"))
    # positive and negative muscle work, J per half cycle (work = their sum; the cost uses work)
    metabolic["work_positive"] = ev.info.get("metabolic_work_positive_J", float("nan"))
    metabolic["work_negative"] = ev.info.get("metabolic_work_negative_J", float("nan"))
    c = prob.constraints_of(ev)  # the 90 terminal constraints (residuals in a feasibility stage)
    out = {
        "ok": ev.ok, "cost": ev.cost, "constraint_norm": float(np.linalg.norm(c)),
        "max_violation": float(np.max(np.abs(c), initial=0.0)),
        "constraints": [float(v) for v in c], "metabolic": metabolic,
        "distance_m": ev.info.get("distance_m", float("nan")), "speed_m_s": ev.info.get("speed_m_s", float("nan")),
        "ligament_penalty": ev.info.get("ligament_penalty", float("nan")),
        "fell": bool(ev.info.get("fell", 1.0) > 0.5) or not ev.ok, "reason": ev.reason,
    }
    for k in ("paper_cost", "tracking_cost", "tracking_rms_deg"):  # a tracking config only
        if k in ev.info:
            out[k] = ev.info[k]
    if ev.ok:
        from .walkcheck import walk_check
        out["walk_check"] = walk_check(traj).to_json()
    if getattr(args, "stability", False):
        out["stability"] = _stability(prob, x)
    if args.out:
        from .record import write_trajectory_mcap
        from .record_run import git_commit
        meta = {"cost": repr(ev.cost), "constraint_violation": repr(out["max_violation"]),
                "model_version": g.MODEL_VERSION, "config": json.dumps(_cfg_dict(cfg)), "git_commit": git_commit(),
                # exact terminal residuals in the paper's units, for export/report's check
                "terminal_eq": json.dumps([float(v) for v in prob.terminal_eq(c)]),
                "terminal_names": json.dumps(constraint_names())}
        write_trajectory_mcap(args.out, traj, meta)
        out["mcap"] = str(args.out)
    if args.json:
        print(json.dumps(out))
    else:
        print(f"cost {out['cost']:.6g}  |c| {out['constraint_norm']:.4g}  distance {out['distance_m']:.3f} m  "
              f"speed {out['speed_m_s']:.3f} m/s  fell {out['fell']}  {out['reason']}")
        if "tracking_rms_deg" in out:
            print(f"tracking: {out['tracking_rms_deg']:.2f} deg RMS ({out['tracking_cost']:.6g} of the cost); "
                  f"paper's cost {out['paper_cost']:.6g} J/m")
        print("metabolic (J per half cycle): " + ", ".join(f"{k} {v:.1f}" for k, v in metabolic.items()))
        if "stability" in out:
            st = out["stability"]
            for foot, r in st["feet"].items():
                print(f"contact step, {foot} foot: largest spectral radius {r['max_rho']:.4f} at t = {r['at_s']:.3f} s"
                      f" ({'UNSTABLE: perturbations grow ' + format(r['max_growth_per_s'], '.0f') + '/s' if r['max_growth_per_s'] else 'stable'});"
                      f" unstable in {100 * r['unstable_fraction']:.0f} % of {st['samples']} samples")
            h = st["half_step"]
            print(f"at dt = {h['dt_s']:g} s: cost {h['cost']:.6g} ({h['cost_change']:+.2%}), max violation {h['max_violation']:.4g}")
    return 0 if ev.ok else 1


def _stability(prob, x: np.ndarray) -> dict:
    """simulate --stability: the explicit contact step's spectral radius along the rollout of
    the problem just simulated (model.stability; it starts its own rollout) and the same
    controls at half the step (a step-size check)."""
    import dataclasses

    from model.problem import GaitProblem
    from model.stability import rollout_stability
    cfg = prob.config
    out = rollout_stability(prob, x, every=max(1, int(round(0.005 / cfg.dt_s))))
    half = GaitProblem(dataclasses.replace(cfg, dt_s=cfg.dt_s / 2))
    try:
        ev = half.evaluate(x)
        c = half.constraints_of(ev)
    finally:
        half.close()
    out["half_step"] = {"dt_s": cfg.dt_s / 2, "cost": ev.cost, "cost_change": ev.cost / out["cost"] - 1.0,
                        "max_violation": float(np.max(np.abs(c), initial=0.0)), "ok": ev.ok}
    return out


def _cfg_dict(cfg) -> dict:
    from model.configtools import to_mapping
    return to_mapping(cfg)


def bench_rollout(config=None, repeats: int = 7, peer: str | None = None, engine: str = "capi") -> dict:
    """CPU time of full rollouts and of a restart from the snapshot halfway through, the engine
    floor (model.body.EngineFloor: the reference body of the team's engine_floor tool) measured
    in the same run, interleaved with the rollouts (one floor measure after each rollout, so a
    drift of the machine's speed hits both), and a per-step profile. floor_ratio = median
    rollout / median floor; engine_floor_ms is that median (engine_floor_ms_min: the tool's own
    best-of figure). peer="opensim": also OpenSim's forward simulation (model.peer). engine: how
    PyBullet is driven (model.rollout.Simulator; "python" is the per-step loop through the
    pybullet module, for comparison)."""
    from model.body import EngineFloor
    from model.problem import GaitConfig, GaitProblem
    from model.rollout import profile_steps
    prob = GaitProblem(config or GaitConfig(), engine=engine)
    x = prob.spec.x0
    prob.evaluate(x)  # warm-up: builds the body and solves the initial state
    floor = EngineFloor()
    try:
        floor.cpu_ms(prob.n_steps)  # warm-up
        full, floors = [], []
        for _ in range(repeats):
            t0 = time.process_time()
            prob.evaluate(x)
            full.append(time.process_time() - t0)
            floors.append(1e-3 * floor.cpu_ms(prob.n_steps))
    finally:
        floor.close()
    nom = prob.nominal(x)
    k_half = prob.layout.free_nodes // 2 + 1  # node whose influence starts at T/2 (for 15 nodes)
    idx = prob.layout.excitation_index(0, k_half)
    restart = []
    for _ in range(repeats):
        t0 = time.process_time()
        prob.evaluate_perturbed(nom, idx, 1e-4)
        restart.append(time.process_time() - t0)
    u_hist, a0 = prob._excitations(x)
    init = prob.initial
    prof = profile_steps(prob.sim, prob.sim.start(init.q, init.qd, a0), u_hist, prob.n_steps)
    med, fmed = statistics.median(full), statistics.median(floors)
    out = {
        "rollout_cpu_ms": 1e3 * med, "rollout_cpu_ms_min": 1e3 * min(full),
        "engine_floor_ms": 1e3 * fmed, "engine_floor_ms_min": 1e3 * min(floors), "floor_ratio": med / fmed,
        "realtime_factor": prob.config.duration_s / med, "restart_cpu_ms": 1e3 * statistics.median(restart),
        "restart_from_s": prob.restart_step(idx) * prob.config.dt_s, "steps": prob.n_steps,
        "us_per_step": 1e6 * med / prob.n_steps, "repeats": repeats,
        "profile_us_per_step": {k: (round(v, 2) if isinstance(v, float) else v) for k, v in prof.items()},
    }
    prob.close()
    if peer is not None:
        from model.peer import peer_forward_cpu_s
        pr = peer_forward_cpu_s(peer, prob.config.duration_s)
        out["peer"] = pr
        if pr.get("cpu_s"):
            out["peer_ratio"] = pr["cpu_s"] / med
    return out


def cmd_bench_rollout(args) -> int:
    res = bench_rollout(_gait_config(args.config), args.repeats, args.peer, args.engine)
    if args.json:
        print(json.dumps(res))
    else:
        for k, v in res.items():
            print(f"{k:>20}: {v:.4g}" if isinstance(v, float) else f"{k:>20}: {v}")
    if args.peer and not res.get("peer", {}).get("cpu_s"):
        print(f"gaitopt bench rollout: --peer {args.peer}: {res['peer']['error']}", file=sys.stderr)
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    """Add the model's commands to the `gaitopt` parser."""
    m = sub.add_parser("model", help="facts about the walking model")
    msub = m.add_subparsers(dest="model_cmd", required=True, metavar="WHAT")
    info = msub.add_parser("info", help="sizes, names and control layout")
    info.add_argument("--config", help="run TOML with a [gait] section")
    info.add_argument("--json", action="store_true")
    info.set_defaults(func=cmd_info)
    mus = msub.add_parser("muscles", help="the 54 actuators: members, parameters, moment arms at the default posture")
    mus.add_argument("--json", action="store_true")
    mus.set_defaults(func=cmd_muscles)
    gs = msub.add_parser("guess", help="a starting point: static optimisation along the measured half cycle")
    gs.add_argument("--config", help="run TOML with a [gait] section")
    gs.add_argument("--out", required=True, help="write the 810 controls here (.npy)")
    gs.add_argument("--samples", type=int, default=57, help="time samples over the half cycle (default 57)")
    gs.add_argument("--json", action="store_true")
    gs.set_defaults(func=cmd_guess)
    sim = sub.add_parser("simulate", help="simulate one half cycle and print cost and constraints")
    sim.add_argument("--config", help="run TOML with a [gait] section")
    sim.add_argument("--controls", help=".npy float64 vector of the 810 controls, or a run's result.json "
                                        "(its x; default: the initial guess)")
    sim.add_argument("--out", help="write the trajectory as MCAP here")
    sim.add_argument("--json", action="store_true")
    sim.add_argument("--stability", action="store_true",
                     help="also report the explicit contact step's stability along the rollout "
                          "(spectral radius per foot, model.stability) and the cost at half the step")
    sim.set_defaults(func=cmd_simulate)
    rec = sub.add_parser("record", help="simulate a finished run's x and write RUN_DIR/best.mcap")
    rec.add_argument("run_dir")
    rec.set_defaults(func=cmd_record)


def cmd_record(args) -> int:
    from .record_run import git_commit, record_run
    out = record_run(args.run_dir, git_commit())
    if out is None:
        print(f"gaitopt record: {args.run_dir}: problem has no trajectory to record")
        return 0
    print(f"wrote {out}")
    return 0


def register_bench(bench_sub: argparse._SubParsersAction) -> None:
    """Add `bench rollout`."""
    b = bench_sub.add_parser("rollout", help="CPU time of one half-cycle rollout and of a mid-way restart")
    b.add_argument("--config", help="run TOML with a [gait] section")
    b.add_argument("--repeats", type=int, default=7)
    b.add_argument("--json", action="store_true")
    b.add_argument("--peer", choices=["opensim"], help="also time OpenSim's forward simulation of the model over "
                   "the same half cycle (needs the optional extra: pip install 'gaitopt[peer]')")
    b.add_argument("--engine", choices=["capi", "python"], default="capi",
                   help="drive PyBullet through its C API in compiled stretches (default) or through the "
                   "pybullet module one step at a time (the same bits; for comparison)")
    b.set_defaults(func=cmd_bench_rollout)
