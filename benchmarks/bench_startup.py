"""Benchmark: how fast each program starts — the wall time of ``--help`` and its import time.

Each command line below runs ``--help`` N times in a fresh interpreter (``sys.executable -m …``,
this checkout first on ``PYTHONPATH``), one process at a time: once plain, for the wall time,
and once with ``-X importtime``, for the total import time (the sum of the top-level imports'
cumulative µs) and the five costliest top-level imports. It prints the medians and writes them
to ``docs/results/bench_startup.json``.

A bare ``python -c pass`` is measured the same way: the interpreter's own start, which no
program can go below.

This is a benchmark, not a test: it prints figures and exits 0 unless it crashes. Figures on a
loaded machine are upper bounds.

Usage::

    python benchmarks/bench_startup.py [--runs N] [--json PATH]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]

COMMANDS: dict[str, list[str]] = {
    "python -c pass": ["-c", "pass"],
    "hullwatch-gcs --help": ["-m", "gcs", "--help"],
    "hullwatch-gcs arm --help": ["-m", "gcs", "arm", "--help"],
    "hullwatch-gcs mode --help": ["-m", "gcs", "mode", "--help"],
    "hullwatch-gcs track --help": ["-m", "gcs", "track", "--help"],
    "hullwatch-gcs monitor --help": ["-m", "gcs", "monitor", "--help"],
    "hullwatch-gcs up --help": ["-m", "gcs", "up", "--help"],
    "hullwatch-gcs batch --help": ["-m", "gcs", "batch", "--help"],
    "hullwatch-sim --help": ["-m", "vehicle_sim", "--help"],
    "hullwatch-companion --help": ["-m", "estimator", "--help"],
}


def _env() -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(ROOT), env.get("PYTHONPATH")) if p)
    return env


def _wall_s(args: list[str], env: dict[str, str]) -> float:
    start = time.perf_counter()
    subprocess.run([sys.executable, *args], env=env, cwd=ROOT, capture_output=True, check=True)
    return time.perf_counter() - start


def _parse_importtime(stderr: str) -> dict[str, int]:
    top: dict[str, int] = {}
    for line in stderr.splitlines():
        if not line.startswith("import time:") or "cumulative" in line:
            continue
        fields = line[len("import time:") :].split("|")
        if len(fields) != 3:
            continue
        name = fields[2]
        if name.startswith("  "):  # nested: counted in its top-level importer
            continue
        top[name.strip()] = top.get(name.strip(), 0) + int(fields[1])
    return top


def measure(label: str, args: list[str], runs: int, env: dict[str, str]) -> dict[str, Any]:
    walls, totals, per_module = [], [], {}
    for _ in range(runs):
        walls.append(_wall_s(args, env))
        proc = subprocess.run(
            [sys.executable, "-X", "importtime", *args],
            env=env, cwd=ROOT, capture_output=True, text=True, check=True,
        )  # fmt: skip
        top = _parse_importtime(proc.stderr)
        totals.append(sum(top.values()))
        for name, us in top.items():
            per_module.setdefault(name, []).append(us)
    costly = sorted(
        ((name, statistics.median(v)) for name, v in per_module.items()), key=lambda t: -t[1]
    )[:5]
    return {
        "command": label,
        "runs": runs,
        "wall_s_median": round(statistics.median(walls), 4),
        "wall_s_min": round(min(walls), 4),
        "imports_ms_median": round(statistics.median(totals) / 1000, 1),
        "costliest_imports_ms": {name: round(us / 1000, 1) for name, us in costly},
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=7, help="runs per command (default 7)")
    parser.add_argument(
        "--json",
        type=Path,
        default=ROOT / "docs" / "results" / "bench_startup.json",
        help="where to write the figures (default docs/results/bench_startup.json)",
    )
    args = parser.parse_args(argv)
    env = _env()
    rows = []
    print(f"{'command':32} {'wall median s':>14} {'min s':>7} {'imports ms':>11}  costliest")
    for label, cmd in COMMANDS.items():
        row = measure(label, cmd, max(1, args.runs), env)
        rows.append(row)
        costly = ", ".join(f"{n} {ms:g}" for n, ms in list(row["costliest_imports_ms"].items())[:3])
        print(
            f"{label:32} {row['wall_s_median']:14.3f} {row['wall_s_min']:7.3f} "
            f"{row['imports_ms_median']:11.1f}  {costly}",
            flush=True,
        )
    document = {
        "benchmark": "bench_startup",
        "python": platform.python_version(),
        "machine": platform.machine(),
        "cpus": os.cpu_count(),
        "load_average_1min": round(os.getloadavg()[0], 2),
        "commands": rows,
    }
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(document, indent=2) + "\n")
    print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
