"""``hullwatch-gcs monitor`` against a real 3-vehicle simulator: ``--once`` lists every vehicle,
``--json`` parses, the live table renders under a pty, Zenoh status/truth are shown, bad input
is one line with its exit code. Several links (one per vehicle, as a SITL fleet has): pymavlink
"vehicles" on UDP and TCP shown together, frames forwarded byte for byte with ``--out``, a TCP
vehicle that comes up late and restarts, ``record`` of every link. Also the pure snapshot
arithmetic on hand-made inputs."""

from __future__ import annotations

import os

os.environ.setdefault("MAVLINK20", "1")

import contextlib
import json
import math
import pty
import queue
import select
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator, Mapping
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from pymavlink import mavutil
from sim_testkit import REPO, SimProcess, free_ports, start_sim

from estimator.peer_bus import PeerBus, ZenohOptions
from estimator.wire import StatusMessage, TruthMessage, encode, key_status
from gcs.mavlink_client import VehicleView, tlog_heartbeats
from gcs.monitor import _Status, render, snapshot, summary_line

pytestmark = [pytest.mark.integration, pytest.mark.timeout(90)]


def gcs(*argv: str, timeout_s: float = 60.0) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "gcs", *argv],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=timeout_s,
    )


def one_line_error(proc: subprocess.CompletedProcess[str]) -> str:
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr
    assert "Traceback" not in proc.stderr + proc.stdout
    return lines[0]


@pytest.fixture(scope="module")
def sim() -> Iterator[SimProcess]:
    s = start_sim(vehicles=3, speedup=5.0)
    try:
        yield s
    finally:
        s.stop()


def listen(sim: SimProcess) -> str:
    return f"udpin:127.0.0.1:{sim.gcs_target}"


def test_once_lists_every_vehicle(sim: SimProcess) -> None:
    proc = gcs("monitor", "--once", "--no-zenoh", "--window", "1.5", "--mavlink", listen(sim))
    assert proc.returncode == 0, proc.stderr
    rows = [line for line in proc.stdout.splitlines() if line.startswith("│")]
    assert len(rows) == 3, proc.stdout
    assert [row.split("│")[1].strip() for row in rows] == ["1", "2", "3"]
    assert "height [m]" in proc.stdout  # escaped header survives markup
    assert "fleet: 3 vehicle(s), 0 armed, modes 3×STABILIZE" in proc.stdout


def test_once_json(sim: SimProcess) -> None:
    proc = gcs(
        "monitor", "--once", "--json", "--no-zenoh", "--window", "1.5", "--mavlink", listen(sim)
    )
    assert proc.returncode == 0, proc.stderr
    lines = proc.stdout.strip().splitlines()
    assert len(lines) == 1
    snap = json.loads(lines[0])
    vehicles = snap["vehicles"]
    assert [v["sysid"] for v in vehicles] == [1, 2, 3]
    for v in vehicles:
        assert v["mode"] == "STABILIZE" and v["armed"] is False
        assert v["autopilot"] == "ArduPilot"
        # Default home is ArduPilot SITL's (docs/design.md §2); vehicles 5 m apart to the east.
        assert v["lat_deg"] == pytest.approx(-35.363262, abs=1e-5)
        assert v["height_m"] == pytest.approx(0.0, abs=0.1)
        assert 0.0 <= v["loss_fraction"] < 0.05
        assert v["packets_received"] > 10 and v["heartbeats"] >= 1
        assert v["link_age_s"] < 2.0
    east_m = [
        (v["lon_deg"] - vehicles[0]["lon_deg"]) * math.cos(math.radians(-35.363262)) * 111_320
        for v in vehicles
    ]
    assert east_m == pytest.approx([0.0, 5.0, 10.0], abs=0.5)
    assert snap["summary"]["vehicles"] == 3 and snap["fleet"] is None


