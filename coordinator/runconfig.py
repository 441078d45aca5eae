"""The run config: one TOML file with the problem choice, optimizer and server settings and
the problem sections.

    problem = "hs071"          # a name from model.registry.PROBLEMS
    seed = 0
    x0_from = ""               # warm start: a run's result.json (its x) or a .npy; "" = default
    [optimizer]                # coordinator.sqp.OptConfig
    [server]                   # ServerConfig below
    [hs071]                    # passed to model.registry.make_problem("hs071", ...)
    [gait]                     # passed to model.registry.make_problem("gait", ...)

Problem sections are checked against their config dataclass (``model.registry.config_class``:
unknown keys and bad types name the file and the key) and stored with every default filled
in, so the frozen copy of a run (``run_config_to_toml``) is explicit.

Resume rule (``check_resume_compatible``): everything that changes the numbers of a run must be
identical. Allowed to differ are only the keys of ``TIMING_ONLY`` (they change when and where
things run, never the bits of x): every [server] key and [hs071] eval_delay_s, and
``EXTENDABLE``: [optimizer] max_iterations, which only says where a run stops (a run it stopped
goes on from there, ``coordinator.sqp.extend``: 400 then 200 more are the bits of 600).
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType
from typing import Any, Mapping

from model.configtools import ConfigError, doc, dumps_toml, from_mapping, load_toml, to_mapping
from model.registry import PROBLEMS, config_class

from .sqp import OptConfig

TIMING_ONLY = ("server.*", "hs071.eval_delay_s")
#: keys a resume may change although they are not timing: where the run stops
EXTENDABLE = ("optimizer.max_iterations",)
#: [server] keys that did nothing and were removed; the frozen config.toml of an older run
#: still holds them, so they are dropped on reading instead of refused as unknown
RETIRED_SERVER_KEYS = frozenset({"status_interval_s"})


@dataclass(frozen=True)
class ServerConfig:
    """Job server settings (TOML section [server])."""

    site: str = field(default="", metadata=doc(
        "site directory (certificates, access control; `gaitopt site init`), \"\" = none "
        "unless --site or $GAITOPT_SITE gives one (default \"\")"))
    listen: tuple[str, ...] = field(default=("tcp/127.0.0.1:7447",), metadata=doc(
        "Zenoh endpoints the coordinator listens on (default [\"tcp/127.0.0.1:7447\"])"))
    connect: tuple[str, ...] = field(default=(), metadata=doc(
        "Zenoh endpoints (routers/peers) the coordinator connects to (default [])"))
    lease_timeout_s: float = field(default=60.0, metadata=doc(
        "a leased job is handed to another worker after this long without a result, s (default 60)"))
    batch_size: int = field(default=8, metadata=doc(
        "most jobs handed out per lease request, count (default 8)"))
    checkpoint_keep: int = field(default=3, metadata=doc(
        "newest checkpoint files kept in <run_dir>/checkpoints, count (default 3)"))
    forget_worker_s: float = field(default=60.0, metadata=doc(
        "a worker without a liveliness token that holds no lease is forgotten after this "
        "long without a message, s (default 60)"))
    verify_fraction: float = field(default=0.05, metadata=doc(
        "fraction of each batch's jobs (seeded by the run seed) answered only when two "
        "workers agree; a contradicted worker is barred, fraction 0..1 (default 0.05)"))
    verify_tolerance: float = field(default=0.0, metadata=doc(
        "relative tolerance of that comparison, 0 = bitwise equal (measured: rollouts are), "
        "1 (default 0)"))
    verify_wait_s: float = field(default=2.0, metadata=doc(
        "a job chosen for verification that no other worker can check is answered with its "
        "one answer (counted as unverified) once the able workers have been the same for this "
        "long: a one-worker run waits once, not per batch, s (default 2)"))
    max_workers: int = field(default=1024, metadata=doc(
        "most workers tracked at once (beyond it unproven ones are evicted), count (default 1024)"))
    peer_rate_per_s: float = field(default=1000.0, metadata=doc(
        "queries per second answered per claimed worker identity (and for all undecodable "
        "queries together) beyond its burst; the rest get a \"rate limited\" error, 0 = no "
        "limit, 1/s (default 1000: an honest worker polls at most ~20/s plus its results)"))
    peer_burst: int = field(default=2000, metadata=doc(
        "queries a peer may send at once before peer_rate_per_s applies, count (default 2000)"))
    mixed_numerics: bool = field(default=False, metadata=doc(
        "lease also to workers whose floating-point environment (model/numerics.py) differs "
        "from the run's; their results differ in the last bits, so the run is no longer "
        "bitwise reproducible, true/false (default false)"))

    def validate(self) -> None:
        if not self.lease_timeout_s > 0:
            raise ConfigError(f"lease_timeout_s must be > 0 s, got {self.lease_timeout_s}")
        if self.batch_size < 1:
            raise ConfigError(f"batch_size must be >= 1, got {self.batch_size}")
        if self.checkpoint_keep < 1:
            raise ConfigError(f"checkpoint_keep must be >= 1, got {self.checkpoint_keep}")
        if not self.forget_worker_s > 0:
            raise ConfigError(f"forget_worker_s must be > 0 s, got {self.forget_worker_s}")
        if not 0.0 <= self.verify_fraction <= 1.0:
            raise ConfigError(f"verify_fraction must be in [0, 1], got {self.verify_fraction}")
        if not self.verify_wait_s >= 0.0:
            raise ConfigError(f"verify_wait_s must be >= 0 s, got {self.verify_wait_s}")
        if not self.verify_tolerance >= 0.0:
            raise ConfigError(f"verify_tolerance must be >= 0, got {self.verify_tolerance}")
        if self.max_workers < 1:
            raise ConfigError(f"max_workers must be >= 1, got {self.max_workers}")
        if not (self.peer_rate_per_s >= 0 and math.isfinite(self.peer_rate_per_s)):
            raise ConfigError(f"peer_rate_per_s must be finite and >= 0, got {self.peer_rate_per_s}")
        if self.peer_burst < 1:
            raise ConfigError(f"peer_burst must be >= 1, got {self.peer_burst}")
        for e in self.listen + self.connect:
            if "/" not in e:
                raise ConfigError(f"endpoint {e!r} must look like proto/address, e.g. tcp/127.0.0.1:7447")


@dataclass(frozen=True)
class RunConfig:
    """One run's settings. ``sections``: problem name -> its TOML table with every default filled
    in, read-only."""

    problem: str = "hs071"
    seed: int = 0
    optimizer: OptConfig = OptConfig()
    server: ServerConfig = ServerConfig()
    x0_from: str = ""
    sections: Mapping[str, Mapping[str, Any]] = field(default_factory=lambda: MappingProxyType({}))


@dataclass(frozen=True)
class _Top:
    problem: str = "hs071"
    seed: int = 0
    optimizer: OptConfig = OptConfig()
    server: ServerConfig = ServerConfig()
    x0_from: str = field(default="", metadata=doc(
        "start point: a run's result.json (its x) or a .npy file of the controls; relative to "
        "the config file's folder (default \"\" = the problem's x0)"))


def _normalise_section(name: str, table: Mapping[str, Any], where: str) -> dict:
    return to_mapping(from_mapping(config_class(name), table, f"{where} [{name}]"))


def run_config_from_mapping(data: Mapping[str, Any], where: str = "config") -> RunConfig:
    """Build a RunConfig from a parsed TOML document; ConfigError names ``where`` and the key."""
    if not isinstance(data, Mapping):
        raise ConfigError(f"{where}: expected a table, got {data!r}")
    top = {k: v for k, v in data.items() if k not in PROBLEMS}
    if isinstance(top.get("server"), Mapping) and RETIRED_SERVER_KEYS & set(top["server"]):
        top["server"] = {k: v for k, v in top["server"].items() if k not in RETIRED_SERVER_KEYS}
    base = from_mapping(_Top, top, where)
    if base.problem not in PROBLEMS:
        raise ConfigError(f"{where}: problem = {base.problem!r} is unknown; known: {', '.join(sorted(PROBLEMS))}")
    sections = {name: MappingProxyType(_normalise_section(name, data[name], where))
                for name in sorted(PROBLEMS) if name in data}
    if base.problem not in sections:
        sections[base.problem] = MappingProxyType(_normalise_section(base.problem, {}, where))
    return RunConfig(problem=base.problem, seed=base.seed, optimizer=base.optimizer,
                     server=base.server, x0_from=base.x0_from,
                     sections=MappingProxyType(dict(sorted(sections.items()))))


def load_run_config(path: str | Path) -> RunConfig:
    """Read and check a run config file. A relative x0_from is made absolute against the
    file's folder (so the frozen copy in a run directory names the same file)."""
    p = Path(path)
    cfg = run_config_from_mapping(load_toml(p), str(p))
    if cfg.x0_from and not Path(cfg.x0_from).is_absolute():
        cfg = dataclasses.replace(cfg, x0_from=str((p.parent / cfg.x0_from).resolve()))
    return cfg


