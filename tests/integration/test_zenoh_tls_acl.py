"""TLS (with mutual TLS and user/password) and the shipped access-control rules together.

The router is ``hullwatch-gcs router`` with examples/zenoh/router-acl.json5 as shipped, but for
its ``transport`` block: the example's user/password dictionary plus the fleet's TLS certificates
(``secure_config``), listening on a ``tls/`` endpoint. An authenticated uav1 (its certificate,
its password) publishes its own pose and the ground station receives it (the control). Nothing
else arrives: uav2 publishing as uav1 (the rules), and the sessions the router refuses — a wrong
password, no password, a certificate from another CA, plain TCP on the TLS port — inject 0
messages (every refused client session fails to open; a peer without credentials opens, as a
peer need reach no one, but what it puts never arrives).
"""

from __future__ import annotations

import json
import shutil
import threading
from collections import Counter
from pathlib import Path
from typing import Any

import pytest
from test_router_security import Pki, _openssl_pki
from test_zenoh_access_control import EXAMPLE, USERS, _free_port, _router, _wait

from estimator.peer_bus import BusError, PeerBus, ZenohOptions
from estimator.wire import key_pose
from gcs.router import secure_config, write_config

pytestmark = [pytest.mark.integration, pytest.mark.timeout(90)]

FLEET = "tlsacl"
# The example's transport line, which the test replaces with TLS + the same dictionary.
_TRANSPORT_LINE = 'transport: { auth: { usrpwd: { dictionary_file: "fleet-users.txt" } } },'


@pytest.fixture(scope="module")
def tls_pki(tmp_path_factory: pytest.TempPathFactory) -> Pki:
    """The router-security tests' throw-away PKI (fleet CA, uav1/uav2, a rogue CA's client)."""
    openssl = shutil.which("openssl")
    if openssl is None:
        pytest.skip("needs the openssl CLI to make certificates")
    return _openssl_pki(openssl, tmp_path_factory.mktemp("pki"))


def _router_text(pki: Pki, endpoint: str) -> str:
    text = EXAMPLE.read_text()
    assert text.count(_TRANSPORT_LINE) == 1, "the example's transport block changed"
    transport = secure_config(
        "router",
        ca=pki.ca,
        cert=pki.router_cert,
        key=pki.router_key,
        dictionary_file="fleet-users.txt",
        listen=[endpoint],
    )["transport"]
    return text.replace(_TRANSPORT_LINE, f"transport: {json.dumps(transport)},")


def _session(
    pki: Pki,
    directory: Path,
    endpoint: str,
    name: str,
    *,
    mode: str = "client",
    **overrides: Any,
) -> PeerBus:
    """A TLS client session of ``user`` (its password) with a fleet certificate; ``overrides``
    replace one credential at a time."""
    cert, key = pki.clients["uav2" if name == "uav2" else "uav1"]
    arguments: dict[str, Any] = dict(
        ca=pki.ca, cert=cert, key=key, user=name, password=USERS.get(name), connect=[endpoint]
    )
    arguments.update(overrides)
    path = write_config(directory / f"{name}-{mode}.json5", secure_config("client", **arguments))
    options = ZenohOptions(mode=mode, connect=(endpoint,), config_file=str(path))  # type: ignore[arg-type]
    return PeerBus(options)


@pytest.mark.parametrize("rules", ["acl", "acl-off"])
def test_tls_and_the_shipped_rules_let_only_uav1_publish_its_own_pose(
    tls_pki: Pki, tmp_path: Path, rules: str
) -> None:
    """``acl-off`` is the control: the same file with ``access_control.enabled`` false lets
    uav2's forgery through (the authentication still keeps the anonymous peer out)."""
    pki = tls_pki
    port = _free_port()
    endpoint = f"tls/127.0.0.1:{port}"
    rogue_cert, rogue_key = pki.clients["rogue"]
    refused = {
        "wrong password": {"name": "uav1", "password": "wrong"},
        "no password": {"name": "uav1", "user": None, "password": None},
        "another CA": {"name": "uav1", "cert": rogue_cert, "key": rogue_key},
    }
    text = _router_text(pki, endpoint)
    if rules == "acl-off":
        assert text.count("enabled: true") == 1
        text = text.replace("enabled: true", "enabled: false")
    with _router(tmp_path, text, endpoint=endpoint, security="tls, mtls, usrpwd"):
        lock = threading.Lock()
        seen: Counter[bytes] = Counter()

        def on_any(key: str, payload: bytes) -> None:
            with lock:
                seen[bytes(payload)] += 1

        for case, overrides in refused.items():
            name = overrides.pop("name")
            with pytest.raises(BusError, match="cannot open zenoh session"):
                _session(pki, tmp_path, endpoint, name, **overrides).close()
                pytest.fail(f"{case}: the session opened")  # pragma: no cover
        with pytest.raises(BusError):
            PeerBus(ZenohOptions(mode="client", connect=(f"tcp/127.0.0.1:{port}",))).close()
        sessions = {
            "gcs": _session(pki, tmp_path, endpoint, "gcs"),
            "uav1": _session(pki, tmp_path, endpoint, "uav1"),
            "uav2": _session(pki, tmp_path, endpoint, "uav2"),
            "anonymous": _session(
                pki, tmp_path, endpoint, "anonymous", mode="peer", user=None, password=None
            ),
        }
        try:
            sessions["gcs"].subscribe(f"hullwatch/{FLEET}/**", on_any)
            own = (sessions["uav1"], key_pose(FLEET, 1), b"uav1 pose")
            forged = [
                (sessions["uav2"], key_pose(FLEET, 1), b"uav2 as uav1"),
                (sessions["anonymous"], key_pose(FLEET, 1), b"anonymous as uav1"),
            ]

            def arrived(times: int) -> bool:
                for bus, key, payload in [own, *forged]:  # interleaved, every round
                    bus.put(key, payload)
                with lock:
                    return seen[own[2]] >= times

            _wait(lambda: arrived(3), 20, "uav1's own pose through the TLS router")
            for bus, key, payload in forged * 20:  # after the routes exist
                bus.put(key, payload)
            with lock:
                before = seen[own[2]]
            _wait(lambda: arrived(before + 1), 20, "uav1's pose sent after the forgeries")
            with lock:
                assert seen[b"anonymous as uav1"] == 0, dict(seen)
                if rules == "acl":
                    assert seen[b"uav2 as uav1"] == 0, dict(seen)
                else:
                    assert seen[b"uav2 as uav1"] > 0, dict(seen)
        finally:
            for bus in sessions.values():
                bus.close()
