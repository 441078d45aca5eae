"""Warm start: a run begins from another run's result (or a saved controls file), so solves
can be chained in stages (tracking -> lower tracking weights -> the paper's problem).

Sources (``x0_from`` in the run config, or ``--x0-from``):
* ``RUN_DIR/result.json`` (or RUN_DIR itself): its ``x``; the result's problem must match;
* an interrupted ``RUN_DIR`` (no result.json yet): the current iterate ``x`` of its newest
  usable checkpoint, so a stage stopped by hand can go on under another config;
* ``FILE.npy``: a float64 vector of the problem's n controls (e.g. results/walking/controls.npy).

The start point is recorded in the new run directory as ``x0.npy`` (the exact bits) and
``x0.json`` (source path, its sha256, the x's sha256, and the source run's cost and violation
when known), written before the first batch. A resumed run without a checkpoint yet restarts
from ``x0.npy``, never from the source again, so editing or re-running the source stage cannot
change a run that has begun.
"""
from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np

from model.configtools import ConfigError
from protocol.files import atomic_write

from .checkpoint import CheckpointError, load_latest


def _sha(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def _source_shooting_nodes(path: Path) -> tuple[int, ...]:
    """[gait] shooting_nodes of the run that wrote ``path`` (its run dir's config.toml;
    () when there is none or it is single shooting): how its x is laid out (model.multishoot)."""
    import tomllib
    cfg = (path if path.is_dir() else path.parent) / "config.toml"
    if not cfg.is_file():
        return ()
    try:
        nodes = tomllib.loads(cfg.read_text()).get("gait", {}).get("shooting_nodes", [])
    except (tomllib.TOMLDecodeError, UnicodeDecodeError, AttributeError) as exc:
        raise ConfigError(f"x0_from: {cfg} (the source run's config) is unreadable: {exc}") from None
    if not isinstance(nodes, list) or not all(isinstance(k, int) and not isinstance(k, bool) for k in nodes):
        raise ConfigError(f"x0_from: {cfg}: [gait] shooting_nodes must be a list of integers, got {nodes!r}")
    return tuple(nodes)


def _lifted(x: np.ndarray, source: Path, spec, lift) -> tuple[np.ndarray, dict]:
    """x lifted into the problem's variables (``lift``: the problem's, None = as it is) when
    its size or the source run's shooting layout differ; and what x0.json records of it."""
    if lift is None or x.ndim != 1 or not np.all(np.isfinite(x)):
        return x, {}
    nodes = _source_shooting_nodes(source)
    if x.size == spec.n and not nodes:
        return x, {}
    return (np.asarray(lift(x, nodes), dtype=np.float64),
            {"lifted_from_n": int(x.size), "lifted_from_shooting_nodes": list(nodes)})


def _from_checkpoint(run_dir: Path, spec, lift=None) -> tuple[np.ndarray, dict]:
    try:
        ck = load_latest(run_dir)
    except CheckpointError as exc:
        raise ConfigError(f"x0_from: {run_dir} has no result.json and {exc}") from None
    st = ck.state
    x, lifted = np.array(st.x, dtype=np.float64), {}
    if st.problem == spec.name:
        x, lifted = _lifted(x, run_dir, spec, lift)
    if st.problem != spec.name or x.shape != (spec.n,):
        raise ConfigError(f"x0_from: {ck.path} is a checkpoint of problem {st.problem!r} with "
                          f"n = {st.n}; this run solves {spec.name!r} with n = {spec.n}")
    if not np.all(np.isfinite(x)):
        raise ConfigError(f"x0_from: {ck.path} holds a non-finite x")
    info = {"source": str(ck.path), "source_sha256": _sha(ck.path.read_bytes()),
            "cost": st.f, "iterations": st.iteration, "status": f"interrupted ({st.status})",
            "x0_sha256": _sha(np.ascontiguousarray(x, dtype="<f8").tobytes()), **lifted}
    return x, info


def load_x0(source: str | Path, spec, lift=None) -> tuple[np.ndarray, dict]:
    """(x0 (n,), description) from ``source``; ConfigError naming the file when unusable.
    lift: the problem's ``lift`` (x of another stage -> this problem's variables, e.g. the
    controls of a multiple-shooting stage, model.multishoot), applied before the size check."""
    p = Path(source)
    if p.is_dir() and not (p / "result.json").exists() and (p / "checkpoints").is_dir():
        return _from_checkpoint(p, spec, lift)
    if p.is_dir():
        p = p / "result.json"
    if not p.is_file():
        raise ConfigError(f"x0_from: {p} not found")
    raw = p.read_bytes()
    info: dict = {"source": str(p), "source_sha256": _sha(raw)}
    if p.suffix == ".npy":
        try:
            x = np.load(p, allow_pickle=False)
        except (ValueError, OSError) as exc:
            raise ConfigError(f"x0_from: {p} is not a readable .npy: {exc}") from None
    else:
        try:
            doc = json.loads(raw)
        except json.JSONDecodeError as exc:
            raise ConfigError(f"x0_from: {p} is not JSON: {exc}") from None
        if not isinstance(doc, dict) or "x" not in doc:
            raise ConfigError(f"x0_from: {p} has no 'x' (expected a run's result.json)")
        if doc.get("problem") not in (None, spec.name):
            raise ConfigError(f"x0_from: {p} is a result of problem {doc.get('problem')!r}, "
                              f"this run solves {spec.name!r}")
        x = np.asarray(doc["x"], dtype=np.float64)
        info.update({k: doc.get(k) for k in ("cost", "max_violation", "iterations", "status",
                                               "x_sha256")})
    x, lifted = _lifted(np.asarray(x, dtype=np.float64), p, spec, lift)
    info.update(lifted)
    if x.shape != (spec.n,) or not np.all(np.isfinite(x)):
        raise ConfigError(f"x0_from: {p} holds {x.size} values (finite: "
                          f"{bool(np.all(np.isfinite(x)))}); problem {spec.name} needs {spec.n}")
    info["x0_sha256"] = _sha(np.ascontiguousarray(x, dtype="<f8").tobytes())
    return x, info


def record_x0(run_dir: Path, x: np.ndarray, info: dict) -> None:
    """Write RUN_DIR/x0.npy and x0.json (atomically)."""
    import io
    buf = io.BytesIO()
    np.save(buf, np.ascontiguousarray(x, dtype="<f8"), allow_pickle=False)
    atomic_write(run_dir / "x0.npy", buf.getvalue())
    atomic_write(run_dir / "x0.json", (json.dumps(info, indent=1, sort_keys=True) + "\n").encode())


def recorded_x0(run_dir: Path, spec) -> np.ndarray | None:
    """The x0 recorded in run_dir (None when the run has no warm start)."""
    p = run_dir / "x0.npy"
    if not p.is_file():
        return None
    return load_x0(p, spec)[0]
