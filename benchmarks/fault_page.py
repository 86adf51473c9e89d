"""The parts of ``docs/results/faults.md`` besides the fault table (pure functions over text).

``benchmarks/bench_faults.py`` regenerates the page: the table from its runs, the Fuzzing
section from ``--fuzz`` (the fuzz tests' records, ``tests/faults/fuzz_scale.py``). What it does
not regenerate it reads back from the page it replaces: the notes written under the table, and
the Fuzzing section when it was not asked to run the fuzz.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

FUZZ_HEADING = "## Fuzzing"
COLUMNS_LINE = "Columns:"

#: How the receivers are fuzzed and what made them faster: true of every run.
FUZZ_PROSE = """\
Every receiver is a real process on real sockets or Zenoh sessions; the datagrams are
pre-built and sent in bursts, UDP paced by the receiving socket's queue (0 kernel drops every
run), TCP in 256 KiB blocks; counters are read at the end with a deadline. Receivers are
fuzzed two or three at a time (separate processes, both cores busy), and the four MAVLink
stream receivers get the same telemetry run, whose expected counts pymavlink parses once. Two
changes made the MAVLink receivers faster: junk is skipped at C speed in every pymavlink parser
(`estimator/core/mavlink_resync.py`, the same messages; the fuzz corpus parses 1.3 to 1.6 times
faster) and the companion reads a TCP link greedily instead of a byte at a time.

CI's fault stage sends fewer to the slowest receivers, so that it stays as long as it was:
50,000 datagrams to the monitor and the recorder, 50,000 payloads per Zenoh key to the companion
and the simulator, 5,000 cmd queries (the simulator's and the companion's MAVLink links and the
monitor's Zenoh keys get 100,000 there too). `HULLWATCH_FAULTS_FULL=1` raises every count to
100,000, as in the run below; the checks are the same at both sizes."""


def _block(text: str, start: int, ends: Sequence[str]) -> str:
    """``text`` from ``start`` up to the first line that starts with one of ``ends``."""
    stop = len(text)
    for end in ends:
        i = text.find("\n" + end, start)
        if i != -1:
            stop = min(stop, i + 1)
    return text[start:stop].strip("\n")


def fuzzing_section(page: str) -> str | None:
    """The page's Fuzzing section (heading included, up to the next heading or the table's
    column list), or None if it has none."""
    if page.startswith(FUZZ_HEADING + "\n"):
        start = 0
    else:
        i = page.find("\n" + FUZZ_HEADING + "\n")
        if i == -1:
            return None
        start = i + 1
    body = _block(page, start + len(FUZZ_HEADING), ("## ", "# ", COLUMNS_LINE + "\n"))
    return f"{FUZZ_HEADING}\n\n{body.strip()}" if body.strip() else FUZZ_HEADING


def table_notes(page: str) -> str:
    """The prose written under the fault table (up to the column list or the Fuzzing section);
    "" when there is none."""
    lines = page.split("\n")
    first = next((i for i, line in enumerate(lines) if line.startswith("|")), None)
    if first is None:
        return ""
    end = first  # the table's last row: the first run of "|" lines (the fault table)
    while end + 1 < len(lines) and lines[end + 1].startswith("|"):
        end += 1
    start = len("\n".join(lines[: end + 1]))
    return _block(page, start, (COLUMNS_LINE + "\n", FUZZ_HEADING + "\n", "## ", "# ")).strip()


def _count(n: int, unit: str) -> str:
    return f"{n:,}" if unit == "datagrams" else f"{n:,} {unit}"


def fuzz_markdown(records: Sequence[dict[str, Any]], tests: Sequence[dict[str, Any]],
                  meta: dict[str, Any]) -> str:  # fmt: skip
    """The Fuzzing section of a full run: one row per receiver and what it was sent
    (``records``, the tests' report lines; consecutive ones that differ only by input and
    time share a row), then the tests' own outcomes and wall seconds."""
    rows: list[dict[str, Any]] = []
    for r in records:
        last = rows[-1] if rows else None
        same = ("receiver", "count", "unit", "checked")
        if last is not None and all(last[k] == r[k] for k in same):
            last["inputs"].append(r["input"])
            last["walls"].append(float(r["wall_s"]))
            last["crashes"] += int(r["crashes"])
        else:
            rows.append({**r, "inputs": [r["input"]], "walls": [float(r["wall_s"])],
                         "crashes": int(r["crashes"])})  # fmt: skip
    lines = [
        FUZZ_HEADING,
        "",
        f"`python benchmarks/bench_faults.py --fuzz` on {meta['machine']}, {meta['date']} "
        f"(load average {meta['load']} at the start, {meta.get('load_end', '?')} at the end, "
        f"the 1, 5 and 15 min figures of the shared 2-core machine; {meta['wall_s']:.0f} s in "
        "all): `tests/faults/test_fuzz_mavlink.py` and "
        "`test_fuzz_zenoh.py` with `HULLWATCH_FAULTS_FULL=1`, 100,000 inputs on every link and "
        "key. Raw figures: `faults_fuzz.json`.",
        "",
        FUZZ_PROSE,
        "",
        "| receiver | input | count | wall (s) | checked | crashes |",
        "|---|---|---|---|---|---|",
    ]
    for r in rows:
        n = len(r["inputs"])
        each = "" if n == 1 or r["unit"] == "each" else " each"
        walls = ", ".join(f"{w:.1f}" for w in r["walls"])
        if r["unit"] == "each" and len(r["walls"]) == 1:
            walls += " (all)"  # one record's inputs, flooded one after the other, timed together
        lines.append(
            f"| {r['receiver']} | {', '.join(r['inputs'])} | {_count(r['count'], r['unit'])}"
            f"{each} | {walls} | {r['checked']} | {r['crashes']} |"
        )
    lines += ["", "| test | outcome | wall (s) |", "|---|---|---|"]
    for t in tests:
        outcome = t["outcome"] + (f": {t['message']}" if t.get("message") else "")
        lines.append(f"| `{t['name']}` | {outcome} | {float(t['wall_s']):.1f} |")
    failed = [t for t in tests if t["outcome"] != "passed"]
    lines += ["", f"{len(failed)} of {len(tests)} tests failed." if failed else
              "Every test passed: 0 crashes, no Traceback. A receiver's wall seconds run from "
              "its first input sent to its last one counted (the simulator's MAVLink links: "
              "until its socket was drained), its expected counts computed before."]  # fmt: skip
    return "\n".join(lines)


def page(table: str, notes: str, columns: str, fuzzing: str | None) -> str:
    """The whole page: the table (with its heading and intro), the notes under it, the column
    list, then the Fuzzing section."""
    parts = [table.strip("\n")]
    if notes:
        parts.append(notes.strip("\n"))
    parts.append(columns.strip("\n"))
    if fuzzing:
        parts.append(fuzzing.strip("\n"))
    return "\n\n".join(parts) + "\n"