def test_live_json_lines(sim: SimProcess) -> None:
    proc = gcs(
        "monitor", "--json", "--no-zenoh", "--interval", "0.3", "--duration", "1.6",
        "--mavlink", listen(sim),
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    snaps = [json.loads(line) for line in proc.stdout.strip().splitlines()]
    assert len(snaps) >= 3
    assert [v["sysid"] for v in snaps[-1]["vehicles"]] == [1, 2, 3]


def test_live_table_renders_in_a_pty(sim: SimProcess) -> None:
    import fcntl
    import struct
    import termios

    pid, fd = pty.fork()
    if pid == 0:  # child: the monitor on a 50 × 120 terminal
        fcntl.ioctl(0, termios.TIOCSWINSZ, struct.pack("HHHH", 50, 120, 0, 0))
        os.chdir(REPO)
        os.environ.update(TERM="xterm-256color", COLUMNS="120", LINES="50")
        os.environ.pop("NO_COLOR", None)
        os.execv(
            sys.executable,
            [sys.executable, "-m", "gcs", "monitor", "--no-zenoh", "--interval", "0.3",
             "--mavlink", listen(sim)],
        )  # fmt: skip
    out = b""
    deadline = time.monotonic() + 8.0
    try:
        while time.monotonic() < deadline:
            ready, _, _ = select.select([fd], [], [], 0.1)
            if ready:
                try:
                    out += os.read(fd, 65536)
                except OSError:
                    break
            text = out.decode(errors="replace")
            if all(f"│     {s} │" in text for s in (1, 2, 3)) and "3×STABILIZE" in text:
                break
    finally:
        os.kill(pid, signal.SIGTERM)
        _, status = os.waitpid(pid, 0)
        os.close(fd)
    text = out.decode(errors="replace")
    for s in (1, 2, 3):
        assert f"│     {s} │" in text, text[-3000:]
    assert "STABILIZE" in text and "ArduPilot" in text and "height [m]" in text
    assert "Traceback" not in text
    assert os.waitstatus_to_exitcode(status) == 0


def test_zenoh_status_and_truth() -> None:
    (zport,) = free_ports(1, socket.SOCK_STREAM)
    endpoint = f"tcp/127.0.0.1:{zport}"
    sim = start_sim(vehicles=2, speedup=5.0, zenoh=True, extra=["--zenoh-listen", endpoint])
    bus = PeerBus(ZenohOptions(listen=("tcp/127.0.0.1:0",), connect=(endpoint,)))
    try:
        body = {
            "engagement": "tracking",
            "radius_m": 42.0,
            "slot_rad": 0.0,
            "gamma_rad": 1.0,
            "min_separation_m": 12.5,
            "dropped": {"stale": 2, "invalid": 1},
            # Far from every vessel: the error against truth is at least 5 km.
            "estimates": [{"id": 1, "position_ned_m": [1e4, 1e4, 0.0], "sigma_position_m": 3.5}],
            "unexpected": {"fields": "ignored"},
        }
        payload = encode(StatusMessage(sender=1, k=1, t_s=0.1, body=body), "default")
        publisher = bus.publisher(key_status("default", 1))
        argv = [
            sys.executable, "-m", "gcs", "monitor", "--once", "--json", "--window", "3",
            "--mavlink", listen(sim), "--fleet", "default", "--zenoh-connect", endpoint,
        ]  # fmt: skip
        monitor = subprocess.Popen(argv, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
        try:
            deadline = time.monotonic() + 20
            while monitor.poll() is None and time.monotonic() < deadline:
                publisher.put(payload)
                time.sleep(0.1)
            out, err = monitor.communicate(timeout=10)
        finally:
            if monitor.poll() is None:
                monitor.kill()
                monitor.communicate()
    finally:
        bus.close()
        sim.stop()
    assert monitor.returncode == 0, err
    snap = json.loads(out)
    companion = snap["vehicles"][0]["companion"]
    assert companion["engagement"] == "tracking" and companion["radius_m"] == 42.0
    assert companion["dropped_total"] == 3
    assert companion["phase_error_rad"] == pytest.approx(0.0)  # the only γ: no error
    assert snap["vehicles"][1]["companion"] is None
    (target,) = snap["targets"]
    assert target["sigma_position_m"] == 3.5 and target["error_m"] > 5000
    assert snap["summary"]["truth"] is True
    # Two vehicles 5 m apart on the ground (truth): the fleet's minimum separation.
    assert snap["summary"]["min_separation_m"] == pytest.approx(5.0, abs=0.1)


def test_no_vehicle_seen_exits_5() -> None:
    # Not on 127.0.0.1: another test's simulator sends its GCS telemetry to a port that nothing
    # binds, and free_ports may hand that port out (once the monitor saw 3 vehicles there).
    # Nothing sends to 127.0.0.3.
    quiet = "127.0.0.3"
    (port,) = free_ports(1, host=quiet)
    proc = gcs(
        "monitor", "--once", "--no-zenoh", "--window", "0.5", "--mavlink", f"udpin:{quiet}:{port}"
    )
    assert proc.returncode == 5
    assert "no vehicle heard" in one_line_error(proc)


def test_port_in_use_exits_1() -> None:
    holder = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    holder.bind(("127.0.0.1", 0))
    try:
        port = holder.getsockname()[1]
        proc = gcs("monitor", "--once", "--no-zenoh", "--mavlink", f"udpin:127.0.0.1:{port}")
    finally:
        holder.close()
    assert proc.returncode == 1
    line = one_line_error(proc)
    assert "already in use" in line and str(port) in line


@pytest.mark.parametrize(
    "argv",
    [
        ["--mavlink", "udpin:0.0.0.0"],
        ["--mavlink", "serial-port-maybe"],
        ["--interval", "0"],
        ["--fleet", "no/slash"],
        ["--zenoh-connect", "tcp/127.0.0.1"],
        ["--out", "udpout:127.0.0.1"],
        ["--out", "not-a-url"],
        ["--mavlink", "udpin:127.0.0.1:14560", "--mavlink", "udpin:127.0.0.1:14560"],
    ],
)
def test_bad_input_exits_2(argv: list[str]) -> None:
    proc = gcs("monitor", "--once", *argv)
    assert proc.returncode == 2
    one_line_error(proc)


# --------------------------------------------------------------------------- several links


class FakeVehicle:
    """A pymavlink "vehicle" on its own link, in a thread: an ArduCopter HEARTBEAT and a
    GLOBAL_POSITION_INT every 50 ms (with ``skip_every``: one sequence number skipped after every
    that many frames, a known loss), the GCS's messages drained. Keeps every frame's bytes."""

    def __init__(self, url: str, sysid: int, *, custom_mode: int = 0, skip_every: int = 0):
        self.sysid = sysid
        self.custom_mode = custom_mode
        self.skip_every = skip_every
        self.conn = mavutil.mavlink_connection(url, source_system=sysid, source_component=1)
        self._sent: set[bytes] = set()
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        mav, frames = self.conn.mav, 0
        while not self._stop.is_set():
            with contextlib.suppress(OSError):  # a tcpin: server accepts its client in recv
                while self.conn.recv_match(blocking=False) is not None:
                    pass
            if getattr(self.conn, "port", None) is not None:  # tcpin: only once connected
                boot_ms = int(time.monotonic() * 1000) & 0xFFFFFFFF
                for msg in (
                    mav.heartbeat_encode(2, 3, 1, self.custom_mode, 3),  # quad, ArduPilot
                    mav.global_position_int_encode(
                        boot_ms, -353632620, 1491652370, 584000, 10000 * self.sysid, 0, 0, 0, 0
                    ),
                ):
                    mav.send(msg)
                    with self._lock:
                        self._sent.add(bytes(msg.get_msgbuf()))
                    frames += 1
                    if self.skip_every and frames % self.skip_every == 0:
                        mav.seq = (mav.seq + 1) % 256
            self._stop.wait(0.05)

    def sent(self) -> set[bytes]:
        with self._lock:
            return set(self._sent)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5)
        self.conn.close()


@contextlib.contextmanager
def two_vehicles() -> Iterator[tuple[list[str], FakeVehicle, FakeVehicle]]:
    """Vehicle 7 sending to a monitor's ``udpin:`` (one frame in 6 lost), vehicle 12 a TCP server
    the monitor connects to (``tcp:``); yields the monitor's ``--mavlink`` arguments."""
    (udp_port,) = free_ports(1)
    (tcp_port,) = free_ports(1, socket.SOCK_STREAM)
    udp = FakeVehicle(f"udpout:127.0.0.1:{udp_port}", 7, skip_every=5)
    tcp = FakeVehicle(f"tcpin:127.0.0.1:{tcp_port}", 12, custom_mode=4)
    try:
        yield (
            ["--mavlink", f"udpin:127.0.0.1:{udp_port}", "--mavlink", f"tcp:127.0.0.1:{tcp_port}"],
            udp,
            tcp,
        )
    finally:
        udp.close()
        tcp.close()


class JsonLines:
    """A live ``monitor --json`` subprocess whose snapshots are read on a thread."""

    def __init__(self, *argv: str) -> None:
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "gcs", "monitor", "--json", "--no-zenoh", *argv],
            cwd=REPO,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        self.lines: queue.SimpleQueue[str] = queue.SimpleQueue()
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()
        self._result: tuple[int, str] | None = None

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self.lines.put(line)

    def wait(
        self, predicate: Callable[[dict[str, Any]], bool], timeout_s: float, what: str
    ) -> dict[str, Any]:
        """The first snapshot with ``predicate``; fails after ``timeout_s``."""
        deadline = time.monotonic() + timeout_s
        while (left := deadline - time.monotonic()) > 0:
            try:
                line = self.lines.get(timeout=min(left, 0.5))
            except queue.Empty:
                assert self.proc.poll() is None, f"monitor exited: {self.stop()}"
                continue
            snap: dict[str, Any] = json.loads(line)  # stdout carries nothing else
            if predicate(snap):
                return snap
        raise AssertionError(f"no snapshot with {what} within {timeout_s} s")

    def stop(self) -> tuple[int, str]:
        """SIGTERM (once); the exit code and stderr."""
        if self._result is None:
            if self.proc.poll() is None:
                self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
            self._reader.join(timeout=5)  # the reader owns stdout until its end
            assert self.proc.stdout is not None and self.proc.stderr is not None
            self.proc.stdout.close()
            self._result = (self.proc.returncode, self.proc.stderr.read())
            self.proc.stderr.close()
        return self._result


