"""What a run, or a pipeline of runs (deploy/walking/chain.sh's stages), cost: CPU-hours, wall
time, workers, iterations, rollouts, and where the CPU went.

Read from each run's own records only: the iteration log (coordinator/iterlog.py rows, one per
batch, earlier attempts of a resumed run included) and result.json when the run has ended. Pure
apart from ``read_run``: rows in, a JSON-ready dict out.

CPU counted: the workers' CPU of accepted results (rollouts, prefix restarts, the job's
handling inside the worker) and the coordinator's tell (QP, quasi-Newton updates, linear
algebra). Not counted: the coordinator's dispatch between tells (leases, results, its zenoh
threads: `gaitopt bench dispatch` gives it per job), rejected or duplicated results, and the
results of a batch interrupted by a kill that its resumed run restored from the journal (their
CPU was spent before the kill, and no iteration row holds it), so a resumed run's CPU is a
slight undercount.
Wall ("active"): the time batches were served, told and checkpointed, so the pauses of a run
interrupted and resumed later are left out; "span" is first row to last row, pauses included.
"""
from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from pathlib import Path

from .profile import profile


def run_ledger(name: str, rows: Sequence[Mapping], result: Mapping | None) -> dict:
    """One run's figures. rows: its iteration rows in log order; result: its result.json
    (None while it runs or after an interruption). Times in hours (unrounded), the shares
    fractions of cpu_h; iterations and rollouts as the run's last row counts them."""
    prof = profile(rows)
    tot, by = prof["total"], prof["by_phase"]
    last = rows[-1] if rows else {}
    worker_h = tot["worker_cpu_s"] / 3600.0
    tell_h = tot["tell_cpu_s"] / 3600.0
    cpu_h = worker_h + tell_h
    grad = by.get("gradient", {})

    def share(x_h: float) -> float | None:
        return x_h / cpu_h if cpu_h > 0 else None
    if result is not None:
        state = "converged" if result.get("success") else str(result.get("status", "ended"))
    else:
        state = "unfinished" if rows else "not started"
    return {
        "name": name, "state": state,
        "iterations": int(last.get("iteration") or 0),
        "rollouts": int(last.get("evaluations") or 0),
        "batches": tot["batches"],
        # rows of logs written before the time fields existed: their CPU is unknown (not 0)
        "batches_without_cpu": sum(1 for r in rows if not isinstance(r.get("worker_cpu_s"), (int, float))),
        "workers_max": max((int(r.get("workers") or 0) for r in rows), default=0),
        "cost": (result or last).get("cost"),
        "max_violation": (result or last).get("max_violation"),
        "cpu_h": cpu_h,
        "worker_cpu_h": worker_h,
        "coordinator_tell_cpu_h": tell_h,
        "active_wall_h": (tot["serve_s"] + tot["tell_s"] + tot["checkpoint_s"]) / 3600.0,
        "span_h": (float(last.get("time", 0.0)) - float(rows[0].get("time", 0.0))) / 3600.0 if rows else 0.0,
        # where the CPU went: finite-difference gradients (prefix restarts) vs every other
        # batch (line-search trials, corrections, Broyden steps' trials: full rollouts)
        "share_gradient_rollouts": share(float(grad.get("worker_cpu_s", 0.0)) / 3600.0),
        "share_other_rollouts": share((tot["worker_cpu_s"] - float(grad.get("worker_cpu_s", 0.0))) / 3600.0),
        "share_tell": share(tell_h),
        "worker_cpu_per_rollout_ms": None if tot["worker_cpu_per_job_s"] is None
        else 1e3 * tot["worker_cpu_per_job_s"],
        "message": (result or {}).get("message", ""),
    }


def ledger(runs: Sequence[dict]) -> dict:
    """The pipeline's figures: {"runs": run_ledger dicts in order, "total": their sums}."""
    keys = ("cpu_h", "worker_cpu_h", "coordinator_tell_cpu_h", "active_wall_h", "rollouts",
            "iterations", "batches")
    total = {k: sum(r[k] for r in runs) for k in keys}
    total["workers_max"] = max((r["workers_max"] for r in runs), default=0)
    total["runs"] = len(runs)
    total["runs_without_cpu"] = [r["name"] for r in runs if r["batches_without_cpu"]]
    total["unfinished"] = [r["name"] for r in runs if r["state"] in ("unfinished", "not started")]
    return {"runs": list(runs), "total": total}


def is_run_dir(path: Path) -> bool:
    return (path / "config.toml").is_file()


def read_run(run_dir: Path) -> dict:
    """run_ledger of one run directory (its iteration log and result.json). ValueError naming
    the file when result.json is not JSON; a killed writer's iteration log is read up to its
    last whole record (coordinator.iterlog)."""
    return _read_run(run_dir)[0]


