"""Helpers for the companion's end-to-end tests: start ``python -m vehicle_sim`` and
``python -m estimator`` processes on free loopback ports (Zenoh peer mode, no router), wait with
wall-clock bounds, stop everything, and turn the run's records into a :class:`gcs.metrics.RunData`
that the batch runner's metrics accept."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(Path(__file__).resolve().parent))

from sim_testkit import free_port_block, free_ports  # noqa: E402

from estimator.core.scenario import Scenario  # noqa: E402
from estimator.peer_bus import PeerBus, ZenohOptions  # noqa: E402
from estimator.wire import (  # noqa: E402
    StatusMessage,
    WireError,
    decode,
    decode_reply,
    encode_command,
    key_all,
    key_cmd,
)
from gcs.metrics import RunData  # noqa: E402


@dataclass
class Proc:
    """A started process with its log file."""

    name: str
    popen: subprocess.Popen[bytes]
    log: Path

    def output(self) -> str:
        try:
            return self.log.read_text(errors="replace")
        except OSError:
            return ""

    def alive(self) -> bool:
        return self.popen.poll() is None

    def stop(self, timeout_s: float = 10.0) -> int | None:
        """SIGTERM, wait, SIGKILL if needed; returns the exit code."""
        if self.popen.poll() is None:
            self.popen.send_signal(signal.SIGTERM)
            try:
                self.popen.wait(timeout=timeout_s)
            except subprocess.TimeoutExpired:
                self.popen.kill()
                self.popen.wait(timeout=timeout_s)
        return self.popen.returncode

    def kill(self) -> None:
        if self.popen.poll() is None:
            self.popen.kill()
            self.popen.wait(timeout=10)


def spawn(name: str, args: list[str], log: Path) -> Proc:
    """Start ``args`` (its own session, output to ``log``) from the repository root."""
    return _spawn(name, args, log)


def _spawn(name: str, args: list[str], log: Path) -> Proc:
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    with log.open("wb") as out:
        popen = subprocess.Popen(
            args, cwd=REPO, stdout=out, stderr=subprocess.STDOUT, env=env, start_new_session=True
        )
    return Proc(name, popen, log)


def wait_for(predicate: Callable[[], bool], wall_s: float, what: str) -> None:
    """Poll ``predicate`` every 50 ms; fail after ``wall_s`` wall seconds."""
    deadline = time.monotonic() + wall_s
    while time.monotonic() < deadline:
        if predicate():
            return
        time.sleep(0.05)
    raise AssertionError(f"timed out after {wall_s} s waiting for {what}")


@dataclass
class Fleet:
    """A simulator and its companions on free ports."""

    directory: Path
    vehicles: int
    zenoh_port: int
    companion_base: int
    companion_zenoh_base: int
    tcp_base: int | None = None
    gcs_bind: int | None = None
    gcs_target: int | None = None  # where the simulator sends its GCS stream
    sim: Proc | None = None
    companions: dict[int, Proc] = field(default_factory=dict)
    stopped: list[Proc] = field(default_factory=list)

    @classmethod
    def allocate(cls, directory: Path, vehicles: int, *, tcp: bool = False) -> Fleet:
        directory.mkdir(parents=True, exist_ok=True)
        return cls(
            directory=directory,
            vehicles=vehicles,
            zenoh_port=free_ports(1, socket.SOCK_STREAM)[0],
            companion_base=free_port_block(vehicles),
            companion_zenoh_base=free_port_block(vehicles, 1, socket.SOCK_STREAM),
            tcp_base=free_port_block(vehicles, 10, socket.SOCK_STREAM) if tcp else None,
        )

    def hub(self) -> str:
        return f"tcp/127.0.0.1:{self.zenoh_port}"

    def start_sim(self, extra: Sequence[str] = ()) -> Proc:
        gcs_bind, gcs_target = free_ports(2)
        self.gcs_bind, self.gcs_target = gcs_bind, gcs_target
        args = [
            sys.executable,
            "-m",
            "vehicle_sim",
            "--vehicles",
            str(self.vehicles),
            "--companion-port",
            str(self.companion_base),
            "--companion-bind-port",
            "0",
            "--gcs-bind",
            f"127.0.0.1:{gcs_bind}",
            "--gcs-target",
            f"127.0.0.1:{gcs_target}",
            "--zenoh-listen",
            self.hub(),
            "--record",
            str(self.directory),
        ]
        if self.tcp_base is not None:
            args += ["--link", "tcp", "--tcp-port", str(self.tcp_base)]
        if "--start" not in extra:  # these tests fly from the ground (arm, take off)
            args += ["--start", "ground"]
        args += list(extra)
        self.sim = _spawn("sim", args, self.directory / "sim.log")
        wait_for(lambda: "ready" in self.sim.output() or not self.sim.alive(), 30, "sim ready")
        assert self.sim.alive(), self.sim.output()
        return self.sim

    def mavlink_url(self, sysid: int) -> str:
        if self.tcp_base is not None:
            return f"tcp:127.0.0.1:{self.tcp_base + 10 * (sysid - 1)}"
        return f"udpin:127.0.0.1:{self.companion_base + sysid - 1}"

    def zenoh_arguments(self, sysid: int) -> list[str]:
        """The companion's Zenoh endpoints (a subclass routes them through relays)."""
        return [
            "--zenoh-listen",
            f"tcp/127.0.0.1:{self.companion_zenoh_base + sysid - 1}",
            "--zenoh-connect",
            self.hub(),
        ]

    def start_companion(self, sysid: int, extra: Sequence[str] = (), tag: str = "") -> Proc:
        args = [
            sys.executable,
            "-m",
            "estimator",
            "--sysid",
            str(sysid),
            "--mavlink",
            self.mavlink_url(sysid),
            *self.zenoh_arguments(sysid),
            "--record",
            str(self.directory),
            *extra,
        ]
        proc = _spawn(f"companion-{sysid}", args, self.directory / f"companion-{sysid}{tag}.log")
        self.companions[sysid] = proc
        return proc

    def sim_done(self) -> bool:
        return self.sim is not None and not self.sim.alive()

    def stop_all(self) -> None:
        for proc in [*self.companions.values(), *self.stopped]:
            proc.stop(5)
        if self.sim is not None:
            self.sim.stop(10)

    def logs(self) -> str:
        parts = []
        for proc in [self.sim, *self.companions.values(), *self.stopped]:
            if proc is not None:
                parts.append(f"===== {proc.name}\n{proc.output()[-3000:]}")
        return "\n".join(parts)


