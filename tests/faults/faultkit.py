"""Network-fault runs: a 3-UAV lockstep fleet (simulator + 3 companions, started by
``tests/integration/companion_testkit.py``) with relay processes (``relays.py``) inserted on its
MAVLink links or its companions' Zenoh links, and the run's metrics from the records.

Topologies (every relay is a real process on loopback sockets):

- MAVLink UDP: the simulator sends each vehicle's link to a relay port, the relay to the
  companion's ``udpin:`` port (and the companion's answers back).
- MAVLink TCP: the companion dials a relay port, the relay the simulator's TCP port.
- Zenoh: gossip scouting off (so nobody learns a bypass), companions dial the simulator (hub)
  directly and each other explicitly — through a lossy UDP relay (``udp/`` links), or, for one
  companion, through a TCP relay for its hub and peer links (a partition cuts it off whole).

A fault-free run of the same seed (no relay) is the baseline of a fault run.
"""

from __future__ import annotations

import json
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

_HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(_HERE.parent / "integration"))

from companion_testkit import (  # noqa: E402
    Fleet,
    Proc,
    read_jsonl,
    run_data_from_records,
    wait_for,
)
from sim_testkit import free_port_block  # noqa: E402

from estimator.core.scenario import Scenario, paper_scenario  # noqa: E402
from gcs.metrics import compute_run_metrics  # noqa: E402

RELAYS = _HERE / "relays.py"
SIMULATED_S = 200.0
SYSIDS = (1, 2, 3)

#: Zenoh peer-link loss: datagrams of at least this many bytes (DEKF messages) are dropped;
#: smaller ones (keep-alives, declarations) pass, or the sessions themselves flap (measured:
#: with every datagram at 30 %, links closed and re-opened ~10 times in a 200 s run).
DATA_MIN_BYTES = 200

#: Lockstep bounds of a fault run: how long a lost packet may hold a step (wall s). Loopback
#: datagrams arrive in well under a millisecond; a later one counts as lost (the fault only
#: gets harsher). The peer wait is longer than the pose wait unless peer messages are lost:
#: a companion waiting for its telemetry must not make its peers fuse without it.
SIM_LOCKSTEP = ("--lockstep-timeout", "5", "--lockstep-setpoint-wait", "0.01")
COMPANION_LOCKSTEP = ("--lockstep-pose-wait", "0.01", "--lockstep-peer-wait", "1")
LOSSY_PEERS = ("--lockstep-peer-wait", "0.05")

_NO_GOSSIP = "{ scouting: { gossip: { enabled: false } } }\n"


def scenario() -> Scenario:
    return paper_scenario("spread", 3, initial_state="paper_safe")


@dataclass
class Relay:
    """A running ``relays.py`` process and its counts file."""

    proc: Proc
    counts_path: Path

    def counts(self) -> dict[str, Any]:
        """The relay's latest counts (``{}`` before its first write)."""
        try:
            return dict(json.loads(self.counts_path.read_text()))
        except (OSError, ValueError):
            return {}

    def signal(self, signum: int) -> None:
        self.proc.popen.send_signal(signum)

    def partition(self) -> None:
        before = self.counts().get("partitions", 0)
        self.signal(signal.SIGUSR1)
        wait_for(lambda: self.counts().get("partitions", 0) > before, 10, "the partition")

    def heal(self) -> None:
        before = self.counts().get("heals", 0)
        self.signal(signal.SIGUSR2)
        wait_for(lambda: self.counts().get("heals", 0) > before, 10, "the heal")

    def stop(self) -> dict[str, Any]:
        """SIGTERM; the counts it wrote on exit."""
        code = self.proc.stop(10)
        assert code == 0, f"relay exited {code}:\n{self.proc.output()[-2000:]}"
        return self.counts()