def default_run_config(problem: str = "hs071") -> RunConfig:
    """Every default, for problem ``problem``."""
    return run_config_from_mapping({"problem": problem}, f"--problem {problem}")


def problem_section(cfg: RunConfig) -> Mapping[str, Any]:
    """The table passed to ``model.registry.make_problem(cfg.problem, ...)``."""
    return cfg.sections.get(cfg.problem, MappingProxyType({}))


def _plain(cfg: RunConfig) -> dict:
    out = {"problem": cfg.problem, "seed": cfg.seed, "optimizer": to_mapping(cfg.optimizer),
           "server": to_mapping(cfg.server)}
    if cfg.x0_from:  # written only when set, so configs without a warm start read as before
        out["x0_from"] = cfg.x0_from
    for name, table in cfg.sections.items():
        out[name] = json.loads(json.dumps(dict(table)))  # deep plain copy
    return out


def run_config_to_toml(cfg: RunConfig) -> str:
    """The config as TOML; ``load_run_config`` of it gives back an equal RunConfig."""
    return dumps_toml(_plain(cfg))


def _flat(d: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, Mapping):
            out.update(_flat(v, key + "."))
        else:
            out[key] = v
    return out


def _timing_only(key: str) -> bool:
    return any(key == t or (t.endswith(".*") and key.startswith(t[:-1])) for t in TIMING_ONLY)


