"""The simulator's MAVLink 2 adapter: sockets, per-link encoders, parsing, routing, streams.

The only module of ``vehicle_sim`` that imports pymavlink (docs/design.md §1, STYLE.md). Everything
leaving it is plain Python: :class:`Incoming` carries a message's type name and fields as a dict,
so the runtime never sees a pymavlink object.

Links (docs/design.md §4): vehicle i (0-based) has

- a companion ("API") link: its own UDP socket (bound to ``companion_bind_base + i``, or an
  ephemeral port) sending to ``companion_host:companion_base + i``;
- a GCS link: all vehicles share one UDP socket bound to ``gcs_bind`` (127.0.0.1:18570) that
  sends to ``gcs_target`` (127.0.0.1:14550) and to every address that recently sent to it (so
  ``udpout:`` clients get their COMMAND_ACKs); what arrives is routed by target_system;
- or, with ``--link tcp``, one TCP server per vehicle on ``tcp_base + 10 i`` (ArduPilot SITL's
  layout) whose clients share one link.

Streams are scheduled in sim time per link (:class:`StreamSchedule`) and sent at world steps, so
a rate above 1/Δt (10 Hz) is capped at one message per step.

Each (vehicle, link) has its own :class:`pymavlink` encoder: its own sequence numbers and, with
a signing key, its own signing link id. With a key every link signs what it sends and rejects
unsigned, wrongly signed and replayed input, counted as ``dropped_unsigned``,
``dropped_bad_signature`` and ``dropped_replayed`` (:mod:`estimator.core.signing`).
"""

from __future__ import annotations

import contextlib
import errno
import logging
import select
import socket
import time
from collections.abc import Callable, Iterable, Iterator, Mapping
from dataclasses import dataclass, field
from typing import Any, Literal

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from estimator.core import signing
from estimator.core.link_ports import companion_link_port
from estimator.core.mavlink_resync import resync_fast

__all__ = [
    "COMPANION_DEFAULT_RATES_HZ",
    "GCS_DEFAULT_RATES_HZ",
    "HULLWATCH_PRODUCT_ID",
    "HULLWATCH_VENDOR_ID",
    "MESSAGE_IDS",
    "STREAMED_MESSAGES",
    "Endpoint",
    "EndpointConfig",
    "Incoming",
    "LinkId",
    "LinkKind",
    "StreamSchedule",
    "data_stream_messages",
    "message_id",
    "message_name",
]

logger = logging.getLogger(__name__)

#: AUTOPILOT_VERSION vendor/product ids naming the Hullwatch simulator ("HW", "SI").
_MAX_DATAGRAM_BYTES = 1400  # a batch is split before it would not fit one Ethernet frame
HULLWATCH_VENDOR_ID = 0x4857
HULLWATCH_PRODUCT_ID = 0x5349

LinkKind = Literal["companion", "gcs", "tcp"]

#: Messages the simulator streams, in send order within a step.
STREAMED_MESSAGES: tuple[str, ...] = (
    "HEARTBEAT",
    "SYS_STATUS",
    "SYSTEM_TIME",
    "GPS_RAW_INT",
    "GPS_GLOBAL_ORIGIN",
    "ATTITUDE",
    "LOCAL_POSITION_NED",
    "GLOBAL_POSITION_INT",
)

#: Default stream rates (Hz, sim time) of a companion link (and a TCP link).
COMPANION_DEFAULT_RATES_HZ: Mapping[str, float] = {
    "HEARTBEAT": 1.0,
    "SYS_STATUS": 1.0,
    "SYSTEM_TIME": 10.0,
    "GPS_RAW_INT": 5.0,
    "GPS_GLOBAL_ORIGIN": 1.0,
    "ATTITUDE": 10.0,
    "LOCAL_POSITION_NED": 10.0,
    "GLOBAL_POSITION_INT": 10.0,
}

