"""``mvg-ros repair BROKEN_BAG OUT_BAG``: recover the messages of an MCAP that was cut short or damaged.

A recording killed by ``kill -9``, a power loss or a full disk ends without the MCAP summary and
footer (and its rosbag2 directory without ``metadata.yaml``), so index-based readers (rosbags,
``ros2 bag``) cannot open it. This module reads the file as a stream of records, as the Go CLI's
``mcap recover`` does, and writes every message it can prove intact into a new rosbag2 directory
(:class:`mvg_ros.bag.io.BagWriter`, with ``metadata.yaml``):

- every complete chunk (schemas, channels and messages; chunks are ``''``, ``zstd`` or ``lz4``);
- the complete message records at the start of a torn last chunk (uncompressed, or a zstd frame
  decoded as far as its bytes go);
- messages written outside chunks;
- in a damaged chunk (a record that runs past the chunk's end), the records before the damage and,
  through the chunk's message index when it follows the chunk, the messages after it;
- after a damaged record header (bytes overwritten at the chunk boundary) the scan resumes at the
  next chunk header, found by its layout (time range, compression name and sizes that agree).

Each message is checked by decoding its CDR (rosbags' Jazzy types): bytes that do not decode are
counted as damaged, never written. Pixel bytes overwritten in place decode fine and cannot be
told from real ones (rosbag2 writes no chunk CRC).
"""

from __future__ import annotations

import argparse
import io
import mmap
import struct
import sys
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mvg_ros.bag.mcap_magic import MAGIC, has_footer
from mvg_ros.errors import BagError

__all__ = ['MAGIC', 'RepairReport', 'mcap_files', 'has_footer', 'repair_bag', 'add_arguments', 'run']

_HEADER, _FOOTER, _SCHEMA, _CHANNEL, _MESSAGE, _CHUNK, _MESSAGE_INDEX, _DATA_END = 1, 2, 3, 4, 5, 6, 7, 15
_KNOWN_OPS = set(range(0x01, 0x10))
_COMPRESSIONS = ('', 'zstd', 'lz4')


@dataclass
class RepairReport:
    """What a repair found and kept."""

    source: str
    out_bag: str
    files: int = 0
    bytes_total: int = 0
    footer: bool = False  # every file ended with a footer and the closing magic
    chunks: int = 0  # chunks read completely
    chunks_torn: int = 0  # last chunk cut short: its complete leading records were kept
    chunks_damaged: int = 0  # chunk whose records ran past its end
    messages: dict[str, int] = field(default_factory=dict)  # topic -> messages written
    messages_damaged: int = 0  # records whose CDR did not decode, or lost inside a damaged chunk
    messages_unknown_channel: int = 0  # messages whose channel record was lost
    skipped_bytes: int = 0  # bytes passed over while resynchronising
    notes: list[str] = field(default_factory=list)

    @property
    def total(self) -> int:
        """Messages written to the output bag."""
        return sum(self.messages.values())

    @property
    def intact(self) -> bool:
        """True if the source was a finished, undamaged recording: every message was copied as it was."""
        lost = self.chunks_torn + self.chunks_damaged + self.messages_damaged + self.messages_unknown_channel
        return self.footer and not lost and not self.skipped_bytes and not self.notes

    def format(self) -> str:
        """The summary printed by ``mvg-ros repair``."""
        state = 'intact (footer present)' if self.footer else 'no footer'
        lines = [
            f'{self.source}: intact, nothing to repair: nothing was changed (it was not touched, and '
            f'{self.out_bag} holds the same {self.total} messages)'
        ] if self.intact else []
        lines += [
            f'repair: {self.source} -> {self.out_bag} '
            f'({self.files} file(s), {self.bytes_total} bytes, {state})'
        ]
        lines += [f'  note: {note}' for note in self.notes]
        lines.append(f'  out: {self.total} messages')
        lines += [f'       {topic:<40} {n}' for topic, n in sorted(self.messages.items())]
        lost = self.messages_damaged + self.messages_unknown_channel
        lines.append(
            f'  chunks={self.chunks} chunks_torn={self.chunks_torn} chunks_damaged={self.chunks_damaged} '
            f'messages={self.total} messages_damaged={self.messages_damaged} '
            f'messages_unknown_channel={self.messages_unknown_channel} skipped_bytes={self.skipped_bytes} '
            f'lost_known={lost}'
        )
        return '\n'.join(lines)


