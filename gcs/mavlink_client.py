"""The ground station's MAVLink adapter: the only pymavlink import of ``gcs`` (design §1, §4).

:class:`MavlinkClient` opens a pymavlink connection from a URL users know (``udpin:``,
``udpout:``, ``udp:``, ``udpbcast:``, ``tcp:``, ``tcpin:``, or a serial device with a baud rate,
checked by :func:`parse_url`), sends as the GCS (sysid 255, component 190) and is polled
non-blocking from the caller's loop. It may hold several links (one per SITL instance), keep
``tcp:`` links to vehicles not up yet retrying quietly, and forward every frame received, byte
for byte, to output links. What leaves it is plain Python: :class:`VehicleView` (per
sysid: autopilot, type, mode, armed, position, speed, link age, packet loss) and
:class:`AckResult`, so pymavlink objects never reach the monitor or the commands.

Pure parts (no sockets, importable without side effects beyond pymavlink's dialect): the mode
tables (:func:`mode_name`, :func:`mode_request`), :class:`SequenceLoss` (loss from one stream's
8-bit sequence numbers) and :func:`parse_url`.
"""

from __future__ import annotations

import contextlib
import dataclasses
import errno
import logging
import math
import os
import select
import socket
import struct
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Final, Literal

from estimator.core.mavlink_url import MavlinkUrl, UrlError, parse_url

os.environ.setdefault("MAVLINK20", "1")

from pymavlink import mavutil  # after MAVLINK20 is set

from estimator.core import signing
from estimator.core.mavlink_resync import resync_fast

__all__ = [
    "ARDUCOPTER_MODES",
    "GCS_COMPONENT",
    "GCS_SYSID",
    "MAV_RESULT_NAMES",
    "PX4_MODES",
    "AckResult",
    "Frame",
    "LinkError",
    "LinkStatus",
    "MavlinkClient",
    "MavlinkUrl",
    "ModeRequest",
    "SequenceLoss",
    "TlogRecorder",
    "UrlError",
    "VehicleView",
    "autopilot_name",
    "known_mode_names",
    "mode_name",
    "mode_request",
    "parse_url",
    "read_tlog",
    "tlog_heartbeats",
]

_LOG = logging.getLogger(__name__)
_M: Any = mavutil.mavlink

GCS_SYSID: Final = 255
GCS_COMPONENT: Final = 190  # MAV_COMP_ID_MISSIONPLANNER

MAV_AUTOPILOT_GENERIC: Final = 0
MAV_AUTOPILOT_ARDUPILOTMEGA: Final = 3
MAV_AUTOPILOT_INVALID: Final = 8
MAV_AUTOPILOT_PX4: Final = 12
_MAV_TYPE_GCS: Final = 6
_ADSB_COMP: Final = 156  # MAV_COMP_ID_ADSB
_MAV_MODE_FLAG_CUSTOM_MODE_ENABLED: Final = 1
_MAV_MODE_FLAG_SAFETY_ARMED: Final = 128
_MAV_RESULT_IN_PROGRESS: Final = 5

MAV_CMD_NAV_RETURN_TO_LAUNCH: Final = 20
MAV_CMD_NAV_LAND: Final = 21
MAV_CMD_NAV_TAKEOFF: Final = 22
MAV_CMD_DO_SET_MODE: Final = 176
MAV_CMD_COMPONENT_ARM_DISARM: Final = 400

#: ArduCopter custom_mode numbers (ArduCopter ``mode.h``).
ARDUCOPTER_MODES: Final[Mapping[str, int]] = {
    "STABILIZE": 0,
    "ACRO": 1,
    "ALT_HOLD": 2,
    "AUTO": 3,
    "GUIDED": 4,
    "LOITER": 5,
    "RTL": 6,
    "CIRCLE": 7,
    "LAND": 9,
    "DRIFT": 11,
    "SPORT": 13,
    "FLIP": 14,
    "AUTOTUNE": 15,
    "POSHOLD": 16,
    "BRAKE": 17,
    "THROW": 18,
    "AVOID_ADSB": 19,
    "GUIDED_NOGPS": 20,
    "SMART_RTL": 21,
    "FLOWHOLD": 22,
    "FOLLOW": 23,
    "ZIGZAG": 24,
    "SYSTEMID": 25,
    "AUTOROTATE": 26,
    "AUTO_RTL": 27,
    "TURTLE": 28,
}
_ARDUCOPTER_NAMES: Final[Mapping[int, str]] = {v: k for k, v in ARDUCOPTER_MODES.items()}

#: PX4 modes as (main_mode, sub_mode); custom_mode = main << 16 | sub << 24 (px4_custom_mode.h).
PX4_MODES: Final[Mapping[str, tuple[int, int]]] = {
    "MANUAL": (1, 0),
    "ALTCTL": (2, 0),
    "POSCTL": (3, 0),
    "AUTO.READY": (4, 1),
    "AUTO.TAKEOFF": (4, 2),
    "AUTO.LOITER": (4, 3),
    "AUTO.MISSION": (4, 4),
    "AUTO.RTL": (4, 5),
    "AUTO.LAND": (4, 6),
    "AUTO.FOLLOW_TARGET": (4, 8),
    "AUTO.PRECLAND": (4, 9),
    "ACRO": (5, 0),
    "OFFBOARD": (6, 0),
    "STABILIZED": (7, 0),
}
_PX4_NAMES: Final[Mapping[tuple[int, int], str]] = {v: k for k, v in PX4_MODES.items()}
_PX4_MAIN_NAMES: Final[Mapping[int, str]] = {
    1: "MANUAL",
    2: "ALTCTL",
    3: "POSCTL",
    4: "AUTO",
    5: "ACRO",
    6: "OFFBOARD",
    7: "STABILIZED",
    8: "RATTITUDE",
}

