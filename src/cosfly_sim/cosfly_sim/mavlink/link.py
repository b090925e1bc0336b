"""A MAVLink link: a byte transport (TCP, UDP or serial) plus pymavlink's MAVLink 2 codec.

URLs follow pymavlink's mavutil spelling:

- ``tcp:HOST:PORT``     connect to a TCP server (ArduPilot SITL listens on tcp:127.0.0.1:5760)
- ``tcpin:HOST:PORT``   listen for one TCP client (newest client wins)
- ``udpin:HOST:PORT``   bind and answer the last sender (PX4 SITL sends to udp 14540)
- ``udpout:HOST:PORT``  send to a fixed address
- anything else         handed to ``pymavlink.mavutil.mavlink_connection`` (serial ports)

We own the sockets instead of using mavutil's TCP/UDP classes so that a closed TCP peer is
noticed (mavutil keeps reading an EOF socket and prints to stdout) and reconnects cleanly.
Garbage and malformed frames come out of the parser as BAD_DATA messages, which are
counted and dropped here; nothing on the wire can raise out of ``poll``.
"""

from __future__ import annotations

import contextlib
import logging
import select
import socket
import threading
from dataclasses import dataclass

from pymavlink.dialects.v20 import ardupilotmega as mavlink

log = logging.getLogger(__name__)

DEFAULT_URLS = {"ardupilot": "tcp:127.0.0.1:5760", "px4": "udpin:127.0.0.1:14540"}
_UDP_MAX = 65535


class LinkClosed(OSError):
    """The transport lost its peer (TCP EOF or reset)."""


def _host_port(rest: str) -> tuple[str, int]:
    host, _, port = rest.rpartition(":")
    if not host or not port.isdigit():
        raise ValueError(f"expected HOST:PORT, got {rest!r}")
    return host, int(port)


class _TcpClient:
    def __init__(self, host: str, port: int, connect_timeout: float = 1.0):
        self.sock = socket.create_connection((host, port), timeout=connect_timeout)
        self.sock.setblocking(False)
        self.sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)

    def fileno(self) -> int:
        return self.sock.fileno()

    def read(self) -> bytes:
        try:
            data = self.sock.recv(_UDP_MAX)
        except (BlockingIOError, InterruptedError):
            return b""
        except OSError as exc:
            raise LinkClosed(str(exc)) from exc
        if not data:
            raise LinkClosed("peer closed the TCP connection")
        return data

    def write(self, data: bytes) -> None:
        try:
            self.sock.sendall(data)
        except (BlockingIOError, InterruptedError):
            pass  # a full send buffer drops this frame; the next setpoint replaces it
        except OSError as exc:
            raise LinkClosed(str(exc)) from exc

    def close(self) -> None:
        self.sock.close()


class _TcpServer:
    """Listens; the newest accepted client is the peer (a reconnecting GCS replaces the old)."""

    def __init__(self, host: str, port: int):
        self.listener = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self.listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.listener.bind((host, port))
        self.listener.listen(1)
        self.listener.setblocking(False)
        self.peer: socket.socket | None = None

    def fileno(self) -> int:
        return self.peer.fileno() if self.peer is not None else self.listener.fileno()

    def read(self) -> bytes:
        try:
            conn, _ = self.listener.accept()
            conn.setblocking(False)
            if self.peer is not None:
                self.peer.close()
            self.peer = conn
        except (BlockingIOError, InterruptedError):
            pass
        if self.peer is None:
            return b""
        try:
            data = self.peer.recv(_UDP_MAX)
        except (BlockingIOError, InterruptedError):
            return b""
        except OSError:
            data = b""
        if not data:
            self.peer.close()
            self.peer = None
        return data

    def write(self, data: bytes) -> None:
        if self.peer is None:
            return
        try:
            self.peer.sendall(data)
        except (BlockingIOError, InterruptedError):
            pass
        except OSError:
            self.peer.close()
            self.peer = None

    def close(self) -> None:
        if self.peer is not None:
            self.peer.close()
        self.listener.close()


class _Udp:
    datagrams = True  # each read is whole frames: parse it on its own

    def __init__(self, host: str, port: int, listen: bool):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        if listen:
            self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            self.sock.bind((host, port))
            self.peer: tuple[str, int] | None = None
        else:
            self.peer = (host, port)
        self.listen = listen
        self.sock.setblocking(False)

    def fileno(self) -> int:
        return self.sock.fileno()

    def read(self) -> bytes:
        try:
            data, addr = self.sock.recvfrom(_UDP_MAX)
        except (BlockingIOError, InterruptedError, ConnectionRefusedError):
            return b""
        if self.listen:
            self.peer = addr
        return data

    def write(self, data: bytes) -> None:
        if self.peer is None:
            return  # udpin: we learn where to send from the first packet received
        with contextlib.suppress(OSError):  # UDP is best effort; a lost peer shows as link loss
            self.sock.sendto(data, self.peer)

    def close(self) -> None:
        self.sock.close()