def mcap_files(path: str | Path) -> list[Path]:
    """The MCAP storage files of a recording: the file itself, or a directory's ``*.mcap`` (sorted).

    BagError if there is none (a sqlite3 recording is named as such).
    """
    path = Path(path)
    if not path.exists():
        raise BagError(f'{path}: no such bag (file or rosbag2 directory)')
    if path.is_file():
        if path.suffix != '.mcap' and not _starts_with_magic(path):
            raise BagError(f'{path}: not an MCAP file')
        return [path]
    files = sorted(p for p in path.iterdir() if p.is_file() and p.suffix == '.mcap')
    if not files:
        if any(p.suffix == '.db3' for p in path.iterdir()):
            raise BagError(f'{path}: sqlite3 recording; repair reads MCAP only')
        raise BagError(f'{path}: no .mcap file in the directory')
    return files


def _starts_with_magic(path: Path) -> bool:
    with path.open('rb') as f:
        return f.read(len(MAGIC)) == MAGIC


class _Damaged(Exception):
    """A record does not fit where it stands."""


def _u64(buf: Any, pos: int) -> int:
    return struct.unpack_from('<Q', buf, pos)[0]


def _parse(record_cls: Any, body: bytes | memoryview, *extra: Any) -> Any:
    """Parse one record body with the mcap package's classes; _Damaged if it does not fit."""
    from mcap.data_stream import ReadDataStream
    from mcap.exceptions import McapError

    stream = ReadDataStream(io.BytesIO(body))
    try:
        record = record_cls.read(stream, *extra)
    except (McapError, struct.error, UnicodeDecodeError, ValueError, OverflowError, MemoryError) as exc:
        raise _Damaged(f'{record_cls.__name__}: {type(exc).__name__}: {exc}') from exc
    if stream.count > len(body):
        raise _Damaged(f'{record_cls.__name__} longer than its record')
    return record


def _chunk_header(buf: Any, pos: int, end_of_data: int) -> tuple[int, str, int, int] | None:
    """(record length, compression, uncompressed size, payload offset) of a plausible chunk at pos.

    The record may run past ``end_of_data`` (a torn last chunk); everything else must agree:
    start <= end time, a known compression name, and sizes that add up to the record length.
    """
    if pos + 9 + 40 > end_of_data or buf[pos] != _CHUNK:
        return None
    length = _u64(buf, pos + 1)
    body = pos + 9
    start_ns, end_ns, usize = struct.unpack_from('<QQQ', buf, body)
    comp_len = struct.unpack_from('<I', buf, body + 28)[0]
    if start_ns > end_ns or comp_len > 8 or body + 32 + comp_len + 8 > end_of_data:
        return None
    try:
        compression = bytes(buf[body + 32 : body + 32 + comp_len]).decode('ascii')
    except UnicodeDecodeError:
        return None
    if compression not in _COMPRESSIONS:
        return None
    csize = _u64(buf, body + 32 + comp_len)
    if 32 + comp_len + 8 + csize != length or (compression == '' and csize != usize):
        return None
    return length, compression, usize, body + 32 + comp_len + 8


