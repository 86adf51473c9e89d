"""Benchmark of hullwatch-sim's loop (not a timed test).

1. N vehicles (default 50) at default stream rates, speedup 1, for ``--seconds`` of wall time:
   the loop period (median, p99), overruns, and the CPU used (% of one core) — next to
   ArduCopter SITL's ~11 % of a core per vehicle at real time.
2. The highest speedup a 3-vehicle simulator sustains: it runs unpaced (as fast as it can) and
   reports sim seconds per wall second, then checks that 80 % of it runs without overruns.

Run: ``.venv/bin/python benchmarks/bench_sim.py [--vehicles 50] [--seconds 20] [--zenoh]``.
Nobody listens on the target ports, as on a machine where only the simulator runs; add
``--zenoh`` to publish ranges and truth too (needs tcp/127.0.0.1:7460 free).
"""

from __future__ import annotations

import argparse
import os
import statistics
import threading
import time

import numpy as np

from estimator.core.scenario import paper_scenario
from estimator.peer_bus import ZenohOptions
from vehicle_sim.core.world import home_line_ned_m
from vehicle_sim.mavlink_endpoint import EndpointConfig
from vehicle_sim.runtime import SimOptions, Simulator


def make(vehicles: int, speedup: float, base: int, zenoh: bool) -> Simulator:
    scenario = paper_scenario("spread", trackers=vehicles)
    options = SimOptions(
        scenario=scenario,
        vehicles=vehicles,
        speedup=speedup,
        start="airborne",
        home_ned_m=home_line_ned_m(None, scenario.origin, vehicles),
        endpoint=EndpointConfig(
            vehicles=vehicles,
            companion_base_port=base,
            companion_bind_base_port=0,
            gcs_bind=("127.0.0.1", 0),
            gcs_target=("127.0.0.1", base - 10),
        ),
        zenoh=ZenohOptions(listen=("tcp/127.0.0.1:7460",)) if zenoh else None,
    )
    return Simulator(options)


def run_for(sim: Simulator, seconds: float) -> tuple[float, float]:
    """Run ``sim`` for ``seconds`` of wall time; returns (wall s, CPU s of this process)."""
    timer = threading.Timer(seconds, sim.stop_event.set)
    cpu0, wall0 = time.process_time(), time.perf_counter()
    timer.start()
    try:
        sim.run()
    finally:
        timer.cancel()
    return time.perf_counter() - wall0, time.process_time() - cpu0


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--vehicles", type=int, default=50)
    parser.add_argument("--seconds", type=float, default=20.0)
    parser.add_argument("--zenoh", action="store_true")
    args = parser.parse_args()
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})  # one core

    sim = make(args.vehicles, 1.0, 41000, args.zenoh)
    try:
        wall, cpu = run_for(sim, args.seconds)
        stats = sim.limiter.stats if sim.limiter else None
        sent = sim.endpoint.counters.get("sent", 0)
        t_sim = sim.world.t_s
    finally:
        sim.close()
    assert stats is not None
    periods = np.array(stats.periods_s) * 1000.0
    busy = np.array(stats.busy_s) * 1000.0
    print(f"{args.vehicles} vehicles, speedup 1, {wall:.1f} s wall, {t_sim:.1f} s sim")
    print(
        f"  loop period: median {statistics.median(periods):.2f} ms, "
        f"p99 {np.percentile(periods, 99):.2f} ms (target 100 ms); overruns {stats.overruns}"
    )
    print(
        f"  step work: median {statistics.median(busy):.2f} ms, "
        f"p99 {np.percentile(busy, 99):.2f} ms"
    )
    print(
        f"  CPU {100 * cpu / wall:.1f} % of one core = {100 * cpu / wall / args.vehicles:.2f} % "
        f"per vehicle (ArduCopter SITL: ~11 %); {sent / wall:.0f} MAVLink msgs/s sent"
    )
    per_core = args.vehicles / max(cpu / wall, 1e-9)
    print(f"  → about {per_core:.0f} vehicles per core at real time")

    sim = make(3, 1e6, 42000, False)  # unpaced: as fast as the loop goes
    try:
        wall, cpu = run_for(sim, 5.0)
        max_speedup = sim.world.t_s / wall
    finally:
        sim.close()
    print(
        f"3 vehicles unpaced: {max_speedup:.0f}× real time "
        f"({sim.world.t_s:.0f} s sim in {wall:.1f} s)"
    )
    target = 0.8 * max_speedup
    sim = make(3, target, 43000, False)
    try:
        wall, _ = run_for(sim, 5.0)
        achieved = sim.world.t_s / wall
        overruns = sim.limiter.stats.overruns if sim.limiter else -1
        steps = sim.world.k
    finally:
        sim.close()
    print(
        f"3 vehicles at speedup {target:.0f}: achieved {achieved:.0f}×, overruns {overruns} of "
        f"{steps} steps"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
