"""Three companions fly three real autopilots (ArduCopter SITL, PX4 SIH) end to end.

One fleet per stack, in a private network namespace (``make test-autopilots``), goes through:

1. **Tracking.** From the ground: every companion arms, takes off, engages; over [50, 200] s of
   engagement time the RMSE is inside the band of ``batch --vehicle-model multirotor`` with the
   same target model over 20 seeds (5th–95th percentile widened by 25 %), every true vessel is
   inside the circles ≥ 95 % of the time, phase error ≤ 10°, no setpoint is sent outside GUIDED /
   OFFBOARD (PX4: except the streaming PX4 requires before it accepts OFFBOARD), and no vehicle
   leaves the geofence.
2. **A pilot's mode switch** (LOITER / POSCTL, sent by the test on the vehicle's GCS link): that
   companion's setpoints stop within 0.5 s of the HEARTBEAT that shows it; the vehicle stays in
   the pilot's mode (the companion does not take it back); ``track start`` resumes.
3. **SIGKILL of a companion:** the stack's own failsafe acts (ArduCopter stops after
   GUID_TIMEOUT, PX4 leaves OFFBOARD), the other two re-slot; restarted, it rejoins and the
   fleet is back to three slots.
4. **Autopilot restart:** the companion reconnects, does not command the vehicle by itself, and
   engages again only when told (``track start``).

Fleet time runs at ``SPEEDUPS[stack]`` × the wall clock (the companions' host clock); waits are wall
deadlines on conditions.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import signal
import socket
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import autopilot_kit as kit
import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "integration"))
from companion_testkit import Proc, StatusWatcher, _spawn
from sim_testkit import free_port_block

from estimator.core.frames import DEFAULT_ORIGIN
from estimator.core.reference_path import phase_slots
from estimator.core.scenario import paper_scenario
from estimator.peer_bus import ZenohOptions
from gcs.autopilots import AutopilotBuild, AutopilotFleet, plan_fleet
from gcs.batch import BatchConfig, run_batch
from gcs.metrics import compute_run_metrics
from gcs.records import load_run_records, run_data_from_records

pytestmark = [pytest.mark.autopilot, pytest.mark.timeout(1500)]

N = 3
#: Fleet seconds per wall second. PX4 fails over after COM_OF_LOSS_T = 0.5 wall seconds without
#: offboard setpoints at any speedup (its rcS scales it): at 1× a busy machine's stalls stay clear.
SPEEDUPS = {"arducopter": 2.0, "px4": 1.0}
DT = 0.1
TRACK_S = 200.0  # fleet seconds of tracking before the disturbances
ENGAGE_WALL_S = 240.0
COPTER_GUIDED, COPTER_LOITER = 4, 5
PX4_OFFBOARD, PX4_POSCTL = 6, 3
FENCE_RADIUS_M, FENCE_FLOOR_M, FENCE_CEILING_M = 1000.0, 10.0, 120.0


def _scenario() -> Any:
    sc = paper_scenario("spread", trackers=N)
    return dataclasses.replace(sc, filter=dataclasses.replace(sc.filter, target_model="surface"))


@pytest.fixture(scope="module")
def batch_band() -> tuple[float, float]:
    """RMSE [50, 200] s band of the in-process multirotor batch (20 seeds), widened by 25 %."""
    (run,), _wall = run_batch([BatchConfig(scenario=_scenario(), seeds=20,
                                           vehicle_model="multirotor")])  # fmt: skip
    rmse = compute_run_metrics(run)["position_rmse_m"]
    p05, p95 = float(rmse["t50_200_p05"]), float(rmse["t50_200_p95"])
    return p05 / 1.25, p95 * 1.25


class _RecordTail:
    """An append-only JSONL file's lines, parsed once each: :meth:`read` adds the complete
    lines written since the last call (a half-written last line waits for the next)."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.offset = 0
        self.rows: list[dict[str, Any]] = []

    def read(self) -> list[dict[str, Any]]:
        try:
            with self.path.open("rb") as f:
                f.seek(self.offset)
                chunk = f.read()
        except FileNotFoundError:
            return self.rows
        end = chunk.rfind(b"\n") + 1
        for line in chunk[:end].splitlines():
            if line.strip():
                self.rows.append(json.loads(line))
        self.offset += end
        return self.rows