def read_jsonl(path: Path) -> list[dict[str, Any]]:
    lines = []
    for line in path.read_text().splitlines():
        if line.strip():
            lines.append(json.loads(line))
    return lines


def run_data_from_records(directory: Path, scenario: Scenario, sysids: Sequence[int]) -> RunData:
    """A one-seed RunData from ``truth.jsonl`` and ``companion-<sysid>.jsonl``, on the steps
    every file has (aligned on fleet time, k = round(t/Δt))."""
    dt = scenario.dt_s
    truth = {round(r["t_s"] / dt): r for r in read_jsonl(directory / "truth.jsonl")}
    companions = []
    for s in sysids:
        recs: dict[int, dict[str, Any]] = {}
        for r in read_jsonl(directory / f"companion-{s}.jsonl"):
            recs[int(r["k"])] = r  # a restarted companion's later line wins
        companions.append(recs)
    ks = sorted(set(truth).intersection(*[set(c) for c in companions]))
    assert ks, "no common steps in the records"
    T, N, M = len(ks), len(sysids), len(scenario.vessels)

    def arr(f: Callable[[dict[str, Any]], Any], shape: tuple[int, ...]) -> np.ndarray:
        out = np.empty((1, T, N, *shape))
        for ti, k in enumerate(ks):
            for ni, c in enumerate(companions):
                out[0, ti, ni] = f(c[k])
        return out

    tp = np.array([[t["position_ned_m"] for t in truth[k]["targets"]] for k in ks])[None]
    tv = np.array([[t["velocity_ned_mps"] for t in truth[k]["targets"]] for k in ks])[None]
    u_min = np.asarray(scenario.unicycle.u_min, dtype=np.float64)
    return RunData(
        case=scenario.name,
        trackers=N,
        target_model=scenario.filter.target_model,
        vehicle_model="unicycle",
        initial_state="paper_safe",
        seeds=1,
        t_s=np.asarray(ks, dtype=np.float64) * dt,
        target_position_ned_m=tp,
        target_velocity_ned_mps=tv,
        tracker_position_ned_m=arr(lambda r: r["position_ned_m"], (3,)),
        tracker_attitude_rad=arr(lambda r: r["attitude_rad"], (3,)),
        control_u=np.clip(arr(lambda r: r["u"], (4,)), u_min, None),
        estimate_position_ned_m=arr(
            lambda r: [e["position_ned_m"] for e in r["estimates"]], (M, 3)
        ),
        estimate_velocity_ned_mps=arr(
            lambda r: [e["velocity_ned_mps"] for e in r["estimates"]], (M, 3)
        ),
        sigma_position_m=arr(lambda r: [e["sigma_position_m"] for e in r["estimates"]], (M,)),
        reference_point_ned_m=arr(lambda r: r["reference_point_ned_m"], (3,)),
        centre_ned_m=arr(lambda r: r["centre_ned_m"], (3,)),
        radius_m=_scalar(ks, companions, "radius_m"),
        gamma_rad=_scalar(ks, companions, "gamma_rad"),
        slot_rad=_scalar(ks, companions, "slot_rad"),
        u_min=u_min,
        u_max=np.asarray(scenario.unicycle.u_max, dtype=np.float64),
    )