def _sysids(snap: Mapping[str, Any]) -> list[int]:
    return [v["sysid"] for v in snap["vehicles"]]


def test_two_links_once_json_shows_both_vehicles() -> None:
    with two_vehicles() as (links, _udp, _tcp):
        proc = gcs("monitor", "--once", "--json", "--no-zenoh", "--window", "2", *links)
    assert proc.returncode == 0, proc.stderr
    assert proc.stderr == ""
    (line,) = proc.stdout.strip().splitlines()
    snap = json.loads(line)
    assert _sysids(snap) == [7, 12]
    v7, v12 = snap["vehicles"]
    assert v7["mode"] == "STABILIZE" and v12["mode"] == "GUIDED"
    assert v7["autopilot"] == v12["autopilot"] == "ArduPilot"
    assert v7["height_m"] == pytest.approx(70.0) and v12["height_m"] == pytest.approx(120.0)
    # Per-sysid sequence numbers on each link: 7 skips one number after every 5 frames.
    assert v7["loss_fraction"] == pytest.approx(1 / 6, abs=0.03), v7
    assert v12["packets_lost"] == 0 and v12["packets_received"] > 20
    assert [(k["role"], k["connected"]) for k in snap["links"]] == [("input", True)] * 2
    assert snap["source"] == ", ".join(links[1::2])
    assert snap["summary"]["vehicles"] == 2


