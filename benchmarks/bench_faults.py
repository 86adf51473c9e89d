"""Fault injection over a few seeds: each fault case (network faults here; process faults from
``benchmarks/fault_cases_process.py`` when present) runs a 3-UAV lockstep fleet with the fault,
and is compared with the fault-free run of the same seed. Writes ``docs/results/faults.md``
(a table) and ``docs/results/faults.json`` (the rows; keys in ``benchmarks/fault_rows.py``).

    python benchmarks/bench_faults.py [--seeds 3] [--cases udp-loss-10,...] [--out docs/results]
                                      [--fuzz]

One fleet at a time (4 processes plus relays); each 200 s lockstep run takes 0.5–3 min of wall
time on 2 cores, depending on the fault and the load. ``--seeds 0`` runs no fleet and rewrites
the table from ``faults.json``.

``--fuzz`` also runs the fuzz tests (``tests/faults/test_fuzz_*.py``) with
``HULLWATCH_FAULTS_FULL=1`` (100,000 inputs on every link and key, a few minutes) and writes the
page's Fuzzing section from their records, and ``faults_fuzz.json``. Without it the page keeps
the Fuzzing section it had, as it keeps the notes written under the table
(``benchmarks/fault_page.py``).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import signal
import subprocess
import sys
import tempfile
import time
import xml.etree.ElementTree as ET
from collections.abc import Callable
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tests" / "faults"))
sys.path.insert(0, str(REPO / "benchmarks"))
sys.path.insert(0, str(REPO))

import fault_page  # noqa: E402
import faultkit as fk  # noqa: E402
from fault_rows import FAULT_ROW_DOC, FAULT_ROW_KEYS, empty_row  # noqa: E402

FUZZ_TESTS = ("tests/faults/test_fuzz_mavlink.py", "tests/faults/test_fuzz_zenoh.py")

Case = Callable[[int, Path], dict[str, object]]


def _dropped_total(output: str) -> int:
    """Sum of the ``dropped {...}`` counts on a process's stop line."""
    for line in reversed(output.splitlines()):
        if "stopped at" in line and "dropped {" in line:
            text = line.split("dropped ", 1)[1].split("}", 1)[0] + "}"
            try:
                counts = json.loads(text.replace("'", '"'))
            except ValueError:
                return 0
            if "invalid" in counts:  # the companion's total; the rest are its reasons
                return int(counts["invalid"]) + int(counts.get("stale", 0))
            return sum(int(v) for v in counts.values())
    return 0


def row_from_result(fault: str, seed: int, result: fk.RunResult) -> dict[str, object]:
    row = empty_row(fault, seed)
    m = result.metrics
    row["rmse_m"] = m["position_rmse_m"]["t50_200"]
    row["targets_inside_fraction"] = m["targets_inside_fraction"]
    row["phase_error_deg"] = m["phase_error_deg"]["t50_200"]
    row["min_separation_m"] = m["min_separation_m"]
    row["messages_lost"] = result.lost()
    row["messages_rejected"] = _dropped_total(result.sim_output) + sum(
        _dropped_total(o) for o in result.companion_outputs.values()
    )
    row["crashes"] = len(result.crashes)
    row["records_lost"] = result.records_lost
    row["wall_s"] = round(result.wall_s, 1)
    notes: dict[str, int] = dict(fk.sim_lockstep_counters(result.sim_output))
    for output in result.companion_outputs.values():
        for key, value in fk.companion_counters(output).items():
            if key in ("stale_pose_steps", "fused_partial", "joined", "missed_steps"):
                notes[key] = notes.get(key, 0) + value
    row["notes"] = ", ".join(f"{k} {v}" for k, v in sorted(notes.items()))
    return row


#: A process case's own keys (``fault_cases_process.py``) → the table's, with a conversion.
_PROCESS_KEYS: dict[str, tuple[str, Callable[[Any], object]]] = {
    "targets_inside": ("targets_inside_fraction", lambda v: v),
    "phase_error_rad": ("phase_error_deg", math.degrees),
    "rejected": ("messages_rejected", lambda v: v),
}


