"""Explicit binary encoding of protocol messages (no pickle, nothing executable).

Layout (little-endian):
    header  = magic b"GOPT" | version u16 | type u8
    fields in the order of the message's schema below:
        str   = u32 byte length | utf-8 bytes
        int   = i64
        bool  = u8 (0 or 1)
        f64   = float64, must be finite
        arr   = u32 count | count float64, all finite   (a 1-D array, shape (count,))
        jobs  = u32 count | count x (u32 index | u8 kind | i32 var | f64 step | u8 has_x | [arr])
        results / acks = u32 count | count x (u32 length | an encoded ResultMsg / Ack, header
                included, decoded and checked like a message of its own)
        lease? = u32 length (0: none) | an encoded Lease or NoWork
Nothing may follow the last field.

Limits (both directions; an attacker's input is bounded before anything else reads it): a
message is at most MAX_MESSAGE bytes; a string at most MAX_STR bytes (MAX_STR_FIELD for the
few longer fields); an array at most MAX_ARRAY floats; a lease at most MAX_JOBS jobs.

``decode`` raises ProtocolError naming the message type and the field for: wrong magic,
version or type, truncated data, trailing bytes, an invalid enum or bool, non-finite numbers,
bad utf-8. Checks that need context (run id, batch, array sizes against the problem) belong
to the service.
"""
from __future__ import annotations

import math
import struct

import numpy as np

from . import messages as m

MAGIC = b"GOPT"
_HEADER = struct.Struct("<4sHB")
_U32 = struct.Struct("<I")
_I64 = struct.Struct("<q")
_F64 = struct.Struct("<d")
_JOB = struct.Struct("<IBid")
MAX_ARRAY = 1 << 20  # floats; far above any problem (gait: 810), guards absurd counts
MAX_JOBS = 1 << 16  # jobs in one Lease (the coordinator sends batch_size, default 8)
MAX_STR = 256  # bytes of a string field (ids, names, tokens, states)
MAX_STR_FIELD = {"problem_config_toml": 1 << 20, "reason": 2048}  # bytes, longer fields
MAX_MESSAGE = 32 << 20  # bytes of one encoded message

# Stable wire ids: never renumber, only append.
TYPE_IDS: dict[type, int] = {
    m.RunQuery: 1, m.RunInfo: 2, m.BatchQuery: 3, m.BatchAnnounce: 4, m.LeaseRequest: 5,
    m.Lease: 6, m.NoWork: 7, m.ResultMsg: 8, m.Ack: 9, m.ErrorReply: 10,
    m.ResultBatch: 11, m.AckBatch: 12,
}
_BY_ID = {v: k for k, v in TYPE_IDS.items()}

SCHEMA: dict[type, tuple[tuple[str, str], ...]] = {
    m.RunQuery: (("worker_id", "str"),),
    m.RunInfo: (("run_id", "str"), ("problem", "str"), ("state", "str")),
    m.BatchQuery: (("run_id", "str"), ("batch_id", "int"), ("worker_id", "str"), ("token", "str")),
    m.BatchAnnounce: (("run_id", "str"), ("iteration", "int"), ("batch_id", "int"),
                      ("phase", "str"), ("problem", "str"), ("problem_digest", "str"),
                      ("problem_config_toml", "str"), ("base_x", "arr"), ("n_jobs", "int")),
    m.LeaseRequest: (("run_id", "str"), ("worker_id", "str"), ("host", "str"),
                     ("max_jobs", "int"), ("worker_key", "str"), ("numerics", "str")),
    m.Lease: (("run_id", "str"), ("batch_id", "int"), ("iteration", "int"),
              ("jobs", "jobs"), ("token", "str"), ("worker", "str")),
    m.NoWork: (("run_id", "str"), ("retry_s", "f64"), ("reason", "str")),
    m.ResultMsg: (("run_id", "str"), ("batch_id", "int"), ("index", "int"), ("worker_id", "str"),
                  ("cost", "f64"), ("eq", "arr"), ("ineq", "arr"), ("ok", "bool"),
                  ("reason", "str"), ("cpu_s", "f64"), ("res", "arr"), ("token", "str")),
    m.Ack: (("run_id", "str"), ("batch_id", "int"), ("index", "int"), ("status", "str")),
    m.ErrorReply: (("reason", "str"),),
    m.ResultBatch: (("run_id", "str"), ("batch_id", "int"), ("worker_id", "str"), ("results", "results"),
                    ("next_jobs", "int"), ("host", "str")),
    m.AckBatch: (("run_id", "str"), ("batch_id", "int"), ("acks", "acks"), ("lease", "lease?")),
}
_NESTED = {"results": m.ResultMsg, "acks": m.Ack}  # field code -> the message type of its items
#: per message type: (field name, code, "Type.field" for error messages, byte limit of a str),
#: built once (formatting the names per field per message was a fifth of a decode's time)
_PLAN = {cls: tuple((fname, code, f"{cls.__name__}.{fname}", MAX_STR_FIELD.get(fname, MAX_STR))
                    for fname, code in fields) for cls, fields in SCHEMA.items()}
