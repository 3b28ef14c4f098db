"""Bag reading and writing with rosbags (no ROS install needed beyond the rclpy wheels).

Paths:

- **Writing** always produces a *rosbag2 directory* (what ``ros2 bag record -o PATH`` makes):
  ``PATH/metadata.yaml`` plus one storage file ``PATH/<name>.mcap`` (default) or
  ``PATH/<name>.db3`` (``storage='sqlite3'``). Both ``rosbags`` and ``ros2 bag`` read it. A name
  such as ``out.mcap`` is still a directory; give ``out`` for the usual layout.
- **Reading** accepts a rosbag2 directory (mcap or sqlite3 storage), a bare ``.mcap`` / ``.db3``
  storage file, or a ROS 1 ``.bag`` file; ROS 1 messages are converted to CDR (ROS 2 wire format,
  ``std_msgs/Header.seq`` dropped) so :func:`deserialize` works the same for every source.

Messages are rclpy objects on the API (serialised with ``rclpy.serialization``); inside a bag they
are CDR bytes. Every failure is a :class:`mvg_ros.errors.BagError` naming the file and the problem.
"""

from __future__ import annotations

import contextlib
import importlib
import shutil
import sqlite3
import struct
import sys
import tempfile
import threading
from collections.abc import Iterable, Iterator
from pathlib import Path
from types import TracebackType
from typing import Any, NamedTuple

from rclpy.serialization import deserialize_message, serialize_message
from rosbags.convert.converter import STATIC_MSGTYPE_RENAMES, generate_message_converter
from rosbags.highlevel import AnyReader, AnyReaderError
from rosbags.interfaces import Connection
from rosbags.rosbag1 import ReaderError as Reader1Error
from rosbags.rosbag2 import CompressionFormat, CompressionMode, StoragePlugin, Writer, WriterError
from rosbags.rosbag2 import Reader as Reader2
from rosbags.rosbag2 import ReaderError as Reader2Error
from rosbags.serde import SerdeError
from rosbags.typesys import Stores, TypesysError, get_types_from_msg, get_typestore

from mvg_ros.bag.fastwrite import PieceWriter, WriteBehind, canonical_pieces
from mvg_ros.bag.mcap_magic import MAGIC, has_footer
from mvg_ros.errors import BagError

__all__ = [
    'TYPESTORE',
    'BagWriter',
    'BagWriteError',
    'BagMessage',
    'read_messages',
    'deserialize',
    'message_class',
    'msgtype_of',
    'bag_topics',
    'has_header',
    'header_stamp_ns',
    'check_output_outside',
]

TYPESTORE = get_typestore(Stores.ROS2_JAZZY)

# What rosbags and the storage back-ends raise on unreadable input.
_READ_ERRORS = (
    Reader1Error,
    Reader2Error,
    AnyReaderError,
    SerdeError,
    TypesysError,
    sqlite3.DatabaseError,
    struct.error,
    EOFError,
    ValueError,
    KeyError,
    IndexError,
    OSError,
    OverflowError,  # a corrupted record length (rosbags seeks by it)
    MemoryError,  # ... or one that asks for more bytes than there are
)
_STORAGES = {'mcap': StoragePlugin.MCAP, 'sqlite3': StoragePlugin.SQLITE3}


class BagMessage(NamedTuple):
    """One message of a bag: ``stamp_ns`` is the log (receive) time; ``data`` is CDR."""

    topic: str
    msgtype: str
    stamp_ns: int
    data: bytes


def msgtype_of(msg_or_class: Any) -> str:
    """``'pkg/msg/Name'`` of an rclpy message instance or class."""
    cls = msg_or_class if isinstance(msg_or_class, type) else type(msg_or_class)
    package, kind = cls.__module__.split('.')[:2]
    return f'{package}/{kind}/{cls.__name__}'


def has_header(msgtype: str) -> bool:
    """True if the first field of ``msgtype`` is a std_msgs/Header (False for types JAZZY lacks)."""
    fields = TYPESTORE.fielddefs.get(msgtype, (None, []))[1]
    return bool(fields) and fields[0][0] == 'header' and fields[0][1][1] == 'std_msgs/msg/Header'


def header_stamp_ns(data: bytes | memoryview, msgtype: str = '') -> int:
    """header.stamp (int ns) of a CDR message whose first field is std_msgs/Header, without deserialising.

    CDR: a 4-byte encapsulation header (byte 1 bit 0 = little endian), then int32 sec, uint32 nanosec.
    BagError if the bytes are too short to hold it.
    """
    if len(data) < 12:
        what = msgtype or 'message'
        raise BagError(f'{len(data)} bytes are too short for a CDR {what} with a header stamp')
    sec, nanosec = struct.unpack_from('<iI' if data[1] & 1 else '>iI', data, 4)
    return int(sec) * 1_000_000_000 + int(nanosec)


