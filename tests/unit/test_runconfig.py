"""Run config: TOML round trip, errors naming key and file, resume conflicts, digest."""
from __future__ import annotations

import dataclasses

import pytest

from coordinator import runconfig as rc
from coordinator.sqp import OptConfig
from model.configtools import ConfigError


def write(tmp_path, text, name="run.toml"):
    p = tmp_path / name
    p.write_text(text)
    return p


FULL = """
problem = "hs071"
seed = 4

[optimizer]
max_iterations = 7
fd_step = 1e-5
central = true
line_search_alphas = [1.0, 0.3, 0.1]

[server]
listen = ["tcp/127.0.0.1:7999"]
connect = ["tcp/10.0.0.1:7447"]
lease_timeout_s = 12.5
batch_size = 2

[hs071]
eval_delay_s = 0.25
"""


def test_load_and_round_trip(tmp_path):
    cfg = rc.load_run_config(write(tmp_path, FULL))
    assert cfg.problem == "hs071" and cfg.seed == 4
    assert cfg.optimizer == OptConfig(max_iterations=7, fd_step=1e-5, central=True,
                                      line_search_alphas=(1.0, 0.3, 0.1))
    assert cfg.server.listen == ("tcp/127.0.0.1:7999",) and cfg.server.batch_size == 2
    assert cfg.server.checkpoint_keep == 3  # default
    assert dict(rc.problem_section(cfg)) == {"eval_delay_s": 0.25}
    text = rc.run_config_to_toml(cfg)
    back = rc.load_run_config(write(tmp_path, text, "frozen.toml"))
    assert back == cfg and rc.run_config_to_toml(back) == text
    assert rc.digest(back) == rc.digest(cfg)
    d = rc.default_run_config("hs071")
    assert d.optimizer == OptConfig() and d.server == rc.ServerConfig()
    assert rc.load_run_config(write(tmp_path, rc.run_config_to_toml(d), "d.toml")) == d


def test_unknown_key_names_the_key_and_file(tmp_path):
    p = write(tmp_path, FULL.replace("batch_size = 2", "batch_size = 2\nbatchsize = 3"))
    with pytest.raises(ConfigError) as exc:
        rc.load_run_config(p)
    assert "batchsize" in str(exc.value) and str(p) in str(exc.value) and "server" in str(exc.value)
    p = write(tmp_path, FULL.replace("eval_delay_s = 0.25", "eval_delay = 0.25"), "b.toml")
    with pytest.raises(ConfigError, match=r"b\.toml \[hs071\].*eval_delay"):
        rc.load_run_config(p)
    p = write(tmp_path, 'problem = "hs071"\n[optimiser]\nfd_step = 1e-3\n', "c.toml")
    with pytest.raises(ConfigError, match=r"c\.toml.*optimiser"):
        rc.load_run_config(p)
    p = write(tmp_path, 'problem = "hs72"\n', "d.toml")
    with pytest.raises(ConfigError, match=r"d\.toml.*hs72.*unknown"):
        rc.load_run_config(p)
    p = write(tmp_path, FULL.replace("fd_step = 1e-5", "fd_step = -1.0"), "e.toml")
    with pytest.raises(ConfigError, match=r"e\.toml.*fd_step"):
        rc.load_run_config(p)
    with pytest.raises(ConfigError, match="not found"):
        rc.load_run_config(tmp_path / "missing.toml")


def test_resume_conflicts_list_every_differing_key(tmp_path):
    frozen = rc.load_run_config(write(tmp_path, FULL))
    timing = rc.load_run_config(write(tmp_path, FULL.replace("eval_delay_s = 0.25", "eval_delay_s = 0.0")
                                      .replace("batch_size = 2", "batch_size = 16"), "t.toml"))
    rc.check_resume_compatible(frozen, timing)  # timing-only differences are fine
    assert rc.digest(timing) == rc.digest(frozen)
    merged = rc.merge_for_resume(frozen, timing)
    assert merged.server.batch_size == 16 and rc.problem_section(merged)["eval_delay_s"] == 0.0
    assert merged.optimizer == frozen.optimizer
    # max_iterations only says where the run stops (EXTENDABLE): a resume may change it
    longer = rc.load_run_config(write(tmp_path, FULL.replace("max_iterations = 7", "max_iterations = 70"), "l.toml"))
    rc.check_resume_compatible(frozen, longer)
    merged = rc.merge_for_resume(frozen, longer)
    assert merged.optimizer == dataclasses.replace(frozen.optimizer, max_iterations=70)
    # ... but a file's lower limit (a service restarted with its original file after an
    # extension, or a file without the key) never undoes one; --max-iterations sets it exactly
    assert rc.merge_for_resume(merged, frozen).optimizer.max_iterations == 70
    other = rc.load_run_config(write(tmp_path, FULL.replace("seed = 4", "seed = 5")
                                     .replace("max_iterations = 7", "max_iterations = 8")
                                     .replace("fd_step = 1e-5", "fd_step = 2e-5"), "o.toml"))
    with pytest.raises(ConfigError) as exc:
        rc.check_resume_compatible(frozen, other)
    msg = str(exc.value)
    assert "seed: run has 4, requested 5" in msg and "optimizer.fd_step: run has 1e-05, requested 2e-05" in msg
    assert "batch_size" not in msg and "max_iterations" not in msg
    assert rc.digest(other) != rc.digest(frozen)
    # another problem's section is never used: it may differ
    with_gait = rc.load_run_config(write(tmp_path, FULL + "\n[gait]\nnodes = 15\n", "g.toml"))
    rc.check_resume_compatible(frozen, with_gait)
    assert rc.digest(with_gait) == rc.digest(frozen)
    with pytest.raises(ConfigError, match="problem: run has 'hs071', requested 'gait'"):
        rc.check_resume_compatible(frozen, rc.RunConfig(problem="gait", sections={"gait": {}}))


def test_a_frozen_config_with_a_retired_server_key_still_loads(tmp_path):
    """[server] status_interval_s never did anything and is gone; runs frozen before keep
    resuming (their config.toml holds it), and the key is not written again."""
    p = tmp_path / "config.toml"
    p.write_text('problem = "hs071"\n[server]\nstatus_interval_s = 2.0\nbatch_size = 3\n')
    cfg = rc.load_run_config(p)
    assert cfg.server.batch_size == 3
    assert "status_interval_s" not in rc.run_config_to_toml(cfg)
