"""`gaitopt ledger` on real runs: two hs071 solves (2 local workers each, real Zenoh on
loopback), one of them then made to look interrupted, and a run that never started."""
from __future__ import annotations

import json
import subprocess

from tests.helpers_proc import GAITOPT, REPO, write_hs071_config


def _gaitopt(*args, timeout=180):
    return subprocess.run([str(GAITOPT), *args], cwd=str(REPO), capture_output=True, text=True,
                          timeout=timeout)


def test_ledger_of_a_directory_of_runs(tmp_path):
    cfg = write_hs071_config(tmp_path / "run.toml")
    base = tmp_path / "chain"
    for name in ("b_first", "a_second"):  # started in this order: listed in it, not by name
        p = _gaitopt("solve", "--config", str(cfg), "--workers", "2", "--run-dir", str(base / name),
                     "--quiet")
        assert p.returncode == 0, p.stderr[-2000:]
    result = json.loads((base / "b_first" / "result.json").read_text())
    (base / "a_second" / "result.json").unlink()  # as if killed before it ended
    (base / "c_next").mkdir()
    (base / "c_next" / "config.toml").write_text((base / "b_first" / "config.toml").read_text())

    p = _gaitopt("ledger", str(base), "--json")
    assert p.returncode == 0, p.stderr
    doc = json.loads(p.stdout)
    runs = {r["name"]: r for r in doc["runs"]}
    assert [r["name"] for r in doc["runs"]] == ["b_first", "a_second", "c_next"]
    first = runs["b_first"]
    assert first["state"] == "converged"
    assert (first["iterations"], first["rollouts"]) == (result["iterations"], result["evaluations"])
    assert first["cost"] == result["cost"]
    assert first["workers_max"] == 2 and first["cpu_h"] > 0 and first["active_wall_h"] > 0
    assert runs["a_second"]["state"] == "unfinished"
    assert runs["a_second"]["rollouts"] == result["evaluations"]  # the same config and seed
    assert runs["c_next"]["state"] == "not started" and runs["c_next"]["rollouts"] == 0
    assert doc["total"]["rollouts"] == 2 * result["evaluations"]
    assert doc["total"]["unfinished"] == ["a_second", "c_next"]

    table = _gaitopt("ledger", str(base / "b_first"))
    assert table.returncode == 0 and "b_first" in table.stdout and "converged" in table.stdout

    bad = _gaitopt("ledger", str(tmp_path / "nowhere"))
    assert bad.returncode == 2 and "nowhere: no such directory" in bad.stderr
