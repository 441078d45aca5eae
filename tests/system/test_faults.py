"""Faults with real processes on hs071: workers killed, frozen, joining late, broken; the
coordinator killed and resumed, its checkpoint corrupted; lease replies lost; a job that
loses three workers. The reference result must be reproduced bit for bit (x_sha256) through
all of them. (Split from test_system.py.)"""
from __future__ import annotations

import os
import re
import shutil
import signal
import subprocess

import pytest

from helpers_proc import GAITOPT, StatusClient, free_port, read_result, wait_exit, wait_for, write_hs071_config
from hs071_runs import hs071_config, start_coordinator, start_worker, status_until
from model.numerics import fingerprint

pytestmark = pytest.mark.slow

F_STAR = 17.0140173  # Hock & Schittkowski (1981), problem 71


def test_worker_killed_mid_iteration(tmp_path, procs, reference):
    port = free_port()
    run_dir = tmp_path / "run"
    coord = start_coordinator(procs, "coord", run_dir, port, *hs071_config(tmp_path), "--eval-delay", "0.1")
    victim = start_worker(procs, "victim", port)
    start_worker(procs, "survivor", port)
    client = StatusClient(f"tcp/127.0.0.1:{port}")
    try:
        status_until(client, lambda d: d["iteration"] >= 2 and d["jobs"]["in_flight"] > 0
                      and any(w["id"] == "victim" and w["jobs_done"] > 0 for w in d["workers"]),
                      "iteration 2 with jobs in flight", procs)
    finally:
        client.close()
    victim.send_signal(signal.SIGKILL)
    assert wait_exit(coord, procs=procs) == 0, procs.logs()
    res = read_result(run_dir)
    assert res["x_sha256"] == reference["x_sha256"]
    assert res["server"]["lost_workers"] >= 1

def test_frozen_worker_loses_its_lease_and_its_late_results_are_ignored(tmp_path, procs, reference):
    port = free_port()
    run_dir = tmp_path / "run"
    # lease 0.5 s: the frozen worker's job expires well before its liveliness token (2 s link
    # lease) is declared gone, so both mechanisms act
    cfg = write_hs071_config(tmp_path / "run.toml", lease_timeout_s=0.5, batch_size=1)
    coord = start_coordinator(procs, "coord", run_dir, port, "--config", str(cfg), "--eval-delay", "0.3")
    frozen = start_worker(procs, "frozen", port)
    start_worker(procs, "steady", port)
    client = StatusClient(f"tcp/127.0.0.1:{port}")
    try:
        def frozen_holds_a_job(d):
            return d["iteration"] >= 1 and any(w["id"] == "frozen" and w["jobs_done"] > 0
                                               and w["in_flight"] > 0 for w in d["workers"])
        # Freeze it while it holds a lease (it is almost surely inside a 0.3 s evaluation);
        # if it slipped out of its job just then, thaw it and try again.
        for attempt in range(10):
            status_until(client, frozen_holds_a_job, "frozen worker holding a job", procs)
            before = client.status()
            frozen.send_signal(signal.SIGSTOP)
            try:
                status_until(client, lambda d: d["expired_leases"] > before["expired_leases"]
                              and all(w["in_flight"] == 0 for w in d["workers"] if w["id"] == "frozen"),
                              "the frozen worker's lease to expire", procs, timeout=10.0)
                break
            except AssertionError:
                frozen.send_signal(signal.SIGCONT)
        else:
            raise AssertionError("never caught the worker holding a lease\n" + procs.logs())
        status_until(client, lambda d: d["lost_workers"] > 0
                      and d["evaluations"] >= before["evaluations"] + 3,
                      "its token gone and its jobs reassigned", procs)
        frozen.send_signal(signal.SIGCONT)
        wait_for(lambda: coord.poll() is not None or (lambda d: d is not None and (
            d["late_results"] + d["duplicate_results"] + d["unknown_results"] > 0))(client.status()),
            "the thawed worker's late result (or the end of the run)", procs=procs)
    finally:
        client.close()
    assert wait_exit(coord, procs=procs) == 0, procs.logs()
    res = read_result(run_dir)
    assert res["x_sha256"] == reference["x_sha256"]
    srv = res["server"]
    assert srv["expired_leases"] >= 1 and srv["lost_workers"] >= 1, srv
    assert srv["late_results"] + srv["duplicate_results"] + srv["unknown_results"] > 0, procs.logs()
    assert frozen.poll() is None  # the thawed worker carried on
    frozen.send_signal(signal.SIGTERM)
    assert wait_exit(frozen, procs=procs) == 0

