"""Wall time of the whole ``hullwatch-gcs batch --paper`` process, this tree next to a git ref.

The reference code (``--ref``, default ``main``) is checked out in a temporary ``git worktree``;
both trees run ``python -m gcs batch --paper --no-progress`` as subprocesses of the same
interpreter, alternating (ref, this, ref, this, …) ``--repeat`` times each, so that a busy
machine slows both alike. Printed: the median wall time of each process (start-up, simulation,
metrics, CSV and figures), the median simulation time each reports (``wall_s`` in
metrics.json), the median CPU time (user + system, workers included: far steadier than wall
time on a machine others load), their ratios, whether the two trees wrote the same files
(metrics.json but for ``wall_s``, the CSV series and the NEES series byte for byte; figures are
PNGs drawn from those numbers) and, when they did not, the largest relative difference between
their metrics.json numbers (a runner whose rounding changed moves them by about 1e-6).

    python benchmarks/bench_batch.py [--ref main] [--repeat 3] [--seeds 50] [--json PATH]

Environment variables reach both processes unchanged (e.g. ``HULLWATCH_COMPILED=0``); the
reference tree goes first on ``PYTHONPATH`` for its runs, this tree for its own.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
#: Files compared byte for byte between the two trees (metrics.json is compared without wall_s).
COMPARED_SUFFIXES = (".csv", ".json")


def _git(*args: str) -> str:
    return subprocess.run(
        ["git", "-C", str(ROOT), *args], check=True, capture_output=True, text=True
    ).stdout.strip()


def _env(tree: Path) -> dict[str, str]:
    """The environment with ``tree`` first on PYTHONPATH (and no other copy of the project)."""
    others = [
        p
        for p in os.environ.get("PYTHONPATH", "").split(os.pathsep)
        if p and Path(p).resolve() != ROOT
    ]
    return {**os.environ, "PYTHONPATH": os.pathsep.join([str(tree), *others])}


def _children_cpu_s() -> float:
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return usage.ru_utime + usage.ru_stime


def _run(tree: Path, out_dir: Path, seeds: int, workers: int) -> tuple[float, float, float]:
    """(process wall time, simulation wall_s, CPU time) of one ``batch --paper`` in ``tree``.

    The CPU time is user + system of the process and the workers it forked and waited for; on a
    machine others load it varies far less than wall time does."""
    argv = [sys.executable, "-m", "gcs", "batch", "--paper", "--no-progress"]
    argv += ["--seeds", str(seeds), "--workers", str(workers), "--out", str(out_dir)]
    cpu0 = _children_cpu_s()
    t0 = time.perf_counter()
    subprocess.run(argv, cwd=tree, env=_env(tree), check=True, capture_output=True)
    wall = time.perf_counter() - t0
    cpu = _children_cpu_s() - cpu0
    sim = float(json.loads((out_dir / "metrics.json").read_text())["wall_s"])
    return wall, sim, cpu


def _same_outputs(a: Path, b: Path) -> tuple[bool, list[str]]:
    """Whether two run folders hold the same numbers; the names of the files that differ."""
    names = sorted(p.name for p in a.iterdir() if p.suffix in COMPARED_SUFFIXES)
    if names != sorted(p.name for p in b.iterdir() if p.suffix in COMPARED_SUFFIXES):
        return False, ["(different file sets)"]
    differing = []
    for name in names:
        left, right = (a / name).read_bytes(), (b / name).read_bytes()
        if name == "metrics.json":
            docs = [json.loads(x) for x in (left, right)]
            for doc in docs:
                doc.pop("wall_s", None)
            same = docs[0] == docs[1]
        else:
            same = left == right
        if not same:
            differing.append(name)
    return not differing, differing


def _numbers(doc: Any) -> list[float]:
    """Every number of a JSON document, depth first (bools and nulls left out)."""
    if isinstance(doc, dict):
        return [x for key in sorted(doc) for x in _numbers(doc[key])]
    if isinstance(doc, list):
        return [x for item in doc for x in _numbers(item)]
    if isinstance(doc, (int, float)) and not isinstance(doc, bool):
        return [float(doc)]
    return []


def _largest_metric_difference(a: Path, b: Path) -> float | None:
    """The largest relative difference between the two runs' metrics.json numbers (wall_s
    left out); None when their structures differ."""
    docs = [json.loads((d / "metrics.json").read_text()) for d in (a, b)]
    for doc in docs:
        doc.pop("wall_s", None)
    left, right = (_numbers(doc) for doc in docs)
    if len(left) != len(right):
        return None
    return max(
        (abs(x - y) / max(abs(x), abs(y)) for x, y in zip(left, right, strict=True) if x != y),
        default=0.0,
    )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--ref", default="main", help="git ref of the reference code")
    parser.add_argument("--repeat", type=int, default=3, help="runs of each tree (>= 1)")
    parser.add_argument("--seeds", type=int, default=50)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--json", type=Path)
    args = parser.parse_args(argv)
    if args.repeat < 1 or args.seeds < 1 or args.workers < 1:
        parser.error("--repeat, --seeds and --workers must be >= 1")

    try:
        commit = _git("rev-parse", "--short", "--verify", f"{args.ref}^{{commit}}")
    except subprocess.CalledProcessError:
        parser.error(f"--ref {args.ref!r} is not a commit of this repository")
    results: dict[str, dict[str, list[float]]] = {
        "ref": {"wall_s": [], "simulation_s": [], "cpu_s": []},
        "this": {"wall_s": [], "simulation_s": [], "cpu_s": []},
    }
    with tempfile.TemporaryDirectory(prefix="bench-batch-") as tmp_name:
        tmp = Path(tmp_name)
        ref_tree = tmp / "ref"
        _git("worktree", "add", "--detach", str(ref_tree), args.ref)
        try:
            trees = {"ref": ref_tree, "this": ROOT}
            for i in range(args.repeat):
                for name, tree in trees.items():
                    out = tmp / f"out-{name}-{i}"
                    wall, sim, cpu = _run(tree, out, args.seeds, args.workers)
                    results[name]["wall_s"].append(wall)
                    results[name]["simulation_s"].append(sim)
                    results[name]["cpu_s"].append(cpu)
                    print(
                        f"  run {i + 1} {name:>4}: {wall:6.2f} s, simulation {sim:6.2f} s, "
                        f"CPU {cpu:6.2f} s",
                        flush=True,
                    )
            same, differing = _same_outputs(tmp / "out-ref-0", tmp / "out-this-0")
            largest = _largest_metric_difference(tmp / "out-ref-0", tmp / "out-this-0")
        finally:
            _git("worktree", "remove", "--force", str(ref_tree))

    med = {
        name: {key: statistics.median(values) for key, values in r.items()}
        for name, r in results.items()
    }
    ratio_wall = med["this"]["wall_s"] / med["ref"]["wall_s"]
    ratio_sim = med["this"]["simulation_s"] / med["ref"]["simulation_s"]
    machine = (
        f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
        f"Python {platform.python_version()}"
    )
    print(f"machine: {machine}; load average {os.getloadavg()[0]:.1f} at the end")
    print(
        f"batch --paper: 6 configurations × {args.seeds} seeds, {args.workers} worker(s), "
        f"{args.repeat} alternating runs of each tree; reference = {args.ref} ({commit})"
    )
    labels = (
        ("wall_s", "whole process"),
        ("simulation_s", "simulation (wall_s)"),
        ("cpu_s", "CPU (user + sys)"),
    )
    for key, label in labels:
        print(
            f"{label:<20} median: ref {med['ref'][key]:6.2f} s, this {med['this'][key]:6.2f} s"
            f"  → this / ref = {med['this'][key] / med['ref'][key]:.2f}"
        )
    print(
        "same numbers (metrics.json but wall_s, CSV, NEES series): "
        + ("yes" if same else "NO: " + ", ".join(differing))
    )
    print(
        "largest relative difference of a metrics.json number: "
        + ("(different metrics)" if largest is None else f"{largest:.2e}")
    )
    if args.json:
        document: dict[str, Any] = {
            "machine": machine,
            "ref": args.ref,
            "ref_commit": commit,
            "seeds": args.seeds,
            "workers": args.workers,
            "runs": results,
            "median": med,
            "ratio_whole_process": ratio_wall,
            "ratio_simulation": ratio_sim,
            "ratio_cpu": med["this"]["cpu_s"] / med["ref"]["cpu_s"],
            "same_outputs": same,
            "largest_metric_relative_difference": largest,
        }
        args.json.write_text(json.dumps(document, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