def start_relay(
    directory: Path, name: str, kind: str, pairs: Sequence[tuple[int, int]], *options: str
) -> Relay:
    """Start ``relays.py kind`` on ``pairs`` (listen, target) and wait for its ``ready``."""
    counts = directory / f"relay-{name}.json"
    args = [sys.executable, str(RELAYS), kind, "--counts", str(counts), *options]
    for listen, target in pairs:
        args += ["--pair", f"{listen}:{target}"]
    log = directory / f"relay-{name}.log"
    with log.open("wb") as out:
        popen = subprocess.Popen(args, stdout=out, stderr=subprocess.STDOUT, start_new_session=True)
    proc = Proc(f"relay-{name}", popen, log)
    wait_for(lambda: "ready" in proc.output() or not proc.alive(), 20, f"relay {name} ready")
    assert proc.alive(), proc.output()
    return Relay(proc, counts)


@dataclass
class FaultFleet(Fleet):
    """A :class:`Fleet` whose links can go through relays.

    ``listen_base``: UDP, where the companions listen (the simulator sends to
    ``companion_base``, the relay's ports). ``tcp_relay_base``: TCP, where the companions dial.
    ``zenoh``: a companion's Zenoh arguments, replacing the testkit's (see :meth:`zenoh_arguments`).
    """

    listen_base: int | None = None
    tcp_relay_base: int | None = None
    zenoh: dict[int, list[str]] = field(default_factory=dict)
    relays: list[Relay] = field(default_factory=list)

    def mavlink_url(self, sysid: int) -> str:
        if self.tcp_base is not None and self.tcp_relay_base is not None:
            return f"tcp:127.0.0.1:{self.tcp_relay_base + sysid - 1}"
        if self.listen_base is not None:
            return f"udpin:127.0.0.1:{self.listen_base + sysid - 1}"
        return super().mavlink_url(sysid)

    def zenoh_arguments(self, sysid: int) -> list[str]:
        return self.zenoh.get(sysid) or super().zenoh_arguments(sysid)

    def no_gossip_config(self) -> Path:
        path = self.directory / "zenoh-no-gossip.json5"
        path.write_text(_NO_GOSSIP)
        return path

    def stop_all(self) -> None:
        super().stop_all()
        for relay in self.relays:
            relay.proc.stop(5)


@dataclass
class RunResult:
    """What a fault run left: its directory, processes' health and relay counts."""

    directory: Path
    metrics: dict[str, Any]
    relay_counts: dict[str, dict[str, Any]]
    crashes: list[str]
    records_lost: int
    missing_ks: list[int]  # steps missing from some companion's records
    sim_output: str
    companion_outputs: dict[int, str]
    wall_s: float

    @property
    def rmse_m(self) -> float:
        return float(self.metrics["position_rmse_m"]["t50_200"])

    def lost(self) -> int:
        """Datagrams / chunks the relays dropped (both directions, every link)."""
        return sum(int(c.get("total", {}).get("dropped", 0)) for c in self.relay_counts.values())


def _traceback_free(text: str) -> bool:
    return "Traceback" not in text


def allocate(directory: Path, *, link: str = "udp") -> FaultFleet:
    base = Fleet.allocate(directory, len(SYSIDS), tcp=link == "tcp")
    fields = {name: getattr(base, name) for name in base.__dataclass_fields__}
    return FaultFleet(**fields)


def mavlink_relay(fleet: FaultFleet, *options: str) -> Relay:
    """Insert one relay process on every MAVLink link (call before starting anything)."""
    n = len(SYSIDS)
    if fleet.tcp_base is not None:
        fleet.tcp_relay_base = free_port_block(n, 1, socket.SOCK_STREAM)
        pairs = [(fleet.tcp_relay_base + i, fleet.tcp_base + 10 * i) for i in range(n)]
        relay = start_relay(fleet.directory, "mavlink", "tcp", pairs, *options)
    else:
        fleet.listen_base = free_port_block(n)  # companions; companion_base = the relay's ports
        pairs = [(fleet.companion_base + i, fleet.listen_base + i) for i in range(n)]
        relay = start_relay(fleet.directory, "mavlink", "udp", pairs, *options)
    fleet.relays.append(relay)
    return relay


