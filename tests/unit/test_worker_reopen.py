"""worker.service.Worker's session watchdog (WorkerConfig.reopen_after_s) on sessions that
only count what they are asked: queries that run into their timeout for reopen_after_s renew
the session (the old one closed, a new one opened, the run's liveliness token declared on
it); queries that fail at once (nothing answers) and answered ones do not. The real transport
is in tests/system/test_faults.py."""
from __future__ import annotations

import time

import pytest

from protocol import messages as m
from protocol.session import Reply, StopFlag
from worker.service import Worker, WorkerConfig

TIMEOUT = 0.05  # s, the queries' timeout here


class FakeSession:
    """mode "timeout": every query waits out its timeout unanswered (a wedged transport);
    "fast": fails at once; "answer": answers with ``reply``."""

    def __init__(self, opener: "Opener"):
        self.opener = opener
        self.tokens: list[str] = []
        self.closed = False

    def request(self, key, payload=b"", timeout=5.0):
        mode = self.opener.mode
        if mode == "timeout":
            time.sleep(timeout)
            return Reply(None, "no reply")
        if mode == "fast":
            return Reply(None, "nothing answers")
        return Reply(self.opener.reply)

    def token(self, key):
        if self.opener.refuse_tokens > 0:
            self.opener.refuse_tokens -= 1
            raise RuntimeError("session closing")
        self.tokens.append(key)
        return key

    def undeclare(self, entity):
        self.tokens.remove(entity)

    def close(self):
        self.closed = True


class Opener:
    def __init__(self, mode: str):
        self.mode = mode
        self.reply = b""
        self.refuse_tokens = 0  # token declarations to refuse (raise), then accept
        self.sessions: list[FakeSession] = []

    def __call__(self, role, mode, connect=(), site=None, insecure=False, warn=None):
        s = FakeSession(self)
        self.sessions.append(s)
        return s


def _worker(mode: str, reopen_after_s: float) -> tuple[Worker, Opener]:
    opener = Opener(mode)
    cfg = WorkerConfig(connect=("tcp/127.0.0.1:7447",), worker_id="w1", host="h",
                       request_timeout_s=TIMEOUT, reopen_after_s=reopen_after_s)
    w = Worker(cfg, StopFlag(), open_session=opener)
    assert w._open()
    w.run_id = "r1"
    w.token = w.session.token("gaitopt/r1/workers/w1")
    return w, opener


def _ask(w: Worker, n: int) -> None:
    for _ in range(n):
        w._query("gaitopt/r1/lease/anonymous", m.RunQuery(worker_id="w1"), (m.RunInfo,))


def test_queries_that_time_out_for_reopen_after_s_renew_the_session():
    w, opener = _worker("timeout", reopen_after_s=3.5 * TIMEOUT)
    _ask(w, 3)  # 3 x TIMEOUT of silence: not yet
    assert len(opener.sessions) == 1 and w.reopened == 0
    _ask(w, 1)  # 4 x TIMEOUT >= 3.5 x TIMEOUT
    assert len(opener.sessions) == 2 and w.reopened == 1
    old, new = opener.sessions
    assert old.closed and not new.closed
    assert w.session is new and len(new.tokens) == 1 and w.token == new.tokens[0]
    assert w.run_id == "r1"  # the same run, served on over the new session
    _ask(w, 3)  # the stretch starts again from the renewal
    assert len(opener.sessions) == 2
    _ask(w, 1)
    assert len(opener.sessions) == 3


def test_queries_that_fail_at_once_or_are_answered_never_renew():
    w, opener = _worker("fast", reopen_after_s=TIMEOUT)
    end = time.monotonic() + 6 * TIMEOUT
    while time.monotonic() < end:  # nothing answers, for longer than reopen_after_s
        _ask(w, 1)
        time.sleep(TIMEOUT / 5)
    assert len(opener.sessions) == 1 and w.reopened == 0
    # an answer between timed-out queries ends their stretch
    w2, op2 = _worker("timeout", reopen_after_s=2.5 * TIMEOUT)
    _ask(w2, 2)
    op2.mode, op2.reply = "answer", b"not a message"  # an answer, even one that does not decode
    _ask(w2, 1)
    op2.mode = "timeout"
    _ask(w2, 2)
    assert len(op2.sessions) == 1
    _ask(w2, 1)
    assert len(op2.sessions) == 2


def test_reopen_after_must_be_zero_or_at_least_the_query_timeout():
    with pytest.raises(ValueError, match="reopen_after_s"):
        _worker("answer", reopen_after_s=TIMEOUT / 2)
    w, opener = _worker("timeout", reopen_after_s=0.0)  # 0: never
    _ask(w, 5)
    assert len(opener.sessions) == 1


def test_a_token_the_new_session_refused_is_declared_before_the_next_lease_request():
    from protocol import keys
    w, opener = _worker("timeout", reopen_after_s=TIMEOUT)
    opener.refuse_tokens = 1
    _ask(w, 1)  # renews; the new session refuses the token once (logged, not raised)
    assert len(opener.sessions) == 2 and w.token is None and w.run_id == "r1"
    opener.mode = "fast"
    w._request_lease()  # declares it first (the request itself then fails at once)
    assert len(opener.sessions) == 2
    assert opener.sessions[1].tokens == [w.token] == [keys.worker_token("r1", w.identity, w.cred)]
