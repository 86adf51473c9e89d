"""Helpers for the simulator's integration tests: start ``python -m vehicle_sim``, connect real
pymavlink clients, and wait on messages with both a wall-clock and a sim-time bound (a frozen
simulator fails the test instead of hanging CI)."""

from __future__ import annotations

import os

os.environ.setdefault("MAVLINK20", "1")

import contextlib
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from pymavlink import mavutil

REPO = Path(__file__).resolve().parents[2]

GCS_SYSID = 255
GCS_COMPID = 190
COMPANION_COMPID = 191


#: The ports the tests hand out. Below Linux's ephemeral range (32768–60999), so no port the
#: kernel numbers (a bind to port 0, a client's source port) is among them, and clear of the
#: autopilots' fixed ports (ArduCopter 5760+, PX4 14540–14600 and 18570+).
PORT_RANGE = (20000, 32000)
_port_lock = threading.Lock()
_port_cursor: int | None = None


def worker_port_range(worker: str | None = None, workers: str | None = None) -> tuple[int, int]:
    """This pytest-xdist worker's share of :data:`PORT_RANGE` (``gw1`` of 2: the upper half).

    A port is free, not unused: a simulator sends its GCS telemetry to a ``--gcs-target`` port
    nothing binds, so handing that port to a test on the other worker that counts what arrives
    mixes two tests. Disjoint shares, and never the same port twice in one worker, rule it out.
    """
    worker = os.environ.get("PYTEST_XDIST_WORKER", "gw0") if worker is None else worker
    workers = os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1") if workers is None else workers
    index, count = int(worker.removeprefix("gw")), max(1, int(workers))
    lo, hi = PORT_RANGE
    span = (hi - lo) // count
    return lo + index * span, lo + (index + 1) * span


def _bindable(port: int, kind: int, host: str) -> bool:
    with socket.socket(socket.AF_INET, kind) as s:
        try:
            s.bind((host, port))
        except OSError:
            return False
    return True


def _take(count: int, step: int, kind: int, host: str) -> int:
    """The next base in this worker's share such that base + step·i (i < count) bind now; the
    whole span up to base + step·count is used up (a program may use the ports between)."""
    global _port_cursor
    lo, hi = worker_port_range()
    width = step * (count - 1) + 1
    if width > hi - lo:
        raise RuntimeError(f"a block of {count} ports {step} apart does not fit in {lo}-{hi}")
    with _port_lock:
        cursor = lo if _port_cursor is None or not lo <= _port_cursor < hi else _port_cursor
        for _ in range(hi - lo):
            if cursor + width > hi:
                cursor = lo  # wrap: the oldest ports, their tests long over
            base = cursor
            cursor += step * count
            if all(_bindable(base + step * i, kind, host) for i in range(count)):
                _port_cursor = cursor
                return base
        raise RuntimeError(f"no free block of {count} ports in {lo}-{hi}")


def free_ports(count: int, kind: int = socket.SOCK_DGRAM, host: str = "127.0.0.1") -> list[int]:
    """``count`` distinct ports on ``host``, free now (UDP by default), that no other test of
    this session has been given (see :func:`worker_port_range`)."""
    return [_take(1, 1, kind, host) for _ in range(count)]


def free_port_block(count: int, step: int = 1, kind: int = socket.SOCK_DGRAM) -> int:
    """A base port such that base + step·i (i < count) are all free right now, and given to no
    other test of this session."""
    return _take(count, step, kind, "127.0.0.1")


