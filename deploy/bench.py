"""`gaitopt bench dispatch` and `gaitopt bench gradient`: the job server's throughput.

dispatch: jobs/s through the real job server (leases, results, acks, journal off) with a
trivial problem "null" that exists only here (so no physics is timed).
gradient: one finite-difference gradient of the gait problem (1 base + 810 perturbations =
811 evaluations) with N workers and with one worker: wall time, speedup, CPU fraction.
"""
from __future__ import annotations

import hashlib
import json
import os
import socket
import time
from dataclasses import dataclass

import numpy as np

from coordinator import sqp as opt
from coordinator.jobserver import JobServer, Served
from model.api import Evaluation, ProblemSpec, perturb
from protocol.session import StopFlag
from protocol.transport import open_session

from .local import free_port

NULL_N = 16


class NullProblem:
    """A problem with no physics: cost = sum(x), no constraints (bench only)."""

    def __init__(self):
        self.spec = ProblemSpec(name="null", n=NULL_N, n_eq=0, n_ineq=0,
                                lower=np.zeros(NULL_N), upper=np.ones(NULL_N),
                                x0=np.full(NULL_N, 0.5),
                                digest=hashlib.sha256(b"gaitopt-null-v1").hexdigest())

    def evaluate(self, x):
        return Evaluation(cost=float(np.sum(x)), eq=np.zeros(0), ineq=np.zeros(0))

    def nominal(self, x):
        return np.array(x, dtype=np.float64)

    def evaluate_perturbed(self, nominal, index, step):
        return self.evaluate(perturb(nominal, index, step))


def bench_problem(name: str, section=None, where: str = "bench"):
    """make_problem plus the bench-only "null" problem (module level: spawned workers import it)."""
    if name == "null":
        return NullProblem()
    from model.registry import make_problem
    return make_problem(name, section, where)


@dataclass
class _Runs:
    """Per served batch: wall s, workers' CPU s, this process's CPU s (the job server with all
    its threads), {index: worker CPU s} of each accepted job; and the reasons of the failed
    evaluations of the last batch."""

    walls: list
    cpus: list
    failed: list
    own: list
    per_job: list


@dataclass
class _Pool:
    children: list
    endpoint: str


def _start(n: int, tag: str) -> _Pool:
    from worker.pool import spawn_workers
    from worker.service import WorkerConfig
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    cfg = WorkerConfig(connect=(endpoint,), worker_id=f"bench{tag}{os.getpid()}",
                       host=socket.gethostname())
    return _Pool(spawn_workers(cfg, n, bench_problem), endpoint)


def _wait_workers(srv: JobServer, n: int, timeout: float = 120.0) -> None:
    end = time.monotonic() + timeout
    while len(srv.status.live_workers()) < n:
        if time.monotonic() > end:
            raise RuntimeError(f"only {len(srv.status.live_workers())} of {n} workers came up in {timeout} s")
        srv.idle(0.1)


def _gradient_batch(spec, seq: int, n_perturb: int, step: float) -> opt.Batch:
    reqs = [opt.Request(index=0, kind="base")]
    for i in range(n_perturb):
        reqs.append(opt.Request(index=i + 1, kind="perturb", var=i % spec.n, step=step))
    return opt.Batch(iteration=seq, phase="gradient", base_x=np.asarray(spec.x0, dtype=np.float64),
                     requests=tuple(reqs), seq=seq)


def _warmup(spec, workers: int) -> opt.Batch:
    """Base evaluations, about two per worker, so every worker has built the problem (and
    imported everything) before the timed batch."""
    reqs = tuple(opt.Request(index=i, kind="base") for i in range(2 * workers))
    return opt.Batch(iteration=0, phase="warmup", base_x=np.asarray(spec.x0, dtype=np.float64),
                     requests=reqs, seq=0)