def _scalar(ks: list[int], companions: list[dict[int, dict[str, Any]]], key: str) -> np.ndarray:
    return np.array([[c[k][key] for c in companions] for k in ks], dtype=np.float64)[None]


class StatusWatcher:
    """The test's own Zenoh peer: every companion's status history, and ``…/cmd`` queries.

    ``hub=True`` makes it the rendezvous the companions dial (a test without a simulator);
    ``options`` replaces both (e.g. a client of a router on another host; ``fleet`` may then be
    None); ``sysid`` is the companion that :meth:`latest`, :meth:`history` and :meth:`command`
    mean when they are not told.
    """

    def __init__(
        self,
        fleet: Fleet | None,
        *,
        hub: bool = False,
        sysid: int = 1,
        fleet_name: str = "default",
        options: ZenohOptions | None = None,
    ) -> None:
        if options is not None:
            pass
        elif fleet is None:
            raise ValueError("StatusWatcher needs a fleet or options")
        elif hub:
            options = ZenohOptions(listen=(fleet.hub(),))
        else:
            options = ZenohOptions(listen=("tcp/127.0.0.1:0",), connect=(fleet.hub(),))
        self.bus = PeerBus(options)
        self.sysid = sysid
        self.fleet_name = fleet_name
        self.lock = threading.Lock()
        self._history: dict[int, list[tuple[float, dict[str, Any]]]] = {}
        self.bus.subscribe(key_all(fleet_name, "status"), self._on_status)

    def _on_status(self, key: str, payload: bytes) -> None:
        try:
            msg = decode(payload, fleet=self.fleet_name, expected_type=StatusMessage)
        except WireError:
            return
        with self.lock:
            self._history.setdefault(msg.sender, []).append((time.monotonic(), dict(msg.body)))

    def history(self, sysid: int | None = None) -> list[tuple[float, dict[str, Any]]]:
        """(monotonic receive time, status body) of every status received, oldest first."""
        with self.lock:
            return list(self._history.get(self.sysid if sysid is None else sysid, []))

    def latest(self, sysid: int | None = None) -> dict[str, Any]:
        """The newest status body ({} before the first)."""
        with self.lock:
            items = self._history.get(self.sysid if sysid is None else sysid)
            return dict(items[-1][1]) if items else {}

    def wait_steps(self, steps: int, wall_s: float = 60.0, sysid: int | None = None) -> int:
        """Wait until the companion's step k has gone ``steps`` past its current one (a span of
        fleet time, however slowly a busy machine steps); the k reached."""
        wait_for(lambda: self.latest(sysid).get("k") is not None, wall_s, "a first step")
        target = int(self.latest(sysid)["k"]) + steps
        wait_for(lambda: int(self.latest(sysid).get("k", 0)) >= target, wall_s, f"k ≥ {target}")
        return int(self.latest(sysid)["k"])

    def wait_statuses(self, count: int, wall_s: float = 60.0, sysid: int | None = None) -> None:
        """Wait for ``count`` more statuses (one per 0.4 s of the companion's loop): proof that
        it kept running, for a companion that does not step."""
        target = len(self.history(sysid)) + count
        wait_for(lambda: len(self.history(sysid)) >= target, wall_s, f"{count} more statuses")

    def command(self, text: str, sysid: int | None = None) -> tuple[bool, str]:
        """Send ``text`` to the companion's queryable; (accepted, reason)."""
        key = key_cmd(self.fleet_name, self.sysid if sysid is None else sysid)
        # Asked again while unanswered (as hullwatch-gcs does): a query or its reply can be
        # lost on a loaded machine, and track start/stop are idempotent.
        deadline = time.monotonic() + 30.0
        replies = self.bus.query(key, encode_command(text), timeout_s=3.0)
        while not replies and time.monotonic() < deadline:
            time.sleep(0.2)  # no route answers at once: do not spin
            replies = self.bus.query(key, encode_command(text), timeout_s=3.0)
        assert replies, f"no reply to {text!r} within 30 s"
        reply = decode_reply(replies[0])
        return reply.accepted, reply.reason

    def close(self) -> None:
        self.bus.close()
