"""The companion's MAVLink adapter: the only pymavlink import of ``estimator``.

One :class:`MavlinkLink` wraps a pymavlink connection opened from a URL users know
(``udpin:HOST:PORT``, ``udpout:HOST:PORT``, ``tcp:HOST:PORT``, or a serial device with a baud
rate). It is polled non-blocking from the companion's own loop; what leaves it is plain Python
(:class:`LinkMessage`: a type name and a field dict), so pymavlink objects never reach the
runtime. It

- keeps only messages from the autopilot (its sysid, component 1) — ground stations, other
  vehicles and other components are counted and ignored;
- identifies the stack from HEARTBEAT.autopilot and AUTOPILOT_VERSION vendor/product ids
  (ArduPilot, PX4, or the Hullwatch simulator);
- requests streams with SET_MESSAGE_INTERVAL, falling back to REQUEST_DATA_STREAM when the
  autopilot does not accept it;
- sends its own HEARTBEAT (MAV_TYPE_ONBOARD_CONTROLLER, component 191) when asked (1 Hz, by the
  runtime's limiter), commands whose COMMAND_ACK is tracked without blocking, and setpoints of
  both profiles, returning the MAVLink sequence number each one carried (lockstep ACKs name it);
- signs with a 32-byte key when configured, rejecting unsigned, wrongly signed and replayed
  input and counting each reason (``unsigned``, ``bad_signature``, ``replayed``;
  :mod:`estimator.core.signing`), and reopens the connection after it drops.
"""

from __future__ import annotations

import contextlib
import enum
import logging
import math
import os
import select
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any, Final

os.environ.setdefault("MAVLINK20", "1")

from pymavlink import mavutil  # after MAVLINK20 is set

from estimator.core import signing
from estimator.core.mavlink_resync import resync_fast

__all__ = [
    "ATTITUDE_MASK_RATES_THRUST",
    "COMPANION_COMPONENT",
    "HULLWATCH_PRODUCT_ID",
    "HULLWATCH_VENDOR_ID",
    "POSITION_MASK_VELOCITY_YAW_RATE",
    "CommandState",
    "LinkError",
    "LinkMessage",
    "MavlinkLink",
    "Stack",
    "message_id",
]

_LOG = logging.getLogger(__name__)
_M: Any = mavutil.mavlink

#: AUTOPILOT_VERSION vendor/product ids of the Hullwatch simulator ("HW", "SI"; docs/design.md §4).
HULLWATCH_VENDOR_ID: Final = 0x4857
HULLWATCH_PRODUCT_ID: Final = 0x5349
_SIGNING_EPOCH_S: Final = 1_420_070_400  # signing timestamps count from 2015-01-01 UTC
COMPANION_COMPONENT: Final = 191  # MAV_COMP_ID_ONBOARD_COMPUTER
AUTOPILOT_COMPONENT: Final = 1
ATTITUDE_MASK_RATES_THRUST: Final = 128  # ignore attitude: body rates + thrust
POSITION_MASK_VELOCITY_YAW_RATE: Final = 1479  # velocity + yaw rate
POSITION_MASK_VELOCITY: Final = 3527

_MAV_AUTOPILOT_ARDUPILOTMEGA: Final = 3
_MAV_AUTOPILOT_PX4: Final = 12
_SET_MESSAGE_INTERVAL: Final = 511
_REQUEST_MESSAGE: Final = 512
_MAX_MESSAGES_PER_POLL: Final = 5000
_MAX_FRAME_BYTES: Final = 280  # a signed MAVLink 2 frame: 10 + 255 + 2 + 13
_STREAM_READ_BYTES: Final = 65536
# REQUEST_DATA_STREAM groups covering a message (ArduPilot's grouping).
_DATA_STREAM_OF: Final[Mapping[str, int]] = {
    "SYS_STATUS": 2,
    "GPS_RAW_INT": 2,
    "GPS_GLOBAL_ORIGIN": 2,
    "GLOBAL_POSITION_INT": 6,
    "LOCAL_POSITION_NED": 6,
    "ATTITUDE": 10,
    "SYSTEM_TIME": 12,
}


class LinkError(RuntimeError):
    """The connection could not be opened or used (one line for a user)."""


class Stack(enum.Enum):
    """Which autopilot is on the other end."""

    HULLWATCH = "hullwatch"
    ARDUPILOT = "ardupilot"
    PX4 = "px4"
    UNKNOWN = "unknown"


