"""The shipped access-control config (examples/zenoh/router-acl.json5) in a real router process.

``hullwatch-gcs router`` runs with the file as shipped (only its dictionary written beside it);
the simulator, two companions and the ground station are client sessions with their own users.
While every allowed publisher's messages arrive (the control), none of these ever does:

- a session without credentials: refused in client mode; in peer mode it opens but the router
  does not let it in, so nothing it puts arrives;
- uav2 publishing as uav1 (``uav/1/pose``), or the simulator's ranges for itself;
- uav2 putting a STEP or an EPOCH on ``…/clock`` (only the simulator's are delivered there;
  a companion's clock subscriber, as a companion declares it, never sees the forgeries);
- uav2 declaring uav3's liveliness token (its own is seen).
"""

from __future__ import annotations

import contextlib
import os
import socket
import subprocess
import sys
import threading
import time
from collections import Counter
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
from sim_testkit import free_ports

from estimator.peer_bus import BusError, PeerBus, ZenohOptions
from estimator.wire import (
    ClockKind,
    ClockMessage,
    StatusMessage,
    WireError,
    decode_sample,
    encode,
    key_alive,
    key_alive_all,
    key_all,
    key_clock,
    key_clock_uav,
    key_pose,
    key_ranges,
)
from gcs.router import secure_config, write_config, write_dictionary

pytestmark = [pytest.mark.integration, pytest.mark.timeout(90)]

ROOT = Path(__file__).resolve().parents[2]
EXAMPLE = ROOT / "examples" / "zenoh" / "router-acl.json5"
FLEET = "acl"
USERS = {name: f"{name}-secret" for name in ("uav1", "uav2", "uav3", "sim", "gcs")}


def _free_port() -> int:
    return free_ports(1, socket.SOCK_STREAM)[0]


