"""``hullwatch-gcs router``: a Zenoh router so that companions on several machines can meet.

No ``zenohd`` is packaged in the registries Hullwatch uses, but a zenoh session opened in router
mode routes for its clients. The router listens on one or more endpoints
(``tcp/0.0.0.0:7447``, ``tls/0.0.0.0:7447`` …); companions, the simulator and the ground station
connect to it in client mode (docs/design.md §5). ``zenohd`` stays the production alternative: it
reads the same JSON5 config files.

Security is zenoh's and comes from a config file (``--zenoh-config``): TLS endpoints, mutual TLS
(every client shows a certificate signed by the fleet's CA) and user/password authentication.
:func:`secure_config`, :func:`write_config` and :func:`write_dictionary` write those files for
the router and for each client, so the README's example and the tests use the same code.

Exit codes: 0 after SIGINT/SIGTERM or a successful ``--check-config``; 2 for bad input (an
endpoint, a config file that is missing, unreadable or names missing certificate files); 1 when
the router cannot run (e.g. its port is in use). Errors are one line, never a traceback.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys
import threading
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import FrameType
from typing import Any, Final, Literal

from estimator.core import cli_values
from estimator.peer_bus import (
    BusError,
    PeerBus,
    ZenohOptions,
    config_value,
    endpoint_argument,
    validate_endpoint,
)
from gcs.cli_base import OneLineParser

__all__ = [
    "RouterPlan",
    "RouterSetupError",
    "main",
    "register",
    "resolve",
    "run",
    "secure_config",
    "write_config",
    "write_dictionary",
]

EXIT_OK: Final = 0
EXIT_FAILURE: Final = 1
EXIT_USAGE: Final = 2
PROG: Final = "hullwatch-gcs router"
POLL_S: Final = 0.5
#: TLS config leaves that name files (zenoh 1.10, ``transport/link/tls/…``).
TLS_FILE_KEYS: Final = (
    "root_ca_certificate",
    "listen_certificate",
    "listen_private_key",
    "connect_certificate",
    "connect_private_key",
)
_SECURE_PROTOCOLS: Final = ("tls", "quic")


class RouterSetupError(ValueError):
    """The router's input is wrong (endpoint, config file, certificate path); one line."""


# -- config files ---------------------------------------------------------------------------


def _path_or_none(name: str, value: str | os.PathLike[str] | None) -> str | None:
    if value is None:
        return None
    if not isinstance(value, str | os.PathLike) or not str(value):
        raise ValueError(f"{name} must be a non-empty path, got {value!r}")
    return str(value)


def _endpoints(name: str, endpoints: Sequence[str]) -> list[str]:
    if isinstance(endpoints, str):
        raise ValueError(f"{name} must be a sequence of endpoints, got the string {endpoints!r}")
    try:
        return [validate_endpoint(endpoint) for endpoint in endpoints]
    except ValueError as exc:
        raise ValueError(f"{name}: {exc}") from None