def test_coordinator_killed_and_resumed(tmp_path, procs, reference):
    port = free_port()
    run_dir = tmp_path / "run"
    coord = start_coordinator(procs, "coord", run_dir, port, *hs071_config(tmp_path), "--eval-delay", "0.1")
    workers = [start_worker(procs, f"w{i}", port) for i in range(2)]
    client = StatusClient(f"tcp/127.0.0.1:{port}")
    try:
        doc = status_until(client, lambda d: d["iteration"] >= 3 and d["jobs"]["done"] > 0,
                            "iteration 3 with results in the journal", procs)
    finally:
        client.close()
    coord.send_signal(signal.SIGKILL)
    wait_exit(coord, procs=procs)
    assert not (run_dir / "result.json").exists()
    again = start_coordinator(procs, "coord-resumed", run_dir, port, "--resume", "--eval-delay", "0.1")
    assert wait_exit(again, procs=procs) == 0, procs.logs()
    res = read_result(run_dir)
    assert res["x_sha256"] == reference["x_sha256"]
    assert res["evaluations"] == reference["evaluations"]
    assert res["server"]["run_id"] == doc["run_id"]  # the same run, carried on
    log = procs.log_of(again)
    assert "resuming from" in log, log
    assert all(w.poll() is None for w in workers)  # the workers carried on without restart

def test_a_worker_whose_queries_go_unanswered_reopens_its_session(tmp_path, procs):
    """--reopen-after S over real zenoh. (Why: after both ends were frozen at once, one of two
    workers here kept a transport that zenoh still called open, that took its queries and
    that neither end read any more; it never recovered by itself.) The coordinator here is a
    stand-in on a real session that finds the run for the worker but takes its lease requests
    without ever answering them, so they run into their 10 s timeout over a link that stays up,
    as on that wedged transport. With S = 10 the worker closes its session after the first
    such timeout and opens a new one: its liveliness token goes and comes back (the new
    session's), and the stand-in hears the worker's queries again, over the new session. A
    worker with S = 0 keeps its session. Tokens, queries and the worker's log are observed
    from outside; the mechanics alone are tests/unit/test_worker_reopen.py."""
    import queue
    import time

    from protocol import codec, keys
    from protocol import messages as m
    from protocol.session import LivelinessEvent
    from protocol.transport import open_session

    port = free_port()
    inbox: queue.Queue = queue.Queue()
    held, events, asked = [], [], []  # unanswered queries; (alive, worker); (time, tag, worker)
    with open_session("peer", listen=(f"tcp/127.0.0.1:{port}",)) as s:
        s.serve(keys.RUN, "run", inbox)
        s.serve(keys.lease_all("r1"), "lease", inbox)
        s.watch_liveliness(keys.workers_all("r1"), "live", inbox)
        renewing = start_worker(procs, "renewing", port, "--reopen-after", "10")
        plain = start_worker(procs, "plain", port, "--reopen-after", "0")

        def pump(until):
            while True:
                try:
                    item = inbox.get(timeout=0.2)
                except queue.Empty:
                    if until():
                        return
                    continue
                if isinstance(item, LivelinessEvent):
                    events.append((item.alive, keys.worker_of_token(item.key)[1].split(".")[0]))
                elif item.tag == "run":
                    asked.append((time.monotonic(), "run", codec.decode(item.payload).worker_id))
                    item.reply(codec.encode(m.RunInfo(run_id="r1", problem="hs071", state="running")))
                else:  # a lease request: taken, never answered
                    asked.append((time.monotonic(), "lease", codec.decode(item.payload).worker_id))
                    held.append(item)

        def renewed():
            return [e for e in events if e[1] == "renewing"] == [(True, "renewing"), (False, "renewing"),
                                                                 (True, "renewing")]
        deadline = time.monotonic() + 60.0
        pump(lambda: renewed() or time.monotonic() > deadline)
        assert renewed(), (events, procs.logs())
        back = time.monotonic()
        pump(lambda: any(t > back and w == "renewing" for t, _, w in asked) or time.monotonic() > deadline)
        assert any(t > back and w == "renewing" for t, _, w in asked), (asked, procs.logs())
        for item in held:
            item.drop()
    assert "reopening the zenoh session" in procs.log_of(renewing)
    assert [e for e in events if e[1] == "plain"] == [(True, "plain")], events  # never renewed
    assert "reopening" not in procs.log_of(plain)
    for w in (renewing, plain):
        w.send_signal(signal.SIGTERM)
        assert wait_exit(w, procs=procs) == 0, procs.logs()
    # (it went on renewing while nothing answered, once per 10 s stretch)
    assert re.search(r"session reopened [1-9]\d* time\(s\)", procs.log_of(renewing)), procs.log_of(renewing)