MAX_ITEMS = 1 << 16  # results / acks in one message


class ProtocolError(ValueError):
    """Bytes that are not a valid message, or a message that is invalid here; says where."""


def _name(cls: type) -> str:
    return cls.__name__


# ----------------------------------------------------------------------------- encoding
def _put_arr(out: list[bytes], value, where: str) -> None:
    a = np.asarray(value, dtype=np.float64)
    if a.ndim != 1:
        raise ProtocolError(f"{where}: expected a 1-D array, got shape {a.shape}")
    if a.size > MAX_ARRAY:
        raise ProtocolError(f"{where}: array of {a.size} floats exceeds {MAX_ARRAY}")
    if a.size and not np.isfinite(a).all():
        raise ProtocolError(f"{where}: array holds non-finite values")
    out.append(_U32.pack(a.size))
    out.append(a.astype("<f8", copy=False).tobytes())


def _put(out: list[bytes], code: str, value, where: str) -> None:
    """The codes without a writer of their own (str, f64 and arr: _WRITERS)."""
    if code == "int":
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
            raise ProtocolError(f"{where}: expected int, got {value!r}")
        out.append(_I64.pack(int(value)))
    elif code == "bool":
        out.append(b"\x01" if bool(value) else b"\x00")
    elif code == "jobs":
        if len(value) > MAX_JOBS:
            raise ProtocolError(f"{where}: {len(value)} jobs exceeds {MAX_JOBS}")
        out.append(_U32.pack(len(value)))
        for i, job in enumerate(value):
            w = f"{where}[{i}]"
            if job.kind not in m.JOB_KINDS:
                raise ProtocolError(f"{w}.kind: unknown job kind {job.kind!r}")
            step = float(job.step)
            if not math.isfinite(step):
                raise ProtocolError(f"{w}.step: must be finite, got {step!r}")
            out.append(_JOB.pack(int(job.index), m.JOB_KINDS.index(job.kind), int(job.var), step))
            if job.x is None:
                out.append(b"\x00")
            else:
                out.append(b"\x01")
                _put_arr(out, job.x, f"{w}.x")
    elif code == "lease?":
        if value is None:
            out.append(_U32.pack(0))
        elif type(value) not in (m.Lease, m.NoWork):
            raise ProtocolError(f"{where}: expected Lease, NoWork or None, got {type(value).__name__}")
        else:
            b = encode(value)
            out.append(_U32.pack(len(b)))
            out.append(b)
    elif code in _NESTED:
        if len(value) > MAX_ITEMS:
            raise ProtocolError(f"{where}: {len(value)} items exceed {MAX_ITEMS}")
        out.append(_U32.pack(len(value)))
        for i, item in enumerate(value):
            if type(item) is not _NESTED[code]:
                raise ProtocolError(f"{where}[{i}]: expected {_NESTED[code].__name__}, got {type(item).__name__}")
            b = encode(item)
            out.append(_U32.pack(len(b)))
            out.append(b)
    else:  # pragma: no cover - schema typo
        raise AssertionError(code)


def _put_str(out: list[bytes], value, where: str, limit: int) -> None:
    if not isinstance(value, str):
        raise ProtocolError(f"{where}: expected str, got {type(value).__name__}")
    b = value.encode("utf-8")
    if len(b) > limit:
        raise ProtocolError(f"{where}: {len(b)} bytes exceeds the limit of {limit}")
    out.append(_U32.pack(len(b)))
    out.append(b)


def _put_f64(out: list[bytes], value, where: str, limit: int) -> None:
    v = float(value)
    if not math.isfinite(v):
        raise ProtocolError(f"{where}: must be finite, got {v!r}")
    out.append(_F64.pack(v))


def _generic_writer(code: str):
    def put(out: list[bytes], value, where: str, limit: int) -> None:
        _put(out, code, value, where)
    return put


#: the codes written by a function of their own (the rest by _put)
_WRITERS = {"str": _put_str, "f64": _put_f64,
            "arr": lambda out, value, where, limit: _put_arr(out, value, where)}
_ENCODE_PLAN = {cls: tuple((fname, _WRITERS.get(code) or _generic_writer(code), where, limit)
                           for fname, code, where, limit in plan) for cls, plan in _PLAN.items()}