@dataclasses.dataclass
class RealFleet:
    """Autopilots, the targets-only simulator, companions and the test's Zenoh watcher."""

    stack: str
    speedup: float
    directory: Path
    autopilots: AutopilotFleet
    hub: str
    zenoh_base: int
    sim: Proc | None = None
    companions: dict[int, Proc] = dataclasses.field(default_factory=dict)
    watcher: StatusWatcher | None = None
    tails: dict[int, _RecordTail] = dataclasses.field(default_factory=dict)

    def start_companion(self, sysid: int, tag: str = "") -> Proc:
        argv = [
            sys.executable, "-m", "estimator", "--sysid", str(sysid), "--trackers", str(N),
            "--mavlink", self.autopilots.companion_url(sysid - 1), "--autostart",
            "--speedup", repr(self.speedup), "--record", str(self.directory),
            "--zenoh-listen", f"tcp/127.0.0.1:{self.zenoh_base + sysid}",
            "--zenoh-connect", self.hub,
        ]  # fmt: skip
        proc = _spawn(f"companion-{sysid}", argv, self.directory / f"companion-{sysid}{tag}.log")
        self.companions[sysid] = proc
        return proc

    def status(self, sysid: int) -> dict[str, Any]:
        assert self.watcher is not None
        return self.watcher.latest(sysid)

    def records(self, sysid: int) -> list[dict[str, Any]]:
        """Every record line of companion ``sysid`` so far (read incrementally: the files grow
        to tens of MB, and re-parsing them at every poll starves the test's own threads)."""
        if sysid not in self.tails:
            self.tails[sysid] = _RecordTail(self.directory / f"companion-{sysid}.jsonl")
        return self.tails[sysid].read()

    def fleet_t_to_unix(self, t_s: float, sysid: int = 1) -> float:
        epoch = self.status(sysid)["clock"]["epoch_unix_s"]
        return float(epoch) + t_s / self.speedup

    def logs(self) -> str:
        parts = []
        for proc in [self.sim, *self.companions.values()]:
            if proc is not None:
                parts.append(f"===== {proc.name}\n{proc.output()[-2500:]}")
        for i in range(N):
            parts.append(f"===== autopilot {i + 1}: {self.autopilots.last_line(i)}")
        return "\n".join(parts)


@contextlib.contextmanager
def _real_fleet(stack: str, build: AutopilotBuild, directory: Path) -> Iterator[RealFleet]:
    speedup = SPEEDUPS[stack]
    if stack == "px4":
        # The pilot of _pilot_switch puts the sticks down after handing back. PX4 counts that
        # as RC loss, in OFFBOARD too (Hold, then Return, within 1 s), unless COM_RCL_EXCEPT
        # bit 2 exempts Offboard: the usual setting for a companion-flown vehicle.
        build = dataclasses.replace(build, px4_params=(*build.px4_params, ("COM_RCL_EXCEPT", "4")))
    plan = plan_fleet(build, N, directory, DEFAULT_ORIGIN, speedup=speedup)
    zenoh = free_port_block(N + 1, 1, socket.SOCK_STREAM)  # the hub, then a port per companion
    with AutopilotFleet(plan) as autopilots:
        fleet = RealFleet(stack, speedup, directory, autopilots, f"tcp/127.0.0.1:{zenoh}", zenoh)
        try:
            autopilots.start()
            fleet.sim = _spawn("sim", [
                sys.executable, "-m", "vehicle_sim", "--targets-only", "--vehicles", str(N),
                "--record", str(directory), "--zenoh-listen", fleet.hub,
            ], directory / "sim.log")  # fmt: skip
            kit.wait_for(lambda: "ready" in fleet.sim.output(), 30, "targets-only simulator")
            # The watcher dials every companion as well as the hub: a link that drops (its lease
            # runs out while this busy process parses records) is dialled again, where a link
            # found by gossip alone would stay down while the hub's holds.
            endpoints = [fleet.hub, *(f"tcp/127.0.0.1:{zenoh + s}" for s in range(1, N + 1))]
            fleet.watcher = StatusWatcher(None, options=ZenohOptions(
                listen=("tcp/127.0.0.1:0",), connect=tuple(endpoints)))  # fmt: skip
            for sysid in range(1, N + 1):
                fleet.start_companion(sysid)
            yield fleet
        finally:
            for proc in fleet.companions.values():
                proc.stop(5)
            if fleet.sim is not None:
                fleet.sim.stop(10)
            if fleet.watcher is not None:
                fleet.watcher.close()