def table_row(row: dict[str, Any], wall_s: float) -> dict[str, object]:
    """A case's row with the table's keys: a process case's own keys mapped onto them, what
    has no column in ``notes``, and the bench's own wall time where the case has none."""
    out: dict[str, object] = {key: row.get(key) for key in FAULT_ROW_KEYS}
    extra: list[str] = []
    for key, value in row.items():
        if key in FAULT_ROW_KEYS or value is None:
            continue
        if key in _PROCESS_KEYS:
            target, convert = _PROCESS_KEYS[key]
            if out.get(target) is None:
                out[target] = convert(value)
        else:
            extra.append(f"{key} {value}")
    if out.get("wall_s") is None:
        out["wall_s"] = round(wall_s, 1)
    if extra:
        out["notes"] = "; ".join(x for x in (str(out.get("notes") or ""), ", ".join(extra)) if x)
    return out


def _mavlink(link: str, *options: str) -> Case:
    def case(seed: int, workdir: Path) -> dict[str, object]:
        result = fk.run_fleet(workdir, seed=seed, fault="mavlink", link=link,
                              relay_options=options)  # fmt: skip
        return row_from_result("", seed, result)

    return case


def _zenoh_loss(*options: str) -> Case:
    def case(seed: int, workdir: Path) -> dict[str, object]:
        result = fk.run_fleet(workdir, seed=seed, fault="zenoh-loss", relay_options=options)
        row = row_from_result("", seed, result)
        reopened = sum(
            max(0, int(link.get("clients", 0)) - 1)
            for c in result.relay_counts.values()
            for link in c.get("links", {}).values()
        )
        row["notes"] = f"{row['notes']}; peer links re-opened {reopened} times"
        return row

    return case


def _partition(seed: int, workdir: Path) -> dict[str, object]:
    run = fk.run_partition(workdir, seed=seed, duration_s=fk.SIMULATED_S)
    row = row_from_result("", seed, run.result)
    rejoin = None if run.rejoin_seen_wall_s is None else run.rejoin_seen_wall_s - run.heal_wall_s
    extra = f"rejoin seen {rejoin:.1f} s wall after the heal" if rejoin is not None else "no rejoin"
    row["notes"] = f"{row['notes']}; {extra}" if row["notes"] else extra
    return row


def _not_transitive(seed: int, workdir: Path) -> dict[str, object]:
    result = fk.run_fleet(workdir, seed=seed, fault="not-transitive")
    row = row_from_result("", seed, result)
    extra = "companions 2 and 3 linked only through companion 1 (members carried in γ)"
    row["notes"] = f"{row['notes']}; {extra}" if row["notes"] else extra
    return row


#: Network fault cases: name → (seed, workdir) → row.
CASES: dict[str, Case] = {
    "mavlink-udp-loss-10": _mavlink("udp", "--drop", "0.1"),
    "mavlink-udp-loss-30": _mavlink("udp", "--drop", "0.3"),
    "mavlink-udp-dup-reorder-10": _mavlink("udp", "--dup", "0.1", "--reorder", "0.1"),
    "mavlink-tcp-delay-10": _mavlink("tcp", "--delay", "0.1", "--delay-max-ms", "200"),
    "zenoh-udp-data-loss-30": _zenoh_loss(
        "--drop", "0.3", "--drop-min-bytes", str(fk.DATA_MIN_BYTES)
    ),
    "zenoh-udp-loss-30-all": _zenoh_loss("--drop", "0.3"),
    "zenoh-partition-30s": _partition,
    "zenoh-not-transitive": _not_transitive,
}


def all_cases() -> dict[str, Case]:
    cases = dict(CASES)
    try:
        from fault_cases_process import CASES as PROCESS_CASES  # type: ignore[import-not-found]
    except ImportError:
        return cases
    cases.update(PROCESS_CASES)
    return cases


def _fmt(value: object, digits: int = 2) -> str:
    if value is None:
        return "–"
    if isinstance(value, float):
        return f"{value:.{digits}f}"
    return str(value)