def test_worker_joining_mid_run_gets_work(tmp_path, procs, reference):
    port = free_port()
    run_dir = tmp_path / "run"
    coord = start_coordinator(procs, "coord", run_dir, port, *hs071_config(tmp_path), "--eval-delay", "0.2")
    start_worker(procs, "early", port)
    client = StatusClient(f"tcp/127.0.0.1:{port}")
    try:
        # 0.2 s per evaluation: ~15 s of run left for the joiner to start and get work
        status_until(client, lambda d: d["iteration"] >= 1, "iteration 1", procs)
        start_worker(procs, "joiner", port)
        doc = status_until(client, lambda d: any(w["id"] == "joiner" and w["jobs_done"] > 0
                                                  for w in d["workers"]),
                            "the joiner with jobs_done > 0", procs)
        assert doc["state"] == "running"
    finally:
        client.close()
    assert wait_exit(coord, procs=procs) == 0, procs.logs()
    assert read_result(run_dir)["x_sha256"] == reference["x_sha256"]

def test_lease_whose_reply_was_lost_is_requeued(tmp_path, procs, reference):
    """A worker whose lease request timed out never sees the reply; when it asks again its
    jobs must come back (they used to stay leased to it, renewed by every request: a stall)."""
    from protocol import codec
    from protocol import messages as m

    port = free_port()
    run_dir = tmp_path / "run"
    coord = start_coordinator(procs, "coord", run_dir, port, *hs071_config(tmp_path, lease_timeout_s=5.0))
    client = StatusClient(f"tcp/127.0.0.1:{port}")
    try:
        doc = status_until(client, lambda d: d.get("run_id"), "a run id", procs)
        from protocol import keys
        wkey = "ab" * 16
        client.session.token(keys.worker_token(doc["run_id"], keys.worker_identity("ghost", wkey)))
        ask = codec.encode(m.LeaseRequest(numerics=fingerprint(), run_id=doc["run_id"], worker_id="ghost", host="test",
                                          max_jobs=1, worker_key=wkey))
        key = keys.lease(doc["run_id"])

        def lease():
            rep = client.request(key, ask, timeout=5.0)
            if rep is None or rep.data is None:
                return None
            msg = codec.decode(rep.data, (m.Lease, m.NoWork, m.ErrorReply))
            return msg if isinstance(msg, m.Lease) else None

        first = wait_for(lease, "a first lease", procs=procs)  # its reply is "lost": ignored
        second = lease()
        assert second is not None and [j.index for j in second.jobs] == [j.index for j in first.jobs]
        # a real worker then finishes the run with the reference bits
        start_worker(procs, "real", port)
        assert wait_exit(coord, procs=procs) == 0, procs.logs()
    finally:
        client.close()
    assert read_result(run_dir)["x_sha256"] == reference["x_sha256"]
    assert "their lease never reached it; requeued" in procs.logs()

