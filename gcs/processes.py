"""Child processes of the launcher: started in their own session, logs in the run folder,
stopped in order (SIGTERM, a bounded wait, SIGKILL)."""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from types import FrameType
from typing import IO

__all__ = ["Child", "Launcher", "StopFlag", "wait_ready"]

STOP_WAIT_S = 10.0  # per shutdown: SIGTERM, then SIGKILL after this


@dataclass
class Child:
    name: str
    popen: subprocess.Popen[bytes]
    log: Path | None
    essential: bool = True  # its death ends the run

    def alive(self) -> bool:
        return self.popen.poll() is None

    def last_line(self) -> str:
        if self.log is None:
            return ""
        try:
            lines = [x for x in self.log.read_text(errors="replace").splitlines() if x.strip()]
        except OSError:
            return ""
        return lines[-1].strip() if lines else ""

    def output(self) -> str:
        if self.log is None:
            return ""
        try:
            return self.log.read_text(errors="replace")
        except OSError:
            return ""


@dataclass
class Launcher:
    directory: Path
    children: list[Child] = field(default_factory=list)
    _logs: list[IO[bytes]] = field(default_factory=list)

    def spawn(
        self, name: str, argv: Sequence[str], *, to_terminal: bool = False, essential: bool = True
    ) -> Child:
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        log: Path | None = None
        if to_terminal:
            out: int | IO[bytes] | None = None
        else:
            log = self.directory / f"{name}.log"
            handle = log.open("wb")
            self._logs.append(handle)
            out = handle
        popen = subprocess.Popen(
            list(argv),
            stdin=subprocess.DEVNULL,
            stdout=out,
            stderr=subprocess.STDOUT if out is not None else None,
            env=env,
            start_new_session=True,  # Ctrl-C reaches `up` only; `up` stops them in order
        )
        child = Child(name, popen, log, essential)
        self.children.append(child)
        return child

    def stop_all(self, wait_s: float = STOP_WAIT_S) -> dict[str, int | None]:
        """SIGTERM every child still running, wait up to ``wait_s`` for all, SIGKILL the rest."""
        for child in self.children:
            if child.alive():
                with contextlib.suppress(ProcessLookupError):
                    child.popen.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + wait_s
        for child in self.children:
            with contextlib.suppress(subprocess.TimeoutExpired):
                child.popen.wait(timeout=max(0.0, deadline - time.monotonic()))
        codes: dict[str, int | None] = {}
        for child in self.children:
            if child.alive():
                with contextlib.suppress(ProcessLookupError):
                    child.popen.kill()
                with contextlib.suppress(subprocess.TimeoutExpired):
                    child.popen.wait(timeout=5.0)
                codes[child.name] = None  # killed
            else:
                codes[child.name] = child.popen.returncode
        for handle in self._logs:
            with contextlib.suppress(OSError):
                handle.close()
        return codes


class StopFlag:
    def __init__(self) -> None:
        self.signal: int | None = None

    def __call__(self, signum: int, frame: FrameType | None) -> None:
        self.signal = signum


def wait_ready(children: Sequence[Child], stop: StopFlag, wall_s: float) -> Child | None:
    """Wait until each child printed ``ready``; return the first that died or timed out."""
    deadline = time.monotonic() + wall_s
    pending = list(children)
    while pending and stop.signal is None:
        for child in list(pending):
            if any(line.strip() == "ready" for line in child.output().splitlines()):
                pending.remove(child)
            elif not child.alive():
                return child
        if time.monotonic() > deadline:
            return pending[0] if pending else None
        time.sleep(0.05)
    return None
