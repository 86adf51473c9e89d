"""``hullwatch-gcs monitor`` against a real 3-vehicle simulator: ``--once`` lists every vehicle,
``--json`` parses, the live table renders under a pty, Zenoh status/truth are shown, bad input
is one line with its exit code. Also the pure snapshot arithmetic on hand-made inputs."""

from __future__ import annotations

import json
import math
import os
import pty
import select
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator

import numpy as np
import pytest
from sim_testkit import REPO, SimProcess, free_ports, start_sim

from estimator.peer_bus import PeerBus, ZenohOptions
from estimator.wire import StatusMessage, TruthMessage, encode, key_status
from gcs.mavlink_client import VehicleView
from gcs.monitor import _Status, render, snapshot, summary_line

pytestmark = [pytest.mark.integration, pytest.mark.timeout(90)]


def gcs(*argv: str, timeout_s: float = 30.0) -> subprocess.CompletedProcess[str]:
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
        # Default home is ArduPilot SITL's (DESIGN.md §2); vehicles 5 m apart to the east.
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
    (port,) = free_ports(1)
    proc = gcs(
        "monitor", "--once", "--no-zenoh", "--window", "0.5", "--mavlink", f"udpin:127.0.0.1:{port}"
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
    ],
)
def test_bad_input_exits_2(argv: list[str]) -> None:
    proc = gcs("monitor", "--once", *argv)
    assert proc.returncode == 2
    one_line_error(proc)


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
