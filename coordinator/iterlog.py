"""The run's MCAP iteration log ``<run_dir>/iterations.mcap`` (Foxglove-readable JSON).

Topic "/optimizer/iteration", schema "gaitopt.Iteration" (JSON Schema), message encoding
"json": one message per optimizer iteration, log time = wall clock (ns since the Unix epoch).
Topic "/optimizer/checkpoint", schema "gaitopt.Checkpoint": one message per checkpoint written.

Crash safety: MCAP's summary and footer are written only by ``finish()``. To lose nothing that
was written, every message closes its own zstd chunk (``Writer.flush``) and the file is
fsynced; a killed writer leaves an unfinished file whose complete chunks a streaming
(non-seeking) reader still yields, which is what ``read_iterations`` does. Reopening an existing
log (a resumed run) copies the recovered messages into a fresh file (temp file + rename), so the
run keeps one well-formed file.
"""
from __future__ import annotations

import json
import math
import os
import time
from pathlib import Path
from typing import Any, Mapping

from mcap.reader import NonSeekingReader
from mcap.well_known import MessageEncoding, SchemaEncoding
from mcap.writer import CompressionType, Writer

ITERATION_TOPIC = "/optimizer/iteration"
CHECKPOINT_TOPIC = "/optimizer/checkpoint"
_MAGIC = b"\x89MCAP0\r\n"

_NUM = {"type": ["number", "null"]}
ITERATION_SCHEMA = {
    "title": "gaitopt.Iteration",
    "description": "one SQP iteration of a gaitopt run",
    "type": "object",
    "properties": {
        "iteration": {"type": "integer", "description": "accepted SQP steps so far"},
        "phase": {"type": "string"},
        "cost": dict(_NUM, description="objective at the iterate (problem units)"),
        "max_violation": dict(_NUM, description="max |c| and max(0, -g)"),
        "step_norm": dict(_NUM, description="max |x_new - x_old|"),
        "alpha": dict(_NUM, description="accepted line-search step length"),
        "wall_s": dict(_NUM, description="wall time of the iteration, s"),
        "evaluations": {"type": "integer", "description": "evaluations so far in the run"},
        "workers": {"type": "integer", "description": "workers seen during the iteration"},
        "timestamp": {"type": "object", "properties": {"sec": {"type": "integer"},
                                                       "nsec": {"type": "integer"}}},
    },
    "required": ["iteration"],
    "additionalProperties": True,
}
CHECKPOINT_SCHEMA = {
    "title": "gaitopt.Checkpoint",
    "type": "object",
    "properties": {"iteration": {"type": "integer"}, "path": {"type": "string"},
                   "sha256": {"type": "string"},
                   "timestamp": {"type": "object", "properties": {"sec": {"type": "integer"},
                                                                  "nsec": {"type": "integer"}}}},
    "required": ["iteration", "path"],
    "additionalProperties": True,
}


class IterationRecords(list):
    """A list of decoded records (dicts) plus what the reader noticed: ``truncated`` is True
    when the file had no valid end (killed writer), ``detail`` says where reading stopped."""

    truncated: bool = False
    detail: str = ""