def secure_config(
    role: Literal["router", "client"],
    *,
    ca: str | os.PathLike[str] | None = None,
    cert: str | os.PathLike[str] | None = None,
    key: str | os.PathLike[str] | None = None,
    user: str | None = None,
    password: str | None = None,
    dictionary_file: str | os.PathLike[str] | None = None,
    listen: Sequence[str] = (),
    connect: Sequence[str] = (),
    mtls: bool = True,
    connect_timeout_ms: int | None = None,
) -> dict[str, Any]:
    """A zenoh 1.10 config (JSON data) for a secure fleet: TLS, mutual TLS and user/password.

    Parameters
    ----------
    role : {"router", "client"}
        ``"router"`` for ``hullwatch-gcs router`` (or zenohd); ``"client"`` for a companion,
        the simulator or the ground station in ``--zenoh-mode client``.
    ca : path, optional
        The fleet CA certificate (PEM). The router verifies client certificates with it (mTLS);
        a client verifies the router's certificate with it (needed for ``tls/`` endpoints).
    cert, key : path, optional
        This process's certificate and private key (PEM), signed by ``ca``. The router's
        certificate must name the address clients dial (subjectAltName IP or DNS).
    user, password : str, optional
        Credentials this process presents (usrpwd authentication); both or neither. Both
        sides must agree: zenoh 1.10 refuses a client that presents credentials to a router
        without a dictionary, as well as one that presents none to a router with one.
    dictionary_file : path, optional
        Router only: the ``user:password`` lines it accepts (see :func:`write_dictionary`).
    listen, connect : sequence of str
        Endpoints written into the file (a process's ``--zenoh-listen``/``--zenoh-connect``
        and the router's ``--zenoh-listen``/``--zenoh-connect`` replace them).
    mtls : bool
        Mutual TLS: the router demands a certificate from every client; a client presents
        ``cert``/``key``.
    connect_timeout_ms : int, optional
        How long ``connect`` keeps trying before the session fails to open (zenoh's client
        default is to fail at once when the router is not up yet); -1 waits for ever.

    Returns
    -------
    dict
        JSON-serialisable config; write it with :func:`write_config`.

    Raises
    ------
    ValueError
        Naming the field that is missing, inconsistent or malformed.
    """
    if role not in ("router", "client"):
        raise ValueError(f"role {role!r} must be router or client")
    ca_s = _path_or_none("ca", ca)
    cert_s = _path_or_none("cert", cert)
    key_s = _path_or_none("key", key)
    dictionary_s = _path_or_none("dictionary_file", dictionary_file)
    listen_l = _endpoints("listen", listen)
    connect_l = _endpoints("connect", connect)
    if not isinstance(mtls, bool):
        raise ValueError(f"mtls must be a bool, got {mtls!r}")
    if (cert_s is None) != (key_s is None):
        raise ValueError("cert and key go together: give both or neither")
    if (user is None) != (password is None):
        raise ValueError("user and password go together: give both or neither")
    for name, text in (("user", user), ("password", password)):
        if text is not None and (not isinstance(text, str) or not text or "\n" in text):
            raise ValueError(f"{name} must be a non-empty one-line string")
    if user is not None and ":" in user:
        raise ValueError(f"user {user!r} must not contain ':' (the dictionary separator)")
    if connect_timeout_ms is not None and (
        isinstance(connect_timeout_ms, bool)
        or not isinstance(connect_timeout_ms, int)
        or connect_timeout_ms < -1
    ):
        raise ValueError(f"connect_timeout_ms={connect_timeout_ms!r} must be an integer >= -1")
    secure_listen = [ep for ep in listen_l if ep.split("/", 1)[0] in _SECURE_PROTOCOLS]
    secure_connect = [ep for ep in connect_l if ep.split("/", 1)[0] in _SECURE_PROTOCOLS]
    if role == "router":
        if secure_listen and cert_s is None:
            raise ValueError(f"cert and key are needed to listen on {secure_listen[0]}")
        if mtls and ca_s is None:
            raise ValueError("ca is needed for mtls (the router checks client certificates)")
    else:
        if dictionary_s is not None:
            raise ValueError("dictionary_file is for the router (the side that accepts)")
        if mtls and cert_s is None:
            raise ValueError("cert and key are needed for mtls (the client shows a certificate)")
        if secure_connect and ca_s is None:
            raise ValueError(f"ca is needed to verify the router at {secure_connect[0]}")

    tls: dict[str, Any] = {}
    if ca_s is not None:
        tls["root_ca_certificate"] = ca_s
    if cert_s is not None:
        # The router uses its certificate both ways (clients in, other routers out).
        if role == "router":
            tls["listen_certificate"] = cert_s
            tls["listen_private_key"] = key_s
        tls["connect_certificate"] = cert_s
        tls["connect_private_key"] = key_s
    if tls or mtls:
        tls["enable_mtls"] = mtls
    usrpwd: dict[str, Any] = {}
    if user is not None:
        usrpwd["user"] = user
        usrpwd["password"] = password
    if dictionary_s is not None:
        usrpwd["dictionary_file"] = dictionary_s

    config: dict[str, Any] = {
        "mode": role,
        "scouting": {"multicast": {"enabled": False}},
    }
    if listen_l:
        config["listen"] = {"endpoints": listen_l}
    connect_section: dict[str, Any] = {}
    if connect_l:
        connect_section["endpoints"] = connect_l
    if connect_timeout_ms is not None:
        connect_section["timeout_ms"] = connect_timeout_ms
    if connect_section:
        config["connect"] = connect_section
    transport: dict[str, Any] = {}
    if tls:
        transport["link"] = {"tls": tls}
    if usrpwd:
        transport["auth"] = {"usrpwd": usrpwd}
    if transport:
        config["transport"] = transport
    return config


