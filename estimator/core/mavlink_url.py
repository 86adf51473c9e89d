"""MAVLink endpoint URLs and system ids, one parser for every Hullwatch program (pure).

Accepted forms, all normalised to what pymavlink's ``mavlink_connection`` takes:

==============================  ==================================  ==========================
given                           normalised (:attr:`MavlinkUrl.text`)  meaning
==============================  ==================================  ==========================
``HOST:PORT``                   ``udpin:HOST:PORT``                 listen on UDP (pymavlink)
``udp:HOST:PORT``               ``udpin:HOST:PORT``                 listen on UDP (pymavlink)
``udpin:HOST:PORT``             ``udpin:HOST:PORT``                 listen on UDP
``udpout:HOST:PORT``            ``udpout:HOST:PORT``                send to HOST:PORT
``udpbcast:HOST:PORT``          ``udpbcast:HOST:PORT``              broadcast
``tcp:HOST:PORT``               ``tcp:HOST:PORT``                   connect (TCP client)
``tcpin:HOST:PORT``             ``tcpin:HOST:PORT``                 accept one TCP client
``udp://[HOST]:PORT``           ``udpin:HOST|0.0.0.0:PORT``         MAVSDK: listen on UDP
``udpin://[HOST]:PORT``         ``udpin:HOST|0.0.0.0:PORT``         MAVSDK: listen on UDP
``udpout://HOST:PORT``          ``udpout:HOST:PORT``                MAVSDK: send
``tcp://HOST:PORT``             ``tcp:HOST:PORT``                   MAVSDK: connect
``tcpin://[HOST]:PORT``         ``tcpin:HOST|0.0.0.0:PORT``         MAVSDK: accept
``/dev/ttyUSB0`` or ``COM3``    ``/dev/ttyUSB0``                    serial, baud from --baud
``/dev/ttyUSB0,57600``          ``/dev/ttyUSB0,57600``              serial at 57600 baud
``serial:///dev/ttyUSB0:57600``  ``/dev/ttyUSB0,57600``             MAVSDK serial
==============================  ==================================  ==========================

A listening form may leave the host empty (``udpin::14550``, ``udp://:14540``): all interfaces.
Port 0 (any free port) is allowed where the program listens, not where it sends or connects.

System ids: a vehicle is 1…255 (:data:`SYSID_MIN`, :data:`SYSID_MAX`); by convention ground
stations use 255. 0 is MAVLink's broadcast address, not a vehicle: no ``--sysid`` option takes
it, and ``hullwatch-gcs`` commands reach every vehicle with ``--all`` instead.

Every error is a :class:`UrlError` (a ValueError) of one line: ``MAVLink URL '…': <reason>``.
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass
from typing import Final, Literal

__all__ = [
    "SYSID_MAX",
    "SYSID_MIN",
    "URL_FORMS",
    "MavlinkUrl",
    "UrlError",
    "mavlink_url_arg",
    "parse_sysid",
    "parse_url",
    "sysid_arg",
]

UrlKind = Literal["udpin", "udpout", "udpbcast", "tcp", "tcpin", "serial"]

SYSID_MIN: Final = 1
SYSID_MAX: Final = 255

#: The forms named by the error for text that is no MAVLink URL at all.
URL_FORMS: Final = (
    "udpin:HOST:PORT, udpout:HOST:PORT, tcp:HOST:PORT, tcpin:HOST:PORT, HOST:PORT, "
    "MAVSDK udp://:PORT, udpout://HOST:PORT, tcp://HOST:PORT, serial:///dev/ttyUSB0:57600, "
    "or a serial device /dev/ttyUSB0[,BAUD]"
)

_PYMAVLINK_SCHEMES: Final[dict[str, UrlKind]] = {
    "udpin": "udpin",
    "udp": "udpin",  # pymavlink: udp: listens (input=True), as udpin:
    "udpout": "udpout",
    "udpbcast": "udpbcast",
    "tcp": "tcp",
    "tcpin": "tcpin",
}
_MAVSDK_SCHEMES: Final[dict[str, UrlKind]] = {
    "udp": "udpin",  # MAVSDK: udp://[host]:port listens
    "udpin": "udpin",
    "udpout": "udpout",
    "tcp": "tcp",
    "tcpin": "tcpin",
}
_LISTEN_KINDS: Final = ("udpin", "tcpin")


class UrlError(ValueError):
    """A MAVLink URL (or system id) that cannot be right: one line for a user."""


@dataclass(frozen=True, slots=True)
class MavlinkUrl:
    """A checked MAVLink endpoint.

    Attributes
    ----------
    kind : str
        udpin, udpout, udpbcast, tcp, tcpin or serial.
    host : str
        Host (network kinds) or device path (serial).
    port : int
        UDP/TCP port; 0 for serial.
    baud : int
        Serial baud rate given in the URL; 0 when not given (the program's ``--baud`` applies)
        and for network kinds.
    text : str
        The normalised URL: pymavlink's form, which parses back to this same value.
    """

    kind: UrlKind
    host: str
    port: int
    baud: int
    text: str

    @property
    def connection(self) -> str:
        """What ``pymavlink.mavutil.mavlink_connection`` takes (serial: the device only)."""
        return self.host if self.kind == "serial" else self.text

    @property
    def listens(self) -> bool:
        """True for the kinds that bind a local port (udpin, tcpin)."""
        return self.kind in _LISTEN_KINDS

    def baud_or(self, default_baud: int) -> int:
        """The URL's baud rate, or ``default_baud`` (``--baud``) when it gives none."""
        return self.baud or default_baud


def _fail(text: str, reason: str) -> UrlError:
    return UrlError(f"MAVLink URL {text!r}: {reason}")


def _network(original: str, kind: UrlKind, address: str) -> MavlinkUrl:
    host, colon, port_text = address.rpartition(":")
    if not colon:
        raise _fail(original, f"expected {kind}:HOST:PORT")
    if not host and kind in _LISTEN_KINDS:
        host = "0.0.0.0"
    if not host:
        raise _fail(original, f"a host is needed to {'connect' if kind == 'tcp' else 'send'}")
    if ":" in host or not host.isprintable() or any(c.isspace() for c in host):
        raise _fail(original, f"host {host!r} is not a host name or IPv4 address")
    if not port_text.isascii() or not port_text.isdigit():
        raise _fail(original, f"port {port_text!r} is not a number")
    port = int(port_text)
    low = 0 if kind in _LISTEN_KINDS else 1
    if not low <= port <= 65535:
        raise _fail(original, f"port {port} must be in [{low}, 65535]")
    return MavlinkUrl(kind, host, port, 0, f"{kind}:{host}:{port}")


def _is_device(device: str) -> bool:
    if device.startswith("/dev/") and len(device) > 5:
        return device.isprintable() and not any(c.isspace() or c in ",:" for c in device)
    return device.upper().startswith("COM") and device[3:].isascii() and device[3:].isdigit()


def _serial(original: str, device: str, baud_text: str | None) -> MavlinkUrl:
    if not _is_device(device):
        raise _fail(original, f"{device!r} is not a serial device (/dev/… or COMn)")
    baud = 0
    if baud_text is not None:
        if not baud_text.isascii() or not baud_text.isdigit() or int(baud_text) <= 0:
            raise _fail(original, f"baud rate {baud_text!r} must be a whole number > 0")
        baud = int(baud_text)
    return MavlinkUrl("serial", device, 0, baud, f"{device},{baud}" if baud else device)


def parse_url(text: str) -> MavlinkUrl:
    """Check and normalise a MAVLink URL of pymavlink's or MAVSDK's forms (module docstring).

    Raises
    ------
    UrlError
        One line naming the URL and what is wrong (including text that pymavlink would
        silently take for a serial port or a log file name).
    """
    if not isinstance(text, str) or not text.strip():
        raise UrlError("MAVLink URL is empty")
    text = text.strip()
    scheme, sep, rest = text.partition("://")
    if sep:
        if scheme == "serial":
            device, colon, baud_text = rest.rpartition(":")
            return _serial(text, device, baud_text) if colon else _serial(text, rest, None)
        kind = _MAVSDK_SCHEMES.get(scheme)
        if kind is None:
            raise _fail(text, f"unknown scheme {scheme + '://'!r}; expected {URL_FORMS}")
        return _network(text, kind, rest)
    scheme, sep, rest = text.partition(":")
    if sep and scheme in _PYMAVLINK_SCHEMES:
        return _network(text, _PYMAVLINK_SCHEMES[scheme], rest)
    device, comma, baud_text = text.partition(",")
    if _is_device(device) or device.startswith(("/dev/", "COM")):
        return _serial(text, device, baud_text if comma else None)
    if sep and rest.isascii() and rest.isdigit():  # pymavlink's bare HOST:PORT listens
        return _network(text, "udpin", text)
    raise _fail(text, f"expected {URL_FORMS}")


def parse_sysid(text: str | int) -> int:
    """A vehicle system id in [SYSID_MIN, SYSID_MAX] (0, the broadcast address, is refused)."""
    try:
        value = int(text)
    except ValueError:
        raise UrlError(f"sysid {text!r} is not an integer") from None
    if not SYSID_MIN <= value <= SYSID_MAX:
        raise UrlError(
            f"sysid {value} must be in [{SYSID_MIN}, {SYSID_MAX}] (0 is broadcast, not a vehicle)"
        )
    return value


def mavlink_url_arg(text: str) -> str:
    """argparse ``type=``: the normalised URL text (parse it again for its parts)."""
    try:
        return parse_url(text).text
    except UrlError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def sysid_arg(text: str) -> int:
    """argparse ``type=``: a vehicle system id (see :func:`parse_sysid`)."""
    try:
        return parse_sysid(text)
    except UrlError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