def _engaged(fleet: RealFleet, sysid: int) -> bool:
    return fleet.status(sysid).get("engagement") == "streaming"


def _in_offboard(stack: str, mode: int | None) -> bool:
    if mode is None:
        return False
    if stack == "px4":
        return (mode >> 16) & 0xFF == PX4_OFFBOARD
    return mode == COPTER_GUIDED


def _slots_spread(fleet: RealFleet, sysids: list[int]) -> bool:
    """Every listed companion sees exactly ``sysids`` live and flies its slot among them (π/2
    apart for two, 2π/N for more)."""
    expected = phase_slots(np.arange(len(sysids)), len(sysids))
    for rank, s in enumerate(sysids):
        body = fleet.status(s)
        if sorted(body.get("live", [])) != sysids or "slot_rad" not in body:
            return False
        if abs(float(body["slot_rad"]) - float(expected[rank])) > 1e-9:
            return False
    return True


def _engagement_report(fleet: RealFleet) -> str:
    """Each companion's engagement phase and reason, for a failure message."""
    parts = []
    for s in range(1, N + 1):
        body = fleet.status(s)
        parts.append(f"{s}: {body.get('engagement')} ({body.get('reason')})")
    return "; ".join(parts)


def _zenoh_report(fleet: RealFleet) -> str:
    """Who has a Zenoh transport to whom: the test's watcher, and each companion as its newest
    status says (and how old that is): for a failure that is the watcher's view, not the fleet's."""
    watcher = fleet.watcher
    assert watcher is not None
    linked = sorted(zid[:8] for zid, _ in watcher.bus.connected_sessions())
    parts = [f"watcher {watcher.bus.zid[:8]}: {linked}"]
    for s in range(1, N + 1):
        figures = fleet.status(s).get("zenoh") or {}
        zid = str(figures.get("zid", "?"))[:8]
        sessions = sorted(str(z)[:8] for z in figures.get("sessions", []))
        parts.append(f"companion {s} {zid} (status {_status_age(fleet, s)} old): {sessions}")
    return "; ".join(parts)


def _status_age(fleet: RealFleet, sysid: int) -> str:
    """How long ago the watcher heard companion ``sysid``'s newest status."""
    history = fleet.watcher.history(sysid)  # type: ignore[union-attr]
    return f"{time.monotonic() - history[-1][0]:.1f} s" if history else "never"


def _command(fleet: RealFleet, text: str, sysid: int) -> tuple[bool, str]:
    watcher = fleet.watcher
    assert watcher is not None
    try:
        return watcher.command(text, sysid)
    except AssertionError as exc:
        raise AssertionError(f"{exc}: {_zenoh_report(fleet)}") from None


def _slot_report(fleet: RealFleet, sysids: list[int]) -> str:
    """What each listed companion last said about membership, in its status (and how old that
    status is) and in its newest record: for a failure message."""
    keys = ("k", "engagement", "mode", "live", "members", "slot_rad")
    parts = []
    for s in sysids:
        age = _status_age(fleet, s)
        body = fleet.status(s)
        status = ", ".join(f"{key}={body.get(key)}" for key in keys)
        try:
            records = fleet.records(s)
        except (OSError, ValueError) as exc:  # a line half written: say so, keep the report
            records = [{"k": f"unreadable ({exc})"}]
        last = records[-1] if records else {}
        record = ", ".join(f"{key}={last.get(key)}" for key in ("k", "live", "members", "slot_rad"))
        parts.append(f"{s}: status ({age} old) {status}; record {record}")
    return "; ".join(parts) + "; " + _zenoh_report(fleet)


