"""The terminal-constraint check of a recorded half cycle, and its file.

Where the residuals come from, best first:
1. the recording's metadata ``terminal_eq`` (JSON list, written by model/io/record_run.py from the
   problem's own evaluation at the recorded x): exact;
2. otherwise computed from the samples: the rollout recorder keeps start-of-step samples, so
   the state at t0 + T is the last sample advanced by its rate over the missing step (angles;
   rates and activations are taken from the last sample), which is an estimate and says so.
(Moved from model/terminal.py, which keeps the tolerances and ``check``.)
"""
from __future__ import annotations

import json
import os

import numpy as np

from model.gait2354 import MUSCLE_MIRROR
from model.symmetry import CONSTRAINED_COORDS, constraint_names, mirror_coordinates
from model.terminal import TerminalCheck, check

from .opensim_export import end_gap


def from_trajectory(traj) -> TerminalCheck:
    """The check of a recorded half cycle (see the module doc for where the numbers come from)."""
    names = constraint_names()
    md = traj.metadata
    if "terminal_eq" in md:
        eq = np.asarray(json.loads(md["terminal_eq"]), dtype=np.float64)
        stored = json.loads(md.get("terminal_names", "null")) or names
        return check(stored, eq, "residuals recorded with the trajectory")
    _, gap, includes_end = end_gap(traj)
    c = np.array(CONSTRAINED_COORDS)
    q_end = traj.q[-1] + (0.0 if includes_end else gap) * traj.qd[-1]
    eq = np.concatenate([q_end[c] - mirror_coordinates(traj.q[0])[c],
                         traj.qd[-1][c] - mirror_coordinates(traj.qd[0])[c],
                         traj.activation[-1] - traj.activation[0][MUSCLE_MIRROR]])
    src = "the end state taken from the recording" if includes_end else \
        f"estimated from the recording's last sample ({gap * 1e3:.3g} ms before the end)"
    return check(names, eq, src)


def write_check(chk: TerminalCheck, outdir: str) -> str:
    """terminal_constraints.json in outdir (every residual in the tolerances' units)."""
    path = os.path.join(outdir, "terminal_constraints.json")
    with open(path, "w") as f:
        json.dump(chk.to_json(), f, indent=1)
        f.write("\n")
    return path