class _Mavutil:
    """Serial (and other) devices through pymavlink's mavutil; used as a byte pipe."""

    def __init__(self, url: str):
        from pymavlink import mavutil

        device, _, baud = url.partition(",")
        self.conn = mavutil.mavlink_connection(device, baud=int(baud or 57600))

    def fileno(self) -> int | None:
        return self.conn.fd

    def read(self) -> bytes:
        return bytes(self.conn.recv() or b"")

    def write(self, data: bytes) -> None:
        self.conn.write(data)

    def close(self) -> None:
        self.conn.close()


def open_transport(url: str):
    scheme, _, rest = url.partition(":")
    if scheme == "tcp":
        return _TcpClient(*_host_port(rest))
    if scheme == "tcpin":
        return _TcpServer(*_host_port(rest))
    if scheme in ("udpin", "udp"):
        return _Udp(*_host_port(rest), listen=True)
    if scheme == "udpout":
        return _Udp(*_host_port(rest), listen=False)
    return _Mavutil(url)


@dataclass
class LinkCounters:
    bytes_in: int = 0
    messages_in: int = 0
    bad_data: int = 0
    messages_out: int = 0
    opens: int = 0  # transport (re)opens


class MavlinkLink:
    """One MAVLink endpoint. ``poll`` waits for bytes (or ``wake``) and returns parsed
    messages; ``send`` packs and writes a message. Thread-safe for one reader and any
    number of senders."""

    def __init__(self, url: str, source_system: int = 255, source_component: int = 191):
        self.url = url
        # Separate packer (our sequence numbers) and parser (reset on reconnect / per datagram).
        self.codec = mavlink.MAVLink(None, srcSystem=source_system, srcComponent=source_component)
        self._parser = self._fresh_parser()
        self.counters = LinkCounters()
        self._transport = None
        self._send_lock = threading.Lock()
        self._wake_r, self._wake_w = socket.socketpair()
        self._wake_r.setblocking(False)
        self._wake_w.setblocking(False)

    # -- transport lifetime ---------------------------------------------------------------
    @property
    def is_open(self) -> bool:
        return self._transport is not None

    def open(self) -> None:
        """Open the transport; raises OSError (e.g. TCP connection refused)."""
        self.close_transport()
        self._transport = open_transport(self.url)
        self._parser = self._fresh_parser()

    @staticmethod
    def _fresh_parser():
        parser = mavlink.MAVLink(None)
        parser.robust_parsing = True  # bad bytes come out as BAD_DATA instead of raising
        return parser

    def close_transport(self) -> None:
        transport, self._transport = self._transport, None
        if transport is not None:
            with contextlib.suppress(OSError):
                transport.close()

    def close(self) -> None:
        self.close_transport()
        self._wake_r.close()
        self._wake_w.close()

    # -- I/O --------------------------------------------------------------------------------
    def wake(self) -> None:
        """Make a blocked ``poll`` return now (e.g. a new command wants sending)."""
        with contextlib.suppress(OSError):
            self._wake_w.send(b"x")

    def poll(self, timeout: float) -> list:
        """Wait up to ``timeout`` s for input; return the valid messages parsed from it.

        Raises LinkClosed when a stream peer went away (the transport is closed then)."""
        transport = self._transport
        fds = [self._wake_r]
        fd = transport.fileno() if transport is not None else None
        if fd is not None:
            fds.append(fd)
        try:
            ready, _, _ = select.select(fds, [], [], max(0.0, timeout))
        except (OSError, ValueError):
            ready = []
        if self._wake_r in ready:
            try:
                while self._wake_r.recv(4096):
                    pass
            except (BlockingIOError, OSError):
                pass
        if transport is None or (fd is not None and fd not in ready):
            return []
        messages = []
        for _ in range(64):  # drain what is buffered, bounded so one peer cannot starve us
            try:
                data = transport.read()
            except LinkClosed:
                self.close_transport()
                raise
            if not data:
                break
            messages.extend(self._parse(data, getattr(transport, "datagrams", False)))
        return messages

    def _parse(self, data: bytes, datagram: bool = False) -> list:
        self.counters.bytes_in += len(data)
        if datagram:
            # A datagram holds whole frames, so a broken one must not swallow the next
            # datagram's bytes (a stream parser waiting for a bogus length would).
            self._parser = self._fresh_parser()
        try:
            parsed = self._parser.parse_buffer(data) or []
        except Exception as exc:  # the parser must never take the bridge down
            log.warning("MAVLink parser error (%s); resetting the parser", exc)
            self.counters.bad_data += 1
            self._parser = self._fresh_parser()
            return []
        good = []
        for msg in parsed:
            kind = msg.get_type()
            if kind == "BAD_DATA" or kind.startswith("UNKNOWN"):
                self.counters.bad_data += 1
                continue
            good.append(msg)
        self.counters.messages_in += len(good)
        return good

    def send(self, msg) -> bool:
        """Pack and write one message; False when there is no open transport."""
        with self._send_lock:
            transport = self._transport
            if transport is None:
                return False
            try:
                transport.write(msg.pack(self.codec))
            except LinkClosed:
                return False
            self.counters.messages_out += 1
            return True