def _jsonable(v: Any) -> Any:
    if isinstance(v, float):
        return v if math.isfinite(v) else None  # JSON has no NaN/inf
    if isinstance(v, Mapping):
        return {str(k): _jsonable(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_jsonable(x) for x in v]
    if hasattr(v, "item") and callable(v.item):  # numpy scalar
        return _jsonable(v.item())
    return v


def _read(path: Path) -> tuple[list[tuple[str, int, dict]], bool, str]:
    """(topic, log_time, record) of every complete message, whether truncated, detail."""
    out: list[tuple[str, int, dict]] = []
    with open(path, "rb") as fh:
        head = fh.read(len(_MAGIC))
        if head != _MAGIC:
            if not head:
                return out, True, f"{path}: empty file"
            raise ValueError(f"{path}: not an MCAP file (bad magic {head!r})")
        fh.seek(0)
        reader = NonSeekingReader(fh, validate_crcs=True)
        try:
            for _schema, channel, msg in reader.iter_messages(log_time_order=False):
                out.append((channel.topic, msg.log_time, json.loads(msg.data)))
        except Exception as exc:  # noqa: BLE001 - any decoding failure means "ends here"
            return out, True, (f"{path}: unfinished or truncated after {len(out)} message(s) "
                               f"({type(exc).__name__}: {exc})")
    return out, False, ""


def read_iterations(path: str | Path, topic: str = ITERATION_TOPIC) -> IterationRecords:
    """Records of ``topic`` in file order; tolerates a killed writer (see ``.truncated``)."""
    msgs, truncated, detail = _read(Path(path))
    recs = IterationRecords(r for t, _, r in msgs if t == topic)
    recs.truncated, recs.detail = truncated, detail
    return recs


class IterationLog:
    """Writer of the iteration log. ``keep_through_iteration`` (when reopening for a resumed
    run) drops recovered messages of later iterations, which the resumed run will redo."""

    def __init__(self, path: str | Path, metadata: Mapping[str, str] | None = None,
                 keep_through_iteration: int | None = None):
        self.path = Path(path)
        self.recovered_detail = ""
        old: list[tuple[str, int, dict]] = []
        if self.path.exists() and self.path.stat().st_size > 0:
            old, truncated, detail = _read(self.path)
            self.recovered_detail = detail
            if keep_through_iteration is not None:
                old = [m for m in old if int(m[2].get("iteration", 0)) <= keep_through_iteration]
        self._tmp = self.path.with_name(f".{self.path.name}.tmp.{os.getpid()}")
        target = self._tmp if old else self.path
        self._fh = open(target, "wb")
        self._writer = Writer(self._fh, compression=CompressionType.ZSTD, chunk_size=64 * 1024)
        self._writer.start(profile="", library="gaitopt")
        if metadata:
            self._writer.add_metadata("run", {str(k): str(v) for k, v in metadata.items()})
        self._channels: dict[str, int] = {}
        for topic, schema in ((ITERATION_TOPIC, ITERATION_SCHEMA), (CHECKPOINT_TOPIC, CHECKPOINT_SCHEMA)):
            sid = self._writer.register_schema(name=schema["title"], encoding=SchemaEncoding.JSONSchema,
                                               data=json.dumps(schema).encode())
            self._channels[topic] = self._writer.register_channel(
                topic=topic, message_encoding=MessageEncoding.JSON, schema_id=sid)
        self._seq = 0
        for topic, log_time, rec in old:
            if topic in self._channels:
                self._add(topic, rec, log_time, sync=False)
        self._sync()
        if old:
            os.replace(self._tmp, self.path)
            fd = os.open(self.path.parent, os.O_RDONLY)
            try:
                os.fsync(fd)
            finally:
                os.close(fd)

    def _add(self, topic: str, record: Mapping[str, Any], log_time: int, sync: bool = True) -> None:
        rec = _jsonable(dict(record))
        rec.setdefault("timestamp", {"sec": log_time // 1_000_000_000, "nsec": log_time % 1_000_000_000})
        self._writer.add_message(channel_id=self._channels[topic], log_time=log_time,
                                 publish_time=log_time, data=json.dumps(rec).encode(),
                                 sequence=self._seq)
        self._seq += 1
        if sync:
            self._sync()

    def _sync(self) -> None:
        self._writer.flush()  # closes the chunk: everything so far is readable after a kill
        os.fsync(self._fh.fileno())

    def write(self, record: Mapping[str, Any], log_time_ns: int | None = None) -> None:
        """Log one iteration (a dict with at least "iteration"); durable when it returns."""
        if self._fh is None:
            raise ValueError(f"{self.path}: write after close")
        if "iteration" not in record:
            raise ValueError(f"{self.path}: an iteration record needs an 'iteration' field")
        self._add(ITERATION_TOPIC, record, time.time_ns() if log_time_ns is None else int(log_time_ns))

    def write_checkpoint(self, iteration: int, path: str | Path, sha256: str = "",
                         log_time_ns: int | None = None) -> None:
        """Log that checkpoint ``path`` of ``iteration`` was written."""
        if self._fh is None:
            raise ValueError(f"{self.path}: write after close")
        self._add(CHECKPOINT_TOPIC, {"iteration": int(iteration), "path": str(path), "sha256": sha256},
                  time.time_ns() if log_time_ns is None else int(log_time_ns))

    def close(self) -> None:
        """Write MCAP's summary and footer (a complete file)."""
        if self._fh is None:
            return
        self._writer.finish()
        self._fh.flush()
        os.fsync(self._fh.fileno())
        self._fh.close()
        self._fh = None

    def __enter__(self) -> "IterationLog":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
