"""System tests with real processes (`.venv/bin/gaitopt coordinator|worker|status`) talking
Zenoh over 127.0.0.1 on free ports, on the hs071 problem (f* = 17.0140173, Hock &
Schittkowski 1981, problem 71). Every wait is on a condition with a generous deadline;
every process is killed in teardown.

The reference result (1 coordinator + 2 workers) must be reproduced bit for bit (x_sha256)
with 1 and 3 workers, after a worker is killed or frozen, after the coordinator is killed and
resumed, and with a worker joining mid-run: evaluations are deterministic and results are
reduced in index order, whoever computed them and whenever they arrived.
"""
from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess

import pytest

from helpers_proc import GAITOPT, Procs, StatusClient, free_port, read_result, wait_exit, wait_for, write_hs071_config

pytestmark = pytest.mark.slow

F_STAR = 17.0140173  # Hock & Schittkowski (1981), problem 71
REQUIRED = ("run_id", "problem", "state", "iteration", "cost", "max_violation", "step",
            "best_cost", "jobs", "evals_per_s", "workers", "checkpoint", "eta_s",
            "rejected_messages")


def _coordinator(procs: Procs, name: str, run_dir, port: int, *extra: str):
    return procs.start(name, "coordinator", "--run-dir", str(run_dir),
                       "--listen", f"tcp/127.0.0.1:{port}", *extra)


def _worker(procs: Procs, name: str, port: int, *extra: str):
    return procs.start(name, "worker", "--connect", f"tcp/127.0.0.1:{port}", "--id", name, *extra)


def _status_until(client: StatusClient, cond, what: str, procs: Procs, timeout: float = 120.0):
    def check():
        doc = client.status()
        return doc if doc is not None and cond(doc) else None
    return wait_for(check, what, timeout=timeout, procs=procs)


def _config(tmp_path, name: str = "run.toml", **kw) -> tuple[str, str]:
    """("--config", path) of an hs071 run config; one job per lease by default, so every
    worker gets a share of hs071's 4-5 job batches."""
    kw.setdefault("batch_size", 1)
    return "--config", str(write_hs071_config(tmp_path / name, **kw))


def _run(tmp_path, procs: Procs, n_workers: int, tag: str, config_args=(), pool: bool = False) -> dict:
    """A whole run; ``pool``: one `worker --processes N` instead of N worker commands."""
    port = free_port()
    run_dir = tmp_path / f"run-{tag}"
    coord = _coordinator(procs, f"coord-{tag}", run_dir, port, *config_args)
    if pool:
        workers = [_worker(procs, f"pool{tag}", port, "--processes", str(n_workers))]
    else:
        workers = [_worker(procs, f"w{tag}{i}", port) for i in range(n_workers)]
    assert wait_exit(coord, procs=procs) == 0, procs.logs()
    for w in workers:  # SIGTERM: a worker finishes or hands back its job and exits 0
        w.send_signal(signal.SIGTERM)
    for w in workers:
        assert wait_exit(w, procs=procs) == 0, procs.logs()
    return read_result(run_dir)


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """1 coordinator + 2 workers, no delay: the result every other run must reproduce."""
    tmp = tmp_path_factory.mktemp("reference")
    procs = Procs(tmp / "logs")
    try:
        res = _run(tmp, procs, 2, "ref", _config(tmp))
    finally:
        procs.kill_all()
    res["run_dir"] = str(tmp / "run-ref")
    return res


def test_two_workers_reach_the_optimum(reference):
    assert reference["problem"] == "hs071"
    assert reference["success"] is True
    # issue 8's rule in result.json: feasible at x and the stationarity test that passed
    assert reference["feasible"] is True and reference["feasibility_ratio"] <= 1
    st = reference["stationarity"]
    assert st["test"] == "kkt" and st["value"] <= st["limit"] == 1e-6
    assert abs(reference["cost"] - F_STAR) < 1e-6
    assert reference["max_violation"] < 1e-6
    assert len(reference["x"]) == 4 and reference["iterations"] > 0
    assert reference["evaluations"] >= 5 * reference["iterations"]
    import hashlib

    import numpy as np
    assert reference["x_sha256"] == hashlib.sha256(
        np.asarray(reference["x"], dtype="<f8").tobytes()).hexdigest()