@dataclass
class SimProcess:
    """A running simulator and the ports it uses."""

    proc: subprocess.Popen[str]
    vehicles: int
    companion_base: int
    gcs_bind: int
    gcs_target: int
    tcp_base: int | None
    args: list[str]
    output: list[str] = field(default_factory=list)
    drain: threading.Thread | None = None

    def stop(self, timeout_s: float = 10.0) -> str:
        """SIGTERM, wait, return everything it printed."""
        if self.proc.poll() is None:
            self.proc.terminate()
        if self.drain is not None:  # the drain thread owns stdout
            try:
                self.proc.wait(timeout=timeout_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
            self.drain.join(timeout=5)
            return "".join(self.output)
        try:
            out, _ = self.proc.communicate(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            out, _ = self.proc.communicate()
        self.output.append(out or "")
        return "".join(self.output)


def start_sim(
    *,
    vehicles: int = 2,
    speedup: float = 10.0,
    extra: Sequence[str] = (),
    link: str = "udp",
    zenoh: bool = False,
    ready_timeout_s: float = 20.0,
) -> SimProcess:
    """Start the simulator on free ports and wait for its ``ready`` line."""
    companion_base = free_port_block(vehicles)
    gcs_bind, gcs_target = free_ports(2)
    tcp_base = free_port_block(vehicles, 10, socket.SOCK_STREAM) if link == "tcp" else None
    args = [
        sys.executable,
        "-m",
        "vehicle_sim",
        "--vehicles",
        str(vehicles),
        "--link",
        link,
        "--companion-port",
        str(companion_base),
        "--companion-bind-port",
        "0",
        "--gcs-bind",
        f"127.0.0.1:{gcs_bind}",
        "--gcs-target",
        f"127.0.0.1:{gcs_target}",
    ]
    if link == "tcp":
        args += ["--tcp-port", str(tcp_base)]
    if "--lockstep" not in extra:
        args += ["--speedup", str(speedup)]
    if not zenoh:
        args.append("--no-zenoh")
    if "--start" not in extra:  # these tests arm and take off from the ground
        args += ["--start", "ground"]
    args += list(extra)
    proc = subprocess.Popen(
        args,
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        bufsize=1,
    )
    sim = SimProcess(proc, vehicles, companion_base, gcs_bind, gcs_target, tcp_base, args)
    deadline = time.monotonic() + ready_timeout_s
    assert proc.stdout is not None
    while time.monotonic() < deadline:
        line = proc.stdout.readline()
        if not line:
            break
        sim.output.append(line)
        if line.strip() == "ready":
            # Keep draining stdout so the pipe never fills and blocks the simulator.
            def drain() -> None:
                assert proc.stdout is not None
                for rest in proc.stdout:
                    sim.output.append(rest)

            sim.drain = threading.Thread(target=drain, daemon=True)
            sim.drain.start()
            return sim
    out = sim.stop()
    raise AssertionError(f"simulator did not become ready:\n{out}")


@contextlib.contextmanager
def running_sim(**kwargs: Any) -> Iterator[SimProcess]:
    """Context manager around :func:`start_sim`."""
    sim = start_sim(**kwargs)
    try:
        yield sim
    finally:
        sim.stop()


class Client:
    """A pymavlink connection with sim-time-aware waits.

    Sim time is the largest ``time_boot_ms`` seen (per sysid); every wait is bounded by a wall
    timeout and a sim timeout.
    """

    def __init__(self, url: str, *, source_system: int, source_component: int, **kw: Any):
        self.conn = mavutil.mavlink_connection(
            url, source_system=source_system, source_component=source_component, **kw
        )
        self.sim_ms: dict[int, int] = {}
        self.log: list[Any] = []

    @property
    def mav(self) -> Any:
        return self.conn.mav

    def sim_s(self, sysid: int) -> float:
        return self.sim_ms.get(sysid, 0) / 1000.0

    def _note(self, msg: Any) -> None:
        t = getattr(msg, "time_boot_ms", None)
        if t is not None:
            sysid = msg.get_srcSystem()
            self.sim_ms[sysid] = max(self.sim_ms.get(sysid, 0), int(t))

    def recv(self, timeout_s: float = 0.1) -> Any:
        msg = self.conn.recv_match(blocking=True, timeout=timeout_s)
        if msg is not None and msg.get_type() != "BAD_DATA":
            self._note(msg)
            return msg
        return None

    def wait(
        self,
        predicate: Callable[[Any], bool],
        *,
        sysid: int = 1,
        wall_s: float = 10.0,
        sim_s: float = 30.0,
        what: str = "message",
    ) -> Any:
        """First message with ``predicate(msg)``; fails after ``wall_s`` wall or ``sim_s`` sim."""
        wall_deadline = time.monotonic() + wall_s
        sim_start = self.sim_s(sysid) if sysid in self.sim_ms else None
        while time.monotonic() < wall_deadline:
            msg = self.recv(0.05)
            if msg is not None and predicate(msg):
                return msg
            if sim_start is None:
                sim_start = self.sim_s(sysid) if sysid in self.sim_ms else None
            elif self.sim_s(sysid) - sim_start > sim_s:
                raise AssertionError(f"no {what} within {sim_s} s of sim time")
        raise AssertionError(f"no {what} within {wall_s} s of wall time")

    def wait_type(
        self, mtype: str, *, sysid: int = 1, cond: Callable[[Any], bool] | None = None, **kw: Any
    ) -> Any:
        return self.wait(
            lambda m: (
                m.get_type() == mtype and m.get_srcSystem() == sysid and (cond is None or cond(m))
            ),
            sysid=sysid,
            what=mtype,
            **kw,
        )

    def collect(self, *, sysid: int, sim_s: float, wall_s: float = 10.0) -> list[Any]:
        """All messages from ``sysid`` during ``sim_s`` of its sim time."""
        self.wait_type("ATTITUDE", sysid=sysid, wall_s=wall_s)
        start = self.sim_s(sysid)
        out: list[Any] = []
        deadline = time.monotonic() + wall_s
        while time.monotonic() < deadline:
            msg = self.recv(0.05)
            if msg is not None and msg.get_srcSystem() == sysid:
                out.append(msg)
            if self.sim_s(sysid) - start >= sim_s:
                return out
        raise AssertionError(f"sim time did not advance {sim_s} s within {wall_s} s wall")

    def command(self, sysid: int, command: int, *params: float, wall_s: float = 5.0) -> Any:
        """COMMAND_LONG to (sysid, 1), returns its COMMAND_ACK."""
        p = list(params) + [0.0] * (7 - len(params))
        self.mav.command_long_send(sysid, 1, command, 0, *p)
        return self.wait_type(
            "COMMAND_ACK", sysid=sysid, cond=lambda m: m.command == command, wall_s=wall_s
        )

    def drain(self, wall_s: float = 0.2) -> None:
        deadline = time.monotonic() + wall_s
        while time.monotonic() < deadline:
            self.recv(0.02)

    def close(self) -> None:
        self.conn.close()


def gcs_client(sim: SimProcess) -> Client:
    return Client(
        f"udpin:127.0.0.1:{sim.gcs_target}", source_system=GCS_SYSID, source_component=GCS_COMPID
    )


def companion_client(sim: SimProcess, index: int) -> Client:
    return Client(
        f"udpin:127.0.0.1:{sim.companion_base + index}",
        source_system=index + 1,
        source_component=COMPANION_COMPID,
    )