def _check_tracking(fleet: RealFleet, band: tuple[float, float]) -> dict[str, Any]:
    records = load_run_records(fleet.directory)
    sc = _scenario()
    run = run_data_from_records(
        records, dt_s=DT, u_min=sc.unicycle.u_min, u_max=sc.unicycle.u_max, case="spread",
        target_model="surface", vehicle_model="multirotor", initial_state="ground",
        align="engagement",
    )  # fmt: skip
    m = compute_run_metrics(run)
    rmse = m["position_rmse_m"]["t50_200"]
    assert band[0] <= rmse <= band[1], (rmse, band)
    assert m["targets_inside_fraction"] >= 0.95, m["targets_inside_fraction"]
    assert m["phase_error_deg"]["t50_200"] <= 10.0, m["phase_error_deg"]
    for s in range(1, N + 1):
        lines = [x for x in fleet.records(s) if x["setpoint"] and not x["setpoint"].get("hold")]
        assert lines, f"companion {s} never commanded"
        first_offboard = next(
            (i for i, x in enumerate(lines) if _in_offboard(fleet.stack, x["mode"])), None
        )
        assert first_offboard is not None, f"companion {s}: never in GUIDED/OFFBOARD"
        # PX4 accepts OFFBOARD only after a second of setpoints: those come first — the
        # companion asks 1.2 wall seconds after the first (SPEEDUP× that in fleet time), and the
        # answer and the HEARTBEAT that shows OFFBOARD take up to about 2 s more.
        allowed = first_offboard if fleet.stack == "px4" else 0
        assert allowed * DT <= 1.2 * fleet.speedup + 2.0, (s, allowed)
        outside = [x["k"] for x in lines[allowed:] if not _in_offboard(fleet.stack, x["mode"])]
        # The step that sees the pilot's switch may still have sent one (the HEARTBEAT is
        # read at the step's start): none beyond that here, before any switch.
        assert not outside, f"companion {s}: setpoints outside GUIDED/OFFBOARD at k {outside[:5]}"
        streaming = [x for x in fleet.records(s) if x["engagement"] == "streaming"]
        pos = np.array([x["position_ned_m"] for x in streaming])
        heights = -pos[:, 2]
        assert heights.min() >= FENCE_FLOOR_M - 0.3, (s, heights.min())
        assert heights.max() <= FENCE_CEILING_M, (s, heights.max())
        assert np.hypot(pos[:, 0], pos[:, 1]).max() <= FENCE_RADIUS_M
    return m


class _Pilot:
    """A pilot's sticks, centred, on the vehicle's GCS link at 10 Hz (ArduCopter: RC override,
    PX4: MANUAL_CONTROL), so that LOITER / POSCTL hold the vehicle as a real pilot would.

    From a thread of its own: a transmitter does not pause while the test reads a record file
    or waits on a command. A gap of ArduCopter's RC_OVERRIDE_TIME (3 s) hands the throttle back
    to SITL's RC, which sits at 1000: LOITER then comes down, and a copter that lands in LOITER
    stays IN_AIR on the ground and refuses the companion's takeoff.
    """

    def __init__(self, gcs: kit.Link, stack: str, sysid: int) -> None:
        self.gcs, self.stack, self.sysid = gcs, stack, sysid
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=f"pilot-{sysid}", daemon=True)

    def __enter__(self) -> _Pilot:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(timeout=5.0)

    def _run(self) -> None:
        mav = self.gcs.conn.mav
        while not self._stop.is_set():
            with self.gcs.send_lock, contextlib.suppress(OSError):
                if self.stack == "arducopter":
                    mav.rc_channels_override_send(self.sysid, 1, 1500, 1500, 1500, 1500, 0, 0, 0, 0)
                else:
                    mav.manual_control_send(self.sysid, 0, 0, 500, 0, 0)
            self._stop.wait(0.1)


def _gcs_url(fleet: RealFleet, sysid: int) -> str:
    if fleet.stack == "arducopter":
        return fleet.autopilots.instance(sysid - 1).gcs_url
    return "udpin:127.0.0.1:14550"


