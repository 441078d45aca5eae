"""Checkpoints of the optimizer state and the journal of accepted results (no pickle).

Checkpoint file ``<run_dir>/checkpoints/ckpt-<iteration:06d>-<batch_seq:06d>.bin``:

    offset 0   8 bytes   magic b"GAITCKPT"
    offset 8   8 bytes   header length H, unsigned little-endian
    offset 16  H bytes   header: UTF-8 JSON {format, version, fields: {name: scalar or
                         {"array": i}}, arrays: [{name, dtype, shape, offset, nbytes}],
                         payload_bytes, payload_sha256, extra}
    16 + H     P bytes   payload: the arrays' raw little-endian bytes, 8-byte aligned
    end - 32   32 bytes  sha256 of everything before it

Floats in the header are written with ``float.hex`` and the config with Python's shortest
round-trip repr, so decoding gives back the state bit for bit. Writes are atomic and durable
(``protocol.files.atomic_write``: temp file in the same directory, fsync, os.replace, fsync of
the directory); the last ``keep`` checkpoints are kept.

Journal ``<run_dir>/journal.jsonl``: one JSON line per accepted result of the current batch,
flushed and fsynced per record, each with a sha256 of its own content so a torn last line is
recognised and ignored. Floats travel as hex (cost) or base64 of little-endian bytes (arrays).
The first line names the batch (``Batch.key()``); results of another batch never apply.
"""
from __future__ import annotations

import base64
import dataclasses
import enum
import hashlib
import json
import os
import re
import struct
import threading
import typing
from pathlib import Path
from typing import Any, Mapping, NamedTuple

import numpy as np

from model.configtools import ConfigError, from_mapping, to_mapping
from protocol.files import atomic_write, fsync_dir

from .sqp import EvalResult, OptConfig, OptState, batch_key

MAGIC = b"GAITCKPT"
FORMAT = "gaitopt-optstate"
FORMAT_VERSION = 8  # 2: OptState.radius (adaptive box trust region); 3: least-squares residuals;
#                    4: per-equality tolerances and the stall test (issue 8 success rule);
#                    5: Broyden steps between finite-difference gradients (broyden_count);
#                    6: the feasible line search's candidates (rs_*, sqp/restoration.py);
#                    7: the multipliers of the BFGS pair's anchor (lam_prev_*: bfgs + Broyden);
#                    8: the phase a max_iterations stop cut off (stopped_phase, for extend)
#                       and the gradients since the last full one (fd_since_full)
READABLE_VERSIONS = (1, 2, 3, 4, 5, 6, 7, 8)  # 1-7 are migrated on load (radius = max_step; no
#                                   residuals; no eq_tol, stall test off; no Broyden steps;
#                                   no restoration candidates; lam_prev = lam; stopped_phase
#                                   derived where it can be)
#: OptState fields added in version 3; a v1/v2 state had no residuals (n_res = 0) and BFGS only.
_V3_FIELDS = ("n_res", "res_weight", "r", "jac_res", "fd_rp", "fd_rm", "fb_r", "lm")
#: OptState fields added in version 4; a v1-v3 state judged feasibility by tol_feasibility alone.
_V4_FIELDS = ("eq_tol", "history_feas", "best_feas", "stall_range")
#: [optimizer] fields added in version 4 and the values that keep an older run's rule: its
#: checkpoint resumes as it was started (no stall test, no relative KKT test), bit for bit.
_V4_CONFIG = {"stall_window": 0, "tol_optimality_rel": 0.0}
DEFAULT_KEEP = 3
_NAME = re.compile(r"^ckpt-(\d{6,})-(\d{6,})\.bin$")
_DTYPES = {"float64": "<f8", "int64": "<i8", "bool": "|b1"}

__all__ = ["CheckpointError", "LoadedCheckpoint", "Journal", "encode_state", "decode_state",
           "save_checkpoint", "load_latest", "list_checkpoints", "state_digest", "batch_key"]


class CheckpointError(Exception):
    """A checkpoint file is corrupt or incompatible; the message names the file and the check.
    ``skipped`` (from load_latest) lists (path, reason) of every file that was rejected."""

    def __init__(self, message: str, skipped: list[tuple[Path, str]] | None = None):
        super().__init__(message)
        self.skipped = list(skipped or [])


class LoadedCheckpoint(NamedTuple):
    state: OptState
    extra: dict
    path: Path
    skipped: list[tuple[Path, str]]  # newer files that failed a check, with the reason


def _field_kinds() -> dict[str, Any]:
    return typing.get_type_hints(OptState)


