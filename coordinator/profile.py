"""Where a run's time went, from its iteration log (coordinator/iterlog.py rows).

Each row is one batch: its phase ("gradient" = the finite-difference batch, perturbed rollouts
with prefix restarts; "line_search" = trial points, second-order corrections and Broyden
steps' trials, all full rollouts), its jobs, the wall time the job server spent serving it
(dispatch + the workers' rollouts + results in), the workers' CPU time of its accepted
results, the coordinator's tell (QP, BFGS, linear algebra) and checkpoint times. Rows of
earlier attempts of a resumed run are in the log too, so the totals cover the whole run.
Pure: rows in, a JSON-ready dict out.
"""
from __future__ import annotations

from collections.abc import Iterable, Mapping

#: the per-batch time fields of an iteration row, s
TIME_FIELDS = ("serve_s", "worker_cpu_s", "tell_s", "tell_cpu_s", "checkpoint_s")


def profile(rows: Iterable[Mapping]) -> dict:
    """{"by_phase": {phase: {batches, jobs, restored, serve_s, worker_cpu_s, tell_s,
    tell_cpu_s, checkpoint_s, worker_cpu_per_job_s}}, "total": the same summed,
    "coordinator_share": (tell_s + checkpoint_s) / (serve_s + tell_s + checkpoint_s)}.
    Rows without the time fields (logs written before they existed) are counted as batches
    and jobs only."""
    by: dict[str, dict] = {}
    for r in rows:
        ph = str(r.get("batch_phase") or "unknown")
        d = by.setdefault(ph, {"batches": 0, "jobs": 0, "restored": 0, **{k: 0.0 for k in TIME_FIELDS}})
        d["batches"] += 1
        d["jobs"] += int(r.get("jobs") or 0)
        d["restored"] += int(r.get("restored") or 0)
        for k in TIME_FIELDS:
            v = r.get(k)
            if isinstance(v, (int, float)):
                d[k] += float(v)
    total = {"batches": 0, "jobs": 0, "restored": 0, **{k: 0.0 for k in TIME_FIELDS}}
    for d in by.values():
        for k in total:
            total[k] += d[k]
    for d in (*by.values(), total):
        run = d["jobs"] - d["restored"]
        d["worker_cpu_per_job_s"] = d["worker_cpu_s"] / run if run > 0 else None
    wall = total["serve_s"] + total["tell_s"] + total["checkpoint_s"]
    share = (total["tell_s"] + total["checkpoint_s"]) / wall if wall > 0 else None
    return {"by_phase": by, "total": total, "coordinator_share": share}
