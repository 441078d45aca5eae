"""The gait problem through the real job server: a coordinator and 2 worker processes over
Zenoh on 127.0.0.1 compute the same iterate, bit for bit, as a serial in-process loop that
evaluates every point by full re-simulation (the workers use the snapshot-restart trick).

A shortened half cycle (0.12 s, 4 nodes: 216 controls, 90 constraints) keeps it to seconds;
the code path is the one the full problem takes.
"""
from __future__ import annotations

import hashlib
import signal

import numpy as np
import pytest

from coordinator import sqp as opt
from coordinator.runconfig import load_run_config
from helpers_proc import Procs, free_port, read_result, wait_exit
from model.problem import GaitConfig, GaitProblem

pytestmark = pytest.mark.slow

CONFIG = """problem = "gait"
[optimizer]
max_iterations = 1
max_step = 0.05
[server]
batch_size = 8
lease_timeout_s = 300.0
[gait]
duration_s = 0.12
nodes = 4
"""


def _serial(config_path) -> tuple[str, int]:
    cfg = load_run_config(config_path)
    prob = GaitProblem(GaitConfig(duration_s=0.12, nodes=4))
    try:
        state = opt.init(prob.spec, cfg.optimizer)
        evaluations = 0
        while (batch := opt.ask(state)) is not None:
            results = [opt.EvalResult.from_evaluation(prob.evaluate(r.point(batch.base_x)))
                       for r in batch.requests]
            evaluations += len(results)
            state = opt.tell(state, results)
        x = opt.result(state).x
    finally:
        prob.close()
    return hashlib.sha256(np.ascontiguousarray(x, dtype="<f8").tobytes()).hexdigest(), evaluations


def test_pool_gradient_step_equals_serial(tmp_path):
    path = tmp_path / "gait.toml"
    path.write_text(CONFIG)
    procs = Procs(tmp_path / "logs")
    port = free_port()
    run_dir = tmp_path / "run"
    try:
        coord = procs.start("coord", "coordinator", "--config", str(path), "--run-dir", str(run_dir),
                            "--listen", f"tcp/127.0.0.1:{port}")
        workers = [procs.start(f"w{i}", "worker", "--connect", f"tcp/127.0.0.1:{port}", "--id", f"w{i}")
                   for i in range(2)]
        assert wait_exit(coord, timeout=600, procs=procs) == 0, procs.logs()
        for w in workers:
            w.send_signal(signal.SIGTERM)
        for w in workers:
            assert wait_exit(w, procs=procs) == 0, procs.logs()
    finally:
        procs.kill_all()
    res = read_result(run_dir)
    assert res["problem"] == "gait" and res["iterations"] >= 1
    sha, n_serial = _serial(path)
    assert res["evaluations"] == n_serial
    assert res["x_sha256"] == sha


def test_solve_writes_best_trajectory(tmp_path):
    """`gaitopt solve` on the gait problem ends with RUN_DIR/best.mcap of the result's x."""
    from helpers_proc import GAITOPT  # noqa: F401  (the same console script the services use)
    from model.io.record import read_trajectory_mcap

    path = tmp_path / "gait.toml"
    path.write_text(CONFIG)
    run_dir = tmp_path / "run"
    procs = Procs(tmp_path / "logs")
    try:
        p = procs.start("solve", "solve", "--config", str(path), "--workers", "2", "--run-dir", str(run_dir))
        assert wait_exit(p, timeout=600, procs=procs) == 0, procs.logs()
    finally:
        procs.kill_all()
    res = read_result(run_dir)
    traj = read_trajectory_mcap(str(run_dir / "best.mcap"))
    assert traj.metadata["x_sha256"] == res["x_sha256"]
    assert len(traj) == 120 and "trajectory:" in procs.logs()