def encode(msg) -> bytes:
    """The bytes of ``msg`` (one of protocol.messages.MESSAGE_TYPES)."""
    cls = type(msg)
    if cls not in TYPE_IDS:
        raise ProtocolError(f"cannot encode {cls.__name__}: not a protocol message")
    if msg.VERSION != m.VERSION:
        raise ProtocolError(f"{_name(cls)}.VERSION: is {msg.VERSION}, this codec speaks {m.VERSION}")
    out = [_HEADER.pack(MAGIC, m.VERSION, TYPE_IDS[cls])]
    for fname, put, where, limit in _ENCODE_PLAN[cls]:
        try:
            put(out, getattr(msg, fname), where, limit)
        except struct.error as exc:  # an int out of its wire range
            raise ProtocolError(f"{where}: {exc}") from None
    data = b"".join(out)
    if len(data) > MAX_MESSAGE:
        raise ProtocolError(f"{_name(cls)}: {len(data)} bytes exceeds the limit of {MAX_MESSAGE}")
    return data


def with_lease(ack_batch: bytes, lease: bytes) -> bytes:
    """An encoded AckBatch without a lease + an encoded Lease or NoWork -> the encoded AckBatch
    carrying it, without decoding and encoding the lease again (the job server has it encoded
    already; ``lease?`` is AckBatch's last field, so it is a splice of the last 4 bytes)."""
    if len(ack_batch) < _HEADER.size + 4 or _HEADER.unpack_from(ack_batch, 0)[2] != TYPE_IDS[m.AckBatch] \
            or ack_batch[-4:] != _U32.pack(0):
        raise ProtocolError("with_lease: not an encoded AckBatch without a lease")
    if len(lease) < _HEADER.size or _BY_ID.get(_HEADER.unpack_from(lease, 0)[2]) not in (m.Lease, m.NoWork):
        raise ProtocolError("with_lease: not an encoded Lease or NoWork")
    return ack_batch[:-4] + _U32.pack(len(lease)) + lease


# ----------------------------------------------------------------------------- decoding
class _Reader:
    def __init__(self, data: bytes, pos: int):
        self.data = data
        self.pos = pos

    def take(self, n: int, where: str) -> bytes:
        if n < 0 or self.pos + n > len(self.data):
            raise ProtocolError(f"{where}: truncated (need {n} bytes at offset {self.pos}, "
                                f"have {len(self.data) - self.pos})")
        b = self.data[self.pos:self.pos + n]
        self.pos += n
        return b

    def _need(self, n: int, where: str) -> None:
        if n < 0 or self.pos + n > len(self.data):
            raise ProtocolError(f"{where}: truncated (need {n} bytes at offset {self.pos}, "
                                f"have {len(self.data) - self.pos})")

    def unpack(self, st: struct.Struct, where: str):
        self._need(st.size, where)
        v = st.unpack_from(self.data, self.pos)
        self.pos += st.size
        return v

    def arr(self, where: str) -> np.ndarray:
        (count,) = self.unpack(_U32, where)
        if count > MAX_ARRAY:
            raise ProtocolError(f"{where}: array count {count} exceeds {MAX_ARRAY}")
        if count == 0:
            return np.empty(0, dtype=np.float64)
        self._need(8 * count, where)
        a = np.frombuffer(self.data, dtype="<f8", count=count, offset=self.pos).astype(np.float64)
        self.pos += 8 * count
        if not np.isfinite(a).all():
            raise ProtocolError(f"{where}: array holds non-finite values")
        return a

    def field(self, code: str, where: str, limit: int = MAX_STR):
        """The codes without a reader of their own (str, int, f64 and arr: _READERS)."""
        if code == "bool":
            b = self.take(1, where)[0]
            if b not in (0, 1):
                raise ProtocolError(f"{where}: bool byte must be 0 or 1, got {b}")
            return b == 1
        if code == "jobs":
            (count,) = self.unpack(_U32, where)
            if count > MAX_JOBS:
                raise ProtocolError(f"{where}: job count {count} exceeds {MAX_JOBS}")
            jobs = []
            for i in range(count):
                w = f"{where}[{i}]"
                index, kind, var, step = self.unpack(_JOB, w)
                if kind >= len(m.JOB_KINDS):
                    raise ProtocolError(f"{w}.kind: unknown job kind code {kind}")
                if not math.isfinite(step):
                    raise ProtocolError(f"{w}.step: must be finite, got {step!r}")
                has_x = self.take(1, f"{w}.x")[0]
                if has_x not in (0, 1):
                    raise ProtocolError(f"{w}.x: presence byte must be 0 or 1, got {has_x}")
                x = self.arr(f"{w}.x") if has_x else None
                jobs.append(m.Job(index=index, kind=m.JOB_KINDS[kind], var=var, step=step, x=x))
            return tuple(jobs)
        if code == "lease?":
            (n,) = self.unpack(_U32, where)
            if n == 0:
                return None
            raw = self.take(n, where)
            try:
                return decode(raw, (m.Lease, m.NoWork))
            except ProtocolError as exc:
                raise ProtocolError(f"{where}: {exc}") from None
        if code in _NESTED:
            (count,) = self.unpack(_U32, where)
            if count > MAX_ITEMS:
                raise ProtocolError(f"{where}: item count {count} exceeds {MAX_ITEMS}")
            items = []
            for i in range(count):
                if self.pos + 4 > len(self.data):
                    self.unpack(_U32, f"{where}[{i}]")  # raises: truncated
                (n,) = self.unpack(_U32, where)
                if n < 0 or self.pos + n > len(self.data):
                    self.take(n, f"{where}[{i}]")  # raises: truncated
                raw = self.take(n, where)
                try:
                    items.append(decode(raw, _NESTED[code]))
                except ProtocolError as exc:
                    raise ProtocolError(f"{where}[{i}]: {exc}") from None
            return tuple(items)
        raise AssertionError(code)  # pragma: no cover


