"""Bigger fleets, end to end: what N UAVs × M vessels cost, and the largest N that holds real time.

``stack``: for each N × M, one free-running ``hullwatch-gcs up --speedup 1 --duration D
--no-monitor`` (the built-in simulator, one companion per UAV, the recorder) on a ring graph
(each companion fuses with its 2 neighbours). While it runs, every process of the run is
sampled from ``/proc/<pid>/stat`` (utime + stime) twice a second; a process's CPU is its CPU
seconds over the wall seconds between its first sample after the simulator started + 10 s and
its last sample (start-up excluded). From the run folder afterwards:

- fused: share of the companions' steps fused with every live neighbour (records: ``fused``
  holds the own message and one per neighbour fused);
- missed: control periods longer than 1.5 steps (a step number jump of 2 or more between two
  consecutive records of a companion), and the longest;
- inside: share of (record, vessel) pairs after t = 60 s whose true position is inside the
  companion's circle (horizontal distance to ``centre_ned_m`` ≤ ``radius_m``);
- latency: the records' ``latency_s`` (telemetry tick → setpoint sent), median and p99;
- Zenoh bytes per step: published per companion (its status ``zenoh_bytes_per_step``), and
  received per companion from the schema's payload sizes × messages per step (DEKF and γ from
  each graph neighbour, a pose from every peer).

A run holds real time when fused ≥ 99 %, no missed period, inside ≥ 99 %. The load average
(/proc/loadavg) at the start and the end of each run is written beside its figures.

``batch``: ``hullwatch-gcs batch --workers 1`` for N × M (ring or ``--graph geometric:R``),
few seeds, short; time per step = the simulation's ``wall_s`` / steps (all seeds stacked).

``plot``: the figure from the JSON files (cost against N, one line per M).

    python benchmarks/bench_fleet.py stack [--fleets 3x3 6x3 …] [--duration 60] [--json PATH]
    python benchmarks/bench_fleet.py batch [--fleets 10x3 …] [--graph ring] [--json PATH]
    python benchmarks/bench_fleet.py plot --stack PATH --batch PATH [--batch PATH] --png PATH

M = 3 is the paper's spreading case (eq. 19); other M are M vessels spreading from near the
origin (:func:`fleet_scenario_toml`, the rule of ``examples/fleet-20x10.toml``).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

_TICKS = os.sysconf("SC_CLK_TCK")
#: Ports away from the defaults, which test suites on the same machine use.
_PORTS = ["--zenoh-port", "27448", "--companion-port", "24540", "--gcs-port", "24550",
          "--command-port", "28570"]  # fmt: skip


# --- scenarios ---------------------------------------------------------------------------------


def fleet_scenario_toml(n: int, m: int, graph: str = "ring") -> str:
    """A scenario of N trackers and M vessels (the rule of examples/fleet-20x10.toml)."""
    head = [f'name = "fleet-{n}x{m}"', f'fleet = "bench{n}x{m}"', f"trackers = {n}"]
    head += ["", "[graph]", *_graph_toml(graph), "", "[control]", "feasible_omega = true"]
    if m == 3:
        return "\n".join(['case = "spread"', *head]) + "\n"
    priors, vessels = [], []
    for j in range(m):
        a = 2 * math.pi * j / m
        r = 10 + 2 * j * 10 / m
        n0, e0 = round(r * math.cos(a), 1), round(r * math.sin(a), 1)
        priors.append(f"  [{n0 + 5:.1f}, {e0:.1f}, 0, 0.2, 0.2, 0.1],")
        vessels += [
            "", "[[vessels]]", f"id = {j + 1}", 'kind = "sinusoid"',
            f"offset_ned_m = [{n0}, {e0}, 0]",
            f"amplitude_ned_m = [{round(15 * math.cos(a), 1)}, "
            f"{round(15 * math.sin(a), 1)}, 0]",
            "angular_rate_rad_s = 0.01",
            f"velocity_ned_mps = [{round(0.08 * math.cos(a), 3)}, "
            f"{round(0.08 * math.sin(a), 3)}, 0]",
        ]  # fmt: skip
    lines = [*head, "", "[filter]", "prior_mean_ned = [", *priors, "]", *vessels]
    return "\n".join(lines) + "\n"


def _graph_toml(graph: str) -> list[str]:
    if graph.startswith("geometric:"):
        parts = graph.split(":")
        seed = parts[2] if len(parts) > 2 else "0"
        return ['kind = "geometric"', f"radius = {float(parts[1])!r}", f"seed = {int(seed)}"]
    return [f'kind = "{graph}"']


def _parse_fleet(text: str) -> tuple[int, int]:
    n, _, m = text.partition("x")
    return int(n), int(m)


def _loadavg() -> list[float]:
    return [float(x) for x in Path("/proc/loadavg").read_text().split()[:3]]


# --- process sampling --------------------------------------------------------------------------


def _descendants(pid: int) -> list[int]:
    out, todo = [], [pid]
    while todo:
        p = todo.pop()
        try:
            kids = Path(f"/proc/{p}/task/{p}/children").read_text().split()
        except OSError:
            continue
        for k in map(int, kids):
            out.append(k)
            todo.append(k)
    return out


def _cpu_s(pid: int) -> float | None:
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return None
    return (int(fields[11]) + int(fields[12])) / _TICKS


def _role(pid: int) -> str | None:
    try:
        argv = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
    except OSError:
        return None
    words = [a.decode(errors="replace") for a in argv if a]
    if "estimator" in words and "--sysid" in words:
        return f"companion-{words[words.index('--sysid') + 1]}"
    if "vehicle_sim" in words:
        return "sim"
    if "gcs" in words and "record" in words:
        return "record"
    return None


def _run_up(folder: Path, scenario: Path, duration_s: float) -> dict[str, Any]:
    """One free-running ``up``; the per-process CPU (% of one core) after start-up."""
    argv = [sys.executable, "-m", "gcs", "up", "--scenario", str(scenario), "--no-monitor",
            "--no-figures", "--speedup", "1", "--duration", repr(duration_s),
            "--record", str(folder), *_PORTS]  # fmt: skip
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    load0 = _loadavg()
    t0 = time.monotonic()
    log = (folder.parent / f"{folder.name}.up.log").open("w")
    proc = subprocess.Popen(argv, cwd=ROOT, env=env, stdout=log, stderr=subprocess.STDOUT)
    roles: dict[int, str] = {proc.pid: "up"}
    first: dict[int, tuple[float, float]] = {}
    last: dict[int, tuple[float, float]] = {}
    sim_seen: float | None = None
    sim_done = False
    while proc.poll() is None and not sim_done:
        now = time.monotonic()
        pids = [proc.pid, *_descendants(proc.pid)]
        if sim_seen is not None and not any(roles.get(p) == "sim" for p in pids):
            sim_done = True  # the flight is over: what follows is shutdown and the report
            continue
        for pid in pids:
            if pid not in roles:
                role = _role(pid)
                if role is None:
                    continue
                roles[pid] = role
            if roles[pid] == "sim" and sim_seen is None:
                sim_seen = now
            cpu = _cpu_s(pid)
            if cpu is None:
                continue
            if sim_seen is not None and now >= sim_seen + 10.0 and pid not in first:
                first[pid] = (now, cpu)
            if pid in first:
                last[pid] = (now, cpu)
        time.sleep(0.5)
    proc.wait()
    log.close()
    load1 = _loadavg()
    cpu_pct: dict[str, float] = {}
    for pid, (ta, ca) in first.items():
        tb, cb = last[pid]
        if tb - ta > 5.0:
            cpu_pct[roles[pid]] = 100.0 * (cb - ca) / (tb - ta)
    return {
        "exit_code": proc.returncode,
        "wall_s": time.monotonic() - t0,
        "cpu_pct": cpu_pct,
        "loadavg_start": load0,
        "loadavg_end": load1,
    }


# --- run folder → figures ----------------------------------------------------------------------


def _records(folder: Path, sysid: int) -> list[dict[str, Any]]:
    path = folder / f"companion-{sysid}.jsonl"
    if not path.exists():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def _truth(folder: Path) -> dict[int, np.ndarray]:
    out: dict[int, np.ndarray] = {}
    for line in (folder / "truth.jsonl").read_text().splitlines():
        row = json.loads(line)
        out[int(row["k"])] = np.array([t["position_ned_m"] for t in row["targets"]])
    return out


def _status_bytes(folder: Path) -> dict[int, float]:
    out: dict[int, float] = {}
    path = folder / "status.jsonl"
    if not path.exists():
        return out
    for line in path.read_text().splitlines():
        row = json.loads(line)
        loop = row.get("body", {}).get("loop") or {}
        if isinstance(loop.get("zenoh_bytes_per_step"), int | float):
            out[int(row["sysid"])] = float(loop["zenoh_bytes_per_step"])
    return out


def received_bytes_per_step(n: int, m: int, state: int, degree: float) -> float:
    """Schema payload sizes × messages a companion receives per step (ring: degree 2): DEKF
    and γ from each graph neighbour; poses from every peer, or from the neighbours only above
    10 trackers (the companion's ``--peer-poses auto``)."""
    dekf = 26 + 5 + m * (4 + 8 * state + 4 * state * (state + 1))
    gamma, pose = 50, 98
    pose_senders = degree if n > 10 else n - 1
    return degree * (dekf + gamma) + pose_senders * pose


def analyse(folder: Path, n: int, m: int) -> dict[str, Any]:
    if not (folder / "truth.jsonl").exists():
        return {"steps": 0, "fused_all_share": None, "missed_periods": None,
                "longest_period_steps": None, "inside_after_60s": None, "latency_ms_p50": None,
                "latency_ms_p99": None, "zenoh_published_bytes_per_step": None,
                "zenoh_received_bytes_per_step": received_bytes_per_step(n, m, 6, 2.0)}  # fmt: skip
    truth = _truth(folder)
    steps = fused_all = missed = longest = inside = pairs = 0
    latency: list[float] = []
    degrees: list[int] = []
    for sysid in range(1, n + 1):
        rows = [r for r in _records(folder, sysid) if r.get("engagement") == "streaming"]
        prev: int | None = None
        for r in rows:
            steps += 1
            fused_all += len(r["fused"]) >= 1 + len(r["neighbours"])
            degrees.append(len(r["neighbours"]))
            if prev is not None:
                gap = r["k"] - prev
                longest = max(longest, gap)
                missed += gap >= 2
            prev = r["k"]
            if r.get("latency_s") is not None:
                latency.append(float(r["latency_s"]))
            q = truth.get(int(r["k"]))
            if r["t_s"] >= 60.0 and q is not None and r.get("radius_m") is not None:
                d = np.hypot(*(q[:, :2] - np.asarray(r["centre_ned_m"])[:2]).T)
                inside += int(np.sum(d <= r["radius_m"]))
                pairs += len(d)
    published = _status_bytes(folder)
    state = 6  # the paper's target model (the scenarios here keep it)
    lat = np.asarray(latency) * 1e3
    return {
        "steps": steps,
        "fused_all_share": fused_all / steps if steps else None,
        "missed_periods": missed,
        "longest_period_steps": longest,
        "inside_after_60s": inside / pairs if pairs else None,
        "latency_ms_p50": float(np.median(lat)) if lat.size else None,
        "latency_ms_p99": float(np.percentile(lat, 99)) if lat.size else None,
        "zenoh_published_bytes_per_step": float(np.median(list(published.values())))
        if published
        else None,
        "zenoh_received_bytes_per_step": received_bytes_per_step(
            n, m, state, float(np.median(degrees)) if degrees else 2.0
        ),
    }


def holds_real_time(row: dict[str, Any]) -> bool:
    return (
        row["exit_code"] == 0
        and (row["fused_all_share"] or 0) >= 0.99
        and row["missed_periods"] == 0
        and (row["inside_after_60s"] or 0) >= 0.99
    )


def stack(args: argparse.Namespace) -> dict[str, Any]:
    rows = []
    base = Path(tempfile.mkdtemp(prefix="hullwatch-fleet-"))
    for text in args.fleets:
        n, m = _parse_fleet(text)
        scenario = base / f"fleet-{n}x{m}.toml"
        scenario.write_text(fleet_scenario_toml(n, m, "ring"))
        folder = base / f"run-{n}x{m}-{int(args.duration)}"
        run = _run_up(folder, scenario, args.duration)
        row = {"N": n, "M": m, "duration_s": args.duration, **run, **analyse(folder, n, m)}
        companions = [v for k, v in run["cpu_pct"].items() if k.startswith("companion-")]
        row["companion_cpu_pct_median"] = float(np.median(companions)) if companions else None
        row["companion_cpu_pct_max"] = max(companions) if companions else None
        row["sim_cpu_pct"] = run["cpu_pct"].get("sim")
        row["record_cpu_pct"] = run["cpu_pct"].get("record")
        row["up_cpu_pct"] = run["cpu_pct"].get("up")
        row["total_cpu_pct"] = sum(run["cpu_pct"].values())
        row["holds_real_time"] = holds_real_time(row)
        row["folder"] = str(folder)
        rows.append(row)
        print(_stack_line(row), flush=True)
    holding = [r["N"] for r in rows if r["holds_real_time"]]
    return {
        "benchmark": "bench_fleet stack",
        "machine": {"cpus": os.cpu_count(), "python": platform.python_version()},
        "rows": rows,
        "largest_n_real_time": max(holding) if holding else None,
    }


def _stack_line(r: dict[str, Any]) -> str:
    def f(x: Any, spec: str) -> str:
        return "—" if x is None else format(x, spec)

    return (
        f"N={r['N']:3d} M={r['M']:2d} {r['duration_s']:.0f}s exit {r['exit_code']}: companion CPU "
        f"{f(r['companion_cpu_pct_median'], '.1f')}% (max {f(r['companion_cpu_pct_max'], '.1f')}"
        f"%), sim {f(r['sim_cpu_pct'], '.1f')}%, recorder {f(r['record_cpu_pct'], '.1f')}%, up "
        f"{f(r['up_cpu_pct'], '.1f')}%, all {r['total_cpu_pct']:.0f}%; fused "
        f"{f(r['fused_all_share'], '.4f')}, missed "
        f"{r['missed_periods']} (longest {r['longest_period_steps']}), inside "
        f"{f(r['inside_after_60s'], '.4f')}; latency p50 {f(r['latency_ms_p50'], '.1f')} ms p99 "
        f"{f(r['latency_ms_p99'], '.1f')} ms; zenoh out "
        f"{f(r['zenoh_published_bytes_per_step'], '.0f')}"
        f" B/step, in {r['zenoh_received_bytes_per_step']:.0f} B/step; load "
        f"{r['loadavg_start'][0]:.2f}→{r['loadavg_end'][0]:.2f}; real time "
        f"{'yes' if r['holds_real_time'] else 'no'}"
    )


def batch(args: argparse.Namespace) -> dict[str, Any]:
    rows = []
    base = Path(tempfile.mkdtemp(prefix="hullwatch-fleet-batch-"))
    for text in args.fleets:
        n, m = _parse_fleet(text)
        scenario = base / f"fleet-{n}x{m}.toml"
        scenario.write_text(fleet_scenario_toml(n, m, args.graph))
        out = base / f"batch-{n}x{m}"
        argv = [sys.executable, "-m", "gcs", "batch", "--scenario", str(scenario),
                "--seeds", str(args.seeds), "--duration", repr(args.duration), "--workers", "1",
                "--no-figures", "--no-progress", "--out", str(out)]  # fmt: skip
        load0 = _loadavg()
        t0 = time.perf_counter()
        done = subprocess.run(argv, cwd=ROOT, env={**os.environ, "PYTHONPATH": str(ROOT)},
                              capture_output=True, text=True)  # fmt: skip
        process_s = time.perf_counter() - t0
        if done.returncode != 0:
            raise SystemExit(f"batch {n}x{m} failed: {done.stderr.strip().splitlines()[-1]}")
        metrics = json.loads((out / "metrics.json").read_text())
        steps = round(args.duration / 0.1)
        wall = float(metrics["wall_s"])
        row = {
            "N": n, "M": m, "graph": args.graph, "seeds": args.seeds, "duration_s": args.duration,
            "steps": steps, "simulation_wall_s": wall, "process_wall_s": process_s,
            "ms_per_step": 1e3 * wall / steps,
            "ms_per_step_per_seed": 1e3 * wall / steps / args.seeds,
            "loadavg_start": load0, "loadavg_end": _loadavg(),
            "final_position_rmse_m": metrics["runs"][0]["final_position_rmse_m"],
            "diverged_runs": metrics["runs"][0]["diverged_runs"],
        }  # fmt: skip
        rows.append(row)
        print(
            f"batch N={n:3d} M={m:2d} {args.graph}: {row['ms_per_step']:.2f} ms/step "
            f"({args.seeds} seeds stacked; {row['ms_per_step_per_seed']:.2f} ms per seed-step), "
            f"load {load0[0]:.2f}→{row['loadavg_end'][0]:.2f}",
            flush=True,
        )
    return {"benchmark": "bench_fleet batch", "machine": {"cpus": os.cpu_count()}, "rows": rows}


def plot(args: argparse.Namespace) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    st = json.loads(Path(args.stack).read_text())["rows"]
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.8))
    for m in sorted({r["M"] for r in st}):
        rows = sorted(
            (r for r in st if r["M"] == m and r["duration_s"] <= 120), key=lambda r: r["N"]
        )
        ns = [r["N"] for r in rows]
        axes[0].plot(ns, [r["companion_cpu_pct_median"] for r in rows], "o-", label=f"M = {m}")
        axes[1].plot(ns, [r["latency_ms_p99"] for r in rows], "o-", label=f"M = {m}")
    axes[0].set(xlabel="UAVs N", ylabel="CPU per companion [% of a core]",
                title="stack: companion CPU (median)")  # fmt: skip
    axes[1].set(xlabel="UAVs N", ylabel="setpoint latency p99 [ms]", title="stack: latency")
    for path in args.batch:
        for row_set in [json.loads(Path(path).read_text())["rows"]]:
            for m in sorted({r["M"] for r in row_set}):
                rows = sorted((r for r in row_set if r["M"] == m), key=lambda r: r["N"])
                axes[2].plot([r["N"] for r in rows], [r["ms_per_step"] for r in rows], "o-",
                             label=f"{rows[0]['graph']}, M = {m}")  # fmt: skip
    axes[2].set(xlabel="trackers N", ylabel="ms per step (seeds stacked)", title="batch",
                xscale="log", yscale="log")  # fmt: skip
    for ax in axes:
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(args.png, dpi=110)
    print(f"wrote {args.png}")


