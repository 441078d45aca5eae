"""`gaitopt bench dispatch` through the console script: the transport floor is measured in the
same run, the run default batch size is used unless told, and the ratios are what they say."""
import json
import subprocess

from helpers_proc import GAITOPT


def _bench(*args, timeout=300):
    out = subprocess.run([GAITOPT, "bench", "dispatch", "--json", "--jobs", "300", "--rounds", "1", *args],
                         capture_output=True, text=True, timeout=timeout)
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout)


def test_dispatch_reports_zenoh_floor_and_default_batch_size():
    from coordinator.runconfig import ServerConfig
    d = _bench()
    assert d["batch_size"] == ServerConfig().batch_size == 8
    assert d["zenoh_floor_rps"] > 0 and len(d["zenoh_floor_rps_all"]) == 2
    assert abs(d["floor_ratio"] - d["jobs_per_s"] / d["zenoh_floor_rps"]) < 2e-3 * max(d["floor_ratio"], 1e-3) + 1e-3
    assert d["coordinator_cpu_us_per_job"] > 0
    d1 = _bench("--batch-size", "1")
    assert d1["batch_size"] == 1 and d1["jobs"] == 300