def message_class(msgtype: str) -> Any:
    """The rclpy message class for ``'pkg/msg/Name'``; BagError if it cannot be imported."""
    parts = msgtype.split('/')
    if len(parts) != 3 or not all(parts):
        raise BagError(f'message type {msgtype!r} is not of the form pkg/msg/Name')
    package, kind, name = parts
    try:
        return getattr(importlib.import_module(f'{package}.{kind}'), name)
    except (ImportError, AttributeError) as exc:
        raise BagError(f'unknown message type {msgtype!r}: no rclpy class {package}.{kind}.{name}') from exc


def deserialize(data: bytes, msgtype: str) -> Any:
    """CDR bytes -> rclpy message of type ``msgtype``; BagError if the bytes do not decode."""
    cls = message_class(msgtype)
    try:
        return deserialize_message(bytes(data), cls)
    except RuntimeError as exc:
        raise BagError(f'cannot deserialise {len(data)} bytes as {msgtype}: {exc}') from exc


class BagWriteError(BagError):
    """Writing a bag failed (a full disk, an I/O error); the messages written before stay on disk."""


class BagWriter:
    """Write a rosbag2 directory (MCAP by default); use as a context manager.

    ``keep_partial=True`` (recording): on any exception, KeyboardInterrupt or SystemExit in the
    with-block the bag is closed properly (metadata and index written) and keeps every message
    written so far. ``keep_partial=False`` (generated outputs): the bag is written to a temporary
    sibling directory and moved to ``path`` only on a clean close; on error nothing is left.
    ``overwrite=True`` replaces an existing rosbag2 directory at ``path`` (one holding
    ``metadata.yaml``); otherwise an existing path is an error. ``compress=True`` turns on zstd
    chunk compression (MCAP storage; rosbag2's storage-level compression, deterministic).
    ``background=True`` (MCAP): the file writes run on a writer thread, in order, while the caller
    goes on (:class:`mvg_ros.bag.fastwrite.WriteBehind`, at most 256 MB queued); a failed write
    (full disk) is raised by the next :meth:`write_raw` or by :meth:`close`. The file is the same.
    """

    def __init__(
        self,
        path: str | Path,
        storage: str = 'mcap',
        keep_partial: bool = True,
        overwrite: bool = False,
        compress: bool = False,
        background: bool = True,
    ) -> None:
        if storage not in _STORAGES:
            raise BagError(f'{path}: storage {storage!r} not supported; accepted: {", ".join(_STORAGES)}')
        self.path = Path(path)
        self.storage = storage
        self.keep_partial = keep_partial
        self.overwrite = overwrite
        self.compress = compress
        self.background = background and storage == 'mcap'  # sqlite3 connections stay in their thread
        self._behind: WriteBehind | None = None
        self.counts: dict[str, int] = {}
        self._writer: Writer | None = None
        self._tmpdir: Path | None = None
        self._connections: dict[str, Connection] = {}
        self._lock = threading.Lock()
        self._failed: OSError | None = None  # the write error that stopped the bag
        self._writer_failed: Writer | None = None  # its writer, closed as far as the disk allows

    def __enter__(self) -> BagWriter:
        self.open()
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        if exc_type is None or self.keep_partial:
            self.close()
        else:
            self.abort()

    def open(self) -> None:
        """Create the output (called by ``__enter__``)."""
        if self.path.exists():
            if not self.overwrite:
                raise BagError(f'{self.path}: exists already; give --overwrite to replace it')
            if not _replaceable_bag(self.path):
                raise BagError(
                    f'{self.path}: exists and is not a rosbag2 directory; not overwriting (--overwrite '
                    'replaces only a rosbag2 directory: remove it or choose another output)'
                )
        target = self.path
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            if not self.keep_partial or self.path.exists():
                prefix = f'.{self.path.name}.partial-'
                self._tmpdir = Path(tempfile.mkdtemp(prefix=prefix, dir=self.path.parent))
                target = self._tmpdir / self.path.name
        except OSError as exc:  # a read-only or full file system, a parent that is a file, ...
            raise BagError(f'{self.path}: cannot create bag: {exc.strerror or exc}') from exc
        self._writer = PieceWriter(
            target, version=Writer.VERSION_LATEST, storage_plugin=_STORAGES[self.storage]
        )
        if self.compress:
            self._writer.set_compression(CompressionMode.STORAGE, CompressionFormat.ZSTD)
        existed = target.exists()
        try:
            self._writer.open()
        except (WriterError, OSError) as exc:
            self._writer = None
            if not existed:  # remove the half-made directory
                shutil.rmtree(target, ignore_errors=True)
            self._remove_tmp()
            raise BagError(f'{self.path}: cannot create bag: {exc}') from exc
        if self.background:
            self._behind = WriteBehind()

    def _connection(self, topic: str, msgtype: str) -> Connection:
        conn = self._connections.get(topic)
        if conn is not None:
            if conn.msgtype != msgtype:
                raise BagError(f'{self.path}: topic {topic} already holds {conn.msgtype}, not {msgtype}')
            return conn
        assert self._writer is not None
        if msgtype not in TYPESTORE.fielddefs:
            raise BagError(f'{self.path}: unknown message type {msgtype!r} for topic {topic}')
        if self._behind is not None:  # its schema and channel records follow the messages queued so far
            self._behind.flush()
            self._check_behind()
        conn = self._writer.add_connection(topic, msgtype, typestore=TYPESTORE)
        self._connections[topic] = conn
        self.counts[topic] = 0
        return conn

    def write(self, topic: str, msg: Any, stamp_ns: int) -> None:
        """Serialise an rclpy message and write it at log time ``stamp_ns``."""
        self.write_raw(topic, msgtype_of(msg), serialize_message(msg), stamp_ns)

    def write_raw(self, topic: str, msgtype: str, data: bytes | memoryview, stamp_ns: int) -> None:
        """Write CDR bytes of type ``msgtype`` (``'sensor_msgs/msg/Image'``) at ``stamp_ns``.

        The bytes are stored in canonical form: rclpy's serializer leaves CDR alignment padding
        uninitialised (it differs from run to run), so every message is re-serialised with
        rosbags, which writes padding as zeros. Equal messages thus give equal bags. Big arrays
        are not copied for that (:func:`mvg_ros.bag.fastwrite.canonical_pieces`: the same bytes).
        """
        with self._lock:  # subscription callbacks of a multi-threaded executor may record at once
            self._check_behind()
            if self._writer is None:
                raise BagError(f'{self.path}: bag is not open for writing (topic {topic})')
            conn = self._connection(topic, msgtype)
            try:
                canonical = canonical_pieces(TYPESTORE, data, msgtype)
            except (SerdeError, ValueError, IndexError, struct.error) as exc:
                raise BagError(f'{self.path}: topic {topic}: bytes are not a valid {msgtype}: {exc}') from exc
            writer, stamp = self._writer, int(stamp_ns)
            if self._behind is not None:
                if not self._behind.put(lambda: writer.write(conn, stamp, canonical), len(data), topic):
                    self._check_behind()
            else:
                try:
                    writer.write(conn, stamp, canonical)
                except OSError as exc:  # e.g. ENOSPC: keep what is on disk, refuse further writes
                    raise self._write_failed(exc, topic, sum(self.counts.values())) from exc
            self.counts[topic] += 1

    def _write_failed(self, exc: OSError, topic: str, written: int) -> BagWriteError:
        """Stop writing after a failed write; the error to raise (names the topic and how far it got)."""
        self._failed = exc
        self._writer_failed = self._writer
        self._writer = None
        return BagWriteError(
            f'{self.path}: cannot write (topic {topic}, after {written} messages): '
            f'{exc.strerror or exc}; the messages written before stay on disk: recover them with '
            f'`mvg-ros repair {self.path} REPAIRED_BAG`'
        )

    def _check_behind(self) -> None:
        """Raise the writer thread's failure (once): BagWriteError for an OSError, else the exception."""
        behind = self._behind
        if behind is None or behind.error is None:
            return
        self._behind = None
        behind.stop()
        exc = behind.error
        if isinstance(exc, OSError):
            raise self._write_failed(exc, behind.failed_label, behind.done) from exc
        self._writer_failed, self._writer = self._writer, None
        raise exc

    def close(self) -> None:
        """Finish the bag (metadata + index) and move it into place if it was staged.

        Raises BagWriteError if a queued write failed and no write_raw has reported it yet.
        """
        pending: BaseException | None = None  # the writer thread's failure, not reported yet
        with self._lock:
            if self._behind is not None:
                self._behind.flush()
                try:
                    self._check_behind()
                except BaseException as exc:  # raised below, after closing the file
                    pending = exc
                else:
                    self._behind.stop()
                    self._behind = None
            writer, self._writer = self._writer, None
        if writer is None:
            failed, self._writer_failed = self._writer_failed, None
            if failed is not None:  # a write failed: close the file, keep what is on disk
                with contextlib.suppress(WriterError, OSError):
                    failed.close()
            if pending is not None:
                raise pending
            return
        try:
            writer.close()
        except (WriterError, OSError) as exc:
            self._remove_tmp()
            if self._tmpdir is None and self.path.exists():
                raise BagWriteError(
                    f'{self.path}: cannot finish bag: {exc}; the chunks written before stay on disk: '
                    f'recover them with `mvg-ros repair {self.path} REPAIRED_BAG`'
                ) from exc
            raise BagError(f'{self.path}: cannot finish bag: {exc}') from exc
        if self._tmpdir is not None:
            if self.path.exists():
                shutil.rmtree(self.path)
            (self._tmpdir / self.path.name).rename(self.path)
            self._remove_tmp()

    def abort(self) -> None:
        """Drop the output; nothing is kept (``__exit__`` calls it on error if keep_partial=False)."""
        with self._lock:
            behind, self._behind = self._behind, None
            if behind is not None:
                behind.stop(drop=True)
            writer, self._writer = self._writer, None
        if writer is None:
            writer, self._writer_failed = self._writer_failed, None
        if writer is None:
            return
        with contextlib.suppress(WriterError, OSError):
            writer.abort()
        if self._tmpdir is None:  # written in place: open() created the directory, remove it
            shutil.rmtree(self.path, ignore_errors=True)
        self._remove_tmp()

    def _remove_tmp(self) -> None:
        if self._tmpdir is not None:
            shutil.rmtree(self._tmpdir, ignore_errors=True)
            self._tmpdir = None


