"""Byte-stream links: TCP (a ground station's connection to ArduPilot SITL's 5760) and serial
devices.  The decoder resynchronises on the next frame start.  A stream link that drops (the TCP
peer closes, the serial device vanishes) counts it in ``stats.disconnects``, keeps its file
descriptor number (callers may ``select`` on it throughout: while down it is an idle pipe) and
retries every ``RETRY_S``; what is sent while it is down is counted in ``send_errors`` and dropped.
"""

from __future__ import annotations

import errno
import os
import select
import socket
import termios
import time

from vehicle_agent.links.codec import FrameDecoder
from vehicle_agent.links.endpoint import ConnectionStringError, Endpoint
from vehicle_agent.links.link import MAX_DATAGRAM, MAX_DATAGRAMS_PER_READ, READ_BUDGET_S
from vehicle_agent.links.stats import LinkStats
from vehicle_agent.signing import SigningKey

#: A stream link that is down tries again this often (wall seconds).
RETRY_S = 1.0
#: Bytes a stream link queues while the peer is slow to read; beyond, whole writes are dropped.
STREAM_OUT_LIMIT_BYTES = 64 << 10


class StreamLink:
    """Common part of the byte-stream drivers (TCP, serial): one stable file descriptor number,
    an idle pipe while down, reconnection every :data:`RETRY_S`, an output queue."""

    empty_read_is_eof = True

    def __init__(self, endpoint: Endpoint, clock=time.monotonic, signing: SigningKey | None = None) -> None:
        self.endpoint = endpoint
        self.stats = LinkStats()
        self._clock = clock
        self._decoder = FrameDecoder(signing=signing)
        self._idle_r, self._idle_w = os.pipe()  # never written: select never wakes on it
        self._fd = os.dup(self._idle_r)
        self.connected = False
        self._out = bytearray()
        self._retry_at = 0.0
        self._try_connect()

    # drivers implement these two
    def _open(self) -> int | None:
        """Start opening; return a connected fd, or None if still in progress (or failed)."""
        raise NotImplementedError

    def _poll_open(self) -> int | None:
        """A connected fd once an in-progress open completes; None meanwhile."""
        return None

    def _hung_up(self) -> bool:
        """The device or peer is gone (POLLHUP/POLLERR on our descriptor)."""
        poller = select.poll()
        poller.register(self._fd, select.POLLIN)
        return any(events & (select.POLLHUP | select.POLLERR) for _, events in poller.poll(0))

    def _adopt(self, fd: int) -> None:
        os.dup2(fd, self._fd)
        os.close(fd)
        os.set_blocking(self._fd, False)
        self.connected = True
        self.stats.connects += 1

    def _drop(self) -> None:
        if self.connected:
            self.stats.disconnects += 1
        self.connected = False
        os.dup2(self._idle_r, self._fd)
        self._out.clear()
        self._retry_at = self._clock() + RETRY_S

    def _try_connect(self) -> None:
        if self.connected:
            return
        fd = self._poll_open()
        if fd is None and self._clock() >= self._retry_at:
            self._retry_at = self._clock() + RETRY_S
            fd = self._open()
        if fd is not None:
            self._adopt(fd)

    def fileno(self) -> int:
        return self._fd

    def send_bytes(self, data: bytes, frames: int = 1) -> None:
        if not self.connected or len(self._out) + len(data) > STREAM_OUT_LIMIT_BYTES:
            self.stats.send_errors += 1
            return
        self._out += data
        self.stats.messages_out += frames
        self.stats.datagrams_out += 1
        self._flush()

    def _flush(self) -> None:
        while self._out and self.connected:
            try:
                written = os.write(self._fd, self._out)
            except BlockingIOError:
                return
            except OSError:
                self._drop()
                return
            del self._out[:written]

    def receive(self, budget_s: float = READ_BUDGET_S, max_datagrams: int = MAX_DATAGRAMS_PER_READ) -> list:
        """The messages in the bytes waiting (non-blocking), at most ``max_datagrams`` reads or
        ``budget_s`` of wall time; also where a link that is down retries."""
        self._try_connect()
        if not self.connected:
            return []
        self._flush()
        messages = []
        deadline_s = time.monotonic() + budget_s
        for _ in range(max_datagrams):
            try:
                data = os.read(self._fd, MAX_DATAGRAM)
            except BlockingIOError:
                break
            except OSError:  # EIO: the USB device went away; ECONNRESET
                self._drop()
                break
            if not data:  # TCP: the peer closed; a tty says 0 both when idle and when hung up
                if self.empty_read_is_eof or self._hung_up():
                    self._drop()
                break
            self.stats.bytes_in += len(data)
            messages.extend(self._decoder.decode(data, self.stats))
            if time.monotonic() >= deadline_s:
                break
        return messages

    def close(self) -> None:
        for fd in (self._fd, self._idle_r, self._idle_w):
            try:
                os.close(fd)
            except OSError:
                pass