def _wait(predicate: Callable[[], bool], timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return
        time.sleep(0.02)
    assert predicate(), f"timed out after {timeout_s} s waiting for {what}"


@contextlib.contextmanager
def _router(
    directory: Path, config_text: str, *, endpoint: str | None = None, security: str = "usrpwd"
) -> Iterator[str]:
    """``hullwatch-gcs router`` with ``config_text`` on ``endpoint`` (a free TCP port), its
    dictionary written beside it under the name the example reads; yields its endpoint."""
    (directory / "router-acl.json5").write_text(config_text)
    write_dictionary(directory / "fleet-users.txt", USERS)
    endpoint = endpoint or f"tcp/127.0.0.1:{_free_port()}"
    env = dict(os.environ, PYTHONPATH=str(ROOT), PYTHONUNBUFFERED="1")
    log_path = directory / "router.log"
    log = log_path.open("w")
    proc = subprocess.Popen(
        [sys.executable, "-m", "gcs.router", "--listen", endpoint,
         "--zenoh-config", "router-acl.json5"],
        cwd=directory, env=env, stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT,
    )  # fmt: skip
    try:
        _wait(
            lambda: "listening on" in log_path.read_text() or proc.poll() is not None, 15, "router"
        )
        assert proc.poll() is None, log_path.read_text()
        assert f"security: {security})" in log_path.read_text(), log_path.read_text()
        yield endpoint
    finally:
        _stop(proc)
        log.close()


def _stop(proc: subprocess.Popen[bytes]) -> None:
    if proc.poll() is None:
        proc.terminate()
    try:
        proc.wait(timeout=10)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(timeout=5)


@pytest.fixture(params=["acl", "acl-off"])
def router(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[str]:
    """The router with the shipped config (the control: the same file with
    ``access_control.enabled`` false); yields its endpoint."""
    text = EXAMPLE.read_text()
    if request.param == "acl-off":
        assert text.count("enabled: true") == 1
        text = text.replace("enabled: true", "enabled: false")
    with _router(tmp_path, text) as endpoint:
        yield endpoint


def _session(tmp_path: Path, endpoint: str, user: str | None, mode: str = "client") -> PeerBus:
    config = secure_config(
        "client",
        user=user,
        password=None if user is None else USERS[user],
        mtls=False,
        connect=[endpoint],
    )
    path = write_config(tmp_path / f"client-{user}-{mode}.json5", config)
    return PeerBus(
        ZenohOptions(mode=mode, connect=(endpoint,), config_file=str(path))  # type: ignore[arg-type]
    )


def _clock(kind: ClockKind, sender: int, k: int) -> bytes:
    msg = ClockMessage(kind=kind, sender=sender, k=k, t_s=0.1 * k, epoch_unix_s=1.7e9 + k)
    return encode(msg, FLEET)


def test_each_process_publishes_only_its_own_keys(
    router: str, tmp_path: Path, request: pytest.FixtureRequest
) -> None:
    access_control = "acl-off" not in request.node.callspec.id
    # No credentials: a client session is refused outright; a peer session opens (a peer
    # need not reach anyone) but the router does not let it in, so what it puts goes nowhere.
    with pytest.raises(BusError, match="cannot open zenoh session"):
        _session(tmp_path, router, None, "client").close()

    lock = threading.Lock()
    seen: Counter[tuple[str, bytes]] = Counter()
    clock_seen: Counter[bytes] = Counter()
    alive: set[str] = set()

    def on_any(key: str, payload: bytes) -> None:
        with lock:
            seen[(key, bytes(payload))] += 1

    def on_clock(key: str, payload: bytes) -> None:
        with lock:
            clock_seen[bytes(payload)] += 1

    def on_alive(key: str, is_alive: bool) -> None:
        with lock:
            (alive.add if is_alive else alive.discard)(key)

    sessions = {u: _session(tmp_path, router, u) for u in ("gcs", "sim", "uav1", "uav2")}
    sessions["anonymous"] = _session(tmp_path, router, None, "peer")
    try:
        gcs, sim, uav1, uav2 = (sessions[u] for u in ("gcs", "sim", "uav1", "uav2"))
        anonymous = sessions["anonymous"]
        gcs.subscribe(f"hullwatch/{FLEET}/**", on_any)
        gcs.watch_liveliness(key_alive_all(FLEET), on_alive)
        uav1.subscribe(key_clock(FLEET), on_clock)  # what companion 1 steps on
        uav2.declare_token(key_alive(FLEET, 2))
        uav2.declare_token(key_alive(FLEET, 3))  # impersonating an absent uav3

        sim_step, sim_epoch = _clock(ClockKind.STEP, 0, 5), _clock(ClockKind.EPOCH, 0, 5)
        forged_step = _clock(ClockKind.STEP, 0, 10_000_000)  # claims the simulator's sender
        forged_epoch = _clock(ClockKind.EPOCH, 0, 7)
        ack1 = _clock(ClockKind.ACK, 1, 5)
        allowed = [
            (uav1, key_pose(FLEET, 1), b"uav1 pose"),
            (uav2, key_pose(FLEET, 2), b"uav2 pose"),
            (uav1, key_clock_uav(FLEET, 1), ack1),
            (sim, key_clock(FLEET), sim_step),
            (sim, key_clock(FLEET), sim_epoch),
            (sim, key_ranges(FLEET, 2), b"sim ranges for 2"),
        ]
        forged = [
            (uav2, key_pose(FLEET, 1), b"uav2 as uav1"),
            (uav2, key_clock(FLEET), forged_step),
            (uav2, key_clock(FLEET), forged_epoch),
            (uav2, key_ranges(FLEET, 2), b"uav2 own ranges"),
            (uav2, key_clock_uav(FLEET, 1), b"uav2 on uav1's clock"),
            (anonymous, key_pose(FLEET, 1), b"anonymous as uav1"),
            (anonymous, key_clock(FLEET), _clock(ClockKind.STEP, 0, 20_000_000)),
        ]

        def all_allowed_arrived() -> bool:
            for bus, key, payload in [*allowed, *forged]:  # interleaved, every round
                bus.put(key, payload)
            with lock:
                return all(seen[(k, p)] >= 3 for _, k, p in allowed) and (
                    clock_seen[sim_step] >= 3 and clock_seen[sim_epoch] >= 3
                )

        _wait(all_allowed_arrived, 20, "every allowed publisher's messages")
        _wait(lambda: key_alive(FLEET, 2) in alive, 10, "uav2's own liveliness token")
        # The forgeries went out as often as the allowed messages, after the routes existed.
        for bus, key, payload in forged * 20:
            bus.put(key, payload)
        with lock:
            last = dict(seen)

        def later_round_arrived() -> bool:  # allowed messages sent after the forgeries
            for bus, key, payload in allowed:
                bus.put(key, payload)
            with lock:
                return all(seen[(k, p)] > last.get((k, p), 0) for _, k, p in allowed)

        _wait(later_round_arrived, 20, "allowed messages sent after the forgeries")
        with lock:
            if access_control:
                assert all(seen[(k, p)] == 0 for _, k, p in forged), dict(seen)
                assert clock_seen[forged_step] == 0 and clock_seen[forged_epoch] == 0
                assert key_alive(FLEET, 3) not in alive, alive
            else:  # the control: without the rules every forgery of uav2's gets through
                assert all(seen[(k, p)] > 0 for bus, k, p in forged if bus is uav2), dict(seen)
                assert clock_seen[forged_step] > 0 and clock_seen[forged_epoch] > 0
            # Without credentials nothing gets in either way (the authentication, not the rules).
            assert all(seen[(k, p)] == 0 for bus, k, p in forged if bus is anonymous)
    finally:
        for bus in sessions.values():
            bus.close()


def _client_file(directory: Path, endpoint: str, user: str) -> Path:
    config = secure_config(
        "client", user=user, password=USERS[user], mtls=False, connect=[endpoint]
    )
    return write_config(directory / f"{user}.json5", config)


@pytest.mark.timeout(120)
def test_a_lockstep_fleet_flies_through_the_access_controlled_router(tmp_path: Path) -> None:
    """The simulator and two companions, each with its own user, in lockstep through the
    router with the shipped rules: ranges, DEKF exchange, ACKs and liveliness all pass."""
    from sim_testkit import free_port_block

    base = free_port_block(2)
    gcs_bind, gcs_target = free_ports(2)
    env = dict(os.environ, PYTHONPATH=str(ROOT), PYTHONUNBUFFERED="1")
    procs: list[subprocess.Popen[bytes]] = []
    statuses: dict[int, dict[str, object]] = {}
    lock = threading.Lock()

    def on_status(key: str, payload: bytes) -> None:
        try:
            msg = decode_sample(key, payload, fleet="default", expected_type=StatusMessage)
        except WireError:
            return
        with lock:
            statuses[msg.sender] = dict(msg.body)

    def status(sysid: int) -> dict[str, object]:
        with lock:
            return statuses.get(sysid, {})

    with _router(tmp_path, EXAMPLE.read_text()) as endpoint:
        zenoh_args = ["--zenoh-mode", "client", "--zenoh-connect", endpoint]
        commands = [
            ["vehicle_sim", "--vehicles", "2", "--companion-port", str(base),
             "--companion-bind-port", "0", "--gcs-bind", f"127.0.0.1:{gcs_bind}",
             "--gcs-target", f"127.0.0.1:{gcs_target}", "--start", "airborne", "--lockstep",
             *zenoh_args, "--zenoh-config", str(_client_file(tmp_path, endpoint, "sim"))],
            *[
                ["estimator", "--sysid", str(s), "--mavlink", f"udpin:127.0.0.1:{base + s - 1}",
                 "--trackers", "2", "--autostart", "--lockstep", *zenoh_args,
                 "--zenoh-config", str(_client_file(tmp_path, endpoint, f"uav{s}"))]
                for s in (1, 2)
            ],
        ]  # fmt: skip
        gcs = _session(tmp_path, endpoint, "gcs")
        try:
            gcs.subscribe(key_all("default", "status"), on_status)
            for i, command in enumerate(commands):
                with (tmp_path / f"proc-{i}.log").open("wb") as log:
                    procs.append(
                        subprocess.Popen(
                            [sys.executable, "-m", *command],
                            cwd=ROOT,
                            env=env,
                            stdout=log,
                            stderr=subprocess.STDOUT,
                        )
                    )
            for sysid in (1, 2):
                _wait(
                    lambda s=sysid: (
                        status(s).get("engagement") == "streaming"
                        and int(status(s).get("k") or 0) >= 20
                    ),  # type: ignore[call-overload]
                    90,
                    f"companion {sysid} streaming in lockstep (logs in {tmp_path})",
                )
            for sysid in (1, 2):
                body = status(sysid)
                assert body["live"] == [1, 2], body
                counters: dict[str, int] = body["counters"]  # type: ignore[assignment]
                # Peers' DEKF messages arrive: most steps fuse both (partial only at the start).
                assert counters.get("fused_partial", 0) <= counters["steps"] // 2, body
        finally:
            gcs.close()
            for proc in procs:
                _stop(proc)
    logs = "".join(p.read_text() for p in sorted(tmp_path.glob("proc-*.log")))
    assert "Traceback" not in logs, logs
