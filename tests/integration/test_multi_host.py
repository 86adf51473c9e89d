"""A fleet over three hosts: three network namespaces on one bridge, one Zenoh router each.

Host A runs the simulator and its router; host B companion 1; host C companions 2 and 3. Each
process is a Zenoh client of its own host's router (``python -m gcs router`` inside the
namespace); B's router dials A's, C's dials A's and B's. The simulator's MAVLink to each
companion is UDP across the bridge to the companion's address (``--host`` with one host per
vehicle). The test itself is a fourth host (a veth from its own namespace into the bridge),
a client of A's router that watches the companions' status.

One test, two fleets at once, both in lockstep with the same seed:

- a one-host baseline (peer mode on loopback, :class:`companion_testkit.Fleet`), 200 s;
- the three-host fleet: its RMSE over [50, 200] s must be within 10 % of the baseline's; then
  host C's router is SIGKILLed and started again. C's companions drop out of the live sets (the
  control: the outage is real) and must come back within ``RECONNECT_WALL_S``, the fleet must
  keep stepping (``POST_STEPS`` more steps, then the simulator is stopped), and the tracking
  after the restart must stay within the bounds explained at :data:`RESTART_RMSE_FACTOR`.

Needs root (CAP_NET_ADMIN and ``ip netns``); skipped with the reason otherwise. Every namespace,
link and process is removed in ``finally``; names carry a per-run token so parallel runs do not
clash.
"""

from __future__ import annotations

import ipaddress
import json
import os
import secrets
import shutil
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))

from companion_testkit import (
    Fleet,
    Proc,
    StatusWatcher,
    run_data_from_records,
    spawn,
    wait_for,
)

from estimator.core.scenario import paper_scenario
from estimator.peer_bus import ZenohOptions
from gcs.metrics import compute_run_metrics, rmse_series

pytestmark = [pytest.mark.integration, pytest.mark.timeout(180)]

SEED = 3
BASELINE_S = 200.0
#: The three-host run's --duration: a cap. The test stops the simulator ``POST_STEPS`` steps
#: after C's companions are back (how long the outage lasts in fleet time depends on the load:
#: the simulator steps on with companion 1 alone while C's router starts).
RUN_S = 600.0
POST_STEPS = 300
#: Host C's router is killed once companion 1 has stepped past this fleet time, so the
#: [50, 200] s window the baseline is compared on is complete before the outage.
KILL_AFTER_S = 201.0
RECONNECT_WALL_S = 30.0
ROUTER_PORT = 7447
COMPANION_PORT = 14540  # every host has its own port space: fixed ports are safe
#: Bound on the mean RMSE over [50, end] s relative to the baseline's [50, 200] s figure, on
#: the steps all three companions recorded: while C's companions are cut off they neither step
#: nor record, so the outage itself (companion 1 alone) is not in it. After the restart they
#: resume from their last estimate, predicted without ranges over the gap (200-500 steps here),
#: and re-converge. The 151 s before the kill are held to 10 % above; 1.5x over the ~180 s
#: then lets the ~30 s after the restart average up to about 4x the baseline (~24 m) while the
#: filters re-converge, and fails a fleet whose estimates drifted away (tens of metres and
#: growing). Measured: 1.02-1.09x.
RESTART_RMSE_FACTOR = 1.5
#: Bound on the RMSE over the last 20 s of the run: back to tracking, not only not diverged
#: (measured 1.2-1.4x, after outages of 190-520 steps).
FINAL_RMSE_FACTOR = 2.0
HOSTS = ("a", "b", "c")
SYSIDS = (1, 2, 3)
HOST_OF = {1: "b", 2: "c", 3: "c"}


def _netns_permitted() -> str | None:
    """None when this process may create network namespaces, else why not."""
    if shutil.which("ip") is None:
        return "the ip command (iproute2) is not installed"
    if os.geteuid() != 0:
        return "creating network namespaces needs root (CAP_NET_ADMIN)"
    probe = f"hwprobe{secrets.token_hex(3)}"
    made = subprocess.run(["ip", "netns", "add", probe], capture_output=True, text=True)
    if made.returncode != 0:
        return f"ip netns add is not permitted here: {made.stderr.strip()}"
    subprocess.run(["ip", "netns", "del", probe], capture_output=True)
    return None


def _ip(*args: str) -> None:
    done = subprocess.run(["ip", *args], capture_output=True, text=True)
    if done.returncode != 0:
        raise RuntimeError(f"ip {' '.join(args)}: {done.stderr.strip()}")


