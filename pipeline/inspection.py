"""Reading a motion log back: what ``mcap info`` shows, a motion summary, salvage and recovery.

:func:`inspect_mcap` never raises on a damaged file. It reads in two independent ways:

1. **Index check**: the summary section through the mcap reader (CRCs validated), the indexed message
   iteration, metadata and attachments. Any failure, or statistics that disagree with the data, marks
   the file damaged.
2. **Salvage scan** (what everything reported comes from): a linear walk over the records that
   decodes each chunk on its own (CRC checked) and skips a chunk it cannot decode; where the record
   framing itself breaks it resynchronises on the next chunk header (found by its compression-name
   field) and goes on. Schemas and channels come from the chunks and from the repeated copies in the
   summary section, so a lost first chunk does not orphan the later ones while the summary survives.

:func:`recover` writes a clean, indexed file of what the scan salvaged (plus a ``fourbar.salvage``
metadata record saying what was lost), all or nothing (:func:`~pipeline.paths.written_whole`, as the
plot). :func:`motion_summary` and :func:`plot_motion` work from the file's own contents only: the
``/fourbar/state`` messages and the ``fourbar.*`` metadata written by :mod:`pipeline.recording`. What
the run recorded (a target reached) and what the log shows are reported apart: a truncated log keeps
the metadata of the whole run but not the whole motion.
"""

from __future__ import annotations

import contextlib
import errno
import io
import json
import math
import os
import stat
import struct
import zlib
from collections import Counter
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.reader import SeekingReader
from mcap.records import (
    Attachment,
    Channel,
    Chunk,
    DataEnd,
    Footer,
    Header,
    Message,
    Metadata,
    Schema,
)
from mcap.stream_reader import breakup_chunk
from mcap.writer import CompressionType, Writer

from .errors import InputError
from .paths import written_whole
from .recording import CHUNK_SIZE, TOPIC_CLOSEST, TOPIC_DYNAMICS, TOPIC_STATE, TOPIC_TARGETS
from .report import dumps
from .se2 import Array, to_affine, wrap
from .trajectory import PINS

MAGIC = b"\x89MCAP0\r\n"
#: Bytes of the record header: opcode (1) + length (8).
RECORD_HEADER = 9
#: Offset from a chunk record's opcode to its compression-name length field (opcode, length, start,
#: end, uncompressed size, crc).
CHUNK_COMPRESSION_OFFSET = 1 + 8 + 8 + 8 + 8 + 4
#: Compressions whose chunk headers the scan can resynchronise on.
RESYNC_COMPRESSIONS = ("zstd", "lz4")
#: Largest believable uncompressed/compressed ratio of a chunk (guards against a corrupt size field
#: making the decompressor allocate gigabytes), plus a constant allowance.
MAX_CHUNK_RATIO = 1000
MAX_CHUNK_SLACK = 1 << 20
#: Record size limit for the index check (bytes).
RECORD_SIZE_LIMIT = 1 << 30
#: Records of the summary section and indexes (their content is not needed by the scan).
_INDEX_OPCODES = {Opcode.MESSAGE_INDEX, Opcode.CHUNK_INDEX, Opcode.ATTACHMENT_INDEX, Opcode.STATISTICS,
                  Opcode.METADATA_INDEX, Opcode.SUMMARY_OFFSET}

try:  # decompressor errors (both are mcap install requirements)
    from zstandard import ZstdError
except ImportError:  # pragma: no cover
    ZstdError = RuntimeError  # type: ignore[assignment,misc]

#: What reading damaged bytes can raise (lz4 raises RuntimeError; CRCValidationError is a ValueError).
READ_ERRORS = (McapError, struct.error, ValueError, EOFError, RuntimeError, OverflowError, MemoryError,
               KeyError, IndexError, ZstdError, UnicodeDecodeError)


# --- the salvage scan -------------------------------------------------------------------------------
@dataclass
class ChunkInfo:
    """One chunk met by the scan: file offset, compression, sizes, and whether it decoded."""

    offset: int
    compression: str
    compressed: int
    uncompressed: int
    start_ns: int
    end_ns: int
    ok: bool
    messages: int = 0
    error: str = ""


@dataclass
class Contents:
    """Everything the scan could read from a file, and what went wrong on the way.

    ``messages`` are ``(channel_id, log_time, publish_time, sequence, data)`` in file order.
    """

    path: Path
    size: int
    magic_ok: bool = False
    header: Header | None = None
    schemas: dict[int, Schema] = field(default_factory=dict)
    channels: dict[int, Channel] = field(default_factory=dict)
    messages: list[tuple[int, int, int, int, bytes]] = field(default_factory=list)
    metadata: list[Metadata] = field(default_factory=list)
    attachments: list[Attachment] = field(default_factory=list)
    chunks: list[ChunkInfo] = field(default_factory=list)
    data_end: bool = False
    footer: bool = False
    problems: list[str] = field(default_factory=list)
    skipped_bytes: int = 0

    @property
    def intact(self) -> bool:
        return not self.problems

    def metadata_dict(self) -> dict[str, dict[str, str]]:
        """Metadata records by name (a later record of the same name wins)."""
        return {m.name: dict(m.metadata) for m in self.metadata}

    def topic_messages(self, topic: str) -> list[tuple[int, int, int, int, bytes]]:
        ids = {cid for cid, ch in self.channels.items() if ch.topic == topic}
        return [m for m in self.messages if m[0] in ids]


def _chunk_candidates(data: bytes) -> list[int]:
    """Offsets that look like the start of a chunk record (opcode 0x06 before a known compression
    name at the right distance), ascending."""
    out = []
    for name in RESYNC_COMPRESSIONS:
        pat = struct.pack("<I", len(name)) + name.encode()
        i = data.find(pat)
        while i >= 0:
            start = i - CHUNK_COMPRESSION_OFFSET
            if start >= len(MAGIC) and data[start] == Opcode.CHUNK:
                out.append(start)
            i = data.find(pat, i + 1)
    return sorted(out)


def _read_record(opcode: int, body: bytes) -> tuple[Any, int]:
    """Parse one record body; returns the record (None for index/summary records) and bytes used."""
    s = ReadDataStream(io.BytesIO(body))
    readers: dict[int, Any] = {
        Opcode.HEADER: Header.read, Opcode.FOOTER: Footer.read, Opcode.SCHEMA: Schema.read,
        Opcode.CHANNEL: Channel.read, Opcode.CHUNK: Chunk.read, Opcode.METADATA: Metadata.read,
        Opcode.ATTACHMENT: Attachment.read, Opcode.DATA_END: DataEnd.read,
    }
    if opcode == Opcode.MESSAGE:
        return Message.read(s, len(body)), len(body)
    if opcode in readers:
        rec = readers[opcode](s)
        return rec, s.count
    return None, len(body)