def table(args: argparse.Namespace) -> None:
    """The JSON files as the Markdown tables of docs/results/fleet.md."""

    def f(x: Any, spec: str) -> str:
        return "—" if x is None else format(x, spec)

    if args.stack is not None:
        print("| N × M | run s | CPU per companion % (median / max) | simulator % | recorder % "
              "| `up` % | all % | fused with every neighbour | periods > 1.5 steps (longest) "
              "| inside after 60 s | latency p50 / p99 ms | Zenoh B/step out / in | load avg "
              "start → end | real time |")  # fmt: skip
        print("|" + "---|" * 14)
        for r in json.loads(args.stack.read_text())["rows"]:
            print(
                f"| {r['N']} × {r['M']} | {r['duration_s']:.0f} | "
                f"{f(r['companion_cpu_pct_median'], '.1f')} / "
                f"{f(r['companion_cpu_pct_max'], '.1f')} | {f(r['sim_cpu_pct'], '.1f')} | "
                f"{f(r.get('record_cpu_pct'), '.1f')} | "
                f"{f(r.get('up_cpu_pct'), '.1f')} | {f(r.get('total_cpu_pct'), '.0f')} | "
                f"{f(r['fused_all_share'], '.4f')} | {r['missed_periods']} "
                f"({r['longest_period_steps']}) | {f(r['inside_after_60s'], '.4f')} | "
                f"{f(r['latency_ms_p50'], '.1f')} / {f(r['latency_ms_p99'], '.1f')} | "
                f"{f(r['zenoh_published_bytes_per_step'], '.0f')} / "
                f"{r['zenoh_received_bytes_per_step']:.0f} | {r['loadavg_start'][0]:.2f} → "
                f"{r['loadavg_end'][0]:.2f} | {'yes' if r['holds_real_time'] else 'no'} |"
            )
    for path in args.batch:
        print()
        print("| N × M | graph | seeds | steps | ms per step (seeds stacked) | ms per seed-step "
              "| final RMSE m | diverged | load avg start → end |")  # fmt: skip
        print("|" + "---|" * 9)
        for r in json.loads(path.read_text())["rows"]:
            print(
                f"| {r['N']} × {r['M']} | {r['graph']} | {r['seeds']} | {r['steps']} | "
                f"{r['ms_per_step']:.2f} | {r['ms_per_step_per_seed']:.2f} | "
                f"{f(r.get('final_position_rmse_m'), '.2f')} | {r.get('diverged_runs', '—')} | "
                f"{r['loadavg_start'][0]:.2f} → {r['loadavg_end'][0]:.2f} |"
            )


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="what", required=True)
    s = sub.add_parser("stack")
    s.add_argument("--fleets", nargs="+", default=["3x3", "6x3", "10x3", "20x3",
                                                   "3x10", "6x10", "10x10", "20x10"])  # fmt: skip
    s.add_argument("--duration", type=float, default=60.0)
    s.add_argument("--json", type=Path)
    b = sub.add_parser("batch")
    b.add_argument("--fleets", nargs="+", default=["10x3", "30x3", "100x3", "10x20", "30x20",
                                                   "100x20"])  # fmt: skip
    b.add_argument("--graph", default="ring")
    b.add_argument("--seeds", type=int, default=2)
    b.add_argument("--duration", type=float, default=20.0)
    b.add_argument("--json", type=Path)
    g = sub.add_parser("plot")
    g.add_argument("--stack", type=Path, required=True)
    g.add_argument("--batch", type=Path, nargs="*", default=[])
    g.add_argument("--png", type=Path, required=True)
    t = sub.add_parser("table")
    t.add_argument("--stack", type=Path)
    t.add_argument("--batch", type=Path, nargs="*", default=[])
    args = p.parse_args()
    if args.what == "plot":
        plot(args)
        return
    if args.what == "table":
        table(args)
        return
    result = stack(args) if args.what == "stack" else batch(args)
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        previous = json.loads(args.json.read_text()) if args.json.exists() else None
        if previous is not None and previous.get("benchmark") == result["benchmark"]:
            keep = {(r["N"], r["M"], r.get("duration_s"), r.get("graph")) for r in result["rows"]}
            result["rows"] = [
                r for r in previous["rows"]
                if (r["N"], r["M"], r.get("duration_s"), r.get("graph")) not in keep
            ] + result["rows"]  # fmt: skip
            if "largest_n_real_time" in result:
                holding = [r["N"] for r in result["rows"] if r["holds_real_time"]]
                result["largest_n_real_time"] = max(holding) if holding else None
        args.json.write_text(json.dumps(result, indent=2) + "\n")
        print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