def test_out_forwards_every_frame_of_both_vehicles_byte_for_byte() -> None:
    (out_port,) = free_ports(1)
    listener = mavutil.mavlink_connection(f"udpin:127.0.0.1:{out_port}", source_system=200)
    received: dict[int, list[bytes]] = {7: [], 12: []}
    types: set[tuple[int, str]] = set()
    try:
        with two_vehicles() as (links, udp, tcp):
            monitor = JsonLines(
                "--interval", "0.5", "--duration", "60", *links,
                "--out", f"udpout:127.0.0.1:{out_port}",
            )  # fmt: skip
            try:
                deadline = time.monotonic() + 60  # the monitor's start-up included
                while min(len(r) for r in received.values()) < 20:
                    assert time.monotonic() < deadline, {s: len(r) for s, r in received.items()}
                    msg = listener.recv_match(blocking=True, timeout=0.1)
                    if msg is None or msg.get_type() == "BAD_DATA":
                        continue
                    sysid = msg.get_srcSystem()
                    assert sysid in received, f"forwarded a frame of sysid {sysid}"
                    received[sysid].append(bytes(msg.get_msgbuf()))
                    types.add((sysid, msg.get_type()))
                # The table's JSON counts the output's frames.
                snap = monitor.wait(lambda s: s["links"][-1]["frames"] >= 40, 30, "frames out")
            finally:
                code, err = monitor.stop()
            sent = {7: udp.sent(), 12: tcp.sent()}
    finally:
        listener.close()
    assert code == 0 and err == "", err
    for sysid, frames in received.items():
        assert set(frames) <= sent[sysid], f"sysid {sysid}: bytes changed on the way"
        assert {(sysid, "HEARTBEAT"), (sysid, "GLOBAL_POSITION_INT")} <= types
    out = snap["links"][-1]
    assert out["role"] == "output" and out["url"] == f"udpout:127.0.0.1:{out_port}"