# ----------------------------------------------------------------------------- encoding
def _pack(header: dict, payload: bytes) -> bytes:
    hb = json.dumps(header, sort_keys=True, separators=(",", ":"), allow_nan=False).encode()
    body = MAGIC + struct.pack("<Q", len(hb)) + hb + payload
    return body + hashlib.sha256(body).digest()


def encode_state(state: OptState, extra: Mapping[str, Any] | None = None) -> bytes:
    """The checkpoint bytes of ``state`` (plus the JSON-able ``extra``)."""
    fields: dict[str, Any] = {}
    arrays: list[dict] = []
    chunks: list[bytes] = []
    offset = 0
    for f in dataclasses.fields(OptState):
        v = getattr(state, f.name)
        if isinstance(v, np.ndarray):
            dt = _DTYPES.get(v.dtype.name)
            if dt is None:
                raise TypeError(f"encode_state: field {f.name} has unsupported dtype {v.dtype}")
            raw = np.ascontiguousarray(v, dtype=dt).tobytes()
            arrays.append({"name": f.name, "dtype": v.dtype.name, "shape": list(v.shape),
                           "offset": offset, "nbytes": len(raw)})
            fields[f.name] = {"array": len(arrays) - 1}
            pad = (-len(raw)) % 8
            chunks.append(raw + b"\0" * pad)
            offset += len(raw) + pad
        elif isinstance(v, OptConfig):
            fields[f.name] = {"config": to_mapping(v)}
        elif isinstance(v, bool) or isinstance(v, (int, str)):
            fields[f.name] = v
        elif isinstance(v, float):
            fields[f.name] = {"float": v.hex()}
        else:
            raise TypeError(f"encode_state: field {f.name} has unsupported type {type(v).__name__}")
    payload = b"".join(chunks)
    header = {"format": FORMAT, "version": FORMAT_VERSION, "fields": fields, "arrays": arrays,
              "payload_bytes": len(payload), "payload_sha256": hashlib.sha256(payload).hexdigest(),
              "extra": dict(extra or {})}
    return _pack(header, payload)


