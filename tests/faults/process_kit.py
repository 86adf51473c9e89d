"""Faults made with real processes and signals: SIGKILL and restart, SIGSTOP/SIGCONT, a Zenoh
router to kill, a small tmpfs for a full disk, and checks on what the processes left behind.

Builds on :mod:`companion_testkit` (Fleet, StatusWatcher, run_data_from_records): nothing here
patches the code under test; every fault is something an operating system does to a process.
"""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "integration"))

from companion_testkit import (
    Fleet,
    Proc,
    StatusWatcher,
    _spawn,
    wait_for,
)
from sim_testkit import free_ports

from gcs.records import read_jsonl

__all__ = [
    "SIM_ARGS",
    "Fleet",
    "Proc",
    "RecordSnapshot",
    "RouterFleet",
    "StatusWatcher",
    "can_mount_tmpfs",
    "frozen",
    "kill",
    "record_count",
    "records",
    "restart_companion",
    "restart_sim",
    "setpoints",
    "small_tmpfs",
    "streaming",
    "wait_for",
    "wait_growth",
]

#: The arguments of a free-running fleet the fault tests fly (speedup 2: 20 steps a wall second).
SIM_ARGS = ("--speedup", "2", "--start", "airborne", "--case", "spread")


def records(path: Path) -> list[dict[str, Any]]:
    """Every record of a JSONL file; raises on any bad line but a torn last one (the reader's
    rule for a write cut short by a kill)."""
    return read_jsonl(path)


@dataclass(frozen=True)
class RecordSnapshot:
    """A record file's bytes at one moment (the whole lines only)."""

    path: Path
    data: bytes

    @classmethod
    def take(cls, path: Path) -> RecordSnapshot:
        data = path.read_bytes() if path.exists() else b""
        return cls(path, data[: data.rfind(b"\n") + 1])

    @property
    def lines(self) -> int:
        return self.data.count(b"\n")

    def kept_by(self, later: bytes) -> bool:
        """True if ``later`` starts with every whole line of this snapshot (appended, not
        truncated or rewritten)."""
        return later.startswith(self.data)


def kill(proc: Proc, sig: signal.Signals = signal.SIGKILL) -> None:
    """Send ``sig`` to the process; for SIGKILL, wait for it to be gone."""
    proc.popen.send_signal(sig)
    if sig == signal.SIGKILL:
        proc.popen.wait(timeout=10)


@contextlib.contextmanager
def frozen(proc: Proc) -> Iterator[None]:
    """SIGSTOP on entry, SIGCONT on exit (also when the test fails inside)."""
    proc.popen.send_signal(signal.SIGSTOP)
    try:
        yield
    finally:
        proc.popen.send_signal(signal.SIGCONT)


def setpoints(watcher: StatusWatcher, sysid: int) -> int:
    """Setpoints the companion says it has sent (its latest status; 0 before one)."""
    counters = watcher.latest(sysid).get("counters") or {}
    return int(counters.get("setpoints", 0))


def streaming(watcher: StatusWatcher, sysids: Sequence[int]) -> Callable[[], bool]:
    """A predicate: every companion's latest status says ``streaming``."""
    return lambda: all(watcher.latest(s).get("engagement") == "streaming" for s in sysids)


def wait_growth(
    reads: dict[int, Callable[[], int]], by: int, wall_s: float, what: str
) -> dict[int, int]:
    """Wait until every counter in ``reads`` has grown by ``by`` from now; the growth seen."""
    base = {s: read() for s, read in reads.items()}
    wait_for(lambda: all(read() - base[s] >= by for s, read in reads.items()), wall_s, what)
    return {s: read() - base[s] for s, read in reads.items()}


def record_count(path: Path) -> Callable[[], int]:
    """A counter: whole lines in a record file now (a process's output seen from outside)."""

    def read() -> int:
        try:
            return path.read_bytes().count(b"\n")
        except FileNotFoundError:
            return 0

    return read


def restart_companion(fleet: Fleet, sysid: int, extra: Sequence[str] = (), run: int = 2) -> Proc:
    """Start companion ``sysid`` again into the same record folder (log ``…-run<n>.log``)."""
    old = fleet.companions.get(sysid)
    if old is not None:
        fleet.stopped.append(old)
    return fleet.start_companion(sysid, extra, tag=f"-run{run}")


