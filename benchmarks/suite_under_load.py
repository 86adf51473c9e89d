"""Run the test suite several times in a row beside one busy process per core.

    python benchmarks/suite_under_load.py --runs 3                 # make test, 3 times
    python benchmarks/suite_under_load.py --runs 1 -- make test-integration

The busy processes spin at normal priority (no nice), one per core, for the whole session, so
every real-time test runs with half of its CPU taken. Each run's exit code, wall time and the
``== stage test-<name>: N s (exit R)`` lines of ``make test`` are printed as they come and
written to ``--out`` (JSON). Stops at the first failing run unless ``--keep-going``.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import os
import re
import subprocess
import sys
import time
from pathlib import Path

_STAGE = re.compile(r"== stage test-(\w+): (\d+) s \(exit (\d+)\)")


def _spin() -> None:  # pragma: no cover - a busy loop in a child process
    x = 0
    while True:
        x = (x * 1103515245 + 12345) & 0x7FFFFFFF


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--runs", type=int, default=3, help="runs in a row (default 3)")
    p.add_argument("--busy", type=int, default=os.cpu_count() or 1,
                   help="busy processes (default: one per core)")  # fmt: skip
    p.add_argument("--out", type=Path, default=Path("runs/suite_under_load.json"),
                   help="JSON summary (default runs/suite_under_load.json)")  # fmt: skip
    p.add_argument("--keep-going", action="store_true", help="run all runs even after a failure")
    p.add_argument("command", nargs="*", default=["make", "test"], help="default: make test")
    args = p.parse_args(argv)
    command = [c for c in args.command if c != "--"] or ["make", "test"]
    spinners = [multiprocessing.Process(target=_spin, daemon=True) for _ in range(args.busy)]
    for s in spinners:
        s.start()
    results = []
    try:
        for run in range(1, args.runs + 1):
            print(f"== run {run}/{args.runs}: {' '.join(command)} beside {args.busy} busy "
                  "process(es)", flush=True)  # fmt: skip
            started = time.monotonic()
            stages: dict[str, dict[str, int]] = {}
            proc = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                    text=True, bufsize=1)  # fmt: skip
            assert proc.stdout is not None
            for line in proc.stdout:
                sys.stdout.write(line)
                if (m := _STAGE.search(line)) is not None:
                    stages[m.group(1)] = {"s": int(m.group(2)), "exit": int(m.group(3))}
            code = proc.wait()
            wall_s = time.monotonic() - started
            results.append({"run": run, "exit": code, "wall_s": round(wall_s, 1), "stages": stages})
            print(
                f"== run {run}: exit {code} in {wall_s:.0f} s; stages "
                + ", ".join(f"{k} {v['s']} s" for k, v in stages.items()),
                flush=True,
            )
            if code != 0 and not args.keep_going:
                break
    finally:
        for s in spinners:
            s.terminate()
        for s in spinners:
            s.join(timeout=5)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    summary = {"command": command, "busy_processes": args.busy, "cores": os.cpu_count(),
               "runs": results}  # fmt: skip
    args.out.write_text(json.dumps(summary, indent=2) + "\n")
    passed = sum(r["exit"] == 0 for r in results)
    print(f"== {passed} of {args.runs} runs passed beside {args.busy} busy process(es); "
          f"summary in {args.out}")  # fmt: skip
    return 0 if passed == args.runs else 1


if __name__ == "__main__":
    sys.exit(main())