def markdown(rows: list[dict[str, object]], meta: dict[str, Any]) -> str:
    """The fault table with its heading and intro (the rest of the page: ``fault_page``)."""
    lines = [
        "# Fault injection",
        "",
        f"`python benchmarks/bench_faults.py --seeds {meta['seeds']}` on {meta['machine']}, "
        f"{meta['date']}: a 3-UAV lockstep fleet (spreading case, `paper_safe` airborne start, "
        "200 s of fleet time) per fault and seed, against the fault-free run of the same seed. "
        "Network faults go through relay processes on real sockets (`tests/faults/relays.py`).",
        "",
        "| fault | seed | RMSE [50, 200] s (m) | fault-free (m) | ratio | targets inside | "
        "phase error (°) | min separation (m) | lost | rejected | crashes | records lost | "
        "wall (s) | notes |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['fault']} | {r['seed']} | {_fmt(r['rmse_m'])} | {_fmt(r['baseline_rmse_m'])} | "
            f"{_fmt(r['rmse_ratio'], 3)} | {_fmt(r['targets_inside_fraction'], 3)} | "
            f"{_fmt(r['phase_error_deg'])} | {_fmt(r['min_separation_m'], 1)} | "
            f"{_fmt(r['messages_lost'])} | {_fmt(r['messages_rejected'])} | "
            f"{_fmt(r['crashes'])} | {_fmt(r['records_lost'])} | {_fmt(r['wall_s'], 0)} | "
            f"{r['notes'] or ''} |"
        )
    return "\n".join(lines) + "\n"


def columns_markdown() -> str:
    lines = [fault_page.COLUMNS_LINE, ""]
    lines += [f"- `{key}`: {doc}" for key, doc in FAULT_ROW_DOC.items()]
    return "\n".join(lines) + "\n"


def _machine() -> str:
    return f"{platform.machine()}, {platform.python_implementation()} {platform.python_version()}"


def _junit_tests(path: Path) -> list[dict[str, object]]:
    """Each test of a pytest JUnit XML report: name, outcome, first line of its failure,
    wall seconds."""
    tests: list[dict[str, object]] = []
    for case in ET.parse(path).getroot().iter("testcase"):
        outcome, message = "passed", ""
        for tag in ("failure", "error", "skipped"):
            node = case.find(tag)
            if node is not None:
                outcome = {"failure": "failed", "error": "error", "skipped": "skipped"}[tag]
                lines = (node.get("message") or "").splitlines()
                message = lines[0][:160] if lines else ""
                break
        tests.append({"name": case.get("name", "?"), "outcome": outcome, "message": message,
                      "wall_s": round(float(case.get("time", 0.0)), 1)})  # fmt: skip
    return tests


def run_fuzz(out: Path) -> tuple[str, dict[str, Any]]:
    """The fuzz tests with every count at 100,000: (the Fuzzing section, its JSON)."""
    load = ", ".join(f"{x:.1f}" for x in os.getloadavg())
    started = time.monotonic()
    with tempfile.TemporaryDirectory(prefix="bench-fuzz-") as tmp:
        records_path, junit = Path(tmp) / "records.jsonl", Path(tmp) / "junit.xml"
        env = {**os.environ, "HULLWATCH_FAULTS_FULL": "1",
               "HULLWATCH_FUZZ_REPORT": str(records_path)}  # fmt: skip
        cmd = [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "--durations=0",
               f"--junitxml={junit}", *FUZZ_TESTS]  # fmt: skip
        print(f"fuzz: {' '.join(cmd[1:])} (HULLWATCH_FAULTS_FULL=1)", flush=True)
        code = subprocess.run(cmd, cwd=REPO, env=env, check=False).returncode
        records = [json.loads(line) for line in records_path.read_text().splitlines()
                   ] if records_path.exists() else []  # fmt: skip
        tests = _junit_tests(junit) if junit.exists() else []
    load_end = ", ".join(f"{x:.1f}" for x in os.getloadavg())
    meta = {"machine": _machine(), "date": time.strftime("%Y-%m-%d", time.gmtime()),
            "load": load, "load_end": load_end, "pytest_exit": code,
            "wall_s": round(time.monotonic() - started, 1), "tests": tests,
            "rows": records}  # fmt: skip
    (out / "faults_fuzz.json").write_text(json.dumps(meta, indent=1) + "\n")
    print(f"fuzz: pytest exit {code}, {len(records)} receivers ({meta['wall_s']:.0f} s)",
          flush=True)  # fmt: skip
    return fault_page.fuzz_markdown(records, tests, meta), meta


