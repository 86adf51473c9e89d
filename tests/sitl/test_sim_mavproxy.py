"""MAVProxy as a real ground station against hullwatch-sim's GCS port.

MAVProxy's full install pulls in ~1.7 GB; ``pip install --no-deps mavproxy pyserial defusedxml
pynmeagps`` is enough headless. The test runs it in a subprocess; set ``HULLWATCH_MAVPROXY_PATH``
to a directory holding those packages (a ``pip install --target`` folder) when they are not in
the venv. It asserts that MAVProxy sees all N vehicles, names their modes, loads the parameters
within 20 s, switches vehicle 2 to GUIDED and arms it.
"""

from __future__ import annotations

import importlib.util
import os
import queue
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "integration"))
from sim_testkit import companion_client, running_sim

pytestmark = [pytest.mark.sitl, pytest.mark.timeout(90)]

_EXTRA_PATH = os.environ.get("HULLWATCH_MAVPROXY_PATH")


def _mavproxy_available() -> bool:
    if _EXTRA_PATH:
        return (Path(_EXTRA_PATH) / "MAVProxy" / "mavproxy.py").exists()
    return importlib.util.find_spec("MAVProxy") is not None


pytest.importorskip("pymavlink")
if not _mavproxy_available():
    pytest.skip(
        "MAVProxy is not importable: pip install --no-deps mavproxy pyserial defusedxml pynmeagps "
        "(or set HULLWATCH_MAVPROXY_PATH to a --target folder with them)",
        allow_module_level=True,
    )


class MavProxy:
    def __init__(self, port: int, state_dir: Path) -> None:
        env = dict(os.environ, MAVLINK20="1")
        if _EXTRA_PATH:
            env["PYTHONPATH"] = os.pathsep.join(filter(None, [_EXTRA_PATH, env.get("PYTHONPATH")]))
        self.proc = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "MAVProxy.mavproxy",
                f"--master=udpin:127.0.0.1:{port}",
                f"--state-basedir={state_dir}",
                "--nowait",
            ],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
            bufsize=1,
            env=env,
        )
        self.lines: queue.SimpleQueue[str] = queue.SimpleQueue()
        self.seen: list[str] = []
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self.lines.put(line.rstrip("\n"))

    def send(self, command: str) -> None:
        assert self.proc.stdin is not None
        self.proc.stdin.write(command + "\n")
        self.proc.stdin.flush()

    def expect(self, text: str, wall_s: float) -> float:
        """Wait for a line containing ``text``; returns when (monotonic)."""
        if any(text in line for line in self.seen):
            return time.monotonic()
        deadline = time.monotonic() + wall_s
        while time.monotonic() < deadline:
            try:
                line = self.lines.get(timeout=0.1)
            except queue.Empty:
                continue
            self.seen.append(line)
            if text in line:
                return time.monotonic()
        raise AssertionError(f"MAVProxy never printed {text!r}; output:\n" + "\n".join(self.seen))

    def close(self) -> None:
        if self.proc.poll() is None:
            try:
                self.send("exit")
                self.proc.wait(timeout=5)
            except (OSError, subprocess.TimeoutExpired):
                self.proc.kill()
                self.proc.wait()


def test_mavproxy_sees_vehicles_loads_params_and_arms_vehicle_2(tmp_path: Path) -> None:
    n = 3
    with running_sim(vehicles=n, speedup=1.0, extra=["--vehicle-model", "multirotor"]) as sim:
        started = time.monotonic()
        mp = MavProxy(sim.gcs_target, tmp_path)
        try:
            for sysid in range(1, n + 1):
                mp.expect(f"Detected vehicle {sysid}:1", wall_s=15)
            mp.expect("Mode STABILIZE", wall_s=10)
            loaded = mp.expect("Received 27 parameters", wall_s=20)
            assert loaded - started <= 20.0
            mp.send("vehicle 2")
            mp.expect("Set vehicle 2", wall_s=5)
            mp.send("mode GUIDED")
            mp.expect("DO_SET_MODE: ACCEPTED", wall_s=10)
            mp.expect("Mode GUIDED", wall_s=10)
            mp.send("arm throttle")
            mp.expect("COMPONENT_ARM_DISARM: ACCEPTED", wall_s=10)
            mp.expect("ARMED", wall_s=10)
            # Cross-check on vehicle 2's own companion link: GUIDED and armed; vehicle 1 not.
            c2, c1 = companion_client(sim, 1), companion_client(sim, 0)
            try:
                hb = c2.wait_type("HEARTBEAT", sysid=2, wall_s=5)
                assert hb.custom_mode == 4 and hb.base_mode & 128
                hb1 = c1.wait_type("HEARTBEAT", sysid=1, wall_s=5)
                assert hb1.custom_mode == 0 and not hb1.base_mode & 128
            finally:
                c1.close()
                c2.close()
            assert not any("fence breach" in line for line in mp.seen)
        finally:
            mp.close()