def _decode_chunk(chunk: Chunk) -> list[Any]:
    limit = MAX_CHUNK_RATIO * len(chunk.data) + MAX_CHUNK_SLACK
    if chunk.uncompressed_size > limit:
        raise ValueError(f"implausible uncompressed size {chunk.uncompressed_size}")
    return breakup_chunk(chunk, validate_crc=True)


def scan(path: str | Path) -> Contents:
    """Salvage scan of an MCAP file (module doc). Never raises for damaged content; raises
    :class:`InputError` only if the file cannot be read at all."""
    p = Path(path)
    try:
        data = p.read_bytes()
    except OSError as e:
        raise InputError("FILE", f"cannot read {str(p)!r}: {e.strerror or e}") from None
    c = Contents(path=p, size=len(data))
    c.magic_ok = data[:len(MAGIC)] == MAGIC
    if not c.magic_ok:
        c.problems.append("the file does not start with the MCAP magic bytes"
                          + (" (it is empty)" if not data else ""))
    candidates = _chunk_candidates(data)
    pos, n = len(MAGIC), len(data)

    def resync(at: int, why: str) -> int:
        nxt = next((x for x in candidates if x > at), None)
        if nxt is None:
            c.problems.append(f"{why} at byte {at}; nothing after it could be read")
            c.skipped_bytes += n - at
            return n
        c.problems.append(f"{why} at byte {at}; skipped {nxt - at} bytes to the next chunk at byte {nxt}")
        c.skipped_bytes += nxt - at
        return nxt

    while pos < n:
        if pos + RECORD_HEADER > n:
            pos = resync(pos, "the file ends inside a record header (truncated)")
            continue
        opcode = data[pos]
        length = int.from_bytes(data[pos + 1:pos + RECORD_HEADER], "little")
        end = pos + RECORD_HEADER + length
        if opcode == 0 or opcode > max(Opcode):
            pos = resync(pos, f"unknown record type 0x{opcode:02x} (corrupt framing)")
            continue
        if opcode == Opcode.CHUNK:
            inner = _inner_chunk(data, pos)
            if inner is not None and inner[1] != end:
                # the record length disagrees with the chunk's own fields: trust those if the chunk
                # then decodes and passes its CRC
                if _take_chunk(c, inner[0], pos, keep_failure=False):
                    c.problems.append(f"the chunk at byte {pos} has a corrupt record length; it was read "
                                      "by its own size fields (CRC checked)")
                    pos = inner[1]
                    continue
                pos = resync(pos, "a chunk whose length fields disagree (corrupt framing)")
                continue
        if end > n:
            if opcode == Opcode.CHUNK:  # a chunk cut off: lost, and counted so
                c.chunks.append(_cut_chunk(data, pos))
            name = Opcode(opcode).name
            pos = resync(pos, f"{'an' if name[0] in 'AEIOU' else 'a'} {name} record runs past the end of the "
                         "file (truncated, or its length is corrupt)")
            continue
        try:
            rec, used = _read_record(opcode, data[pos + RECORD_HEADER:end])
        except READ_ERRORS as e:
            pos = resync(pos, f"an unreadable {Opcode(opcode).name} record ({type(e).__name__})")
            continue
        if isinstance(rec, Chunk):
            _take_chunk(c, rec, pos)
        elif isinstance(rec, Header):
            c.header = rec
        elif isinstance(rec, Schema):
            c.schemas.setdefault(rec.id, rec)
        elif isinstance(rec, Channel):
            c.channels.setdefault(rec.id, rec)
        elif isinstance(rec, Message):
            c.messages.append((rec.channel_id, rec.log_time, rec.publish_time, rec.sequence, rec.data))
        elif isinstance(rec, Metadata):
            c.metadata.append(rec)
        elif isinstance(rec, Attachment):
            _take_attachment(c, rec, data[pos + RECORD_HEADER:end])
        elif isinstance(rec, DataEnd):
            c.data_end = True
            if rec.data_section_crc != 0 and zlib.crc32(data[:pos]) != rec.data_section_crc:
                c.problems.append("the data section fails its CRC" + ("" if c.problems else
                                  " (damage outside the chunks' contents, e.g. in a message index)"))
        elif isinstance(rec, Footer):
            c.footer = True
            start = rec.summary_start if 0 < rec.summary_start <= pos else pos
            if rec.summary_crc != 0 and zlib.crc32(data[start:pos + RECORD_HEADER + 16]) != rec.summary_crc:
                c.problems.append("the summary section fails its CRC")
            pos = end
            break
        pos = end
    if c.header is None:
        c.problems.append("no header record could be read")
    if not c.data_end:
        c.problems.append("no data-end record: the file was not finished (or was truncated)")
    if not c.footer:
        c.problems.append("no footer: the summary and index are missing or unreadable")
    elif data[pos:pos + len(MAGIC)] != MAGIC:
        c.problems.append("the closing magic bytes are missing or damaged")
    lost = [ch for ch in c.chunks if not ch.ok]
    if lost:
        c.problems.append(f"{len(lost)} chunk(s) could not be decoded and were skipped")
    orphans = sum(1 for m in c.messages if m[0] not in c.channels)
    if orphans:
        c.problems.append(f"{orphans} message(s) belong to channels whose definition was lost")
    return c


def _cut_chunk(data: bytes, pos: int) -> ChunkInfo:
    """A chunk record at ``pos`` that runs past the end of the file: lost; its message times and
    compression from its opening fields where they survived (``0`` and ``"unknown"`` where not)."""
    head = pos + RECORD_HEADER
    start = end = 0
    compression = "unknown"
    with contextlib.suppress(struct.error, UnicodeDecodeError):
        start, end = struct.unpack_from("<QQ", data, head)
        size = struct.unpack_from("<I", data, head + 28)[0]
        if head + 32 + size <= len(data):
            compression = data[head + 32:head + 32 + size].decode("utf-8")
    return ChunkInfo(offset=pos, compression=compression, compressed=max(len(data) - head, 0), uncompressed=0,
                     start_ns=start, end_ns=end, ok=False, error="cut off by the end of the file")


def _inner_chunk(data: bytes, pos: int) -> tuple[Chunk, int] | None:
    """The chunk at ``pos`` read by its own size fields (ignoring the record length), and the offset
    where it ends; None if those fields do not fit in the file."""
    head = pos + RECORD_HEADER
    try:
        comp_len = struct.unpack_from("<I", data, head + 28)[0]
        data_len = struct.unpack_from("<Q", data, head + 32 + comp_len)[0]
    except struct.error:
        return None
    end = head + 40 + comp_len + data_len
    if comp_len > 64 or end > len(data):
        return None
    try:
        chunk, used = _read_record(Opcode.CHUNK, data[head:end])
    except READ_ERRORS:
        return None
    return chunk, head + used


