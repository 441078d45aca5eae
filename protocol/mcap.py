"""Generic MCAP files: JSON + jsonschema channels in zstd chunks, metadata records, a reader
that survives truncated files, recovery, a summary, and a check of JSON against the schema
subset used. The one module of gaitopt that imports the mcap library (the trajectory
recordings of model/io and the coordinator's iteration log both write through it; the
Foxglove message layouts are model/io/foxglove.py).

Conventions (MCAP spec registry, https://mcap.dev/spec/registry): schema encoding ``jsonschema``,
message encoding ``json``.

The writer is deterministic: same calls, same bytes (no wall-clock time is written).
Floats are written with Python's shortest round-trip repr, so reading gives the same doubles.
Non-finite floats are not JSON: they are written as ``null`` and read back as NaN.
"""
from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass
from typing import Any, BinaryIO, Iterable, Mapping

from mcap.exceptions import EndOfFile
from mcap.records import Attachment, Channel, Chunk, Footer, Header, Message, Metadata, Schema
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap.well_known import MessageEncoding, SchemaEncoding
from mcap.writer import CompressionType, IndexType, Writer

LIBRARY = "gaitopt-mcapio/1"
DEFAULT_CHUNK_SIZE = 256 * 1024  # bytes; a crash loses at most one chunk of messages


# ----------------------------------------------------------------------------- JSON encoding
def _number(obj: Any) -> Any:
    """json.dumps' fallback: numpy scalars as the Python numbers they hold."""
    item = getattr(obj, "item", None)
    if callable(item):
        return item()
    raise TypeError(f"{type(obj).__name__} is not JSON serializable")


