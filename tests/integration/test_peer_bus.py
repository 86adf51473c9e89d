"""estimator.peer_bus: options (pure) and real zenoh peer sessions on loopback.

Sessions use peer mode, multicast off and random free high ports; every wait is bounded by a
wall-clock deadline, so a broken bus fails fast instead of hanging CI.
"""

from __future__ import annotations

import json
import socket
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest
from sim_testkit import free_ports

from estimator import wire
from estimator.peer_bus import (
    BusError,
    PeerBus,
    ZenohOptions,
    default_endpoints,
    to_zenoh_config,
    validate_endpoint,
)

FLEET = "itest"
WAIT_S = 5.0


def free_port() -> int:
    return free_ports(1, socket.SOCK_STREAM)[0]


def wait_until(predicate: Callable[[], bool], timeout_s: float = WAIT_S) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.01)
    return predicate()


# ---------------------------------------------------------------------------------- options


@pytest.mark.parametrize(
    "endpoint",
    [
        "tcp/127.0.0.1:7448",
        "tcp/[::1]:7448",
        "tcp/localhost:0",
        "udp/10.0.0.2:9000",
        "tls/router.example.org:7447",
        "quic/192.168.1.1:7447?iface=eth0",
        "ws/127.0.0.1:8000",
        "unixsock-stream//tmp/zenoh.sock",
    ],
)
def test_valid_endpoints(endpoint: str) -> None:
    assert validate_endpoint(endpoint) == endpoint


@pytest.mark.parametrize(
    "endpoint",
    [
        "127.0.0.1:7448",
        "tcp/127.0.0.1",
        "tcp/127.0.0.1:99999",
        "http/x:1",
        "tcp/:7448",
        "tcp/a b:1",
    ],
)
def test_malformed_endpoint_one_line_error(endpoint: str) -> None:
    with pytest.raises(ValueError) as info:
        ZenohOptions(connect=(endpoint,))
    message = str(info.value)
    assert endpoint in message and "\n" not in message


def test_option_validation() -> None:
    with pytest.raises(ValueError, match="mode"):
        ZenohOptions(mode="server")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="listen"):
        ZenohOptions(listen="tcp/127.0.0.1:1")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="lease_ms"):
        ZenohOptions(lease_ms=0)
    with pytest.raises(ValueError, match="connect_retry_ms"):
        ZenohOptions(connect_retry_ms=0)


def test_default_endpoints() -> None:
    sim = default_endpoints("sim", None)
    assert sim.listen == ("tcp/127.0.0.1:7448",) and sim.connect == ()
    companion = default_endpoints("companion", 3)
    assert companion.listen == ("tcp/127.0.0.1:7451",)
    assert companion.connect == ("tcp/127.0.0.1:7448",)
    gcs = default_endpoints("gcs", None)
    assert gcs.connect == ("tcp/127.0.0.1:7448",) and gcs.listen == ("tcp/127.0.0.1:0",)
    for options in (sim, companion, gcs):
        assert options.mode == "peer" and not options.multicast_scouting
    with pytest.raises(ValueError, match="sysid"):
        default_endpoints("companion", None)
    with pytest.raises(ValueError, match="role"):
        default_endpoints("drone", 1)  # type: ignore[arg-type]


def test_config_file_then_options(tmp_path: Path) -> None:
    config_file = tmp_path / "zenoh.json5"
    config_file.write_text(
        '{ mode: "client", connect: { endpoints: ["tcp/10.1.2.3:7447"] },'
        " transport: { link: { tx: { lease: 5000 } } } }"
    )
    options = ZenohOptions(
        config_file=str(config_file), listen=("tcp/127.0.0.1:7460",), lease_ms=None
    )
    config = to_zenoh_config(options)

    def get(key: str) -> object:
        return json.loads(config.get_json(key))

    assert get("mode") == "peer"  # options win
    assert get("connect/endpoints") == ["tcp/10.1.2.3:7447"]  # file kept (no option given)
    assert get("listen/endpoints") == ["tcp/127.0.0.1:7460"]
    assert get("transport/link/tx/lease") == 5000  # lease_ms=None keeps the file's
    assert get("scouting/multicast/enabled") is False
    assert get("connect/retry")["period_max_ms"] == 500  # type: ignore[index]
    with pytest.raises(BusError, match="config file"):
        to_zenoh_config(ZenohOptions(config_file=str(tmp_path / "missing.json5")))


# ---------------------------------------------------------------------------------- sessions


@pytest.fixture
def pair() -> Iterator[tuple[PeerBus, PeerBus]]:
    port_a = free_port()
    bus_a = PeerBus(ZenohOptions(listen=(f"tcp/127.0.0.1:{port_a}",)))
    bus_b = PeerBus(
        ZenohOptions(listen=(f"tcp/127.0.0.1:{free_port()}",), connect=(f"tcp/127.0.0.1:{port_a}",))
    )
    try:
        assert wait_until(lambda: bus_a.peer_count() == 1 and bus_b.peer_count() == 1)
        yield bus_a, bus_b
    finally:
        bus_b.close()
        bus_a.close()


