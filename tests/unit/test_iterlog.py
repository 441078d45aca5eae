"""MCAP iteration log: schema/encoding, complete file round trip, survival of SIGKILL, reopen."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest
from mcap.reader import make_reader

from coordinator.iterlog import ITERATION_TOPIC, IterationLog, read_iterations

ROOT = Path(__file__).resolve().parents[2]


def rec(i):
    return {"iteration": i, "phase": "gradient", "cost": 17.0 + 1.0 / (i + 1), "max_violation": 1e-3 / (i + 1),
            "step_norm": 0.1, "alpha": 0.5, "wall_s": 1.25, "evaluations": 10 * i, "workers": 2}


def test_finished_log_is_standard_mcap(tmp_path):
    path = tmp_path / "iterations.mcap"
    with IterationLog(path, metadata={"run_id": "r1"}) as log:
        for i in range(3):
            log.write(rec(i), log_time_ns=1_700_000_000_000_000_000 + i)
        log.write({"iteration": 3, "cost": float("nan")})
        log.write_checkpoint(3, "checkpoints/ckpt-000003-000007.bin", "ab" * 32)
    with open(path, "rb") as fh:  # the seeking reader needs the summary: the file is complete
        reader = make_reader(fh)
        summary = reader.get_summary()
        chans = {c.topic: c for c in summary.channels.values()}
        assert chans[ITERATION_TOPIC].message_encoding == "json"
        assert summary.schemas[chans[ITERATION_TOPIC].schema_id].encoding == "jsonschema"
        assert summary.schemas[chans[ITERATION_TOPIC].schema_id].name == "gaitopt.Iteration"
        msgs = list(reader.iter_messages(topics=[ITERATION_TOPIC]))
        assert [m.log_time for _, _, m in msgs[:3]] == [1_700_000_000_000_000_000 + i for i in range(3)]
        first = json.loads(msgs[0][2].data)
        assert first["timestamp"] == {"sec": 1_700_000_000, "nsec": 0}
        assert summary.statistics.message_count == 5
    recs = read_iterations(path)
    assert not recs.truncated
    assert [r["iteration"] for r in recs] == [0, 1, 2, 3]
    assert recs[1]["cost"] == rec(1)["cost"] and recs[3]["cost"] is None
    cks = read_iterations(path, topic="/optimizer/checkpoint")
    assert cks[0]["path"].endswith("000007.bin")


WRITER = """
import sys, time
sys.path.insert(0, {root!r})
from coordinator.iterlog import IterationLog
log = IterationLog({path!r})
for i in range(5):
    log.write({{"iteration": i, "cost": float(i)}})
print("written", flush=True)
time.sleep(60)
"""


def test_messages_survive_sigkill_of_the_writer(tmp_path):
    path = tmp_path / "iterations.mcap"
    proc = subprocess.Popen([sys.executable, "-c", WRITER.format(root=str(ROOT), path=str(path))],
                            stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "written"
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == -signal.SIGKILL
    recs = read_iterations(path)
    assert recs.truncated and "unfinished" in recs.detail
    assert [r["iteration"] for r in recs] == [0, 1, 2, 3, 4]
    # a resumed run reopens the log: recovered messages are kept, later iterations dropped
    with IterationLog(path, keep_through_iteration=2) as log:
        assert "unfinished" in log.recovered_detail
        log.write({"iteration": 3, "cost": 30.0})
    recs = read_iterations(path)
    assert not recs.truncated
    assert [(r["iteration"], r["cost"]) for r in recs] == [(0, 0.0), (1, 1.0), (2, 2.0), (3, 30.0)]


def test_torn_tail_and_misuse(tmp_path):
    path = tmp_path / "iterations.mcap"
    log = IterationLog(path)
    sizes = []
    for i in range(3):
        log.write(rec(i))
        sizes.append(path.stat().st_size)
    with pytest.raises(ValueError, match="needs an 'iteration'"):
        log.write({"cost": 1.0})
    log.close()
    data = path.read_bytes()
    path.write_bytes(data[:(sizes[1] + sizes[2]) // 2])  # the third message's chunk is cut
    recs = read_iterations(path)
    assert recs.truncated and [r["iteration"] for r in recs] == [0, 1]
    (tmp_path / "bad.mcap").write_bytes(b"not an mcap file")
    with pytest.raises(ValueError, match="not an MCAP file"):
        read_iterations(tmp_path / "bad.mcap")