def message_id(name: str) -> int:
    """MAVLink message id of ``name`` (e.g. ``"ATTITUDE"`` → 30)."""
    return int(getattr(_M, f"MAVLINK_MSG_ID_{name}"))


@dataclass(frozen=True, slots=True)
class LinkMessage:
    """One message from the autopilot, as plain data."""

    name: str
    fields: dict[str, Any]
    src_system: int
    src_component: int
    received_s: float


@dataclass(slots=True)
class CommandState:
    """A COMMAND_LONG in flight or answered (``result`` None until its COMMAND_ACK)."""

    command: int
    sent_s: float
    result: int | None = None
    answered_s: float | None = None


@dataclass(slots=True)
class _Identity:
    autopilot: int | None = None
    vehicle_type: int | None = None
    vendor_id: int | None = None
    product_id: int | None = None
    first_heartbeat_s: float | None = None
    version_requested_s: float | None = None


@dataclass(slots=True)
class _StreamRequest:
    rates_hz: dict[str, float]
    sent_s: float
    fallback_sent: bool = False
    acks: dict[int, int] = field(default_factory=dict)  # message id -> MAV_RESULT


def _check_signatures(mav: Any, key: bytes, count: Callable[[str], None]) -> None:
    """Have pymavlink's parser ``mav`` check signatures with :func:`signing.check_frame`, which
    tells a wrong signature from a replay (both counted here, by reason)."""

    def check(msgbuf: bytearray, src_system: int, src_component: int) -> bool:
        now_10us = int(max(time.time() - _SIGNING_EPOCH_S, 0.0) * 100_000)
        local_10us = max(int(mav.signing.timestamp), now_10us)
        result = signing.check_frame(msgbuf, key, mav.signing.stream_timestamps, local_10us)
        if result.verdict != "ok":
            count(result.verdict)
            return False
        mav.signing.stream_timestamps[result.stream] = result.timestamp_10us
        mav.signing.timestamp = max(mav.signing.timestamp, result.timestamp_10us)
        return True

    mav.check_signature = check


def _read_greedily(conn: Any) -> None:
    """Have a pymavlink stream connection read what is waiting in one call.

    pymavlink asks a stream for the bytes its parser needs next: one byte at a time while it
    looks for a magic byte, so hostile bytes on TCP cost a system call each (the fuzz test's
    TCP link counted 4,500 datagrams/s, its UDP link 11,000). Reading up to 64 KiB, and
    nothing while a whole frame is buffered (the parser then always returns a message or
    BAD_DATA), bounds the buffer and parses the same frames.
    """
    plain = conn.recv

    def recv(n: int | None = None) -> bytes:
        if conn.mav.buf_len() >= _MAX_FRAME_BYTES:
            return b""
        return bytes(plain(max(n or 0, _STREAM_READ_BYTES)))

    conn.recv = recv


def _fields(msg: Any) -> dict[str, Any]:
    return {name: getattr(msg, name) for name in msg.get_fieldnames()}