def _take_chunk(c: Contents, chunk: Chunk, offset: int, keep_failure: bool = True) -> bool:
    """Decode a chunk into ``c``; a chunk that fails is recorded as lost (unless ``keep_failure`` is
    False). Returns whether it decoded."""
    info = ChunkInfo(offset=offset, compression=chunk.compression, compressed=len(chunk.data),
                     uncompressed=chunk.uncompressed_size, start_ns=chunk.message_start_time,
                     end_ns=chunk.message_end_time, ok=False)
    try:
        records = _decode_chunk(chunk)
    except READ_ERRORS as e:
        info.error = f"{type(e).__name__}: {e}"[:200]
        if keep_failure:
            c.chunks.append(info)
        return False
    c.chunks.append(info)
    info.ok = True
    for r in records:
        if isinstance(r, Schema):
            c.schemas.setdefault(r.id, r)
        elif isinstance(r, Channel):
            c.channels.setdefault(r.id, r)
        elif isinstance(r, Message):
            info.messages += 1
            c.messages.append((r.channel_id, r.log_time, r.publish_time, r.sequence, r.data))
    return True


def _take_attachment(c: Contents, a: Attachment, body: bytes) -> None:
    """Keep an attachment whose CRC (the record's last 4 bytes, over everything before) holds."""
    crc = int.from_bytes(body[-4:], "little") if len(body) >= 4 else -1
    if crc != 0 and zlib.crc32(body[:-4]) != crc:
        c.problems.append(f"attachment {a.name!r} fails its CRC and was dropped")
        return
    c.attachments.append(a)


# --- the index check --------------------------------------------------------------------------------
def check_index(path: Path, contents: Contents) -> tuple[dict[str, Any] | None, list[str]]:
    """Read the summary the way indexed readers do; returns the ``mcap info`` figures from it (or None)
    and the problems found (summary missing or unreadable, indexed reading failing, statistics that do
    not match the scanned data)."""
    problems: list[str] = []
    try:
        with open(path, "rb") as f:
            r = SeekingReader(f, validate_crcs=True, record_size_limit=RECORD_SIZE_LIMIT)
            summary = r.get_summary()
            if summary is None:
                return None, ["the file has no summary section (unindexed)"]
            st = summary.statistics
            info: dict[str, Any] = {
                "chunk_count": len(summary.chunk_indexes),
                "compression": dict(Counter(ci.compression or "none" for ci in summary.chunk_indexes)),
                "compressed_bytes": sum(ci.compressed_size for ci in summary.chunk_indexes),
                "uncompressed_bytes": sum(ci.uncompressed_size for ci in summary.chunk_indexes),
            }
            if st is not None:
                info.update(message_count=st.message_count, start_ns=st.message_start_time,
                            end_ns=st.message_end_time, channel_counts=dict(st.channel_message_counts))
            count = sum(1 for _ in r.iter_messages(log_time_order=False))
            n_meta = sum(1 for _ in r.iter_metadata())
            n_att = sum(1 for _ in r.iter_attachments())
    except (*READ_ERRORS, OSError) as e:  # OSError: a file too short to seek to its footer
        msg = str(e).splitlines()[0][:160] if str(e) else ""
        return None, [f"the summary/index cannot be used ({type(e).__name__}{': ' + msg if msg else ''})"]
    if st is not None and st.message_count != count:
        problems.append(f"statistics say {st.message_count} messages, the index reaches {count}")
    if count != len(contents.messages):
        problems.append(f"the index reaches {count} messages, the data holds {len(contents.messages)}")
    if n_meta != len(contents.metadata) or n_att != len(contents.attachments):
        problems.append("the metadata/attachment indexes disagree with the data")
    return info, problems


# --- the motion -------------------------------------------------------------------------------------
@dataclass
class TargetCheck:
    """One target: the run's recorded verdict and closest pose, the nearest logged pose recomputed, and
    whether the logged motion shows the verdict.

    ``reached`` is what the run recorded (it judged the whole simulation, dead-point extensions
    included); ``in_log`` is what the file shows: whether the recorded closest pose lies within
    ``log_tolerance`` of the logged motion (``log_distance``, measured as the run measured "reached":
    :func:`_distance_to_log`). None where it cannot be judged (no closest pose recorded).
    """

    index: int
    pose: list[float]
    reached: bool | None
    closest: list[float] | None
    nearest_step: int
    nearest_time: float
    nearest_pose: list[float]
    position_error: float
    angle_error_deg: float
    distance: float | None  # in the recorded metric, if the file has one
    log_distance: float | None = None  # closest pose to the logged motion (the metric, else position)
    log_tolerance: float | None = None
    log_tolerance_source: str | None = None  # "recorded" (the run's) or "logged step" (LOG_STEP_TOLERANCE)
    in_log: bool | None = None


@dataclass
class Motion:
    """Summary of the ``/fourbar/state`` messages (angles in radians unless named ``_deg``)."""

    steps: int
    undecodable: int
    time_range: list[float]
    crank_min: float
    crank_max: float
    crank_swept: float
    crank_turns: float
    max_gap: float
    max_gap_step: int
    targets: list[TargetCheck]
    target_source: str
    #: Targets recorded as reached whose closest pose the logged motion does not come near (in_log
    #: False): the log does not show what the metadata claims (a truncated or salvaged log, or a target
    #: reached in a dead-point extension, which is not logged).
    reached_not_in_log: list[int] = field(default_factory=list)


@dataclass
class StateSeries:
    """The decoded state messages as arrays: ``step (T,)`` int64, ``log_ns (T,)`` uint64 (an MCAP log
    time may exceed int64), ``crank (T,)``, ``pose (T, 3)``, ``gap (T,)``, ``joints (T, 3)``, ``time (T,)``;
    ``bad`` messages failed to decode."""

    step: np.ndarray
    log_ns: np.ndarray
    time: Array
    crank: Array
    joints: Array
    pose: Array
    gap: Array
    bad: int


#: The range of a step number (``int64`` arrays); a logged step outside it is a bad message.
INT64_MIN, INT64_MAX = -(2**63), 2**63 - 1


#: What decoding a logged message can raise (bad JSON, a missing field or a value of the wrong kind, an
#: integer beyond any float, nesting deeper than the parser's recursion limit).
DECODE_ERRORS = (ValueError, KeyError, TypeError, OverflowError, RecursionError)


def _no_constants(name: str) -> Any:
    raise ValueError(f"{name} is not valid JSON")


