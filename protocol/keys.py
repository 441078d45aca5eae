"""Every Zenoh key expression of gaitopt, in one place.

    gaitopt/run                          coordinator queryable: RunQuery -> RunInfo (discovery)
    gaitopt/status                       coordinator queryable: status JSON (run-independent alias)
    gaitopt/<run>/status                 coordinator queryable: status JSON
    gaitopt/<run>/lease/<cred>           coordinator queryable: LeaseRequest -> Lease|NoWork|ErrorReply
    gaitopt/<run>/result/<cred>          coordinator queryable: ResultMsg -> Ack|ErrorReply
    gaitopt/<run>/batch/<batch_id>       coordinator queryable: BatchQuery -> BatchAnnounce|ErrorReply
    gaitopt/<run>/workers/<cred>/<id>    worker liveliness token (<id>: its worker identity)

Workers PULL work by query (one coordinator queryable hands out each job once: Zenoh is not
a work queue, so jobs are never put on a key several workers answer).

<cred> is the worker's credential: with a site, the name of the certificate its session
authenticated with (``credential_of_cn``: "shared" for site init's shared one, "node1.1" for
gaitopt-worker-node1.1); the access control (protocol/site.py) lets each certificate use only
keys with its own name, so the coordinator learns from the KEY of a query which certificate
sent it, not from anything in the payload. Without a site it is ANONYMOUS (nothing is
authenticated there, and nothing is claimed).
"""
from __future__ import annotations

import hashlib
import re

ROOT = "gaitopt"
RUN = f"{ROOT}/run"
STATUS_ANY = f"{ROOT}/status"
STATUS_ALL_RUNS = f"{ROOT}/*/status"

_ID = re.compile(r"^[A-Za-z0-9_.\-]{1,128}$")


def check_id(value: str, what: str) -> str:
    """``value`` if it can be one chunk of a key expression (no '/', '*', '$', '?', '#')."""
    if not isinstance(value, str) or not _ID.match(value):
        shown = repr(value[:40]) + ("..." if len(value) > 40 else "") if isinstance(value, str) \
            else type(value).__name__
        raise ValueError(f"{what} {shown}: must be 1-128 chars of A-Z a-z 0-9 _ . -")
    return value


_KEY = re.compile(r"^[0-9a-f]{32,64}$")


def worker_identity(worker_id: str, worker_key: str) -> str:
    """The name the coordinator knows a worker by: its (public) id, a dot, and 12 hex digits
    of sha256 of its secret per-process key (32-64 lower-case hex digits). ValueError if
    either is malformed. The worker declares its liveliness token under this identity."""
    check_id(worker_id, "worker id")
    if not isinstance(worker_key, str) or not _KEY.match(worker_key):
        raise ValueError("worker key: must be 32-64 lower-case hex digits")
    return f"{worker_id[:100]}.{hashlib.sha256(worker_key.encode()).hexdigest()[:12]}"


def bound_identity(cred: str, identity: str) -> str:
    """What the coordinator knows a worker by: its credential (the certificate its session
    authenticated with, from the key its query came on) and its identity (worker_identity),
    as "CRED:IDENTITY". Two sessions of different certificates never share one, whatever
    names they send."""
    return f"{check_id(cred, 'credential')}:{identity}"


def credential_of_identity(bound: str) -> str:
    """The credential part of a bound_identity ("" if ``bound`` is not one)."""
    head, colon, _ = bound.partition(":")
    return head if colon else ""


def name_of_identity(identity: str) -> str:
    """The worker id part of a (bound) worker identity (the whole string if it is not one)."""
    identity = identity.partition(":")[2] or identity
    head, dot, tail = identity.rpartition(".")
    return head if dot and len(tail) == 12 else identity


def status(run_id: str) -> str:
    return f"{ROOT}/{check_id(run_id, 'run id')}/status"


ANONYMOUS = "anonymous"  # the credential of a worker without a site


def lease(run_id: str, cred: str = ANONYMOUS) -> str:
    return f"{ROOT}/{check_id(run_id, 'run id')}/lease/{check_id(cred, 'credential')}"


def lease_all(run_id: str) -> str:
    return f"{ROOT}/{check_id(run_id, 'run id')}/lease/*"


def result(run_id: str, cred: str = ANONYMOUS) -> str:
    return f"{ROOT}/{check_id(run_id, 'run id')}/result/{check_id(cred, 'credential')}"


def result_all(run_id: str) -> str:
    return f"{ROOT}/{check_id(run_id, 'run id')}/result/*"


def credential_of(key: str) -> str | None:
    """The credential chunk of a lease or result key, or None if ``key`` is not one."""
    parts = str(key).split("/")
    if len(parts) == 4 and parts[0] == ROOT and parts[2] in ("lease", "result") and _ID.match(parts[3]):
        return parts[3]
    return None


def batch(run_id: str, batch_id: int) -> str:
    return f"{ROOT}/{check_id(run_id, 'run id')}/batch/{int(batch_id)}"


def batch_all(run_id: str) -> str:
    return f"{ROOT}/{check_id(run_id, 'run id')}/batch/*"


def worker_token(run_id: str, worker_id: str, cred: str = ANONYMOUS) -> str:
    return (f"{ROOT}/{check_id(run_id, 'run id')}/workers/{check_id(cred, 'credential')}/"
            f"{check_id(worker_id, 'worker id')}")


def workers_all(run_id: str) -> str:
    return f"{ROOT}/{check_id(run_id, 'run id')}/workers/*/*"


def worker_of_token(key: str) -> tuple[str, str] | None:
    """(credential, worker id) of a liveliness token key, or None if ``key`` is not one."""
    parts = str(key).split("/")
    if len(parts) == 5 and parts[0] == ROOT and parts[2] == "workers" \
            and _ID.match(parts[3]) and _ID.match(parts[4]):
        return parts[3], parts[4]
    return None


def batch_id_of(key: str) -> int | None:
    """The batch id in a batch key, or None if malformed."""
    parts = str(key).split("/")
    if len(parts) == 4 and parts[0] == ROOT and parts[2] == "batch":
        try:
            return int(parts[3])
        except ValueError:
            return None
    return None