def _free_subnet() -> ipaddress.IPv4Network:
    """A random 10.x.y.0/24 that no interface or route of this namespace uses."""
    used = subprocess.run(["ip", "-4", "route"], capture_output=True, text=True).stdout
    used += subprocess.run(["ip", "-4", "addr"], capture_output=True, text=True).stdout
    for _ in range(100):
        net = ipaddress.IPv4Network(
            f"10.{secrets.randbelow(100) + 150}.{secrets.randbelow(256)}.0/24"
        )
        prefix = str(net.network_address).rsplit(".", 1)[0] + "."
        if prefix not in used:
            return net
    raise RuntimeError("no free 10.x.y.0/24")


@dataclass
class Hosts:
    """Namespaces ``<token>-{a,b,c}`` on a bridge in ``<token>-br``; the test's own namespace
    joins the bridge as the fourth host."""

    token: str = field(default_factory=lambda: f"hw{secrets.token_hex(3)}")
    subnet: ipaddress.IPv4Network = field(default_factory=_free_subnet)
    made: list[str] = field(default_factory=list)
    root_link: str = ""

    def ns(self, host: str) -> str:
        return f"{self.token}-{host}"

    def address(self, host: str) -> str:
        index = {"a": 1, "b": 2, "c": 3, "test": 9}[host]
        return str(self.subnet.network_address + index)

    def router(self, host: str) -> str:
        return f"tcp/{self.address(host)}:{ROUTER_PORT}"

    def create(self) -> None:
        bridge = self.ns("br")
        _ip("netns", "add", bridge)
        self.made.append(bridge)
        _ip("-n", bridge, "link", "add", "br0", "type", "bridge")
        _ip("-n", bridge, "link", "set", "br0", "up")
        for host in HOSTS:
            name = self.ns(host)
            _ip("netns", "add", name)
            self.made.append(name)
            _ip("-n", name, "link", "set", "lo", "up")
            _ip("-n", name, "link", "add", "eth0", "type", "veth", "peer", "name", f"v{host}",
                "netns", bridge)  # fmt: skip
            self._attach(bridge, f"v{host}")
            _ip("-n", name, "addr", "add", f"{self.address(host)}/24", "dev", "eth0")
            _ip("-n", name, "link", "set", "eth0", "up")
        # The test's namespace: a unique link name (this namespace is shared with other runs).
        self.root_link = f"{self.token}t"
        _ip("link", "add", self.root_link, "type", "veth", "peer", "name", "vtest", "netns", bridge)
        self._attach(bridge, "vtest")
        _ip("addr", "add", f"{self.address('test')}/24", "dev", self.root_link)
        _ip("link", "set", self.root_link, "up")

    @staticmethod
    def _attach(bridge: str, link: str) -> None:
        _ip("-n", bridge, "link", "set", link, "master", "br0")
        _ip("-n", bridge, "link", "set", link, "up")

    def spawn(self, host: str, name: str, args: list[str], log: Path) -> Proc:
        """Run ``python -m …`` inside ``host``'s namespace (``ip netns exec`` execs it, so the
        process id is the Python process's)."""
        return spawn(name, ["ip", "netns", "exec", self.ns(host), sys.executable, *args], log)

    def destroy(self) -> None:
        if self.root_link:
            subprocess.run(["ip", "link", "del", self.root_link], capture_output=True)
        for name in reversed(self.made):
            subprocess.run(["ip", "netns", "del", name], capture_output=True)
        self.made.clear()


@dataclass
class MultiHostFleet:
    hosts: Hosts
    directory: Path
    routers: dict[str, Proc] = field(default_factory=dict)
    sim: Proc | None = None
    companions: dict[int, Proc] = field(default_factory=dict)
    old: list[Proc] = field(default_factory=list)

    def start_routers(self, *hosts: str, tag: str = "") -> None:
        """Start these hosts' routers at once (each retries the routers it dials until they
        are up) and wait until every one listens."""
        for host in hosts:
            connect = {"a": (), "b": ("a",), "c": ("a", "b")}[host]
            args = ["-m", "gcs", "router", "--listen", self.hosts.router(host)]
            for other in connect:
                args += ["--connect", self.hosts.router(other)]
            log = self.directory / f"router-{host}{tag}.log"
            self.routers[host] = self.hosts.spawn(host, f"router-{host}", args, log)
        for host in hosts:
            proc = self.routers[host]
            wait_for(
                lambda p=proc: "listening" in p.output() or not p.alive(), 30, f"router {host}"
            )
            assert proc.alive(), proc.output()

    def client(self, host: str) -> list[str]:
        return ["--zenoh-mode", "client", "--zenoh-connect", self.hosts.router(host)]

    def start_companion(self, sysid: int) -> Proc:
        host = HOST_OF[sysid]
        args = [
            "-m", "estimator", "--sysid", str(sysid),
            "--mavlink", f"udpin:{self.hosts.address(host)}:{COMPANION_PORT + sysid - 1}",
            *self.client(host), "--record", str(self.directory), "--lockstep", "--autostart",
        ]  # fmt: skip
        proc = self.hosts.spawn(host, f"companion-{sysid}", args,
                                self.directory / f"companion-{sysid}.log")  # fmt: skip
        self.companions[sysid] = proc
        return proc

    def start_sim(self) -> Proc:
        hosts = ",".join(self.hosts.address(HOST_OF[s]) for s in SYSIDS)
        args = [
            "-m", "vehicle_sim", "--vehicles", "3", "--host", hosts,
            "--companion-port", str(COMPANION_PORT), "--companion-bind-port", "0",
            *self.client("a"), "--record", str(self.directory),
            "--lockstep", "--start", "airborne", "--case", "spread", "--duration", str(RUN_S),
            "--seed", str(SEED), "--lockstep-timeout", "5",
        ]  # fmt: skip
        self.sim = self.hosts.spawn("a", "sim", args, self.directory / "sim.log")
        return self.sim

    def procs(self) -> list[Proc]:
        return [*self.companions.values(), *([self.sim] if self.sim else []),
                *self.routers.values(), *self.old]  # fmt: skip

    def stop_all(self) -> None:
        for proc in self.procs():
            proc.stop(5)

    def logs(self) -> str:
        return "\n".join(f"===== {p.name}\n{p.output()[-2500:]}" for p in self.procs())