def zenoh_lossy_mesh(fleet: FaultFleet, *options: str) -> Relay:
    """Companions' peer links as ``udp/`` links through one lossy UDP relay (one relay port
    per companion); hub links direct. Gossip off everywhere."""
    n = len(SYSIDS)
    udp_listen = free_port_block(n)
    relay_ports = free_port_block(n)
    config = str(fleet.no_gossip_config())
    for i, s in enumerate(SYSIDS):
        args = ["--zenoh-config", config,
                "--zenoh-listen", f"tcp/127.0.0.1:{fleet.companion_zenoh_base + i}",
                "--zenoh-listen", f"udp/127.0.0.1:{udp_listen + i}",
                "--zenoh-connect", fleet.hub()]  # fmt: skip
        for j in range(i + 1, n):  # one dialler per pair
            args += ["--zenoh-connect", f"udp/127.0.0.1:{relay_ports + j}"]
        fleet.zenoh[s] = args
    pairs = [(relay_ports + i, udp_listen + i) for i in range(1, n)]  # nobody dials the first
    relay = start_relay(fleet.directory, "zenoh-udp", "udp", pairs, *options)
    fleet.relays.append(relay)
    return relay


def zenoh_not_transitive(fleet: FaultFleet) -> None:
    """Companions 2 and 3 dial companion 1 and the hub, never each other; gossip off, so
    nobody introduces them (Zenoh peers do not route for others): links that are not
    transitive, as radios in range of a middle vehicle but not of each other."""
    config = str(fleet.no_gossip_config())
    for i, s in enumerate(SYSIDS):
        args = ["--zenoh-config", config,
                "--zenoh-listen", f"tcp/127.0.0.1:{fleet.companion_zenoh_base + i}",
                "--zenoh-connect", fleet.hub()]  # fmt: skip
        if i > 0:
            args += ["--zenoh-connect", f"tcp/127.0.0.1:{fleet.companion_zenoh_base}"]
        fleet.zenoh[s] = args


def zenoh_isolatable(fleet: FaultFleet, sysid: int, *options: str) -> Relay:
    """Every Zenoh link of ``sysid`` (to the hub and to each peer) through one TCP relay
    process; the other companions dial each other and the hub directly. Gossip off."""
    config = str(fleet.no_gossip_config())
    hub_port = fleet.zenoh_port
    own_port = fleet.companion_zenoh_base + sysid - 1
    hub_relay, own_relay = (free_port_block(1, 1, socket.SOCK_STREAM) for _ in range(2))
    while own_relay == hub_relay:
        own_relay = free_port_block(1, 1, socket.SOCK_STREAM)
    for i, s in enumerate(SYSIDS):
        listen = f"tcp/127.0.0.1:{fleet.companion_zenoh_base + i}"
        args = ["--zenoh-config", config, "--zenoh-listen", listen]
        if s == sysid:
            args += ["--zenoh-connect", f"tcp/127.0.0.1:{hub_relay}"]
        else:
            args += ["--zenoh-connect", fleet.hub(),
                     "--zenoh-connect", f"tcp/127.0.0.1:{own_relay}"]  # fmt: skip
            for j, peer in enumerate(SYSIDS):
                if peer != sysid and j > i:
                    args += ["--zenoh-connect", f"tcp/127.0.0.1:{fleet.companion_zenoh_base + j}"]
        fleet.zenoh[s] = args
    relay = start_relay(fleet.directory, "zenoh-tcp", "tcp",
                        [(hub_relay, hub_port), (own_relay, own_port)], *options)  # fmt: skip
    fleet.relays.append(relay)
    return relay


def start_fleet(
    fleet: FaultFleet,
    *,
    seed: int,
    duration_s: float = SIMULATED_S,
    sim_extra: Sequence[str] = (),
    companion_extra: Sequence[str] = (),
    before_sim: Callable[[], None] | None = None,
) -> None:
    """Start 3 lockstep companions, then the simulator (airborne, spreading case)."""
    for s in SYSIDS:
        fleet.start_companion(s, ["--lockstep", "--autostart", *COMPANION_LOCKSTEP,
                                  *companion_extra])  # fmt: skip
    if before_sim is not None:
        before_sim()
    sim_args = ["--lockstep", "--start", "airborne", "--case", "spread",
                "--duration", f"{duration_s:g}", "--seed", str(seed), *SIM_LOCKSTEP]  # fmt: skip
    if fleet.zenoh:
        sim_args += ["--zenoh-config", str(fleet.no_gossip_config())]
    fleet.start_sim([*sim_args, *sim_extra])


