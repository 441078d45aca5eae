"""The messages that cross the wire between coordinator and workers (frozen dataclasses).

Every message carries ``VERSION`` (the protocol version it was built for); the codec writes
it into the header and refuses any other. Arrays are float64 numpy arrays, shape (k,).

Flow (workers pull; see protocol/keys.py for the keys):

    worker                                    coordinator
    RunQuery      -> gaitopt/run            -> RunInfo (run id, problem, state)
    LeaseRequest  -> gaitopt/<run>/lease/<cred>  -> Lease (jobs) | NoWork (retry in s) | ErrorReply
    BatchQuery    -> gaitopt/<run>/batch/<b>     -> BatchAnnounce (base x, problem, config) | ErrorReply
    ResultMsg     -> gaitopt/<run>/result/<cred> -> Ack (accepted|duplicate|late|unknown) | ErrorReply
    ResultBatch   -> gaitopt/<run>/result/<cred> -> AckBatch (one Ack per result, same order, and the
                                                    next Lease | NoWork if asked for) | ErrorReply

Binding (since VERSION 3; lease tokens were introduced as "2" beside ResultMsg.res, also
"2"): a worker makes a secret ``worker_key`` per process and sends it only in its
LeaseRequest; the coordinator names the worker ``keys.worker_identity(worker_id,
worker_key)`` (the name plus a hash of the key), so knowing a worker's public name is not
enough to speak for it. Each Lease carries an unguessable ``token`` that travels only in the
reply to the session that asked; a BatchQuery, a ResultMsg or a worker error is accepted only
with the token of a lease of that batch (and, for a result, one that covers its index). The
same holds for every item of a ResultBatch: each carries the token of the lease that covers
its job, all of them tokens of ONE identity (the sender), or the whole ResultBatch is
refused; its next_jobs is a lease request of that identity (no key: its tokens prove it), and
the next Lease, with its own new token, travels only in the AckBatch replying to it.
Since VERSION 5 the lease and result keys end in the worker's credential (protocol/keys.py:
the name of the certificate its session authenticated with, enforced by the access control),
the coordinator knows a worker as ``keys.bound_identity(credential, identity)`` (that is what
Lease.worker says), and a token is honoured only on the key of the credential its lease was
given to.
Since VERSION 6 a LeaseRequest carries the worker's floating-point environment digest
(``numerics``, model/numerics.py): a run leases only to workers of its digest (the first
worker's), so its results agree bit for bit whichever worker computed them; another gets an
ErrorReply starting with NUMERICS_MISMATCH.

Status is JSON (a dict), not a binary message: it is for people and scripts.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

VERSION = 6  # 2 was spoken by two lines of development (ResultMsg.res / lease tokens); 3 = both:
#            residual arrays and lease tokens, also on every result of a ResultBatch; 4: without
#            LeaseRequest.known_batch and Lease.deadline_s (sent, never read by the other side);
#            5: the same messages on credential-bound keys (a v4 worker's RunQuery is refused
#            with the version in the reason, so a mixed deployment says so at discovery);
#            6: LeaseRequest.numerics (the worker's floating-point environment, model/numerics.py)

JOB_KINDS = ("base", "perturb", "point")


def _empty() -> np.ndarray:
    return np.zeros(0, dtype=np.float64)


@dataclass(frozen=True)
class RunQuery:
    """"Which run is being served here?" (a worker started with only --connect asks this)."""

    worker_id: str
    VERSION: int = VERSION


@dataclass(frozen=True)
class RunInfo:
    """The run a coordinator serves. state: starting|waiting|running|converged|stopped|failed."""

    run_id: str
    problem: str
    state: str
    VERSION: int = VERSION


@dataclass(frozen=True)
class BatchQuery:
    """Ask for the announcement of batch ``batch_id`` (sent once per worker per batch)."""

    run_id: str
    batch_id: int
    worker_id: str
    token: str = ""  # the token of a lease of this batch
    VERSION: int = VERSION


@dataclass(frozen=True)
class BatchAnnounce:
    """Everything a worker needs to evaluate the jobs of one batch.

    problem_config_toml: the TOML text of the problem's config section (what
    model.registry.make_problem takes); problem_digest must equal the built problem's
    spec.digest. base_x: (n,) the iteration's base point; perturb jobs are relative to it.
    """

    run_id: str
    iteration: int
    batch_id: int
    phase: str
    problem: str
    problem_digest: str
    problem_config_toml: str
    base_x: np.ndarray = field(default_factory=_empty)
    n_jobs: int = 0
    VERSION: int = VERSION


@dataclass(frozen=True)
class LeaseRequest:
    """A worker asks for up to ``max_jobs`` jobs. worker_key: the worker process's secret (32-64
    hex chars, made once per process, sent nowhere else). numerics: the digest of its
    floating-point environment (model.numerics.fingerprint); a run leases only to workers of
    one digest, whose results agree bit for bit."""

    run_id: str
    worker_id: str
    host: str
    max_jobs: int
    worker_key: str = ""
    numerics: str = ""
    VERSION: int = VERSION


@dataclass(frozen=True)
class Job:
    """One evaluation: kind "base" (at base_x), "perturb" (base_x with x[var] += step) or
    "point" (at the explicit x, shape (n,)). var is -1 and step 0.0 when unused."""

    index: int
    kind: str
    var: int = -1
    step: float = 0.0
    x: np.ndarray | None = None


@dataclass(frozen=True)
class Lease:
    """Jobs leased to one worker (the coordinator leases them again when no result came for
    its [server] lease_timeout_s; a worker needs no deadline of its own: it works its lease in
    order and reports progress). token: unguessable; every ResultMsg for these jobs must
    carry it. worker: the identity the coordinator knows the worker by (keys.worker_identity)."""

    run_id: str
    batch_id: int
    iteration: int
    jobs: tuple[Job, ...] = ()
    token: str = ""
    worker: str = ""
    VERSION: int = VERSION


@dataclass(frozen=True)
class NoWork:
    """Nothing to lease now; ask again in ``retry_s`` seconds. reason: e.g. "all jobs leased",
    "between batches", "run finished"."""

    run_id: str
    retry_s: float
    reason: str
    VERSION: int = VERSION


@dataclass(frozen=True)
class ResultMsg:
    """The evaluation of job (run_id, batch_id, index) by worker_id. cost, eq (n_eq,),
    ineq (n_ineq,), res (n_res,) are finite always (placeholders when ok is False); cpu_s is
    the worker's CPU time for this job, s. res: the problem's least-squares residuals
    (model.api.ProblemSpec.n_res; empty when it has none)."""

    run_id: str
    batch_id: int
    index: int
    worker_id: str
    cost: float
    eq: np.ndarray
    ineq: np.ndarray
    ok: bool
    reason: str
    cpu_s: float
    res: np.ndarray = field(default_factory=_empty)
    token: str = ""  # the token of the Lease that handed out this job (also inside a ResultBatch)
    VERSION: int = VERSION


def answered_by(r: ResultMsg, worker_id: str) -> ResultMsg:
    """``r`` with ``worker_id`` replaced: what dataclasses.replace(r, worker_id=...) gives (a
    shallow copy; ResultMsg has no __post_init__ to run), without its per-call field
    introspection, which was ~7 us of the job server's ~110 us per result (it binds every
    result to the holder of its lease token)."""
    out = object.__new__(ResultMsg)
    out.__dict__.update(r.__dict__)
    out.__dict__["worker_id"] = worker_id
    return out


#: Reason prefix of a ResultMsg that reports a failure of the WORKER (the problem could not be
#: built, an exception, a wrong-sized answer), not an outcome of the model at that x. The
#: coordinator never accepts such a result as the job's answer: it requeues the job for
#: another worker (counted towards poisoning) and gives this worker no more of the batch.
WORKER_ERROR = "worker error: "
#: Prefix of an ErrorReply.reason meaning "over this peer's query rate, nothing was done": the
#: sender waits and sends the same message again (coordinator/ratelimit.py).
RATE_LIMITED = "rate limited: "
#: the start of an ErrorReply.reason to a LeaseRequest whose numerics differ from the run's: the
#: worker is fine and so is the run, they just cannot share bits (the worker waits and asks again)
NUMERICS_MISMATCH = "numerics mismatch: "


def is_worker_error(ok: bool, reason: str) -> bool:
    return (not ok) and reason.startswith(WORKER_ERROR)


@dataclass(frozen=True)
class Ack:
    """The coordinator's verdict on a ResultMsg: accepted|duplicate|late|unknown|requeued
    (requeued: a worker error, see WORKER_ERROR; the worker should stop this batch)."""

    run_id: str
    batch_id: int
    index: int
    status: str
    VERSION: int = VERSION


@dataclass(frozen=True)
class ResultBatch:
    """Several results of one worker for one batch in one query: a worker returns the results
    of a lease together (as the coordinator leases jobs together), so a lease of k jobs costs
    2 round trips instead of k + 1. Every item must carry this run_id, batch_id and worker_id
    and the token of the lease covering its index (all tokens of one worker identity: the
    sender); the coordinator validates all before taking any (a refusal refuses the whole
    batch)."""

    run_id: str
    batch_id: int
    worker_id: str
    results: tuple[ResultMsg, ...] = ()
    #: > 0: these are the last results of the worker's lease and it asks for up to this many
    #: new jobs in the same round trip (the reply's ``lease``), as a LeaseRequest would
    next_jobs: int = 0
    host: str = ""
    VERSION: int = VERSION


@dataclass(frozen=True)
class AckBatch:
    """The verdicts on a ResultBatch: acks[i] is the Ack of results[i]; ``lease`` answers its
    next_jobs (a Lease or NoWork, exactly what a LeaseRequest would have got; None if none was
    asked for)."""

    run_id: str
    batch_id: int
    acks: tuple[Ack, ...] = ()
    lease: "Lease | NoWork | None" = None
    VERSION: int = VERSION


@dataclass(frozen=True)
class ErrorReply:
    """The request was refused; reason says what was wrong and where."""

    reason: str
    VERSION: int = VERSION


MESSAGE_TYPES = (RunQuery, RunInfo, BatchQuery, BatchAnnounce, LeaseRequest, Lease, NoWork,
                 ResultMsg, Ack, ErrorReply, ResultBatch, AckBatch)