@pytest.mark.timeout(180)
def test_tcp_vehicle_not_up_yet_appears_then_reconnects_after_a_restart() -> None:
    (port,) = free_ports(1, socket.SOCK_STREAM)
    url = f"tcp:127.0.0.1:{port}"
    monitor = JsonLines("--interval", "0.2", "--duration", "150", "--mavlink", url)
    vehicle: FakeVehicle | None = None
    try:
        first = monitor.wait(lambda s: True, 60, "any")  # start-up included: slow when busy
        assert first["vehicles"] == [] and first["links"][0]["connected"] is False
        vehicle = FakeVehicle(f"tcpin:127.0.0.1:{port}", 3)
        snap = monitor.wait(lambda s: _sysids(s) == [3], 30, "vehicle 3")
        assert snap["vehicles"][0]["mode"] == "STABILIZE"
        vehicle.close()
        monitor.wait(lambda s: not s["links"][0]["connected"], 30, "the link down")
        vehicle = FakeVehicle(f"tcpin:127.0.0.1:{port}", 3, custom_mode=4)
        snap = monitor.wait(
            lambda s: s["links"][0]["connects"] == 2 and s["vehicles"][0]["mode"] == "GUIDED",
            30,
            "vehicle 3 back in GUIDED",
        )
        assert snap["links"][0]["connected"] is True
    finally:
        if vehicle is not None:
            vehicle.close()
        code, err = monitor.stop()
    assert code == 0
    assert err == ""  # quiet: no retry chatter, no traceback


def test_record_writes_every_link_to_one_tlog(tmp_path: Path) -> None:
    tlog = tmp_path / "mavlink.tlog"
    with two_vehicles() as (links, udp, tcp):
        proc = subprocess.Popen(
            [sys.executable, "-m", "gcs", "record", str(tmp_path), "--no-zenoh", "--duration",
             "60", *links],
            cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        )  # fmt: skip
        try:
            deadline = time.monotonic() + 20
            while not (tlog.exists() and {7, 12} <= set(tlog_heartbeats(tlog))):
                assert proc.poll() is None and time.monotonic() < deadline, proc.communicate()
                time.sleep(0.1)  # the recorder flushes every second
        finally:
            proc.send_signal(signal.SIGTERM)
            out, err = proc.communicate(timeout=10)
        sent = {7: udp.sent(), 12: tcp.sent()}
    assert proc.returncode == 0 and err == "", err
    assert links[1] in out and links[3] in out
    log = mavutil.mavlink_connection(str(tlog))
    try:
        frames = []
        while (msg := log.recv_match()) is not None:
            frames.append((msg.get_srcSystem(), bytes(msg.get_msgbuf())))
    finally:
        log.close()
    assert {s for s, _ in frames} == {7, 12}
    assert all(raw in sent[s] for s, raw in frames)


