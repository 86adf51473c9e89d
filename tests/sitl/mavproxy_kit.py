"""MAVProxy as a real ground station in a subprocess, for tests: started on a ``udpin:`` port,
driven through its stdin, its output lines collected.

MAVProxy's full install pulls in ~1.7 GB; ``pip install --no-deps mavproxy pyserial defusedxml
pynmeagps`` is enough headless. Set ``HULLWATCH_MAVPROXY_PATH`` to a directory holding those
packages (a ``pip install --target`` folder) when they are not in the venv.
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

_EXTRA_PATH = os.environ.get("HULLWATCH_MAVPROXY_PATH")


def mavproxy_available() -> bool:
    if _EXTRA_PATH:
        return (Path(_EXTRA_PATH) / "MAVProxy" / "mavproxy.py").exists()
    return importlib.util.find_spec("MAVProxy") is not None


MAVPROXY_MISSING = (
    "MAVProxy is not importable: pip install --no-deps mavproxy pyserial defusedxml pynmeagps "
    "(or set HULLWATCH_MAVPROXY_PATH to a --target folder with them)"
)


class MavProxy:
    """A MAVProxy process on ``udpin:127.0.0.1:port``."""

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