def _relevant(cfg: RunConfig) -> dict:
    """What a run uses: top-level keys, [optimizer], [server] and the chosen problem's section
    (the sections of other problems are carried along but never read)."""
    plain = _plain(cfg)
    return {k: v for k, v in plain.items() if k not in PROBLEMS or k == cfg.problem}


def digest(cfg: RunConfig) -> str:
    """sha256 hex of everything that determines a run's numbers (all but TIMING_ONLY keys)."""
    flat = {k: v for k, v in _flat(_relevant(cfg)).items() if not _timing_only(k)}
    return hashlib.sha256(json.dumps(flat, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


def check_resume_compatible(frozen: RunConfig, requested: RunConfig) -> None:
    """ConfigError listing every used key (not TIMING_ONLY, not another problem's section)
    whose value differs."""
    a, b = _flat(_relevant(frozen)), _flat(_relevant(requested))
    diffs = []
    for k in sorted(set(a) | set(b)):
        if _timing_only(k) or k in EXTENDABLE:
            continue
        va, vb = a.get(k, "<absent>"), b.get(k, "<absent>")
        if va != vb:
            diffs.append(f"{k}: run has {va!r}, requested {vb!r}")
    if diffs:
        raise ConfigError("--resume with a conflicting config; differing key(s): " + "; ".join(diffs))


def merge_for_resume(frozen: RunConfig, requested: RunConfig) -> RunConfig:
    """The frozen config with the requested TIMING_ONLY values ([server], hs071.eval_delay_s)
    and a higher max_iterations (EXTENDABLE); call ``check_resume_compatible`` first."""
    sections = dict(frozen.sections)
    if "hs071" in sections and "hs071" in requested.sections and \
            "eval_delay_s" in requested.sections["hs071"]:
        t = dict(sections["hs071"])
        t["eval_delay_s"] = requested.sections["hs071"]["eval_delay_s"]
        sections["hs071"] = MappingProxyType(t)
    # a --config file's limit only raises the run's (a service restarted with its original
    # file, or a file without the key, must not undo an extension); --max-iterations sets it
    optimizer = dataclasses.replace(frozen.optimizer, max_iterations=max(
        frozen.optimizer.max_iterations, requested.optimizer.max_iterations))
    return dataclasses.replace(frozen, server=requested.server, optimizer=optimizer,
                               sections=MappingProxyType(sections))