def restart_sim(fleet: Fleet, extra: Sequence[str] = (), run: int = 2) -> Proc:
    """Start the simulator again into the same folder and ports (the old log kept aside)."""
    old = fleet.sim
    if old is not None:
        kept = old.log.with_name(f"sim-run{run - 1}.log")
        old.log.rename(kept)
        old.log = kept
        fleet.stopped.append(old)
    return fleet.start_sim(extra)


@dataclass
class RouterFleet:
    """A router (``hullwatch-gcs router``), the simulator and companions as its Zenoh clients
    (as ``docker/compose.yaml`` runs them), built on a :class:`Fleet` for ports and records."""

    fleet: Fleet
    router_port: int
    router: Proc | None = None
    runs: int = 0

    @classmethod
    def allocate(cls, directory: Path, vehicles: int) -> RouterFleet:
        return cls(Fleet.allocate(directory, vehicles), free_ports(1, socket.SOCK_STREAM)[0])

    def endpoint(self) -> str:
        return f"tcp/127.0.0.1:{self.router_port}"

    def start_router(self) -> Proc:
        self.runs += 1
        if self.router is not None:
            self.fleet.stopped.append(self.router)
        args = [sys.executable, "-m", "gcs", "router", "--listen", self.endpoint()]
        proc = _spawn("router", args, self.fleet.directory / f"router-run{self.runs}.log")
        self.router = proc
        wait_for(lambda: "listening" in proc.output() or not proc.alive(), 30, "router ready")
        assert proc.alive(), proc.output()
        return proc

    def client(self) -> list[str]:
        return ["--zenoh-mode", "client", "--zenoh-connect", self.endpoint()]

    def start_sim(self, extra: Sequence[str] = ()) -> Proc:
        f = self.fleet
        gcs_bind, gcs_target = free_ports(2)
        args = [sys.executable, "-m", "vehicle_sim", "--vehicles", str(f.vehicles),
                "--companion-port", str(f.companion_base), "--companion-bind-port", "0",
                "--gcs-bind", f"127.0.0.1:{gcs_bind}", "--gcs-target", f"127.0.0.1:{gcs_target}",
                *self.client(), "--record", str(f.directory), *extra]  # fmt: skip
        f.sim = proc = _spawn("sim", args, f.directory / "sim.log")
        wait_for(lambda: "ready" in proc.output() or not proc.alive(), 30, "sim ready")
        assert proc.alive(), proc.output()
        return proc

    def start_companion(self, sysid: int, extra: Sequence[str] = ()) -> Proc:
        f = self.fleet
        args = [sys.executable, "-m", "estimator", "--sysid", str(sysid),
                "--mavlink", f.mavlink_url(sysid), *self.client(),
                "--record", str(f.directory), *extra]  # fmt: skip
        proc = _spawn(f"companion-{sysid}", args, f.directory / f"companion-{sysid}.log")
        f.companions[sysid] = proc
        return proc

    def stop_all(self) -> None:
        self.fleet.stop_all()
        if self.router is not None:
            self.router.stop(5)
        for proc in self.fleet.stopped:
            proc.stop(5)

    def logs(self) -> str:
        router = "" if self.router is None else f"===== router\n{self.router.output()[-2000:]}\n"
        return router + self.fleet.logs()


@contextlib.contextmanager
def small_tmpfs(where: Path, size: str = "1m") -> Iterator[Path]:
    """A ``size`` tmpfs mounted at ``where`` (root only), unmounted on exit."""
    where.mkdir(parents=True, exist_ok=True)
    subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(where)], check=True)
    try:
        yield where
    finally:
        for _ in range(50):  # a process just killed may still hold a file for a moment
            if subprocess.run(["umount", str(where)], check=False).returncode == 0:
                break
            time.sleep(0.1)
        else:
            subprocess.run(["umount", "-l", str(where)], check=False)


def can_mount_tmpfs() -> bool:
    """True where a tmpfs can be mounted (root on Linux, and a kernel that lets us: tried)."""
    if not sys.platform.startswith("linux") or os.geteuid() != 0:
        return False
    with tempfile.TemporaryDirectory(prefix="tmpfs-probe-") as tmp:
        probe = ["mount", "-t", "tmpfs", "-o", "size=64k", "tmpfs", tmp]
        if subprocess.run(probe, check=False, capture_output=True).returncode != 0:
            return False
        subprocess.run(["umount", tmp], check=False)
    return True