#: Default stream rates (Hz, sim time) of a GCS link.
GCS_DEFAULT_RATES_HZ: Mapping[str, float] = {
    "HEARTBEAT": 1.0,
    "SYS_STATUS": 1.0,
    "SYSTEM_TIME": 1.0,
    "GPS_RAW_INT": 2.0,
    "GPS_GLOBAL_ORIGIN": 0.2,
    "ATTITUDE": 4.0,
    "LOCAL_POSITION_NED": 4.0,
    "GLOBAL_POSITION_INT": 4.0,
}

#: MAV_DATA_STREAM groups (REQUEST_DATA_STREAM) → streamed messages, as ArduPilot groups them.
_DATA_STREAMS: Mapping[int, tuple[str, ...]] = {
    1: ("GPS_RAW_INT",),  # RAW_SENSORS
    2: ("SYS_STATUS", "GPS_RAW_INT", "GPS_GLOBAL_ORIGIN"),  # EXTENDED_STATUS
    6: ("GLOBAL_POSITION_INT", "LOCAL_POSITION_NED"),  # POSITION
    10: ("ATTITUDE",),  # EXTRA1
    12: ("SYSTEM_TIME",),  # EXTRA3
}

MESSAGE_IDS: Mapping[str, int] = {
    name: int(getattr(mavlink2, f"MAVLINK_MSG_ID_{name}"))
    for name in (
        *STREAMED_MESSAGES,
        "AUTOPILOT_VERSION",
        "HOME_POSITION",
        "MESSAGE_INTERVAL",
    )
}
_NAMES_BY_ID: Mapping[int, str] = {v: k for k, v in MESSAGE_IDS.items()}

# Addresses that sent to the GCS socket are kept this long (wall s) after they last spoke.
_GCS_PEER_TTL_S = 30.0
# Signing timestamps are in 10 µs units since 2015-01-01.
_SIGNING_EPOCH_S = 1_420_070_400
# Upper bound of datagrams read per socket per poll (keeps one flood from starving the loop).
_MAX_READS_PER_SOCKET = 2000


def message_id(name: str) -> int | None:
    """MAVLink message id of a known message name."""
    return MESSAGE_IDS.get(name)


def message_name(msg_id: int) -> str | None:
    """Name of a message id the simulator can send (stream or REQUEST_MESSAGE), else None."""
    return _NAMES_BY_ID.get(msg_id)


def data_stream_messages(stream_id: int) -> tuple[str, ...]:
    """Messages of a MAV_DATA_STREAM group (0 = ALL: every streamed message but HEARTBEAT)."""
    if stream_id == 0:
        return tuple(m for m in STREAMED_MESSAGES if m != "HEARTBEAT")
    return _DATA_STREAMS.get(stream_id, ())


@dataclass(frozen=True, slots=True)
class LinkId:
    """A vehicle's link: ``vehicle`` is the 0-based index, ``kind`` the link."""

    vehicle: int
    kind: LinkKind


@dataclass(frozen=True, slots=True)
class Incoming:
    """A decoded message addressed to one or more vehicles (translated from pymavlink).

    Attributes
    ----------
    link : LinkId
        Where it arrived; replies go back over ``LinkId(vehicle, link.kind)`` per target.
    vehicles : tuple of int
        0-based indices of the vehicles it is addressed to (target_system routing).
    name : str
        Message type name (e.g. ``COMMAND_LONG``).
    fields : dict
        Field name → value.
    src_system, src_component, seq : int
        Header values of the sender.
    """

    link: LinkId
    vehicles: tuple[int, ...]
    name: str
    fields: dict[str, Any]
    src_system: int
    src_component: int
    seq: int


