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

from helpers_proc import GAITOPT, StatusClient, free_port, read_result, wait_exit, wait_for
from hs071_runs import REQUIRED, hs071_config, run_hs071, start_coordinator, start_worker, status_until

pytestmark = pytest.mark.slow

F_STAR = 17.0140173  # Hock & Schittkowski (1981), problem 71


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
    one = run_hs071(tmp_path, procs, 1, "one", ("--problem", "hs071"))  # default: 8 jobs per lease
    three = run_hs071(tmp_path, procs, 3, "three", hs071_config(tmp_path), pool=True)  # --processes 3
    assert one["x_sha256"] == reference["x_sha256"]
    assert three["x_sha256"] == reference["x_sha256"]
    assert one["evaluations"] == three["evaluations"] == reference["evaluations"]

def test_status_over_zenoh_while_waiting_then_running(tmp_path, procs):
    port = free_port()
    run_dir = tmp_path / "run"
    coord = start_coordinator(procs, "coord", run_dir, port, "--problem", "hs071", "--eval-delay", "0.05")
    client = StatusClient(f"tcp/127.0.0.1:{port}")
    try:
        doc = status_until(client, lambda d: d["state"] == "waiting", "state waiting", procs)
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
        start_worker(procs, "wA", port)
        doc = status_until(client, lambda d: d["state"] == "running" and d["workers"]
                            and d["workers"][0]["jobs_done"] > 0, "running with wA", procs)
        w = doc["workers"][0]
        assert w["id"] == "wA" and w["host"] and w["last_seen"] > 0
        assert doc["evals_per_s"] >= 0 and doc["iteration"] >= 0
        doc = status_until(client, lambda d: d["checkpoint"]["path"], "a checkpoint", procs)
        assert os.path.exists(doc["checkpoint"]["path"])
    finally:
        client.close()
    assert wait_exit(coord, procs=procs) == 0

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
    p = procs.start("solve", "solve", "--config", hs071_config(tmp_path)[1], "--workers", "2",
                    "--run-dir", str(run_dir), "--listen", f"tcp/127.0.0.1:{port}",
                    "--eval-delay", "0.05")
    client = StatusClient(f"tcp/127.0.0.1:{port}")
    try:  # the embedded coordinator answers status like a stand-alone one
        status_until(client, lambda d: d["state"] == "running" and d["live_workers"] == 2,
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

def test_through_a_router(tmp_path, procs, reference):
    """Multi-site shape: coordinator and workers each connect to a router (here the Python
    `gaitopt router`; zenohd works the same); the result is the same bits. The router's
    SIGTERM exits 0."""
    rport, cport = free_port(), free_port()
    router = procs.start("router", "router", "--listen", f"tcp/127.0.0.1:{rport}")
    coord = start_coordinator(procs, "coord", tmp_path / "run", cport, *hs071_config(tmp_path),
                         "--connect", f"tcp/127.0.0.1:{rport}")
    workers = [start_worker(procs, f"w{i}", rport) for i in range(2)]
    assert wait_exit(coord, procs=procs) == 0, procs.logs()
    assert read_result(tmp_path / "run")["x_sha256"] == reference["x_sha256"]
    for p in workers + [router]:
        p.send_signal(signal.SIGTERM)
    for p in workers + [router]:
        assert wait_exit(p, procs=procs) == 0, procs.logs()
