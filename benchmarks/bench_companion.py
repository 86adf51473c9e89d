"""Companion speed (issue 4 §8): CPU per companion, setpoint latency, Zenoh bytes per step, and
the real-time factor of the 3 × 3 stack (3 UAVs, 3 vessels, 3 companions) on this machine.

1. Real time (speedup 1), 3 companions with 3 targets and 2 peers each at 10 Hz for
   ``--seconds`` wall s: CPU per companion from /proc (% of one core); latency from the tick
   that read the step's telemetry to the setpoint sent (median, p99, from the records of the
   steps inside the window), and the part of it that was the companion's own processing (the
   rest is waiting for the neighbours' step-k messages); steps fused without every neighbour;
   Zenoh bytes published per step.
2. Lockstep (the highest rate the stack sustains, each step waiting for every companion):
   ``--lockstep-seconds`` of fleet time; real-time factor = fleet s / wall s.

    python benchmarks/bench_companion.py [--seconds 20] [--lockstep-seconds 60] [--json PATH]

Aim: ≤ 3 % of a core, p99 ≤ 5 ms, ≥ 10× real time on 2 cores.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tests" / "integration"))
sys.path.insert(0, str(REPO))

from companion_testkit import Fleet, StatusWatcher, wait_for  # noqa: E402


def _cpu_s(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    ticks = os.sysconf("SC_CLK_TCK")
    return (int(fields[11]) + int(fields[12])) / ticks  # utime + stime


def _window(directory: Path, sysid: int, k0: int, k1: int) -> list[dict[str, Any]]:
    lines = (directory / f"companion-{sysid}.jsonl").read_text().splitlines()
    return [r for r in map(json.loads, lines) if k0 <= r["k"] < k1]


def _ms(rows: list[dict[str, Any]], field: str) -> list[float]:
    return [1e3 * r[field] for r in rows if r.get(field) is not None]


def _partial_steps(rows: list[dict[str, Any]]) -> int:
    """Steps fused without every neighbour (a fusion deadline hit)."""
    return sum(len(r["fused"]) < 1 + len(r["neighbours"]) for r in rows)


def real_time(seconds: float, directory: Path) -> dict[str, Any]:
    fleet = Fleet.allocate(directory, 3)
    watcher = None
    try:
        for sysid in (1, 2, 3):
            fleet.start_companion(sysid, ["--autostart"])
        fleet.start_sim(["--speedup", "1", "--start", "airborne", "--case", "spread"])
        watcher = StatusWatcher(fleet)
        sysids = (1, 2, 3)

        def streaming() -> bool:
            return all(watcher.latest(s).get("engagement") == "streaming" for s in sysids)

        wait_for(streaming, 30, "streaming")
        time.sleep(2.0)  # settle
        pids = {s: p.popen.pid for s, p in fleet.companions.items()}
        k0 = max(int(watcher.latest(s)["k"]) for s in sysids)
        cpu0 = {s: _cpu_s(pid) for s, pid in pids.items()}
        t0 = time.monotonic()
        time.sleep(seconds)
        wall = time.monotonic() - t0
        cpu = {s: 100.0 * (_cpu_s(pid) - cpu0[s]) / wall for s, pid in pids.items()}
        last = {s: watcher.latest(s) for s in sysids}
        k1 = min(int(body["k"]) for body in last.values())
        fleet.stop_all()  # flushes the records
        rows = {s: _window(directory, s, k0, k1) for s in pids}
        latency = {s: _ms(r, "latency_s") for s, r in rows.items()}
        own = {s: _ms(r, "processing_s") for s, r in rows.items()}
        return {
            "steps_measured": k1 - k0,
            "cpu_percent_of_one_core": cpu,
            "latency_p50_ms": {s: float(np.median(v)) for s, v in latency.items()},
            "latency_p99_ms": {s: float(np.percentile(v, 99)) for s, v in latency.items()},
            "latency_max_ms": {s: float(np.max(v)) for s, v in latency.items()},
            "processing_p50_ms": {s: float(np.median(v)) for s, v in own.items()},
            "processing_p99_ms": {s: float(np.percentile(v, 99)) for s, v in own.items()},
            "fused_partial_steps": {s: _partial_steps(r) for s, r in rows.items()},
            "zenoh_bytes_per_step": {
                s: body["loop"]["zenoh_bytes_per_step"] for s, body in last.items()
            },
        }
    finally:
        if watcher is not None:
            watcher.close()
        fleet.stop_all()


def lockstep(seconds: float, directory: Path) -> dict[str, Any]:
    fleet = Fleet.allocate(directory, 3)
    try:
        for sysid in (1, 2, 3):
            fleet.start_companion(sysid, ["--lockstep", "--autostart"])
        wait_for(lambda: all("ready" in p.output() for p in fleet.companions.values()), 30,
                 "ready")  # fmt: skip
        fleet.start_sim(["--lockstep", "--start", "airborne", "--duration", str(seconds)])
        t0 = time.monotonic()
        wait_for(fleet.sim_done, 20 * seconds, "the lockstep run")
        wall = time.monotonic() - t0
        return {"fleet_s": seconds, "wall_s": wall, "real_time_factor": seconds / wall}
    finally:
        fleet.stop_all()


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=20.0)
    parser.add_argument("--lockstep-seconds", type=float, default=60.0)
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        rt = real_time(args.seconds, Path(tmp) / "rt")
        ls = lockstep(args.lockstep_seconds, Path(tmp) / "ls")
    result = {
        "machine": {"cpus": os.cpu_count(), "python": platform.python_version()},
        "real_time": rt,
        "lockstep": ls,
    }
    for s in sorted(rt["cpu_percent_of_one_core"]):
        print(
            f"companion {s}: CPU {rt['cpu_percent_of_one_core'][s]:5.1f} % of a core, "
            f"latency median {rt['latency_p50_ms'][s]:.2f} ms p99 {rt['latency_p99_ms'][s]:.2f} "
            f"ms max {rt['latency_max_ms'][s]:.1f} ms (own processing median "
            f"{rt['processing_p50_ms'][s]:.2f} p99 {rt['processing_p99_ms'][s]:.2f} ms), Zenoh "
            f"{rt['zenoh_bytes_per_step'][s]:.0f} B/step, {rt['fused_partial_steps'][s]} of "
            f"{rt['steps_measured']} steps fused without every peer"
        )
    print(
        f"lockstep 3 x 3: {ls['fleet_s']:.0f} s of fleet time in {ls['wall_s']:.1f} s wall = "
        f"{ls['real_time_factor']:.1f}x real time"
    )
    if args.json is not None:
        args.json.write_text(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
