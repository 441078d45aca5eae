"""The run's MCAP iteration log ``<run_dir>/iterations.mcap`` (Foxglove-readable JSON).

Topic "/optimizer/iteration", schema "gaitopt.Iteration" (JSON Schema), message encoding
"json": one message per optimizer iteration, log time = wall clock (ns since the Unix epoch).
Topic "/optimizer/checkpoint", schema "gaitopt.Checkpoint": one message per checkpoint written.

Crash safety: MCAP's summary and footer are written only by ``close()``. To lose nothing that
was written, every message closes its own zstd chunk and the file is fsynced
(``JsonMcapWriter.sync``); a killed writer leaves an unfinished file whose complete chunks the
streaming reader ``protocol.mcap.scan_mcap`` still yields, which is what ``read_iterations``
does. Reopening an existing log (a resumed run) copies the recovered messages into a fresh
file (temp file + durable rename), so the run keeps one well-formed file. The MCAP writing and
reading are protocol/mcap.py's, as for the trajectory recordings.
"""
from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any, Mapping

from protocol import mcap
from protocol.files import replace_durably, temp_path

ITERATION_TOPIC = "/optimizer/iteration"
CHECKPOINT_TOPIC = "/optimizer/checkpoint"
CHUNK_BYTES = 64 * 1024  # every message closes its chunk anyway (see the module doc)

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


def _read(path: Path) -> tuple[list[tuple[str, int, dict]], bool, str]:
    """(topic, log_time, record) of every complete message, whether truncated, detail."""
    if path.stat().st_size == 0:
        return [], True, f"{path}: empty file"
    scan = mcap.scan_mcap(str(path))  # ValueError naming the file if it is no MCAP at all
    out = [(scan.topic_of(m), m.log_time, json.loads(m.data)) for m in scan.messages]
    if scan.complete:
        return out, False, ""
    return out, True, f"{path}: unfinished or truncated after {len(out)} message(s) ({scan.error})"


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
            old, _, detail = _read(self.path)
            self.recovered_detail = detail
            if keep_through_iteration is not None:
                old = [m for m in old if int(m[2].get("iteration", 0)) <= keep_through_iteration]
        tmp = temp_path(self.path)
        self._writer = mcap.JsonMcapWriter(str(tmp if old else self.path),
                                           chunk_size=CHUNK_BYTES, library="gaitopt")
        if metadata:
            self._writer.metadata("run", {str(k): str(v) for k, v in metadata.items()})
        self._channels = {topic: self._writer.channel(topic, schema["title"], schema)
                          for topic, schema in ((ITERATION_TOPIC, ITERATION_SCHEMA),
                                                (CHECKPOINT_TOPIC, CHECKPOINT_SCHEMA))}
        self._seq = 0
        for topic, log_time, rec in old:
            if topic in self._channels:
                self._add(topic, rec, log_time, sync=False)
        self._writer.sync()
        if old:
            replace_durably(tmp, self.path)  # the open file lives on under the old name
        self._open = True

    def _add(self, topic: str, record: Mapping[str, Any], log_time: int, sync: bool = True) -> None:
        rec = dict(record)
        rec.setdefault("timestamp", mcap.stamp(log_time))
        self._writer.write(self._channels[topic], log_time, rec, sequence=self._seq)
        self._seq += 1
        if sync:
            self._writer.sync()  # closes the chunk: everything so far is readable after a kill

    def write(self, record: Mapping[str, Any], log_time_ns: int | None = None) -> None:
        """Log one iteration (a dict with at least "iteration"); durable when it returns."""
        if not self._open:
            raise ValueError(f"{self.path}: write after close")
        if "iteration" not in record:
            raise ValueError(f"{self.path}: an iteration record needs an 'iteration' field")
        self._add(ITERATION_TOPIC, record, time.time_ns() if log_time_ns is None else int(log_time_ns))

    def write_checkpoint(self, iteration: int, path: str | Path, sha256: str = "",
                         log_time_ns: int | None = None) -> None:
        """Log that checkpoint ``path`` of ``iteration`` was written."""
        if not self._open:
            raise ValueError(f"{self.path}: write after close")
        self._add(CHECKPOINT_TOPIC, {"iteration": int(iteration), "path": str(path), "sha256": sha256},
                  time.time_ns() if log_time_ns is None else int(log_time_ns))

    def close(self) -> None:
        """Write MCAP's summary and footer (a complete file)."""
        if self._open:
            self._writer.close(sync=True)
            self._open = False

    def __enter__(self) -> "IterationLog":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