def _sanitize(obj: Any) -> Any:
    """Replace non-finite floats by None (JSON has no NaN/inf), recursively."""
    if not isinstance(obj, (float, dict, list, tuple, str)) and callable(getattr(obj, "item", None)):
        obj = obj.item()  # a numpy scalar
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, Mapping):
        return {str(k): _sanitize(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_sanitize(v) for v in obj]
    return obj


def encode_json(obj: Any) -> bytes:
    """Compact JSON bytes; floats use repr (exact round trip); NaN/inf become null; numpy
    scalars are written as the numbers they hold."""
    try:
        text = json.dumps(obj, separators=(",", ":"), allow_nan=False, default=_number)
    except ValueError:
        text = json.dumps(_sanitize(obj), separators=(",", ":"), allow_nan=False, default=_number)
    return text.encode("utf-8")


def ns_from_seconds(t: float) -> int:
    """Simulation time in s -> MCAP log time in ns (u64). Negative or non-finite is misuse."""
    if not math.isfinite(t) or t < 0:
        raise ValueError(f"MCAP log time must be a finite, non-negative time in s, got {t!r}")
    return int(round(t * 1e9))


def stamp(ns: int) -> dict:
    """Foxglove ``time`` object for a log time in ns."""
    return {"sec": int(ns // 1_000_000_000), "nsec": int(ns % 1_000_000_000)}


# ----------------------------------------------------------------------------- writer
class JsonMcapWriter:
    """An MCAP file of JSON channels with zstd chunks. Use as a context manager.

    >>> with JsonMcapWriter("run.mcap") as w:
    ...     cid = w.channel("/cost", "gaitopt.Cost", {"type": "object", ...})
    ...     w.write(cid, 0, {"cost": 1.0})
    """

    def __init__(self, path: str, *, chunk_size: int = DEFAULT_CHUNK_SIZE,
                 library: str = LIBRARY) -> None:
        self._file: BinaryIO = open(path, "wb")
        self._writer = Writer(self._file, chunk_size=chunk_size,
                              compression=CompressionType.ZSTD, index_types=IndexType.ALL,
                              use_chunking=True, use_statistics=True, enable_crcs=True)
        self._writer.start(profile="", library=library)
        self._schemas: dict[tuple[str, bytes], int] = {}
        self._topics: dict[str, int] = {}

    def channel(self, topic: str, schema_name: str, schema: Mapping[str, Any],
                metadata: Mapping[str, str] | None = None) -> int:
        """Register (once) a JSON channel with a jsonschema schema; returns its channel id."""
        if topic in self._topics:
            raise ValueError(f"MCAP topic {topic!r} registered twice")
        data = json.dumps(schema, separators=(",", ":"), sort_keys=True).encode()
        key = (schema_name, data)
        if key not in self._schemas:
            self._schemas[key] = self._writer.register_schema(
                name=schema_name, encoding=SchemaEncoding.JSONSchema, data=data)
        cid = self._writer.register_channel(topic=topic, message_encoding=MessageEncoding.JSON,
                                            schema_id=self._schemas[key],
                                            metadata=dict(metadata or {}))
        self._topics[topic] = cid
        return cid

    def write(self, channel_id: int, log_time_ns: int, obj: Any, sequence: int = 0) -> None:
        """One JSON message; publish time = log time."""
        self._writer.add_message(channel_id=channel_id, log_time=log_time_ns,
                                 publish_time=log_time_ns, data=encode_json(obj),
                                 sequence=sequence)

    def write_raw(self, channel_id: int, log_time_ns: int, publish_time_ns: int, data: bytes,
                  sequence: int = 0) -> None:
        self._writer.add_message(channel_id=channel_id, log_time=log_time_ns,
                                 publish_time=publish_time_ns, data=data, sequence=sequence)

    def metadata(self, name: str, data: Mapping[str, str]) -> None:
        """A metadata record (written outside chunks, so it survives truncation of later data)."""
        bad = [k for k, v in data.items() if not isinstance(k, str) or not isinstance(v, str)]
        if bad:
            raise TypeError(f"MCAP metadata {name!r}: keys and values must be str; bad keys {bad}")
        self._writer.add_metadata(name, dict(data))

    def attachment(self, name: str, media_type: str, data: bytes, log_time_ns: int = 0) -> None:
        self._writer.add_attachment(create_time=log_time_ns, log_time=log_time_ns, name=name,
                                    media_type=media_type, data=data)

    def flush(self) -> None:
        """Close the current chunk and hand the bytes to the OS (no fsync)."""
        self._writer.flush()
        self._file.flush()

    def sync(self) -> None:
        """flush, then fsync: every message so far survives a crash (each closed chunk is
        readable by ``scan_mcap`` even though the file has no footer yet)."""
        self.flush()
        os.fsync(self._file.fileno())

    def close(self, sync: bool = False) -> None:
        """Write the summary and footer (a finished file); ``sync``: fsync it as well."""
        if not self._file.closed:
            self._writer.finish()
            if sync:
                self._file.flush()
                os.fsync(self._file.fileno())
            self._file.close()

    def __enter__(self) -> "JsonMcapWriter":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# ----------------------------------------------------------------------------- reader
@dataclass(frozen=True)
class Scan:
    """Everything readable from an MCAP file, in file order.

    complete: True when the footer and the closing magic were read (a finished file).
    error: "" when complete, else why reading stopped (truncation, bad CRC, ...).
    """

    header: Header | None
    schemas: dict[int, Schema]
    channels: dict[int, Channel]
    messages: list[Message]
    metadata: list[Metadata]
    attachments: list[Attachment]
    complete: bool
    error: str = ""
    chunks_lost: int = 0

    def topic_of(self, msg: Message) -> str:
        return self.channels[msg.channel_id].topic

    def metadata_dict(self, name: str) -> dict[str, str]:
        """The merged key/values of every metadata record called ``name`` (later wins)."""
        out: dict[str, str] = {}
        for m in self.metadata:
            if m.name == name:
                out.update(m.metadata)
        return out

    def messages_on(self, topic: str) -> list[Message]:
        ids = {cid for cid, ch in self.channels.items() if ch.topic == topic}
        return [m for m in self.messages if m.channel_id in ids]

    def decoded(self, topic: str) -> list[Any]:
        """The JSON-decoded messages of one topic, in file order."""
        return [json.loads(m.data) for m in self.messages_on(topic)]


def _why(exc: Exception) -> str:
    import struct

    if isinstance(exc, (EndOfFile, struct.error)):
        return "truncated: the file ends without a footer (the writer did not finish)"
    return f"corrupt: {type(exc).__name__}: {exc}"


def scan_mcap(path: str) -> Scan:
    """Read every record that can be read, stopping cleanly at truncation or corruption.

    Uses the sequential (non-seeking) reader with CRC validation; chunks are decoded one by
    one so a partial last chunk loses only its own messages. Not an MCAP file at all
    (bad magic) is misuse and raises ValueError naming the file.
    """
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    messages: list[Message] = []
    metadata: list[Metadata] = []
    attachments: list[Attachment] = []
    header: Header | None = None
    complete, error, lost = False, "", 0
    with open(path, "rb") as f:
        if f.read(8) != b"\x89MCAP0\r\n":
            raise ValueError(f"{path}: not an MCAP file (bad magic)")
        f.seek(0)
        reader = StreamReader(f, emit_chunks=True, validate_crcs=True)
        records = reader.records
        while True:
            try:
                rec = next(records)
            except StopIteration:
                complete = True
                break
            except Exception as exc:  # truncation/corruption is an expected outcome: data
                error = _why(exc)
                break
            inner: Iterable[Any]
            if isinstance(rec, Chunk):
                try:
                    inner = breakup_chunk(rec, validate_crc=True)
                except Exception as exc:
                    lost += 1
                    error = f"chunk unreadable: {_why(exc)}"
                    break
            else:
                inner = (rec,)
            for r in inner:
                if isinstance(r, Header):
                    header = r
                elif isinstance(r, Schema):
                    schemas[r.id] = r
                elif isinstance(r, Channel):
                    channels[r.id] = r
                elif isinstance(r, Message):
                    messages.append(r)
                elif isinstance(r, Metadata):
                    metadata.append(r)
                elif isinstance(r, Attachment):
                    attachments.append(r)
                elif isinstance(r, Footer):
                    pass
    if complete and reader._footer is None:  # stream ended exactly at a record boundary
        complete, error = False, "truncated: no footer (file not finished)"
    return Scan(header, schemas, channels, messages, metadata, attachments, complete, error,
                lost)


def rewrite(scan: Scan, out_path: str, chunk_size: int = DEFAULT_CHUNK_SIZE) -> int:
    """Write what ``scan`` holds as a new, finished MCAP file; returns the message count.

    This is the recovery path for a truncated recording: schemas, channels, metadata,
    attachments and all readable messages are kept, indexes and summary rebuilt.
    """
    library = scan.header.library if scan.header else LIBRARY
    with open(out_path, "wb") as f:
        w = Writer(f, chunk_size=chunk_size, compression=CompressionType.ZSTD,
                   index_types=IndexType.ALL, use_chunking=True, use_statistics=True,
                   enable_crcs=True)
        w.start(profile=scan.header.profile if scan.header else "", library=library)
        for m in scan.metadata:
            w.add_metadata(m.name, dict(m.metadata))
        sid_map = {0: 0}
        for sid, s in scan.schemas.items():
            sid_map[sid] = w.register_schema(name=s.name, encoding=s.encoding, data=s.data)
        cid_map = {}
        for cid, c in scan.channels.items():
            cid_map[cid] = w.register_channel(topic=c.topic, message_encoding=c.message_encoding,
                                              schema_id=sid_map.get(c.schema_id, 0),
                                              metadata=dict(c.metadata))
        n = 0
        for m in scan.messages:
            if m.channel_id in cid_map:
                w.add_message(channel_id=cid_map[m.channel_id], log_time=m.log_time,
                              publish_time=m.publish_time, data=m.data, sequence=m.sequence)
                n += 1
        for a in scan.attachments:
            w.add_attachment(create_time=a.create_time, log_time=a.log_time, name=a.name,
                             media_type=a.media_type, data=a.data)
        w.finish()
    return n


# ----------------------------------------------------------------------------- summary
def summarize(scan: Scan) -> dict:
    """A JSON-able description: channels (topic, schema, count), time range, metadata."""
    counts: dict[int, int] = {}
    t0, t1 = None, None
    for m in scan.messages:
        counts[m.channel_id] = counts.get(m.channel_id, 0) + 1
        t0 = m.log_time if t0 is None else min(t0, m.log_time)
        t1 = m.log_time if t1 is None else max(t1, m.log_time)
    chans = []
    for cid, c in sorted(scan.channels.items()):
        s = scan.schemas.get(c.schema_id)
        chans.append({"topic": c.topic, "schema": s.name if s else "",
                      "schema_encoding": s.encoding if s else "",
                      "message_encoding": c.message_encoding, "messages": counts.get(cid, 0)})
    meta: dict[str, dict[str, str]] = {}
    for m in scan.metadata:
        meta.setdefault(m.name, {}).update(m.metadata)
    return {
        "complete": scan.complete, "error": scan.error, "messages": len(scan.messages),
        "start_ns": t0, "end_ns": t1,
        "start_s": None if t0 is None else t0 / 1e9, "end_s": None if t1 is None else t1 / 1e9,
        "channels": chans, "metadata": meta,
        "attachments": [{"name": a.name, "media_type": a.media_type, "bytes": len(a.data)}
                        for a in scan.attachments],
        "library": scan.header.library if scan.header else "",
    }


# ----------------------------------------------------------------------------- JSON schemas
def check_json(obj: Any, schema: Mapping[str, Any], where: str = "$") -> list[str]:
    """Errors of ``obj`` against the JSON-Schema subset used here (type, properties, required,
    items, oneOf/const, minimum/maximum). Empty list = valid."""
    errs: list[str] = []
    typ = schema.get("type")
    checks = {"object": lambda v: isinstance(v, dict), "array": lambda v: isinstance(v, list),
              "string": lambda v: isinstance(v, str), "boolean": lambda v: isinstance(v, bool),
              "integer": lambda v: isinstance(v, int) and not isinstance(v, bool),
              "number": lambda v: (isinstance(v, (int, float)) and not isinstance(v, bool))
              or v is None}  # None: a non-finite float, see module doc
    if typ is not None and not checks[typ](obj):
        return [f"{where}: expected {typ}, got {type(obj).__name__}"]
    if "oneOf" in schema:
        if not any("const" in o and o["const"] == obj for o in schema["oneOf"]):
            errs.append(f"{where}: {obj!r} matches none of oneOf")
    if isinstance(obj, (int, float)) and obj is not None and not isinstance(obj, bool):
        if "minimum" in schema and obj < schema["minimum"]:
            errs.append(f"{where}: {obj} < minimum {schema['minimum']}")
        if "maximum" in schema and obj > schema["maximum"]:
            errs.append(f"{where}: {obj} > maximum {schema['maximum']}")
    if isinstance(obj, dict):
        for k in schema.get("required", ()):
            if k not in obj:
                errs.append(f"{where}: missing required {k!r}")
        props = schema.get("properties", {})
        for k, v in obj.items():
            if k in props:
                errs += check_json(v, props[k], f"{where}.{k}")
            elif schema.get("additionalProperties") is False:
                errs.append(f"{where}: unexpected property {k!r}")
    if isinstance(obj, list) and "items" in schema:
        for i, v in enumerate(obj):
            errs += check_json(v, schema["items"], f"{where}[{i}]")
    return errs