def _serve(pool: _Pool, problem: str, spec, batches, batch_size: int, n_workers: int,
           lease_timeout_s: float = 600.0) -> "_Runs":
    """Serve ``batches`` (after the workers are up); their figures (see _Runs)."""
    from worker.pool import stop_workers
    stop = StopFlag()
    try:
        with open_session("peer", listen=(pool.endpoint,)) as session:
            served = Served(run_id=f"bench{os.getpid()}", problem=problem, problem_toml="",
                            spec=spec, lease_timeout_s=lease_timeout_s, batch_size=batch_size)
            srv = JobServer(served, session, stop, journal=None, log=lambda t: None)
            _wait_workers(srv, n_workers)
            walls, cpus, own, per_job = [], [], [], []
            failed: list[str] = []
            for b in batches:
                t0, own0 = time.perf_counter(), time.process_time()
                cpu0 = srv.cpu_s
                res = srv.serve_batch(b)
                walls.append(time.perf_counter() - t0)
                own.append(time.process_time() - own0)
                cpus.append(srv.cpu_s - cpu0)
                per_job.append(dict(srv.job_cpu_s))
                failed = [r.reason for r in res if not r.ok]  # of the last batch
            return _Runs(walls, cpus, failed, own, per_job)
    finally:
        stop_workers(pool.children)


def default_batch_size() -> int:
    """Jobs per lease of a run that does not set it (coordinator.runconfig's default)."""
    from coordinator.runconfig import ServerConfig
    return int(ServerConfig().batch_size)


def dispatch(workers: int, jobs: int = 2000, rounds: int = 3, batch_size: int | None = None,
             floor_requests: int = 2000) -> dict:
    """jobs/s of the job server with the null problem (best of ``rounds`` batches), and in the
    same run the bare Zenoh request rate zenoh_floor_rps (protocol.transport.query_floor_rps,
    measured before and after the dispatch rounds, the mean of the two reported; both in
    zenoh_floor_rps_all); floor_ratio = jobs_per_s / zenoh_floor_rps.
    batch_size: jobs per lease (default: a run's default, default_batch_size())."""
    import statistics

    from protocol.transport import query_floor_rps
    batch_size = default_batch_size() if batch_size is None else int(batch_size)
    floors = [query_floor_rps(f"tcp/127.0.0.1:{free_port()}", n=floor_requests)]
    spec = NullProblem().spec
    pool = _start(workers, "d")
    batches = [_gradient_batch(spec, 0, 20, 1e-3)]  # warm-up: first lease, batch fetch
    batches += [_gradient_batch(spec, k + 1, jobs - 1, 1e-3) for k in range(rounds)]
    runs = _serve(pool, "null", spec, batches, batch_size, workers)
    walls, failed, own = runs.walls, runs.failed, runs.own
    if failed:
        raise RuntimeError(f"null problem: {len(failed)} evaluations failed, e.g. {failed[0]}")
    floors.append(query_floor_rps(f"tcp/127.0.0.1:{free_port()}", n=floor_requests))
    best = min(walls[1:])
    own = own[1:]
    floor = statistics.median(floors)
    return {"bench": "dispatch", "workers": workers, "jobs": jobs, "batch_size": batch_size,
            "rounds": rounds, "wall_s": round(best, 4), "jobs_per_s": round(jobs / best, 1),
            "wall_s_all": [round(w, 4) for w in walls[1:]],
            "zenoh_floor_rps": round(floor, 1), "zenoh_floor_rps_all": [round(f, 1) for f in floors],
            "floor_ratio": round(jobs / best / floor, 3),
            # CPU of the job server process per job (leases, results, acks, its zenoh threads):
            # what bounds how many workers one coordinator can keep busy
            "coordinator_cpu_us_per_job": round(1e6 * statistics.median(own) / jobs, 1)}


def _full_rollout_cpu(problem, repeats: int = 5) -> float:
    """Median CPU s of one full evaluation at x0 in this process (after a warm-up)."""
    import statistics
    problem.evaluate(problem.spec.x0)
    times = []
    for _ in range(repeats):
        t0 = time.process_time()
        problem.evaluate(problem.spec.x0)
        times.append(time.process_time() - t0)
    return statistics.median(times)


FULL_EVERY = 20  # one full rollout (a "base" job at x0) every this many jobs of the timed gradient


