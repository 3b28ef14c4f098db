"""Canonical CDR and MCAP writing without copying big arrays: the bytes rosbags writes, made cheaply.

A recording stores every message in *canonical* form: what ``TYPESTORE.serialize_cdr(
TYPESTORE.deserialize_cdr(data))`` gives (rclpy leaves CDR alignment padding uninitialised; rosbags
writes it as zeros, normalises bools and string terminators and drops trailing bytes). Done
literally, that round trip copies every array (a 14.5 MB PointCloud2 is allocated, zeroed and
copied once more), and rosbags' MCAP writer then copies each message four more times (a record
buffer, the chunk buffer, ``getvalue()``, the chunk record) before the file write.

Here the result is byte for byte the same, with no copy of the big arrays:

- :func:`canonical_pieces` decodes the message (rosbags' own deserialiser, on a memoryview: its
  arrays are views of the input), replaces each primitive array of ``BIG_BYTES`` or more by its
  first ``nbytes % 8 + 8`` bytes (so every later field keeps its alignment), serialises that small
  message with rosbags, patches the sequence lengths back, and splices the removed parts of the
  arrays back in as memoryviews of the input. rosbags copies primitive arrays verbatim, so the
  spliced bytes are exactly what it would have written; everything else *is* its output. Anything
  unusual (big-endian CDR, a fixed-size big array, a layout check that does not hold) takes the
  plain round trip.
- :class:`PieceMcapWriter` is rosbags' MCAP storage writer with the same records, chunk
  boundaries (a chunk is closed once it holds more than 1 MiB) and index, but it keeps a chunk as
  a list of pieces and writes them to the file one after the other (no copy in Python; a
  compressed chunk is joined once for zstd).

``test/test_fastwrite.py`` compares both with rosbags' own results on every message type the
nodes publish, and the recordings of the runner keep their sha1.
"""

from __future__ import annotations

import dataclasses
import mmap
import os
import struct
import threading
from collections import defaultdict, deque
from collections.abc import Callable, Sequence
from io import BytesIO
from pathlib import Path
from typing import Any

import numpy as np
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.rosbag2.storage_mcap import McapWriter, PendingChunk, write_string, write_uint32, write_uint64
from rosbags.serde import SerdeError

__all__ = [
    'BIG_BYTES',
    'DIRECT_IO',
    'DirectFile',
    'PieceMcapWriter',
    'PieceWriter',
    'Pieces',
    'WriteBehind',
    'canonical_pieces',
    'join',
]

#: arrays of at least this many bytes are spliced from the input instead of re-serialised
BIG_BYTES = 1 << 16
_CHUNK_BYTES = 2**20  # rosbags closes a chunk once it holds more than this (kept: same bytes)
_MESSAGE_OP = b'\x05'
#: write recordings with O_DIRECT where possible (MVG_ROS_DIRECT_IO=0: buffered, as rosbags does)
DIRECT_IO = os.environ.get('MVG_ROS_DIRECT_IO', '1') != '0'

Pieces = tuple[Any, ...]  # bytes-like pieces whose concatenation is one CDR message


def join(pieces: Pieces | bytes | memoryview) -> bytes:
    """The pieces as one bytes object."""
    if isinstance(pieces, tuple):
        return b''.join(pieces)
    return bytes(pieces)


def _size(pieces: Pieces) -> int:
    return sum(memoryview(p).nbytes for p in pieces)