def check_output_outside(out: str | Path, inp: str | Path, what: str = 'output') -> None:
    """BagError if ``out`` is the input ``inp``, lies inside it, or contains it (it would be replaced)."""
    out_r, in_r = Path(out).resolve(), Path(inp).resolve()
    if out_r == in_r:
        raise BagError(f'{what} {out} is the input {inp}; give another path')
    if in_r in out_r.parents:
        raise BagError(f'{what} {out} is inside the input {inp}; give a path outside it')
    if out_r in in_r.parents:
        raise BagError(f'{what} {out} contains the input {inp}; give a path that does not')


def _footerless(path: Path) -> BagError | None:
    """The error for an MCAP recording that was never finished (no metadata.yaml or no footer)."""
    files = sorted(path.glob('*.mcap')) if path.is_dir() else [path] if path.suffix == '.mcap' else []
    for file in files:
        with file.open('rb') as f:
            if f.read(len(MAGIC)) != MAGIC:
                continue
        missing = ['metadata.yaml'] if path.is_dir() and not (path / 'metadata.yaml').exists() else []
        missing += [] if has_footer(file) else [f'footer in {file.name}']
        if missing:
            return BagError(
                f'{path}: recording was not finished (no {" and no ".join(missing)}: kill -9, a power loss '
                f'or a full disk?); recover it with `mvg-ros repair {path} REPAIRED_BAG`'
            )
    return None


