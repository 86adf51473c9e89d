"""The formation where operators already look: ``hullwatch-gcs monitor --out URL`` sends every
vessel's truth and every companion's estimate as ADSB_VEHICLE, and ``--plot FILE.png`` keeps a
top view; real simulator, companions and monitor processes, a pymavlink receiver and MAVProxy's
``adsb`` module on the outputs.

The positions received are checked against what the simulator published (truth) and what the
companions published (status estimates), converted back to the fleet frame.
"""

from __future__ import annotations

import re
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "integration"))
sys.path.insert(0, str(Path(__file__).resolve().parent))
from companion_testkit import REPO, Fleet, StatusWatcher, wait_for
from mavproxy_kit import MAVPROXY_MISSING, MavProxy, mavproxy_available
from pymavlink import mavutil
from sim_testkit import free_ports

from estimator.core.frames import DEFAULT_ORIGIN, geodetic_to_ned
from estimator.wire import TruthMessage, WireError, decode, key_truth

pytestmark = [pytest.mark.sitl, pytest.mark.timeout(180)]

N = 3


class AdsbReceiver:
    """A pymavlink ``udpin:`` link collecting ADSB_VEHICLE by callsign (fleet-frame NED)."""

    def __init__(self, port: int) -> None:
        self.conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}")
        self.lock = threading.Lock()
        self.by_callsign: dict[str, list[np.ndarray]] = {}
        self.flags: dict[str, int] = {}
        self._stop = False
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop:
            msg = self.conn.recv_match(type="ADSB_VEHICLE", blocking=True, timeout=0.2)
            if msg is None:
                continue
            ned = geodetic_to_ned(msg.lat * 1e-7, msg.lon * 1e-7, msg.altitude * 1e-3,
                                  DEFAULT_ORIGIN)  # fmt: skip
            with self.lock:
                self.by_callsign.setdefault(msg.callsign, []).append(np.asarray(ned))
                self.flags[msg.callsign] = msg.flags

    def callsigns(self) -> set[str]:
        with self.lock:
            return set(self.by_callsign)

    def close(self) -> None:
        self._stop = True
        self._thread.join(timeout=5)
        self.conn.close()


def _nearest_m(p: np.ndarray, history: list[np.ndarray]) -> float:
    return float(min(np.linalg.norm(p[:2] - h[:2]) for h in history))