def _result(run_dir: Path) -> dict | None:
    """The run's result.json, None before it has one; ValueError naming the file if it is not
    a JSON object."""
    res_path = run_dir / "result.json"
    if not res_path.is_file():
        return None
    try:
        result = json.loads(res_path.read_text())
    except ValueError as exc:
        raise ValueError(f"{res_path}: not a JSON result ({exc})") from None
    if not isinstance(result, dict):
        raise ValueError(f"{res_path}: not a JSON result (a {type(result).__name__}, not an object)")
    return result


def _read_run(run_dir: Path) -> tuple[dict, float]:
    """(run_ledger of the run, when it started: its first iteration row, else its config's
    modification time, s since the epoch)."""
    rows, why = _rows(run_dir)
    out = run_ledger(run_dir.name, rows, _result(run_dir))
    out["path"], out["log_error"] = str(run_dir), why
    started = float(rows[0].get("time", 0.0)) if rows else (run_dir / "config.toml").stat().st_mtime
    return out, started


def _rows(run_dir: Path) -> tuple[list, str]:
    """The iteration rows of a run and "" , or [] and why its log cannot be read (a file cut
    inside its magic bytes, say: that run counts as without rows, the others still count)."""
    from . import iterlog
    log = run_dir / "iterations.mcap"
    if not log.is_file():
        return [], ""
    try:
        return list(iterlog.read_iterations(log)), ""
    except ValueError as exc:
        return [], f"{log}: {exc}"


def _groups(paths: Sequence[Path]) -> list[tuple[bool, list[Path]]]:
    """(from a base dir, its run dirs) per named path; ValueError naming a path that is
    neither a run directory nor a directory holding some."""
    out = []
    for p in paths:
        p = Path(p)
        if is_run_dir(p):
            out.append((False, [p]))
            continue
        if not p.is_dir():
            raise ValueError(f"{p}: no such directory")
        subs = sorted(d for d in p.iterdir() if d.is_dir() and is_run_dir(d))
        if not subs:
            raise ValueError(f"{p}: neither a run directory (config.toml) nor a directory of runs")
        out.append((True, subs))
    return out


def read_runs(paths: Sequence[Path]) -> list[dict]:
    """read_run of every run directory named, or held one level below a named directory (a
    chain's BASE_DIR), each read once; a base dir's runs in the order they started (their
    first iteration row, else their config's modification time: the order chain.sh ran
    them); a run named twice (or with its base dir) once."""
    out, seen = [], set()
    for from_base, dirs in _groups(paths):
        docs = []
        for d in dirs:
            if d.resolve() in seen:
                continue
            seen.add(d.resolve())
            doc, started = _read_run(d)
            docs.append((started, d.name, doc))
        if from_base:
            docs.sort(key=lambda t: (t[0], t[1]))
        out.extend(doc for _, _, doc in docs)
    return out


def format_ledger(doc: Mapping) -> str:
    """A table for the terminal: one line per run, then the total."""
    head = (f"{'run':<20} {'state':<11} {'iters':>5} {'rollouts':>9} {'workers':>7} "
            f"{'CPU h':>7} {'active h':>8} {'span h':>7} {'grad':>5} {'other':>5} {'tell':>5}  cost")
    lines = [head]

    def pct(v):
        return "   -" if v is None else f"{100 * v:4.0f}%"
    for r in doc["runs"]:
        cost = "-" if r["cost"] is None else f"{r['cost']:.6g}"
        mark = "*" if r["batches_without_cpu"] else " "
        lines.append(f"{r['name'][:20]:<20} {r['state'][:11]:<11} {r['iterations']:>5} {r['rollouts']:>9} "
                     f"{r['workers_max']:>7} {r['cpu_h']:>6.2f}{mark} {r['active_wall_h']:>8.2f} {r['span_h']:>7.2f} "
                     f"{pct(r['share_gradient_rollouts'])} {pct(r['share_other_rollouts'])} "
                     f"{pct(r['share_tell'])}  {cost}")
    t = doc["total"]
    lines.append(f"{'total':<20} {str(t['runs']) + ' runs':<11} {t['iterations']:>5} {t['rollouts']:>9} "
                 f"{t['workers_max']:>7} {t['cpu_h']:>6.2f}{'*' if t['runs_without_cpu'] else ' '} "
                 f"{t['active_wall_h']:>8.2f}")
    if t["runs_without_cpu"]:
        lines.append("* CPU not recorded for some batches (logs older than the time fields): "
                     + ", ".join(t["runs_without_cpu"]))
    if t["unfinished"]:
        lines.append("unfinished: " + ", ".join(t["unfinished"]))
    for r in doc["runs"]:
        if r.get("log_error"):
            lines.append(f"{r['name']}: iteration log not read: {r['log_error']}")
    lines.append("CPU h = workers' CPU of accepted results + the coordinator's tell; active h leaves "
                 "out pauses between resumes; grad/other/tell: shares of CPU h")
    return "\n".join(lines)
