"""The front door of the Foxglove server: the WebSocket subprotocol under either of its names.

foxglove-sdk's server (Rust, 0.30.3) accepts only the subprotocols ``foxglove.sdk.v1`` and
``foxglove.sdk.v1.1`` and answers anything else with HTTP 400 (``Missing expected
sec-websocket-protocol header``) before any Python code sees the connection; it has no option to
add another. ``foxglove.sdk.v1`` is the protocol of ``foxglove.websocket.v1`` under a new name
(the same messages and opcodes; Foxglove renamed it with foxglove_bridge 3), and older clients
(Lichtblick before its 2025-12 release, PlotJuggler, roslibjs-foxglove) ask only for the old name.

:class:`SubprotocolFront` listens on the public address and relays each connection to the SDK
server on a private loopback port. It reads the client's HTTP upgrade request; one asking for
``foxglove.websocket.v1`` (and no ``foxglove.sdk.*``) is passed on asking for
``foxglove.sdk.v1`` and the ``101`` answer names ``foxglove.websocket.v1`` again, so the client
gets the subprotocol it asked for. A request naming none of them is answered here with HTTP 400
and a body saying which subprotocols are served, and logged (once per distinct request). After
the handshake the bytes go through unchanged, both ways (a thread per direction).
"""

from __future__ import annotations

import contextlib
import os
import socket
import threading
from collections.abc import Callable

try:
    import fcntl
except ImportError:  # not POSIX: no splice either
    fcntl = None  # type: ignore[assignment]

__all__ = ['LEGACY_SUBPROTOCOL', 'SDK_SUBPROTOCOLS', 'SubprotocolFront', 'rewrite_request']

#: the protocol's name before foxglove-sdk (foxglove_bridge < 3, ws-protocol): asked for by older clients
LEGACY_SUBPROTOCOL = 'foxglove.websocket.v1'
#: the subprotocols foxglove-sdk 0.30.3 accepts itself (the first is the one legacy clients are given)
SDK_SUBPROTOCOLS = ('foxglove.sdk.v1', 'foxglove.sdk.v1.1')
_HEADER = b'sec-websocket-protocol'
_MAX_HEAD = 64 * 1024  # an HTTP upgrade request is a few hundred bytes
_HANDSHAKE_S = 10.0
_CHUNK = 1 << 20


def _split_head(data: bytes) -> tuple[list[bytes], bytes] | None:
    """(head lines without the blank line, bytes after it) once ``data`` holds a whole HTTP head."""
    end = data.find(b'\r\n\r\n')
    if end < 0:
        return None
    return data[:end].split(b'\r\n'), data[end + 4 :]


def _protocols(lines: list[bytes]) -> list[str]:
    """The subprotocols named by every Sec-WebSocket-Protocol header of a request, in order."""
    out: list[str] = []
    for line in lines[1:]:
        name, sep, value = line.partition(b':')
        if sep and name.strip().lower() == _HEADER:
            out += [p.strip() for p in value.decode('latin-1').split(',') if p.strip()]
    return out


def _replace_header(lines: list[bytes], value: str) -> list[bytes]:
    """The head with its Sec-WebSocket-Protocol header(s) replaced by one naming ``value``."""
    kept = [line for line in lines[1:] if line.partition(b':')[0].strip().lower() != _HEADER]
    return [lines[0], *kept, b'Sec-WebSocket-Protocol: ' + value.encode('latin-1')]


def rewrite_request(head: bytes) -> tuple[bytes | None, list[str]]:
    """(the request head to pass to the SDK server or None to refuse, the subprotocols asked for).

    ``head`` ends with its blank line. Unchanged if it asks for a foxglove.sdk subprotocol; asking
    for foxglove.websocket.v1 instead: rewritten to ask for foxglove.sdk.v1; otherwise None.
    """
    split = _split_head(head)
    if split is None:
        return None, []
    lines, _ = split
    asked = _protocols(lines)
    if any(p in SDK_SUBPROTOCOLS for p in asked):
        return head, asked
    if LEGACY_SUBPROTOCOL in asked:
        return b'\r\n'.join(_replace_header(lines, SDK_SUBPROTOCOLS[0])) + b'\r\n\r\n', asked
    return None, asked


def served_text() -> str:
    """The subprotocols served, for logs and refusals."""
    return f'{SDK_SUBPROTOCOLS[0]} (also {SDK_SUBPROTOCOLS[1]}) and its older name {LEGACY_SUBPROTOCOL}'


def _legacy_answer(answer: bytes) -> bytes:
    """The SDK server's answer (head + what followed) with foxglove.sdk.v1 named foxglove.websocket.v1."""
    split = _split_head(answer)
    if split is None or _protocols(split[0]) != [SDK_SUBPROTOCOLS[0]]:
        return answer  # not a 101 naming the subprotocol: passed on as it is
    lines, rest = split
    return b'\r\n'.join(_replace_header(lines, LEGACY_SUBPROTOCOL)) + b'\r\n\r\n' + rest


def _read_head(sock: socket.socket, limit: int = _MAX_HEAD) -> bytes:
    """Bytes from ``sock`` up to and including the first blank line (b'' if it closes or overflows)."""
    data = b''
    while b'\r\n\r\n' not in data:
        chunk = sock.recv(4096)
        if not chunk or len(data) + len(chunk) > limit:
            return b''
        data += chunk
    return data