def _pilot_switch(fleet: RealFleet, sysid: int) -> None:
    stack = fleet.stack
    pilot_mode = COPTER_LOITER if stack == "arducopter" else PX4_POSCTL
    with kit.Link(_gcs_url(fleet, sysid)) as gcs:
        gcs.wait_heartbeat(sysid, 30)
        assert _in_offboard(stack, int(gcs.heartbeats[sysid].custom_mode))
        with _Pilot(gcs, stack, sysid):
            switched_unix: float | None = None
            deadline = time.monotonic() + 20.0
            sent_s = -1.0
            while switched_unix is None:
                assert time.monotonic() < deadline, "the pilot's mode switch was not taken"
                if time.monotonic() - sent_s > 1.0:
                    sent_s = time.monotonic()
                    with gcs.send_lock:
                        gcs.conn.mav.command_long_send(
                            sysid, 1, 176, 0, 1, pilot_mode, 0, 0, 0, 0, 0
                        )
                gcs.heartbeats.pop(sysid, None)
                gcs.pump(0.02)
                hb = gcs.heartbeats.get(sysid)
                if hb is not None and not _in_offboard(stack, int(hb.custom_mode)):
                    switched_unix = time.time()

            def sees_pilot() -> bool:
                gcs.pump(0.05)
                return fleet.status(sysid).get("engagement") == "pilot"

            kit.wait_for(sees_pilot, 10, "the companion to see the pilot", poll_s=0.0)
            # It never takes the vehicle back by itself: the mode stays the pilot's for 5 s of
            # fleet time (control: above, the vehicle was in GUIDED/OFFBOARD under the companion).
            hold_until = time.monotonic() + 5.0 / fleet.speedup
            while time.monotonic() < hold_until:
                gcs.heartbeats.pop(sysid, None)
                gcs.pump(0.1)
                hb = gcs.heartbeats.get(sysid)
                if hb is not None:
                    assert not _in_offboard(stack, int(hb.custom_mode)), "the companion took over"
            commanded = [
                x for x in fleet.records(sysid) if x["setpoint"] and not x["setpoint"]["hold"]
            ]
            last_unix = fleet.fleet_t_to_unix(commanded[-1]["t_s"], sysid)
            assert last_unix <= switched_unix + 0.5, last_unix - switched_unix
            accepted, reason = _command(fleet, "track start", sysid)
            assert accepted, reason

            def tracking() -> bool:
                gcs.pump(0.05)
                body = fleet.status(sysid)
                return _engaged(fleet, sysid) and _in_offboard(stack, body.get("mode"))

            kit.wait_for(tracking, 60, "tracking again after track start", poll_s=0.0)
    # The sticks held the vehicle up while it was the pilot's (a lapse lets LOITER come down).
    heights = [-x["position_ned_m"][2] for x in fleet.records(sysid) if x["engagement"] == "pilot"]
    assert heights and min(heights) > 5.0, min(heights, default=None)
    # The pilot's sticks are down now (the link is closed): the vehicle stays the companion's
    # for 5 s, past ArduCopter's RC_OVERRIDE_TIME (3 s) and the 1 s in which PX4 took it back
    # for the RC loss before COM_RCL_EXCEPT was set (the control: the mode switch above shows
    # that a change of mode reaches the status).
    hold_until = time.monotonic() + 5.0
    while time.monotonic() < hold_until:
        body = fleet.status(sysid)
        assert _engaged(fleet, sysid) and _in_offboard(stack, body.get("mode")), body
        time.sleep(0.05)


