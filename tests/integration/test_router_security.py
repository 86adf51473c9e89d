"""``hullwatch-gcs router``: clients meet through it; TLS + mTLS + usrpwd keep strangers out.

A throw-away PKI (fleet CA, router and client certificates, and a rogue CA with its own client
certificate) is made in a temporary folder with the ``openssl`` CLI, or the ``cryptography``
package when there is no openssl. The router runs as a real process (``python -m gcs.router``);
clients are :class:`PeerBus` sessions in client mode. Every wait has a deadline and every
process is killed in teardown.
"""

from __future__ import annotations

import contextlib
import datetime
import io
import ipaddress
import os
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest
from sim_testkit import free_ports

from estimator.peer_bus import BusError, PeerBus, ZenohOptions
from gcs.router import main, secure_config, write_config, write_dictionary

pytestmark = [pytest.mark.integration, pytest.mark.timeout(60)]

ROOT = Path(__file__).resolve().parents[2]
WAIT_S = 5.0
PASSWORD = "correct horse battery"
USERS = {"uav1": PASSWORD, "uav2": PASSWORD}


def free_port() -> int:
    return free_ports(1, socket.SOCK_STREAM)[0]


def wait_until(predicate: Callable[[], bool], timeout_s: float = WAIT_S) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.02)
    return predicate()


# -------------------------------------------------------------------------- throw-away PKI


@dataclass(frozen=True, slots=True, kw_only=True)
class Pki:
    ca: Path
    router_cert: Path
    router_key: Path
    clients: dict[str, tuple[Path, Path]]  # name -> (cert, key); "rogue" is from another CA


_SERVER_EXT = (
    "basicConstraints=CA:FALSE\nkeyUsage=digitalSignature,keyEncipherment\n"
    "extendedKeyUsage=serverAuth,clientAuth\nsubjectAltName=IP:127.0.0.1,DNS:localhost\n"
)
_CLIENT_EXT = (
    "basicConstraints=CA:FALSE\nkeyUsage=digitalSignature,keyEncipherment\n"
    "extendedKeyUsage=clientAuth\n"
)
_EC = ["-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes"]


def _openssl(openssl: str, *args: str, cwd: Path) -> None:
    subprocess.run([openssl, *args], cwd=cwd, check=True, capture_output=True, timeout=20)


def _openssl_pki(openssl: str, out: Path) -> Pki:
    """The README's commands: a CA, then keys + CSRs signed by it (EC P-256, 2 days)."""
    (out / "server.ext").write_text(_SERVER_EXT)
    (out / "client.ext").write_text(_CLIENT_EXT)

    def ca(name: str, cn: str) -> None:
        _openssl(openssl, "req", "-x509", *_EC, "-keyout", f"{name}.key", "-out",
                 f"{name}.pem", "-days", "2", "-subj", f"/CN={cn}", cwd=out)  # fmt: skip

    def leaf(name: str, cn: str, ca_name: str, ext: str) -> None:
        _openssl(openssl, "req", *_EC, "-keyout", f"{name}.key", "-out", f"{name}.csr",
                 "-subj", f"/CN={cn}", cwd=out)  # fmt: skip
        _openssl(openssl, "x509", "-req", "-in", f"{name}.csr", "-CA", f"{ca_name}.pem",
                 "-CAkey", f"{ca_name}.key", "-set_serial", str(int.from_bytes(os.urandom(8))),
                 "-days", "2", "-extfile", ext, "-out", f"{name}.pem", cwd=out)  # fmt: skip

    ca("ca", "hullwatch test fleet CA")
    ca("rogue-ca", "some other CA")
    leaf("router", "router", "ca", "server.ext")
    for name in USERS:
        leaf(name, name, "ca", "client.ext")
    leaf("rogue", "uav1", "rogue-ca", "client.ext")  # right name, wrong CA
    return _pki(out)


def _pki(out: Path) -> Pki:
    names = (*USERS, "rogue")
    return Pki(
        ca=out / "ca.pem",
        router_cert=out / "router.pem",
        router_key=out / "router.key",
        clients={name: (out / f"{name}.pem", out / f"{name}.key") for name in names},
    )


