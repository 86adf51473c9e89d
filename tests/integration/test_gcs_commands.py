"""``hullwatch-gcs arm | disarm | mode | takeoff | land | rtl | track`` against real processes.

MAVLink commands go to the simulator's shared GCS socket (``udpout:``) while a pymavlink client
holds the GCS target port (as a monitor would); its heartbeats confirm the acks' effects. Track
commands go to Zenoh queryables declared here through PeerBus, answering as a companion does.
"""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from typing import Any

import pytest
from sim_testkit import REPO, SimProcess, free_ports, gcs_client, start_sim

from estimator.peer_bus import PeerBus, ZenohOptions
from estimator.wire import decode_command, encode_reply, key_alive, key_cmd

pytestmark = [pytest.mark.integration, pytest.mark.timeout(90)]

FLEET = "gcstest"
GUIDED, RTL, LAND = 4, 6, 9
ARMED = 128  # MAV_MODE_FLAG_SAFETY_ARMED


# 60 s: a CLI call is seconds, but a machine running a 20-process fleet beside the suite was
# seen to take over 30 s to start and finish one.
def gcs(*argv: str, timeout_s: float = 60.0) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "gcs", *argv],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=timeout_s,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )


def one_line_error(proc: subprocess.CompletedProcess[str]) -> str:
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr
    assert "Traceback" not in proc.stderr + proc.stdout
    return lines[0]


@pytest.fixture(scope="module")
def sim() -> Iterator[SimProcess]:
    s = start_sim(vehicles=3, speedup=3.0)
    try:
        yield s
    finally:
        s.stop()


@pytest.fixture(scope="module")
def unready_sim() -> Iterator[SimProcess]:
    s = start_sim(vehicles=2, speedup=5.0, extra=["--readiness-delay", "3600"])
    try:
        yield s
    finally:
        s.stop()


class Watcher:
    """Reads the GCS target port on a thread (a monitor's place) so its socket buffer never
    overflows while commands run; :meth:`wait` looks at what arrived since a mark."""

    def __init__(self, sim: SimProcess) -> None:
        self.client = gcs_client(sim)
        self.lock = threading.Lock()
        self.messages: list[Any] = []
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        while not self.stop.is_set():
            msg = self.client.recv(0.05)
            if msg is not None:
                with self.lock:
                    self.messages.append(msg)

    def mark(self) -> int:
        with self.lock:
            return len(self.messages)

    def wait(self, mtype: str, sysid: int, cond: Any, since: int, wall_s: float = 10.0) -> Any:
        deadline = time.monotonic() + wall_s
        while time.monotonic() < deadline:
            with self.lock:
                new = self.messages[since:]
            for msg in new:
                if msg.get_type() == mtype and msg.get_srcSystem() == sysid and cond(msg):
                    return msg
            time.sleep(0.02)
        raise AssertionError(f"no {mtype} from sysid {sysid} matching within {wall_s} s")

    def close(self) -> None:
        self.stop.set()
        self.thread.join(2)
        self.client.close()


@pytest.fixture(scope="module")
def watcher(sim: SimProcess) -> Iterator[Watcher]:
    w = Watcher(sim)
    try:
        yield w
    finally:
        w.close()


def url(sim: SimProcess) -> str:
    return f"udpout:127.0.0.1:{sim.gcs_bind}"


def heartbeat(w: Watcher, sysid: int, cond: Any, since: int) -> Any:
    return w.wait("HEARTBEAT", sysid, cond, since)


# --------------------------------------------------------------------------- MAVLink


def test_arm_refused_until_ready(unready_sim: SimProcess) -> None:
    proc = gcs("arm", "--sysid", "1", "--mavlink", url(unready_sim))
    assert proc.returncode == 3, proc.stderr
    line = one_line_error(proc)
    assert "sysid 1" in line and "TEMPORARILY_REJECTED" in line and "not ready" in line


def test_all_discovers_every_vehicle(unready_sim: SimProcess) -> None:
    proc = gcs("mode", "GUIDED", "--all", "--mavlink", url(unready_sim))
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.splitlines() == [
        "sysid 1: mode GUIDED: accepted",
        "sysid 2: mode GUIDED: accepted",
    ]
    proc = gcs("arm", "--all", "--mavlink", url(unready_sim))
    assert proc.returncode == 3
    assert len(proc.stderr.strip().splitlines()) == 2  # one line per refusing vehicle


