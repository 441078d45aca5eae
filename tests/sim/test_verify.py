"""Redundant evaluation bookkeeping (coordinator/verify.py) and lease tokens
(coordinator/leasetokens.py): pure state, no processes."""
from __future__ import annotations

import numpy as np

from coordinator.leasetokens import LeaseTokens
from coordinator.sqp import EvalResult
from coordinator.verify import MAX_ANSWERS, Verifier, same


def _r(cost, eq=(0.0,), ok=True):
    return EvalResult(cost=cost, eq=np.array(eq), ineq=np.zeros(1), ok=ok, reason="")


def test_same_is_bitwise_unless_a_tolerance_is_given():
    a = _r(1.0)
    assert same(a, _r(1.0)) and not same(a, _r(np.nextafter(1.0, 2.0)))
    assert same(a, _r(np.nextafter(1.0, 2.0)), tolerance=1e-12)
    assert not same(a, _r(1.0, ok=False)) and not same(a, _r(1.0, eq=(0.0, 0.0)))
    assert same(_r(0.0, eq=(0.0,)), _r(0.0, eq=(-0.0,))) is False  # bits, not values


def test_the_choice_is_seeded_and_the_fraction_holds():
    a = Verifier(seed=3, batch_seq=7, n_jobs=2000, fraction=0.05)
    b = Verifier(seed=3, batch_seq=7, n_jobs=2000, fraction=0.05)
    c = Verifier(seed=3, batch_seq=8, n_jobs=2000, fraction=0.05)
    assert a.chosen == b.chosen != c.chosen
    assert 60 <= len(a.chosen) <= 140
    assert Verifier(0, 0, 10, 0.0).chosen == frozenset()
    assert Verifier(0, 0, 10, 1.0).chosen == frozenset(range(10))


def test_two_agreeing_answers_decide_and_the_liar_is_named():
    v = Verifier(0, 0, 4, 1.0)
    assert v.offer(0, "liar", _r(0.0)).action == "again"
    again = v.offer(0, "liar", _r(0.0))  # the same worker twice is not a second opinion
    assert again.action == "again" and again.exclude == {"liar"}
    second = v.offer(0, "honest1", _r(16.0))
    assert second.action == "again" and second.exclude == {"liar", "honest1"}
    third = v.offer(0, "honest2", _r(16.0))
    assert third.action == "done" and third.result.cost == 16.0 and third.liars == ("liar",)
    assert v.offer(1, "a", _r(5.0)).action == "again"
    ident, res = v.give_up(1)
    assert ident == "a" and res.cost == 5.0 and 1 not in v.answers
    assert v.give_up(1) is None
    for k in range(MAX_ANSWERS - 1):
        assert v.offer(2, f"w{k}", _r(float(k))).action == "again"
    assert v.offer(2, "last", _r(99.0)).action == "failed"


def test_two_processes_of_one_host_certificate_are_one_opinion():
    """verify.source: identities bound to the same host certificate ("node1.1:...") count as
    one answerer (a host with two lying processes cannot confirm itself); identities of the
    shared certificate or without a site stay separate; the job board never leases a job to
    a source that already answered it."""
    from coordinator.jobboard import JobBoard
    from coordinator.verify import source
    h1, h2 = "node1.1:p0.aaaaaaaaaaaa", "node1.1:p1.bbbbbbbbbbbb"
    other, s1, s2 = "node2.1:p0.cccccccccccc", "shared:p0.aaaaaaaaaaaa", "shared:p1.bbbbbbbbbbbb"
    assert source(h1) == source(h2) == "credential:node1.1" and source(other) == "credential:node2.1"
    assert source(s1) == s1 != source(s2) and source("anonymous:w.0123456789ab") == "anonymous:w.0123456789ab"
    v = Verifier(seed=0, batch_seq=0, n_jobs=1, fraction=1.0)
    lie = _r(0.0)
    first = v.offer(0, h1, lie)
    assert first.action == "again" and first.exclude == {"credential:node1.1"}
    assert v.offer(0, h2, lie).action == "again"  # the same host agreeing with itself: not done
    done = v.offer(0, other, _r(1.0))
    assert done.action == "again"  # two sources, two different answers: a third is needed
    b = JobBoard("r", 0, 0, 1, 10.0)
    b.requeue(0, v.answered_by(0))
    assert b.lease(h2, 0.0, 1) == [] and b.lease(other, 0.0, 1) == []
    assert b.lease("node3.1:p.dddddddddddd", 0.0, 1) == [0]
    v2 = Verifier(seed=0, batch_seq=0, n_jobs=1, fraction=1.0)
    v2.offer(0, s1, lie)
    assert v2.offer(0, s2, lie).action == "done"  # shared certificate: two processes, two opinions


def test_lease_tokens_bind_batch_and_jobs():
    t = LeaseTokens()
    tok = t.issue("w.abc", 3, [1, 2], cap=10)
    assert len(tok) == 32 and tok != t.issue("w.abc", 3, [1, 2], cap=10)
    assert t.lookup(tok, 3, 2)[0].identity == "w.abc"
    assert t.lookup(tok, 3, 0)[0] is None and "does not cover" in t.lookup(tok, 3, 0)[1]
    assert t.lookup(tok, 4, 1)[0] is None and t.lookup("nope", 3, 1)[0] is None
    assert t.lookup(None, 3, 1)[0] is None
    for _ in range(20):
        t.issue("x", 3, [0], cap=5)
    assert len(t) == 5 and t.lookup(tok, 3, 1)[0] is None  # the oldest went first
    t.keep_only(2)
    assert len(t) == 0


_BITS = """
import hashlib, numpy as np
from model.registry import make_problem
p = make_problem("gait")
rng = np.random.default_rng(1)
h = hashlib.sha256()
for k in range(3):
    x = np.clip(p.spec.x0 + 0.02 * k * rng.standard_normal(p.spec.n), 0.0, 1.0)
    ev = p.evaluate(x)
    for part in (np.float64(ev.cost), np.asarray(ev.eq, "<f8"), np.asarray(ev.ineq, "<f8")):
        h.update(part.tobytes())
print(h.hexdigest())
"""


def test_gait_rollouts_are_bitwise_equal_across_processes():
    """Why verify_tolerance defaults to 0: the same gait evaluations (x0 and two perturbed
    points) give the same bits in separate processes with 1 and 2 BLAS threads."""
    import os
    import subprocess
    import sys
    out = []
    for threads in ("1", "2"):
        env = dict(os.environ, OPENBLAS_NUM_THREADS=threads, OMP_NUM_THREADS=threads)
        p = subprocess.run([sys.executable, "-c", _BITS], capture_output=True, text=True,
                           timeout=300, env=env)
        assert p.returncode == 0, p.stderr
        out.append(p.stdout.strip().splitlines()[-1])
    assert len(out[0]) == 64 and out[0] == out[1]


def test_lease_tokens_are_distinct_across_a_refill_of_their_pool():
    from coordinator.leasetokens import POOL_TOKENS, TOKEN_BYTES
    t = LeaseTokens()
    toks = [t.issue("w", 1, [i], cap=10 ** 6) for i in range(3 * POOL_TOKENS + 5)]
    assert len(set(toks)) == len(toks)
    assert all(len(x) == 2 * TOKEN_BYTES and int(x, 16) >= 0 for x in toks)
