"""A worker's evaluation: one leased job -> its ResultMsg, never an exception.

Pure apart from the problem it runs: everything comes in as arguments (the batch
announcement, the built problem, the job) and the answer goes out as a value; the loop that
fetches and delivers is worker/service.py. Two kinds of failure are told apart (see
protocol.messages.WORKER_ERROR): a failure of this worker (the problem cannot be built, an
exception, an answer of the wrong size) is a worker error, which the coordinator never takes
as the job's answer; an outcome of the model at x (a fall, a diverged rollout, non-finite
values) is the job's answer, deterministic like any other.
"""
from __future__ import annotations

import time
import tomllib
from dataclasses import dataclass
from typing import Any, Callable

import numpy as np

from model.api import value_error
from protocol import messages as m

#: longest reason text a result carries (the codec's limit is 2048 bytes)
REASON_CHARS = 500


@dataclass
class BatchContext:
    """One batch as a worker holds it: its announcement, the problem built from it (None if
    that failed: ``error`` says why) and the base point's nominal run, made once on the first
    perturbation and kept for the others (``Problem.nominal``)."""

    announce: m.BatchAnnounce
    problem: Any  # model.api.Problem, or None
    error: str
    nominal: Any = None
    nominal_error: str = ""
    nominal_done: bool = False


class ProblemCache:
    """Problems built from batch announcements, by (name, digest, config), at most ``keep`` of
    them (a gait problem holds a PyBullet body: memory is bounded on purpose)."""

    def __init__(self, factory: Callable | None = None, keep: int = 2):
        # (name, section, where) -> Problem; model.registry.make_problem unless a benchmark
        # substitutes its own (a module-level function, so spawned children can import it)
        self.factory = factory
        self.keep = keep
        self.problems: dict[tuple[str, str, str], Any] = {}

    def get(self, ann: m.BatchAnnounce) -> tuple[Any, str]:
        """(problem, "") for the announcement, or (None, why it cannot be built or is not the
        problem the run expects)."""
        key = (ann.problem, ann.problem_digest, ann.problem_config_toml)
        if key in self.problems:
            return self.problems[key], ""
        try:
            from model.registry import make_problem
            factory = self.factory or make_problem
            section = tomllib.loads(ann.problem_config_toml) if ann.problem_config_toml else {}
            problem = factory(ann.problem, section, "batch announcement")
        except Exception as exc:  # noqa: BLE001 - reported in every result of the batch
            return None, f"cannot build problem {ann.problem!r}: {type(exc).__name__}: {exc}"
        if problem.spec.digest != ann.problem_digest:
            return None, (f"problem digest mismatch: worker built {problem.spec.digest[:16]}, "
                          f"run expects {ann.problem_digest[:16]}")
        if len(self.problems) >= self.keep:
            self.problems.pop(next(iter(self.problems)))
        self.problems[key] = problem
        return problem, ""


def evaluate_job(ctx: BatchContext, job: m.Job, worker_id: str, run_id: str, token: str = "") -> m.ResultMsg:
    """Evaluate one job of the batch ``ctx``; never raises (failures become ok=False with the
    reason). cpu_s is this process's CPU time for the job, s."""
    t0 = time.process_time()
    spec = getattr(ctx.problem, "spec", None)

    def result(cost, eq, ineq, ok, reason, res=None) -> m.ResultMsg:
        return m.ResultMsg(run_id=run_id, batch_id=ctx.announce.batch_id, index=job.index,
                           worker_id=worker_id, cost=cost, eq=eq, ineq=ineq, ok=ok,
                           reason=reason[:REASON_CHARS], cpu_s=max(0.0, time.process_time() - t0),
                           res=np.zeros(0) if res is None else res, token=token)

    def fail(reason: str, worker_error: bool = True) -> m.ResultMsg:
        # worker_error: a failure of this worker (not of the model at x): never the job's answer
        n_eq, n_ineq = (spec.n_eq, spec.n_ineq) if spec is not None else (0, 0)
        return result(0.0, np.zeros(n_eq), np.zeros(n_ineq), False,
                      (m.WORKER_ERROR + reason) if worker_error else reason)

    if ctx.problem is None:
        return fail(ctx.error)
    base = ctx.announce.base_x
    if job.kind in ("base", "perturb") and base.shape != (spec.n,):
        return fail(f"bad batch: base_x has shape {base.shape}, problem needs ({spec.n},)")
    try:
        if job.kind == "base":
            ev = ctx.problem.evaluate(base)
        elif job.kind == "point":
            if job.x is None or job.x.shape != (spec.n,):
                return fail(f"bad job {job.index}: point x must have shape ({spec.n},)")
            ev = ctx.problem.evaluate(job.x)
        elif job.kind == "perturb":
            if not 0 <= job.var < spec.n:
                return fail(f"bad job {job.index}: var {job.var} not in [0, {spec.n})")
            if not ctx.nominal_done:
                ctx.nominal_done = True
                try:
                    ctx.nominal = ctx.problem.nominal(base)
                except Exception as exc:  # noqa: BLE001 - reported, not fatal
                    ctx.nominal_error = f"nominal failed: {type(exc).__name__}: {exc}"
            if ctx.nominal_error:
                return fail(ctx.nominal_error)
            ev = ctx.problem.evaluate_perturbed(ctx.nominal, job.var, job.step)
        else:
            return fail(f"bad job {job.index}: unknown kind {job.kind!r}")
    except Exception as exc:  # noqa: BLE001 - one bad job must not kill the worker
        return fail(f"exception: {type(exc).__name__}: {exc}")
    eq = np.asarray(ev.eq, dtype=np.float64).reshape(-1)
    ineq = np.asarray(ev.ineq, dtype=np.float64).reshape(-1)
    res = np.asarray(getattr(ev, "res", np.zeros(0)), dtype=np.float64).reshape(-1)
    cost = float(ev.cost)
    field, why = value_error(spec, cost, eq, ineq, res, ev.ok)
    if field in ("eq", "ineq", "res"):  # this problem does not answer in its own sizes
        return fail(f"evaluation gave {field} {why}")
    if not ev.ok:  # an outcome of the model at x (diverged, ...): deterministic, the answer
        return fail(ev.reason or "evaluation not ok", worker_error=False)
    if field:
        return fail("non-finite evaluation", worker_error=False)
    return result(cost, eq, ineq, True, ev.reason or "", res)