def _copy(src: socket.socket, dst: socket.socket) -> None:
    """Copy src -> dst until src ends (spliced through a pipe where the OS can: no copy into Python)."""
    if hasattr(os, 'splice') and fcntl is not None:
        r, w = os.pipe()
        try:
            with contextlib.suppress(OSError):
                fcntl.fcntl(w, getattr(fcntl, 'F_SETPIPE_SZ', 1031), _CHUNK)
            flags = getattr(os, 'SPLICE_F_MOVE', 0) | getattr(os, 'SPLICE_F_MORE', 0)
            while n := os.splice(src.fileno(), w, _CHUNK, flags=flags):
                while n:
                    n -= os.splice(r, dst.fileno(), n, flags=flags)
        finally:
            os.close(r)
            os.close(w)
        return
    buf = bytearray(_CHUNK)
    view = memoryview(buf)
    while n := src.recv_into(buf):
        dst.sendall(view[:n])


def _pipe(src: socket.socket, dst: socket.socket) -> None:
    """Copy src -> dst until src ends; then end dst's sending side (the other direction goes on)."""
    with contextlib.suppress(OSError):
        _copy(src, dst)
    for sock, how in ((dst, socket.SHUT_WR), (src, socket.SHUT_RD)):
        with contextlib.suppress(OSError):
            sock.shutdown(how)


class SubprotocolFront:
    """Listen on ``host:port`` and relay each WebSocket connection to ``127.0.0.1:upstream_port``.

    OSError if the address cannot be bound (the caller words it). ``warn`` gets one line per
    distinct refused request. :meth:`stop` closes the listener and every relayed connection.
    """

    def __init__(self, host: str, port: int, upstream_port: int, warn: Callable[[str], None]) -> None:
        family, _, _, _, address = socket.getaddrinfo(
            host, port, type=socket.SOCK_STREAM, flags=socket.AI_PASSIVE
        )[0]
        self._listener = socket.create_server(address[:2], family=family, backlog=64)
        self._listener.settimeout(0.2)  # the accept loop looks at the stop flag between waits
        self.port: int = self._listener.getsockname()[1]
        self._upstream = ('127.0.0.1', upstream_port)
        self._warn = warn
        self._lock = threading.Lock()
        self._sockets: set[socket.socket] = set()
        self._refused: set[tuple[str, ...]] = set()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._accept, name='foxglove-front', daemon=True)
        self._thread.start()

    def _accept(self) -> None:
        while not self._stop.is_set():
            try:
                conn, peer = self._listener.accept()
            except TimeoutError:
                continue
            except OSError:
                return
            threading.Thread(
                target=self._serve, args=(conn, peer), name='foxglove-front', daemon=True
            ).start()

    def _track(self, *socks: socket.socket) -> bool:
        with self._lock:
            if self._stop.is_set():
                return False
            self._sockets.update(socks)
            return True

    def _serve(self, conn: socket.socket, peer: tuple) -> None:
        upstream: socket.socket | None = None
        try:
            if not self._track(conn):
                return
            conn.settimeout(_HANDSHAKE_S)
            head = _read_head(conn)
            if not head:
                return
            end = head.find(b'\r\n\r\n') + 4
            request, asked = rewrite_request(head[:end])
            if request is None:
                self._refuse(conn, peer, asked)
                return
            upstream = socket.create_connection(self._upstream, timeout=_HANDSHAKE_S)
            if not self._track(upstream):
                return
            upstream.sendall(request + head[end:])
            answer = _read_head(upstream)
            if not answer:
                return
            if request != head[:end]:  # asked for the legacy name only: answer with it
                answer = _legacy_answer(answer)
            conn.sendall(answer)
            conn.settimeout(None)
            upstream.settimeout(None)
            back = threading.Thread(target=_pipe, args=(upstream, conn), name='foxglove-front', daemon=True)
            back.start()
            _pipe(conn, upstream)
            back.join()
        except OSError:
            pass
        finally:
            for sock in (conn, upstream):
                if sock is not None:
                    with self._lock:
                        self._sockets.discard(sock)
                    sock.close()

    def _refuse(self, conn: socket.socket, peer: tuple, asked: list[str]) -> None:
        wanted = ', '.join(asked) if asked else 'none'
        body = (
            f'This Foxglove WebSocket server speaks the subprotocol {served_text()}; '
            f'the client asked for: {wanted}.\n'
        ).encode()
        conn.sendall(
            b'HTTP/1.1 400 Bad Request\r\nContent-Type: text/plain; charset=utf-8\r\n'
            b'Content-Length: ' + str(len(body)).encode() + b'\r\nConnection: close\r\n\r\n' + body
        )
        key = tuple(asked)
        with self._lock:
            first = key not in self._refused
            self._refused.add(key)
        if first:
            self._warn(
                f'foxglove: refused a client from {peer[0]}: it asked for the WebSocket subprotocol(s) '
                f'{wanted}; this server speaks {served_text()} (logged once per request)'
            )

    def stop(self) -> None:
        """Stop listening and close every relayed connection (idempotent)."""
        with self._lock:
            self._stop.set()
            socks, self._sockets = list(self._sockets), set()
        self._listener.close()
        for sock in socks:
            try:
                sock.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
        self._thread.join(2.0)