class TcpLink(StreamLink):
    """``tcp:HOST:PORT``: a TCP client, as ground stations connect to ArduPilot SITL's 5760."""

    def __init__(self, endpoint: Endpoint, clock=time.monotonic, signing: SigningKey | None = None) -> None:
        if endpoint.kind != "tcp":
            raise ConnectionStringError(f"{endpoint} is not a TCP connection string")
        try:
            self._address = (socket.gethostbyname(endpoint.host), endpoint.port)
        except OSError as error:
            raise ConnectionStringError(f"{endpoint}: cannot resolve {endpoint.host!r} ({error})") from None
        self._pending: socket.socket | None = None
        super().__init__(endpoint, clock, signing)

    def _open(self) -> int | None:
        sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        sock.setblocking(False)
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)  # MAVLink frames are small
        code = sock.connect_ex(self._address)
        if code == 0:
            return sock.detach()
        if code in (errno.EINPROGRESS, errno.EWOULDBLOCK):
            self._pending = sock
            return None
        sock.close()
        return None

    def _poll_open(self) -> int | None:
        if self._pending is None:
            return None
        _, writable, _ = select.select([], [self._pending], [], 0.0)
        if not writable:
            return None
        sock, self._pending = self._pending, None
        if sock.getsockopt(socket.SOL_SOCKET, socket.SO_ERROR) != 0:
            sock.close()  # refused: retry later
            return None
        return sock.detach()

    def close(self) -> None:
        if self._pending is not None:
            self._pending.close()
        super().close()


class SerialLink(StreamLink):
    """A serial device (``/dev/ttyACM0,57600``): raw 8N1 at the given baud, non-blocking.  A
    vanished device shows as EIO/ENXIO on read (then it is reopened when it comes back)."""

    empty_read_is_eof = False

    def __init__(self, endpoint: Endpoint, clock=time.monotonic, signing: SigningKey | None = None) -> None:
        if endpoint.kind != "serial":
            raise ConnectionStringError(f"{endpoint} is not a serial connection string")
        self._speed = getattr(termios, f"B{endpoint.baud}", None)
        if self._speed is None:
            raise ConnectionStringError(f"{endpoint}: baud rate {endpoint.baud} is not one this system supports")
        if not os.path.exists(endpoint.device):
            raise ConnectionStringError(f"{endpoint}: no such device {endpoint.device!r}")
        self._last_error = ""
        super().__init__(endpoint, clock, signing)
        if not self.connected:
            self.close()
            raise ConnectionStringError(f"{endpoint}: cannot open {endpoint.device!r} ({self._last_error})")

    def _open(self) -> int | None:
        try:
            fd = os.open(self.endpoint.device, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
        except OSError as error:
            self._last_error = os.strerror(error.errno) if error.errno else str(error)
            return None
        try:
            attrs = termios.tcgetattr(fd)
            attrs[0] = 0  # iflag: no translation, no flow control
            attrs[1] = 0  # oflag: raw output
            attrs[2] = termios.CS8 | termios.CREAD | termios.CLOCAL  # 8N1, ignore modem lines
            attrs[3] = 0  # lflag: no echo, not canonical, no signals
            attrs[4] = attrs[5] = self._speed
            attrs[6][termios.VMIN], attrs[6][termios.VTIME] = 1, 0  # non-blocking reads say EAGAIN
            termios.tcsetattr(fd, termios.TCSANOW, attrs)
        except termios.error as error:
            os.close(fd)
            self._last_error = f"not a terminal: {error}"
            return None
        return fd