def _write_private(path: str | os.PathLike[str], text: str) -> Path:
    """Write ``text`` to ``path`` readable by its owner only (it may hold a password)."""
    target = Path(path)
    fd = os.open(target, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w", encoding="utf-8") as handle:
        handle.write(text)
    os.chmod(target, 0o600)  # O_CREAT's mode does not apply to an existing file
    return target


def write_config(path: str | os.PathLike[str], config: Mapping[str, Any]) -> Path:
    """Write ``config`` as a zenoh config file (JSON, which is valid JSON5), mode 0600.

    Returns the path. Raises OSError if it cannot be written, TypeError if ``config`` is not
    JSON-serialisable.
    """
    return _write_private(path, json.dumps(config, indent=2) + "\n")


def write_dictionary(path: str | os.PathLike[str], users: Mapping[str, str]) -> Path:
    """Write the router's usrpwd dictionary: one ``user:password`` line per user, mode 0600.

    Raises
    ------
    ValueError
        For an empty mapping, an empty user, a ``:`` in a user or a newline anywhere.
    """
    if not users:
        raise ValueError("users must name at least one user")
    lines = []
    for user, password in users.items():
        if not user or ":" in user or "\n" in user:
            raise ValueError(f"user {user!r} must be non-empty, without ':' or newlines")
        if not password or "\n" in password:
            raise ValueError(f"password of {user!r} must be non-empty and one line")
        lines.append(f"{user}:{password}\n")
    return _write_private(path, "".join(lines))


# -- resolving the command line ---------------------------------------------------------------


@dataclass(frozen=True, slots=True, kw_only=True)
class RouterPlan:
    """What ``hullwatch-gcs router`` will open, resolved from its arguments and config file.

    Attributes
    ----------
    options : ZenohOptions
        The session options (mode router).
    listen, connect : tuple of str
        The endpoints zenoh will use (arguments over the config file over zenoh's defaults).
    security : str
        Human summary, e.g. ``"tls, mtls, usrpwd"`` or ``"none"``.
    """

    options: ZenohOptions
    listen: tuple[str, ...]
    connect: tuple[str, ...]
    security: str


def _check_file(what: str, path: object) -> None:
    if not isinstance(path, str) or not path:
        raise RouterSetupError(f"{what} must be a file path, got {path!r}")
    try:
        with open(path, "rb"):
            pass
    except FileNotFoundError:
        raise RouterSetupError(f"{what} {path}: no such file") from None
    except IsADirectoryError:
        raise RouterSetupError(f"{what} {path}: is a directory") from None
    except OSError as exc:
        raise RouterSetupError(f"{what} {path}: {exc.strerror or exc}") from None


def _endpoint_list(value: object, what: str) -> tuple[str, ...]:
    if isinstance(value, dict):  # zenoh's per-mode defaults
        value = value.get("router", [])
    if not isinstance(value, list) or not all(isinstance(ep, str) for ep in value):
        raise RouterSetupError(f"{what} must be a list of endpoints, got {value!r}")
    try:
        return tuple(validate_endpoint(ep) for ep in value)
    except ValueError as exc:
        raise RouterSetupError(f"{what}: {exc}") from None


def _section(options: ZenohOptions, key: str) -> dict[str, Any]:
    value = config_value(options, key)
    return value if isinstance(value, dict) else {}


def resolve(
    *, listen: Sequence[str] = (), connect: Sequence[str] = (), config_file: str | None = None
) -> RouterPlan:
    """Check everything the router needs without opening anything.

    The config file must be readable and accepted by zenoh; every endpoint well formed; every
    certificate, key and dictionary file it names readable; a ``tls``/``quic`` listen endpoint
    needs ``listen_certificate`` and ``listen_private_key``, and mTLS needs
    ``root_ca_certificate``.

    Raises
    ------
    RouterSetupError
        One line saying what is wrong (exit code 2).
    """
    if config_file is not None:
        _check_file("zenoh config file", config_file)
    try:
        given = {"mode": True, "listen": bool(listen), "connect": bool(connect)}
        options = ZenohOptions(
            mode="router",
            listen=tuple(listen),
            connect=tuple(connect),
            config_file=config_file,
            # The file's scouting, lease and retry settings stand; the mode is always router.
            explicit=frozenset(name for name, yes in given.items() if yes),
        )
        listen_eff = _endpoint_list(config_value(options, "listen/endpoints"), "listen endpoints")
        connect_eff = _endpoint_list(
            config_value(options, "connect/endpoints"), "connect endpoints"
        )
        tls = _section(options, "transport/link/tls")
        usrpwd = _section(options, "transport/auth/usrpwd")
    except (ValueError, BusError) as exc:
        raise RouterSetupError(str(exc)) from None
    for name in TLS_FILE_KEYS:
        if tls.get(name) is not None:
            _check_file(f"transport/link/tls/{name}", tls[name])
    if usrpwd.get("dictionary_file") is not None:
        _check_file("transport/auth/usrpwd/dictionary_file", usrpwd["dictionary_file"])
    secure = [ep for ep in listen_eff if ep.split("/", 1)[0] in _SECURE_PROTOCOLS]
    if secure and (tls.get("listen_certificate") is None or tls.get("listen_private_key") is None):
        raise RouterSetupError(
            f"listening on {secure[0]} needs transport/link/tls/listen_certificate and "
            "listen_private_key in the zenoh config file"
        )
    mtls = bool(tls.get("enable_mtls"))
    if mtls and tls.get("root_ca_certificate") is None:
        raise RouterSetupError(
            "transport/link/tls/enable_mtls needs root_ca_certificate (the CA of the clients)"
        )
    features = []
    if secure:
        features.append("tls")
    if mtls and secure:
        features.append("mtls")
    if usrpwd.get("dictionary_file") is not None:
        features.append("usrpwd")
    return RouterPlan(
        options=options,
        listen=listen_eff,
        connect=connect_eff,
        security=", ".join(features) or "none",
    )


# -- the command ------------------------------------------------------------------------------


class _DeprecatedAppend(argparse._AppendAction):
    """A repeatable option kept under its old name: works, and says once what replaces it."""

    warned = False

    def __call__(
        self,
        parser: argparse.ArgumentParser,
        namespace: argparse.Namespace,
        values: Any,
        option_string: str | None = None,
    ) -> None:
        if not self.warned:
            self.warned = True
            print(
                f"{PROG}: warning: {option_string} is deprecated; use --zenoh-{self.dest}",
                file=sys.stderr,
                flush=True,
            )
        super().__call__(parser, namespace, values, option_string)


def register(subparsers: Any) -> None:
    """Add ``router`` to ``hullwatch-gcs``'s subparsers (``func(args) -> exit code``)."""
    p = subparsers.add_parser(
        "router",
        help="a Zenoh router for fleets on several machines (TLS, mTLS, user/password)",
        description=(
            "Run a Zenoh session in router mode until Ctrl-C or SIGTERM. Companions, the "
            "simulator and the ground station on other machines connect to it with "
            "--zenoh-mode client --zenoh-connect ENDPOINT. TLS, mutual TLS and user/password "
            "authentication come from a zenoh config file (--zenoh-config). zenohd, with the "
            "same config file, is the production alternative."
        ),
        epilog=cli_values.examples(
            "hullwatch-gcs router --zenoh-listen tcp/0.0.0.0:7447",
            "hullwatch-gcs router --zenoh-config router.json5 --check-config",
        ),
    )
    listen_help = (
        "endpoint to listen on, e.g. tls/0.0.0.0:7447 (repeatable; default: the config file's, "
        "else zenoh's tcp/[::]:7447)"
    )
    connect_help = "another router to connect to (repeatable; default: none)"
    for name, dest, text in (
        ("listen", "listen", listen_help),
        ("connect", "connect", connect_help),
    ):
        p.add_argument(f"--zenoh-{name}", action="append", type=endpoint_argument, default=None,
                       dest=dest, metavar="ENDPOINT", help=text)  # fmt: skip
        p.add_argument(f"--{name}", action=_DeprecatedAppend, type=endpoint_argument, default=None,
                       dest=dest, metavar="ENDPOINT",
                       help=f"deprecated alias of --zenoh-{name} (default: none)")  # fmt: skip
    p.add_argument(
        "--zenoh-config",
        default=None,
        metavar="FILE",
        help="zenoh JSON5 config file (TLS certificates, mTLS, usrpwd, access control)",
    )
    p.add_argument(
        "--check-config",
        action="store_true",
        help="check the arguments, endpoints and config file (and the files it names), "
        "then exit 0 without opening anything",
    )
    p.set_defaults(func=run)


def _error(message: str, code: int) -> int:
    print(f"{PROG}: error: {message}", file=sys.stderr, flush=True)
    return code


def run(args: argparse.Namespace) -> int:
    """Run the router (or only check its config); return the exit code."""
    try:
        plan = resolve(
            listen=args.listen or (),
            connect=args.connect or (),
            config_file=args.zenoh_config,
        )
    except RouterSetupError as exc:
        return _error(str(exc), EXIT_USAGE)
    where = ", ".join(plan.listen) or "nothing"
    if args.check_config:
        print(f"{PROG}: config ok: would listen on {where} (security: {plan.security})")
        return EXIT_OK

    stop = threading.Event()

    def on_signal(signum: int, frame: FrameType | None) -> None:
        stop.set()

    previous: dict[signal.Signals, Any] = {}
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            previous[sig] = signal.signal(sig, on_signal)
    try:
        try:
            bus = PeerBus(plan.options)
        except BusError as exc:
            return _error(str(exc), EXIT_FAILURE)
        try:
            print(
                f"{PROG}: zenoh router {bus.zid} listening on {where} "
                f"(security: {plan.security}); Ctrl-C to stop",
                flush=True,
            )
            _serve(bus, stop)
        finally:
            bus.close()
        print(f"{PROG}: stopped", flush=True)
        return EXIT_OK
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


def _serve(bus: PeerBus, stop: threading.Event) -> None:
    """Until ``stop``: report sessions that connect and leave (what an operator wants to see)."""
    known: dict[str, str] = {}
    while not stop.wait(POLL_S):
        now = dict(bus.connected_sessions())
        for zid in sorted(now.keys() - known.keys()):
            print(f"{PROG}: {now[zid]} {zid} connected", flush=True)
        for zid in sorted(known.keys() - now.keys()):
            print(f"{PROG}: {known[zid]} {zid} left", flush=True)
        known = now


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m gcs.router ARGS`` = ``hullwatch-gcs router ARGS``."""
    parser = OneLineParser(prog="hullwatch-gcs")
    register(parser.add_subparsers(dest="command", required=True, parser_class=OneLineParser))
    args = parser.parse_args(["router", *(sys.argv[1:] if argv is None else argv)])
    code: int = args.func(args)
    return code


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