class StreamSchedule:
    """Per-link stream intervals and due times, in sim time.

    ``interval_s[name]`` ≤ 0 means the stream is off. :meth:`due` returns the messages to send at
    ``t_s`` and moves their due times forward by whole intervals (no burst after a stall).
    """

    def __init__(self, rates_hz: Mapping[str, float]) -> None:
        self.defaults_hz: dict[str, float] = dict(rates_hz)
        self.interval_s: dict[str, float] = {}
        self.next_due_s: dict[str, float] = {}
        for name, rate in rates_hz.items():
            self.set_rate(name, rate, t_s=0.0)

    def set_rate(self, name: str, rate_hz: float, *, t_s: float) -> None:
        """Set one stream's rate (Hz; ≤ 0 stops it); the first message goes out at ``t_s``."""
        self.interval_s[name] = 1.0 / rate_hz if rate_hz > 0 else 0.0
        self.next_due_s[name] = t_s

    def set_interval(self, name: str, interval_us: float, *, t_s: float) -> None:
        """SET_MESSAGE_INTERVAL semantics: −1 off, 0 default rate, > 0 the interval in µs."""
        if interval_us == 0:
            self.set_rate(name, self.defaults_hz.get(name, 0.0), t_s=t_s)
        elif interval_us < 0:
            self.set_rate(name, 0.0, t_s=t_s)
        else:
            self.interval_s[name] = interval_us * 1e-6
            self.next_due_s[name] = t_s

    def interval_us(self, name: str) -> int:
        """MESSAGE_INTERVAL semantics: the interval in µs, −1 if off."""
        interval = self.interval_s.get(name, 0.0)
        return round(interval * 1e6) if interval > 0 else -1

    def due(self, t_s: float, *, tolerance_s: float = 1e-6) -> list[str]:
        """Streams due at ``t_s`` (in :data:`STREAMED_MESSAGES` order)."""
        out: list[str] = []
        for name in STREAMED_MESSAGES:
            interval = self.interval_s.get(name, 0.0)
            if interval <= 0:
                continue
            due = self.next_due_s[name]
            if t_s + tolerance_s >= due:
                out.append(name)
                due += interval
                if due <= t_s + tolerance_s:  # late by more than an interval: re-phase
                    due = t_s + interval
                self.next_due_s[name] = due
        return out


@dataclass(frozen=True, slots=True, kw_only=True)
class EndpointConfig:
    """Addresses and ports of all links (docs/design.md §4 defaults)."""

    vehicles: int
    link: Literal["udp", "tcp"] = "udp"
    companion_host: str = "127.0.0.1"
    #: Per-vehicle companion hosts (vehicle i sends to ``companion_hosts[i]``), e.g. companions
    #: on several machines; empty: every vehicle sends to ``companion_host``.
    companion_hosts: tuple[str, ...] = ()
    companion_base_port: int = 14540
    companion_bind_host: str = "127.0.0.1"
    companion_bind_base_port: int = 0  # 0: ephemeral source ports
    gcs_bind: tuple[str, int] = ("127.0.0.1", 18570)
    gcs_target: tuple[str, int] | None = ("127.0.0.1", 14550)
    tcp_host: str = "127.0.0.1"
    tcp_base_port: int = 5760
    tcp_port_step: int = 10
    signing_key: bytes | None = None

    def __post_init__(self) -> None:
        if self.vehicles < 1 or self.vehicles > 254:
            raise ValueError(f"vehicles must be in [1, 254], got {self.vehicles}")
        if self.link not in ("udp", "tcp"):
            raise ValueError(f"link must be udp or tcp, got {self.link!r}")
        if self.signing_key is not None and len(self.signing_key) != 32:
            raise ValueError("signing_key must be 32 bytes")
        if self.companion_hosts and len(self.companion_hosts) != self.vehicles:
            raise ValueError(
                f"companion_hosts names {len(self.companion_hosts)} host(s) for "
                f"{self.vehicles} vehicle(s): give one host, or one per vehicle"
            )

    def companion_address(self, index: int) -> tuple[str, int]:
        """Where vehicle ``index`` (0-based) sends its companion link."""
        host = self.companion_hosts[index] if self.companion_hosts else self.companion_host
        # The GCS target's port is skipped: a fleet of more than ten would otherwise send
        # vehicle 11's companion link into the ground station's stream (link_ports).
        skip = self.gcs_target[1] if self.gcs_target is not None else None
        return host, companion_link_port(self.companion_base_port, index, skip)