MAV_RESULT_NAMES: Final[Mapping[int, str]] = {
    0: "ACCEPTED",
    1: "TEMPORARILY_REJECTED",
    2: "DENIED",
    3: "UNSUPPORTED",
    4: "FAILED",
    5: "IN_PROGRESS",
    6: "CANCELLED",
}

_AUTOPILOT_NAMES: Final[Mapping[int, str]] = {
    0: "generic",
    3: "ArduPilot",
    8: "none",
    12: "PX4",
}


class LinkError(RuntimeError):
    """The link could not be opened or used (port in use, host unknown, …): one line."""


def autopilot_name(autopilot: int | None) -> str:
    """``HEARTBEAT.autopilot`` as a short name (``ArduPilot``, ``PX4``, ``autopilot 7``)."""
    if autopilot is None:
        return "?"
    return _AUTOPILOT_NAMES.get(autopilot, f"autopilot {autopilot}")


def mode_name(autopilot: int, custom_mode: int, base_mode: int = 1) -> str:
    """Name of a HEARTBEAT's mode for ArduCopter (custom mode numbers) or PX4 (main/sub modes).

    Unknown numbers come back as ``MODE(n)``; without the custom-mode flag, ``BASE(n)``.
    """
    if not base_mode & _MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
        return f"BASE({base_mode})"
    if autopilot == MAV_AUTOPILOT_PX4:
        main, sub = (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF
        name = _PX4_NAMES.get((main, sub)) or _PX4_NAMES.get((main, 0))
        if name is not None:
            return name
        main_name = _PX4_MAIN_NAMES.get(main)
        return f"{main_name}.{sub}" if main_name is not None else f"MODE({custom_mode})"
    return _ARDUCOPTER_NAMES.get(custom_mode, f"MODE({custom_mode})")


@dataclass(frozen=True, slots=True)
class ModeRequest:
    """What to send to switch to a mode: MAV_CMD_DO_SET_MODE param1..3 and SET_MODE fields."""

    name: str
    base_mode: int
    custom_mode: int
    params: tuple[float, float, float]


def known_mode_names() -> tuple[str, ...]:
    """Every mode name :func:`mode_request` knows (ArduCopter first, then PX4)."""
    return (*ARDUCOPTER_MODES, *(n for n in PX4_MODES if n not in ARDUCOPTER_MODES))


def mode_request(autopilot: int, name: str) -> ModeRequest:
    """The mode change for ``name`` (case-insensitive) on an ArduPilot or PX4 vehicle.

    Raises
    ------
    ValueError
        If the autopilot has no such mode (the message lists the known ones).
    """
    key = name.strip().upper()
    flag = _MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    if autopilot == MAV_AUTOPILOT_PX4:
        if key not in PX4_MODES:
            raise ValueError(f"unknown PX4 mode {name!r}; known: {', '.join(PX4_MODES)}")
        main, sub = PX4_MODES[key]
        return ModeRequest(
            key, flag, main << 16 | sub << 24, (float(flag), float(main), float(sub))
        )
    if key not in ARDUCOPTER_MODES:
        raise ValueError(f"unknown ArduCopter mode {name!r}; known: {', '.join(ARDUCOPTER_MODES)}")
    number = ARDUCOPTER_MODES[key]
    return ModeRequest(key, flag, number, (float(flag), float(number), 0.0))


class SequenceLoss:
    """Packet loss of one MAVLink stream (one sender's (sysid, compid)) from its 8-bit ``seq``.

    A gap of g packets between consecutive sequence numbers counts g as lost; a repeated number
    (a duplicate) counts nothing. Reordering is rare on the links used and reads as loss.
    """

    __slots__ = ("_last", "lost", "received")

    def __init__(self) -> None:
        self._last: int | None = None
        self.received = 0
        self.lost = 0

    def update(self, seq: int) -> int:
        """Account for one received packet; return how many were lost just before it."""
        seq &= 0xFF
        self.received += 1
        last, self._last = self._last, seq
        if last is None:
            return 0
        gap = (seq - last - 1) & 0xFF
        if gap == 0xFF:  # the same number again: a duplicate, not 255 losses
            return 0
        self.lost += gap
        return gap

    @property
    def loss_fraction(self) -> float:
        """lost / (lost + received); 0 before anything arrived."""
        total = self.lost + self.received
        return self.lost / total if total else 0.0


@dataclass(slots=True)
class VehicleView:
    """What the GCS knows about one vehicle (sysid), from its autopilot component's messages.

    Times are the client's clock (monotonic wall seconds); positions are the autopilot's own
    (GLOBAL_POSITION_INT: WGS84 and height above home; LOCAL_POSITION_NED: its local origin).
    """

    sysid: int
    autopilot: int | None = None
    vehicle_type: int | None = None
    base_mode: int = 0
    custom_mode: int | None = None
    system_status: int | None = None
    heartbeats: int = 0
    first_seen_s: float = 0.0
    last_seen_s: float = 0.0
    last_heartbeat_s: float | None = None
    lat_deg: float | None = None
    lon_deg: float | None = None
    altitude_m: float | None = None
    height_m: float | None = None
    ground_speed_mps: float | None = None
    local_ned_m: tuple[float, float, float] | None = None
    battery_remaining_pct: int | None = None
    last_text: str | None = None
    received: int = 0
    lost: int = 0

    @property
    def armed(self) -> bool:
        return bool(self.base_mode & _MAV_MODE_FLAG_SAFETY_ARMED)

    @property
    def mode(self) -> str:
        if self.custom_mode is None:
            return "?"
        return mode_name(self.autopilot or 0, self.custom_mode, self.base_mode)

    @property
    def loss_fraction(self) -> float:
        total = self.lost + self.received
        return self.lost / total if total else 0.0

    def snapshot(self) -> VehicleView:
        """A copy that later messages do not change."""
        return dataclasses.replace(self)


@dataclass(frozen=True, slots=True)
class AckResult:
    """The outcome of one command to one vehicle: ``result`` is MAV_RESULT, None on timeout."""

    sysid: int
    command: int
    result: int | None

    @property
    def accepted(self) -> bool:
        return self.result == 0

    @property
    def result_name(self) -> str:
        if self.result is None:
            return "TIMEOUT"
        return MAV_RESULT_NAMES.get(self.result, f"RESULT({self.result})")


@dataclass(slots=True)
class _Pending:
    sysid: int
    command: int
    params: tuple[float, ...]
    sent_s: float
    confirmation: int = 0
    result: int | None = None
    done: bool = False


@dataclass(slots=True)
class _Counters:
    values: dict[str, int] = field(default_factory=dict)

    def add(self, key: str, n: int = 1) -> None:
        self.values[key] = self.values.get(key, 0) + n


def _resolve(host: str) -> None:
    try:
        socket.getaddrinfo(host, None, socket.AF_INET)
    except (socket.gaierror, UnicodeError) as exc:
        raise LinkError(f"cannot resolve host {host!r}: {exc.args[-1]}") from None


def _probe_bind(url: MavlinkUrl) -> None:
    """Fail fast with a clear line if a UDP listen port is taken (pymavlink sets SO_REUSEADDR,
    which on Linux lets a second socket share a port silently and steal its datagrams)."""
    if url.kind not in ("udpin",) or url.port == 0:
        return
    probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        probe.bind((url.host, url.port))
    except OSError as exc:
        if exc.errno == errno.EADDRINUSE:
            raise LinkError(
                f"cannot listen on {url.host}:{url.port} (UDP): address already in use "
                "(another ground station or monitor holds it; choose another port with --mavlink)"
            ) from None
        raise LinkError(f"cannot listen on {url.host}:{url.port} (UDP): {exc.strerror}") from None
    finally:
        probe.close()


#: A ``tcp:`` link that is down tries again this often [s] (a vehicle not up yet, or restarting).
_TCP_RETRY_S: Final = 0.5
#: One non-blocking TCP connect is given up after this long [s] (a host that drops SYNs).
_TCP_CONNECT_TIMEOUT_S: Final = 3.0
#: Bytes queued for a ``tcp:`` peer that reads slower than we write; beyond, frames are dropped.
_TCP_BACKLOG_MAX_BYTES: Final = 1 << 20
#: Reads of an output link per poll (what its peer sends is discarded; see :class:`_Link`).
_OUTPUT_DRAIN_READS: Final = 64


def _open_connection(url: MavlinkUrl, source_system: int, source_component: int) -> Any:
    """pymavlink's connection for ``url``, opened now (a refused ``tcp:`` is a LinkError)."""
    try:
        with contextlib.redirect_stdout(None):  # pymavlink prints its TCP retries
            return mavutil.mavlink_connection(
                url.connection,
                baud=url.baud_or(115200),
                source_system=source_system,
                source_component=source_component,
                robust_parsing=True,
                retries=0,
                reconnect_delay=0.2,
            )
    except OSError as exc:
        reason = exc.strerror or str(exc)
        raise LinkError(f"cannot open MAVLink {url.text}: {reason}") from None
    except Exception as exc:  # pymavlink/serial raise assorted types
        raise LinkError(f"cannot open MAVLink {url.text}: {exc}") from None


class _TcpPeer(mavutil.mavtcp):  # type: ignore[misc]  # pymavlink is untyped
    """pymavlink's ``tcp:`` connection around a socket connected by :class:`_Link` (without
    blocking). A closed or reset peer sets :attr:`peer_lost` instead of pymavlink's printed,
    blocking reconnect; writes are queued (bounded) so a full socket never cuts a frame."""

    def __init__(
        self, sock: socket.socket, url: MavlinkUrl, *, source_system: int, source_component: int
    ) -> None:
        self._adopt: socket.socket | None = sock
        self.peer_lost = False
        self._backlog = bytearray()
        self.dropped_bytes = 0
        super().__init__(
            f"{url.host}:{url.port}",
            autoreconnect=False,
            source_system=source_system,
            source_component=source_component,
            retries=0,
        )

    def do_connect(self) -> None:
        sock, self._adopt = self._adopt, None
        if sock is None:  # pymavlink reconnecting: the link makes a new peer instead
            raise OSError(errno.ENOTCONN, "TCP peer lost")
        sock.setblocking(False)
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self.port = sock

    def recv(self, n: int | None = None) -> bytes:
        try:
            data: bytes = super().recv(n)
        except OSError:  # reset, timed out, unreachable: pymavlink flags only some
            self.peer_lost = True
            raise
        return data

    def handle_disconnect(self) -> None:
        self.peer_lost = True

    def handle_eof(self) -> None:
        self.peer_lost = True

    def write(self, buf: bytes | bytearray) -> None:
        if self.peer_lost:
            return
        if len(self._backlog) + len(buf) > _TCP_BACKLOG_MAX_BYTES:
            self.dropped_bytes += len(buf)  # whole frames only: the stream stays parsable
            return
        self._backlog += buf
        self.flush_backlog()

    def flush_backlog(self) -> None:
        while self._backlog and not self.peer_lost:
            try:
                sent = self.port.send(self._backlog)
            except BlockingIOError:
                return
            except OSError:
                self.peer_lost = True
                return
            del self._backlog[:sent]


@dataclass(frozen=True, slots=True)
class LinkStatus:
    """One link of a :class:`MavlinkClient`: ``connected`` is False while a ``tcp:`` link waits
    for its peer; ``connects`` counts (re)connections, ``frames`` the MAVLink frames received
    (an input) or written (an output)."""

    url: str
    role: Literal["input", "output"]
    connected: bool
    connects: int
    frames: int


@dataclass(frozen=True, slots=True)
class Frame:
    """One MAVLink frame as received: its bytes (``msg.get_msgbuf()``), sender, type, and the
    index of the input link it came on."""

    raw: bytes
    sysid: int
    compid: int
    mtype: str
    link: int


_SIGNING_EPOCH_S: Final = 1_420_070_400  # signing timestamps count from 2015-01-01 UTC


def _signing_now_10us() -> int:
    return int(max(time.time() - _SIGNING_EPOCH_S, 0.0) * 100_000)


def _check_signatures(mav: Any, key: bytes, count: Callable[[str], None]) -> None:
    """Check signatures with :func:`signing.check_frame` (wrong key vs replay, both counted)."""

    def check(msgbuf: bytearray, src_system: int, src_component: int) -> bool:
        local_10us = max(int(mav.signing.timestamp), _signing_now_10us())
        result = signing.check_frame(msgbuf, key, mav.signing.stream_timestamps, local_10us)
        if result.verdict != "ok":
            count(result.verdict)
            return False
        mav.signing.stream_timestamps[result.stream] = result.timestamp_10us
        mav.signing.timestamp = max(mav.signing.timestamp, result.timestamp_10us)
        return True

    mav.check_signature = check


class _Link:
    """One pymavlink connection of a :class:`MavlinkClient`.

    Opened at once (any failure is a :class:`LinkError`), except a ``tcp:`` link with
    ``reconnect``: its peer may not be up yet, so it connects without blocking, tries again
    every ``_TCP_RETRY_S`` and after the peer closes, quietly; while down it receives nothing and
    what is sent to it is dropped. An output link is read only to be drained (a ``tcpin:``
    accepts and a ``udpin:`` learns its peer on reading); what its peer sends is discarded.
    """

    def __init__(
        self,
        url: MavlinkUrl,
        role: Literal["input", "output"],
        *,
        source_system: int,
        source_component: int,
        reconnect: bool,
        clock: Callable[[], float],
        signing_key: bytes | None = None,
        count: Callable[[str], None] | None = None,
    ) -> None:
        self.url = url
        self.role: Literal["input", "output"] = role
        # Inputs sign what they send and check what they receive; outputs forward raw frames.
        self._key = signing_key if role == "input" else None
        self._count = count if count is not None else (lambda _name: None)
        self.frames = 0
        self.connects = 0
        self._ids = (source_system, source_component)
        self._clock = clock
        self._reconnect = reconnect and url.kind == "tcp"
        self._connecting: socket.socket | None = None
        self._connect_started_s = 0.0
        self._next_attempt_s = -math.inf
        self.conn: Any = None
        if url.kind != "serial":
            _resolve(url.host)
        _probe_bind(url)
        if self._reconnect:
            self.service()
        else:
            self.conn = _open_connection(url, source_system, source_component)
            self._sign(self.conn)
            self.connects = 1

    def _sign(self, conn: Any) -> None:
        resync_fast(conn.mav)  # junk skipped at C speed, the same messages (every connection)
        if self._key is not None:
            # A link id per process, so two ground stations are two signing streams.
            conn.setup_signing(
                self._key, sign_outgoing=True, allow_unsigned_callback=None,
                link_id=os.getpid() % 256,
            )  # fmt: skip
            _check_signatures(conn.mav, self._key, self._count)

    def _has_peer(self) -> bool:
        """Up, and for a ``tcpin:`` server: a client accepted (UDP has no peer to wait for)."""
        if self.conn is None:
            return False
        return self.url.kind != "tcpin" or getattr(self.conn, "port", None) is not None

    def status(self) -> LinkStatus:
        return LinkStatus(self.url.text, self.role, self._has_peer(), self.connects, self.frames)

    def read_fd(self) -> int | None:
        """The descriptor to wait on for data (None while down)."""
        fd = getattr(self.conn, "fd", None) if self.conn is not None else None
        return fd if isinstance(fd, int) else None

    def connecting(self) -> socket.socket | None:
        """The socket of a TCP connect in progress (writable once it is decided)."""
        return self._connecting

    def service(self) -> None:
        """A reconnecting ``tcp:`` link: flush its queue, drop a lost peer, finish or start a
        connect. Nothing for the other links."""
        if not self._reconnect:
            return
        now = self._clock()
        conn = self.conn
        if conn is not None:
            conn.flush_backlog()
            if not conn.peer_lost:
                return
            _LOG.debug("MAVLink %s: peer closed; reconnecting", self.url.text)
            self.conn = None
            with contextlib.suppress(Exception):
                conn.close()
            self._next_attempt_s = now + _TCP_RETRY_S
        sock = self._connecting
        if sock is None:
            if now < self._next_attempt_s:
                return
            sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            sock.setblocking(False)
            try:
                err = sock.connect_ex((self.url.host, self.url.port))
            except OSError as exc:  # the name no longer resolves, no route, …
                err = exc.errno or errno.EHOSTUNREACH
            if err not in (0, errno.EINPROGRESS, errno.EALREADY, errno.EWOULDBLOCK):
                self._retry_later(sock, now, err)
                return
            self._connecting, self._connect_started_s = sock, now
        try:
            _, writable, _ = select.select([], [sock], [], 0)
        except (OSError, ValueError):
            writable = [sock]
        if not writable:
            if now - self._connect_started_s > _TCP_CONNECT_TIMEOUT_S:
                self._retry_later(sock, now, errno.ETIMEDOUT)
            return
        err = sock.getsockopt(socket.SOL_SOCKET, socket.SO_ERROR)
        if err == 0 and _self_connected(sock):
            err = errno.ECONNREFUSED  # Linux's simultaneous open to our own ephemeral port
        if err != 0:
            self._retry_later(sock, now, err)
            return
        self._connecting = None
        try:
            with contextlib.redirect_stdout(None):
                self.conn = _TcpPeer(
                    sock, self.url, source_system=self._ids[0], source_component=self._ids[1]
                )
        except Exception as exc:  # pymavlink's constructor: nothing expected, never fatal
            self._retry_later(sock, now, errno.EIO, str(exc))
            return
        self._sign(self.conn)
        self.connects += 1
        _LOG.debug("MAVLink %s: connected", self.url.text)

    def _retry_later(self, sock: socket.socket, now_s: float, err: int, why: str = "") -> None:
        _LOG.debug("MAVLink %s: %s", self.url.text, why or os.strerror(err))
        sock.close()
        self._connecting = None
        self._next_attempt_s = now_s + _TCP_RETRY_S

    def receive(self) -> Any:
        """The next message waiting (non-blocking), or None; OSError/ValueError pass through."""
        return None if self.conn is None else self.conn.recv_match(blocking=False)

    def drain(self) -> None:
        """Read and discard what an output's peer sent (see the class docstring)."""
        conn = self.conn
        if conn is None:
            return
        for _ in range(_OUTPUT_DRAIN_READS):
            try:
                if not conn.recv():
                    return
            except (OSError, ValueError):
                return

    def write(self, raw: bytes) -> bool:
        """Send raw bytes; False if the link is down or the send failed."""
        conn = self.conn
        if not self._has_peer():
            return False
        try:
            conn.write(raw)
        except OSError as exc:  # pymavlink swallows most socket errors; serial may not
            _LOG.debug("write on %s: %s", self.url.text, exc)
            return False
        self.frames += 1
        return True

    def close(self) -> None:
        conn, self.conn = self.conn, None
        if conn is not None:
            with contextlib.suppress(Exception):
                conn.close()
        if self._connecting is not None:
            self._connecting.close()
            self._connecting = None


def _self_connected(sock: socket.socket) -> bool:
    try:
        return bool(sock.getsockname() == sock.getpeername())
    except OSError:
        return False


class MavlinkClient:
    """A GCS on one or several MAVLink links, polled from the caller's loop.

    Vehicles are keyed by sysid across links (a fleet of SITL instances has one link per
    vehicle); packet loss is counted per (link, sysid, compid) stream, so a vehicle heard on two
    links does not read the other link's copies as gaps. Every frame received can be forwarded,
    byte for byte, to ``outputs`` (MAVProxy, QGroundControl).

    Parameters
    ----------
    url : str or sequence of str
        One pymavlink URL or several (see :func:`parse_url`); each given once.
    outputs : sequence of str
        URLs every received frame is written to (raw, unchanged).
    reconnect : bool
        A ``tcp:`` link whose peer is not up (or goes away) is retried quietly instead of
        failing (see :class:`_Link`); without it a refused connection is a LinkError.
    source_system, source_component : int
        This ground station's ids (255 / 190 by default).
    clock : callable
        Monotonic seconds (injectable for tests).
    signing_key : bytes, optional
        32-byte MAVLink 2 signing key: the input links sign what they send and reject unsigned,
        wrongly signed and replayed frames (``counters`` ``unsigned``, ``bad_signature``,
        ``replayed``).

    Raises
    ------
    UrlError
        A malformed URL, none, or one given twice.
    LinkError
        A link cannot be opened (port in use, unknown host, TCP connection refused, …); the
        links already opened are closed.
    """

    def __init__(
        self,
        url: str | Sequence[str],
        *,
        outputs: Sequence[str] = (),
        reconnect: bool = False,
        source_system: int = GCS_SYSID,
        source_component: int = GCS_COMPONENT,
        clock: Callable[[], float] = time.monotonic,
        signing_key: bytes | None = None,
    ) -> None:
        if signing_key is not None and len(signing_key) != 32:
            raise ValueError("signing key must be 32 bytes")
        texts = [url] if isinstance(url, str) else list(url)
        if not texts:
            raise UrlError("no MAVLink URL given")
        inputs = [parse_url(t) for t in texts]
        outs = [parse_url(t) for t in outputs]
        seen: set[str] = set()
        for u in (*inputs, *outs):
            if u.text in seen:
                raise UrlError(f"MAVLink URL {u.text!r} is given twice")
            seen.add(u.text)
        if not 1 <= source_system <= 255:
            raise ValueError(f"source_system {source_system} must be in [1, 255]")
        self.url = inputs[0]
        self.urls = tuple(inputs)
        self._source_system = source_system
        self._clock = clock
        self.vehicles: dict[int, VehicleView] = {}
        self._loss: dict[tuple[int, int, int], SequenceLoss] = {}
        self._routes: dict[int, set[int]] = {}  # sysid → the input links it was heard on
        self._pending: dict[tuple[int, int], _Pending] = {}
        self.counters = _Counters()
        self._last_heartbeat_sent_s: float | None = None
        self._adsb: dict[int, Any] = {}  # ADSB_VEHICLE packers by reporting sysid
        self._closed = False
        self._links: list[_Link] = []
        self._outputs: list[_Link] = []
        kw: dict[str, Any] = {
            "source_system": source_system,
            "source_component": source_component,
            "reconnect": reconnect,
            "clock": clock,
        }
        try:
            for u in inputs:
                self._links.append(
                    _Link(u, "input", **kw, signing_key=signing_key, count=self.counters.add)
                )
            for u in outs:
                self._outputs.append(_Link(u, "output", **kw))
        except BaseException:
            self.close()
            raise

    # ------------------------------------------------------------------ lifecycle

    def close(self) -> None:
        """Close every link (idempotent)."""
        self._closed = True
        for link in (*self._links, *self._outputs):
            link.close()

    def __enter__(self) -> MavlinkClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def _conn(self) -> Any:
        """The first link's pymavlink connection (None while down or closed; for tests)."""
        return self._links[0].conn if self._links else None

    def _check_open(self) -> None:
        if self._closed:
            raise LinkError(f"MAVLink {self.url.text} is closed")

    def links(self) -> list[LinkStatus]:
        """Every link's state: the inputs in the order given, then the outputs."""
        return [link.status() for link in (*self._links, *self._outputs)]

    @property
    def connects(self) -> int:
        """(Re)connections of the input links so far (grows when a ``tcp:`` peer comes back)."""
        return sum(link.connects for link in self._links)

    # ------------------------------------------------------------------ receiving

    def wait_readable(self, timeout_s: float) -> None:
        """Block up to ``timeout_s`` until data may be readable on a link, or a TCP connect
        in progress is decided (never raises)."""
        if timeout_s <= 0:
            return
        readable = [fd for link in self._links if (fd := link.read_fd()) is not None]
        pending = [
            s for link in (*self._links, *self._outputs) if (s := link.connecting()) is not None
        ]
        if not readable and not pending:
            time.sleep(min(timeout_s, 0.01))
            return
        with contextlib.suppress(OSError, ValueError):
            select.select(readable, pending, [], timeout_s)

    def poll(
        self, max_messages: int = 5000, *, on_frame: Callable[[Frame], None] | None = None
    ) -> int:
        """Read what is waiting on every link (non-blocking, at most ``max_messages`` per link),
        forward each frame to the outputs, hand it to ``on_frame`` and update the views;
        return how many messages were read."""
        self._check_open()
        for out in self._outputs:
            out.service()
            out.drain()
        n = 0
        for index, link in enumerate(self._links):
            before = link.connects
            link.service()
            if link.connects != before:
                self._last_heartbeat_sent_s = None  # a new peer hears from us at once
            for _ in range(max_messages):
                try:
                    msg = link.receive()
                except (OSError, ValueError) as exc:
                    self.counters.add("recv_errors")
                    _LOG.debug("recv on %s: %s", link.url.text, exc)
                    break
                if msg is None:
                    break
                n += 1
                self._frame(index, link, msg, on_frame)
        return n

    def _frame(
        self, index: int, link: _Link, msg: Any, on_frame: Callable[[Frame], None] | None
    ) -> None:
        mtype = msg.get_type()
        if mtype == "BAD_DATA":
            if "signature" not in str(getattr(msg, "reason", "")):
                self.counters.add("bad_data")
            elif not signing.is_signed(bytes(getattr(msg, "data", b""))):
                self.counters.add("unsigned")  # signed ones: counted by _check_signatures
            return
        if mtype.startswith("UNKNOWN"):  # an id outside the dialect: forwarded, recorded, counted
            self.counters.add("unknown_id")
        link.frames += 1
        raw = msg.get_msgbuf()
        if raw:
            raw = bytes(raw)
            for out in self._outputs:
                if not out.write(raw):
                    self.counters.add("forward_drops")
            if on_frame is not None:
                frame = Frame(
                    raw, int(msg.get_srcSystem()), int(msg.get_srcComponent()), mtype, index
                )
                on_frame(frame)
        self._handle(index, msg)

    def _handle(self, link: int, msg: Any) -> None:
        mtype = msg.get_type()
        sysid, compid = int(msg.get_srcSystem()), int(msg.get_srcComponent())
        if sysid == 0 or sysid == self._source_system:
            return  # our own echo, or another ground station with our sysid
        now = self._clock()
        if mtype == "HEARTBEAT" and int(msg.type) == _MAV_TYPE_GCS:
            self.counters.add("other_gcs")
            return
        self._routes.setdefault(sysid, set()).add(link)
        loss = self._loss.setdefault((link, sysid, compid), SequenceLoss())
        lost = loss.update(int(msg.get_seq()))
        view = self.vehicles.get(sysid)
        if view is None:
            if mtype != "HEARTBEAT" or int(msg.autopilot) == MAV_AUTOPILOT_INVALID:
                return  # a vehicle is known from its autopilot's HEARTBEAT first
            view = self.vehicles[sysid] = VehicleView(sysid=sysid, first_seen_s=now)
        view.received += 1
        view.lost += lost
        view.last_seen_s = now
        if mtype == "HEARTBEAT":
            if int(msg.autopilot) == MAV_AUTOPILOT_INVALID:
                return  # a companion or other non-autopilot component of that vehicle
            view.autopilot = int(msg.autopilot)
            view.vehicle_type = int(msg.type)
            view.base_mode = int(msg.base_mode)
            view.custom_mode = int(msg.custom_mode)
            view.system_status = int(msg.system_status)
            view.heartbeats += 1
            view.last_heartbeat_s = now
        elif mtype == "GLOBAL_POSITION_INT":
            if abs(msg.lat) > 900_000_000 or abs(msg.lon) > 1_800_000_000:
                self.counters.add("invalid_values")  # a latitude of 214°: not a position
                return
            view.lat_deg = msg.lat * 1e-7
            view.lon_deg = msg.lon * 1e-7
            view.altitude_m = msg.alt * 1e-3
            view.height_m = msg.relative_alt * 1e-3
            view.ground_speed_mps = float(msg.vx**2 + msg.vy**2) ** 0.5 * 1e-2
        elif mtype == "LOCAL_POSITION_NED":
            if not all(math.isfinite(float(v)) for v in (msg.x, msg.y, msg.z, msg.vx, msg.vy)):
                self.counters.add("invalid_values")  # NaN/Inf would reach the JSON snapshot
                return
            view.local_ned_m = (float(msg.x), float(msg.y), float(msg.z))
            if view.ground_speed_mps is None:
                view.ground_speed_mps = float(msg.vx**2 + msg.vy**2) ** 0.5
        elif mtype == "SYS_STATUS":
            view.battery_remaining_pct = int(msg.battery_remaining)
        elif mtype == "STATUSTEXT":
            text = msg.text
            view.last_text = text.decode(errors="replace") if isinstance(text, bytes) else text
        elif mtype == "COMMAND_ACK":
            self._on_ack(sysid, msg)

    def _on_ack(self, sysid: int, msg: Any) -> None:
        target = getattr(msg, "target_system", 0)
        if target not in (0, self._source_system):
            return  # another ground station's command (a udpin link hears everything)
        pending = self._pending.get((sysid, int(msg.command)))
        if pending is None or pending.done:
            return
        if int(msg.result) == _MAV_RESULT_IN_PROGRESS:
            return
        pending.result = int(msg.result)
        pending.done = True

    def views(self) -> list[VehicleView]:
        """Snapshots of every vehicle seen, by sysid."""
        return [self.vehicles[s].snapshot() for s in sorted(self.vehicles)]

    # ------------------------------------------------------------------ sending

    def send_heartbeat(self, *, every_s: float = 1.0) -> None:
        """Send the GCS HEARTBEAT on every link if ``every_s`` has passed since the last one
        (udpout peers and the simulator learn our address from it)."""
        now = self._clock()
        last = self._last_heartbeat_sent_s
        if last is not None and now - last < every_s:
            return
        self._last_heartbeat_sent_s = now
        self._send(lambda mav: mav.heartbeat_send(_MAV_TYPE_GCS, MAV_AUTOPILOT_INVALID, 0, 0, 0))

    def send_traffic(self, reports: Iterable[Any]) -> int:
        """Send each :class:`gcs.traffic.TrafficReport` as ADSB_VEHICLE to the outputs (not the
        vehicles' links: the traffic is for the ground stations behind ``--out``), as from
        component MAV_COMP_ID_ADSB of the report's vehicle; returns how many frames were
        written."""
        self._check_open()
        if not self._outputs:
            return 0
        written = 0
        for r in reports:
            packer = self._adsb.get(r.source_sysid)
            if packer is None:  # one per vehicle: each has its own sequence numbers
                packer = _M.MAVLink(None, srcSystem=r.source_sysid, srcComponent=_ADSB_COMP)
                self._adsb[r.source_sysid] = packer
            msg = packer.adsb_vehicle_encode(
                r.icao_address,
                round(r.lat_deg * 1e7),
                round(r.lon_deg * 1e7),
                1,  # ADSB_ALTITUDE_TYPE_GEOMETRIC
                round(r.altitude_m * 1000.0),
                round(r.heading_deg * 100.0) % 36000,
                min(round(r.speed_mps * 100.0), 65535),
                max(-32768, min(round(r.climb_mps * 100.0), 32767)),
                r.callsign.encode("ascii")[:8],
                18,  # ADSB_EMITTER_TYPE_SERVICE_SURFACE
                1,  # tslc: updated within the last second
                r.flags,
                0,
            )
            raw = bytes(msg.pack(packer))
            for out in self._outputs:
                if out.write(raw):
                    written += 1
                else:
                    self.counters.add("traffic_drops")
        return written

    def request_streams(self, sysid: int, rate_hz: int) -> None:
        """REQUEST_DATA_STREAM(ALL, rate) to a vehicle (ArduPilot streams nothing until asked)."""
        self._send(lambda mav: mav.request_data_stream_send(sysid, 1, 0, int(rate_hz), 1), sysid)

    def _send(self, fn: Callable[[Any], None], sysid: int | None = None) -> None:
        """``fn(mav)`` on the links ``sysid`` was heard on (every link if none or unknown)."""
        self._check_open()
        route = self._routes.get(sysid) if sysid is not None else None
        for index, link in enumerate(self._links):
            if link.conn is None or (route and index not in route):
                continue
            mav = link.conn.mav
            if mav.signing.sign_outgoing:
                # Ground stations share one identity (255, 190): stay on the wall clock so one
                # started later does not make this one's frames look replayed.
                mav.signing.timestamp = max(int(mav.signing.timestamp), _signing_now_10us())
            try:
                fn(mav)
            except OSError as exc:
                self.counters.add("send_errors")
                _LOG.debug("send on %s: %s", link.url.text, exc)

    def send_command(self, sysid: int, command: int, params: Iterable[float]) -> None:
        """Send COMMAND_LONG to (sysid, 1) and track its COMMAND_ACK (see :meth:`wait_acks`)."""
        p = tuple(float(x) for x in params)
        p = (p + (0.0,) * 7)[:7]
        pending = _Pending(sysid, command, p, self._clock())
        self._pending[(sysid, command)] = pending
        self._send_pending(pending)

    def _send_pending(self, pending: _Pending) -> None:
        self._send(
            lambda mav: mav.command_long_send(
                pending.sysid, 1, pending.command, pending.confirmation, *pending.params
            ),
            pending.sysid,
        )

    def wait_acks(
        self,
        keys: Iterable[tuple[int, int]],
        timeout_s: float,
        *,
        resend_every_s: float = 1.0,
    ) -> list[AckResult]:
        """Wait until every (sysid, command) sent has its final COMMAND_ACK or ``timeout_s``
        passed; unanswered commands are resent every ``resend_every_s`` (confirmation + 1)."""
        wanted = [self._pending[k] for k in keys]
        deadline = self._clock() + timeout_s
        while True:
            self.poll()
            now = self._clock()
            if all(p.done for p in wanted) or now >= deadline:
                break
            for p in wanted:
                if not p.done and now - p.sent_s >= resend_every_s:
                    p.confirmation = min(p.confirmation + 1, 255)
                    p.sent_s = now
                    self._send_pending(p)
            self.send_heartbeat()
            self.wait_readable(min(0.05, max(deadline - now, 0.0)))
        out = [AckResult(p.sysid, p.command, p.result if p.done else None) for p in wanted]
        for p in wanted:
            self._pending.pop((p.sysid, p.command), None)
        return out

    def command(
        self, sysid: int, command: int, params: Iterable[float], *, timeout_s: float
    ) -> AckResult:
        """COMMAND_LONG and wait for its COMMAND_ACK (None result on timeout)."""
        self.send_command(sysid, command, params)
        return self.wait_acks([(sysid, command)], timeout_s)[0]

    # ------------------------------------------------------------------ discovery

    def discover(
        self, timeout_s: float, *, want: int | None = None, idle_s: float = 0.05
    ) -> dict[int, VehicleView]:
        """Listen (sending GCS heartbeats) until the vehicles are known.

        With ``want``: until that sysid's HEARTBEAT, or until some other vehicle's second
        HEARTBEAT shows a full heartbeat period passed without it. Without: until one vehicle's
        second HEARTBEAT (every vehicle at the same rate has then been heard). Either way at most
        ``timeout_s``. Returns the vehicles seen.
        """
        deadline = self._clock() + timeout_s
        while True:
            self.send_heartbeat()
            self.poll()
            if want is not None and want in self.vehicles:
                break
            if any(v.heartbeats >= 2 for v in self.vehicles.values()):
                break
            now = self._clock()
            if now >= deadline:
                break
            self.wait_readable(min(idle_s, deadline - now))
        return {s: self.vehicles[s].snapshot() for s in sorted(self.vehicles)}


# ---------------------------------------------------------------------------------------------
# Telemetry logs (tlog): pymavlink's logfile format, 8-byte big-endian µs Unix time + raw packet


class TlogRecorder:
    """Record one or several MAVLink links to a tlog that ``mavlogdump.py`` and ``mavutil`` read.

    Every packet received (any sysid, any link, unfiltered) is written as its raw bytes behind
    the receive time. The recorder heartbeats as a GCS on every link (so a ``udpout:`` peer such
    as the simulator's command port streams to it) and sends nothing else unless asked to
    (:meth:`request_streams`).

    Parameters
    ----------
    url : str or sequence of str
        One pymavlink URL or several (see :func:`parse_url`).
    path : path-like
        The tlog to create (truncated if it exists).
    reconnect : bool
        Retry ``tcp:`` links quietly (see :class:`MavlinkClient`).
    source_system, source_component : int
        The ids the heartbeats carry.
    unix_clock : callable
        Unix seconds for the packets' stamps (injectable for tests).

    Raises
    ------
    UrlError, LinkError, OSError
        A malformed URL, a link that cannot be opened, a file that cannot be created.
    """

    def __init__(
        self,
        url: str | Sequence[str],
        path: str | os.PathLike[str],
        *,
        reconnect: bool = False,
        source_system: int = GCS_SYSID,
        source_component: int = GCS_COMPONENT,
        unix_clock: Callable[[], float] = time.time,
    ) -> None:
        self._client = MavlinkClient(
            url,
            reconnect=reconnect,
            source_system=source_system,
            source_component=source_component,
        )
        self._unix_clock = unix_clock
        self.heartbeats: dict[int, int] = {}
        self.packets = 0
        self.bytes_written = 0
        try:
            self._file = open(path, "wb")  # noqa: SIM115 - closed in close()
        except OSError:
            self._client.close()
            raise

    @property
    def url(self) -> str:
        """The links' URLs, comma separated."""
        return ", ".join(u.text for u in self._client.urls)

    @property
    def counters(self) -> dict[str, int]:
        """What the links dropped or flagged (``bad_data``, ``unknown_id``, ``recv_errors`` …)."""
        return dict(self._client.counters.values)

    def links(self) -> list[LinkStatus]:
        """Every link's state."""
        return self._client.links()

    def poll(self, max_messages: int = 5000) -> int:
        """Write what is waiting (non-blocking); return how many packets."""
        before = self.packets
        self._client.poll(max_messages, on_frame=self._write)
        return self.packets - before

    def _write(self, frame: Frame) -> None:
        usec = int(self._unix_clock() * 1e6)
        self._file.write(struct.pack(">Q", usec) + frame.raw)
        self.bytes_written += 8 + len(frame.raw)
        self.packets += 1
        if frame.mtype == "HEARTBEAT":
            self.heartbeats[frame.sysid] = self.heartbeats.get(frame.sysid, 0) + 1

    def send_heartbeat(self, *, every_s: float = 1.0) -> None:
        """The GCS HEARTBEAT, at most every ``every_s``."""
        self._client.send_heartbeat(every_s=every_s)

    def request_streams(self, sysid: int, rate_hz: int) -> None:
        """REQUEST_DATA_STREAM(ALL, rate) to a vehicle."""
        self._client.request_streams(sysid, rate_hz)

    @property
    def connects(self) -> int:
        """(Re)connections of the links so far (see :attr:`MavlinkClient.connects`)."""
        return self._client.connects

    def wait_readable(self, timeout_s: float) -> None:
        """Block up to ``timeout_s`` until data may be readable."""
        self._client.wait_readable(timeout_s)

    def flush(self) -> None:
        if not self._file.closed:
            self._file.flush()

    def close(self) -> None:
        """Flush and close the file and the links (idempotent)."""
        if not self._file.closed:
            self._file.flush()
            self._file.close()
        self._client.close()


def read_tlog(path: str | os.PathLike[str]) -> list[tuple[float, int, str]]:
    """(Unix time [s], sysid, message type) of every packet of a tlog, read with pymavlink's
    own log reader (``mavutil.mavlink_connection(path)``), BAD_DATA skipped."""
    conn: Any = mavutil.mavlink_connection(os.fspath(path), robust_parsing=True)
    out: list[tuple[float, int, str]] = []
    try:
        while True:
            msg = conn.recv_match()
            if msg is None:
                break
            mtype = msg.get_type()
            if mtype == "BAD_DATA":
                continue
            out.append((float(getattr(msg, "_timestamp", 0.0)), int(msg.get_srcSystem()), mtype))
    finally:
        with contextlib.suppress(Exception):
            conn.close()
    return out


def tlog_heartbeats(path: str | os.PathLike[str]) -> dict[int, int]:
    """HEARTBEATs per sysid in a tlog."""
    counts: dict[int, int] = {}
    for _t, sysid, mtype in read_tlog(path):
        if mtype == "HEARTBEAT":
            counts[sysid] = counts.get(sysid, 0) + 1
    return counts