def write_page(out: Path, rows: list[dict[str, object]], meta: dict[str, Any],
               fuzzing: str | None) -> None:  # fmt: skip
    """faults.md: the table, the notes under the old page's table, the column list, and the
    Fuzzing section (``fuzzing``, or the old page's when None)."""
    try:
        old = (out / "faults.md").read_text()
    except OSError:
        old = ""
    if fuzzing is None:
        fuzzing = fault_page.fuzzing_section(old)
    text = fault_page.page(markdown(rows, meta), fault_page.table_notes(old), columns_markdown(),
                           fuzzing)  # fmt: skip
    (out / "faults.md").write_text(text)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seeds", type=int, default=3, help="seeds 0..N-1 (default 3)")
    parser.add_argument("--cases", default=None, help="comma-separated case names (default all)")
    parser.add_argument("--out", type=Path, default=REPO / "docs" / "results")
    parser.add_argument(
        "--fuzz",
        action="store_true",
        help="also run the fuzz tests at 100,000 and write the Fuzzing section",
    )
    args = parser.parse_args(argv)
    # SIGTERM unwinds like Ctrl-C, so each case's finally stops the processes it started.
    signal.signal(signal.SIGTERM, lambda signum, frame: sys.exit(128 + signum))
    if args.seeds < 0:
        parser.error(f"--seeds must be 0 or more, not {args.seeds}")
    cases = all_cases()
    names = list(cases) if args.cases is None else args.cases.split(",")
    unknown = [n for n in names if n not in cases]
    if unknown:
        print(f"bench_faults: unknown case(s) {', '.join(unknown)}; known: {', '.join(cases)}")
        return 2
    rows: list[dict[str, object]] = []
    started = time.monotonic()
    with tempfile.TemporaryDirectory(prefix="bench-faults-") as tmp:
        work = Path(tmp)
        for seed in range(args.seeds):
            t0 = time.monotonic()
            base = fk.run_fleet(work / f"baseline-{seed}", seed=seed)
            baseline = row_from_result("none", seed, base)
            baseline["baseline_rmse_m"], baseline["rmse_ratio"] = baseline["rmse_m"], 1.0
            rows.append(baseline)
            print(f"seed {seed}: fault-free RMSE {_fmt(baseline['rmse_m'])} m "
                  f"({time.monotonic() - t0:.0f} s)", flush=True)  # fmt: skip
            for name in names:
                t0 = time.monotonic()
                try:
                    row = dict(cases[name](seed, work / f"{name}-{seed}"))
                except Exception as exc:  # a case that fails is a row, not the end of the bench
                    row = empty_row(name, seed)
                    row["notes"] = f"case failed: {type(exc).__name__}: {str(exc)[:200]}"
                row["fault"], row["seed"] = name, seed
                if row.get("baseline_rmse_m") is None:
                    row["baseline_rmse_m"] = baseline["rmse_m"]
                rmse, ref = row.get("rmse_m"), row.get("baseline_rmse_m")
                if row.get("rmse_ratio") is None and isinstance(rmse, float) and ref:
                    row["rmse_ratio"] = rmse / float(ref)  # type: ignore[arg-type]
                rows.append(table_row(row, time.monotonic() - t0))
                print(f"seed {seed}: {name}: RMSE {_fmt(row.get('rmse_m'))} m, ratio "
                      f"{_fmt(row.get('rmse_ratio'), 3)}, crashes {row.get('crashes')} "
                      f"({time.monotonic() - t0:.0f} s)", flush=True)  # fmt: skip
    meta = {
        "seeds": args.seeds,
        "machine": _machine(),
        "date": time.strftime("%Y-%m-%d", time.gmtime()),
        "wall_s": round(time.monotonic() - started, 1),
        "row_keys": list(FAULT_ROW_KEYS),
    }
    args.out.mkdir(parents=True, exist_ok=True)
    if args.seeds == 0:  # no fleet run: the table as it was
        try:
            previous = json.loads((args.out / "faults.json").read_text())
        except (OSError, ValueError):
            previous = {"rows": []}
        rows = list(previous.get("rows", []))
        meta = {k: previous.get(k, v) for k, v in meta.items()}
    elif args.cases is not None:  # a partial run replaces its own rows, keeps the others
        ran = {(r["fault"], r["seed"]) for r in rows}
        try:
            previous = json.loads((args.out / "faults.json").read_text())["rows"]
        except (OSError, ValueError, KeyError):
            previous = []
        rows = [r for r in previous if (r["fault"], r["seed"]) not in ran] + rows
        rows.sort(key=lambda r: (int(r["seed"]), str(r["fault"]) != "none"))  # type: ignore[call-overload]
    fuzzing = run_fuzz(args.out)[0] if args.fuzz else None
    (args.out / "faults.json").write_text(json.dumps({**meta, "rows": rows}, indent=1) + "\n")
    write_page(args.out, rows, meta, fuzzing)
    print(f"wrote {args.out / 'faults.md'} and faults.json ({meta['wall_s']:.0f} s)", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