def _decompress(compression: str, payload: bytes | memoryview, usize: int, complete: bool) -> bytes:
    """Chunk payload -> records; for a torn chunk (complete=False) as much as the bytes give."""
    if compression == '':
        return bytes(payload)
    if compression == 'zstd':
        import zstandard

        if complete:
            return zstandard.ZstdDecompressor().decompress(bytes(payload), max_output_size=usize)
        return zstandard.ZstdDecompressor().decompressobj().decompress(bytes(payload))
    import lz4.frame

    if complete:
        return bytes(lz4.frame.decompress(bytes(payload)))
    return bytes(lz4.frame.LZ4FrameDecompressor().decompress(bytes(payload)))


class _Recovery:
    """Walks the records of one or more MCAP files and writes the intact messages."""

    def __init__(self, writer: Any, report: RepairReport, bar: Any) -> None:
        self.writer = writer
        self.report = report
        self.bar = bar
        self.schemas: dict[int, str] = {}  # schema id -> message type name
        self.channels: dict[int, tuple[str, str]] = {}  # channel id -> (topic, msgtype)
        self.unusable: Counter[str] = Counter()  # topic -> messages of a non-CDR / unknown type
        self.done = 0  # bytes of the files already read (progress)

    # -- records ---------------------------------------------------------------------------
    def schema(self, body: bytes | memoryview) -> None:
        from mcap.records import Schema

        rec = _parse(Schema, body)
        self.schemas[rec.id] = rec.name

    def channel(self, body: bytes | memoryview) -> None:
        from mcap.records import Channel

        from mvg_ros.bag.io import TYPESTORE

        rec = _parse(Channel, body)
        msgtype = self.schemas.get(rec.schema_id, '')
        usable = rec.message_encoding == 'cdr' and msgtype in TYPESTORE.fielddefs
        self.channels[rec.id] = (rec.topic, msgtype if usable else '')

    def message(self, body: bytes | memoryview) -> None:
        from mcap.records import Message

        if len(body) < 22:
            raise _Damaged('Message shorter than its fixed fields')
        rec = _parse(Message, body, len(body))
        self.write(rec.channel_id, rec.log_time, rec.data)

    def write(self, channel_id: int, log_time: int, data: bytes) -> None:
        if channel_id not in self.channels:
            self.report.messages_unknown_channel += 1
            return
        topic, msgtype = self.channels[channel_id]
        if not msgtype:
            self.unusable[topic] += 1
            return
        from mvg_ros.bag.io import BagWriteError

        try:
            self.writer.write_raw(topic, msgtype, data, log_time)
        except BagWriteError:  # the output failed (full disk): stop, nothing is counted wrongly
            raise
        except BagError:  # the bytes are not a valid message of the channel's type
            self.report.messages_damaged += 1
            return
        self.report.messages[topic] = self.report.messages.get(topic, 0) + 1

    # -- chunks ----------------------------------------------------------------------------
    def chunk_records(self, data: bytes, complete: bool) -> tuple[int | None, set[int]]:
        """Handle the records of a chunk; (offset where they stopped fitting or None, offsets read)."""
        pos, read = 0, set()
        while pos < len(data):
            if pos + 9 > len(data):
                return (None if not complete else pos), read
            op, length = data[pos], _u64(data, pos + 1)
            end = pos + 9 + length
            if end > len(data) or op not in _KNOWN_OPS and op < 0x80:
                if not complete and end > len(data) and op in _KNOWN_OPS:
                    return None, read  # torn: the rest was never written
                return pos, read
            body = memoryview(data)[pos + 9 : end]
            try:
                if op == _SCHEMA:
                    self.schema(body)
                elif op == _CHANNEL:
                    self.channel(body)
                elif op == _MESSAGE:
                    self.message(body)
                    read.add(pos)
            except _Damaged:
                return pos, read
            pos = end
        return None, read

    def indexed_messages(self, data: bytes, entries: list[int], done: set[int], after: int) -> int:
        """Messages of a damaged chunk found through its message index past offset ``after``."""
        lost = 0
        for offset in sorted(entries):
            if offset in done or offset < after:
                if offset not in done:
                    lost += 1
                continue
            try:
                if offset + 9 > len(data) or data[offset] != _MESSAGE:
                    raise _Damaged('no message record at the indexed offset')
                end = offset + 9 + _u64(data, offset + 1)
                if end > len(data):
                    raise _Damaged('indexed message runs past the chunk')
                self.message(memoryview(data)[offset + 9 : end])
            except _Damaged:
                lost += 1
        return lost