def decode_state(data: bytes, name: str = "<bytes>") -> tuple[OptState, dict]:
    """Inverse of ``encode_state``; CheckpointError naming ``name`` and the failed check."""
    def bad(check: str) -> CheckpointError:
        return CheckpointError(f"checkpoint {name}: {check}")

    if len(data) < len(MAGIC) + 8 + 32:
        raise bad(f"truncated: {len(data)} bytes, smaller than the fixed parts")
    if data[:8] != MAGIC:
        raise bad(f"bad magic {data[:8]!r}, expected {MAGIC!r}: not a gaitopt checkpoint")
    (hlen,) = struct.unpack("<Q", data[8:16])
    if 16 + hlen + 32 > len(data):
        raise bad(f"truncated: header length {hlen} does not fit in {len(data)} bytes")
    if hashlib.sha256(data[:-32]).digest() != data[-32:]:
        raise bad("checksum mismatch: sha256 of the file content differs from the stored one "
                  "(corrupt or truncated)")
    try:
        header = json.loads(data[16:16 + hlen].decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise bad(f"header is not valid JSON: {exc}") from None
    if header.get("format") != FORMAT:
        raise bad(f"format {header.get('format')!r}, expected {FORMAT!r}")
    version = header.get("version")
    if version not in READABLE_VERSIONS:
        raise bad(f"unsupported version {version!r} (this program reads versions "
                  f"{', '.join(map(str, READABLE_VERSIONS))})")
    payload = data[16 + hlen:-32]
    if len(payload) != header.get("payload_bytes") or \
            hashlib.sha256(payload).hexdigest() != header.get("payload_sha256"):
        raise bad("payload sha256 or size mismatch")
    kinds = _field_kinds()
    stored = dict(header.get("fields", {}))
    if version == 1 and "radius" not in stored and isinstance(stored.get("config"), dict):
        # v1 -> v2: the box trust radius did not adapt; it started (and stayed) at max_step
        max_step = stored["config"].get("config", {}).get("max_step", 0.0)
        stored["radius"] = {"float": float(max_step).hex()}
    want = [f.name for f in dataclasses.fields(OptState)]
    migrated: dict[str, Any] = {}
    if version in (1, 2) and not set(_V3_FIELDS) & set(stored):
        # v1/v2 -> v3: a problem without residuals; the arrays are empty, lm is unused (BFGS)
        migrated = {k: None for k in _V3_FIELDS}
        want = [w for w in want if w not in migrated]
    migrated4 = False
    if version in (1, 2, 3) and not set(_V4_FIELDS) & set(stored):
        # v1-v3 -> v4: no eq_tol (feasibility by tol_feasibility, as that code did); the new
        # [optimizer] tests stay off so the run goes on exactly as it was started.
        migrated4 = True
        want = [w for w in want if w not in _V4_FIELDS]
        conf = stored.get("config")
        if isinstance(conf, dict) and isinstance(conf.get("config"), dict):
            conf = {"config": {**_V4_CONFIG, **conf["config"]}}
            stored["config"] = conf
    if version <= 4 and "broyden_count" not in stored:
        # v1-v4 -> v5: there were no Broyden steps (the [optimizer] default 0 keeps it so)
        stored["broyden_count"] = 0
    if version <= 6 and "repairs" not in stored:
        # written before secant repairs existed (secant_repairs defaults to 0, off)
        stored["repairs"] = 0
    if version <= 6 and "poll_gain" not in stored:
        # written before the poll existed (poll_directions defaults to 0, off)
        stored["poll_gain"] = {"float": float("nan").hex()}
    migrated6 = version <= 5 and not any(k.startswith("rs_") for k in stored)
    if migrated6:
        # v1-v5 -> v6: no feasible line search then (restoration_steps defaults to 0, off)
        want = [w for w in want if not w.startswith("rs_")]
    if version <= 6 and "lam_prev_eq" not in stored and "lam_eq" in stored and "lam_ineq" in stored:
        # v1-v6 -> v7: every BFGS pair was one step, taken with the multipliers still in
        # lam_* (the next QP had not run yet), so the anchor's multipliers are those
        stored["lam_prev_eq"], stored["lam_prev_ineq"] = stored["lam_eq"], stored["lam_ineq"]
    no_reuse = version <= 8 and "fd_since_full" not in stored
    if no_reuse:
        # written before fd_reuse_held (default 0, off): the next gradient takes every column
        stored["fd_since_full"] = -1
        want = [w for w in want if w != "fd_col_held"]
    derive_stop = version <= 7 and "stopped_phase" not in stored
    if derive_stop:
        stored["stopped_phase"] = ""  # set below, once the arrays are read
    if sorted(stored) != sorted(want):
        missing = sorted(set(want) - set(stored))
        unknown = sorted(set(stored) - set(want))
        raise bad(f"incompatible state fields (missing {missing}, unknown {unknown})")
    kw: dict[str, Any] = {}
    try:
        for fname in want:
            v = stored[fname]
            tp = kinds[fname]
            if isinstance(v, dict) and "array" in v:
                a = header["arrays"][v["array"]]
                dt = np.dtype(_DTYPES[a["dtype"]])
                count = int(np.prod(a["shape"], dtype=np.int64))
                if a["nbytes"] != count * dt.itemsize or a["offset"] + a["nbytes"] > len(payload):
                    raise bad(f"array {fname}: size/offset inconsistent with shape {a['shape']}")
                arr = np.frombuffer(payload, dtype=dt, count=count, offset=a["offset"])
                arr = arr.reshape(a["shape"]).astype(a["dtype"], copy=True)
                arr.setflags(write=False)
                kw[fname] = arr
            elif isinstance(v, dict) and "config" in v:
                kw[fname] = from_mapping(OptConfig, v["config"], f"checkpoint {name} [optimizer]")
            elif isinstance(v, dict) and "float" in v:
                kw[fname] = float.fromhex(v["float"])
            elif isinstance(tp, type) and issubclass(tp, enum.Enum) and isinstance(v, str):
                kw[fname] = tp(v)  # phase, status: stored as their text (ValueError if unknown)
            elif tp is bool and isinstance(v, bool) or tp is int and isinstance(v, int) \
                    and not isinstance(v, bool) or tp is str and isinstance(v, str):
                kw[fname] = v
            else:
                raise bad(f"field {fname}: value {v!r} does not match type {tp}")
    except (KeyError, TypeError, ValueError, ConfigError) as exc:
        if isinstance(exc, CheckpointError):
            raise
        raise bad(f"malformed header: {type(exc).__name__}: {exc}") from None
    if migrated:
        n = int(kw["n"])

        def empty(shape):
            a = np.zeros(shape)
            a.setflags(write=False)
            return a

        kw.update(n_res=0, res_weight=0.0, r=empty(0), jac_res=empty((0, n)),
                  fd_rp=empty((n, 0)), fd_rm=empty((n, 0)), fb_r=empty(0),
                  lm=float(kw["config"].lm_initial))
    if migrated4:
        tol = kw["config"].tol_feasibility
        hist = kw["history"]
        feas = (hist[:, 2] / tol) if hist.ndim == 2 and hist.shape[0] else np.zeros(0)
        feas = np.array(feas, dtype=np.float64)
        feas.setflags(write=False)
        eq_tol = np.zeros(0)
        eq_tol.setflags(write=False)
        kw.update(eq_tol=eq_tol, history_feas=feas, best_feas=float(kw["best_violation"]) / tol,
                  stall_range=float("nan"))
    if migrated6:
        shapes = dict(rs_alpha=(0,), rs_x=(0, kw["n"]), rs_f=(0,), rs_c=(0, kw["n_eq"]),
                      rs_g=(0, kw["n_ineq"]), rs_r=(0, kw["n_res"]))
        for k, shape in shapes.items():
            a = np.zeros(shape)
            a.setflags(write=False)
            kw[k] = a
        kw["rs_step"] = 0
    if derive_stop and kw["status"] == "stopped" and kw["reason"] == "max_iterations" \
            and not np.any(kw["fd_done"]):
        # v1-v7 -> v8: that code stopped right after accepting a step (the gradient's
        # perturbations all still to do), so a gradient at x is a valid way on; with Broyden
        # steps configured the longer run would have taken one first, so an extension of such
        # a state is not bit for bit the longer run (one made from a v8 state is). A stop right
        # after a gradient keeps "" (its direction was not kept): extend refuses it.
        kw["stopped_phase"] = "gradient"
    if no_reuse:
        held = np.zeros(int(kw["n"]), dtype=bool)
        held.setflags(write=False)
        kw["fd_col_held"] = held
    extra = header.get("extra", {})
    return OptState(**kw), extra if isinstance(extra, dict) else {}


def state_digest(state: OptState) -> str:
    """sha256 hex of the encoded state (without extra): equal digests mean identical states."""
    return hashlib.sha256(encode_state(state)).hexdigest()


# ------------------------------------------------------------------------------- files
def list_checkpoints(run_dir: str | Path) -> list[Path]:
    """Checkpoint files of a run, newest first (by iteration, then batch sequence)."""
    d = Path(run_dir) / "checkpoints"
    if not d.is_dir():
        return []
    found = []
    for p in d.iterdir():
        m = _NAME.match(p.name)
        if m:
            found.append(((int(m.group(1)), int(m.group(2))), p))
    return [p for _, p in sorted(found, reverse=True)]


def save_checkpoint(run_dir: str | Path, state: OptState, extra: Mapping[str, Any] | None = None,
                    keep: int = DEFAULT_KEEP) -> Path:
    """Write the checkpoint of ``state`` atomically; delete all but the newest ``keep``."""
    if keep < 1:
        raise ValueError(f"save_checkpoint: keep must be >= 1, got {keep}")
    d = Path(run_dir) / "checkpoints"
    d.mkdir(parents=True, exist_ok=True)
    path = d / f"ckpt-{state.iteration:06d}-{state.batch_seq:06d}.bin"
    atomic_write(path, encode_state(state, extra))
    old = list_checkpoints(run_dir)[keep:]
    for p in old:
        p.unlink(missing_ok=True)
    if old:
        fsync_dir(d)
    return path


def load_latest(run_dir: str | Path) -> LoadedCheckpoint:
    """The newest checkpoint that passes every check; older ones are tried when newer ones are
    corrupt or incompatible (listed in ``skipped``). CheckpointError if none is usable."""
    skipped: list[tuple[Path, str]] = []
    for p in list_checkpoints(run_dir):
        try:
            state, extra = decode_state(p.read_bytes(), str(p))
        except (CheckpointError, OSError) as exc:
            skipped.append((p, str(exc)))
            continue
        return LoadedCheckpoint(state, extra, p, skipped)
    detail = "; ".join(f"{p.name}: {why}" for p, why in skipped)
    raise CheckpointError(f"no usable checkpoint in {Path(run_dir) / 'checkpoints'}"
                          + (f" (skipped: {detail})" if detail else ""), skipped)


# ----------------------------------------------------------------------------- journal
def _b64(a: np.ndarray) -> str:
    return base64.b64encode(np.ascontiguousarray(a, dtype="<f8").tobytes()).decode("ascii")


def _unb64(s: str) -> np.ndarray:
    return np.frombuffer(base64.b64decode(s, validate=True), dtype="<f8").astype(np.float64)


def _seal(rec: dict) -> bytes:
    body = json.dumps(rec, sort_keys=True, separators=(",", ":"))
    crc = hashlib.sha256(body.encode()).hexdigest()[:16]
    return (json.dumps({"r": rec, "sha": crc}, sort_keys=True, separators=(",", ":")) + "\n").encode()


def _unseal(line: bytes) -> dict | None:
    try:
        obj = json.loads(line.decode("utf-8"))
        rec = obj["r"]
        body = json.dumps(rec, sort_keys=True, separators=(",", ":"))
        if hashlib.sha256(body.encode()).hexdigest()[:16] != obj["sha"]:
            return None
        return rec
    except (UnicodeDecodeError, json.JSONDecodeError, KeyError, TypeError):
        return None


class Journal:
    """Accepted results of the current batch, durable per record (``<run_dir>/journal.jsonl``).
    Safe to call from several threads (one lock around every file operation)."""

    def __init__(self, run_dir: str | Path):
        self.path = Path(run_dir) / "journal.jsonl"
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._lock = threading.RLock()
        self._fh = None
        self._key: str | None = None
        self.last_load_report = ""  # what load() skipped, for the service's log

    def _current_key(self) -> str | None:
        if self._key is None and self.path.exists():
            with open(self.path, "rb") as fh:
                rec = _unseal(fh.readline())
            self._key = rec.get("batch") if isinstance(rec, dict) else None
        return self._key

    def reset(self, key: str) -> None:
        """Start the journal of batch ``key`` (atomically replaces the previous batch's)."""
        with self._lock:
            self._reset(key)

    def _reset(self, key: str) -> None:
        self._close()
        atomic_write(self.path, _seal({"batch": key, "v": 1}))
        self._key = key

    def append(self, key: str, index: int, result: EvalResult) -> None:
        """Record one accepted result (flush + fsync). A new ``key`` resets the journal first."""
        with self._lock:
            self._append(key, index, result)

    def append_many(self, key: str, items) -> None:
        """Record accepted results [(index, EvalResult), ...] of batch ``key`` with ONE flush +
        fsync (a ResultBatch's results: durable together before they are acknowledged). Each
        record is sealed on its own, so a torn write loses at most the records after it."""
        with self._lock:
            self._append_records(key, items)

    def _append(self, key: str, index: int, result: EvalResult) -> None:
        self._append_records(key, [(index, result)])

    def _append_records(self, key: str, items) -> None:
        if self._current_key() != key:
            self._reset(key)
        if self._fh is None:
            self._fh = open(self.path, "ab")
        for index, result in items:
            rec = {"i": int(index), "cost": float(result.cost).hex(), "eq": _b64(result.eq),
                   "ineq": _b64(result.ineq), "ok": bool(result.ok), "reason": str(result.reason)}
            if result.res.size:  # only problems with least-squares residuals; older records lack it
                rec["res"] = _b64(result.res)
            self._fh.write(_seal(rec))
        self._fh.flush()
        os.fsync(self._fh.fileno())

    def load(self, key: str) -> dict[int, EvalResult]:
        """Results journalled for batch ``key`` ({} if the journal belongs to another batch).
        A torn or corrupt record ends the read (it can only be the last one written)."""
        with self._lock:
            return self._load(key)

    def _load(self, key: str) -> dict[int, EvalResult]:
        self.last_load_report = ""
        if not self.path.exists():
            return {}
        lines = self.path.read_bytes().split(b"\n")
        head = _unseal(lines[0]) if lines else None
        if not isinstance(head, dict) or head.get("batch") != key:
            self.last_load_report = "journal belongs to another batch; ignored"
            return {}
        out: dict[int, EvalResult] = {}
        body = lines[1:]
        for k, line in enumerate(body):
            if not line:
                continue
            rec = _unseal(line)
            if rec is None:
                rest = sum(1 for x in body[k:] if x)
                self.last_load_report = f"{self.path}: ignored {rest} torn/corrupt record(s) at the end"
                # Drop the torn tail so later appends start on a clean line.
                self._close()
                atomic_write(self.path, b"".join(x + b"\n" for x in lines[:k + 1] if x))
                self._key = key
                break
            out.setdefault(int(rec["i"]), EvalResult(
                cost=float.fromhex(rec["cost"]), eq=_unb64(rec["eq"]), ineq=_unb64(rec["ineq"]),
                ok=bool(rec["ok"]), reason=rec["reason"],
                res=_unb64(rec["res"]) if "res" in rec else np.zeros(0)))
        return out

    def close(self) -> None:
        with self._lock:
            self._close()

    def _close(self) -> None:
        if self._fh is not None:
            self._fh.close()
            self._fh = None