def _cryptography_pki(out: Path) -> Pki:  # pragma: no cover - only without openssl
    from cryptography import x509  # type: ignore[import-not-found, unused-ignore]
    from cryptography.hazmat.primitives import hashes, serialization  # type: ignore[import-not-found, unused-ignore]
    from cryptography.hazmat.primitives.asymmetric import ec  # type: ignore[import-not-found, unused-ignore]
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID  # type: ignore[import-not-found, unused-ignore]

    now = datetime.datetime.now(datetime.UTC)

    def save(name: str, key: Any, cert: Any) -> None:
        (out / f"{name}.key").write_bytes(
            key.private_bytes(
                serialization.Encoding.PEM,
                serialization.PrivateFormat.PKCS8,
                serialization.NoEncryption(),
            )
        )
        (out / f"{name}.pem").write_bytes(cert.public_bytes(serialization.Encoding.PEM))

    def build(cn: str, key: Any, issuer: Any, issuer_key: Any, is_ca: bool, server: bool) -> Any:
        subject = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, cn)])
        builder = (
            x509.CertificateBuilder()
            .subject_name(subject)
            .issuer_name(subject if issuer is None else issuer.subject)
            .public_key(key.public_key())
            .serial_number(x509.random_serial_number())
            .not_valid_before(now - datetime.timedelta(minutes=5))
            .not_valid_after(now + datetime.timedelta(days=2))
            .add_extension(x509.BasicConstraints(ca=is_ca, path_length=None), critical=True)
        )
        if not is_ca:
            usages = [ExtendedKeyUsageOID.CLIENT_AUTH]
            if server:
                usages.append(ExtendedKeyUsageOID.SERVER_AUTH)
                builder = builder.add_extension(
                    x509.SubjectAlternativeName(
                        [
                            x509.IPAddress(ipaddress.ip_address("127.0.0.1")),
                            x509.DNSName("localhost"),
                        ]
                    ),
                    critical=False,
                )
            builder = builder.add_extension(x509.ExtendedKeyUsage(usages), critical=False)
        return builder.sign(key if issuer_key is None else issuer_key, hashes.SHA256())

    cas = {}
    for name, cn in (("ca", "hullwatch test fleet CA"), ("rogue-ca", "some other CA")):
        key = ec.generate_private_key(ec.SECP256R1())
        cas[name] = (key, build(cn, key, None, None, True, False))
        save(name, *cas[name])
    for name, cn, ca_name, server in (
        ("router", "router", "ca", True),
        *((user, user, "ca", False) for user in USERS),
        ("rogue", "uav1", "rogue-ca", False),
    ):
        ca_key, ca_cert = cas[ca_name]
        key = ec.generate_private_key(ec.SECP256R1())
        save(name, key, build(cn, key, ca_cert, ca_key, False, server))
    return _pki(out)


@pytest.fixture(scope="module")
def pki(tmp_path_factory: pytest.TempPathFactory) -> Pki:
    out = tmp_path_factory.mktemp("pki")
    openssl = shutil.which("openssl")
    if openssl is not None:
        return _openssl_pki(openssl, out)
    try:
        import cryptography  # noqa: F401
    except ImportError:
        pytest.skip("needs the openssl CLI or the cryptography package to make certificates")
    return _cryptography_pki(out)  # pragma: no cover


# -------------------------------------------------------------------------- router process


@dataclass(slots=True)
class RouterProcess:
    proc: subprocess.Popen[str]
    endpoint: str
    lines: list[str] = field(default_factory=list)

    def start_reader(self) -> None:
        def read() -> None:
            assert self.proc.stdout is not None
            for line in self.proc.stdout:
                self.lines.append(line.rstrip("\n"))

        threading.Thread(target=read, daemon=True).start()

    def has(self, text: str) -> bool:
        return any(text in line for line in list(self.lines))

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=5)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=5)


def _env() -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(ROOT), env.get("PYTHONPATH")) if p)
    return env