def _index_entries(buf: Any, pos: int, end: int) -> tuple[list[int], int]:
    """Offsets listed by the MessageIndex records right after a chunk, and where they end."""
    offsets: list[int] = []
    while pos + 9 <= end and buf[pos] == _MESSAGE_INDEX:
        length = _u64(buf, pos + 1)
        if pos + 9 + length > end or length < 6:
            break
        count = struct.unpack_from('<I', buf, pos + 11)[0]
        if 6 + count > length or count % 16:
            break
        offsets += [_u64(buf, pos + 15 + 16 * k + 8) for k in range(count // 16)]
        pos += 9 + length
    return offsets, pos


def _resync(buf: Any, pos: int, end: int) -> int | None:
    """Offset of the next plausible chunk header after ``pos`` (None: none left)."""
    while True:
        pos = buf.find(b'\x06', pos + 1, end)
        if pos < 0:
            return None
        if _chunk_header(buf, pos, end) is not None:
            return pos


def _scan_file(path: Path, rec: _Recovery) -> bool:
    """Recover one MCAP file; True if it ended with a footer and the closing magic."""
    report = rec.report
    size = path.stat().st_size
    report.bytes_total += size
    if size == 0:
        report.notes.append(f'{path.name}: empty file')
        return False
    with path.open('rb') as f, mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ) as buf:
        if buf[: len(MAGIC)] != MAGIC:
            raise BagError(f'{path}: not an MCAP file (no MCAP magic at its start)')
        pos = len(MAGIC)
        while pos < size:
            rec.bar.update(rec.done + pos - rec.bar.n)
            if pos + 9 > size:
                report.notes.append(
                    f'{path.name}: {size - pos} byte(s) of a record header at the end dropped'
                )
                return False
            op, length = buf[pos], _u64(buf, pos + 1)
            end = pos + 9 + length
            fits = end <= size and (op in _KNOWN_OPS or op >= 0x80)
            if op == _CHUNK and (chunk := _chunk_header(buf, pos, size)) is not None:
                pos = _chunk(buf, pos, size, chunk, rec, path)
                continue
            if op == _CHUNK and fits:  # a chunk whose header does not add up: skip it whole
                report.chunks_damaged += 1
                report.notes.append(f'{path.name}: chunk at byte {pos} has a damaged header; skipped')
                pos = end
                continue
            if not fits:
                nxt = _resync(buf, pos, size)
                if nxt is None:
                    report.notes.append(
                        f'{path.name}: record at byte {pos} (opcode {op:#04x}, {length} bytes) runs past the '
                        f'end ({size} bytes): the last {size - pos} bytes were dropped'
                    )
                    return False
                report.skipped_bytes += nxt - pos
                report.notes.append(
                    f'{path.name}: damaged record header at byte {pos}; {nxt - pos} bytes skipped to the '
                    f'next chunk at byte {nxt}'
                )
                pos = nxt
                continue
            body = memoryview(buf)[pos + 9 : end]
            try:
                if op == _SCHEMA:
                    rec.schema(body)
                elif op == _CHANNEL:
                    rec.channel(body)
                elif op == _MESSAGE:
                    rec.message(body)
            except _Damaged as exc:
                report.notes.append(f'{path.name}: record at byte {pos} damaged ({exc}); skipped')
            finally:
                del body
            if op == _FOOTER:
                return buf[end : end + len(MAGIC)] == MAGIC
            pos = end
        return False


def _chunk(
    buf: Any, pos: int, size: int, chunk: tuple[int, str, int, int], rec: _Recovery, path: Path
) -> int:
    """Recover one chunk record at ``pos``; returns the offset after it (and its message index)."""
    report = rec.report
    length, compression, usize, payload_at = chunk
    end = pos + 9 + length
    complete = end <= size
    payload = buf[payload_at : min(end, size)]
    try:
        data = _decompress(compression, payload, usize, complete)
    except Exception as exc:  # noqa: BLE001 - any codec failure means the chunk is unreadable
        if not complete:
            report.chunks_torn += 1
            report.notes.append(f'{path.name}: torn last chunk at byte {pos} could not be decoded ({exc})')
            return size
        report.chunks_damaged += 1
        entries, after = _index_entries(buf, end, size)
        report.messages_damaged += len(entries)
        report.notes.append(
            f'{path.name}: chunk at byte {pos} does not decompress ({type(exc).__name__}); skipped'
        )
        return after
    stop, done = rec.chunk_records(data, complete)
    if not complete:
        report.chunks_torn += 1
        report.notes.append(
            f'{path.name}: last chunk (byte {pos}) cut short after {size - pos} of {9 + length} bytes: '
            f'{len(done)} complete message(s) in it kept'
        )
        return size
    entries, after = _index_entries(buf, end, size)
    if stop is None:
        report.chunks += 1
        return after
    report.chunks_damaged += 1
    lost = rec.indexed_messages(data, entries, done, stop)
    report.messages_damaged += lost
    how = f'{len(entries)} indexed, {lost} lost' if entries else 'no message index to find the rest'
    report.notes.append(f'{path.name}: chunk at byte {pos} damaged at its byte {stop} ({how})')
    return after


def repair_bag(
    broken: str | Path, out_bag: str | Path, overwrite: bool = False, progress: bool = False
) -> RepairReport:
    """Recover every intact message of ``broken`` (a recording directory or its .mcap) into ``out_bag``.

    ``out_bag`` is a new rosbag2 directory (MCAP, with metadata.yaml), written to a hidden
    sibling and moved into place when complete. BagError if nothing can be read or ``out_bag``
    is ``broken`` or inside it.
    """
    from tqdm import tqdm

    from mvg_ros.bag.io import BagWriter, check_output_outside

    broken, out_bag = Path(broken), Path(out_bag)
    files = mcap_files(broken)
    check_output_outside(out_bag, broken, what='repair')
    report = RepairReport(str(broken), str(out_bag), files=len(files))
    total = sum(p.stat().st_size for p in files)
    footers = []
    with (
        BagWriter(out_bag, keep_partial=False, overwrite=overwrite) as writer,
        tqdm(
            total=total,
            unit='B',
            unit_scale=True,
            desc='repair',
            file=sys.stderr,
            disable=not progress,
            leave=False,
        ) as bar,
    ):
        rec = _Recovery(writer, report, bar)
        for path in files:
            footers.append(_scan_file(path, rec))
            rec.done += path.stat().st_size
        for topic, n in sorted(rec.unusable.items()):
            report.notes.append(f'{topic}: {n} message(s) not CDR or of an unknown type; not written')
        if report.total == 0:
            raise BagError(f'{broken}: no intact message found ({report.bytes_total} bytes read)')
    report.footer = all(footers)
    return report


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``mvg-ros repair``."""
    parser.add_argument(
        'broken',
        metavar='BROKEN_BAG',
        help='recording directory (with or without metadata.yaml) or its .mcap',
    )
    parser.add_argument('out', metavar='OUT_BAG', help='new rosbag2 directory (MCAP + metadata.yaml)')
    parser.add_argument('--overwrite', action='store_true', help='replace an existing OUT_BAG')
    parser.add_argument('--no-progress', action='store_true', help='no progress bar')


def run(args: argparse.Namespace) -> int:
    """Repair, print the report; 0 when at least one message was recovered."""
    report = repair_bag(args.broken, args.out, overwrite=args.overwrite, progress=not args.no_progress)
    print(report.format())
    return 0