def finish(fleet: FaultFleet, wall_s: float, started: float) -> RunResult:
    """Wait for the simulator's end, check every process, stop them, compute the metrics."""
    wait_for(fleet.sim_done, wall_s, "the lockstep run to finish")
    crashes = [p.name for p in fleet.companions.values() if not p.alive()]
    crashes += [r.proc.name for r in fleet.relays if not r.proc.alive()]
    if fleet.sim is not None and fleet.sim.popen.returncode != 0:
        crashes.append("sim")
    for proc in fleet.companions.values():
        if proc.stop(10) != 0 and proc.name not in crashes:
            crashes.append(proc.name)
    counts = {r.proc.name: r.stop() for r in fleet.relays}
    outputs = {s: p.output() for s, p in fleet.companions.items()}
    sim_output = fleet.sim.output() if fleet.sim is not None else ""
    crashes += [f"{n}: Traceback" for n, text in [("sim", sim_output), *outputs.items()]
                if not _traceback_free(text)]  # fmt: skip
    run = run_data_from_records(fleet.directory, scenario(), SYSIDS)
    expected = round(SIMULATED_S / scenario().dt_s)
    records_lost = 0
    missing: set[int] = set()
    for s in SYSIDS:
        ks = {int(r["k"]) for r in read_jsonl(fleet.directory / f"companion-{s}.jsonl")}
        gone = [k for k in range(expected) if k not in ks]
        records_lost += len(gone)
        missing.update(gone)
    return RunResult(
        directory=fleet.directory,
        metrics=compute_run_metrics(run),
        relay_counts=counts,
        crashes=crashes,
        records_lost=records_lost,
        missing_ks=sorted(missing),
        sim_output=sim_output,
        companion_outputs=outputs,
        wall_s=time.monotonic() - started,
    )


def run_fleet(
    directory: Path,
    *,
    seed: int,
    fault: str = "none",
    link: str = "udp",
    relay_options: Sequence[str] = (),
    wall_s: float = 300.0,
) -> RunResult:
    """One 200 s lockstep run; ``fault``: none, mavlink (a relay on every MAVLink link),
    zenoh-loss (the companions' peer links through a lossy UDP relay) or not-transitive
    (companions 2 and 3 linked only through companion 1)."""
    started = time.monotonic()
    fleet = allocate(directory, link=link)
    try:
        before: Callable[[], None] | None = None
        extra: Sequence[str] = ()
        if fault == "mavlink":
            mavlink_relay(fleet, "--seed", str(seed), *relay_options)
        elif fault == "zenoh-loss":
            relay = zenoh_lossy_mesh(fleet, "--seed", str(seed), *relay_options)
            before = lambda: wait_mesh(relay)  # noqa: E731
            extra = LOSSY_PEERS
        elif fault == "not-transitive":
            zenoh_not_transitive(fleet)
        elif fault != "none":
            raise ValueError(f"unknown fault {fault!r}")
        start_fleet(fleet, seed=seed, before_sim=before, companion_extra=extra)
        return finish(fleet, wall_s, started)
    finally:
        fleet.stop_all()


def wait_mesh(relay: Relay, wall_s: float = 60.0) -> None:
    """Every dialler of the lossy mesh got answers through the relay (link i+1 has i+1
    diallers): the peers' transports are open before step 0."""

    def answered() -> bool:
        links = relay.counts().get("links", {})
        wanted = sorted(links, key=lambda name: int(name.split("->")[0]))
        return bool(links) and all(
            links[name]["answered"] >= i + 1 for i, name in enumerate(wanted)
        )

    wait_for(answered, wall_s, "the peers' links through the relay")