class _NullFile:
    def write(self, data: bytes) -> None:
        return None


def _signing_now() -> int:
    return int(max(time.time() - _SIGNING_EPOCH_S, 0.0) * 100_000)


def _new_mav(
    srcsystem: int,
    srccomponent: int,
    key: bytes | None,
    link_id: int,
    count: Callable[[str], None] | None = None,
) -> Any:
    """An encoder (``count`` None) or a parser whose rejected signatures go to ``count``."""
    mav = mavlink2.MAVLink(_NullFile(), srcSystem=srcsystem, srcComponent=srccomponent)
    mav.robust_parsing = True
    if count is not None:
        resync_fast(mav)  # a parser: junk skipped at C speed, the same messages
    if key is not None:
        mav.signing.secret_key = key
        mav.signing.sign_outgoing = True
        mav.signing.allow_unsigned_callback = None
        mav.signing.link_id = link_id
        mav.signing.timestamp = _signing_now()
        if count is not None:
            _check_signatures(mav, key, count)
    return mav


def _check_signatures(mav: Any, key: bytes, count: Callable[[str], None]) -> None:
    """Check signatures with :func:`signing.check_frame` (wrong key vs replay, both counted)."""

    def check(msgbuf: bytearray, src_system: int, src_component: int) -> bool:
        local_10us = max(int(mav.signing.timestamp), _signing_now())
        result = signing.check_frame(msgbuf, key, mav.signing.stream_timestamps, local_10us)
        if result.verdict != "ok":
            count(f"dropped_{result.verdict}")
            return False
        mav.signing.stream_timestamps[result.stream] = result.timestamp_10us
        mav.signing.timestamp = max(mav.signing.timestamp, result.timestamp_10us)
        return True

    mav.check_signature = check


@dataclass
class _TcpClient:
    sock: socket.socket
    parser: Any
    address: tuple[str, int]


@dataclass
class _UdpSocket:
    sock: socket.socket
    parser: Any
    fixed_targets: list[tuple[str, int]]
    peers: dict[tuple[str, int], float] = field(default_factory=dict)

    def targets(self, now: float) -> list[tuple[str, int]]:
        stale = [a for a, seen in self.peers.items() if now - seen > _GCS_PEER_TTL_S]
        for address in stale:
            del self.peers[address]
        out = list(self.fixed_targets)
        out.extend(a for a in self.peers if a not in out)
        return out