def test_takeoff_refused_unless_armed_in_guided(sim: SimProcess, watcher: Watcher) -> None:
    proc = gcs("mode", "GUIDED", "--sysid", "2", "--mavlink", url(sim))
    assert proc.returncode == 0, proc.stderr
    proc = gcs("takeoff", "10", "--sysid", "2", "--mavlink", url(sim))
    assert proc.returncode == 3
    assert "not armed" in one_line_error(proc)
    # Armed but in STABILIZE: refused as well.
    assert gcs("mode", "STABILIZE", "--sysid", "3", "--mavlink", url(sim)).returncode == 0
    mark = watcher.mark()
    assert gcs("arm", "--sysid", "3", "--mavlink", url(sim)).returncode == 0
    heartbeat(watcher, 3, lambda m: m.base_mode & ARMED, mark)
    proc = gcs("takeoff", "10", "--sysid", "3", "--mavlink", url(sim))
    assert proc.returncode == 3
    assert "not in GUIDED" in one_line_error(proc)
    mark = watcher.mark()
    proc = gcs("disarm", "--sysid", "3", "--mavlink", url(sim))
    assert proc.returncode == 0, proc.stderr
    heartbeat(watcher, 3, lambda m: not m.base_mode & ARMED, mark)


def test_guided_arm_takeoff_rtl_land(sim: SimProcess, watcher: Watcher) -> None:
    u = url(sim)
    mark = watcher.mark()
    proc = gcs("mode", "guided", "--sysid", "1", "--mavlink", u)
    assert (proc.returncode, proc.stdout.strip()) == (0, "sysid 1: mode GUIDED: accepted")
    heartbeat(watcher, 1, lambda m: m.custom_mode == GUIDED, mark)
    # The simulator runs at 3x: DISARM_DELAY (10 s) would be 3.3 wall seconds between `arm` and
    # `takeoff`, less than two CLI starts take on a busy machine. Off for this test.
    _set_param(watcher, 1, "DISARM_DELAY", 0.0)
    mark = watcher.mark()
    proc = gcs("arm", "--sysid", "1", "--mavlink", u)
    assert (proc.returncode, proc.stdout.strip()) == (0, "sysid 1: arm: accepted")
    proc = gcs("takeoff", "8", "--sysid", "1", "--mavlink", u)
    assert proc.returncode == 0, proc.stderr
    watcher.wait("GLOBAL_POSITION_INT", 1, lambda m: m.relative_alt > 3000, mark, wall_s=15)
    heartbeat(watcher, 1, lambda m: m.base_mode & ARMED, mark)
    mark = watcher.mark()
    proc = gcs("rtl", "--sysid", "1", "--mavlink", u)
    assert proc.returncode == 0, proc.stderr
    heartbeat(watcher, 1, lambda m: m.custom_mode == RTL, mark)
    mark = watcher.mark()
    proc = gcs("land", "--sysid", "1", "--mavlink", u)
    assert proc.returncode == 0, proc.stderr
    heartbeat(watcher, 1, lambda m: m.custom_mode == LAND, mark)
    # Landing ends disarmed on the ground.
    watcher.wait("HEARTBEAT", 1, lambda m: not m.base_mode & ARMED, mark, wall_s=30)
    _set_param(watcher, 1, "DISARM_DELAY", 10.0)


def _set_param(watcher: Watcher, sysid: int, name: str, value: float) -> None:
    """PARAM_SET until the simulator's PARAM_VALUE echoes ``value``."""
    deadline = time.monotonic() + 15.0
    while time.monotonic() < deadline:
        mark = watcher.mark()
        watcher.client.mav.param_set_send(sysid, 1, name.encode(), value, 9)
        try:
            watcher.wait("PARAM_VALUE", sysid, lambda m: m.param_id == name
                         and abs(m.param_value - value) < 1e-6, mark, wall_s=2.0)  # fmt: skip
            return
        except AssertionError:
            continue
    raise AssertionError(f"{name} = {value} not taken by sysid {sysid}")


def test_unknown_sysid_is_no_such_vehicle(sim: SimProcess) -> None:
    proc = gcs("arm", "--sysid", "9", "--mavlink", url(sim))
    assert proc.returncode == 5
    assert "no such vehicle: sysid 9" in one_line_error(proc)


def test_nothing_heard_is_a_timeout() -> None:
    (port,) = free_ports(1)
    proc = gcs("land", "--sysid", "1", "--mavlink", f"udpout:127.0.0.1:{port}", "--timeout", "0.5")
    assert proc.returncode == 4
    assert "timeout" in one_line_error(proc)


def test_missing_ack_is_a_timeout() -> None:
    """A vehicle that heartbeats but never answers commands."""
    os.environ.setdefault("MAVLINK20", "1")
    from pymavlink import mavutil

    (port,) = free_ports(1)
    mute = mavutil.mavlink_connection(
        f"udpin:127.0.0.1:{port}", source_system=7, source_component=1
    )
    stop = threading.Event()

    def beat() -> None:
        while not stop.is_set():
            mute.recv_match(blocking=False)
            mute.mav.heartbeat_send(2, 3, 1, 0, 3)
            stop.wait(0.05)

    thread = threading.Thread(target=beat, daemon=True)
    thread.start()
    try:
        proc = gcs("arm", "--sysid", "7", "--mavlink", f"udpout:127.0.0.1:{port}", "--timeout", "1")
    finally:
        stop.set()
        thread.join(2)
        mute.close()
    assert proc.returncode == 4
    assert "no COMMAND_ACK" in one_line_error(proc)