def companion_counters(output: str) -> dict[str, int]:
    """The ``counters {...}`` of a companion's stop line ({} if it has none)."""
    for line in reversed(output.splitlines()):
        if "stopped at k =" in line and "counters " in line:
            text = line.split("counters ", 1)[1]
            try:
                value = json.loads(text.replace("'", '"'))
            except ValueError:
                return {}
            return {str(k): int(v) for k, v in value.items()}
    return {}


def sim_lockstep_counters(output: str) -> dict[str, int]:
    """The ``lockstep {...}`` counters of the simulator's stop line."""
    for line in reversed(output.splitlines()):
        if "stopped at t =" in line and "; lockstep " in line:
            try:
                value = json.loads(line.split("; lockstep ", 1)[1].replace("'", '"'))
            except ValueError:
                return {}
            return {str(k): int(v) for k, v in value.items()}
    return {}


def tail_records(path: Path, tail_bytes: int = 65536) -> list[dict[str, Any]]:
    """The complete record lines in the last ``tail_bytes`` of ``path``, oldest first."""
    try:
        with path.open("rb") as f:
            f.seek(0, 2)
            start = max(0, f.tell() - tail_bytes)
            f.seek(start)
            lines = f.read().split(b"\n")
    except OSError:
        return []
    lines = lines[:-1]  # the last one may be partial
    if start > 0:
        lines = lines[1:]  # the first one surely is
    out = []
    for line in lines:
        try:
            out.append(dict(json.loads(line)))
        except ValueError:
            continue
    return out


def last_k(path: Path) -> int:
    """k of the last complete record line (-1 before the first)."""
    tail = tail_records(path)
    return int(tail[-1]["k"]) if tail else -1


@dataclass
class PartitionRun:
    """A lockstep run in which one companion's Zenoh links were partitioned, then healed."""

    result: RunResult
    isolated: int
    partition_k: int  # the others' last recorded step when the partition began
    heal_k: int  # their last recorded step when it healed
    partition_wall_s: float  # monotonic times of the two signals
    heal_wall_s: float
    rejoin_seen_wall_s: float | None  # when a peer's record first showed the isolated one back


def run_partition(
    directory: Path,
    *,
    seed: int,
    isolated: int = 3,
    partition_at_s: float = 60.0,
    partition_s: float = 30.0,
    duration_s: float = 130.0,
    mode: str = "blackhole",
    wall_s: float = 300.0,
) -> PartitionRun:
    """Partition ``isolated`` at fleet time ``partition_at_s`` for ``partition_s`` of fleet
    time (measured on a peer's records), then heal; run to ``duration_s``."""
    started = time.monotonic()
    fleet = allocate(directory)
    observer = next(s for s in SYSIDS if s != isolated)
    records = directory / f"companion-{observer}.jsonl"
    dt = scenario().dt_s
    try:
        relay = zenoh_isolatable(fleet, isolated, "--partition-mode", mode)
        peers = len(SYSIDS) - 1  # the isolated one's hub link waits for the simulator

        def connected() -> None:
            wait_for(lambda: relay.counts().get("accepted", 0) >= peers, 60, "links via relay")

        start_fleet(fleet, seed=seed, duration_s=duration_s, before_sim=connected)
        wait_for(lambda: last_k(records) >= round(partition_at_s / dt), wall_s, "the partition")
        relay.partition()
        partition_wall = time.monotonic()
        partition_k = last_k(records)
        wait_for(lambda: last_k(records) >= partition_k + round(partition_s / dt), wall_s,
                 "the partition's end")  # fmt: skip
        relay.heal()
        heal_wall = time.monotonic()
        heal_k = last_k(records)
        rejoin_wall: float | None = None

        def back() -> bool:
            nonlocal rejoin_wall
            for r in tail_records(records):
                if r["k"] > heal_k and isolated in r["live"]:
                    rejoin_wall = time.monotonic()
                    return True
            return fleet.sim_done()

        wait_for(back, wall_s, "the isolated companion back in a peer's records")
        result = finish(fleet, wall_s, started)
        return PartitionRun(result, isolated, partition_k, heal_k, partition_wall, heal_wall,
                            rejoin_wall)  # fmt: skip
    finally:
        fleet.stop_all()