def test_worker_that_cannot_build_the_problem_neither_stalls_nor_changes_the_run(tmp_path, procs, reference):
    """A broken worker reports worker errors: its jobs go to the healthy worker, it gets no
    more of that batch (no spinning), and the result keeps the reference bits."""
    import sys
    from pathlib import Path

    port = free_port()
    run_dir = tmp_path / "run"
    coord = start_coordinator(procs, "coord", run_dir, port, *hs071_config(tmp_path))
    script = Path(__file__).with_name("broken_worker.py")
    broken = subprocess.Popen([sys.executable, str(script), f"tcp/127.0.0.1:{port}", "broken"],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    try:
        client = StatusClient(f"tcp/127.0.0.1:{port}")
        try:
            status_until(client, lambda d: d.get("worker_errors", 0) >= 1, "a worker error", procs)
        finally:
            client.close()
        start_worker(procs, "healthy", port)
        assert wait_exit(coord, procs=procs) == 0, procs.logs()
    finally:
        broken.kill()
        broken.wait(timeout=30)
    res = read_result(run_dir)
    assert res["x_sha256"] == reference["x_sha256"]
    log = procs.logs()
    assert "cannot evaluate batch" in log
    assert res["server"]["rejected_messages"] == 0  # no spinning on refused results
    assert res["server"]["worker_errors"] >= 1

def _children(pid: int) -> list[int]:
    out = subprocess.run(["ps", "-ww", "-o", "pid=,args=", "--ppid", str(pid)], capture_output=True, text=True)
    return [int(line.split()[0]) for line in out.stdout.splitlines() if "spawn_main" in line]

def test_solve_replaces_a_killed_worker_and_kill_of_solve_leaves_no_orphans(tmp_path, procs, reference):
    """kill -9 of solve's only worker: a new one is started and the run ends with the
    reference bits. Then kill -9 of a second solve: its workers exit with it."""
    run_dir = tmp_path / "run"
    port = free_port()
    p = procs.start("solve", "solve", "--config", hs071_config(tmp_path)[1], "--workers", "1",
                    "--run-dir", str(run_dir), "--listen", f"tcp/127.0.0.1:{port}", "--eval-delay", "0.3")
    victims = wait_for(lambda: _children(p.pid) or None, "solve's worker process", procs=procs)
    client = StatusClient(f"tcp/127.0.0.1:{port}")
    try:  # 0.3 s per evaluation: ~17 s of run, the kill lands mid-run
        status_until(client, lambda d: d["jobs"]["done"] > 0 or d["iteration"] > 0, "a first result", procs)
    finally:
        client.close()
    os.kill(victims[0], signal.SIGKILL)
    assert wait_exit(p, procs=procs) == 0, procs.logs()
    assert "[supervisor] worker" in procs.log_of(p)
    assert read_result(run_dir)["x_sha256"] == reference["x_sha256"]

    q = procs.start("solve2", "solve", "--config", hs071_config(tmp_path, name="r2.toml")[1], "--workers", "2",
                    "--run-dir", str(tmp_path / "run2"), "--eval-delay", "0.5")
    kids = wait_for(lambda: (lambda k: k if len(k) == 2 else None)(_children(q.pid)), "2 workers", procs=procs)
    q.send_signal(signal.SIGKILL)
    wait_exit(q, procs=procs)

    def orphans_gone():
        alive = []
        for k in kids:
            try:
                os.kill(k, 0)
                alive.append(k)
            except ProcessLookupError:
                pass
        return not alive
    wait_for(orphans_gone, "the killed solve's workers to exit", timeout=60, procs=procs)

def test_corrupt_checkpoint_on_resume(tmp_path, procs, reference):
    run_dir = tmp_path / "run"
    shutil.copytree(reference["run_dir"], run_dir)
    (run_dir / "result.json").unlink()
    ckpts = sorted((run_dir / "checkpoints").glob("ckpt-*.bin"))
    assert len(ckpts) >= 2
    newest = ckpts[-1]
    data = bytearray(newest.read_bytes())
    data[len(data) // 2] ^= 0xFF
    newest.write_bytes(bytes(data))
    port = free_port()
    coord = start_coordinator(procs, "coord", run_dir, port, "--resume")
    start_worker(procs, "w", port)  # the batch after the older checkpoint may need evaluating
    rc = wait_exit(coord, procs=procs)
    log = procs.log_of(coord)
    assert newest.name in log, log  # the message names the corrupt file
    assert rc == 0, log  # it fell back to the older checkpoint...
    assert read_result(run_dir)["x_sha256"] == reference["x_sha256"]  # ...and finished the same
    # every checkpoint corrupt: refused, naming the files, non-zero exit
    for p in (run_dir / "checkpoints").glob("ckpt-*.bin"):
        p.write_bytes(b"garbage")
    (run_dir / "result.json").unlink()
    out = subprocess.run([str(GAITOPT), "coordinator", "--run-dir", str(run_dir), "--resume",
                          "--listen", f"tcp/127.0.0.1:{free_port()}"],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode != 0
    assert "ckpt-" in out.stderr and "no usable checkpoint" in out.stderr, out.stderr

def test_a_job_that_loses_three_workers_is_answered_as_failed(tmp_path, procs):
    """Workers that vanish holding job 0 (liveliness token gone) get it requeued; after the
    third loss it is answered as a failed evaluation and the batch goes on (Ray/Dask: 3)."""
    from protocol import codec, keys
    from protocol import messages as m
    port = free_port()
    coord = start_coordinator(procs, "coord", tmp_path / "run", port, *hs071_config(tmp_path))
    client = StatusClient(f"tcp/127.0.0.1:{port}")
    try:
        rid = status_until(client, lambda d: d["state"] == "waiting", "waiting", procs)["run_id"]
        for k in range(3):
            wid, wkey = f"fake{k}", f"{k:032x}"
            ident = keys.worker_identity(wid, wkey)
            tok = client.session.token(keys.worker_token(rid, ident))
            status_until(client, lambda d: any(w["identity"] == keys.bound_identity(keys.ANONYMOUS, ident) and w["alive"]
                                                for w in d["workers"]), f"{wid} seen", procs)
            rep = client.request(keys.lease(rid), codec.encode(m.LeaseRequest(numerics=fingerprint(),
                run_id=rid, worker_id=wid, host="test", max_jobs=1, worker_key=wkey)))
            lease = codec.decode(rep.data, m.Lease)
            assert [j.index for j in lease.jobs] == [0]  # the lowest queued job, again
            client.session.undeclare(tok)
            status_until(client, lambda d: d["lost_workers"] == k + 1, f"{wid} lost", procs)
        doc = status_until(client, lambda d: d["jobs"]["done"] == 1, "job 0 answered", procs)
        assert doc["jobs"]["in_flight"] == 0
        assert "poisoned" in procs.log_of(coord)
    finally:
        client.close()