def publish_until(put: Callable[[], None], done: threading.Event) -> bool:
    """Publish until delivered: a subscription takes a moment to reach the other peer."""
    deadline = time.monotonic() + WAIT_S
    while time.monotonic() < deadline:
        put()
        if done.wait(0.05):
            return True
    return False


@pytest.mark.integration
@pytest.mark.timeout(20)
def test_pub_sub_delivers_encoded_messages(pair: tuple[PeerBus, PeerBus]) -> None:
    bus_a, bus_b = pair
    received: list[tuple[str, bytes]] = []
    done = threading.Event()

    def on_sample(key: str, payload: bytes) -> None:
        received.append((key, payload))
        done.set()

    bus_a.subscribe(wire.key_all(FLEET, "dekf"), on_sample)
    omega = np.diag([1.0, 2.0, 3.0, 4.0, 5.0, 6.0])[None] + 0.1
    message = wire.DekfMessage(
        sender=2,
        k=42,
        t_s=4.2,
        degree=1,
        target_ids=np.array([1]),
        information_vector=np.array([[0.1, 0.2, 0.3, 0.4, 0.5, 1.0 / 3.0]]),
        information_matrix=omega,
    )
    payload = wire.encode(message, FLEET)
    publisher = bus_b.publisher(wire.key_dekf(FLEET, 2))
    assert publish_until(lambda: publisher.put(payload), done)
    key, got = received[0]
    assert key == "hullwatch/itest/uav/2/dekf" and got == payload
    decoded = wire.decode_sample(key, got, fleet=FLEET, expected_type=wire.DekfMessage)
    assert decoded.information_matrix.tobytes() == omega.tobytes()

    # Session-level put (no declared publisher) and a non-matching key that must not arrive.
    received.clear()
    done.clear()
    bus_b.put(wire.key_gamma(FLEET, 2), b"not for a dekf subscriber")
    gamma = wire.GammaMessage(
        sender=3, k=1, t_s=0.1, gamma_rad=1.0, gamma_rate_rad_s=0.1, slot_rad=0.0
    )
    gamma_payload = wire.encode(gamma, FLEET)
    gamma_seen = threading.Event()
    bus_a.subscribe(wire.key_gamma(FLEET, 3), lambda key, data: gamma_seen.set())
    assert publish_until(lambda: bus_b.put(wire.key_gamma(FLEET, 3), gamma_payload), gamma_seen)
    assert received == []


@pytest.mark.integration
@pytest.mark.timeout(20)
def test_callback_errors_are_counted_not_propagated(pair: tuple[PeerBus, PeerBus]) -> None:
    bus_a, bus_b = pair
    calls = threading.Event()
    good = threading.Event()

    def broken(key: str, payload: bytes) -> None:
        calls.set()
        raise RuntimeError("user bug")

    bus_a.subscribe("hullwatch/itest/broken", broken)
    assert publish_until(lambda: bus_b.put("hullwatch/itest/broken", b"x"), calls)
    assert wait_until(lambda: bus_a.callback_errors >= 1)
    # The session still delivers afterwards.
    bus_a.subscribe("hullwatch/itest/good", lambda key, payload: good.set())
    assert publish_until(lambda: bus_b.put("hullwatch/itest/good", b"y"), good)


@pytest.mark.integration
@pytest.mark.timeout(20)
def test_liveliness_appears_and_disappears_on_close() -> None:
    port = free_port()
    events: list[tuple[str, bool]] = []
    lock = threading.Lock()

    def on_change(key: str, alive: bool) -> None:
        with lock:
            events.append((key, alive))

    def seen(event: tuple[str, bool]) -> bool:
        with lock:
            return event in events

    with PeerBus(ZenohOptions(listen=(f"tcp/127.0.0.1:{port}",))) as watcher:
        early = PeerBus(ZenohOptions(connect=(f"tcp/127.0.0.1:{port}",), listen=()))
        early.declare_token(wire.key_alive(FLEET, 1))
        assert wait_until(lambda: watcher.peer_count() == 1)
        # history=True: a token declared before the watch is reported too.
        watcher.watch_liveliness(wire.key_alive_all(FLEET), on_change)
        assert wait_until(lambda: seen((wire.key_alive(FLEET, 1), True)))

        late = PeerBus(ZenohOptions(connect=(f"tcp/127.0.0.1:{port}",)))
        token = late.declare_token(wire.key_alive(FLEET, 2))
        assert wait_until(lambda: seen((wire.key_alive(FLEET, 2), True)))
        token.undeclare()
        assert wait_until(lambda: seen((wire.key_alive(FLEET, 2), False)))
        late.declare_token(wire.key_alive(FLEET, 3))
        assert wait_until(lambda: seen((wire.key_alive(FLEET, 3), True)))
        late.close()
        assert wait_until(lambda: seen((wire.key_alive(FLEET, 3), False)))

        early.close()
        assert wait_until(lambda: seen((wire.key_alive(FLEET, 1), False)))
        early.close()  # idempotent


