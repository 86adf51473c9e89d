"""Zenoh session helpers: the only module of Hullwatch that imports zenoh (docs/design.md §5).

:class:`PeerBus` wraps one zenoh session with bytes-in/bytes-out calls; payloads are built and
checked by :mod:`estimator.wire`. Endpoint defaults (one machine, no router):

- simulator: listens on ``tcp/127.0.0.1:7448``;
- companion s: listens on ``tcp/127.0.0.1:(7448 + s)``, connects to ``tcp/127.0.0.1:7448``;
- gcs: listens on an ephemeral loopback port, connects to ``tcp/127.0.0.1:7448``.

Peer mode, multicast scouting off, gossip scouting on (so explicit chains become a full mesh).

Threading
---------
Every callback given to :meth:`PeerBus.subscribe`, :meth:`PeerBus.watch_liveliness` and
:meth:`PeerBus.declare_queryable` runs on a zenoh thread, concurrently with the caller's loop.
Callbacks must only put data into a thread-safe mailbox (a ``queue.SimpleQueue``, or a dict under
a lock) and return quickly; the runtime reads the mailbox at the start of its tick. An exception
raised by a callback is caught, logged once per key and counted in
:attr:`PeerBus.callback_errors`; it never reaches zenoh.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import logging
import re
import socket
import threading
from collections.abc import Callable
from dataclasses import dataclass
from types import TracebackType
from typing import Any, Final, Literal, Protocol

import zenoh

__all__ = [
    "DEFAULT_BASE_PORT",
    "DEFAULT_HOST",
    "BusError",
    "Declaration",
    "PeerBus",
    "Publisher",
    "Waker",
    "ZenohOptions",
    "config_value",
    "default_endpoints",
    "describe",
    "to_zenoh_config",
    "validate_endpoint",
]

_LOG = logging.getLogger(__name__)

DEFAULT_HOST: Final = "127.0.0.1"
DEFAULT_BASE_PORT: Final = 7448
_IP_PROTOCOLS: Final = ("tcp", "udp", "tls", "quic", "ws")
_PATH_PROTOCOLS: Final = ("unixsock-stream",)
_HOST_RE: Final = re.compile(
    r"(?:\[[0-9A-Fa-f:.]+(?:%[A-Za-z0-9_.-]+)?\]|[A-Za-z0-9](?:[A-Za-z0-9.-]{0,251}[A-Za-z0-9])?)"
)
_RUST_LOCATION_RE: Final = re.compile(r"\s+at\s+\S+\.rs:\d+\.?")


class BusError(RuntimeError):
    """The zenoh session could not be opened or used; the message is one line for a user."""


def validate_endpoint(endpoint: str) -> str:
    """Return ``endpoint`` if it is ``<proto>/<host>:<port>[?metadata][#config]``.

    ``proto`` is one of tcp, udp, tls, quic, ws (host: a name, an IPv4 address or ``[IPv6]``;
    port 0–65535, 0 = ephemeral for listening) or unixsock-stream (a path).

    Raises
    ------
    ValueError
        One line naming the endpoint and what is wrong with it.
    """
    if not isinstance(endpoint, str) or "/" not in endpoint:
        raise ValueError(f"zenoh endpoint {endpoint!r} must look like tcp/127.0.0.1:7448")
    protocol, _, rest = endpoint.partition("/")
    address = re.split(r"[?#]", rest, maxsplit=1)[0]
    if protocol in _PATH_PROTOCOLS:
        if not address:
            raise ValueError(f"zenoh endpoint {endpoint!r} needs a socket path")
        return endpoint
    if protocol not in _IP_PROTOCOLS:
        known = ", ".join((*_IP_PROTOCOLS, *_PATH_PROTOCOLS))
        raise ValueError(f"zenoh endpoint {endpoint!r}: protocol {protocol!r} not one of {known}")
    host, colon, port = address.rpartition(":")
    if not colon or _HOST_RE.fullmatch(host) is None:
        raise ValueError(f"zenoh endpoint {endpoint!r} must be {protocol}/<host>:<port>")
    if not port.isascii() or not port.isdigit() or int(port) > 65535:
        raise ValueError(f"zenoh endpoint {endpoint!r}: port {port!r} must be 0-65535")
    return endpoint


@dataclass(frozen=True, slots=True, kw_only=True)
class ZenohOptions:
    """How a process joins the fleet's Zenoh network.

    Attributes
    ----------
    mode : {"peer", "client", "router"}
        Zenoh mode; "router" makes this session a router (``hullwatch-gcs router``).
    listen, connect : tuple of str
        Endpoints (see :func:`validate_endpoint`). Empty: leave the config file's / zenoh's.
    config_file : str, optional
        A zenoh JSON5 config loaded first (TLS, authentication, access control, and any other
        zenoh setting). The options below override it only where ``explicit`` names them or
        where the file leaves the setting unset (:func:`to_zenoh_config`).
    multicast_scouting : bool
        UDP multicast discovery; off by default (explicit endpoints, loopback).
    lease_ms : int, optional
        Transport lease: a frozen peer is seen gone after about this long. None keeps zenoh's
        default (10 s).
    connect_retry_ms : int
        Fixed retry period for connect endpoints that are not up yet (reconnect ~0.5 s).
    explicit : frozenset of str, optional
        The fields the user gave on the command line (``mode``, ``listen``, ``connect``,
        ``multicast_scouting``, ``lease_ms``, ``connect_retry_ms``): these override the config
        file; the others are the program's defaults, used only where the file is silent. None
        (the default): every field is explicit.
    """

    mode: Literal["peer", "client", "router"] = "peer"
    listen: tuple[str, ...] = ()
    connect: tuple[str, ...] = ()
    config_file: str | None = None
    multicast_scouting: bool = False
    lease_ms: int | None = 1000
    connect_retry_ms: int = 500
    explicit: frozenset[str] | None = None

    def __post_init__(self) -> None:
        if self.mode not in ("peer", "client", "router"):
            raise ValueError(f"mode {self.mode!r} must be peer, client or router")
        for name in ("listen", "connect"):
            endpoints = getattr(self, name)
            if isinstance(endpoints, str) or not isinstance(endpoints, tuple | list):
                raise ValueError(f"{name} must be a tuple of endpoints, got {endpoints!r}")
            for endpoint in endpoints:
                validate_endpoint(endpoint)
            object.__setattr__(self, name, tuple(endpoints))
        if self.config_file is not None and not isinstance(self.config_file, str):
            raise ValueError(f"config_file must be a path string, got {self.config_file!r}")
        if not isinstance(self.multicast_scouting, bool):
            raise ValueError("multicast_scouting must be a bool")
        if self.lease_ms is not None and (
            isinstance(self.lease_ms, bool)
            or not isinstance(self.lease_ms, int)
            or self.lease_ms < 100
        ):
            raise ValueError(f"lease_ms={self.lease_ms!r} must be an integer >= 100 or None")
        if (
            isinstance(self.connect_retry_ms, bool)
            or not isinstance(self.connect_retry_ms, int)
            or self.connect_retry_ms < 10
        ):
            raise ValueError(f"connect_retry_ms={self.connect_retry_ms!r} must be an integer >= 10")
        if self.explicit is not None:
            unknown = set(self.explicit) - set(_SETTING_FIELDS)
            if unknown:
                raise ValueError(f"explicit names unknown options {sorted(unknown)}")
            object.__setattr__(self, "explicit", frozenset(self.explicit))


#: ZenohOptions field -> the zenoh config key it sets.
_SETTING_FIELDS: Final = {
    "mode": "mode",
    "multicast_scouting": "scouting/multicast/enabled",
    "connect_retry_ms": "connect/retry",
    "listen": "listen/endpoints",
    "connect": "connect/endpoints",
    "lease_ms": "transport/link/tx/lease",
}


def default_endpoints(
    role: Literal["sim", "companion", "gcs"],
    sysid: int | None = None,
    *,
    host: str = DEFAULT_HOST,
    base_port: int = DEFAULT_BASE_PORT,
) -> ZenohOptions:
    """The design's default endpoints for one process on one machine (docs/design.md §5).

    Raises
    ------
    ValueError
        For an unknown role, a companion without a sysid in [1, 65535 − base_port], or a bad
        host/port.
    """
    if not 1 <= base_port <= 65535:
        raise ValueError(f"base_port={base_port} must be in [1, 65535]")
    hub = f"tcp/{host}:{base_port}"
    if role == "sim":
        return ZenohOptions(listen=(hub,))
    if role == "gcs":
        return ZenohOptions(listen=(f"tcp/{host}:0",), connect=(hub,))
    if role == "companion":
        if sysid is None or isinstance(sysid, bool) or not 1 <= sysid <= 65535 - base_port:
            raise ValueError(f"companion sysid={sysid!r} must be in [1, {65535 - base_port}]")
        return ZenohOptions(listen=(f"tcp/{host}:{base_port + sysid}",), connect=(hub,))
    raise ValueError(f"role {role!r} must be sim, companion or gcs")


def _one_line(exc: BaseException) -> str:
    """zenoh's error text without Rust source locations, on one line."""
    text = _RUST_LOCATION_RE.sub("", str(exc))
    return " ".join(text.split()).strip(" .[]") or type(exc).__name__


def to_zenoh_config(options: ZenohOptions) -> zenoh.Config:
    """Build a :class:`zenoh.Config`: ``config_file`` first, then the options inserted.

    Raises
    ------
    BusError
        If the config file cannot be read or zenoh rejects a value (one line).
    """
    try:
        if options.config_file is not None:
            config = zenoh.Config.from_file(options.config_file)
        else:
            config = zenoh.Config()
    except (zenoh.ZError, OSError, ValueError) as exc:
        raise BusError(f"zenoh config file {options.config_file}: {_one_line(exc)}") from None
    settings: list[tuple[str, str]] = [
        ("mode", json.dumps(options.mode)),
        ("multicast_scouting", json.dumps(options.multicast_scouting)),
        (
            "connect_retry_ms",
            json.dumps(
                {
                    "period_init_ms": options.connect_retry_ms,
                    "period_max_ms": options.connect_retry_ms,
                    "period_increase_factor": 1.0,
                }
            ),
        ),
    ]
    if options.listen:
        settings.append(("listen", json.dumps(list(options.listen))))
    if options.connect:
        settings.append(("connect", json.dumps(list(options.connect))))
    if options.lease_ms is not None:
        settings.append(("lease_ms", str(options.lease_ms)))
    if options.config_file is not None and options.explicit is not None:
        file_text = _read_text(options.config_file)
        settings = [
            (name, value)
            for name, value in settings
            if name in options.explicit or not _file_sets(config, name, file_text)
        ]
    for name, value in settings:
        key = _SETTING_FIELDS[name]
        try:
            config.insert_json5(key, value)
        except zenoh.ZError as exc:
            raise BusError(f"zenoh config {key}={value}: {_one_line(exc)}") from None
    return config


def _read_text(path: str) -> str:
    try:
        with open(path, encoding="utf-8", errors="replace") as f:
            return f.read()
    except OSError as exc:
        raise BusError(f"zenoh config file {path}: {_one_line(exc)}") from None


def _file_sets(config: zenoh.Config, name: str, file_text: str) -> bool:
    """Whether the loaded config file sets the key of field ``name``.

    Unset, ``mode``, ``scouting/multicast/enabled`` and ``connect/retry`` read back as null
    and ``connect/endpoints`` as []; ``listen/endpoints`` and the lease hold zenoh's defaults,
    so a value other than the default counts as set, and so does a lease named in the file
    (a file that writes zenoh's own 10 s lease keeps it).
    """
    key = _SETTING_FIELDS[name]
    value = json.loads(config.get_json(key))
    default = json.loads(zenoh.Config().get_json(key))
    if value != default:
        return True
    return name == "lease_ms" and re.search(r"\blease\b", file_text) is not None


def config_value(options: ZenohOptions, key: str) -> object:
    """The value zenoh would use for ``key`` (e.g. ``"transport/link/tls"``), as JSON data.

    Built like :func:`to_zenoh_config` (the config file, then the options); opens nothing.
    Unset leaves are None; some keys hold per-mode defaults (``listen/endpoints`` is
    ``{"router": [...], "peer": [...]}`` until set).

    Raises
    ------
    BusError
        If the config cannot be built or zenoh has no such key (one line).
    """
    config = to_zenoh_config(options)
    try:
        text = config.get_json(key)
    except zenoh.ZError as exc:
        raise BusError(f"zenoh config key {key!r}: {_one_line(exc)}") from None
    value: object = json.loads(text)
    return value


class _Undeclarable(Protocol):
    def undeclare(self) -> None: ...


class Waker:
    """Wakes a ``select`` loop from zenoh callbacks: a non-blocking socket pair.

    A callback calls :meth:`wake`; the loop selects on :meth:`fileno` and calls :meth:`drain`
    when it was readable. Wakes coalesce (a full buffer means the loop is awake anyway).
    """

    def __init__(self) -> None:
        self._r, self._w = socket.socketpair()
        self._r.setblocking(False)
        self._w.setblocking(False)

    def fileno(self) -> int:
        """The descriptor that becomes readable on :meth:`wake`."""
        return self._r.fileno()

    def wake(self) -> None:
        """Make :meth:`fileno` readable (any thread)."""
        with contextlib.suppress(OSError):
            self._w.send(b"w")

    def drain(self) -> None:
        """Consume the pending wakes."""
        with contextlib.suppress(OSError):
            while self._r.recv(4096):
                pass

    def close(self) -> None:
        """Close both ends (idempotent)."""
        self._r.close()
        self._w.close()


class Declaration:
    """Handle of something declared on a :class:`PeerBus`; :meth:`undeclare` is idempotent."""

    __slots__ = ("_bus", "_handle", "key")

    def __init__(self, bus: PeerBus, handle: _Undeclarable, key: str) -> None:
        self._bus = bus
        self._handle: _Undeclarable | None = handle
        self.key = key

    def undeclare(self) -> None:
        """Undeclare (subscriber, token, queryable …) now; later calls do nothing."""
        handle, self._handle = self._handle, None
        if handle is not None:
            self._bus._forget(self)
            _undeclare_quietly(handle, self.key)


class Publisher(Declaration):
    """A declared publisher for one key; :meth:`put` sends bytes (never raises on no subscriber)."""

    __slots__ = ("_publisher",)

    def __init__(self, bus: PeerBus, publisher: zenoh.Publisher, key: str) -> None:
        super().__init__(bus, publisher, key)
        self._publisher = publisher

    def matched(self) -> bool:
        """Whether a subscriber matches the key now (what is put before that reaches nobody);
        True where zenoh cannot tell."""
        try:
            status: Any = self._publisher.matching_status  # typed bool, a MatchingStatus in 1.x
        except (zenoh.ZError, AttributeError):
            return True
        return bool(getattr(status, "matching", status))

    def put(self, payload: bytes) -> None:
        """Publish ``payload``; raise :class:`BusError` if the session is closed."""
        try:
            self._publisher.put(payload)
        except zenoh.ZError as exc:
            raise BusError(f"zenoh put on {self.key}: {_one_line(exc)}") from None


def _direct(callback: Callable[[zenoh.Sample], None]) -> Any:
    """``callback`` run on zenoh's own receiving thread (``indirect=False``).

    The default hands every sample to one Python thread per subscriber: a thread wake and
    a GIL hand-off per sample, about half a percent of a core per companion and a few
    hundred µs of latency. Older zenoh-python without the (unstable) flag gets the default.
    """
    try:
        return zenoh.handlers.Callback(callback, indirect=False)
    except (TypeError, AttributeError):
        return callback


def _undeclare_quietly(handle: _Undeclarable, key: str) -> None:
    try:
        handle.undeclare()
    except Exception as exc:  # teardown must go on
        _LOG.debug("undeclare %s failed: %s", key, _one_line(exc))


def _congestion(drop_if_congested: bool) -> zenoh.CongestionControl:
    return zenoh.CongestionControl.DROP if drop_if_congested else zenoh.CongestionControl.BLOCK


class PeerBus:
    """One zenoh session, bytes in and out (see the module docstring for threading rules).

    Parameters
    ----------
    options : ZenohOptions, optional
        Endpoints and mode; default ``ZenohOptions()`` (peer, zenoh's default listen).

    Raises
    ------
    BusError
        If the session cannot be opened, e.g. a listen endpoint already in use (named).
    """

    def __init__(self, options: ZenohOptions | None = None) -> None:
        self.options = options if options is not None else ZenohOptions()
        config = to_zenoh_config(self.options)
        try:
            self._session = zenoh.open(config)
        except zenoh.ZError as exc:
            raise BusError(_open_error(self.options, exc)) from None
        self._lock = threading.Lock()
        self._declarations: list[Declaration] = []
        self._callback_errors = 0
        self._failed_keys: set[str] = set()
        self._closed = False

    # -- context manager ---------------------------------------------------------------------

    def __enter__(self) -> PeerBus:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        traceback: TracebackType | None,
    ) -> None:
        self.close()

    # -- counters -----------------------------------------------------------------------------

    @property
    def callback_errors(self) -> int:
        """Number of exceptions raised by user callbacks and handlers (caught here)."""
        with self._lock:
            return self._callback_errors

    @property
    def closed(self) -> bool:
        """True once :meth:`close` has run."""
        return self._closed

    @property
    def zid(self) -> str:
        """This session's zenoh id."""
        return str(self._session.zid())

    def peer_count(self) -> int:
        """Number of zenoh peers this session is connected to right now."""
        return len(self._session.info.peers_zid())

    def connected_sessions(self) -> list[tuple[str, str]]:
        """``(zid, whatami)`` of every session with a transport to this one right now.

        ``whatami`` is ``"client"``, ``"peer"`` or ``"router"``; a router sees its clients here
        (they are not in :meth:`peer_count`).
        """
        return [(str(t.zid), str(t.whatami)) for t in self._session.info.transports()]

    def _callback_failed(self, key: str, exc: BaseException) -> None:
        with self._lock:
            self._callback_errors += 1
            first = key not in self._failed_keys
            self._failed_keys.add(key)
        if first:  # log once per key: a broken callback at 10 Hz must not flood the log
            _LOG.warning("callback for %s raised %s: %s", key, type(exc).__name__, exc)

    # -- declarations -------------------------------------------------------------------------

    def _remember(self, declaration: Declaration) -> None:
        with self._lock:
            self._declarations.append(declaration)

    def _forget(self, declaration: Declaration) -> None:
        with self._lock:
            if declaration in self._declarations:
                self._declarations.remove(declaration)

    def _check_open(self) -> None:
        if self._closed:
            raise BusError("zenoh session is closed")

    def publisher(
        self,
        key: str,
        *,
        drop_if_congested: bool = True,
        express: bool = True,
        remote_only: bool = False,
    ) -> Publisher:
        """Declare a publisher on ``key``.

        Telemetry defaults: express (no batching delay) and dropped under congestion rather
        than blocking the caller's loop. Use ``drop_if_congested=False`` for handshakes that
        must arrive (lockstep clock). ``remote_only`` skips this session's own subscribers
        (a companion's ``…/dekf/*`` subscriber would otherwise decode its own messages).
        """
        self._check_open()
        locality = zenoh.Locality.REMOTE if remote_only else zenoh.Locality.ANY
        try:
            handle = self._session.declare_publisher(
                key,
                congestion_control=_congestion(drop_if_congested),
                express=express,
                allowed_destination=locality,
            )
        except zenoh.ZError as exc:
            raise BusError(f"zenoh publisher on {key}: {_one_line(exc)}") from None
        publisher = Publisher(self, handle, key)
        self._remember(publisher)
        return publisher

    def put(
        self, key: str, payload: bytes, *, drop_if_congested: bool = True, express: bool = True
    ) -> None:
        """Publish ``payload`` once on ``key`` without declaring a publisher."""
        self._check_open()
        try:
            self._session.put(
                key,
                payload,
                congestion_control=_congestion(drop_if_congested),
                express=express,
            )
        except zenoh.ZError as exc:
            raise BusError(f"zenoh put on {key}: {_one_line(exc)}") from None

    def subscribe(self, key_expr: str, callback: Callable[[str, bytes], None]) -> Declaration:
        """Call ``callback(key, payload)`` on a zenoh thread for every PUT matching ``key_expr``.

        The callback runs on zenoh's receiving thread itself (no hand-off to a Python thread
        per subscriber): it must be short and must not call back into the session.
        DELETE samples are ignored. Exceptions in ``callback`` are caught and counted.
        """
        self._check_open()

        def on_sample(sample: zenoh.Sample) -> None:
            key = str(sample.key_expr)
            try:
                if sample.kind == zenoh.SampleKind.PUT:
                    callback(key, sample.payload.to_bytes())
            except Exception as exc:  # must not reach zenoh's thread
                self._callback_failed(key, exc)

        try:
            handle = self._session.declare_subscriber(key_expr, _direct(on_sample))
        except zenoh.ZError as exc:
            raise BusError(f"zenoh subscriber on {key_expr}: {_one_line(exc)}") from None
        declaration = Declaration(self, handle, key_expr)
        self._remember(declaration)
        return declaration

    def declare_token(self, key: str) -> Declaration:
        """Declare a liveliness token; it disappears for others when undeclared or on close."""
        self._check_open()
        try:
            handle = self._session.liveliness().declare_token(key)
        except zenoh.ZError as exc:
            raise BusError(f"zenoh liveliness token {key}: {_one_line(exc)}") from None
        declaration = Declaration(self, handle, key)
        self._remember(declaration)
        return declaration

    def watch_liveliness(self, key_expr: str, callback: Callable[[str, bool], None]) -> Declaration:
        """Call ``callback(key, alive)`` for tokens matching ``key_expr`` (zenoh thread).

        ``alive`` is True when a token appears (existing ones are reported at once: history)
        and False when it disappears (undeclared, holder closed, or its lease expired).
        """
        self._check_open()

        def on_sample(sample: zenoh.Sample) -> None:
            key = str(sample.key_expr)
            try:
                callback(key, sample.kind == zenoh.SampleKind.PUT)
            except Exception as exc:  # must not reach zenoh's thread
                self._callback_failed(key, exc)

        try:
            handle = self._session.liveliness().declare_subscriber(
                key_expr, on_sample, history=True
            )
        except zenoh.ZError as exc:
            raise BusError(f"zenoh liveliness subscriber {key_expr}: {_one_line(exc)}") from None
        declaration = Declaration(self, handle, key_expr)
        self._remember(declaration)
        return declaration

    def declare_queryable(self, key: str, handler: Callable[[bytes], bytes]) -> Declaration:
        """Answer queries on ``key`` with ``handler(query_payload) -> reply_payload``.

        Runs on a zenoh thread. If ``handler`` raises, the query gets an error reply (which
        :meth:`query` skips) and the failure is counted.
        """
        self._check_open()

        def on_query(query: zenoh.Query) -> None:
            query_key = str(query.key_expr)
            try:
                payload = query.payload
                reply = handler(b"" if payload is None else payload.to_bytes())
                query.reply(query.key_expr, reply)
            except Exception as exc:  # must not reach zenoh's thread
                self._callback_failed(query_key, exc)
                try:
                    query.reply_err(b"handler failed")
                except Exception:
                    _LOG.debug("reply_err on %s failed", query_key)

        try:
            handle = self._session.declare_queryable(key, on_query)
        except zenoh.ZError as exc:
            raise BusError(f"zenoh queryable on {key}: {_one_line(exc)}") from None
        declaration = Declaration(self, handle, key)
        self._remember(declaration)
        return declaration

    def query(self, key: str, payload: bytes, timeout_s: float) -> list[bytes]:
        """Send a query with ``payload``; return the successful replies within ``timeout_s``.

        Blocks for at most about ``timeout_s`` (less once every matching queryable answered).
        An empty list means nobody answered in time.
        """
        self._check_open()
        if not timeout_s > 0.0:
            raise ValueError(f"timeout_s={timeout_s} must be > 0")
        try:
            replies = self._session.get(key, payload=payload, timeout=timeout_s)
            results: list[bytes] = []
            for reply in replies:
                sample = reply.ok
                if sample is not None:
                    results.append(sample.payload.to_bytes())
        except zenoh.ZError as exc:
            raise BusError(f"zenoh query on {key}: {_one_line(exc)}") from None
        return results

    def close(self) -> None:
        """Undeclare everything (newest first), then close the session; idempotent."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            declarations = list(reversed(self._declarations))
        for declaration in declarations:
            declaration.undeclare()
        try:
            self._session.close()  # type: ignore[no-untyped-call]
        except Exception as exc:  # closing must not raise on teardown
            _LOG.debug("zenoh session close failed: %s", _one_line(exc))


def _open_error(options: ZenohOptions, exc: BaseException) -> str:
    text = _one_line(exc)
    if "address already in use" in text.lower():
        busy = [ep for ep in options.listen if _port_of(ep) and _port_of(ep) in text]
        where = ", ".join(busy or options.listen)
        return f"cannot listen on {where}: address already in use (another process holds it)"
    endpoints = ", ".join(
        [f"listen {ep}" for ep in options.listen] + [f"connect {ep}" for ep in options.connect]
    )
    return f"cannot open zenoh session ({endpoints or 'default endpoints'}): {text}"


def _port_of(endpoint: str) -> str:
    address = re.split(r"[?#]", endpoint.partition("/")[2], maxsplit=1)[0]
    port = address.rpartition(":")[2]
    return f":{port}" if port.isdigit() else ""


# --- command-line options shared by every program that opens a bus ---------------------------


def endpoint_argument(text: str) -> str:
    """argparse ``type=`` for a Zenoh endpoint: one clear line for a malformed one."""
    try:
        return validate_endpoint(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def add_zenoh_arguments(
    parser: argparse.ArgumentParser | argparse._ArgumentGroup,
    *,
    listen_help: str,
    connect_help: str,
) -> None:
    """``--zenoh-mode``, ``--zenoh-listen``, ``--zenoh-connect`` (both repeatable) and
    ``--zenoh-config``; read them back with :func:`zenoh_options_from_args`."""
    parser.add_argument("--zenoh-mode", choices=("peer", "client"), default=None,
                        help="zenoh mode (default: the config file's, else peer)")  # fmt: skip
    parser.add_argument("--zenoh-listen", type=endpoint_argument, action="append", default=None,
                        metavar="ENDPOINT", help=listen_help)  # fmt: skip
    parser.add_argument("--zenoh-connect", type=endpoint_argument, action="append", default=None,
                        metavar="ENDPOINT", help=connect_help)  # fmt: skip
    parser.add_argument("--zenoh-config", default=None, metavar="FILE", help="zenoh JSON5 config")


def zenoh_options_from_args(args: argparse.Namespace, defaults: ZenohOptions) -> ZenohOptions:
    """The options of :func:`add_zenoh_arguments`; what the command line does not give comes
    from ``defaults``, and then, with ``--zenoh-config``, only where the file is silent."""
    given = {
        "mode": args.zenoh_mode is not None,
        "listen": bool(args.zenoh_listen),
        "connect": bool(args.zenoh_connect),
    }
    return dataclasses.replace(
        defaults,
        mode=args.zenoh_mode if args.zenoh_mode is not None else defaults.mode,
        listen=tuple(args.zenoh_listen) if args.zenoh_listen else defaults.listen,
        connect=tuple(args.zenoh_connect) if args.zenoh_connect else defaults.connect,
        config_file=args.zenoh_config,
        explicit=frozenset(name for name, yes in given.items() if yes),
    )


def describe(options: ZenohOptions) -> str:
    """What zenoh will use, the config file applied: mode, endpoints, scouting, lease (one line).

    Raises
    ------
    BusError
        If the config cannot be built (one line).
    """
    config = to_zenoh_config(options)
    mode = json.loads(config.get_json("mode")) or "peer"
    listen = json.loads(config.get_json("listen/endpoints"))
    if isinstance(listen, dict):
        listen = listen.get(mode, [])
    connect = json.loads(config.get_json("connect/endpoints"))
    if isinstance(connect, dict):
        connect = connect.get(mode, [])
    multicast = json.loads(config.get_json("scouting/multicast/enabled"))
    lease_ms = json.loads(config.get_json("transport/link/tx/lease"))
    return (
        f"{mode}, listen {', '.join(listen) or '-'}, connect {', '.join(connect) or '-'}, "
        f"multicast scouting {'off' if multicast is False else 'on'}, lease {lease_ms} ms"
        + (f", config {options.config_file}" if options.config_file else "")
    )