def _replaceable_bag(path: Path) -> bool:
    """A rosbag2 directory, or the directory of a recording that never finished (storage files only)."""
    if not path.is_dir():
        return False
    if (path / 'metadata.yaml').exists():
        return True
    entries = list(path.iterdir())
    storage = ('.mcap', '.db3', '.db3-wal', '.db3-shm', '.db3-journal')
    return bool(entries) and all(p.is_file() and p.name.endswith(storage) for p in entries)


def _is_ros1(path: Path) -> bool:
    """True for a ROS 1 .bag, False for a rosbag2 directory or storage file; BagError for anything else."""
    if not path.exists():
        raise BagError(f'{path}: no such bag (file or rosbag2 directory)')
    if (unfinished := _footerless(path)) is not None:
        raise unfinished
    if path.is_dir() and not (path / 'metadata.yaml').exists():
        raise BagError(f'{path}: not a bag (directory without metadata.yaml)')
    if path.is_file() and path.suffix == '.bag':
        return True
    if path.is_file() and path.suffix not in ('.mcap', '.db3'):
        raise BagError(f'{path}: not a bag (expected a rosbag2 directory, .mcap, .db3 or ROS 1 .bag)')
    return False


def _bad(path: Path, exc: BaseException) -> BagError:
    detail = ' '.join(str(exc).split())  # one line, even for multi-line YAML errors
    hint = ''
    if path.suffix == '.mcap' or (path.is_dir() and any(path.glob('*.mcap'))):
        hint = f'; `mvg-ros repair {path} REPAIRED_BAG` recovers its intact chunks'
    return BagError(f'{path}: truncated or corrupted bag ({type(exc).__name__}: {detail}){hint}')