def _gradient_with_full(spec, seq: int, n_perturb: int, step: float) -> tuple[opt.Batch, list[int]]:
    """The gradient batch (1 base + n perturbations) with extra full rollouts at x0 spread
    through it (every FULL_EVERY-th index): they are timed by the same workers at the same
    moments as the gradient, so cpu_fraction does not depend on how loaded the machine was
    when. Returns the batch and the indices of the extra full rollouts."""
    reqs, extra = [opt.Request(index=0, kind="base")], []
    for i in range(n_perturb):
        if len(reqs) % FULL_EVERY == 0:
            extra.append(len(reqs))
            reqs.append(opt.Request(index=len(reqs), kind="base"))
        reqs.append(opt.Request(index=len(reqs), kind="perturb", var=i % spec.n, step=step))
    return opt.Batch(iteration=seq, phase="gradient", base_x=np.asarray(spec.x0, dtype=np.float64),
                     requests=tuple(reqs), seq=seq), extra


def gradient(workers: int, perturbations: int | None = None, batch_size: int | None = None) -> dict:
    """One gait gradient (1 + n evaluations) with ``workers`` workers and with one.

    cpu_fraction = the workers' CPU for the gradient's 1 + n evaluations / ((n + 1) x the
    median CPU of one full rollout), the full rollouts (one every FULL_EVERY jobs, at x0) timed
    by the same workers inside the same batch; restart_step_fraction is the same ratio counted
    in simulated steps (what exact node-boundary restarts allow for this control layout);
    coordinator_cpu_fraction = this process's CPU (job server, zenoh threads) / wall during the
    gradient, i.e. how much of a core the coordinator takes. Both runs (N workers, 1 worker)
    serve the same batch, extra full rollouts included."""
    import statistics
    problem = bench_problem("gait")
    spec = problem.spec
    full_cpu_here = _full_rollout_cpu(problem)
    n = spec.n if perturbations is None else int(perturbations)
    idx = [i % spec.n for i in range(n)]
    steps = problem.n_steps
    step_fraction = (steps + sum(steps - problem.restart_step(v) for v in idx)) / ((n + 1) * steps)
    problem.close()
    del problem
    batch_size = default_batch_size() if batch_size is None else int(batch_size)
    step = 1e-4
    batch, extra = _gradient_with_full(spec, 1, n, step)
    out = {"bench": "gradient", "problem": "gait", "workers": workers, "evaluations": n + 1,
           "extra_full_rollouts": len(extra), "batch_size": batch_size}
    pool = _start(workers, "g")
    runs = _serve(pool, "gait", spec, [_warmup(spec, workers), batch], batch_size, workers)
    jobs = runs.per_job[1]
    full_cpu_s = statistics.median(jobs[i] for i in extra)
    extra_set = set(extra)
    grad_cpu = sum(c for i, c in jobs.items() if i not in extra_set)
    wall = runs.walls[1]
    out["wall_s"] = round(wall, 3)
    out["cpu_fraction"] = round(grad_cpu / ((n + 1) * full_cpu_s), 3)
    out["restart_step_fraction"] = round(step_fraction, 3)
    out["full_rollout_cpu_ms"] = round(1e3 * full_cpu_s, 2)
    out["full_rollout_cpu_ms_bench_process"] = round(1e3 * full_cpu_here, 2)
    out["worker_utilization"] = round(runs.cpus[1] / (wall * workers), 3)
    out["coordinator_cpu_fraction"] = round(runs.own[1] / wall, 4)
    out["failed_evaluations"] = len(runs.failed)  # timed all the same; a diverged rollout is data
    if runs.failed:
        out["failed_example"] = runs.failed[0][:200]
    pool1 = _start(1, "g1")
    runs1 = _serve(pool1, "gait", spec, [_warmup(spec, 1), batch], batch_size, 1)
    out["wall_s_one_worker"] = round(runs1.walls[1], 3)
    out["worker_utilization_one_worker"] = round(runs1.cpus[1] / runs1.walls[1], 3)
    out["speedup"] = round(runs1.walls[1] / wall, 3)
    return out


def print_result(doc: dict, as_json: bool) -> None:
    if as_json:
        print(json.dumps(doc))
    else:
        for k, v in doc.items():
            print(f"{k:>18}: {v}")