@pytest.mark.parametrize(
    "argv",
    [
        ["arm", "--sysid", "1", "--mavlink", "udpout:127.0.0.1"],
        ["arm", "--sysid", "1", "--mavlink", "nonsense"],
        ["arm", "--sysid", "1", "--mavlink", "udpout:127.0.0.1:70000"],
        ["arm", "--sysid", "0"],
        ["arm", "--sysid", "x"],
        ["arm", "--sysid", "1", "--all"],
        ["arm"],
        ["mode", "WARP", "--sysid", "1"],
        ["takeoff", "-5", "--sysid", "1"],
        ["takeoff", "nan", "--sysid", "1"],
        ["track", "go", "--sysid", "1"],
        ["track", "start", "--sysid", "1", "--zenoh-connect", "bogus"],
        ["track", "start", "--sysid", "1", "--fleet", "bad/fleet"],
    ],
)
def test_bad_input_exits_2_with_one_line(argv: list[str]) -> None:
    proc = gcs(*argv)
    assert proc.returncode == 2, proc.stderr
    one_line_error(proc)


def test_port_in_use_exits_1() -> None:
    holder = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    holder.bind(("127.0.0.1", 0))
    try:
        port = holder.getsockname()[1]
        proc = gcs("arm", "--sysid", "1", "--mavlink", f"udpin:127.0.0.1:{port}")
    finally:
        holder.close()
    assert proc.returncode == 1
    assert "already in use" in one_line_error(proc)


def test_unknown_host_exits_1() -> None:
    proc = gcs("arm", "--sysid", "1", "--mavlink", "udpout:no-such-host.invalid:18570")
    assert proc.returncode == 1
    assert "cannot resolve host" in one_line_error(proc)


# --------------------------------------------------------------------------- track (Zenoh)


@pytest.fixture(scope="module")
def companions() -> Iterator[str]:
    """Fake companions 1 (accepts start, denies stop) and 3 (malformed replies) on one
    PeerBus; yields the endpoint to connect to."""
    (port,) = free_ports(1, socket.SOCK_STREAM)
    endpoint = f"tcp/127.0.0.1:{port}"
    bus = PeerBus(ZenohOptions(listen=(endpoint,)))

    def companion_1(payload: bytes) -> bytes:
        command = decode_command(payload)
        if command == "track start":
            return encode_reply(True, "track start: accepted")
        return encode_reply(False, "not engaged")

    try:
        bus.declare_queryable(key_cmd(FLEET, 1), companion_1)
        bus.declare_queryable(key_cmd(FLEET, 3), lambda _p: b"junk")
        bus.declare_token(key_alive(FLEET, 1))
        bus.declare_token(key_alive(FLEET, 3))
        yield endpoint
    finally:
        bus.close()


def track(endpoint: str, *argv: str) -> subprocess.CompletedProcess[str]:
    return gcs("track", *argv, "--fleet", FLEET, "--zenoh-connect", endpoint, "--timeout", "3")


def test_track_start_accepted(companions: str) -> None:
    proc = track(companions, "start", "--sysid", "1")
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.strip() == "sysid 1: track start: accepted (track start: accepted)"


def test_track_stop_denied(companions: str) -> None:
    proc = track(companions, "stop", "--sysid", "1")
    assert proc.returncode == 3
    assert one_line_error(proc).endswith("sysid 1: track stop denied: not engaged")


def test_track_malformed_reply_exits_1(companions: str) -> None:
    proc = track(companions, "start", "--sysid", "3")
    assert proc.returncode == 1
    assert "malformed reply" in one_line_error(proc)


def test_track_unknown_companion_is_no_such_vehicle(companions: str) -> None:
    proc = track(companions, "start", "--sysid", "2")
    assert proc.returncode == 5
    line = one_line_error(proc)
    assert "no companion with sysid 2" in line and "live: 1, 3" in line


def test_track_all_asks_every_live_companion(companions: str) -> None:
    proc = track(companions, "start", "--all")
    assert proc.returncode == 1  # sysid 3's reply is malformed: the worst outcome wins
    assert proc.stdout.strip() == "sysid 1: track start: accepted (track start: accepted)"
    assert "sysid 3" in one_line_error(proc)


def test_track_without_zenoh_peer_times_out() -> None:
    (port,) = free_ports(1, socket.SOCK_STREAM)
    start = time.monotonic()
    proc = gcs(
        "track", "start", "--sysid", "1", "--zenoh-connect", f"tcp/127.0.0.1:{port}",
        "--timeout", "1",
    )  # fmt: skip
    assert proc.returncode == 4
    assert "no Zenoh peer reachable" in one_line_error(proc)
    assert time.monotonic() - start < 15