def test_same_result_with_one_and_three_workers(tmp_path, procs, reference):
    one = _run(tmp_path, procs, 1, "one", ("--problem", "hs071"))  # default: 8 jobs per lease
    three = _run(tmp_path, procs, 3, "three", _config(tmp_path), pool=True)  # --processes 3
    assert one["x_sha256"] == reference["x_sha256"]
    assert three["x_sha256"] == reference["x_sha256"]
    assert one["evaluations"] == three["evaluations"] == reference["evaluations"]


def test_status_over_zenoh_while_waiting_then_running(tmp_path, procs):
    port = free_port()
    run_dir = tmp_path / "run"
    coord = _coordinator(procs, "coord", run_dir, port, "--problem", "hs071", "--eval-delay", "0.05")
    client = StatusClient(f"tcp/127.0.0.1:{port}")
    try:
        doc = _status_until(client, lambda d: d["state"] == "waiting", "state waiting", procs)
        for k in REQUIRED:
            assert k in doc, k
        assert doc["problem"] == "hs071" and doc["workers"] == []
        assert doc["message"] == "waiting for workers"
        assert set(doc["jobs"]) >= {"queued", "in_flight", "done"}
        assert doc["jobs"]["queued"] == doc["jobs"]["total"] > 0
        # the CLI: JSON and the readable table, and a clear failure when nothing answers
        out = subprocess.run([str(GAITOPT), "status", "--connect", f"tcp/127.0.0.1:{port}", "--json"],
                             capture_output=True, text=True, timeout=60)
        assert out.returncode == 0, out.stderr
        assert json.loads(out.stdout)["run_id"] == doc["run_id"]
        out = subprocess.run([str(GAITOPT), "status", "--connect", f"tcp/127.0.0.1:{port}"],
                             capture_output=True, text=True, timeout=60)
        assert out.returncode == 0 and "waiting for workers" in out.stdout, out
        dead = free_port()
        out = subprocess.run([str(GAITOPT), "status", "--connect", f"tcp/127.0.0.1:{dead}",
                              "--timeout", "2"], capture_output=True, text=True, timeout=60)
        assert out.returncode != 0 and f"127.0.0.1:{dead}" in out.stderr, out
        _worker(procs, "wA", port)
        doc = _status_until(client, lambda d: d["state"] == "running" and d["workers"]
                            and d["workers"][0]["jobs_done"] > 0, "running with wA", procs)
        w = doc["workers"][0]
        assert w["id"] == "wA" and w["host"] and w["last_seen"] > 0
        assert doc["evals_per_s"] >= 0 and doc["iteration"] >= 0
        doc = _status_until(client, lambda d: d["checkpoint"]["path"], "a checkpoint", procs)
        assert os.path.exists(doc["checkpoint"]["path"])
    finally:
        client.close()
    assert wait_exit(coord, procs=procs) == 0


