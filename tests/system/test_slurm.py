"""deploy/slurm/gaitopt.sbatch on a real (single-node) Slurm cluster: deploy/slurm/demo.sh
submits a short hs071 run, scancels it mid-run, submits it again (resumes), requeues it mid-run
(resumes again) and checks its x_sha256 against an uninterrupted run.

The cluster: one already running that deploy/slurm/setup-single-node.sh configured, or (as
root) this test sets one up with that script (installing Debian's slurm-wlm daemons and munge
when missing) and stops the daemons it started afterwards. It never touches a Slurm
configuration it did not write.
"""
from __future__ import annotations

import os
import shutil
import subprocess
from pathlib import Path

import pytest

from helpers_proc import REPO

pytestmark = pytest.mark.slow
MARKER = "# written by gaitopt deploy/slurm/setup-single-node.sh"
SETUP = REPO / "deploy" / "slurm" / "setup-single-node.sh"


def _cluster_up() -> bool:
    if shutil.which("sinfo") is None:
        return False
    out = subprocess.run(["sinfo", "-h", "-N", "-o", "%t"], capture_output=True, text=True, timeout=30)
    return out.returncode == 0 and any(s.strip() in ("idle", "mix", "alloc") for s in out.stdout.split())


@pytest.fixture(scope="module")
def cluster():
    conf = Path("/etc/slurm/slurm.conf")
    if conf.exists() and MARKER not in conf.read_text(errors="replace"):
        pytest.skip(f"{conf} belongs to a Slurm cluster this project did not set up; "
                    "the demo runs on the single-node one of deploy/slurm/setup-single-node.sh")
    if _cluster_up():
        yield
        return
    if os.geteuid() != 0:
        pytest.skip("no single-node Slurm cluster running, and setting one up "
                    "(deploy/slurm/setup-single-node.sh) needs root")
    out = subprocess.run([str(SETUP)], capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stdout + out.stderr
    try:
        yield
    finally:
        subprocess.run([str(SETUP), "--stop"], capture_output=True, text=True, timeout=60)


def test_sbatch_scancel_resubmit_requeue_same_x(cluster, tmp_path):
    out = subprocess.run([str(REPO / "deploy" / "slurm" / "demo.sh"), str(tmp_path / "demo")],
                         capture_output=True, text=True, timeout=600)
    said = out.stdout + out.stderr
    assert out.returncode == 0, said
    assert "same x_sha256 as the uninterrupted run" in said, said
    assert "scancel" in said and "scontrol requeue" in said, said
    print("\n" + "\n".join(line for line in out.stdout.splitlines() if line.startswith("[demo")))