@pytest.mark.skipif(not mavproxy_available(), reason=MAVPROXY_MISSING)
def test_monitor_sends_vessels_and_estimates_as_adsb_and_keeps_a_top_view(
    tmp_path: Path,
) -> None:
    fleet = Fleet.allocate(tmp_path, N)
    out_port, mavproxy_port = free_ports(2)
    plot = tmp_path / "top_view.png"
    watcher: StatusWatcher | None = None
    receiver: AdsbReceiver | None = None
    mavproxy: MavProxy | None = None
    monitor: subprocess.Popen[bytes] | None = None
    truths: dict[int, list[np.ndarray]] = {}
    lock = threading.Lock()

    def on_truth(_key: str, payload: bytes) -> None:
        try:
            m = decode(payload, fleet="default", expected_type=TruthMessage)
        except WireError:
            return
        with lock:
            for tid, p in zip(m.target_ids.tolist(), m.target_position_ned_m, strict=True):
                truths.setdefault(tid, []).append(np.array(p))

    try:
        fleet.start_sim(["--start", "airborne"])
        for sysid in range(1, N + 1):
            fleet.start_companion(sysid)
        watcher = StatusWatcher(fleet)
        watcher.bus.subscribe(key_truth("default"), on_truth)
        receiver = AdsbReceiver(out_port)
        mavproxy = MavProxy(mavproxy_port, tmp_path)
        assert fleet.gcs_target is not None
        monitor_log = (tmp_path / "monitor.log").open("wb")
        monitor = subprocess.Popen(
            [
                sys.executable, "-m", "gcs", "monitor", "--json",
                "--mavlink", f"udpin:127.0.0.1:{fleet.gcs_target}",
                "--zenoh-connect", fleet.hub(),
                "--out", f"udpout:127.0.0.1:{out_port}",
                "--out", f"udpout:127.0.0.1:{mavproxy_port}",
                "--plot", str(plot),
            ],
            cwd=REPO, stdout=subprocess.DEVNULL, stderr=monitor_log,
        )  # fmt: skip
        want = {f"VSL{i}" for i in (1, 2, 3)} | {
            f"E{s}V{i}" for s in range(1, N + 1) for i in (1, 2, 3)
        }
        wait_for(lambda: receiver.callsigns() >= want, 60,  # type: ignore[union-attr]
                 "every vessel and every estimate as ADSB_VEHICLE")  # fmt: skip

        # Truth: each report is where the simulator said the vessel was (1e-7° ≈ 1 cm).
        with lock, receiver.lock:
            for i in (1, 2, 3):
                for p in receiver.by_callsign[f"VSL{i}"][-3:]:
                    assert _nearest_m(p, truths[i]) < 0.05, (i, p)
        # Estimates: each is one a companion published in its status.
        for s in range(1, N + 1):
            published: dict[int, list[np.ndarray]] = {}
            for _t, body in watcher.history(s):
                for est in body.get("estimates") or []:
                    published.setdefault(est["id"], []).append(np.array(est["position_ned_m"]))
            with receiver.lock:
                for i in (1, 2, 3):
                    for p in receiver.by_callsign[f"E{s}V{i}"][-3:]:
                        assert _nearest_m(p, published[i]) < 0.05, (s, i, p)
        assert all(receiver.flags[c] & 64 for c in want)  # flagged simulated

        # MAVProxy's adsb module listens to its target vehicle (1): the 3 vessels (sent as from
        # the lowest sysid) and companion 1's 3 estimates; after `vehicle 2`, those time out
        # (5 s) and companion 2's 3 estimates remain. (Its `adsb status` prints the count and
        # then fails on a distance it never computes, so the count is what is checked.)
        mavproxy.send("module load adsb")

        def mavproxy_count() -> int | None:
            assert mavproxy is not None
            mavproxy.send("adsb status")
            time.sleep(0.3)  # a poll period: its answer arrives on stdout meanwhile
            count = None
            while not mavproxy.lines.empty():
                line = mavproxy.lines.get()
                mavproxy.seen.append(line)
                if (m := re.search(r"total threat count: (\d+)", line)) is not None:
                    count = int(m.group(1))
            return count

        counts: list[int | None] = []
        try:
            wait_for(lambda: counts.append(mavproxy_count()) or counts[-1] == 6, 30,
                     "MAVProxy tracking vehicle 1's 6 reports")  # fmt: skip
            mavproxy.send("vehicle 2")
            mavproxy.expect("Set vehicle 2", wall_s=10)
            wait_for(lambda: counts.append(mavproxy_count()) or counts[-1] == 3, 30,
                     "MAVProxy tracking vehicle 2's 3 reports")  # fmt: skip
        except AssertionError as exc:
            raise AssertionError(
                f"{exc}: counts {counts[-5:]}\n" + "\n".join(mavproxy.seen[-20:])
            ) from None

        # The top view: a PNG, redrawn (replaced) while the monitor runs.
        wait_for(plot.exists, 20, "the top view")
        first = plot.stat().st_mtime_ns
        wait_for(lambda: plot.stat().st_mtime_ns != first, 20, "a redrawn top view")
        assert plot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        assert monitor.poll() is None, (tmp_path / "monitor.log").read_text()
    finally:
        if monitor is not None:
            monitor.terminate()
            try:
                monitor.wait(timeout=10)
            except subprocess.TimeoutExpired:
                monitor.kill()
        for closer in (mavproxy, receiver, watcher):
            if closer is not None:
                closer.close()
        fleet.stop_all()
    log: Any = (tmp_path / "monitor.log").read_text()
    assert "Traceback" not in log, log