def _number(v: Any) -> float:
    """A JSON number as a finite float. A bool or a string (``"nan"``, ``"3"``) is not a number, and a
    non-finite value (``1e400``) is not one the schemas allow (JSON has no NaN or infinity)."""
    if isinstance(v, bool) or not isinstance(v, int | float):
        raise TypeError(f"{v!r} is not a number")
    x = float(v)  # OverflowError for an integer beyond any float
    if not math.isfinite(x):
        raise ValueError(f"{v!r} is not finite")
    return x


def _step(v: Any) -> int:
    """A JSON integer (``3`` or ``3.0``) in the range of ``int64``; a bool, a string or a fraction is
    not a step number."""
    if isinstance(v, float) and v.is_integer():
        v = int(v)
    if isinstance(v, bool) or not isinstance(v, int):
        raise TypeError(f"{v!r} is not an integer")
    if not INT64_MIN <= v <= INT64_MAX:
        raise OverflowError(f"step {v} is not a 64-bit integer")
    return v


def state_series(c: Contents) -> StateSeries:
    """The ``/fourbar/state`` messages in log-time order; a message that is not valid JSON (NaN
    included), lacks a field or has a field that is not a finite number (:func:`_number`) counts as
    ``bad``."""
    rows, bad = [], 0
    for _cid, log_ns, _pub, _seq, data in sorted(c.topic_messages(TOPIC_STATE), key=lambda m: m[1]):
        try:
            d = json.loads(data, parse_constant=_no_constants)
            ja, cp = d["joint_angles"], d["coupler_pose"]
            rows.append((_step(d["step"]), int(log_ns), _number(d["time"]), _number(d["crank_angle"]),
                         _number(ja["crank"]), _number(ja["coupler"]), _number(ja["follower"]),
                         _number(cp["x"]), _number(cp["y"]), _number(cp["theta"]), _number(d["gap"])))
        except DECODE_ERRORS:
            bad += 1
    a = np.array(rows, dtype=object).reshape(-1, 11)
    f = a[:, 2:].astype(float)
    return StateSeries(step=a[:, 0].astype(np.int64), log_ns=a[:, 1].astype(np.uint64), time=f[:, 0],
                       crank=f[:, 1], joints=f[:, 2:5], pose=f[:, 5:8], gap=f[:, 8], bad=bad)


def _json_field(meta: dict[str, dict[str, str]], record: str, key: str) -> Any:
    try:
        return json.loads(meta[record][key], parse_constant=_no_constants)
    except (KeyError, ValueError, TypeError, RecursionError):
        return None


def _poses_from_message(c: Contents, topic: str) -> Array | None:
    msgs = c.topic_messages(topic)
    if not msgs:
        return None
    try:
        d = json.loads(msgs[0][4], parse_constant=_no_constants)
        out = [[p["position"]["x"], p["position"]["y"],
                2.0 * math.atan2(p["orientation"]["z"], p["orientation"]["w"])] for p in d["poses"]]
        a = np.array(out, dtype=float).reshape(-1, 3)
    except (ValueError, KeyError, TypeError, OverflowError, RecursionError):
        return None
    a[:, 2] = wrap(a[:, 2])
    return a


def _poses_array(v: Any) -> Array | None:
    try:
        a = np.asarray(v, dtype=float)
    except (TypeError, ValueError, OverflowError):
        return None
    return a if a.ndim == 2 and a.shape[1] == 3 else None


#: Target × logged-pose pairs :func:`_nearest_poses` compares at once: its arrays (the metric's
#: ``(targets, T, 2, 3)`` differences the largest) stay within a few MB however many targets and steps
#: a file holds (all pairs at once could be many GB).
NEAREST_BLOCK = 1 << 16