def test_worker_killed_mid_iteration(tmp_path, procs, reference):
    port = free_port()
    run_dir = tmp_path / "run"
    coord = _coordinator(procs, "coord", run_dir, port, *_config(tmp_path), "--eval-delay", "0.1")
    victim = _worker(procs, "victim", port)
    _worker(procs, "survivor", port)
    client = StatusClient(f"tcp/127.0.0.1:{port}")
    try:
        _status_until(client, lambda d: d["iteration"] >= 2 and d["jobs"]["in_flight"] > 0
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
    coord = _coordinator(procs, "coord", run_dir, port, "--config", str(cfg), "--eval-delay", "0.3")
    frozen = _worker(procs, "frozen", port)
    _worker(procs, "steady", port)
    client = StatusClient(f"tcp/127.0.0.1:{port}")
    try:
        def frozen_holds_a_job(d):
            return d["iteration"] >= 1 and any(w["id"] == "frozen" and w["jobs_done"] > 0
                                               and w["in_flight"] > 0 for w in d["workers"])
        # Freeze it while it holds a lease (it is almost surely inside a 0.3 s evaluation);
        # if it slipped out of its job just then, thaw it and try again.
        for attempt in range(10):
            _status_until(client, frozen_holds_a_job, "frozen worker holding a job", procs)
            before = client.status()
            frozen.send_signal(signal.SIGSTOP)
            try:
                _status_until(client, lambda d: d["expired_leases"] > before["expired_leases"]
                              and all(w["in_flight"] == 0 for w in d["workers"] if w["id"] == "frozen"),
                              "the frozen worker's lease to expire", procs, timeout=10.0)
                break
            except AssertionError:
                frozen.send_signal(signal.SIGCONT)
        else:
            raise AssertionError("never caught the worker holding a lease\n" + procs.logs())
        _status_until(client, lambda d: d["lost_workers"] > 0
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
    coord = _coordinator(procs, "coord", run_dir, port, *_config(tmp_path), "--eval-delay", "0.1")
    workers = [_worker(procs, f"w{i}", port) for i in range(2)]
    client = StatusClient(f"tcp/127.0.0.1:{port}")
    try:
        doc = _status_until(client, lambda d: d["iteration"] >= 3 and d["jobs"]["done"] > 0,
                            "iteration 3 with results in the journal", procs)
    finally:
        client.close()
    coord.send_signal(signal.SIGKILL)
    wait_exit(coord, procs=procs)
    assert not (run_dir / "result.json").exists()
    again = _coordinator(procs, "coord-resumed", run_dir, port, "--resume", "--eval-delay", "0.1")
    assert wait_exit(again, procs=procs) == 0, procs.logs()
    res = read_result(run_dir)
    assert res["x_sha256"] == reference["x_sha256"]
    assert res["evaluations"] == reference["evaluations"]
    assert res["server"]["run_id"] == doc["run_id"]  # the same run, carried on
    log = procs.log_of(again)
    assert "resuming from" in log, log
    assert all(w.poll() is None for w in workers)  # the workers carried on without restart


def test_worker_joining_mid_run_gets_work(tmp_path, procs, reference):
    port = free_port()
    run_dir = tmp_path / "run"
    coord = _coordinator(procs, "coord", run_dir, port, *_config(tmp_path), "--eval-delay", "0.2")
    _worker(procs, "early", port)
    client = StatusClient(f"tcp/127.0.0.1:{port}")
    try:
        # 0.2 s per evaluation: ~15 s of run left for the joiner to start and get work
        _status_until(client, lambda d: d["iteration"] >= 1, "iteration 1", procs)
        _worker(procs, "joiner", port)
        doc = _status_until(client, lambda d: any(w["id"] == "joiner" and w["jobs_done"] > 0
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
    coord = _coordinator(procs, "coord", run_dir, port, *_config(tmp_path, lease_timeout_s=5.0))
    client = StatusClient(f"tcp/127.0.0.1:{port}")
    try:
        doc = _status_until(client, lambda d: d.get("run_id"), "a run id", procs)
        from protocol import keys
        wkey = "ab" * 16
        client.session.token(keys.worker_token(doc["run_id"], keys.worker_identity("ghost", wkey)))
        ask = codec.encode(m.LeaseRequest(run_id=doc["run_id"], worker_id="ghost", host="test",
                                          max_jobs=1, worker_key=wkey))
        key = f"gaitopt/{doc['run_id']}/lease"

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
        _worker(procs, "real", port)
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
    coord = _coordinator(procs, "coord", run_dir, port, *_config(tmp_path))
    script = Path(__file__).with_name("broken_worker.py")
    broken = subprocess.Popen([sys.executable, str(script), f"tcp/127.0.0.1:{port}", "broken"],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    try:
        client = StatusClient(f"tcp/127.0.0.1:{port}")
        try:
            _status_until(client, lambda d: d.get("worker_errors", 0) >= 1, "a worker error", procs)
        finally:
            client.close()
        _worker(procs, "healthy", port)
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
    p = procs.start("solve", "solve", "--config", _config(tmp_path)[1], "--workers", "1",
                    "--run-dir", str(run_dir), "--listen", f"tcp/127.0.0.1:{port}", "--eval-delay", "0.3")
    victims = wait_for(lambda: _children(p.pid) or None, "solve's worker process", procs=procs)
    client = StatusClient(f"tcp/127.0.0.1:{port}")
    try:  # 0.3 s per evaluation: ~17 s of run, the kill lands mid-run
        _status_until(client, lambda d: d["jobs"]["done"] > 0 or d["iteration"] > 0, "a first result", procs)
    finally:
        client.close()
    os.kill(victims[0], signal.SIGKILL)
    assert wait_exit(p, procs=procs) == 0, procs.logs()
    assert "[supervisor] worker" in procs.log_of(p)
    assert read_result(run_dir)["x_sha256"] == reference["x_sha256"]

    q = procs.start("solve2", "solve", "--config", _config(tmp_path, name="r2.toml")[1], "--workers", "2",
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
    coord = _coordinator(procs, "coord", run_dir, port, "--resume")
    _worker(procs, "w", port)  # the batch after the older checkpoint may need evaluating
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


def test_resume_refuses_a_conflicting_problem(tmp_path, reference):
    run_dir = tmp_path / "run"
    shutil.copytree(reference["run_dir"], run_dir)
    out = subprocess.run([str(GAITOPT), "coordinator", "--run-dir", str(run_dir), "--resume",
                          "--problem", "gait", "--listen", f"tcp/127.0.0.1:{free_port()}"],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 2, out
    assert "hs071" in out.stderr and "gait" in out.stderr, out.stderr
    out = subprocess.run([str(GAITOPT), "coordinator", "--run-dir", str(run_dir),
                          "--problem", "hs071", "--listen", f"tcp/127.0.0.1:{free_port()}"],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 2 and "--resume" in out.stderr, out


def test_solve_embedded(tmp_path, procs, reference):
    """`gaitopt solve`: embedded coordinator + 2 spawned workers, a progress line per batch."""
    run_dir = tmp_path / "run"
    port = free_port()
    p = procs.start("solve", "solve", "--config", _config(tmp_path)[1], "--workers", "2",
                    "--run-dir", str(run_dir), "--listen", f"tcp/127.0.0.1:{port}",
                    "--eval-delay", "0.05")
    client = StatusClient(f"tcp/127.0.0.1:{port}")
    try:  # the embedded coordinator answers status like a stand-alone one
        _status_until(client, lambda d: d["state"] == "running" and d["live_workers"] == 2,
                      "solve running with its 2 workers", procs)
    finally:
        client.close()
    assert wait_exit(p, procs=procs) == 0, procs.logs()
    assert f"gaitopt status --connect tcp/127.0.0.1:{port}" in procs.log_of(p)

    def group_gone() -> bool:  # solve stopped its spawned workers before exiting
        try:
            os.killpg(p.pid, 0)
        except ProcessLookupError:
            return True
        return False
    # (multiprocessing's resource tracker leaves a moment after its parent)
    wait_for(group_gone, "solve's worker processes to be gone", timeout=30, procs=procs)
    lines = [ln for ln in procs.log_of(p).splitlines() if ln.startswith("iter ")]
    assert len(lines) >= read_result(run_dir)["iterations"] > 5  # one line per batch
    assert "cost" in lines[-1] and "workers 2" in lines[-1]
    assert read_result(run_dir)["x_sha256"] == reference["x_sha256"]


def test_a_job_that_loses_three_workers_is_answered_as_failed(tmp_path, procs):
    """Workers that vanish holding job 0 (liveliness token gone) get it requeued; after the
    third loss it is answered as a failed evaluation and the batch goes on (Ray/Dask: 3)."""
    from protocol import codec, keys
    from protocol import messages as m
    port = free_port()
    coord = _coordinator(procs, "coord", tmp_path / "run", port, *_config(tmp_path))
    client = StatusClient(f"tcp/127.0.0.1:{port}")
    try:
        rid = _status_until(client, lambda d: d["state"] == "waiting", "waiting", procs)["run_id"]
        for k in range(3):
            wid, wkey = f"fake{k}", f"{k:032x}"
            ident = keys.worker_identity(wid, wkey)
            tok = client.session.token(keys.worker_token(rid, ident))
            _status_until(client, lambda d: any(w["identity"] == ident and w["alive"]
                                                for w in d["workers"]), f"{wid} seen", procs)
            rep = client.request(keys.lease(rid), codec.encode(m.LeaseRequest(
                run_id=rid, worker_id=wid, host="test", max_jobs=1, worker_key=wkey)))
            lease = codec.decode(rep.data, m.Lease)
            assert [j.index for j in lease.jobs] == [0]  # the lowest queued job, again
            client.session.undeclare(tok)
            _status_until(client, lambda d: d["lost_workers"] == k + 1, f"{wid} lost", procs)
        doc = _status_until(client, lambda d: d["jobs"]["done"] == 1, "job 0 answered", procs)
        assert doc["jobs"]["in_flight"] == 0
        assert "poisoned" in procs.log_of(coord)
    finally:
        client.close()


def test_unsendable_requests_become_failed_evaluations():
    import numpy as np

    from coordinator import sqp as o
    from coordinator.leasing import invalid_requests
    from model.registry import make_problem
    spec = make_problem("hs071").spec
    b = o.Batch(iteration=0, phase="line_search", base_x=np.ones(4), seq=0, requests=(
        o.Request(0, "point", x=np.array([1, np.nan, 1, 1.0])), o.Request(1, "point", x=np.ones(4)),
        o.Request(2, "perturb", var=7, step=1e-3), o.Request(3, "point", x=np.ones(3)),
        o.Request(4, "perturb", var=1, step=float("inf")), o.Request(5, "base")))
    bad = invalid_requests(b, spec)
    assert sorted(bad) == [0, 2, 3, 4]
    assert all(not r.ok and r.eq.shape == (1,) and r.ineq.shape == (1,) for r in bad.values())
    b2 = o.Batch(iteration=0, phase="gradient", base_x=np.array([1, 2, np.inf, 4.0]), seq=0,
                 requests=(o.Request(0, "base"), o.Request(1, "perturb", var=0, step=1e-6)))
    assert sorted(invalid_requests(b2, spec)) == [0, 1]


def test_through_a_router(tmp_path, procs, reference):
    """Multi-site shape: coordinator and workers each connect to a router (here the Python
    `gaitopt router`; zenohd works the same); the result is the same bits. The router's
    SIGTERM exits 0."""
    rport, cport = free_port(), free_port()
    router = procs.start("router", "router", "--listen", f"tcp/127.0.0.1:{rport}")
    coord = _coordinator(procs, "coord", tmp_path / "run", cport, *_config(tmp_path),
                         "--connect", f"tcp/127.0.0.1:{rport}")
    workers = [_worker(procs, f"w{i}", rport) for i in range(2)]
    assert wait_exit(coord, procs=procs) == 0, procs.logs()
    assert read_result(tmp_path / "run")["x_sha256"] == reference["x_sha256"]
    for p in workers + [router]:
        p.send_signal(signal.SIGTERM)
    for p in workers + [router]:
        assert wait_exit(p, procs=procs) == 0, procs.logs()