class MavlinkLink:
    """A non-blocking MAVLink connection to one autopilot.

    Parameters
    ----------
    url : str
        pymavlink connection string: ``udpin:127.0.0.1:14540``, ``udpout:…``, ``tcp:…``, or a
        serial device path.
    sysid : int
        The autopilot's system id (also this companion's source system).
    baud : int
        Serial baud rate.
    signing_key : bytes, optional
        32-byte MAVLink 2 signing key; unsigned, wrongly signed and replayed input is then
        rejected and counted (``counters["unsigned" | "bad_signature" | "replayed"]``).
    clock : callable
        Monotonic time source.
    stale_after_s : float
        No message from the autopilot for this long: :attr:`stale` (stop commanding).
    reconnect_after_s : float
        No message for this long: the connection is reopened.
    """

    def __init__(
        self,
        url: str,
        *,
        sysid: int,
        baud: int = 115200,
        signing_key: bytes | None = None,
        clock: Callable[[], float] = time.monotonic,
        stale_after_s: float = 1.0,
        reconnect_after_s: float = 3.0,
    ) -> None:
        if not 1 <= sysid <= 255:
            raise ValueError(f"sysid {sysid} must be in [1, 255]")
        if signing_key is not None and len(signing_key) != 32:
            raise ValueError("signing key must be 32 bytes")
        self.url = url
        self.sysid = sysid
        self.baud = baud
        self._key = signing_key
        self._clock = clock
        self.stale_after_s = stale_after_s
        self.reconnect_after_s = reconnect_after_s
        self.counters: dict[str, int] = {}
        self.commands: dict[int, CommandState] = {}
        self.identity = _Identity()
        self._streams: _StreamRequest | None = None
        self._backlog = False
        self._conn: Any = None
        self.last_message_s: float | None = None
        self._opened_s = clock()
        self.reconnects = 0
        try:
            self._open()
        except LinkError:
            if not url.startswith(("tcp:", "tcpin:")):
                raise
            _LOG.warning("MAVLink %s not up yet: retrying every %g s", url, reconnect_after_s)

    # ------------------------------------------------------------------ connection

    def _open(self) -> None:
        try:
            conn = mavutil.mavlink_connection(
                self.url,
                baud=self.baud,
                source_system=self.sysid,
                source_component=COMPANION_COMPONENT,
                autoreconnect=False,  # reconnects are ours: pymavlink's sleep in the loop
                retries=0,
                robust_parsing=True,
            )
        except Exception as exc:  # pymavlink raises OSError, serial errors, ValueError …
            raise LinkError(f"cannot open MAVLink {self.url}: {exc}") from None
        if self._key is not None:
            conn.setup_signing(self._key, sign_outgoing=True, allow_unsigned_callback=None)
            _check_signatures(conn.mav, self._key, self._count)
        resync_fast(conn.mav)  # junk skipped at C speed, the same messages
        if isinstance(conn, mavutil.mavtcp):
            _read_greedily(conn)
        self._conn = conn
        self._opened_s = self._clock()

    def close(self) -> None:
        """Close the connection (idempotent)."""
        conn, self._conn = self._conn, None
        if conn is not None:
            with contextlib.suppress(Exception):
                conn.close()

    def reconnect(self) -> None:
        """Close and reopen; the identity and streams are requested again."""
        self.close()
        self.reconnects += 1
        self._opened_s = self._clock()
        self.identity = _Identity()
        self._streams = None
        self.last_message_s = None
        self._open()

    @property
    def stale(self) -> bool:
        """No message from the autopilot for ``stale_after_s``."""
        return self.last_message_s is None or self._clock() - self.last_message_s > (
            self.stale_after_s
        )

    def maybe_reconnect(self) -> bool:
        """Reopen a stream link (TCP, serial) silent for ``reconnect_after_s``; True if it did."""
        if self.url.startswith(("udpin:", "udpout:", "udp:")):
            return False  # a datagram socket has nothing to re-establish
        since = self.last_message_s if self.last_message_s is not None else self._opened_s
        if self._clock() - since <= self.reconnect_after_s:
            return False
        try:
            self.reconnect()
        except LinkError as exc:
            _LOG.warning("%s", exc)
            self._opened_s = self._clock()
        return True

    def _count(self, key: str) -> None:
        self.counters[key] = self.counters.get(key, 0) + 1

    # ------------------------------------------------------------------ receiving

    def fileno(self) -> int | None:
        """The connection's file descriptor for ``select`` (None if unknown or closed)."""
        conn = self._conn
        if conn is None:
            return None
        with contextlib.suppress(Exception):
            fd = conn.fd if conn.fd is not None else conn.port.fileno()
            return int(fd)
        return None

    def wait(self, timeout_s: float, also: tuple[int, ...] = ()) -> tuple[bool, set[int]]:
        """Block up to ``timeout_s`` until input may be available (here or on ``also``).

        Returns (whether :meth:`poll` may find something, the ready descriptors of ``also``).
        Without a descriptor to watch (closed, or a link ``select`` cannot take) the link always
        counts as ready.
        """
        timeout_s = max(0.0, timeout_s)
        fd = self.fileno()
        fds = [*also] if fd is None else [fd, *also]
        if not fds:
            time.sleep(timeout_s)
            return True, set()
        if self._backlog:
            timeout_s = 0.0  # the last poll stopped at its cap: parse on at once
        try:
            ready = set(select.select(fds, [], [], timeout_s)[0])
        except (OSError, ValueError):
            return True, set(also)
        return fd is None or self._backlog or fd in ready, ready - {fd}

    def next_seq(self) -> int:
        """The sequence number the next message sent will carry."""
        return int(self._mav().seq)

    def poll(self) -> list[LinkMessage]:
        """Everything the autopilot sent since the last poll (non-blocking)."""
        out: list[LinkMessage] = []
        conn = self._conn
        if conn is None:
            return out
        self._backlog = True  # until the parser runs dry below
        for _ in range(_MAX_MESSAGES_PER_POLL):
            try:
                msg = conn.recv_match(blocking=False)
            except Exception as exc:  # a dropped TCP link, a serial error …
                self._count("recv_error")
                _LOG.debug("recv on %s: %s", self.url, exc)
                break
            if msg is None:
                self._backlog = False
                break
            name = msg.get_type()
            if name == "BAD_DATA":
                reason = str(getattr(msg, "reason", ""))
                if "signature" not in reason:
                    self._count("bad_data")
                elif not signing.is_signed(bytes(getattr(msg, "data", b""))):
                    self._count("unsigned")  # signed ones were counted by _check_signatures
                continue
            if msg.get_srcSystem() != self.sysid or msg.get_srcComponent() != AUTOPILOT_COMPONENT:
                self._count("other_source")
                continue
            now = self._clock()
            self.last_message_s = now
            if name.startswith("UNKNOWN"):  # an id outside the dialect: no CRC to check it by
                self._count("unknown_id")
                continue
            fields = _fields(msg)
            target = fields.get("target_system")
            if target not in (None, 0, self.sysid):
                self._count("other_target")
                continue
            self._count("received")
            self._note(name, fields, now)
            out.append(LinkMessage(name, fields, self.sysid, AUTOPILOT_COMPONENT, now))
        return out

    def _note(self, name: str, fields: dict[str, Any], now: float) -> None:
        ident = self.identity
        if name == "HEARTBEAT":
            ident.autopilot = int(fields["autopilot"])
            ident.vehicle_type = int(fields["type"])
            if ident.first_heartbeat_s is None:
                ident.first_heartbeat_s = now
        elif name == "AUTOPILOT_VERSION":
            ident.vendor_id = int(fields["vendor_id"])
            ident.product_id = int(fields["product_id"])
        elif name == "COMMAND_ACK":
            command = int(fields["command"])
            state = self.commands.get(command)
            if state is not None:
                state.result = int(fields["result"])
                state.answered_s = now
            if command == _SET_MESSAGE_INTERVAL and self._streams is not None:
                self._streams.acks[len(self._streams.acks)] = int(fields["result"])

    # ------------------------------------------------------------------ identification

    def identify(self, version_timeout_s: float = 5.0) -> Stack | None:
        """The stack, or None while still finding out (asks for AUTOPILOT_VERSION itself,
        every 0.5 s: on a lossy link the request or its answer is often lost, and giving up
        early would take the simulator for the stack its HEARTBEAT names)."""
        ident = self.identity
        if ident.autopilot is None:
            return None
        if ident.vendor_id is not None:
            if (ident.vendor_id, ident.product_id) == (HULLWATCH_VENDOR_ID, HULLWATCH_PRODUCT_ID):
                return Stack.HULLWATCH
            return self._by_autopilot(ident.autopilot)
        now = self._clock()
        if ident.version_requested_s is None or now - ident.version_requested_s > 0.5:
            self.request_message(message_id("AUTOPILOT_VERSION"))
            ident.version_requested_s = now
        assert ident.first_heartbeat_s is not None
        if now - ident.first_heartbeat_s > version_timeout_s:
            return self._by_autopilot(ident.autopilot)
        return None

    @staticmethod
    def _by_autopilot(autopilot: int) -> Stack:
        if autopilot == _MAV_AUTOPILOT_ARDUPILOTMEGA:
            return Stack.ARDUPILOT
        if autopilot == _MAV_AUTOPILOT_PX4:
            return Stack.PX4
        return Stack.UNKNOWN

    # ------------------------------------------------------------------ sending

    def _mav(self) -> Any:
        if self._conn is None:
            raise LinkError(f"MAVLink {self.url} is closed")
        return self._conn.mav

    def _send(self, fn: Callable[[Any], None]) -> int:
        """Call ``fn(mav)`` (one ``*_send``) and return the sequence number it used."""
        mav = self._mav()
        seq = int(mav.seq)
        try:
            fn(mav)
        except OSError as exc:  # nobody listening yet (udpout), a dropped TCP link
            self._count("send_error")
            _LOG.debug("send on %s: %s", self.url, exc)
        return seq

    def can_send(self) -> bool:
        """A ``udpin:`` link can only answer once it has heard the autopilot."""
        conn = self._conn
        if conn is None:
            return False
        if getattr(conn, "udp_server", False):
            return bool(conn.clients)
        return True

    def send_heartbeat(self) -> None:
        """Own HEARTBEAT: MAV_TYPE_ONBOARD_CONTROLLER, autopilot INVALID, component 191."""
        if self.can_send():
            self._send(
                lambda mav: mav.heartbeat_send(
                    _M.MAV_TYPE_ONBOARD_CONTROLLER,
                    _M.MAV_AUTOPILOT_INVALID,
                    0,
                    0,
                    _M.MAV_STATE_ACTIVE,
                )
            )

    def command(self, command: int, *params: float) -> None:
        """COMMAND_LONG to the autopilot; its result appears in :attr:`commands`."""
        p = [float(x) for x in params] + [0.0] * (7 - len(params))
        self.commands[command] = CommandState(command=command, sent_s=self._clock())
        self._send(
            lambda mav: mav.command_long_send(self.sysid, AUTOPILOT_COMPONENT, command, 0, *p)
        )

    def command_result(self, command: int) -> int | None:
        """MAV_RESULT of the last ``command`` sent, or None (unanswered / never sent)."""
        state = self.commands.get(command)
        return None if state is None else state.result

    def request_message(self, msg_id: int) -> None:
        """MAV_CMD_REQUEST_MESSAGE (fire and forget)."""
        self._send(
            lambda mav: mav.command_long_send(
                self.sysid, AUTOPILOT_COMPONENT, _REQUEST_MESSAGE, 0, msg_id, 0, 0, 0, 0, 0, 0
            )
        )

    def request_streams(self, rates_hz: Mapping[str, float]) -> None:
        """SET_MESSAGE_INTERVAL for each stream; :meth:`check_streams` falls back if needed."""
        self._streams = _StreamRequest(dict(rates_hz), self._clock())
        for name, rate in rates_hz.items():
            interval_us = 1e6 / rate if rate > 0 else -1.0
            self._command_long(_SET_MESSAGE_INTERVAL, (float(message_id(name)), interval_us))

    def check_streams(self, timeout_s: float = 1.0) -> None:
        """If SET_MESSAGE_INTERVAL was refused or unanswered, send REQUEST_DATA_STREAM once."""
        req = self._streams
        if req is None or req.fallback_sent:
            return
        refused = any(r != 0 for r in req.acks.values())
        if not refused and (req.acks or self._clock() - req.sent_s < timeout_s):
            return
        req.fallback_sent = True
        self._count("stream_fallback")
        groups: dict[int, float] = {}
        for name, rate in req.rates_hz.items():
            group = _DATA_STREAM_OF.get(name)
            if group is not None:
                groups[group] = max(groups.get(group, 0.0), rate)
        for group, rate in groups.items():
            self._request_data_stream(group, max(1, math.ceil(rate)))

    def _request_data_stream(self, group: int, rate_hz: int) -> None:
        self._send(
            lambda mav: mav.request_data_stream_send(
                self.sysid, AUTOPILOT_COMPONENT, group, rate_hz, 1
            )
        )

    def _command_long(self, command: int, params: tuple[float, ...]) -> int:
        p = [float(x) for x in params] + [0.0] * (7 - len(params))
        return self._send(
            lambda mav: mav.command_long_send(self.sysid, AUTOPILOT_COMPONENT, command, 0, *p)
        )

    def send_rates(self, body_rates_rad_s: tuple[float, float, float], thrust: float) -> int:
        """SET_ATTITUDE_TARGET mask 128 (Hullwatch: thrust = surge speed in [0, 1]); the seq."""
        p, q, r = (float(x) for x in body_rates_rad_s)
        return self._send(
            lambda mav: mav.set_attitude_target_send(
                0,
                self.sysid,
                AUTOPILOT_COMPONENT,
                ATTITUDE_MASK_RATES_THRUST,
                [1.0, 0.0, 0.0, 0.0],
                p,
                q,
                r,
                float(thrust),
            )
        )

    def send_velocity(
        self, velocity_ned_mps: tuple[float, float, float], yaw_rate_rad_s: float | None
    ) -> int:
        """SET_POSITION_TARGET_LOCAL_NED, LOCAL_NED, mask 1479 (or 3527 without a yaw rate)."""
        vn, ve, vd = (float(x) for x in velocity_ned_mps)
        mask = (
            POSITION_MASK_VELOCITY if yaw_rate_rad_s is None else (POSITION_MASK_VELOCITY_YAW_RATE)
        )
        yaw_rate = 0.0 if yaw_rate_rad_s is None else float(yaw_rate_rad_s)
        return self._send(
            lambda mav: mav.set_position_target_local_ned_send(
                0,
                self.sysid,
                AUTOPILOT_COMPONENT,
                _M.MAV_FRAME_LOCAL_NED,
                mask,
                0.0,
                0.0,
                0.0,
                vn,
                ve,
                vd,
                0.0,
                0.0,
                0.0,
                0.0,
                yaw_rate,
            )
        )