def _kill_companion(fleet: RealFleet, sysid: int) -> None:
    stack = fleet.stack
    others = [s for s in range(1, N + 1) if s != sysid]
    with kit.Link(_gcs_url(fleet, sysid)) as gcs:
        fleet.companions[sysid].kill()
        try:
            kit.wait_for(lambda: _slots_spread(fleet, others), 10, "the others to re-slot")
        except AssertionError as exc:
            raise AssertionError(f"{exc}: {_slot_report(fleet, others)}") from None
        # The stack's failsafe: ArduCopter stops after GUID_TIMEOUT (3 s), PX4 leaves OFFBOARD.
        speeds: list[float] = []

        def failsafe() -> bool:
            gcs.conn.mav.command_long_send(sysid, 1, 512, 0, 33, 0, 0, 0, 0, 0, 0)
            gcs.pump(0.1)
            hb = gcs.heartbeats.get(sysid)
            if stack == "px4":
                return hb is not None and not _in_offboard(stack, int(hb.custom_mode))
            msg = gcs.conn.messages.get("GLOBAL_POSITION_INT")
            if msg is not None and msg.get_srcSystem() == sysid:
                speeds.append(math.hypot(msg.vx, msg.vy) * 0.01)
            return len(speeds) > 5 and max(speeds[-5:]) < 0.5

        kit.wait_for(failsafe, 20, "the autopilot's own failsafe")
    fleet.start_companion(sysid, tag="-restarted")
    kit.wait_for(lambda: _slots_spread(fleet, list(range(1, N + 1))) and _engaged(fleet, sysid),
                 120, "the restarted companion to rejoin and track")  # fmt: skip


def _restart_autopilot(fleet: RealFleet, sysid: int) -> None:
    fleet.autopilots.kill(sysid - 1, sig=signal.SIGKILL)
    fleet.autopilots.restart(sysid - 1)
    kit.wait_for(lambda: fleet.status(sysid).get("engagement") == "idle"
                 and fleet.status(sysid).get("stack") is not None, 90,
                 "the companion to reconnect, idle")  # fmt: skip
    # Not commanding by itself: nothing is streamed for 10 s of fleet time. The steps are
    # chosen by k, not by line count: the record writer buffers up to 10 lines, so lines of
    # the steps before the reboot (still streaming) may reach the file after this point. A
    # rebooted autopilot's companion records only the steps it has inputs for: few lines.
    k_idle = int(fleet.status(sysid).get("k") or 0)
    time.sleep(10.0 / fleet.speedup)
    assert fleet.status(sysid).get("engagement") == "idle", fleet.status(sysid)
    kit.wait_for(lambda: any(x["k"] >= k_idle + 50 for x in fleet.records(sysid)), 30,
                 "the idle steps' records to be flushed")  # fmt: skip
    idle_lines = [x for x in fleet.records(sysid) if k_idle < x["k"] <= k_idle + 90]
    active = [x for x in idle_lines if x["setpoint"] and not x["setpoint"].get("hold")]
    assert not active, active[:3]
    assert all(x["engagement"] == "idle" for x in idle_lines), {x["engagement"] for x in idle_lines}
    # ...and it engages when told (the control case for the wait above).
    accepted, reason = _command(fleet, "track start", sysid)
    assert accepted, reason
    kit.wait_for(lambda: _engaged(fleet, sysid), 180, "re-engaged after track start")


@pytest.mark.parametrize("stack", kit.STACKS)
def test_three_companions_fly_a_real_stack(
    stack: str, request: pytest.FixtureRequest, tmp_path: Path, batch_band: tuple[float, float]
) -> None:
    build: AutopilotBuild = request.getfixturevalue(stack)
    with _real_fleet(stack, build, tmp_path) as fleet:
        try:
            try:
                kit.wait_for(lambda: all(_engaged(fleet, s) for s in range(1, N + 1)),
                             ENGAGE_WALL_S, "every companion to engage")  # fmt: skip
            except AssertionError as exc:
                raise AssertionError(f"{exc}: {_engagement_report(fleet)}") from None
            k0 = max(int(fleet.status(s)["k"]) for s in range(1, N + 1))
            kit.wait_for(
                lambda: min(int(fleet.status(s).get("k") or 0) for s in range(1, N + 1))
                >= k0 + TRACK_S / DT,
                TRACK_S / fleet.speedup * 3 + 60, f"{TRACK_S:g} s of tracking",
            )  # fmt: skip
            metrics = _check_tracking(fleet, batch_band)
            print(stack, "RMSE t50_200", metrics["position_rmse_m"]["t50_200"], "band", batch_band)
            _pilot_switch(fleet, 1)
            _kill_companion(fleet, 3)
            _restart_autopilot(fleet, 2)
        except AssertionError:
            print(fleet.logs())
            raise