class Endpoint:
    """All MAVLink sockets of the simulator; non-blocking, polled from the runtime's loop.

    Parameters
    ----------
    config : EndpointConfig
    """

    def __init__(self, config: EndpointConfig) -> None:
        self.config = config
        self.counters: dict[str, int] = {}
        self._key = config.signing_key
        self._encoders: dict[LinkId, Any] = {}
        self._companion: list[_UdpSocket] = []
        self._gcs: _UdpSocket | None = None
        self._tcp_servers: list[socket.socket] = []
        self._tcp_clients: list[list[_TcpClient]] = []
        self._closed = False
        self._batch: dict[LinkId, list[bytes]] | None = None
        link_id = 0
        try:
            for i in range(config.vehicles):
                kinds: tuple[LinkKind, ...] = (
                    ("companion", "gcs") if config.link == "udp" else ("tcp",)
                )
                for kind in kinds:
                    link_id += 1
                    self._encoders[LinkId(i, kind)] = _new_mav(i + 1, 1, self._key, link_id)
            if config.link == "udp":
                self._open_udp()
            else:
                self._open_tcp()
        except OSError:
            self.close()
            raise

    # ------------------------------------------------------------------ sockets

    def _udp(self, bind: tuple[str, int]) -> socket.socket:
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        sock.bind(bind)
        sock.setblocking(False)
        return sock

    def _open_udp(self) -> None:
        c = self.config
        for i in range(c.vehicles):
            port = c.companion_bind_base_port + i if c.companion_bind_base_port else 0
            sock = self._udp((c.companion_bind_host, port))
            self._companion.append(
                _UdpSocket(
                    sock=sock,
                    parser=_new_mav(0, 0, self._key, 0, self._count),
                    fixed_targets=[c.companion_address(i)],
                )
            )
        gcs_targets = [c.gcs_target] if c.gcs_target is not None else []
        self._gcs = _UdpSocket(
            sock=self._udp(c.gcs_bind),
            parser=_new_mav(0, 0, self._key, 0, self._count),
            fixed_targets=gcs_targets,
        )

    def _open_tcp(self) -> None:
        c = self.config
        for i in range(c.vehicles):
            server = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            server.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            server.bind((c.tcp_host, c.tcp_base_port + c.tcp_port_step * i))
            server.listen(8)
            server.setblocking(False)
            self._tcp_servers.append(server)
            self._tcp_clients.append([])

    def addresses(self) -> list[str]:
        """One line per vehicle saying where it is reachable."""
        lines: list[str] = []
        c = self.config
        for i in range(c.vehicles):
            if c.link == "tcp":
                host, port = self._tcp_servers[i].getsockname()[:2]
                lines.append(f"vehicle sysid {i + 1}: tcp:{host}:{port}")
            else:
                assert self._gcs is not None
                src = self._companion[i].sock.getsockname()
                gcs = self._gcs.sock.getsockname()
                target = f"{c.gcs_target[0]}:{c.gcs_target[1]}" if c.gcs_target else "none"
                host, port = c.companion_address(i)
                lines.append(
                    f"vehicle sysid {i + 1}: companion udpin:{host}:{port} "
                    f"(from {src[0]}:{src[1]}), "
                    f"GCS udpin:{target} / udpout:{gcs[0]}:{gcs[1]}"
                )
        return lines

    def tcp_ports(self) -> list[int]:
        """Bound TCP ports (``--link tcp``), one per vehicle."""
        return [int(s.getsockname()[1]) for s in self._tcp_servers]

    def gcs_port(self) -> int | None:
        """Bound GCS UDP port."""
        return int(self._gcs.sock.getsockname()[1]) if self._gcs is not None else None

    def companion_ports(self) -> list[int]:
        """Bound companion source ports."""
        return [int(s.sock.getsockname()[1]) for s in self._companion]

    def close(self) -> None:
        """Close every socket (idempotent)."""
        if self._closed:
            return
        self._closed = True
        socks: list[socket.socket] = [u.sock for u in self._companion]
        if self._gcs is not None:
            socks.append(self._gcs.sock)
        socks.extend(self._tcp_servers)
        socks.extend(c.sock for clients in self._tcp_clients for c in clients)
        for sock in socks:
            with contextlib.suppress(OSError):
                sock.close()

    def _count(self, key: str, n: int = 1) -> None:
        self.counters[key] = self.counters.get(key, 0) + n

    # ------------------------------------------------------------------ sending

    def send(self, link: LinkId, name: str, **fields: Any) -> None:
        """Encode ``name`` with ``fields`` on ``link``'s encoder and send it to the link's peers."""
        mav = self._encoders[link]
        msg = getattr(mav, name.lower() + "_encode")(**fields)
        if self._key is not None:
            # Keep the signing clock near the wall clock so new peers accept our stream.
            mav.signing.timestamp = max(mav.signing.timestamp, _signing_now())
        data = msg.pack(mav)
        mav.seq = (mav.seq + 1) % 256
        mav.total_packets_sent += 1
        self._count("sent")
        if self._batch is not None:
            self._batch.setdefault(link, []).append(data)
        else:
            self._transmit(link, data)

    @contextlib.contextmanager
    def batch(self) -> Iterator[None]:
        """Messages sent inside go out together: one datagram (or TCP write) per link.

        Like ArduPilot's streams: a receiver wakes once for a vehicle's step telemetry instead
        of once per message (MAVLink parsers take several packets per datagram). A datagram
        holds at most :data:`_MAX_DATAGRAM_BYTES` (under an Ethernet MTU).
        """
        if self._batch is not None:  # nested: the outer batch sends
            yield
            return
        self._batch = {}
        try:
            yield
        finally:
            pending, self._batch = self._batch, None
            for link, packets in pending.items():
                chunk: list[bytes] = []
                size = 0
                for data in packets:
                    if chunk and size + len(data) > _MAX_DATAGRAM_BYTES:
                        self._transmit(link, b"".join(chunk))
                        chunk, size = [], 0
                    chunk.append(data)
                    size += len(data)
                if chunk:
                    self._transmit(link, b"".join(chunk))

    def _transmit(self, link: LinkId, data: bytes) -> None:
        if link.kind == "tcp":
            clients = self._tcp_clients[link.vehicle]
            for client in list(clients):
                try:
                    client.sock.sendall(data)
                except (BlockingIOError, InterruptedError):
                    self._count("tcp_send_dropped")
                except OSError:
                    self._drop_tcp(link.vehicle, client)
            return
        udp = self._companion[link.vehicle] if link.kind == "companion" else self._gcs
        assert udp is not None
        for address in udp.targets(time.monotonic()):
            try:
                udp.sock.sendto(data, address)
            except (BlockingIOError, InterruptedError):
                self._count("udp_send_dropped")
            except OSError:
                # ICMP port unreachable from an earlier datagram: nobody listens there yet.
                self._count("udp_send_refused")

    # ------------------------------------------------------------------ receiving

    def _sockets(self) -> list[socket.socket]:
        socks = [u.sock for u in self._companion]
        if self._gcs is not None:
            socks.append(self._gcs.sock)
        socks.extend(self._tcp_servers)
        socks.extend(c.sock for clients in self._tcp_clients for c in clients)
        return socks

    def wait(self, timeout_s: float, also: tuple[int, ...] = ()) -> bool:
        """Block up to ``timeout_s`` (wall) until a socket (or a descriptor of ``also``) is
        readable; True if one is."""
        if self._closed:
            return False
        try:
            fds = [s.fileno() for s in self._sockets()] + list(also)
            readable, _, _ = select.select(fds, [], [], max(timeout_s, 0.0))
        except (OSError, ValueError):
            return False
        return bool(readable)

    def poll(self) -> list[Incoming]:
        """Read everything available (non-blocking) and return the routed messages."""
        out: list[Incoming] = []
        for i, udp in enumerate(self._companion):
            self._read_udp(udp, LinkId(i, "companion"), out)
        if self._gcs is not None:
            self._read_udp(self._gcs, None, out)
        for i, server in enumerate(self._tcp_servers):
            self._accept(i, server)
            for client in list(self._tcp_clients[i]):
                self._read_tcp(i, client, out)
        return out

    def _read_udp(self, udp: _UdpSocket, link: LinkId | None, out: list[Incoming]) -> None:
        now = time.monotonic()
        for _ in range(_MAX_READS_PER_SOCKET):
            try:
                data, address = udp.sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                # ICMP errors surface on the next recv; they are not data.
                continue
            self._count("datagrams")
            udp.peers[address[:2]] = now
            # One datagram carries whole frames: reset the parser so a truncated frame cannot
            # swallow the start of the next datagram.
            parser = udp.parser
            parser.buf = bytearray()
            parser.buf_index = 0
            parser.expected_length = mavlink2.HEADER_LEN_V1 + 2
            self._parse(parser, bytes(data), link, out)

    def _accept(self, vehicle: int, server: socket.socket) -> None:
        while True:
            try:
                sock, address = server.accept()
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                return
            sock.setblocking(False)
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            parser = _new_mav(0, 0, self._key, 0, self._count)
            self._tcp_clients[vehicle].append(_TcpClient(sock, parser, address[:2]))
            logger.info("vehicle %d: TCP client %s:%d", vehicle + 1, *address[:2])

    def _drop_tcp(self, vehicle: int, client: _TcpClient) -> None:
        with contextlib.suppress(OSError):
            client.sock.close()
        if client in self._tcp_clients[vehicle]:
            self._tcp_clients[vehicle].remove(client)

    def _read_tcp(self, vehicle: int, client: _TcpClient, out: list[Incoming]) -> None:
        for _ in range(_MAX_READS_PER_SOCKET):
            try:
                data = client.sock.recv(65536)
            except (BlockingIOError, InterruptedError):
                return
            except OSError as exc:
                if exc.errno not in (errno.EAGAIN, errno.EWOULDBLOCK):
                    self._drop_tcp(vehicle, client)
                return
            if not data:
                self._drop_tcp(vehicle, client)
                return
            self._parse(client.parser, data, LinkId(vehicle, "tcp"), out)

    def _parse(self, parser: Any, data: bytes, link: LinkId | None, out: list[Incoming]) -> None:
        try:
            messages = parser.parse_buffer(data) or []
        except Exception:  # pymavlink raises assorted errors on hostile input
            self._count("dropped_parser_error")
            parser.buf = bytearray()
            parser.buf_index = 0
            return
        for msg in messages:
            self._route(msg, link, out)

    def _route(self, msg: Any, link: LinkId | None, out: list[Incoming]) -> None:
        name = msg.get_type()
        if name == "BAD_DATA":
            reason = str(getattr(msg, "reason", ""))
            if "signature" in reason:
                if not signing.is_signed(bytes(getattr(msg, "data", b""))):
                    self._count("dropped_unsigned")  # signed ones: counted by the check
            elif "CRC" in reason:
                self._count("dropped_bad_crc")
            elif "length" in reason:
                self._count("dropped_bad_length")
            else:
                self._count("dropped_garbage")
            return
        if name.startswith("UNKNOWN"):
            self._count("dropped_unknown_id")
            return
        fields = {f: getattr(msg, f) for f in msg.get_fieldnames()}
        target = fields.get("target_system")
        n = self.config.vehicles
        if link is not None:  # a vehicle's own link
            sysid = link.vehicle + 1
            if target is not None and target not in (0, sysid):
                self._count("dropped_other_sysid")
                return
            vehicles: tuple[int, ...] = (link.vehicle,)
            kind: LinkKind = link.kind
            arrival = link
        else:  # shared GCS socket: route by target_system
            kind = "gcs"
            if target is None:
                vehicles = ()  # HEARTBEAT and friends: nothing to act on
            elif target == 0:
                vehicles = tuple(range(n))
            elif 1 <= target <= n:
                vehicles = (target - 1,)
            else:
                self._count("dropped_other_sysid")
                return
            arrival = LinkId(vehicles[0] if vehicles else 0, kind)
        self._count("received")
        if not vehicles:
            return
        out.append(
            Incoming(
                link=arrival,
                vehicles=vehicles,
                name=name,
                fields=fields,
                src_system=int(msg.get_srcSystem()),
                src_component=int(msg.get_srcComponent()),
                seq=int(msg.get_seq()),
            )
        )

    def link_ids(self) -> Iterable[LinkId]:
        """Every (vehicle, link) that has an encoder."""
        return self._encoders.keys()

    def encoder_seq(self, link: LinkId) -> int:
        """Sequence number the next message on ``link`` will carry."""
        return int(self._encoders[link].seq)