def test_out_port_in_use_exits_1() -> None:
    holder = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    holder.bind(("127.0.0.1", 0))
    (free,) = free_ports(1)
    try:
        port = holder.getsockname()[1]
        proc = gcs(
            "monitor", "--once", "--no-zenoh", "--mavlink", f"udpin:127.0.0.1:{free}",
            "--out", f"udpin:127.0.0.1:{port}",
        )  # fmt: skip
    finally:
        holder.close()
    assert proc.returncode == 1
    line = one_line_error(proc)
    assert "already in use" in line and str(port) in line


# --------------------------------------------------------------------------- pure snapshot


def _view(sysid: int, **kw: object) -> VehicleView:
    v = VehicleView(sysid=sysid, autopilot=3, custom_mode=4, base_mode=1 | 128, heartbeats=3)
    for k, val in kw.items():
        setattr(v, k, val)
    return v


def test_snapshot_errors_phase_and_separation_by_hand() -> None:
    truth = TruthMessage(
        k=10,
        t_s=1.0,
        target_ids=np.array([7]),
        target_position_ned_m=np.array([[100.0, 200.0, 0.0]]),
        target_velocity_ned_mps=np.zeros((1, 3)),
        vehicle_sysids=np.array([1, 2]),
        vehicle_position_ned_m=np.array([[0.0, 0.0, -10.0], [6.0, 8.0, -10.0]]),
        vehicle_attitude_rad=np.zeros((2, 3)),
    )
    est = {"id": 7, "position_ned_m": [103.0, 204.0, 0.0], "sigma_position_m": 2.0}
    statuses = {
        1: _Status({"gamma_rad": 0.1, "estimates": [est]}, 1.0, 10, 9.5),
        # γ unwrapped: 2π + 0.3 is 0.3 on the circle; mean 0.2 → errors −0.1, +0.1.
        2: _Status({"gamma_rad": 2 * math.pi + 0.3, "estimates": "garbage"}, 1.0, 10, 9.0),
    }
    views = [_view(1, last_seen_s=9.0, received=90, lost=10), _view(2, last_seen_s=8.0)]
    snap = snapshot(views, statuses, truth, now_s=10.0, source="udpin:x:1", fleet="f")
    assert snap["targets"] == [
        {"sysid": 1, "id": 7, "estimate_ned_m": [103.0, 204.0, 0.0], "sigma_position_m": 2.0,
         "error_m": 5.0}
    ]  # fmt: skip
    c1, c2 = (v["companion"] for v in snap["vehicles"])
    assert c1["phase_error_rad"] == pytest.approx(-0.1)
    assert c2["phase_error_rad"] == pytest.approx(0.1)
    assert c1["age_s"] == pytest.approx(0.5)
    assert snap["vehicles"][0]["loss_fraction"] == pytest.approx(0.1)
    assert snap["vehicles"][1]["link_age_s"] == pytest.approx(2.0)
    s = snap["summary"]
    assert s["min_separation_m"] == pytest.approx(10.0)  # 6-8-10 triangle
    assert s["mean_error_m"] == pytest.approx(5.0)
    assert s["armed"] == 2 and s["modes"] == {"GUIDED": 2}
    line = summary_line(snap)
    assert "2 vehicle(s), 2 armed" in line and "mean error 5.0 m" in line
    render(snap)  # builds without raising on every column


def test_snapshot_ignores_non_finite_and_wrong_types() -> None:
    statuses = {
        1: _Status(
            {"radius_m": float("nan"), "gamma_rad": "x", "dropped": {"a": True, "b": 2}},
            0.0,
            0,
            0.0,
        )
    }
    snap = snapshot([_view(1)], statuses, None, now_s=1.0, source="s", fleet="f")
    c = snap["vehicles"][0]["companion"]
    assert c["radius_m"] is None and c["phase_error_rad"] is None
    assert c["dropped_total"] == 2  # booleans are not counts
    json.dumps(snap, allow_nan=False)