@pytest.mark.integration
@pytest.mark.timeout(20)
def test_queryable_round_trip(pair: tuple[PeerBus, PeerBus]) -> None:
    companion, gcs = pair
    commands: list[str] = []

    def handle(payload: bytes) -> bytes:
        try:
            command = wire.decode_command(payload)
        except wire.WireError as error:
            return wire.encode_reply(False, f"bad command ({error.reason})")
        commands.append(command)
        return wire.encode_reply(True, f"{command} accepted")

    companion.declare_queryable(wire.key_cmd(FLEET, 1), handle)
    companion.declare_queryable(wire.key_cmd(FLEET, 9), lambda payload: 1 / 0)  # type: ignore[arg-type, return-value]
    replies: list[bytes] = []

    def answered() -> bool:  # the queryable takes a moment to reach the other peer
        replies.extend(gcs.query(wire.key_cmd(FLEET, 1), wire.encode_command("track start"), 0.5))
        return bool(replies)

    assert wait_until(answered)
    assert [wire.decode_reply(reply) for reply in replies] == [
        wire.CommandReply(accepted=True, reason="track start accepted")
    ]
    assert commands == ["track start"]
    denied = gcs.query(wire.key_cmd(FLEET, 1), b"garbage", 2.0)
    assert wire.decode_reply(denied[0]) == wire.CommandReply(
        accepted=False, reason="bad command (magic)"
    )
    # A failing handler: no successful reply, the failure is counted on the answering side.
    assert gcs.query(wire.key_cmd(FLEET, 9), b"", 1.0) == []
    assert wait_until(lambda: companion.callback_errors == 1)
    # Nobody answers: an empty list after about the timeout.
    started = time.monotonic()
    assert gcs.query(wire.key_cmd(FLEET, 7), b"", 0.3) == []
    assert time.monotonic() - started < 2.0


@pytest.mark.integration
@pytest.mark.timeout(20)
def test_endpoint_in_use_is_one_line_bus_error() -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as holder:
        holder.bind(("127.0.0.1", 0))
        holder.listen()
        endpoint = f"tcp/127.0.0.1:{holder.getsockname()[1]}"
        with pytest.raises(BusError) as info:
            PeerBus(ZenohOptions(listen=(endpoint,)))
    message = str(info.value)
    assert endpoint in message and "in use" in message
    assert "\n" not in message and ".rs:" not in message


@pytest.mark.integration
@pytest.mark.timeout(20)
def test_closed_bus_refuses_use() -> None:
    bus = PeerBus(ZenohOptions(listen=(f"tcp/127.0.0.1:{free_port()}",)))
    publisher = bus.publisher("hullwatch/itest/x")
    publisher.put(b"no subscriber is fine")
    bus.close()
    assert bus.closed
    with pytest.raises(BusError, match="closed"):
        bus.put("hullwatch/itest/x", b"")
    with pytest.raises(BusError, match="closed"):
        bus.subscribe("hullwatch/itest/x", lambda key, payload: None)


@pytest.mark.integration
@pytest.mark.timeout(20)
def test_peer_started_before_its_hub_connects_when_it_appears() -> None:
    hub_port = free_port()
    early = PeerBus(
        ZenohOptions(
            listen=(f"tcp/127.0.0.1:{free_port()}",), connect=(f"tcp/127.0.0.1:{hub_port}",)
        )
    )
    try:
        assert early.peer_count() == 0
        with PeerBus(ZenohOptions(listen=(f"tcp/127.0.0.1:{hub_port}",))) as hub:
            # connect_retry_ms = 500: the early peer retries on a fixed short period.
            assert wait_until(lambda: early.peer_count() == 1 and hub.peer_count() == 1, 3.0)
        publisher = early.publisher("hullwatch/itest/after")
        publisher.undeclare()
        with pytest.raises(BusError, match="hullwatch/itest/after"):
            publisher.put(b"x")
    finally:
        early.close()


def test_waker_wakes_a_select_once_drained() -> None:
    import select

    from estimator.peer_bus import Waker

    waker = Waker()
    try:
        assert select.select([waker.fileno()], [], [], 0.0)[0] == []
        for _ in range(10_000):  # far more than the buffer holds: wakes coalesce, never raise
            waker.wake()
        assert select.select([waker.fileno()], [], [], 1.0)[0] == [waker.fileno()]
        waker.drain()
        assert select.select([waker.fileno()], [], [], 0.0)[0] == []
    finally:
        waker.close()
    waker.close()  # idempotent