@contextlib.contextmanager
def start_router(
    endpoint: str, *args: str, entry: tuple[str, ...] = ("-m", "gcs.router")
) -> Iterator[RouterProcess]:
    """Start the router on ``endpoint``, wait (bounded) for 'listening on', then stop it."""
    proc = subprocess.Popen(
        [sys.executable, *entry, "--zenoh-listen", endpoint, *args],
        cwd=ROOT,
        env=_env(),
        stdin=subprocess.DEVNULL,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    router = RouterProcess(proc, endpoint)
    router.start_reader()
    try:
        if not wait_until(lambda: router.has("listening on") or proc.poll() is not None, 15.0):
            pytest.fail(f"router did not start: {router.lines}")
        if proc.poll() is not None:
            assert proc.stderr is not None
            pytest.fail(f"router exited {proc.returncode}: {proc.stderr.read()}")
        yield router
    finally:
        router.stop()
        for stream in (proc.stdout, proc.stderr):
            if stream is not None:
                stream.close()


def client(endpoint: str, config_file: Path | None = None) -> PeerBus:
    config = None if config_file is None else str(config_file)
    return PeerBus(ZenohOptions(mode="client", connect=(endpoint,), config_file=config))


def assert_data_flows(sender: PeerBus, receiver: PeerBus, key: str) -> None:
    """``sender`` puts (repeatedly, until the route exists) and ``receiver`` gets it."""
    got: list[bytes] = []
    receiver.subscribe(key, lambda _key, payload: got.append(payload))

    def delivered() -> bool:
        sender.put(key, b"ping")
        return bool(got)

    assert wait_until(delivered), f"no data on {key} through the router"
    assert got[0] == b"ping"


# -------------------------------------------------------------------------- secure router


@pytest.fixture(scope="module")
def secure_router(pki: Pki, tmp_path_factory: pytest.TempPathFactory) -> Iterator[RouterProcess]:
    out = tmp_path_factory.mktemp("router")
    endpoint = f"tls/127.0.0.1:{free_port()}"
    dictionary = write_dictionary(out / "users.txt", USERS)
    config = secure_config(
        "router",
        ca=pki.ca,
        cert=pki.router_cert,
        key=pki.router_key,
        dictionary_file=dictionary,
        listen=[endpoint],
    )
    config_file = write_config(out / "router.json5", config)
    with start_router(endpoint, "--zenoh-config", str(config_file)) as router:
        yield router


def _client_config(pki: Pki, tmp_path: Path, endpoint: str, **overrides: Any) -> Path:
    """A valid client config for uav1, with ``overrides`` replacing one thing at a time."""
    cert, key = pki.clients["uav1"]
    arguments: dict[str, Any] = dict(
        ca=pki.ca, cert=cert, key=key, user="uav1", password=PASSWORD, connect=[endpoint]
    )
    arguments.update(overrides)
    name = "-".join(sorted(overrides)) or "valid"
    return write_config(tmp_path / f"{name}.json5", secure_config("client", **arguments))


def test_secure_clients_exchange_data_through_the_router(
    pki: Pki, secure_router: RouterProcess, tmp_path: Path
) -> None:
    router = secure_router
    endpoint = router.endpoint
    configs = []
    for user in USERS:
        cert, key = pki.clients[user]
        configs.append(
            write_config(
                tmp_path / f"{user}.json5",
                secure_config(
                    "client",
                    ca=pki.ca,
                    cert=cert,
                    key=key,
                    user=user,
                    password=PASSWORD,
                    connect=[endpoint],
                ),
            )
        )
    with client(endpoint, configs[0]) as a, client(endpoint, configs[1]) as b:
        assert_data_flows(a, b, "hullwatch/itest/uav/1/status")
        assert_data_flows(b, a, "hullwatch/itest/uav/2/status")
        # Both went through the router: it reports them as its clients.
        assert wait_until(lambda: router.has(f"client {a.zid} connected"))
        assert wait_until(lambda: router.has(f"client {b.zid} connected"))
    assert "security: tls, mtls, usrpwd" in router.lines[0]


@pytest.mark.parametrize(
    ("case", "overrides"),
    [
        ("certificate from another CA", "rogue"),
        ("no client certificate", {"cert": None, "key": None, "mtls": False}),
        ("wrong password", {"password": "wrong"}),
        ("unknown user", {"user": "intruder"}),
        ("no user/password", {"user": None, "password": None}),
    ],
)
def test_router_refuses_a_client_without_valid_credentials(
    pki: Pki, secure_router: RouterProcess, tmp_path: Path, case: str, overrides: Any
) -> None:
    endpoint = secure_router.endpoint
    if overrides == "rogue":
        cert, key = pki.clients["rogue"]
        overrides = {"cert": cert, "key": key}
    good = _client_config(pki, tmp_path, endpoint)
    bad = _client_config(pki, tmp_path, endpoint, **overrides)
    with client(endpoint, good) as listener:
        got: list[bytes] = []
        listener.subscribe("hullwatch/**", lambda _key, payload: got.append(payload))
        started = time.monotonic()
        with pytest.raises(BusError, match="cannot open zenoh session") as info:
            intruder = client(endpoint, bad)
            intruder.put("hullwatch/itest/uav/1/status", b"intrusion")  # pragma: no cover
            intruder.close()  # pragma: no cover
        assert time.monotonic() - started < WAIT_S, f"{case}: refusal took too long"
        assert "\n" not in str(info.value)
        time.sleep(0.2)
        assert got == [], f"{case}: data got through"
    assert secure_router.proc.poll() is None, "the router must survive a refused client"


def test_plain_tcp_client_is_refused_by_the_tls_router(secure_router: RouterProcess) -> None:
    port = secure_router.endpoint.rpartition(":")[2]
    started = time.monotonic()
    with pytest.raises(BusError):
        client(f"tcp/127.0.0.1:{port}").close()
    assert time.monotonic() - started < 15.0


# -------------------------------------------------------------------------- plain tcp router


def _registered_in_gcs_cli() -> bool:
    """True once the lead has wired ``router`` into ``hullwatch-gcs`` (gcs/cli.py)."""
    from gcs.cli import build_parser

    try:
        with contextlib.redirect_stderr(io.StringIO()):
            build_parser().parse_args(["router", "--check-config"])
    except SystemExit:
        return False
    return True


@pytest.mark.parametrize(
    "entry",
    [
        ("-m", "gcs.router"),
        pytest.param(
            ("-m", "gcs", "router"),
            marks=pytest.mark.skipif(
                not _registered_in_gcs_cli(), reason="router not yet registered in gcs/cli.py"
            ),
        ),
    ],
    ids=["python -m gcs.router", "hullwatch-gcs router"],
)
def test_two_clients_meet_through_a_plain_tcp_router(entry: tuple[str, ...]) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with start_router(endpoint, entry=entry) as router:
        assert f"listening on {endpoint} (security: none)" in router.lines[0]
        with client(endpoint) as a, client(endpoint) as b:
            assert_data_flows(a, b, "hullwatch/itest/uav/1/gamma")
            assert_data_flows(b, a, "hullwatch/itest/uav/2/gamma")
            assert wait_until(lambda: router.has(f"client {a.zid} connected"))
        assert wait_until(lambda: router.has(f"client {a.zid} left"))


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_router_stops_cleanly_on_signal(signum: signal.Signals) -> None:
    with start_router(f"tcp/127.0.0.1:{free_port()}") as router:
        router.proc.send_signal(signum)
        assert router.proc.wait(timeout=WAIT_S) == 0
        assert wait_until(lambda: router.has("stopped"))
        assert router.proc.stderr is not None
        assert "Traceback" not in router.proc.stderr.read()


def _run(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "gcs.router", *args],
        cwd=ROOT, env=_env(), capture_output=True, text=True, timeout=20,
    )  # fmt: skip