def _read_str(r: _Reader, where: str, limit: int) -> str:
    data, pos = r.data, r.pos
    if pos + 4 > len(data):
        r._need(4, where)
    (n,) = _U32.unpack_from(data, pos)
    r.pos = pos = pos + 4
    if n > limit:
        raise ProtocolError(f"{where}: {n} bytes exceeds the limit of {limit}")
    if pos + n > len(data):
        r._need(n, where)
    r.pos = pos + n
    try:
        return data[pos:pos + n].decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ProtocolError(f"{where}: not valid utf-8 ({exc.reason})") from None


def _read_int(r: _Reader, where: str, limit: int) -> int:
    pos = r.pos
    if pos + 8 > len(r.data):
        r._need(8, where)
    r.pos = pos + 8
    return _I64.unpack_from(r.data, pos)[0]


def _read_f64(r: _Reader, where: str, limit: int) -> float:
    pos = r.pos
    if pos + 8 > len(r.data):
        r._need(8, where)
    r.pos = pos + 8
    (v,) = _F64.unpack_from(r.data, pos)
    if not math.isfinite(v):
        raise ProtocolError(f"{where}: must be finite, got {v!r}")
    return v


def _read_arr(r: _Reader, where: str, limit: int) -> np.ndarray:
    return r.arr(where)


#: the codes read by a function of their own (the rest by _Reader.field)
_READERS = {"str": _read_str, "int": _read_int, "f64": _read_f64, "arr": _read_arr}


def _generic_reader(code: str):
    def read(r: _Reader, where: str, limit: int):
        return r.field(code, where, limit)
    return read


_DECODE_PLAN = {cls: tuple((fname, _READERS.get(code) or _generic_reader(code), where, limit)
                           for fname, code, where, limit in plan) for cls, plan in _PLAN.items()}


def decode(data: bytes, expect: type | tuple[type, ...] | None = None):
    """The message in ``data``; ProtocolError (naming type and field) if malformed, or if it
    is not of the type(s) ``expect``."""
    if not isinstance(data, (bytes, bytearray)):
        raise ProtocolError(f"decode: expected bytes, got {type(data).__name__}")
    if len(data) > MAX_MESSAGE:
        raise ProtocolError(f"message of {len(data)} bytes exceeds the limit of {MAX_MESSAGE}")
    data = bytes(data)
    if len(data) < _HEADER.size:
        raise ProtocolError(f"header: truncated ({len(data)} bytes, need {_HEADER.size})")
    magic, version, type_id = _HEADER.unpack_from(data, 0)
    if magic != MAGIC:
        raise ProtocolError(f"header: bad magic {magic!r}, expected {MAGIC!r}")
    cls = _BY_ID.get(type_id)
    if cls is None:
        raise ProtocolError(f"header: unknown message type id {type_id}")
    if version != m.VERSION:
        raise ProtocolError(f"{_name(cls)}: protocol version {version}, this side speaks {m.VERSION}")
    if expect is not None:
        allowed = expect if isinstance(expect, tuple) else (expect,)
        if cls not in allowed:
            names = "|".join(c.__name__ for c in allowed)
            raise ProtocolError(f"header: got {_name(cls)}, expected {names}")
    r = _Reader(data, _HEADER.size)
    # The message is built the way its frozen dataclass __init__ would (every field of the
    # schema, no __post_init__: tests/unit/test_protocol.py holds both for every type), by
    # filling its __dict__: __init__'s object.__setattr__ per field was a fifth of a decode.
    msg = object.__new__(cls)
    fields = msg.__dict__
    for fname, read, where, limit in _DECODE_PLAN[cls]:
        fields[fname] = read(r, where, limit)
    fields["VERSION"] = version
    if r.pos != len(data):
        raise ProtocolError(f"{_name(cls)}: {len(data) - r.pos} trailing bytes after the last field")
    return msg
