"""The coordinator service: the optimizer's loop, served to pulling workers over Zenoh.

One thread owns all state. Zenoh queries (run discovery, leases, batch announcements,
results, status) and liveliness changes arrive in one queue (protocol.transport pumps them
there) and are answered from this thread, so no locks are needed and nothing runs inside a
zenoh callback.

Per batch: ``optimizer.ask`` -> JobBoard -> leases to workers (``batch_size`` jobs each) ->
results validated, journaled (fsync) before they are acknowledged -> expired leases and jobs
of workers whose liveliness token vanished go back to the queue -> when every job is done,
``optimizer.tell`` with the results in INDEX order -> checkpoint -> iteration log.
Resume: latest valid checkpoint + the journal of the batch in progress; only jobs missing
from the journal are leased again, so a resumed run is bitwise identical.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import secrets
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np

from model.configtools import ConfigError, dumps_toml
from model.registry import problem_spec
from protocol import keys
from protocol import site as site_mod
from protocol.files import atomic_write
from protocol.session import StopFlag

from . import checkpoint, iterlog, runconfig
from . import sqp as opt
from .accesswatch import AccessWatch
from .jobserver import JobServer, Served
from .profile import profile
from .status import RunState

#: s the coordinator may take to stop after SIGTERM before it prints its stacks and exits 1
#: (StopFlag): below its unit's TimeoutStopSec = 30 (deploy/systemd/gaitopt-coordinator.service),
#: whose SIGKILL would say nothing. A stop ends the batch at once; what can hold it is a tell
#: in progress (a QP: seconds, 11-32 s for 05m_shooting_paper's). Nothing is lost either way:
#: the last iteration's checkpoint and the journal resume the run.
STOP_GRACE_S = 25.0


class RunFailed(RuntimeError):
    """The run cannot go on (bad run dir, unreadable checkpoints...); the message says why."""


def x_sha256(x: np.ndarray) -> str:
    """sha256 hex of x as little-endian float64 bytes (the result's identity)."""
    return hashlib.sha256(np.ascontiguousarray(x, dtype="<f8").tobytes()).hexdigest()


# ---------------------------------------------------------------------------------- runs
@dataclass(frozen=True)
class CoordinatorOptions:
    """Command-line choices of `gaitopt coordinator` (see coordinator/commands.py)."""

    run_dir: Path
    config: Path | None = None
    problem: str | None = None
    listen: tuple[str, ...] = ()  # () = the config's [server] listen
    connect: tuple[str, ...] = ()
    resume: bool = False
    eval_delay_s: float | None = None
    linger_s: float = 0.5
    x0_from: str | None = None  # overrides the config's x0_from (frozen into config.toml)
    max_iterations: int | None = None  # overrides [optimizer] max_iterations (on --resume: extends)
    site: Path | None = None  # --site (else [server] site, else $GAITOPT_SITE)
    insecure: bool = False  # --insecure: plain TCP on a network address


def _problem_section(cfg: Any) -> dict:
    """The problem's config table of a RunConfig, as a plain dict."""
    return dict(runconfig.problem_section(cfg))


def _prepare(opts: CoordinatorOptions, log) -> tuple[Any, dict]:
    """The run config to use (fresh: --config/--problem, frozen into config.toml; resume:
    the frozen one, checked against any --config/--problem) and its problem section."""
    run_dir = opts.run_dir
    frozen_path = run_dir / "config.toml"
    requested = None
    if opts.config is not None:
        requested = runconfig.load_run_config(opts.config)
        if opts.problem is not None and opts.problem != requested.problem:
            raise ConfigError(f"--problem {opts.problem} conflicts with {opts.config} "
                              f"(problem = {requested.problem!r})")
    elif opts.problem is not None:
        requested = runconfig.default_run_config(opts.problem)
    if opts.x0_from:
        if requested is None:
            requested = runconfig.load_run_config(run_dir / "config.toml") if opts.resume else None
        if requested is None:
            raise ConfigError("--x0-from needs --config or --problem")
        requested = dataclasses.replace(requested, x0_from=str(Path(opts.x0_from).resolve()))
    if opts.resume:
        if not frozen_path.exists():
            raise ConfigError(f"--resume: {frozen_path} not found (no run to resume in {run_dir})")
        cfg = frozen = runconfig.load_run_config(frozen_path)
        if requested is not None:
            if not requested.x0_from and cfg.x0_from:
                # no --x0-from and none in the file: the run's own start stands (x0 is read
                # only when a run starts; a different one is still a conflict, below)
                requested = dataclasses.replace(requested, x0_from=cfg.x0_from)
            runconfig.check_resume_compatible(cfg, requested)
            cfg = runconfig.merge_for_resume(cfg, requested)  # timing-only keys may change
    else:
        if requested is None:
            raise ConfigError("give --config FILE or --problem NAME (or --resume)")
        if frozen_path.exists():
            raise ConfigError(f"{run_dir} already holds a run ({frozen_path}); use --resume "
                              f"or another --run-dir")
        cfg = requested  # frozen into config.toml by run_coordinator once the session is up
    if opts.max_iterations is not None:  # exactly this limit (runconfig.EXTENDABLE on resume)
        optimizer = dataclasses.replace(cfg.optimizer, max_iterations=opts.max_iterations)
        try:
            optimizer.validate()
        except ConfigError as exc:
            raise ConfigError(f"--max-iterations: {exc}") from None
        cfg = dataclasses.replace(cfg, optimizer=optimizer)
    if opts.resume and frozen.optimizer.max_iterations != cfg.optimizer.max_iterations:
        # record the new limit, and only it (the [server] keys of this resume stay its own),
        # so that a later resume keeps it even before a checkpoint carries it
        kept = dataclasses.replace(frozen, optimizer=dataclasses.replace(
            frozen.optimizer, max_iterations=cfg.optimizer.max_iterations))
        atomic_write(frozen_path, runconfig.run_config_to_toml(kept).encode())
    section = _problem_section(cfg)
    if opts.eval_delay_s is not None:
        # Timing only, not numbers: a runtime override, never frozen into config.toml.
        if cfg.problem != "hs071":
            raise ConfigError(f"--eval-delay applies to problem hs071 only, not {cfg.problem}")
        section["eval_delay_s"] = float(opts.eval_delay_s)
    return cfg, section


def _workers_note(site) -> str:
    """"worker credentials admitted: N (names...), M revoked" for the start-up log line."""
    ok = site.admitted_workers()
    names = ", ".join(ok[:8]) + (", ..." if len(ok) > 8 else "")
    n = sum(1 for c in site.registry.credentials if c.revoked)
    return f"worker credentials admitted: {len(ok)}{' (' + names + ')' if ok else ''}" + (
        f", {n} revoked" if n else "")


def _access_hook(watch: AccessWatch, opener: Callable, listen, connect, insecure: bool, log) -> Callable:
    """JobServer's access_hook: when the site's worker credentials change (a revocation, a
    new or rotated worker), an opener of the coordinator's session with the new access
    control (coordinator/accesswatch.py); the change is logged with the admitted names."""

    def hook(now: float):
        site = watch.poll(now)
        if site is None:
            return None
        log(f"site credentials changed: reopening the session with the new access control ({_workers_note(site)})")
        return lambda: opener("coordinator", "peer", listen, connect, site, insecure)

    return hook


def _run_id(run_dir: Path) -> str:
    """The run's id, made once and kept in run_dir/run_id (a resumed run keeps it, so its
    workers carry on without noticing)."""
    p = run_dir / "run_id"
    if p.exists():
        rid = p.read_text().strip()
        try:
            return keys.check_id(rid, f"{p}")
        except ValueError as exc:
            raise RunFailed(str(exc)) from None
    rid = f"{run_dir.name[:40]}-{secrets.token_hex(4)}"
    rid = "".join(ch if ch.isalnum() or ch in "_.-" else "_" for ch in rid)
    atomic_write(p, rid.encode())
    return rid


def _result_doc(problem: str, res: Any) -> dict:
    x = np.asarray(res.x, dtype=np.float64)
    return {
        "problem": problem, "success": bool(res.success), "status": res.status,
        "message": res.message, "iterations": int(res.iterations),
        "evaluations": int(res.evaluations),
        "cost": float(res.cost) if math.isfinite(res.cost) else None,
        "max_violation": float(res.max_violation) if math.isfinite(res.max_violation) else None,
        "x": [float(v) for v in x], "x_sha256": x_sha256(x),
        # issue 8's rule: success = feasible at this x (ratio <= 1: every |c_i| within its
        # tolerance) AND the named stationarity test passed, with its value and limit
        "feasible": bool(res.feasible),
        "feasibility_ratio": _fin(res.feasibility_ratio),
        "stationarity": {"test": res.stationarity_test,
                         "value": _fin(res.stationarity_value),
                         "limit": _fin(res.stationarity_limit)},
    }


def _fin(v: float) -> float | None:
    return float(v) if math.isfinite(v) else None


def _extend(state, cfg, log):
    """The resumed state under the config's max_iterations when it changed (runconfig.EXTENDABLE;
    _prepare has recorded it in the frozen config.toml): a run that limit stopped goes on where
    it stopped (sqp.extend)."""
    limit = cfg.optimizer.max_iterations
    if state.config.max_iterations == limit:
        return state
    try:
        new = opt.extend(state, limit)
    except ValueError as exc:
        raise RunFailed(f"--resume with max_iterations {limit}: {exc}") from None
    if new.status != state.status:
        what = f"the run stopped at iteration {state.iteration} goes on (phase {new.phase})"
    elif state.status == "running":
        what = f"the run (at iteration {state.iteration}) now stops at {limit}"
    else:
        what = f"the run stays ended ({state.status}: {state.message})"
    log(f"max_iterations {state.config.max_iterations} -> {limit}: {what}")
    return new


def run_coordinator(opts: CoordinatorOptions, stop: StopFlag | None = None,
                    on_iteration: Callable[[dict], None] | None = None,
                    open_session: Callable | None = None) -> int:
    """Run (or resume) one optimization to its end; the exit code (0 = run ended normally,
    result.json written; 1 = failed or stopped, with the reason printed). open_session: the
    session opener (``protocol.site.open_role_session``'s signature; protocol.inproc in tests)."""

    def log(text: str) -> None:
        print(f"[coordinator] {text}", file=sys.stderr, flush=True)

    stop = stop or StopFlag(grace_s=STOP_GRACE_S)
    cfg, section = _prepare(opts, log)
    run_dir = opts.run_dir
    spec = problem_spec(cfg.problem, section, f"{run_dir / 'config.toml'}")
    extra: dict = {}
    state = None
    if opts.resume:
        try:
            state, extra, path, skipped = _load_latest(checkpoint, run_dir)
        except checkpoint.CheckpointError as exc:
            for p, why in getattr(exc, "skipped", []):
                log(f"skipped checkpoint {p}: {why}")
            raise RunFailed(f"cannot resume from {run_dir}: {exc}") from None
        for why in skipped:
            log(f"skipped checkpoint {why}; falling back to an older one")
        if state is None:
            log(f"no checkpoint in {run_dir}: starting from the beginning (journal kept)")
        else:
            log(f"resuming from {path} (iteration {state.iteration}, batch {state.batch_seq})")
            if state.problem_digest != spec.digest:
                raise RunFailed(f"{path}: checkpoint is for problem digest {state.problem_digest[:16]}, "
                                f"the run config gives {spec.digest[:16]}")
            state = _extend(state, cfg, log)
    x0 = None
    if state is None and cfg.x0_from:
        from .warmstart import load_x0, recorded_x0
        x0 = recorded_x0(run_dir, spec) if opts.resume else None
        if x0 is None:
            from model.registry import make_problem
            problem = make_problem(cfg.problem, section, f"{run_dir / 'config.toml'}")
            try:  # a stage of another shape (e.g. multiple shooting) starts from a lift of x
                x0, x0_info = load_x0(cfg.x0_from, spec, getattr(problem, "lift", None))
            finally:
                getattr(problem, "close", lambda: None)()
            log(f"warm start from {x0_info['source']} (x0 sha256 {x0_info['x0_sha256'][:16]})")
        else:
            x0_info = None
            log(f"warm start from the recorded {run_dir / 'x0.npy'}")
    if state is None:
        state = opt.init(spec, cfg.optimizer, x0)
    server_cfg = cfg.server
    listen = tuple(opts.listen) if opts.listen else tuple(getattr(server_cfg, "listen", ()) or ())
    connect = tuple(opts.connect) if opts.connect else tuple(getattr(server_cfg, "connect", ()) or ())
    site = site_mod.resolve(opts.site or getattr(server_cfg, "site", "") or None)
    opener = open_session or site_mod.open_role_session
    try:
        session = opener("coordinator", "peer", listen, connect, site, opts.insecure, warn=log)
    except site_mod.SiteError:
        raise
    except Exception as exc:  # e.g. the port is taken
        raise RunFailed(f"cannot open the zenoh session (listen {', '.join(listen) or '-'}, "
                        f"connect {', '.join(connect) or '-'}): {exc}") from None
    rc = 1
    with session:
        if not opts.resume:  # freeze the run only once it can actually start
            run_dir.mkdir(parents=True, exist_ok=True)
            atomic_write(run_dir / "config.toml", runconfig.run_config_to_toml(cfg).encode())
            if x0 is not None and x0_info is not None:
                from .warmstart import record_x0
                record_x0(run_dir, x0, x0_info)
        run_id = _run_id(run_dir)
        served = Served(run_id=run_id, problem=cfg.problem, problem_toml=dumps_toml(section),
                        spec=spec, lease_timeout_s=float(server_cfg.lease_timeout_s),
                        batch_size=int(server_cfg.batch_size),
                        forget_worker_s=float(server_cfg.forget_worker_s),
                        max_workers=int(server_cfg.max_workers), seed=int(cfg.seed),
                        verify_fraction=float(server_cfg.verify_fraction),
                        verify_tolerance=float(server_cfg.verify_tolerance),
                        verify_wait_s=float(server_cfg.verify_wait_s),
                        peer_rate_per_s=float(server_cfg.peer_rate_per_s),
                        peer_burst=int(server_cfg.peer_burst),
                        barred_path=run_dir / "barred.json",
                        numerics_path=run_dir / "numerics.json",
                        mixed_numerics=bool(server_cfg.mixed_numerics))
        journal = checkpoint.Journal(run_dir)
        ilog = iterlog.IterationLog(run_dir / "iterations.mcap",
                                    metadata={"run_id": run_id, "problem": cfg.problem,
                                              "problem_digest": spec.digest},
                                    keep_through_iteration=state.iteration if opts.resume else None)
        access_hook = None
        if site is not None and site.config.access_control:
            access_hook = _access_hook(AccessWatch(site, log), opener, listen, connect, opts.insecure, log)
        try:
            srv = JobServer(served, session, stop, journal=journal, log=log, access_hook=access_hook)
        except ValueError as exc:  # a corrupt barred.json: refuse rather than forget a liar
            ilog.close()
            session.close()
            raise RunFailed(str(exc)) from None
        st = srv.status
        st.optimizer = opt.summary(state)
        srv.refresh_status()
        log(f"run {run_id}: problem {cfg.problem}, listening on {', '.join(listen) or '-'}"
            + (f", site {site.dir} (TLS, access control {'on' if site.config.access_control else 'OFF'}"
               f"{', user-password authentication on' if site.config.password_auth else ''}; "
               f"{_workers_note(site)})" if site else "")
            + (f", connected to {', '.join(connect)}" if connect else ""))
        first = True
        try:
            while True:
                batch = opt.ask(state)
                if batch is None:
                    break
                done = journal.load(opt.batch_key(batch)) or {}
                if first and opts.resume and getattr(journal, "last_load_report", ""):
                    log(journal.last_load_report)
                first = False
                if done:
                    log(f"batch {batch.seq}: {len(done)} of {len(batch.requests)} results "
                        f"restored from the journal; leasing only the rest")
                t_serve = time.perf_counter()
                results = srv.serve_batch(batch, done)
                if results is None:
                    break
                t_tell, c_tell = time.perf_counter(), time.process_time()
                worker_cpu = float(sum(srv.job_cpu_s.values()))
                srv.refresh_status()  # answered while tell and the checkpoint run
                state = opt.tell(state, results)
                st.optimizer = opt.summary(state)
                srv.refresh_status()
                t_ck, c_ck = time.perf_counter(), time.process_time()
                ck = checkpoint.save_checkpoint(run_dir, state, {"run_id": run_id},
                                                keep=int(getattr(server_cfg, "checkpoint_keep", 3)))
                st.checkpoint = {"path": str(ck), "time": time.time()}
                srv.refresh_status()
                t_end = time.perf_counter()
                # where the time goes (coordinator/profile.py sums these into result.json)
                row = {"time": time.time(), "batch": batch.seq, "batch_key": opt.batch_key(batch),
                       "batch_phase": str(batch.phase), "jobs": len(batch.requests),
                       "restored": len(done), "serve_s": t_tell - t_serve,
                       "worker_cpu_s": worker_cpu, "tell_s": t_ck - t_tell,
                       "tell_cpu_s": c_ck - c_tell, "checkpoint_s": t_end - t_ck,
                       "evals_per_s": st.evals_per_s(),
                       "workers": len(st.live_workers()), "checkpoint": str(ck),
                       **opt.summary(state)}
                ilog.write(row)
                ilog.write_checkpoint(state.iteration, ck, hashlib.sha256(ck.read_bytes()).hexdigest())
                if on_iteration is not None:
                    on_iteration(row)
            srv.cur = None
            srv._update_jobs()
            if stop.is_set():
                st.state, st.message = RunState.STOPPED, f"stopped by {stop.signal_name or 'request'}"
                log(f"{st.message}; resume with --resume --run-dir {run_dir}")
                srv.refresh_status()
                rc = 1
            else:
                res = opt.result(state)
                doc = _result_doc(cfg.problem, res)
                doc["server"] = {k: st.document()[k] for k in (
                    "run_id", "rejected_messages", "duplicate_results", "late_results",
                    "unknown_results", "expired_leases", "lost_workers", "worker_errors",
                    "refused", "forgotten_workers", "verification")}
                # the floating-point environment the result's bits come from (model/numerics.py):
                # a rerun elsewhere reproduces them only where `python -m model.numerics` agrees
                doc["numerics"] = st.numerics
                doc["profile"] = profile(iterlog.read_iterations(run_dir / "iterations.mcap"))
                atomic_write(run_dir / "result.json", (json.dumps(doc, indent=1) + "\n").encode())
                st.state = (RunState.CONVERGED if res.success else
                            RunState.FAILED if res.status == opt.Status.FAILED else RunState.STOPPED)
                st.message = res.message
                log(f"run ended ({res.status}): {res.message}; cost {res.cost:.10g}, "
                    f"max_violation {res.max_violation:.3g}, x_sha256 {doc['x_sha256'][:16]}")
                rc = 0 if res.status != opt.Status.FAILED else 1
                srv.refresh_status()
                srv.idle(opts.linger_s)  # let the last acks and a final status query through
        except Exception as exc:
            st.state, st.message = RunState.FAILED, f"{type(exc).__name__}: {exc}"
            log(f"run failed: {st.message}")
            srv.refresh_status()
            raise
        finally:
            srv.close()
            ilog.close()
    return rc


def _load_latest(checkpoint: Any, run_dir: Path):
    """(state, extra, path, skipped reasons) of the newest valid checkpoint; state None if
    the run has no checkpoint file at all (it crashed before its first batch ended)."""
    if not checkpoint.list_checkpoints(run_dir):
        return None, {}, None, []
    got = checkpoint.load_latest(run_dir)
    return got.state, got.extra, got.path, [f"{p}: {why}" for p, why in got.skipped]