def _nearest_poses(pose: Array, targets: Array, G: Array | None
                   ) -> tuple[np.ndarray, Array, Array, Array | None]:
    """For each target the index of the nearest logged pose (in the metric ``G`` if given, else by
    position), and the position error, the angle error (rad) and the metric distance (None without
    ``G``) to it. The targets are taken a block at a time (:data:`NEAREST_BLOCK` pairs), each row
    computed exactly as over all targets at once."""
    n = len(targets)
    best, dpos, dang, dist = np.zeros(n, dtype=np.intp), np.zeros(n), np.zeros(n), np.zeros(n)
    if G is not None:
        affine, target_affine = to_affine(pose), to_affine(targets)
    rows = max(1, NEAREST_BLOCK // max(len(pose), 1))
    for lo in range(0, n, rows):
        hi = min(lo + rows, n)
        tg, r = targets[lo:hi], np.arange(hi - lo)
        with np.errstate(over="ignore", invalid="ignore"):  # (poses near ±1e308 differ by infinity)
            p = np.hypot(pose[None, :, 0] - tg[:, None, 0], pose[None, :, 1] - tg[:, None, 1])
            if G is None:
                k = np.argmin(p, axis=1)
            else:
                D = affine[None] - target_affine[lo:hi, None]  # (rows, T, 2, 3)
                d = np.sqrt(np.maximum(np.einsum("ntij,jk,ntik->nt", D, G, D), 0.0))
                k = np.argmin(d, axis=1)
                dist[lo:hi] = d[r, k]
        best[lo:hi], dpos[lo:hi] = k, p[r, k]
        dang[lo:hi] = np.abs(wrap(pose[k, 2] - tg[:, 2]))
    return best, dpos, dang, None if G is None else dist


#: The metric of a file without a usable recorded one, for :func:`_distance_to_log`: position only
#: (``tr(D G Dᵀ)`` of an affine difference ``D`` is then the squared translation).
POSITION_G = np.diag([0.0, 0.0, 1.0])
#: Source of the tolerance of :attr:`TargetCheck.in_log` when the file records none (a log written
#: before ``reach_tolerance`` was recorded, or without a metric): one step of the logged motion, its
#: longest segment. A closest pose farther than that from the logged polyline is not on the logged
#: motion at the log's own resolution. Looser than a run's tolerance (which such a file does not hold):
#: it tells a log that lost the stretch of a target from one that holds it, not a near miss.
LOG_STEP_TOLERANCE = "logged step"


def _metric_points(pose: Array, G: Array) -> Array:
    """Poses ``(T, 3)`` as points ``(T, 6)`` where the metric ``G`` is Euclidean: the affine matrix
    ``X`` times a factor ``F`` of ``G`` (``F Fᵀ = G``), so ``‖(X − Y) F‖ = √tr((X − Y) G (X − Y)ᵀ)``, and
    a straight segment between two points is the one between the affine matrices."""
    with np.errstate(all="ignore"):  # a huge recorded metric overflows: non-finite, then not judged
        w, V = np.linalg.eigh(0.5 * G + 0.5 * G.T)
        F = V * np.sqrt(np.maximum(w, 0.0))
        return (to_affine(pose) @ F).reshape(len(pose), 6)


def _distance_to_log(points: Array, step: np.ndarray, targets: Array) -> tuple[Array, float]:
    """Distance from each target point ``(n, D)`` to the logged motion through ``points (T, D)`` (in
    log-time order): the polyline joining consecutive steps, as the run measured "reached" (a logged
    step lies up to half a segment from a pose the motion passes through). Two logged poses are joined
    only if their steps are consecutive, so no segment crosses a stretch the file lost. Targets are
    taken a block at a time (:data:`NEAREST_BLOCK` pairs). Also returns the longest segment."""
    out = np.zeros(len(targets))
    rows = max(1, NEAREST_BLOCK // max(len(points), 1))
    with np.errstate(all="ignore"):  # (as in _metric_points)
        D = np.zeros_like(points)
        joined = np.diff(step) == 1
        D[:-1][joined] = np.diff(points, axis=0)[joined]
        dd = (D * D).sum(-1)
        for lo in range(0, len(targets), rows):
            rel = targets[lo:lo + rows, None, :] - points[None]  # (rows, T, D)
            u = np.divide((rel * D).sum(-1), dd, out=np.zeros(rel.shape[:2]), where=dd > 0)
            t = np.clip(u, 0.0, 1.0)[..., None]
            out[lo:lo + rows] = np.linalg.norm(rel - t * D, axis=-1).min(axis=1)
        longest = float(np.sqrt(dd.max())) if len(dd) else 0.0
    return out, longest


def _tolerances(v: Any, n: int) -> list[float | None]:
    """The recorded reach tolerance of each of ``n`` targets; None where there is none (a ``null``, or
    anything but a finite number ≥ 0) or the record is not a list of ``n``."""
    if not isinstance(v, list) or len(v) != n:
        return [None] * n
    out: list[float | None] = []
    for x in v:
        try:
            t = _number(x)
        except DECODE_ERRORS:
            t = -1.0
        out.append(t if t >= 0 else None)
    return out


def motion_summary(c: Contents) -> Motion | None:
    """The motion from the file alone: crank range, largest loop gap, and per target the recorded
    verdict, the nearest logged coupler pose (in the recorded metric if any, else by position) and
    whether the logged motion comes within the reach tolerance of its recorded closest pose
    (:class:`TargetCheck`; the run's ``reach_tolerance`` if recorded with a metric, else
    :data:`LOG_STEP_TOLERANCE`). None if no state message could be read."""
    s = state_series(c)
    if len(s.step) == 0:
        return None
    meta = c.metadata_dict()
    targets = _poses_array(_json_field(meta, "fourbar.targets", "poses"))
    source = "metadata fourbar.targets"
    if targets is None:
        targets, source = _poses_from_message(c, TOPIC_TARGETS), f"message {TOPIC_TARGETS}"
    if targets is None:
        targets, source = np.zeros((0, 3)), "none in the file"
    closest = _poses_array(_json_field(meta, "fourbar.targets", "closest"))
    if closest is None:
        closest = _poses_from_message(c, TOPIC_CLOSEST)
    reached = _json_field(meta, "fourbar.targets", "reached")
    G = _json_field(meta, "fourbar.targets", "metric_G")
    try:
        G = np.asarray(G, dtype=float) if G is not None and np.shape(G) == (3, 3) else None
    except (TypeError, ValueError, OverflowError):  # a recorded metric of the wrong kind: not used
        G = None

    checks = []
    best, dpos, dang, dist = _nearest_poses(s.pose, targets, G)
    metric_ok = G is not None and bool(np.all(np.isfinite(G)))
    log_G = G if metric_ok else POSITION_G
    recorded_tol = _tolerances(_json_field(meta, "fourbar.targets", "reach_tolerance") if metric_ok
                               else None, len(targets))  # (in the metric's units)
    n_closest = 0 if closest is None else min(len(closest), len(targets))
    log_d, step_len = _distance_to_log(_metric_points(s.pose, log_G), s.step,
                                       _metric_points(closest[:n_closest], log_G)) \
        if closest is not None else (np.zeros(0), 0.0)
    for j, k in enumerate(best.tolist()):
        r = reached[j] if isinstance(reached, list) and j < len(reached) else None
        ld = float(log_d[j]) if j < n_closest and math.isfinite(log_d[j]) else None
        rt = recorded_tol[j]
        tol, tol_source = (None, None) if ld is None else \
            (step_len, LOG_STEP_TOLERANCE) if rt is None else (rt, "recorded")
        checks.append(TargetCheck(
            index=j, pose=targets[j].tolist(), reached=None if r is None else bool(r),
            closest=closest[j].tolist() if closest is not None and j < len(closest) else None,
            nearest_step=int(s.step[k]), nearest_time=float(s.log_ns[k]) * 1e-9,
            nearest_pose=s.pose[k].tolist(), position_error=float(dpos[j]),
            angle_error_deg=float(np.degrees(dang[j])), distance=None if dist is None else float(dist[j]),
            log_distance=ld, log_tolerance=tol, log_tolerance_source=tol_source,
            in_log=None if ld is None or tol is None or not math.isfinite(tol) else ld <= tol))
    unwrapped = np.unwrap(s.crank)
    swept = float(np.sum(np.abs(np.diff(unwrapped)))) if len(unwrapped) > 1 else 0.0
    kmax = int(np.argmax(s.gap))
    return Motion(steps=len(s.step), undecodable=s.bad,
                  time_range=[float(s.log_ns[0]) * 1e-9, float(s.log_ns[-1]) * 1e-9],
                  crank_min=float(np.min(s.crank)), crank_max=float(np.max(s.crank)), crank_swept=swept,
                  crank_turns=float((unwrapped[-1] - unwrapped[0]) / (2 * np.pi)),
                  max_gap=float(s.gap[kmax]), max_gap_step=int(s.step[kmax]), targets=checks,
                  target_source=source,
                  reached_not_in_log=[t.index for t in checks if t.reached and t.in_log is False])


def dynamics_summary(c: Contents) -> dict[str, Any] | None:
    """Summary of the ``/fourbar/dynamics`` messages (a file with dynamics, :mod:`pipeline.recording`):
    ``steps``, ``undecodable``, ``time_range`` (s, the dynamics sweep's own clock), the peak
    ``|torque|`` (N·m) and ``|power|`` (W) with the crank angle of each (deg, wrapped), the RMS torque
    and the peak load per pin (N). ``None`` without such messages."""
    rows, bad = [], 0
    for _cid, log_ns, _pub, _seq, data in sorted(c.topic_messages(TOPIC_DYNAMICS), key=lambda m: m[1]):
        try:
            m = json.loads(data, parse_constant=_no_constants)
            rows.append((log_ns, _number(m["crank_angle"]), _number(m["torque"]), _number(m["power"]),
                         [_number(m["pins"][p]["norm"]) for p in PINS]))
        except DECODE_ERRORS:
            bad += 1
    if not rows:
        return None
    t = np.array([r[0] for r in rows], dtype=float) * 1e-9
    phi = np.degrees(wrap(np.array([r[1] for r in rows])))
    tau, power = np.array([r[2] for r in rows]), np.array([r[3] for r in rows])
    pins = np.array([r[4] for r in rows])
    kt, kp = int(np.argmax(np.abs(tau))), int(np.argmax(np.abs(power)))
    return {"steps": len(rows), "undecodable": bad, "time_range": [float(t[0]), float(t[-1])],
            "torque_peak_Nm": float(tau[kt]), "torque_peak_crank_angle_deg": float(phi[kt]),
            "torque_rms_Nm": float(np.sqrt(np.mean(tau**2))), "power_peak_W": float(power[kp]),
            "power_peak_crank_angle_deg": float(phi[kp]),
            "pin_peak_N": dict(zip(PINS, np.max(pins, axis=0).tolist(), strict=True))}


# --- the report ------------------------------------------------------------------------------------
#: Name of the metadata record :func:`recover` writes.
SALVAGE_RECORD = "fourbar.salvage"
#: The fields of a salvage record that are counts (the rest are text, ``problems`` a JSON list).
SALVAGE_COUNTS = ("messages", "dropped_messages", "lost_chunks")


@dataclass
class Inspection:
    """What ``fourbar inspect`` reports. ``intact`` is False for any damage (``problems`` says what);
    every other figure describes what could still be read. ``status`` is ``"damaged"``, ``"recovered"``
    (an intact file :func:`recover` wrote from a damaged one: ``salvage`` is its salvage record, what
    the original lost) or ``"intact"``."""

    path: str
    size: int
    intact: bool
    status: str
    salvage: dict[str, Any] | None
    problems: list[str]
    library: str | None
    profile: str | None
    message_count: int
    start_ns: int | None
    end_ns: int | None
    channels: list[dict[str, Any]]
    schemas: list[dict[str, Any]]
    chunks: dict[str, Any]
    metadata: dict[str, list[str]]
    attachments: list[dict[str, Any]]
    motion: Motion | None
    index: dict[str, Any] | None
    dynamics: dict[str, Any] | None = None

    def to_json(self) -> dict[str, Any]:
        return asdict(self)

    def messages_on(self, topic: str) -> int:
        """How many messages the file holds on ``topic`` (decodable or not)."""
        return sum(ch["messages"] for ch in self.channels if ch["topic"] == topic)

    def no_dynamics(self) -> str | None:
        """Why there is no dynamics summary although the file has ``/fourbar/dynamics`` messages (none
        of them decodes); None if it has none (a log without dynamics) or a summary."""
        n = self.messages_on(TOPIC_DYNAMICS)
        return f"none of the {n} {TOPIC_DYNAMICS} messages decodes as fourbar.Dynamics JSON" \
            if n and self.dynamics is None else None

    def no_motion(self) -> str:
        """Why there is no motion summary (when ``motion`` is None): no ``/fourbar/state`` message at
        all, or that many that do not decode."""
        n = self.messages_on(TOPIC_STATE)
        return (f"none of the {n} {TOPIC_STATE} messages decodes as fourbar.State JSON" if n else
                f"the file holds no {TOPIC_STATE} messages")


def salvage_record(c: Contents) -> dict[str, Any] | None:
    """The file's ``fourbar.salvage`` record (:func:`recover`), counts as integers and ``problems`` as
    a list where they decode (else kept as the text recorded); None if it has none."""
    rec: dict[str, Any] | None = c.metadata_dict().get(SALVAGE_RECORD)
    if rec is None:
        return None
    for key in SALVAGE_COUNTS:
        try:
            rec[key] = int(rec[key])
        except (KeyError, ValueError):
            pass
    problems = _json_field({SALVAGE_RECORD: rec}, SALVAGE_RECORD, "problems")
    if isinstance(problems, list):
        rec["problems"] = problems
    return rec


#: What a path that is not a regular file is instead (by its ``stat`` file type).
FILE_KINDS = {stat.S_IFDIR: "a directory", stat.S_IFIFO: "a fifo", stat.S_IFCHR: "a character device",
              stat.S_IFBLK: "a block device", stat.S_IFSOCK: "a socket"}


def input_file(path: str | Path) -> Path:
    """``path`` if it is a regular file once symlinks are followed; else :class:`InputError` naming
    FILE: an empty path, one that does not exist or cannot be resolved (a symlink loop), and anything
    but a regular file (a device such as ``/dev/zero`` reads without end, a fifo blocks)."""
    if not os.fspath(path):
        raise InputError("FILE", "the path is empty; give an .mcap file")
    p = Path(path)
    try:
        mode = p.stat().st_mode
    except FileNotFoundError:
        why = " (a symlink to a missing file)" if p.is_symlink() else ""
        raise InputError("FILE", f"{str(p)!r} does not exist{why}") from None
    except OSError as e:
        if e.errno == errno.ELOOP:
            raise InputError("FILE", f"{str(p)!r} is a symlink loop; it cannot be resolved") from None
        raise InputError("FILE", f"cannot read {str(p)!r}: {e.strerror or e}") from None
    except ValueError:  # a NUL byte
        raise InputError("FILE", f"{str(p)!r} is not a valid path") from None
    if not stat.S_ISREG(mode):
        kind = FILE_KINDS.get(stat.S_IFMT(mode), "not a regular file")
        raise InputError("FILE", f"{str(p)!r} is {kind}; give a regular .mcap file")
    return p


def inspect_mcap(path: str | Path) -> tuple[Inspection, Contents]:
    """Inspect an MCAP file (module doc); returns the report and the salvaged contents."""
    p = input_file(path)
    c = scan(p)
    index, index_problems = check_index(p, c) if c.magic_ok else (None, [])
    problems = list(c.problems)
    if not c.problems:  # index trouble is news only when the data itself is clean
        problems += index_problems
    counts = Counter(m[0] for m in c.messages)
    times: dict[int, list[int]] = {}
    for cid, t, *_ in c.messages:
        lo_hi = times.setdefault(cid, [t, t])
        lo_hi[0], lo_hi[1] = min(lo_hi[0], t), max(lo_hi[1], t)
    channels = []
    for cid in sorted(set(c.channels) | set(counts)):
        ch = c.channels.get(cid)
        sc = c.schemas.get(ch.schema_id) if ch else None
        span = times.get(cid)
        first, last = (span[0], span[1]) if span else (None, None)
        n = counts.get(cid, 0)
        hz = (n - 1) / ((span[1] - span[0]) * 1e-9) if span and n > 1 and span[1] != span[0] else None
        channels.append({"id": cid, "topic": ch.topic if ch else None, "messages": n,
                         "schema": sc.name if sc else None, "message_encoding": ch.message_encoding if ch
                         else None, "first_ns": first, "last_ns": last, "hz": hz})
    all_t = [t for _c, t, *_ in c.messages]
    comp = Counter(ch.compression or "none" for ch in c.chunks)
    chunks = {"count": len(c.chunks), "lost": sum(1 for ch in c.chunks if not ch.ok),
              "compression": dict(comp), "compressed_bytes": sum(ch.compressed for ch in c.chunks),
              "uncompressed_bytes": sum(ch.uncompressed for ch in c.chunks if ch.ok)}
    salvage = salvage_record(c)
    status = "damaged" if problems else "intact" if salvage is None else "recovered"
    rep = Inspection(
        path=str(p), size=c.size, intact=not problems, status=status, salvage=salvage, problems=problems,
        library=c.header.library if c.header else None, profile=c.header.profile if c.header else None,
        message_count=len(c.messages), start_ns=min(all_t) if all_t else None,
        end_ns=max(all_t) if all_t else None, channels=channels,
        schemas=[{"id": s.id, "name": s.name, "encoding": s.encoding, "bytes": len(s.data)}
                 for s in sorted(c.schemas.values(), key=lambda s: s.id)],
        chunks=chunks,
        metadata={m.name: sorted(m.metadata) for m in c.metadata},
        attachments=[{"name": a.name, "media_type": a.media_type, "bytes": len(a.data),
                      "log_time": a.log_time} for a in c.attachments],
        motion=motion_summary(c), index=index, dynamics=dynamics_summary(c))
    return rep, c


def format_report(rep: Inspection) -> str:
    """The human-readable report (what ``mcap info`` prints, then the motion)."""
    def t(ns: int | None) -> str:
        return "—" if ns is None else f"{ns * 1e-9:.6f} s"

    comp = ", ".join(f"{k}: {v}" for k, v in rep.chunks["compression"].items())
    lines = [f"file:        {rep.path} ({rep.size} bytes)",
             f"status:      {STATUS_TEXT[rep.status]}"]
    lines += [f"  problem:   {q}" for q in rep.problems]
    sv = rep.salvage
    if sv is not None:
        lines.append(f"  salvaged:  from {sv.get('source', '?')}: {sv.get('messages', '?')} messages kept, "
                     f"{sv.get('dropped_messages', '?')} dropped, {sv.get('lost_chunks', '?')} chunk(s) lost")
        lost = sv.get("problems")
        lines += [f"  original:  {q}" for q in (lost if isinstance(lost, list) else [lost] if lost else [])]
    lines += [f"library:     {'—' if rep.library is None else rep.library}",
              f"profile:     {'—' if rep.profile is None else repr(rep.profile)}",
              f"messages:    {rep.message_count}",
              f"time range:  {t(rep.start_ns)} .. {t(rep.end_ns)}"
              + ("" if rep.start_ns is None or rep.end_ns is None
                 else f" (duration {t(rep.end_ns - rep.start_ns)})"),
              f"chunks:      {rep.chunks['count']} ({comp})"
              f", {rep.chunks['compressed_bytes']} bytes compressed, {rep.chunks['uncompressed_bytes']} "
              f"uncompressed" + (f", {rep.chunks['lost']} lost" if rep.chunks["lost"] else ""),
              f"schemas:     {len(rep.schemas)}"]
    lines += [f"  ({s['id']}) {s['name']} [{s['encoding']}]" for s in rep.schemas]
    lines.append(f"channels:    {len(rep.channels)}")
    for ch in rep.channels:
        hz = f"{ch['hz']:.4g} Hz" if ch["hz"] else ""
        lines.append(f"  ({ch['id']}) {str(ch['topic']):<18} {ch['messages']:>7} msgs  {hz:>10}  "
                     f"{ch['schema']} [{ch['message_encoding']}]")
    lines.append(f"metadata:    {len(rep.metadata)}")
    lines += [f"  {name}: {', '.join(keys)}" for name, keys in rep.metadata.items()]
    lines.append(f"attachments: {len(rep.attachments)}")
    lines += [f"  {a['name']} ({a['media_type']}, {a['bytes']} bytes)" for a in rep.attachments]
    dyn = rep.dynamics
    if dyn is not None:
        pins = ", ".join(f"{k} {v:.4g}" for k, v in dyn["pin_peak_N"].items())
        t0, t1 = dyn["time_range"]
        lines += [f"dynamics:    {dyn['steps']} steps, {t0:.6g} .. {t1:.6g} s"
                  + (f" ({dyn['undecodable']} undecodable)" if dyn["undecodable"] else ""),
                  f"  torque:    peak {dyn['torque_peak_Nm']:.4g} N·m at crank "
                  f"{dyn['torque_peak_crank_angle_deg']:.2f}°, RMS {dyn['torque_rms_Nm']:.4g} N·m; "
                  f"peak power {dyn['power_peak_W']:.4g} W",
                  f"  pin loads: peak {pins} N"]
    elif why := rep.no_dynamics():
        lines.append(f"dynamics:    none ({why})")
    m = rep.motion
    if m is None:
        lines.append(f"motion:      none ({rep.no_motion()})")
        return "\n".join(lines)
    lines += [f"motion:      {m.steps} steps, {m.time_range[0]:.6g} .. {m.time_range[1]:.6g} s"
              + (f" ({m.undecodable} undecodable)" if m.undecodable else ""),
              f"  crank:     {math.degrees(m.crank_min):.3f}° .. {math.degrees(m.crank_max):.3f}°, swept "
              f"{math.degrees(m.crank_swept):.3f}° (net {m.crank_turns:.4g} turns)",
              f"  max gap:   {m.max_gap:.3e} at step {m.max_gap_step}",
              f"  targets:   {len(m.targets)} (from {m.target_source})"]
    partial = rep.status != "intact"  # the log is what survived of a damaged one
    if m.reached_not_in_log:
        lines.append(f"  NOT SHOWN: {len(m.reached_not_in_log)} target(s) recorded as reached are not within "
                     + ("the part of the log that survived" if partial else "the logged motion")
                     + f": {', '.join(map(str, m.reached_not_in_log))}")
    for tc in m.targets:
        dist = "" if tc.distance is None else f", metric distance {tc.distance:.3e}"
        lines.append(f"    [{tc.index}] {_log_verdict(tc, partial)}; nearest logged pose at step "
                     f"{tc.nearest_step} (t = {tc.nearest_time:.6g} s): position error "
                     f"{tc.position_error:.3e}, angle error {tc.angle_error_deg:.3f}°{dist}")
    return "\n".join(lines)


#: The ``status:`` line of the text report, by :attr:`Inspection.status`.
STATUS_TEXT = {"intact": "intact", "damaged": "DAMAGED",
               "recovered": f"intact, RECOVERED from a damaged log (what survived of it; {SALVAGE_RECORD})"}


def _log_verdict(tc: TargetCheck, partial: bool) -> str:
    """What the run recorded for a target and, separately, what the log shows (``partial``: the log
    is what survived of a damaged one)."""
    recorded = {True: "recorded as reached", False: "recorded as NOT reached",
                None: "no verdict recorded"}[tc.reached]
    if tc.log_distance is None:
        return f"{recorded}; the log cannot show it (no closest pose recorded)"
    tol = "—" if tc.log_tolerance is None else f"{tc.log_tolerance:.3e}"
    measured = (f"its closest pose is {tc.log_distance:.3e} from the logged motion "
                f"(tolerance {tol}, {tc.log_tolerance_source})")
    if tc.reached and tc.in_log is False:
        where = "the part of the log that survived" if partial else "the logged motion (which holds no " \
            "dead-point extension)"
        return f"{recorded}; NOT within {where}: {measured}"
    if tc.in_log:
        return f"{recorded}; the log shows it: {measured}"
    return f"{recorded}; {measured}"


# --- recovery and plot -----------------------------------------------------------------------------
def recover(c: Contents, out: str | Path) -> int:
    """Write what the scan salvaged as a clean, indexed MCAP file (messages in log-time order; messages
    of unknown channels dropped) with a ``fourbar.salvage`` metadata record. The file appears whole or
    not at all (a full disk or an interrupt leaves no truncated file that would then read as damaged).
    Returns the number of messages written."""
    out = Path(out)
    if out.resolve() == c.path.resolve():
        raise InputError("--recover", "must name a new file, not the damaged input")
    written = 0
    with written_whole(out) as fh:
        w = Writer(fh, chunk_size=CHUNK_SIZE, compression=CompressionType.ZSTD)
        lib = c.header.library if c.header else "unknown"
        w.start(profile=c.header.profile if c.header else "", library=lib)
        sid = {old: w.register_schema(s.name, s.encoding, s.data) for old, s in sorted(c.schemas.items())}
        cid = {}
        for old, ch in sorted(c.channels.items()):
            cid[old] = w.register_channel(ch.topic, ch.message_encoding, sid.get(ch.schema_id, 0),
                                          dict(ch.metadata))
        for m in sorted(c.messages, key=lambda m: m[1]):
            if m[0] in cid:
                w.add_message(cid[m[0]], log_time=m[1], data=m[4], publish_time=m[2], sequence=m[3])
                written += 1
        for md in c.metadata:
            w.add_metadata(md.name, dict(md.metadata))
        for a in c.attachments:
            w.add_attachment(a.create_time, a.log_time, a.name, a.media_type, a.data)
        w.add_metadata(SALVAGE_RECORD, {
            "source": c.path.name, "messages": str(written),
            "dropped_messages": str(len(c.messages) - written),
            "lost_chunks": str(sum(1 for ch in c.chunks if not ch.ok)),
            "problems": dumps(c.problems, compact=True)})
        w.finish()
    return written


#: ``--plot`` draws coordinates up to this size (beyond it matplotlib's axis limits overflow to
#: infinity, and it refuses to draw); what lies beyond is left out and named.
PLOT_LIMIT = 1e150


def _drawable(xy: Any) -> bool:
    v = np.asarray(xy, dtype=float)
    return bool(np.all(np.isfinite(v)) and np.all(np.abs(v) <= PLOT_LIMIT))


def plot_motion(c: Contents, out: str | Path) -> None:
    """Crank angle against time, and the coupler path with the targets (and the recorded closest
    poses), from the file's contents only; written as a PNG to ``out``, whole or not at all."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    s = state_series(c)
    m = motion_summary(c)
    targets = [tc for tc in m.targets if _drawable(tc.pose[:2])] if m is not None else []
    off_chart = [tc.index for tc in m.targets if not _drawable(tc.pose[:2])] if m is not None else []
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(11, 4.5))
    try:
        t = s.log_ns * 1e-9
        crank = np.degrees(s.crank)
        ax1.plot(t, np.where(np.abs(crank) <= PLOT_LIMIT, crank, np.nan), lw=1.2)
        ax1.set_xlabel("simulation time [s]")
        ax1.set_ylabel("crank angle [°]")
        ax1.set_title("crank angle")
        ax1.grid(alpha=0.3)
        path = np.where(np.all(np.abs(s.pose[:, :2]) <= PLOT_LIMIT, axis=1)[:, None], s.pose[:, :2], np.nan)
        ax2.plot(path[:, 0], path[:, 1], lw=1.2, label="coupler path (logged)")
        if targets:
            tg = np.array([tc.pose for tc in targets])
            span = np.nanmax(path, axis=0) - np.nanmin(path, axis=0) if np.any(np.isfinite(path)) else None
            scale = 0.08 * max(float(np.max(span)) if span is not None else 1.0, 1e-9)
            ax2.quiver(tg[:, 0], tg[:, 1], np.cos(tg[:, 2]), np.sin(tg[:, 2]), color="k", angles="xy",
                       scale_units="xy", scale=1.0 / scale, width=0.004)
            colors = ["tab:green" if tc.reached else "tab:red" if tc.reached is False else "k"
                      for tc in targets]
            ax2.scatter(tg[:, 0], tg[:, 1], c=colors, marker="o", zorder=3,
                        label="targets (green: reached, red: not, black: no verdict)")
            recorded = [tc.closest for tc in targets if tc.closest is not None and _drawable(tc.closest[:2])]
            if recorded:
                cl = np.array(recorded)
                ax2.scatter(cl[:, 0], cl[:, 1], marker="x", color="tab:orange", zorder=4,
                            label="closest poses (recorded)")
            for tc in targets:
                ax2.annotate(str(tc.index), tc.pose[:2], textcoords="offset points", xytext=(4, 4),
                             fontsize=8)
        ax2.set_aspect("equal", adjustable="datalim")
        ax2.set_xlabel("x")
        ax2.set_ylabel("y")
        if off_chart:
            listed = ", ".join(map(str, off_chart[:8])) + (", …" if len(off_chart) > 8 else "")
            ax2.set_title(f"coupler path and targets\n(not drawn, non-finite or beyond ±{PLOT_LIMIT:.0e}: "
                          f"target{'s' if len(off_chart) > 1 else ''} {listed})", fontsize=10)
        else:
            ax2.set_title("coupler path and targets")
        ax2.grid(alpha=0.3)
        ax2.legend(fontsize=8, loc="best")
        fig.tight_layout()
        with written_whole(out) as fh:
            fig.savefig(fh, dpi=110, format="png")
    finally:
        plt.close(fig)