def _live(watcher: StatusWatcher, sysid: int) -> set[int]:
    return set(watcher.latest(sysid).get("live", []))


def _all_live(watcher: StatusWatcher, since: float) -> bool:
    """Every companion's newest status (received after ``since``) lists all three as live."""
    for s in SYSIDS:
        history = watcher.history(s)
        if (
            not history
            or history[-1][0] < since
            or set(history[-1][1].get("live", [])) != set(SYSIDS)
        ):
            return False
    return True


@pytest.fixture
def hosts() -> Iterator[Hosts]:
    reason = _netns_permitted()
    if reason is not None:
        pytest.skip(reason)
    made = Hosts()
    try:
        made.create()
        yield made
    finally:
        made.destroy()


def test_fleet_over_three_hosts_tracks_and_survives_a_router_restart(
    hosts: Hosts, tmp_path: Path
) -> None:
    scenario = paper_scenario("spread", 3, initial_state="paper_safe")
    baseline = Fleet.allocate(tmp_path / "one-host", 3)
    fleet = MultiHostFleet(hosts, tmp_path / "three-hosts")
    fleet.directory.mkdir()
    watcher: StatusWatcher | None = None
    try:
        # The one-host baseline runs beside the three-host fleet (lockstep: the load of one
        # does not change the numbers of the other).
        for sysid in SYSIDS:
            baseline.start_companion(sysid, ["--lockstep", "--autostart"])
        baseline.start_sim(
            ["--lockstep", "--start", "airborne", "--case", "spread", "--duration",
             str(BASELINE_S), "--seed", str(SEED), "--lockstep-timeout", "5"]
        )  # fmt: skip

        fleet.start_routers(*HOSTS)
        watcher = StatusWatcher(
            None, options=ZenohOptions(mode="client", connect=(hosts.router("a"),))
        )
        for sysid in SYSIDS:
            fleet.start_companion(sysid)
        fleet.start_sim()
        started = time.monotonic()
        wait_for(lambda: _all_live(watcher, started) or not fleet.sim.alive(), 60,
                 "all three companions live in each other's status")  # fmt: skip
        assert fleet.sim.alive(), fleet.logs()

        kill_k = round(KILL_AFTER_S / scenario.dt_s)
        wait_for(lambda: int(watcher.latest(1).get("k") or 0) >= kill_k, 120,
                 f"companion 1 past k = {kill_k}")  # fmt: skip
        assert _all_live(watcher, started), [watcher.latest(s).get("live") for s in SYSIDS]

        # SIGKILL host C's router and start it again at once: companions 2 and 3 lose the
        # fleet for as long as a router takes to start (the records show the gap).
        router_c = fleet.routers.pop("c")
        router_c.kill()
        fleet.old.append(router_c)
        killed = time.monotonic()
        k_outage = int(watcher.latest(1)["k"])
        fleet.start_routers("c", tag="-restarted")
        restarted = time.monotonic()
        k_restarted = int(watcher.latest(1)["k"])  # a status: at most this k ran before it
        wait_for(lambda: _all_live(watcher, restarted), RECONNECT_WALL_S,
                 "companions 2 and 3 back in every live set after the restart")  # fmt: skip
        reconnect_wall_s = time.monotonic() - restarted
        k_back = int(watcher.latest(1)["k"])
        k_end = k_back + POST_STEPS
        wait_for(lambda: min(int(watcher.latest(s).get("k") or 0) for s in SYSIDS) >= k_end, 120,
                 f"every companion past k = {k_end}")  # fmt: skip
        assert fleet.sim.stop(10) == 0, fleet.logs()
        wait_for(lambda: not baseline.sim.alive(), 120, "the baseline run to finish")
        for proc in [*baseline.companions.values(), *fleet.companions.values()]:
            assert proc.stop(10) == 0, fleet.logs()
    finally:
        if watcher is not None:
            watcher.close()
        baseline.stop_all()
        fleet.stop_all()

    base = compute_run_metrics(run_data_from_records(baseline.directory, scenario, SYSIDS))
    run = run_data_from_records(fleet.directory, scenario, SYSIDS)
    multi = compute_run_metrics(run)
    rmse_base = base["position_rmse_m"]["t50_200"]
    rmse_multi = multi["position_rmse_m"]["t50_200"]
    series = rmse_series(run)
    whole = float(np.mean(series[run.t_s >= 50.0]))
    final = float(np.mean(series[run.t_s >= run.t_s[-1] - 20.0]))
    records = {
        s: _records_after(fleet.directory / f"companion-{s}.jsonl", k_outage) for s in SYSIDS
    }
    alone = [int(r["k"]) for r in records[1] if r["live"] == [1]]
    after = {s: [r for r in records[s] if int(r["k"]) > max(alone, default=k_outage)]
             for s in SYSIDS}  # fmt: skip
    alone_rmse = _rmse_alone(fleet.directory, records[1], set(alone))
    figures = (
        f"RMSE[50,200] one host {rmse_base:.2f} m, three hosts {rmse_multi:.2f} m; "
        f"[50,{run.t_s[-1]:.0f}] {whole:.2f} m, last 20 s {final:.2f} m; killed at k {k_outage}, "
        f"{len(alone)} steps with companion 1 alone (its RMSE {alone_rmse:.2f} m), back by "
        f"k {k_back} (router up by k {k_restarted}; {reconnect_wall_s:.1f} s wall after it, "
        f"{restarted - killed:.1f} s to restart), "
        f"{min(len(r) for r in after.values())} steps after; "
        f"{len(run.t_s)} common steps"
    )
    print(figures)
    assert abs(rmse_multi - rmse_base) <= 0.10 * rmse_base, figures
    assert run.t_s[-1] >= k_end * scenario.dt_s - 0.2, figures  # it kept stepping
    assert whole <= RESTART_RMSE_FACTOR * rmse_base, figures
    assert final <= FINAL_RMSE_FACTOR * rmse_base, figures
    # The control: the outage was real. Companion 1 flew steps with only itself live, and
    # before router C was back companions 2 and 3 did not have it live in any of those steps
    # they recorded. Once C is back they may step again, seeing each other through it, before it
    # reaches host A, and may hear companion 1 a few steps before it hears them (under load:
    # k 2112–2122, with everyone back at k 2123).
    before_restart = {k for k in alone if k < k_restarted}
    assert len(before_restart) >= 5, figures
    # ... and companion 1 kept tracking on its own ranges meanwhile (a single tracker's
    # estimate is worse than the fused one, not lost).
    assert alone_rmse <= 3.0 * rmse_base, figures
    alone_k = set(alone)
    for s in (2, 3):
        during = [r for r in records[s] if int(r["k"]) in before_restart]
        assert not [r["k"] for r in during if 1 in r["live"]], (s, figures)
        outage = [r for r in records[s] if int(r["k"]) in alone_k]
        assert len(outage) < len(alone), (s, figures)  # cut off for part of the outage at least
    # After the restart every companion stepped on and fused all three peers' messages again.
    for s, recs in after.items():
        assert len(recs) >= POST_STEPS // 2, (s, len(recs), figures)
        assert all(len(r["fused"]) == 3 for r in recs[-50:]), (s, figures)


def _rmse_alone(directory: Path, records: list[dict[str, Any]], ks: set[int]) -> float:
    """RMSE of one companion's estimates against truth over steps ``ks`` [m]."""
    truth = {}
    for line in (directory / "truth.jsonl").read_text().splitlines():
        if line.strip():
            rec = json.loads(line)
            k = int(rec["k"])
            if k in ks:
                truth[k] = {t["id"]: t["position_ned_m"] for t in rec["targets"]}
    squared = [
        float(np.sum((np.asarray(e["position_ned_m"]) - truth[int(r["k"])][e["id"]]) ** 2))
        for r in records
        if int(r["k"]) in truth
        for e in r["estimates"]
    ]
    assert squared, "no step of the outage in truth.jsonl"
    return float(np.sqrt(np.mean(squared)))


def _records_after(path: Path, k: int) -> list[dict[str, Any]]:
    out = []
    for line in path.read_text().splitlines():
        if line.strip():
            rec = json.loads(line)
            if int(rec["k"]) > k:
                out.append(rec)
    return out