def _trim(obj: Any, base: int, end: int, found: list[tuple[int, np.ndarray, np.ndarray]]) -> Any:
    """``obj`` with every big 1-D array viewing [base, end) replaced by its head (recorded in ``found``)."""
    if not dataclasses.is_dataclass(obj):
        return obj
    changes = {}
    for f in dataclasses.fields(obj):
        value = getattr(obj, f.name)
        if isinstance(value, np.ndarray):
            if value.nbytes < BIG_BYTES:
                continue
            addr = value.__array_interface__['data'][0]
            if value.ndim != 1 or not value.flags.c_contiguous or not base <= addr < end:
                raise _Plain  # not a view of the input (cannot splice it)
            head = value.nbytes % 8 + 8
            if head % value.itemsize:
                raise _Plain
            small = value[: head // value.itemsize]
            found.append((addr - base, value, small))
            changes[f.name] = small
        elif dataclasses.is_dataclass(value):
            new = _trim(value, base, end, found)
            if new is not value:
                changes[f.name] = new
        # lists of messages (e.g. a Path's poses) are left whole: their items are small
    return dataclasses.replace(obj, **changes) if changes else obj  # type: ignore[type-var]


class _Plain(Exception):
    """Raised inside: the message takes the plain rosbags round trip."""


def canonical_pieces(typestore: Any, data: bytes | memoryview, msgtype: str) -> Pieces:
    """The canonical CDR (rosbags') of ``data`` (``msgtype``) as pieces (big arrays spliced from ``data``).

    Raises what rosbags raises for bytes that are not a valid ``msgtype`` (SerdeError, ...).
    """
    view = memoryview(data).cast('B')
    msg = typestore.deserialize_cdr(view, msgtype)
    if len(view) < BIG_BYTES or view[1] != 1:  # small, or big-endian (rosbags byte-swaps arrays)
        return (typestore.serialize_cdr(msg, msgtype),)
    base = np.frombuffer(view, np.uint8).__array_interface__['data'][0]
    found: list[tuple[int, np.ndarray, np.ndarray]] = []
    try:
        small_msg = _trim(msg, base, base + len(view), found)
        if not found:
            return (typestore.serialize_cdr(msg, msgtype),)
        found.sort(key=lambda item: item[0])
        small = bytearray(typestore.serialize_cdr(small_msg, msgtype))
        return _splice(view, small, found)
    except (_Plain, SerdeError):  # e.g. a big fixed-size array, which cannot be shortened
        return (typestore.serialize_cdr(msg, msgtype),)


def _splice(view: memoryview, small: bytearray, found: list[tuple[int, np.ndarray, np.ndarray]]) -> Pieces:
    """Put the removed array bytes back between the parts of the small canonical message."""
    removed = 0
    cuts = []  # (position in small after the kept head, input slice start, input slice end)
    for in_off, whole, head in found:
        s_off = in_off - removed
        if s_off < 8 or s_off + head.nbytes > len(small) or bytes(small[s_off:s_off + head.nbytes]) != bytes(
            view[in_off:in_off + head.nbytes]
        ):
            raise _Plain
        # the sequence length: 4 bytes before the data, or 8 when 8-byte elements needed padding
        for back in (4, 8):
            if struct.unpack_from('<I', small, s_off - back)[0] == len(head):
                if struct.unpack_from('<I', view, in_off - back)[0] != len(whole):
                    raise _Plain
                struct.pack_into('<I', small, s_off - back, len(whole))
                break
        else:
            raise _Plain
        cuts.append((s_off + head.nbytes, in_off + head.nbytes, in_off + whole.nbytes))
        removed += whole.nbytes - head.nbytes
    pieces: list[Any] = []
    start = 0
    for s_cut, in_start, in_end in cuts:
        pieces.append(bytes(small[start:s_cut]))
        pieces.append(view[in_start:in_end])
        start = s_cut
    pieces.append(bytes(small[start:]))
    return tuple(pieces)


class _ChunkBuffer:
    """The pending chunk: small records gathered in a bytearray, big pieces kept as they are."""

    def __init__(self) -> None:
        self.pieces: list[Any] = []
        self._tail = bytearray()
        self._size = 0

    def write(self, data: Any) -> int:
        n = memoryview(data).nbytes
        if n >= BIG_BYTES:
            self._flush_tail()
            self.pieces.append(data)
        else:
            self._tail += data
        self._size += n
        return n

    def _flush_tail(self) -> None:
        if self._tail:
            self.pieces.append(bytes(self._tail))
            self._tail = bytearray()

    def tell(self) -> int:
        return self._size

    def parts(self) -> list[Any]:
        self._flush_tail()
        return self.pieces


class DirectFile:
    """A write-only file with O_DIRECT (no page cache), through a page-aligned staging buffer.

    On this kind of virtual machine a buffered write of a big recording costs 1-3 s of kernel CPU
    per GB (page-cache pages allocated and filled); O_DIRECT writes the same bytes for ~0.1 s of
    CPU (plus the copy into the staging buffer) at the disk's speed. Only whole 4 KiB blocks can be
    written: :meth:`flush` writes the tail block padded with zeros and keeps it to rewrite it with
    what follows, :meth:`close` cuts the file to its real size. So after a crash the file may end
    in up to 4 KiB of zeros after its last flushed record (``mvg-ros repair`` drops them).
    """

    BLOCK = 4096

    def __init__(self, fd: int, head: bytes, staging_bytes: int = 16 << 20) -> None:
        self._fd = fd
        self._buf = mmap.mmap(-1, staging_bytes)
        self._view = memoryview(self._buf)
        self._fill = 0  # bytes in the staging buffer
        self._file_pos = 0  # file offset of the staging buffer's first byte (block aligned)
        self._size = 0  # logical size
        self.write(head)

    @classmethod
    def open(cls, path: Path, head: bytes) -> DirectFile | None:
        """``path`` (already holding ``head``) reopened with O_DIRECT; None where that is not possible."""
        flag = getattr(os, 'O_DIRECT', 0)
        if not flag:
            return None
        try:
            fd = os.open(path, os.O_WRONLY | flag)
        except OSError:  # e.g. tmpfs: no O_DIRECT
            return None
        try:
            return cls(fd, head)
        except BaseException:
            os.close(fd)
            raise

    def write(self, data: Any) -> int:
        """Append ``data`` (any bytes-like); whole staging buffers go to the file as they fill."""
        src = memoryview(data).cast('B')
        n, off = len(src), 0
        while off < n:
            k = min(n - off, len(self._view) - self._fill)
            self._view[self._fill:self._fill + k] = src[off:off + k]
            self._fill += k
            off += k
            if self._fill == len(self._view):
                self._write_out(self._fill)
                self._file_pos += self._fill
                self._fill = 0
        self._size += n
        return n

    def _write_out(self, nbytes: int) -> None:
        done = 0
        while done < nbytes:
            done += os.pwrite(self._fd, self._view[done:nbytes], self._file_pos + done)

    def flush(self) -> None:
        """Put everything written so far on disk (the last block padded with zeros, kept to be rewritten)."""
        if not self._fill:
            return
        whole = self._fill // self.BLOCK * self.BLOCK
        padded = -(-self._fill // self.BLOCK) * self.BLOCK
        tail = self._fill - whole
        self._view[self._fill:padded] = bytes(padded - self._fill)
        self._write_out(padded)
        if whole:  # keep only the partial block, at the start of the buffer
            self._view[:tail] = self._view[whole:self._fill]
            self._file_pos += whole
            self._fill = tail

    def tell(self) -> int:
        """Bytes written (the file's size once closed)."""
        return self._size

    def close(self) -> None:
        """Flush, cut the padding, close."""
        if self._fd < 0:
            return
        try:
            self.flush()
            os.ftruncate(self._fd, self._size)
        finally:
            os.close(self._fd)
            self._fd = -1
            self._view.release()
            self._buf.close()


class PieceMcapWriter(McapWriter):
    """rosbags' MCAP storage writer (same bytes) that writes messages given as pieces without copying.

    The file is written with O_DIRECT where the file system allows it (:class:`DirectFile`), and
    flushed after every chunk (its records and message indexes), so a crash loses at most the
    chunk being gathered, as with rosbags' writer.
    """

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.chunk = PendingChunk(2**63 - 1, 0, _ChunkBuffer(), defaultdict(list))  # type: ignore[arg-type]
        if DIRECT_IO:
            self.bio.flush()
            direct = DirectFile.open(self.path, self.path.read_bytes())
            if direct is not None:
                self.bio.close()
                self.bio = direct  # type: ignore[assignment]

    def write(self, connection: Any, timestamp: int, data: Any) -> None:
        """Write one message (bytes, memoryview or :data:`Pieces`), as McapWriter.write does."""
        pieces: Sequence[Any] = data if isinstance(data, tuple) else (data,)
        self.message_start_time = min(timestamp, self.message_start_time)
        self.message_end_time = max(timestamp, self.message_end_time)
        self.channel_stats[connection.id] += 1
        chunk = self.chunk
        chunk.message_start_time = min(timestamp, chunk.message_start_time)
        chunk.message_end_time = max(timestamp, chunk.message_end_time)
        chunk.msgs[connection.id].append((timestamp, chunk.bio.tell()))
        size = _size(tuple(pieces))
        # record: op, uint64 length, then channel id (u16), sequence (u32), log and publish time (u64)
        chunk.bio.write(_MESSAGE_OP + struct.pack('<QHIQQ', 2 + 4 + 8 + 8 + size, connection.id, 0,
                                                  timestamp, timestamp))
        for piece in pieces:
            chunk.bio.write(piece)
        if chunk.bio.tell() > _CHUNK_BYTES:
            self.close_chunk()

    def close_chunk(self) -> None:
        """Write the pending chunk, its message indexes, and remember its chunk index (as McapWriter)."""
        chunk = self.chunk
        buffer: _ChunkBuffer = chunk.bio  # type: ignore[assignment]
        size = buffer.tell()
        parts = buffer.parts()
        if self.compression:
            parts = [self.compressor(b''.join(parts))]
        compressed_size = _size(tuple(parts))
        head = bytearray()
        head += struct.pack('<QQQI', chunk.message_start_time, chunk.message_end_time, size, 0)
        encoded = self.compression.encode()
        head += struct.pack('<I', len(encoded)) + encoded
        head += struct.pack('<Q', compressed_size)
        chunk_start = self.bio.tell()
        self.bio.write(b'\x06' + struct.pack('<Q', len(head) + compressed_size))
        self.bio.write(head)
        for part in parts:
            self.bio.write(part)
        chunk_end = self.bio.tell()

        offsets: list[tuple[int, int]] = []
        for cid, msgs in chunk.msgs.items():
            offsets.append((cid, self.bio.tell()))
            rec = bytearray(struct.pack('<HI', cid, len(msgs) * 16))
            for ts, offset in msgs:
                rec += struct.pack('<QQ', ts, offset)
            self.bio.write(b'\x07' + struct.pack('<Q', len(rec)) + rec)

        rec_io = BytesIO()
        write_uint64(rec_io, chunk.message_start_time)
        write_uint64(rec_io, chunk.message_end_time)
        write_uint64(rec_io, chunk_start)
        write_uint64(rec_io, chunk_end - chunk_start)
        write_uint32(rec_io, len(offsets) * 10)
        for cid, offset in offsets:
            rec_io.write(struct.pack('<HQ', cid, offset))
        write_uint64(rec_io, self.bio.tell() - chunk_end)
        write_string(rec_io, self.compression)
        write_uint64(rec_io, compressed_size)
        write_uint64(rec_io, size)
        self.chunks.append(rec_io)
        self.chunk = PendingChunk(2**63 - 1, 0, _ChunkBuffer(), defaultdict(list))  # type: ignore[arg-type]
        self.bio.flush()



class PieceWriter(Writer):
    """rosbags' rosbag2 Writer with :class:`PieceMcapWriter` as its MCAP storage."""

    STORAGE_PLUGINS = {**Writer.STORAGE_PLUGINS, StoragePlugin.MCAP: PieceMcapWriter}

    def write(self, connection: Any, timestamp: int, data: Any) -> None:
        """Write a message given as bytes, a memoryview or :data:`Pieces` (joined for sqlite3)."""
        if isinstance(data, tuple) and not isinstance(self.storage, PieceMcapWriter):
            data = b''.join(data)
        super().write(connection, timestamp, data)



class WriteBehind:
    """One thread that runs queued writes in order while the caller goes on (at most ``limit`` bytes queued).

    Used by :class:`mvg_ros.bag.io.BagWriter` for MCAP recordings: the file write (a kernel copy into
    the page cache, ~1-3 ms per MB on this kind of machine) overlaps the graph's work. The order of
    the writes, hence the file, is that of :meth:`put`. The first write that raises stops the thread;
    :attr:`error` holds it (with :attr:`failed_label`) and everything still queued is dropped.
    """

    def __init__(self, limit_bytes: int = 256 << 20) -> None:
        self.limit_bytes = limit_bytes
        self.error: BaseException | None = None
        self.failed_label = ''
        self.done = 0  # writes completed
        self._cond = threading.Condition()
        self._queue: deque[tuple[Callable[[], None], int, str]] = deque()
        self._bytes = 0
        self._busy = False
        self._stopping = False
        self._thread = threading.Thread(target=self._run, name='mvg_ros bag writer', daemon=True)
        self._thread.start()

    def put(self, write: Callable[[], None], nbytes: int, label: str = '') -> bool:
        """Queue one write (waits while more than ``limit_bytes`` are queued); False if a write failed."""
        with self._cond:
            while self._bytes > self.limit_bytes and self.error is None:
                self._cond.wait()
            if self.error is not None:
                return False
            self._queue.append((write, nbytes, label))
            self._bytes += nbytes
            self._cond.notify_all()
            return True

    def _run(self) -> None:
        while True:
            with self._cond:
                while not self._queue and not self._stopping:
                    self._cond.wait()
                if not self._queue:
                    return
                write, nbytes, label = self._queue.popleft()
                self._busy = True
            try:
                write()
            except BaseException as exc:  # reported to the caller by BagWriter (OSError: a full disk, ...)
                with self._cond:
                    self.error, self.failed_label = exc, label
                    self._queue.clear()
                    self._bytes = 0
                    self._busy = False
                    self._cond.notify_all()
                return
            with self._cond:
                self.done += 1
                self._bytes -= nbytes
                self._busy = False
                self._cond.notify_all()

    def flush(self) -> None:
        """Wait until every queued write has run (or one failed)."""
        with self._cond:
            while (self._queue or self._busy) and self.error is None:
                self._cond.wait()

    def stop(self, drop: bool = False) -> None:
        """Finish the queued writes (``drop``: only the one running) and end the thread."""
        with self._cond:
            if drop:
                self._queue.clear()
                self._bytes = 0
            self._stopping = True
            self._cond.notify_all()
        self._thread.join()