def test_port_in_use_is_one_line_and_exit_1() -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as holder:
        holder.bind(("127.0.0.1", 0))
        holder.listen()
        endpoint = f"tcp/127.0.0.1:{holder.getsockname()[1]}"
        result = _run("--zenoh-listen", endpoint)
    assert result.returncode == 1
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and endpoint in lines[0] and "already in use" in lines[0], lines


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (("--zenoh-listen", "tcp/127.0.0.1"), "--zenoh-listen"),
        (("--zenoh-listen", "http/127.0.0.1:1"), "protocol"),
        (("--zenoh-config", "/nonexistent/router.json5"), "no such file"),
    ],
)
def test_bad_input_is_one_line_and_exit_2(args: tuple[str, ...], needle: str) -> None:
    result = _run(*args)
    assert result.returncode == 2
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and needle in lines[0], lines
    assert result.stdout == ""


# -------------------------------------------------------------------------- --check-config


def test_check_config_resolves_without_opening(
    pki: Pki, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as holder:
        holder.bind(("127.0.0.1", 0))
        holder.listen()  # the port is taken: opening would fail with exit 1
        endpoint = f"tls/127.0.0.1:{holder.getsockname()[1]}"
        config = secure_config(
            "router", ca=pki.ca, cert=pki.router_cert, key=pki.router_key,
            dictionary_file=write_dictionary(tmp_path / "users.txt", USERS), listen=[endpoint],
        )  # fmt: skip
        config_file = write_config(tmp_path / "router.json5", config)
        assert main(["--zenoh-config", str(config_file), "--check-config"]) == 0
    out = capsys.readouterr().out
    assert f"would listen on {endpoint}" in out
    assert "tls, mtls, usrpwd" in out


def test_check_config_names_a_missing_certificate(
    pki: Pki, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    config = secure_config(
        "router", ca=pki.ca, cert=tmp_path / "gone.pem", key=pki.router_key,
        listen=["tls/127.0.0.1:7447"],
    )  # fmt: skip
    config_file = write_config(tmp_path / "router.json5", config)
    assert main(["--zenoh-config", str(config_file), "--check-config"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "listen_certificate" in err[0] and "gone.pem" in err[0], err


# -------------------------------------------------------------------------- router to router


def test_routers_on_two_hosts_link_over_mutual_tls(pki: Pki, tmp_path: Path) -> None:
    """One router per host: B dials A over TLS with its certificate and password, and a client
    of each meets the other through both; a router whose certificate another CA signed is
    refused by A while B, started the same way, is admitted (the control)."""
    users = {**USERS, "router-b": PASSWORD, "router-c": PASSWORD}
    dictionary = write_dictionary(tmp_path / "users.txt", users)
    a_endpoint = f"tls/127.0.0.1:{free_port()}"
    b_endpoint = f"tls/127.0.0.1:{free_port()}"
    c_endpoint = f"tls/127.0.0.1:{free_port()}"

    def router_config(name: str, cert: Path, key: Path, listen: str, user: str | None) -> Path:
        config = secure_config(
            "router",
            ca=pki.ca,
            cert=cert,
            key=key,
            dictionary_file=dictionary,
            user=user,
            password=None if user is None else PASSWORD,
            listen=[listen],
        )
        return write_config(tmp_path / f"{name}.json5", config)

    a_config = router_config("a", pki.router_cert, pki.router_key, a_endpoint, None)
    b_config = router_config("b", pki.router_cert, pki.router_key, b_endpoint, "router-b")
    rogue_cert, rogue_key = pki.clients["rogue"]
    c_config = router_config("c", rogue_cert, rogue_key, c_endpoint, "router-c")
    uav1 = _client_config(pki, tmp_path, a_endpoint)
    cert2, key2 = pki.clients["uav2"]
    uav2 = write_config(
        tmp_path / "uav2.json5",
        secure_config("client", ca=pki.ca, cert=cert2, key=key2, user="uav2",
                      password=PASSWORD, connect=[b_endpoint]),
    )  # fmt: skip
    with (
        start_router(a_endpoint, "--zenoh-config", str(a_config)) as a,
        start_router(b_endpoint, "--connect", a_endpoint, "--zenoh-config", str(b_config)) as b,
    ):
        b_zid = b.lines[0].split()[4]
        assert wait_until(lambda: a.has(f"router {b_zid} connected"), 15.0), a.lines
        with client(a_endpoint, uav1) as on_a, client(b_endpoint, uav2) as on_b:
            assert_data_flows(on_a, on_b, "hullwatch/itest/uav/1/dekf")
            assert_data_flows(on_b, on_a, "hullwatch/itest/uav/2/dekf")
        with start_router(
            c_endpoint, "--connect", a_endpoint, "--zenoh-config", str(c_config)
        ) as c:
            c_zid = c.lines[0].split()[4]
            # B was admitted within 15 s of its start; C gets as long, and is not.
            wait_until(lambda: a.has(f"router {c_zid} connected"), 15.0)
            assert not a.has(f"router {c_zid} connected"), a.lines
            assert c.proc.poll() is None  # a refused router keeps retrying, no crash
    assert "security: tls, mtls, usrpwd" in a.lines[0]
