"""Record a finished run's result as ``RUN_DIR/best.mcap``: the trajectory of the final x.

The coordinator never simulates (it only knows problem metadata); this runs in the process
that asked for it: `gaitopt solve` after its run, or `gaitopt record RUN_DIR` by hand.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from model.configtools import ConfigError, load_toml
from model.gait2354 import MODEL_VERSION
from model.registry import make_problem
from model.symmetry import constraint_names
from protocol.files import replace_durably, temp_path

from .record import write_trajectory_mcap


def record_run(run_dir: str | Path, git_commit: str = "unknown") -> Path | None:
    """Simulate result.json's x with the run's frozen config and write best.mcap atomically.

    Returns the path, or None for problems without a trajectory (hs071). Raises ConfigError
    naming the file when result.json or config.toml is missing or malformed.
    """
    run_dir = Path(run_dir)
    res_path, cfg_path = run_dir / "result.json", run_dir / "config.toml"
    try:
        result = json.loads(res_path.read_text())
    except FileNotFoundError:
        raise ConfigError(f"{res_path}: no result (has the run finished?)") from None
    except json.JSONDecodeError as exc:
        raise ConfigError(f"{res_path}: not valid JSON: {exc}") from None
    cfg = load_toml(cfg_path)
    if result.get("problem") != "gait":
        return None
    x = np.asarray(result.get("x", []), dtype=np.float64)
    problem = make_problem("gait", cfg.get("gait", {}), str(cfg_path))
    try:
        if x.shape != (problem.spec.n,):
            raise ConfigError(f"{res_path}: x has {x.size} values, the gait problem has {problem.spec.n}")
        ev, traj = problem.simulate(x)
    finally:
        problem.close()
    c = problem.constraints_of(ev)
    meta = {
        "config": cfg_path.read_text(), "model_version": MODEL_VERSION, "git_commit": git_commit,
        "cost": repr(ev.cost), "constraint_violation": repr(float(np.max(np.abs(c), initial=0.0))),
        **{k: repr(float(ev.info[k])) for k in ("paper_cost", "tracking_cost", "tracking_rms_deg")
           if k in ev.info},
        "iterations": str(result.get("iterations", "")), "x_sha256": str(result.get("x_sha256", "")),
        "source": "result.json of the run",
        # the exact terminal residuals (rad, rad/s, 1), so export/report can say whether the
        # half cycle is periodic without re-simulating (model/terminal.py)
        "terminal_eq": json.dumps([float(v) for v in problem.terminal_eq(c)]),
        "terminal_names": json.dumps(constraint_names()),
    }
    out = run_dir / "best.mcap"
    tmp = temp_path(out)
    write_trajectory_mcap(str(tmp), traj, meta)
    replace_durably(tmp, out)
    return out


def git_commit() -> str:
    """HEAD of the checkout gaitopt runs from, or 'unknown' (not a git checkout)."""
    import subprocess
    try:
        here = Path(__file__).resolve().parents[2]
        return subprocess.run(["git", "-C", str(here), "rev-parse", "HEAD"], capture_output=True, text=True,
                              timeout=5).stdout.strip() or "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"
