"""`gaitopt record RUN_DIR`: a finished run's x becomes best.mcap, readable by export/report."""
import json
import subprocess
import sys

import numpy as np

from model.io.record import read_trajectory_mcap
from model.problem import GaitConfig, GaitProblem

CONFIG = 'problem = "gait"\n[gait]\nduration_s = 0.12\nnodes = 4\n'


def test_record_run_writes_best_mcap(tmp_path):
    prob = GaitProblem(GaitConfig(duration_s=0.12, nodes=4))
    try:
        x = prob.spec.x0.copy()
        x[5] = 0.3
        ev = prob.evaluate(x)
    finally:
        prob.close()
    (tmp_path / "config.toml").write_text(CONFIG)
    (tmp_path / "result.json").write_text(json.dumps({"problem": "gait", "x": list(x), "iterations": 1}))
    out = subprocess.run([sys.executable, "-m", "deploy.cli", "record", str(tmp_path)],
                         capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    traj = read_trajectory_mcap(str(tmp_path / "best.mcap"))
    assert len(traj) == 120
    assert float(traj.metadata["cost"]) == ev.cost  # the recording is of exactly this x
    assert traj.metadata["half_cycle_s"] == "0.12"
    # the exact terminal residuals travel with the recording, for export/report's check
    assert json.loads(traj.metadata["terminal_eq"]) == [float(v) for v in ev.eq]
    from model.io.terminal_check import from_trajectory
    chk = from_trajectory(traj)
    assert chk.source == "residuals recorded with the trajectory" and not chk.met
    np.testing.assert_allclose(traj.excitation[0], prob.layout.split(x)[0][0])


def test_record_run_reports_a_missing_result(tmp_path):
    (tmp_path / "config.toml").write_text(CONFIG)
    out = subprocess.run([sys.executable, "-m", "deploy.cli", "record", str(tmp_path)],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 2
    assert "result.json" in out.stderr and "no result" in out.stderr