def _check_topics(path: Path, present: Iterable[str], topics: Iterable[str] | None) -> None:
    if topics is None:
        return
    have = set(present)
    if missing := [t for t in topics if t not in have]:
        raise BagError(f'{path}: topic(s) {", ".join(missing)} absent; bag has {", ".join(sorted(have))}')


def _read_ros2(path: Path, topics: list[str] | None) -> Iterator[BagMessage]:
    try:
        with Reader2(path) as reader:
            _check_topics(path, (c.topic for c in reader.connections), topics)
            conns = [c for c in reader.connections if topics is None or c.topic in topics]
            if not conns:
                return
            for conn, stamp_ns, data in reader.messages(connections=conns):
                yield BagMessage(conn.topic, conn.msgtype, stamp_ns, bytes(data))
    except BagError:
        raise
    except _READ_ERRORS as exc:
        raise _bad(path, exc) from exc


def _ros2_typestore_for(reader: AnyReader) -> Any:
    """JAZZY types plus any type of the ROS 1 bag that JAZZY lacks (copied from the bag)."""
    store = get_typestore(Stores.ROS2_JAZZY)
    for conn in reader.connections:
        msgtype = STATIC_MSGTYPE_RENAMES.get(conn.msgtype, conn.msgtype)
        if msgtype not in store.fielddefs:
            msgdef = reader.typestore.generate_msgdef(conn.msgtype, ros_version=2)[0]
            typs = get_types_from_msg(msgdef, msgtype)
            typs.pop('std_msgs/msg/Header', None)
            store.register(typs)
    return store


def _read_ros1(path: Path, topics: list[str] | None) -> Iterator[BagMessage]:
    try:
        with AnyReader([path]) as reader:
            _check_topics(path, (c.topic for c in reader.connections), topics)
            dst = _ros2_typestore_for(reader)
            cache: dict[str, object] = {}
            converters: dict[str, Any] = {}
            conns = [c for c in reader.connections if topics is None or c.topic in topics]
            if not conns:
                return
            for conn, stamp_ns, raw in reader.messages(connections=conns):
                msgtype = STATIC_MSGTYPE_RENAMES.get(conn.msgtype, conn.msgtype)
                if conn.msgtype not in converters:
                    with contextlib.redirect_stdout(sys.stderr):  # rosbags prints 'will be migrated'
                        converters[conn.msgtype] = generate_message_converter(
                            reader.typestore, dst, conn.msgtype, msgtype, cache, src_is2=False, dst_is2=True
                        )
                yield BagMessage(conn.topic, msgtype, stamp_ns, bytes(converters[conn.msgtype](raw)))
    except BagError:
        raise
    except _READ_ERRORS as exc:
        raise _bad(path, exc) from exc


def read_messages(path: str | Path, topics: Iterable[str] | None = None) -> Iterator[BagMessage]:
    """Yield the bag's messages (CDR) in log-time order, optionally only the named topics.

    BagError if the bag is missing, not a bag, truncated or corrupted, or a named topic is absent.
    """
    path = Path(path)
    ros1_bag = _is_ros1(path)
    wanted = None if topics is None else list(topics)
    return _read_ros1(path, wanted) if ros1_bag else _read_ros2(path, wanted)


def bag_topics(path: str | Path) -> dict[str, tuple[str, int]]:
    """Topic -> (msgtype, message count) from the bag's metadata / index."""
    path = Path(path)
    ros1_bag = _is_ros1(path)
    try:
        if ros1_bag:
            with AnyReader([path]) as ros1:
                return _count(ros1.connections)
        with Reader2(path) as ros2:
            return _count(ros2.connections)
    except BagError:
        raise
    except _READ_ERRORS as exc:
        raise _bad(path, exc) from exc


def _count(connections: Iterable[Connection]) -> dict[str, tuple[str, int]]:
    out: dict[str, tuple[str, int]] = {}
    for conn in connections:
        msgtype = STATIC_MSGTYPE_RENAMES.get(conn.msgtype, conn.msgtype)
        prev = out.get(conn.topic, (msgtype, 0))[1]
        out[conn.topic] = (msgtype, prev + conn.msgcount)
    return out
